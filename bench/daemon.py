#!/usr/bin/env python3
"""Live daemon benchmark on loopback, beside its floor: latency, age, CPU, memory, lost ticks, start-up.

For each configuration and run, the same simulated session is streamed at real-time pace to
two daemons in turn, each a real ``fusiond run`` subprocess on ephemeral loopback ports:

* the **floor**, ``fusiond run --core hold``: the same service shell (sockets, decode,
  admission, publishing, status), with the core replaced by "hold the newest fix";
* **fusiond**, the real core (the shipped configuration).

and fusiond's CPU and latency are printed beside the floor's, as ratios, with the CPU model.
The two go in turn in alternating order (floor first in odd runs, fusiond first in even ones),
and fusiond's CPU over the floor's is also given run by run, with the median and range of
those paired ratios: on a shared VM, whose speed drifts by +-10 % over minutes, the pairs
are less exposed to it than the ratio of the two sides' medians, which the targets use.

What is measured, per run:

- ``lat``: the poses' own ``lat`` key (IMU datagram arrival -> pose send, us): p50 / p99;
- ``age``: the client's receive time minus the pose's ``ts`` (the IMU sample's instant on the
  daemon clock, the same machine), ms: what this Python client sees, kernel queueing and its own
  wake-up included (on 2 cores with the daemon and the sender busy, that wake-up alone adds 5-30 ms);
- ``sent``: the age of a pose as the daemon publishes it, ms: the IMU datagram's send instant (the
  load generator records it; on loopback, its arrival) + ``lat`` - the sample's true instant (the
  simulator's truth): what the daemon adds, whoever receives it;
- lost ticks: IMU datagrams sent after the stylus's first pose that got no pose and were not
  merged into one (``ov``); kernel drops on the daemon's ingest socket;
- CPU (% of one core, ``/proc/PID/stat`` over the streaming span; the kernel share apart), peak RSS, start-up (process
  start to the status socket answering);
- the sender: datagrams are encoded before the run and sent in time slices from a separate
  process at SCHED_FIFO 20, sleeping until 0.5 ms before each is due and spinning the rest
  (``--spin-ms``); a run whose sender was late by more than 1 ms at p99 is **invalid** and not used.
  Until session 11 it spun the last 4 ms at nice -20: at 200 Hz that is all the time, a whole
  core, and a task that never sleeps loses its turn to the hogs and the daemon, so with a hog
  on every core every run was invalid (late 1.6-2.8 ms at p99); sleeping, at a real-time policy
  it is late by ~0.1 ms at p99 with the hogs (and a spin of 0.5 ms in 3 ms keeps it far under the
  kernel's real-time throttling).  Where the datagrams come closer than two spins apart on average
  (4 x 1 kHz) it would spin nearly all the time and be throttled, so there it runs at nice -20, as
  ``--spin-ms 4`` (or any spin of 1 ms and more, the old sender) does everywhere.  The receiving client runs at SCHED_FIFO 20 when the bench may (root or
  CAP_SYS_NICE), so that neither the daemon nor the hog delays the measuring apparatus.

Configurations (targets of issue 10; medians of the valid runs):

    1x200     1 stylus at 200 Hz, 60 s: CPU <= 2x the floor's, lat p99 <= the floor's + 0.3 ms
    4x1000    4 styluses at 1 kHz, 60 s: 0 lost ticks, CPU <= 50 %, lat p99 <= 1.5 ms
    overload  4 x 1 kHz with the core slowed on purpose ([core] slow_tick_us = 500: twice the
              250 us a tick may cost at 4 kHz), 20 s: every pose published <= 20 ms old (``sent``), the status says why
    hog       1 x 200 Hz with a busy process on every core, the daemon at the shipped unit's
              scheduling (SCHED_FIFO 10; ``--sched`` to change): lat p99 <= 2 ms
    all: start-up <= 0.5 s, RSS <= 100 MB

``--profile DIR`` runs each daemon under ``bench/sampler.py`` (its CPU time by Python function, leaf and
inclusive: where the live tick's cost falls) and writes one profile per daemon run into ``DIR``
(``01-floor.txt``, ``02-fusion.txt``, ...); those runs' CPU figures carry the profiler's cost.

``--foxglove`` (issue 14) compares fusiond with itself instead: the live view off, and on
(``fusiond run --foxglove``, one Foxglove WebSocket client in a process of its own, at normal
priority as the Foxglove app would be, subscribed to every channel), in **pairs** of runs on the
same session (pair ``i``: seed + ``i``), the order alternating (off, on; then on, off; ...) so that
the shared machine's drift falls on both sides alike; 6 pairs by default (``--runs``).  The view-on
run starts streaming once the client has received its first message; both sides start 2 s after
the daemon is ready.  Per pair, the on / off ratios of:

- the daemon's **main thread's** CPU (the tick path: the event loop, where ``publish`` forwards the
  view's frames), from the scheduler's count of its time on a CPU (``/proc/PID/task/PID/schedstat``,
  ns): the target figure;
- the daemon's whole process's CPU, counted alike (its threads' schedstat summed; the run line's
  ``cpu`` is ``/proc/PID/stat``'s, in 10 ms clock ticks, with its kernel share), and with the view's
  process added (``/proc/PID/stat``);
- lat p99 (the target figure) and p50;

then the medians of the kept pairs' runs in absolute terms (the view's and the client's processes
beside them), each ratio's median over the pairs and its spread (min-max), and MET / NOT MET for
the two targets: the tick path's CPU and lat p99 with the view on <= 1.05x off (medians of the
pairs), with how many pairs lie above the bound and whether the pairs resolve it: the k-th smallest
and k-th largest of n pairs bound their median with a confidence of 1 - 2 P(Binomial(n, 1/2) < k)
whatever the distribution (k = 1, the min-max spread, up to 8 pairs: 97 % for 6; the 3rd of 12,
96 %; the 4th of 16, 98 %: the largest k at 95 % or more), so a target is resolved when that
interval lies on one side of 1.05, not resolved (more pairs needed) when it holds it.  A pair with an invalid run (the sender rule
above) is dropped and named.  On the 2-core shared VM a run of ``--duration 20`` takes ~25 s: the
default 6 pairs ~5 min.

Usage::

    python bench/daemon.py                                   # every configuration, 3 runs each
    python bench/daemon.py --only 1x200 --duration 20 --runs 1
    python bench/daemon.py --only hog --sched none           # the hog without real-time scheduling
    python bench/daemon.py --only 1x200 --foxglove --duration 20   # the live view on / off: 6 pairs, ~5 min
"""

from __future__ import annotations

import argparse
import itertools
import math
import multiprocessing as mp
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusiond.client import sub_datagram  # noqa: E402
from fusiond.protocol.codec import decode  # noqa: E402
from fusiond.protocol.limits import ProtocolError  # noqa: E402
from fusiond.protocol.messages import Pose  # noqa: E402
from fusiond.service.status_cli import StatusUnavailable, query  # noqa: E402
from fusiond.sim import SimConfig, simulate  # noqa: E402

CONFIGS = {
    "1x200": dict(styluses=1, imu_rate=200, duration=60.0, floor=True),
    "4x1000": dict(styluses=4, imu_rate=1000, duration=60.0, floor=True),
    "overload": dict(styluses=4, imu_rate=1000, duration=20.0, floor=False, slow_tick_us=500),
    "hog": dict(styluses=1, imu_rate=200, duration=30.0, floor=True, hog=True, sched="fifo:10"),
}
CLK_TCK = os.sysconf("SC_CLK_TCK")
SENDER_LATE_P99_US = 1000.0
SLICE_S = 1e-4  # the sender's time slice: datagrams due within it go out together
RT_SPIN_MAX_S = 0.001  # a sender spinning less than this runs at SCHED_FIFO 20 (it sleeps most of the time)
SPIN_S = 0.0005  # the sender spins this long before a datagram is due (it sleeps until then), s
PROFILE_DIR: str | None = None  # --profile: each daemon runs under bench/sampler.py, its profile written here
_profiled = itertools.count(1)  # the profile files' numbers, one per daemon run


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _compile_bytecode() -> None:
    """Write the package's bytecode cache first, as an install does (docs/DEPLOY.md, step 2).

    Without it every daemon start compiles its ~30 modules from source (0.2-0.3 s on the 2-core Xeon), and
    with ``PYTHONDONTWRITEBYTECODE`` set, or a source tree the service cannot write, it does so at every start:
    the start-up figure would measure the compiler, not the daemon.
    """
    import compileall

    for pkg in ("fusiond", "stereo"):
        compileall.compile_dir(str(ROOT / pkg), quiet=1)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_ticks(pid: int) -> tuple[int, int]:
    """(utime, stime) of ``pid``, clock ticks: user and kernel time apart."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]), int(fields[12])


def _main_thread_ns(pid: int) -> int:
    """CPU time of ``pid``'s main thread (the event loop: the tick path), ns; the rest of the process is its other
    threads (the recorder's).

    The scheduler's own count (``/proc/PID/task/PID/schedstat``, its first field: time on a CPU, ns) where the kernel
    has it; else ``utime + stime`` in clock ticks (10 ms each: ~0.5 % of a 20 s run's ~10 % of a core).
    """
    try:
        return int(Path(f"/proc/{pid}/task/{pid}/schedstat").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        fields = Path(f"/proc/{pid}/task/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) * 1_000_000_000 // CLK_TCK


def _threads_ns(pid: int) -> dict:
    """Each live thread of ``pid`` -> its CPU time, ns (``/proc/PID/task/TID/schedstat``); {} where the kernel has no
    such count.  Summed over a span (a thread born in it from 0), the process's CPU in the main thread's units; a
    thread that ended within the span is missing (the daemon's are long-lived)."""
    out = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            out[int(tid)] = int(Path(f"/proc/{pid}/task/{tid}/schedstat").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            pass
    return out


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _udp_drops(port: int) -> int:
    """Kernel drop counter of the UDP socket bound to ``port`` (0 if not found)."""
    total = 0
    for name in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if int(parts[1].split(":")[1], 16) == port:
                total += int(parts[-1])
    return total


def _status(path: str) -> dict | None:
    try:
        return query(path, timeout_s=0.5)
    except StatusUnavailable:
        return None


# ----------------------------------------------------------------------------
# load generator and CPU hog (child processes)


def _realtime(priority: int) -> bool:
    """Run this process at SCHED_FIFO ``priority`` when allowed (the load generator and the receiver must not
    be what falls behind); False when not permitted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError):
        return False


def _send(datagrams: list, port: int, conn) -> None:
    """Send pre-encoded ``(arrival_s, bytes)`` at their instants in time slices; report the lateness.

    It sleeps until :data:`SPIN_S` before each datagram and spins the rest, at SCHED_FIFO 20 (a real-time task
    wakes on time whatever runs at a fair policy); with a spin of :data:`RT_SPIN_MAX_S` or more, or datagrams closer
    than two spins apart on average (4 x 1 kHz: it would spin nearly all the time), it runs at nice -20 instead (the
    kernel throttles a real-time task that spins most of the time for ~50 ms a second: sched_rt_runtime_us).
    """
    n = len(datagrams)
    dense = n > 1 and (datagrams[-1][0] - datagrams[0][0]) / (n - 1) < 2 * SPIN_S  # it would spin most of the time
    if SPIN_S >= RT_SPIN_MAX_S or dense:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # not the parent's SCHED_FIFO
            os.setpriority(os.PRIO_PROCESS, 0, -20)
        except (OSError, AttributeError):
            pass
    else:
        _realtime(20)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    addr = ("127.0.0.1", port)
    late = np.zeros(len(datagrams))
    clock, sendto = time.time, tx.sendto
    i = 0
    while i < n:
        now = clock()
        due = datagrams[i][0]
        if due - now > SPIN_S:
            time.sleep(due - now - SPIN_S)  # wake early, then spin
            continue
        while now < due:
            now = clock()
        horizon = now + SLICE_S  # this slice: everything due within it
        while i < n and datagrams[i][0] <= horizon:
            sendto(datagrams[i][1], addr)
            late[i] = clock() - datagrams[i][0]
            i += 1
    conn.send((float(np.percentile(late, 50)) * 1e6, float(np.percentile(late, 99)) * 1e6, float(late.max()) * 1e6))
    conn.send(late)  # per datagram: when each went out (its due instant + this), for the age at publication
    conn.close()


def _hog(stop) -> None:
    """A busy loop at normal priority (not the bench's inherited SCHED_FIFO): the lab PC's other work."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


# ----------------------------------------------------------------------------
# one run


def _sched_prefix(sched: str | None) -> list[str]:
    """``chrt`` / ``nice`` prefix of the daemon's command for ``fifo:P``, ``rr:P``, ``nice:N`` or ``none``.

    Always a policy of its own: this process runs at SCHED_FIFO 20 (:func:`_realtime`), and a child
    inherits it.  Until session 9 the daemon did (floor and fusiond alike, and the hog configuration
    whatever ``--sched`` said): a real-time daemon near a whole core was throttled by the kernel for
    ~50 ms once a second (``sched_rt_runtime_us``), the overloaded runs' oldest poses.
    """
    kind, _, val = (sched or "none").partition(":")
    if kind == "none":
        return ["chrt", "--other", "0"]  # what a unit without scheduling settings gets
    if kind in ("fifo", "rr"):
        return ["chrt", f"--{kind}", val or "10"]
    if kind == "nice":
        return ["chrt", "--other", "0", "nice", "-n", val or "-5"]
    raise SystemExit(f"--sched: fifo:P, rr:P, nice:N or none, not {sched!r}")


def _view_client(url: str, stop, count) -> None:
    """A Foxglove WebSocket client (fusiond.foxglove_ws) subscribed to every advertised channel, counting messages
    (a child process at SCHED_OTHER, nice 0)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # not the parent's SCHED_FIFO
    except (OSError, AttributeError):
        pass
    from fusiond.foxglove_ws import messages

    for _ in messages(url, until=stop.is_set):
        with count.get_lock():
            count.value += 1


def run_once(core: str, session, styluses: int, config: str | None, slow_tick_us: int = 0,
             hog: bool = False, sched: str | None = None, foxglove: bool = False, settle_s: float = 0.0) -> dict:
    """Stream ``session`` to one daemon; what it did (:func:`_score`'s figures and the CPU of the parts).

    Parameters
    ----------
    core : str
        ``"fusion"`` (fusiond) or ``"hold"`` (the floor).
    session : fusiond.sim.session.SimSession
        What to stream, re-timed to start 1 s after the daemon is ready (and ``settle_s`` has passed).
    styluses : int
        How many styluses ``session`` has.
    config : str or None
        A daemon TOML file whose text goes into the run's config.
    slow_tick_us : int
        ``[core] slow_tick_us``, us (0: not slowed).
    hog : bool
        A busy process on every core during the run.
    sched : str or None
        The daemon's scheduling (:func:`_sched_prefix`).
    foxglove : bool
        The live view on (``--foxglove``), one Foxglove client connected: streaming starts once that client has
        received its first message.
    settle_s : float
        Streaming starts no sooner than this long after the daemon answered its status socket, s (both sides of
        a comparison alike, whatever the view's start took).

    Returns
    -------
    dict
        :func:`_score`'s keys, and ``cpu_main_pct`` (the daemon's main thread, % of one core),
        ``view_cpu_pct`` (the view's process), ``client_cpu_pct`` (the Foxglove client's process), ``view_frames``,
        ``view_dropped``, ``view_messages`` (what the client received), ``settled_s`` (daemon ready -> streaming
        start, s), ``cpu_threads_pct`` (the daemon's process as the sum of its threads' CPU, counted as the main
        thread's is: :func:`_threads_ns`).
    """
    ingest, publish = _free_port(), _free_port()
    tmp = tempfile.mkdtemp(prefix="fusiond-bench-")
    sock_path = os.path.join(tmp, "status.sock")
    cfg_path = os.path.join(tmp, "bench.toml")
    extra = Path(config).read_text() if config else ""
    with open(cfg_path, "w") as fh:
        fh.write(extra + (f"\n[core]\nslow_tick_us = {int(slow_tick_us)}\n" if slow_tick_us else ""))
    launch = [sys.executable, "-m", "fusiond"]
    if PROFILE_DIR:  # the same daemon under the sampling profiler (bench/sampler.py): its CPU is not comparable
        out = os.path.join(PROFILE_DIR, f"{next(_profiled):02d}-{'floor' if core == 'hold' else core}.txt")
        launch = [sys.executable, str(ROOT / "bench" / "sampler.py"), out, "fusiond"]
    cmd = _sched_prefix(sched) + launch + ["run", "--ingest", f"127.0.0.1:{ingest}",
                                  "--publish", f"127.0.0.1:{publish}", "--status-socket", sock_path,
                                  "--log-level", "warning", "--core", core, "--config", cfg_path]
    if foxglove:
        cmd += ["--foxglove", "127.0.0.1:0"]
    view_count = mp.Value("l", 0)  # messages the Foxglove client received
    view_stop = mp.Event()
    viewer = None
    stop_hog = mp.Event()
    hogs = [mp.Process(target=_hog, args=(stop_hog,), daemon=True) for _ in range(os.cpu_count() or 1)] if hog else []
    for h in hogs:
        h.start()
    t_spawn = time.monotonic()
    # a session of its own, as a systemd service has: with autogroup scheduling (the Linux default) the daemon
    # would otherwise share one scheduling group with the load generator, whose busy pacing at nice -20 then
    # starves it (3.5 % CPU and poses 10 s old while other work ran on the machine)
    daemon = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True)
    try:
        deadline = t_spawn + 15
        while _status(sock_path) is None:
            if daemon.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"daemon did not start (exit {daemon.poll()})")
            time.sleep(0.005)
        startup_s = time.monotonic() - t_spawn
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        client.bind(("127.0.0.1", 0))
        client.settimeout(0.2)
        client.sendto(sub_datagram(None), ("127.0.0.1", publish))
        received: list = []
        cookie: list = [None]  # the daemon's return-address cookie, echoed in every sub
        stop = threading.Event()

        def receive() -> None:
            last_sub = time.monotonic()
            recv, clock = client.recv, time.time_ns
            while not stop.is_set():
                if time.monotonic() - last_sub > 1.0:
                    client.sendto(sub_datagram(None, cookie[0]), ("127.0.0.1", publish))
                    last_sub = time.monotonic()
                try:
                    data = recv(2048)
                except OSError:
                    continue
                received.append((clock() // 1000, data))
                if len(data) < 100 and b"ack" in data:  # an ack (poses are longer): keep its cookie
                    try:
                        cookie[0] = getattr(decode(data), "ck", None) or cookie[0]
                    except ProtocolError:
                        pass

        rx = threading.Thread(target=receive, daemon=True)
        rx.start()
        view_pid = None
        if foxglove:  # the view's process starts once the daemon answers: its URL comes when it serves
            end = time.monotonic() + 15
            while not (st := _status(sock_path) or {}).get("foxglove"):
                if time.monotonic() > end:
                    raise RuntimeError(f"the live view did not start: {st.get('foxglove_view')}")
                time.sleep(0.01)
            view_pid = st["foxglove_view"]["pid"]
            # a process of its own at the normal policy, as the Foxglove app on the lab PC: a thread here would
            # share this process's SCHED_FIFO (and the receiver's GIL) and outrank the daemon it measures
            viewer = mp.Process(target=_view_client, args=(st["foxglove"], view_stop, view_count), daemon=True)
            viewer.start()
            end = time.monotonic() + 15
            while view_count.value == 0:  # connected and subscribed: the status goes to it once a second
                if time.monotonic() > end or not viewer.is_alive():
                    raise RuntimeError("the Foxglove client received nothing from the live view")
                time.sleep(0.01)
        time.sleep(max(0.0, t_spawn + startup_s + settle_s - time.monotonic()))
        settled_s = time.monotonic() - t_spawn - startup_s
        # the session is re-timed to start 1 s from now (same datagrams, same spacing)
        base = session.datagrams[0].arrival_us
        t0 = time.time() + 1.0
        datagrams = [(t0 + (d.arrival_us - base) * 1e-6, d.data) for d in session.datagrams]
        shift_us = int(round(t0 * 1e6)) - base
        parent, child = mp.Pipe(duplex=False)
        tx = mp.Process(target=_send, args=(datagrams, ingest, child), daemon=True)
        tx.start()
        time.sleep(max(0.0, t0 - time.time()))
        # the feed's own count of its CPU time on the main thread (read before the main thread's count starts)
        feed0 = (((_status(sock_path) or {}).get("foxglove_view") or {}).get("feed_cpu_us", 0)) if view_pid else 0
        threads0 = _threads_ns(daemon.pid)
        cpu0, main0, wall0 = _cpu_ticks(daemon.pid), _main_thread_ns(daemon.pid), time.monotonic()
        view0 = _cpu_ticks(view_pid) if view_pid else (0, 0)
        client0 = _cpu_ticks(viewer.pid) if viewer is not None else (0, 0)
        rss_peak = _rss_mb(daemon.pid)
        while not parent.poll(1.0):  # the sender reports when done (read it first: it does not fit the pipe)
            if not tx.is_alive():
                raise RuntimeError("the load generator died")
            rss_peak = max(rss_peak, _rss_mb(daemon.pid))
        late = parent.recv()
        sent_late = parent.recv()
        tx.join()
        time.sleep(0.3)
        cpu1, main1, wall1 = _cpu_ticks(daemon.pid), _main_thread_ns(daemon.pid), time.monotonic()
        threads1 = _threads_ns(daemon.pid)
        view1 = _cpu_ticks(view_pid) if view_pid else (0, 0)
        client1 = _cpu_ticks(viewer.pid) if viewer is not None else (0, 0)
        view_state = ((_status(sock_path) or {}).get("foxglove_view") or {}) if view_pid else {}
        rss_peak = max(rss_peak, _rss_mb(daemon.pid))
        drops = _udp_drops(ingest)
        status = _status(sock_path) or {}
        stop.set()
        rx.join()
        view_stop.set()
        if viewer is not None:
            viewer.join(5)
    finally:
        stop_hog.set()
        for h in hogs:
            h.join(2)
            if h.is_alive():
                h.terminate()
        daemon.terminate()
        try:
            daemon.wait(timeout=5)
        except subprocess.TimeoutExpired:
            daemon.kill()
    span = CLK_TCK * (wall1 - wall0)
    cpu = ((cpu1[0] - cpu0[0]) / span, (cpu1[1] - cpu0[1]) / span)  # user, kernel: shares of one core
    sent_us = {}  # (dev, imu seq) -> when its datagram went out (loopback: when it reached the daemon's host), us
    for (due, data), dl, d in zip(datagrams, sent_late, session.datagrams):
        if d.stream == "imu":
            m = decode(data)
            sent_us[(m.dev, m.seq)] = int(round((due + dl) * 1e6))
    out = _score(received, session, styluses, shift_us, late, startup_s, cpu, rss_peak, drops, status, sent_us)
    out["view_messages"] = view_count.value
    # the view's own process (fusiond.service.foxglove_view): the lab PC pays it too, beside the daemon
    out["view_cpu_pct"] = 100.0 * (sum(view1) - sum(view0)) / span
    out["view_frames"], out["view_dropped"] = view_state.get("frames", 0), view_state.get("dropped", 0)
    # what the feed counted of its own frames' building and sending on the main thread (not the per-pose store)
    out["feed_cpu_pct"] = 100.0 * (view_state.get("feed_cpu_us", 0) - feed0) / 1e6 / (wall1 - wall0)
    out["client_cpu_pct"] = 100.0 * (sum(client1) - sum(client0)) / span  # the Foxglove client (the lab PC's app)
    out["cpu_main_pct"] = 100.0 * (main1 - main0) / 1e9 / (wall1 - wall0)  # the main thread's; the rest: other threads
    # the process in the same units (every thread's schedstat), else /proc/PID/stat's clock ticks
    out["cpu_threads_pct"] = (100.0 * sum(ns - threads0.get(tid, 0) for tid, ns in threads1.items()) / 1e9
                              / (wall1 - wall0)) if threads1 and daemon.pid in threads1 else out["cpu_pct"]
    out["settled_s"] = settled_s
    return out


def _score(received, session, styluses, shift_us, late, startup_s, cpu, rss_peak, drops, status, sent_us=None) -> dict:
    poses = []
    for t_rx, b in received:
        try:
            m = decode(b)
        except ProtocolError:
            continue
        if isinstance(m, Pose):
            poses.append((t_rx, m))
    sent = [(d.dev, decode(d.data).seq) for d in session.datagrams if d.stream == "imu"]
    covered = set()
    first: dict = {}
    for _, p in poses:
        first.setdefault(p.dev, p.imu_seq)
        for k in range(p.ov or 1):
            covered.add((p.dev, (p.imu_seq - k) & 0xFFFFFFFF))
    after_init = [(dev, s) for dev, s in sent if dev in first and s >= first[dev]]
    lost = sum(1 for k in after_init if k not in covered)
    lat = np.array([p.lat for _, p in poses], dtype=float) if poses else np.zeros(1)
    age = np.array([(t_rx - p.ts) / 1000.0 for t_rx, p in poses]) if poses else np.zeros(1)
    truth, true_us = {}, {}  # (dev, imu seq) -> the true position; -> the true instant on the run's clock, us
    for d in session.truth:
        r = msgpack.unpackb(d.data)
        truth[(r["dev"], r["imu_seq"])] = r["p"]
        true_us[(r["dev"], r["imu_seq"])] = r["ts"] + shift_us
    err = [np.linalg.norm(np.array(p.p) - truth[(p.dev, p.imu_seq)]) for _, p in poses if (p.dev, p.imu_seq) in truth]
    # age at publication: the daemon's send instant (the IMU datagram's arrival + lat) - the sample's true instant
    sent_us = sent_us or {}
    keys = [((p.dev, p.imu_seq), p.lat) for _, p in poses]
    pub = np.array([(sent_us[k] + lat - true_us[k]) / 1000.0 for k, lat in keys if k in sent_us and k in true_us])
    if not pub.size:
        pub = np.full(1, np.nan)
    ov = status.get("overload") or {}
    return {
        "poses": len(poses), "imu_sent": len(sent), "lost_ticks": lost, "uninitialised": styluses - len(first),
        "kernel_drops": drops, "late_p50_us": late[0], "late_p99_us": late[1], "late_max_us": late[2],
        "valid": late[1] <= SENDER_LATE_P99_US,
        "lat_p50_us": float(np.percentile(lat, 50)), "lat_p99_us": float(np.percentile(lat, 99)),
        "lat_max_us": float(lat.max()),
        "age_p50_ms": float(np.percentile(age, 50)), "age_p99_ms": float(np.percentile(age, 99)),
        "age_max_ms": float(age.max()),
        "pub_age_p50_ms": float(np.percentile(pub, 50)), "pub_age_p99_ms": float(np.percentile(pub, 99)),
        "pub_age_max_ms": float(pub.max()),
        "cpu_pct": 100.0 * (cpu[0] + cpu[1]), "cpu_sys_pct": 100.0 * cpu[1], "rss_peak_mb": rss_peak, "startup_s": startup_s,
        "pos_err_mm": float(np.mean(err)) if err else float("nan"),
        "merged_poses": sum(1 for _, p in poses if p.ov), "merged_imu": ov.get("merged_imu", 0),
        "overload_reason": ov.get("reason"), "warnings": status.get("warnings", []),
    }


# ----------------------------------------------------------------------------


def _fmt(r: dict) -> str:
    return ("lat p50 {lat_p50_us:5.0f} p99 {lat_p99_us:5.0f} us  age p50 {age_p50_ms:5.2f} p99 {age_p99_ms:6.2f} "
            "max {age_max_ms:7.2f} ms (sent p50 {pub_age_p50_ms:5.2f} p99 {pub_age_p99_ms:6.2f} max {pub_age_max_ms:7.2f})  cpu {cpu_pct:5.1f} % (kernel {cpu_sys_pct:4.1f})  rss {rss_peak_mb:3.0f} MB  start {startup_s:.2f} s  "
            "poses {poses}/{imu_sent} lost {lost_ticks} drops {kernel_drops} merged {merged_imu}  "
            "|dp| {pos_err_mm:.3f} mm  sender late p99 {late_p99_us:.0f} us{inv}").format(inv="" if r["valid"] else "  INVALID (sender behind)",
                                                              **r)


def _median(rows: list, key: str) -> float:
    return statistics.median(r[key] for r in rows)


FOXGLOVE_PAIRS = 6  # --foxglove's default number of pairs (--runs): ~5 min at --duration 20
MEDIAN_CONFIDENCE = 0.95  # the confidence of the median's interval that resolves a target (_median_interval)
FOXGLOVE_TARGET = 1.05  # issue 14: the tick path's CPU and lat p99 with the view on <= 1.05x off
FOXGLOVE_SETTLE_S = 2.0  # both sides start streaming this long after the daemon is ready (the view's start inside)


def _pair_ratios(off: dict, on: dict) -> dict:
    """One pair's on / off ratios: ``main`` (the daemon's main thread's CPU: the tick path), ``process`` (the daemon's
    whole process), ``lat_p99``, ``lat_p50``."""
    return {"main": on["cpu_main_pct"] / off["cpu_main_pct"], "process": on["cpu_threads_pct"] / off["cpu_threads_pct"],
            "lat_p99": on["lat_p99_us"] / off["lat_p99_us"], "lat_p50": on["lat_p50_us"] / off["lat_p50_us"]}


def _spread(values: list) -> str:
    """``median [min-max]`` of ratios."""
    return f"{statistics.median(values):.3f}x [{min(values):.3f}-{max(values):.3f}]"


def _median_interval(n: int) -> tuple[int, float]:
    """The order statistics that bound the median of ``n`` pairs: ``(k, confidence %)``.

    The ``k``-th smallest and ``k``-th largest of ``n`` ratios bound their true median with the confidence
    ``1 - 2 P(B <= k - 1)``, ``B ~ Binomial(n, 1/2)`` (each pair falls on either side of the median with even odds;
    distribution-free).  ``k`` is the largest that keeps it at or above :data:`MEDIAN_CONFIDENCE` (95 %), and 1 (the
    min-max spread, ``1 - 2 / 2**n``) when no ``k`` does (``n`` < 6).
    """
    def conf(k: int) -> float:
        return 1.0 - 2.0 * sum(math.comb(n, j) for j in range(k)) / 2.0 ** n  # 1 - 2 P(B <= k - 1)

    k = 1
    while 2 * (k + 1) <= n and conf(k + 1) >= MEDIAN_CONFIDENCE:
        k += 1
    return k, 100.0 * conf(k)


def _verdict(values: list, what: str) -> tuple[str, bool]:
    """The MET / NOT MET line of a ratio's target (the median of the pairs <= :data:`FOXGLOVE_TARGET`), and whether
    it is met.

    It also says whether the pairs resolve it: the median's distribution-free interval (:func:`_median_interval`:
    the min-max spread up to 8 pairs, 97 % for 6; the 3rd smallest to the 3rd largest of 12, 96 %) lying wholly on
    one side of the bound resolves it; an interval that holds the bound does not (more pairs: ``--runs``).
    """
    med, n = statistics.median(values), len(values)
    above = sum(v > FOXGLOVE_TARGET for v in values)
    k, conf = _median_interval(n)
    ordered = sorted(values)
    lo, hi = ordered[k - 1], ordered[n - k]
    span = "every pair" if k == 1 else f"the median's {conf:.0f} % interval [{lo:.3f}-{hi:.3f}] (the {k}{_th(k)} " \
                                       f"smallest to the {k}{_th(k)} largest pair)"
    if n < 2:
        where = "one pair: nothing resolved"
    elif hi <= FOXGLOVE_TARGET:
        where = f"{span} at or below {FOXGLOVE_TARGET}: met, resolved at {conf:.0f} %"
    elif lo > FOXGLOVE_TARGET:
        where = f"{span} above {FOXGLOVE_TARGET}: not met, resolved at {conf:.0f} %"
    elif k == 1:
        where = f"{above} of {n} pairs above {FOXGLOVE_TARGET}: not resolved by these pairs (more: --runs)"
    else:
        where = (f"{above} of {n} pairs above {FOXGLOVE_TARGET}, {span} holds it: not resolved by these pairs "
                 f"(more: --runs)")
    ok = med <= FOXGLOVE_TARGET
    return (f"{'MET    ' if ok else 'NOT MET'} {what} on / off <= {FOXGLOVE_TARGET}x (median of {n} pairs "
            f"{med:.3f}x, spread {min(values):.3f}-{max(values):.3f}; {where})"), ok


def _th(k: int) -> str:
    """The English ordinal suffix of ``k`` (1st, 2nd, 3rd, 4th)."""
    return {1: "st", 2: "nd", 3: "rd"}.get(k if k < 20 else k % 10, "th")


def main_foxglove(args) -> int:
    """``--foxglove``: fusiond with the live view off and on (one client), in pairs; per-pair on / off ratios.

    Pair ``i`` streams simulator seed ``args.seed + i`` to both sides, the view off then on for even ``i``, on then
    off for odd ``i`` (the machine's drift over the pairs falls on both sides alike).  A pair with an invalid run
    (the sender behind) is dropped.  Printed: each run, each pair's ratios, the absolute medians of the kept pairs'
    runs, the ratios' medians and spreads (min-max), and MET / NOT MET for issue 14's two targets (the main
    thread's CPU, lat p99: each <= 1.05x off, median of the pairs).  Returns 0 when every target is met.
    """
    pairs_asked = args.runs if args.runs is not None else FOXGLOVE_PAIRS
    all_ok = True
    for name, c in CONFIGS.items():
        if args.only and name not in args.only:
            continue
        duration = args.duration or c["duration"]
        sched = args.sched if args.sched is not None else c.get("sched")
        print(f"\n== {name} --foxglove: {c['styluses']} stylus(es) x {c['imu_rate']} Hz, {duration:.0f} s, "
              f"{pairs_asked} pair(s) of runs, view off / on, the order alternating (off, on / on, off)"
              + ("" if pairs_asked % 2 == 0 else "; an odd number of pairs: one order once more than the other"),
              flush=True)
        kept: list = []  # (pair number, off, on, ratios)
        for i in range(pairs_asked):
            session = simulate(args.seed + i, duration, c["styluses"], SimConfig(imu_rate_hz=c["imu_rate"]))
            order = ("off", "on") if i % 2 == 0 else ("on", "off")
            pair = {}
            for key in order:
                r = run_once("fusion", session, c["styluses"], args.config, c.get("slow_tick_us", 0),
                             c.get("hog", False), sched, foxglove=key == "on", settle_s=FOXGLOVE_SETTLE_S)
                pair[key] = r
                extra = (f"  main thread {r['cpu_main_pct']:.2f} %, other threads "
                         f"{r['cpu_threads_pct'] - r['cpu_main_pct']:.2f} %")
                extra += (f"; the feed's own {r['feed_cpu_pct']:.3f} %; the view's process {r['view_cpu_pct']:.1f} %, "
                          f"frames {r['view_frames']} (dropped "
                          f"{r['view_dropped']}), the client's process {r['client_cpu_pct']:.1f} %, messages to it "
                          f"{r['view_messages']}") if key == "on" else ""
                print(f"  pair {i + 1} view {key:<3} {_fmt(r)}{extra}", flush=True)
            bad = [k for k in order if not pair[k]["valid"]]
            if bad:
                print(f"  pair {i + 1} DROPPED: the sender was behind (late p99 > {SENDER_LATE_P99_US / 1000:.0f} ms) "
                      f"in the view-{' and view-'.join(bad)} run", flush=True)
                continue
            q = _pair_ratios(pair["off"], pair["on"])
            kept.append((i + 1, pair["off"], pair["on"], q))
            print(f"  pair {i + 1} ({', '.join(order)}) on / off: main thread CPU {q['main']:.3f}x, process CPU "
                  f"{q['process']:.3f}x, lat p99 {q['lat_p99']:.3f}x, p50 {q['lat_p50']:.3f}x", flush=True)
        if not kept:
            print("  INVALID: every pair had a run whose sender fell behind by more than 1 ms at p99; nothing is "
                  "reported")
            all_ok = False
            continue
        n = len(kept)
        print(f"  {n} of {pairs_asked} pair(s) kept" + ("" if n == pairs_asked else
                                                       f" (dropped: {pairs_asked - n}, their runs not used)"))
        med = {side: {k: statistics.median(p[1 + j][k] for p in kept)
                      for k in ("cpu_main_pct", "cpu_threads_pct", "lat_p50_us", "lat_p99_us", "view_cpu_pct",
                                "client_cpu_pct", "feed_cpu_pct")}
               for j, side in enumerate(("off", "on"))}
        off, on = med["off"], med["on"]
        print(f"  medians of the kept runs: view off main thread {off['cpu_main_pct']:.2f} %, process "
              f"{off['cpu_threads_pct']:.2f} %, lat p50 {off['lat_p50_us']:.0f} us, p99 {off['lat_p99_us']:.0f} us; "
              f"view on main thread {on['cpu_main_pct']:.2f} %, process {on['cpu_threads_pct']:.2f} %, lat p50 "
              f"{on['lat_p50_us']:.0f} "
              f"us, p99 {on['lat_p99_us']:.0f} us; beside it the view's process {on['view_cpu_pct']:.2f} % and the "
              f"client's {on['client_cpu_pct']:.2f} %")
        ratios = {k: [p[3][k] for p in kept] for k in ("main", "process", "lat_p99", "lat_p50")}
        with_view = [(p[2]["cpu_threads_pct"] + p[2]["view_cpu_pct"]) / p[1]["cpu_threads_pct"] for p in kept]
        print(f"  on / off, median [min-max] of the {n} pairs' ratios: main thread CPU (the tick path) "
              f"{_spread(ratios['main'])}; the daemon's process CPU {_spread(ratios['process'])}, with the view's "
              f"process added {_spread(with_view)}; lat p99 {_spread(ratios['lat_p99'])}, p50 "
              f"{_spread(ratios['lat_p50'])}")
        direct = [p[2]["feed_cpu_pct"] / p[1]["cpu_main_pct"] for p in kept]  # the feed's own count / the off run's
        print(f"  the feed's own count of its CPU on the main thread (frames built and sent, the status inside; not the "
              f"per-pose store): {on['feed_cpu_pct']:.3f} % of a core, {100 * statistics.median(direct):.2f} % "
              f"[{100 * min(direct):.2f}-{100 * max(direct):.2f}] of the view-off main thread (the direct part of the "
              f"difference; the rest is the view's process and its client beside it on the shared cores)")
        for values, what in ((ratios["main"], "the tick path's CPU (the daemon's main thread)"),
                             (ratios["lat_p99"], "lat p99")):
            line, ok = _verdict(values, what)
            print(f"  {line}")
            all_ok &= ok
    return 0 if all_ok else 1


def main() -> int:
    global SPIN_S, PROFILE_DIR
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=sorted(CONFIGS), action="append", help="run this configuration (repeatable)")
    ap.add_argument("--runs", type=int, default=None,
                    help=f"runs of each side (default 3); with --foxglove, pairs of runs (default {FOXGLOVE_PAIRS})")
    ap.add_argument("--duration", type=float, default=None, help="override the session length (s)")
    ap.add_argument("--config", default=None,
                    help="daemon TOML config, for both daemons: fusiond's [fusion] keys (the floor's core ignores them) "
                         "and the shell's [ingest] / [publish] keys, which the floor runs too")
    ap.add_argument("--sched", default=None,
                    help="the daemon's scheduling in the hog configuration: fifo:P, rr:P, nice:N or none "
                         "(default fifo:10, as the shipped unit)")
    ap.add_argument("--spin-ms", type=float, default=None,
                    help=f"the sender spins this long before each datagram is due, ms (default {SPIN_S * 1e3:g})")
    ap.add_argument("--seed", type=int, default=101, help="first simulator seed (run i uses seed + i)")
    ap.add_argument("--profile", metavar="DIR", default=None,
                    help="run each daemon under bench/sampler.py (CPU time by Python function, leaf and inclusive) "
                         "and write one profile per daemon run into DIR; the CPU figures are then not comparable")
    ap.add_argument("--foxglove", action="store_true",
                    help="compare fusiond with the live view on (one Foxglove client connected) against off, "
                         "instead of fusiond against its floor")
    args = ap.parse_args()
    if args.config:  # both daemons read it: a bad file is said once, here, before any session is simulated
        from fusiond.service.config_load import load_config
        from fusiond.validate import ConfigError

        try:
            load_config(args.config)
        except ConfigError as exc:
            raise SystemExit(f"bench/daemon.py --config: bad configuration: {exc}") from None
    if args.spin_ms is not None:
        SPIN_S = args.spin_ms * 1e-3  # the sender process (forked) reads it
    if args.profile:
        PROFILE_DIR = os.path.abspath(args.profile)
        os.makedirs(PROFILE_DIR, exist_ok=True)
        print(f"PROFILED (bench/sampler.py): one profile per daemon run in {PROFILE_DIR}; the CPU figures below "
              "carry the profiler's cost and are not comparable with unprofiled runs", flush=True)
    _compile_bytecode()
    rt = _realtime(20)  # the receiver thread outranks the daemon and the hogs (the sender child: see _send)
    sender = ("SCHED_FIFO 20 (nice -20 where datagrams come closer than two spins apart)" if SPIN_S < RT_SPIN_MAX_S
              else "nice -20") if rt else "normal priority"
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; Python {platform.python_version()}; "
          f"Linux {platform.release()}; receiver at "
          f"{'SCHED_FIFO 20' if rt else 'normal priority (not permitted to raise it)'}, load generator at {sender}, "
          f"sleeping until {SPIN_S * 1e3:g} ms before each datagram, then spinning", flush=True)
    if args.foxglove:
        return main_foxglove(args)
    if args.runs is None:
        args.runs = 3
    all_ok = True
    for name, c in CONFIGS.items():
        if args.only and name not in args.only:
            continue
        duration = args.duration or c["duration"]
        sched = args.sched if args.sched is not None else c.get("sched")
        print(f"\n== {name}: {c['styluses']} stylus(es) x {c['imu_rate']} Hz IMU, {duration:.0f} s, {args.runs} run(s)"
              + (f", core slowed by {c['slow_tick_us']} us per tick" if c.get("slow_tick_us") else "")
              + (f", a busy process on each of {os.cpu_count()} cores, daemon scheduling {sched or 'none'}"
                 if c.get("hog") else ""), flush=True)
        rows: dict[str, list] = {"floor": [], "fusiond": []}
        paired: list = []  # per run with both sides valid: fusiond's CPU over the floor's
        for i in range(args.runs):
            session = simulate(args.seed + i, duration, c["styluses"], SimConfig(imu_rate_hz=c["imu_rate"]))
            cores = (("hold", "floor"), ("fusion", "fusiond")) if c["floor"] else (("fusion", "fusiond"),)
            run = {}
            for core in cores if i % 2 == 0 else cores[::-1]:  # the order alternates: the machine's drift on both
                # the config to both: its shell keys ([ingest], [publish]) are the floor's as much as fusiond's
                # (until session 13 the floor ran the defaults, so a coalescing or batching setting compared
                # fusiond's shell under it against a floor without it); the floor's core ignores [fusion]
                r = run_once(core[0], session, c["styluses"], args.config, c.get("slow_tick_us", 0),
                             c.get("hog", False), sched)
                rows[core[1]].append(r)
                run[core[1]] = r
                print(f"  run {i + 1} {core[1]:<8} {_fmt(r)}", flush=True)
            if c["floor"] and all(r["valid"] for r in run.values()):
                paired.append(run["fusiond"]["cpu_pct"] / run["floor"]["cpu_pct"])
        valid = {k: [r for r in v if r["valid"]] for k, v in rows.items()}
        fz, fl = valid["fusiond"], valid["floor"]
        if not fz or (c["floor"] and not fl):
            print("  INVALID: the sender fell behind by more than 1 ms at p99 in every run; nothing is reported")
            all_ok = False
            continue
        for w in dict.fromkeys(w for r in fz for w in r["warnings"]):
            print(f"  fusiond warning: {w}")
        med = {k: _median(fz, k) for k in ("lat_p50_us", "lat_p99_us", "age_p99_ms", "age_max_ms", "pub_age_p99_ms",
                                          "pub_age_max_ms", "cpu_pct",
                                          "rss_peak_mb", "startup_s", "pos_err_mm")}
        print(f"  median of {len(fz)} valid run(s): fusiond lat p50 {med['lat_p50_us']:.0f} us, p99 "
              f"{med['lat_p99_us']:.0f} us, age p99 {med['age_p99_ms']:.2f} ms, CPU {med['cpu_pct']:.1f} %, "
              f"RSS {med['rss_peak_mb']:.0f} MB, start-up {med['startup_s']:.2f} s, |dp| {med['pos_err_mm']:.3f} mm")
        checks = [(f"start-up <= 0.5 s (median {med['startup_s']:.2f})", med["startup_s"] <= 0.5),
                  (f"RSS <= 100 MB (median {med['rss_peak_mb']:.0f})", med["rss_peak_mb"] <= 100)]
        if fl:
            fm = {k: _median(fl, k) for k in ("lat_p50_us", "lat_p99_us", "cpu_pct")}
            print(f"  median of {len(fl)} valid run(s): floor   lat p50 {fm['lat_p50_us']:.0f} us, p99 "
                  f"{fm['lat_p99_us']:.0f} us, CPU {fm['cpu_pct']:.1f} %")
            print(f"  fusiond / floor: CPU {med['cpu_pct'] / fm['cpu_pct']:.2f}x, lat p50 "
                  f"{med['lat_p50_us'] / fm['lat_p50_us']:.2f}x, lat p99 {med['lat_p99_us'] / fm['lat_p99_us']:.2f}x "
                  f"(+{(med['lat_p99_us'] - fm['lat_p99_us']) / 1000:.2f} ms)")
            if paired:  # the same sessions back to back, the order alternating: less exposed to the machine's drift
                print(f"  fusiond / floor CPU run by run (both sides valid): {', '.join(f'{x:.2f}x' for x in paired)}; "
                      f"median {_spread(paired)}")
        if name == "1x200" and fl:
            checks += [(f"CPU <= 2x the floor ({med['cpu_pct'] / fm['cpu_pct']:.2f}x)", med["cpu_pct"] <= 2 * fm["cpu_pct"]),
                       (f"lat p99 <= the floor's + 0.3 ms (+{(med['lat_p99_us'] - fm['lat_p99_us']) / 1000:.2f} ms)",
                        med["lat_p99_us"] <= fm["lat_p99_us"] + 300)]
        elif name == "4x1000":
            checks += [("0 lost ticks (max {})".format(max(r["lost_ticks"] for r in fz)),
                        max(r["lost_ticks"] for r in fz) == 0),
                       (f"CPU <= 50 % (median {med['cpu_pct']:.1f})", med["cpu_pct"] <= 50),
                       (f"lat p99 <= 1.5 ms (median {med['lat_p99_us'] / 1000:.2f})", med["lat_p99_us"] <= 1500)]
        elif name == "overload":
            print(f"  age as published: p99 {med['pub_age_p99_ms']:.2f} ms, max {med['pub_age_max_ms']:.2f} ms (medians); at "
                  f"the client: p99 {med['age_p99_ms']:.2f} ms, max {med['age_max_ms']:.2f} ms")
            checks += [(f"every pose published <= 20 ms old (median of the runs' max {med['pub_age_max_ms']:.1f} ms)",
                        med["pub_age_max_ms"] <= 20),
                       ("the status says why ticks were merged", all(r["overload_reason"] for r in fz))]
        elif name == "hog":
            checks += [(f"lat p99 <= 2 ms with a hog on every core (median {med['lat_p99_us'] / 1000:.2f})",
                        med["lat_p99_us"] <= 2000)]
        for label, ok in checks:
            print(f"  {'MET    ' if ok else 'NOT MET'} {label}")
            all_ok &= ok
    return 0 if all_ok else 1


if __name__ == "__main__":
    mp.set_start_method("fork")
    raise SystemExit(main())
