"""Sessions: every stylus' controllers, generated chunk by chunk, merged in arrival order.

One stylus = one trajectory (:mod:`fusiond.sim.motion`), one inertial controller
(raw MPU-6050 :mod:`fusiond.sim.imu` + DMP :mod:`fusiond.sim.dmp`, one clock and one
LAN link) and one visual controller (:mod:`fusiond.sim.stereo`, its own clock and
link).  Each component draws from its own random generator, seeded from
``(seed, dev, component)``, so a stylus' data do not depend on how many others there
are, and a shorter session is a prefix of a longer one with the same seed.

Generation goes in chunks of ``config.chunk_s`` of each stream's samples; a datagram
is released once no later sample can arrive before it (every arrival is after its
sampling instant), so memory stays bounded and the stream can be endless.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterator

import msgpack
import numpy as np

from fusiond.protocol.codec import encode
from fusiond.protocol.messages import Dmp, Imu, Pos
from fusiond.sim.clocks import ControllerClock, Link
from fusiond.sim.config import SimConfig
from fusiond.sim.dmp import Dmp as DmpModel
from fusiond.sim.imu import INTERNAL_HZ, Mpu6050
from fusiond.sim.motion import StylusMotion
from fusiond.sim.stereo import StereoRig

DEFAULT_T0_US = 1_700_000_000_000_000
STREAMS = ("imu", "dmp", "pos", "truth")
_RANK = {s: i for i, s in enumerate(STREAMS)}
_U32 = 2**32
_truth_packer = msgpack.Packer(use_bin_type=True)


@dataclass(frozen=True, slots=True)
class SimDatagram:
    """One simulated datagram.

    Attributes
    ----------
    arrival_us : int
        Arrival at the daemon, daemon clock (UNIX epoch us); for truth, equal to ``ts``.
    stream : str
        ``"imu"``, ``"dmp"``, ``"pos"`` or ``"truth"``.
    dev : int
        Stylus id.
    ts : int
        The message's ``ts`` (sender clock, us); for truth, the true sampling instant on
        the daemon clock.
    data : bytes
        The exact datagram (:func:`fusiond.protocol.codec.encode`), or the truth record.
    """

    arrival_us: int
    stream: str
    dev: int
    ts: int
    data: bytes


@dataclass
class SimSession:
    """A finite simulated session.

    Attributes
    ----------
    datagrams : list of SimDatagram
        imu / dmp / pos datagrams, sorted by ``arrival_us``.
    truth : list of SimDatagram
        Truth records, sorted by ``ts``.
    params : list of dict
        Parameters drawn per stylus (index = dev), JSON-friendly.
    config : SimConfig
        The configuration.
    seed, duration_s, styluses, t0_us
        The call's arguments.
    counts : dict
        Datagrams per stream (duplicates included), and truth records.
    """

    datagrams: list[SimDatagram]
    truth: list[SimDatagram]
    params: list[dict]
    config: SimConfig
    seed: int = 0
    duration_s: float = 0.0
    styluses: int = 1
    t0_us: int = DEFAULT_T0_US
    counts: dict = field(default_factory=dict)


def encode_truth(dev: int, ts: int, imu_seq: int, p, q, v, w) -> bytes:
    """A truth record, keys in the order of the agreed interface.

    The interface names both the version (``"v": 1``) and the velocity (``"v": [..]``)
    ``"v"``; the map is packed with both, in that order (MessagePack allows repeated
    keys; Python's decoder keeps the last, the velocity), and the velocity once more
    under the unambiguous optional key ``"vel"``.
    """
    return _truth_packer.pack_map_pairs((
        ("v", 1), ("t", "truth"), ("dev", dev), ("ts", ts), ("imu_seq", imu_seq),
        ("p", p), ("q", q), ("v", v), ("w", w), ("vel", v)))


class _Stylus:
    """All simulated hardware of one stylus."""

    def __init__(self, seed: int, dev: int, cfg: SimConfig) -> None:
        self.dev, self.cfg = dev, cfg
        rz = cfg.randomize
        rngs = [np.random.default_rng([seed, dev, k]) for k in range(9)]
        self.motion = StylusMotion(rngs[0], cfg.motion, cfg.workspace, rz)
        self.imu = Mpu6050(cfg.imu, cfg.imu_rate_hz, rngs[1], rz)
        self.dmp = DmpModel(cfg.dmp, rngs[2], rz)
        self.stereo = StereoRig(cfg.stereo, cfg.workspace, rngs[3], rz)
        self.iclock = ControllerClock(cfg.inertial_clock, rngs[4], rz)
        self.vclock = ControllerClock(cfg.visual_clock, rngs[5], rz)
        self.inet = Link(cfg.inertial_net, rngs[6], rz)
        self.vnet = Link(cfg.visual_net, rngs[7], rz)
        ph = rngs[8]
        self.phase = (ph.uniform(0, 1 / cfg.imu_rate_hz), ph.uniform(0, 1 / cfg.dmp_rate_hz),
                      ph.uniform(0, 1 / cfg.stereo_rate_hz))  # first sample instants, s
        self.per_chunk = tuple(int(round(r * cfg.chunk_s)) for r in
                               (cfg.imu_rate_hz, cfg.dmp_rate_hz, cfg.stereo_rate_hz))
        boot_s = (self.iclock.boot_us * 1e-6, self.iclock.boot_us * 1e-6, self.vclock.boot_us * 1e-6)
        # seq as if counted since the controller's boot
        self.seq0 = tuple(int(b * r) % _U32 for b, r in zip(boot_s, (cfg.imu_rate_hz, cfg.dmp_rate_hz,
                                                                     cfg.stereo_rate_hz)))
        self.params = {"dev": dev, "motion": self.motion.params, "imu": self.imu.params, "dmp": self.dmp.params,
                       "stereo": self.stereo.params, "inertial_clock": self.iclock.params,
                       "visual_clock": self.vclock.params, "inertial_net": self.inet.params,
                       "visual_net": self.vnet.params,
                       "first_sample_s": {"imu": self.phase[0], "dmp": self.phase[1], "pos": self.phase[2]},
                       "seq0": {"imu": self.seq0[0], "dmp": self.seq0[1], "pos": self.seq0[2]}}

    def instants(self, stream: int, idx: np.ndarray) -> np.ndarray:
        """True instants (s since t0) of samples ``idx`` of stream 0 imu, 1 dmp, 2 pos."""
        rate = (self.cfg.imu_rate_hz, self.cfg.dmp_rate_hz, self.cfg.stereo_rate_hz)[stream]
        clk = self.vclock if stream == 2 else self.iclock
        return self.phase[stream] + idx / (rate * clk.rate)  # a period of 1/rate on the controller's clock

    def seq(self, stream: int, idx: np.ndarray) -> np.ndarray:
        """The seq of samples ``idx`` of stream 0 imu, 1 dmp, 2 pos (restarted by a reboot, ``restart_seq``)."""
        clk = self.vclock if stream == 2 else self.iclock
        first = 0
        if clk.restart_at is not None:
            rate = (self.cfg.imu_rate_hz, self.cfg.dmp_rate_hz, self.cfg.stereo_rate_hz)[stream]
            first = max(0, int(math.ceil((clk.restart_at - self.phase[stream]) * rate * clk.rate)) - 1)
            while self.instants(stream, np.array([first]))[0] < clk.restart_at:  # the first at or after it
                first += 1
        return clk.seq(self.seq0[stream], idx, first)

    def next_instant(self, chunk: int) -> float:
        """Earliest true instant (s) of any sample of chunks >= ``chunk``."""
        return min(float(self.instants(s, np.array([chunk * self.per_chunk[s]]))[0]) for s in range(3))

    def chunk(self, c: int, t0_us: int, end_s: float | None) -> list[tuple]:
        """Datagrams of chunk ``c`` as sortable tuples ``(arrival_us, rank, dev, sub, SimDatagram)``."""
        out: list[tuple] = []
        dev = self.dev
        K, N, F = self.per_chunk
        # ---- raw IMU + truth
        k = np.arange(c * K, (c + 1) * K)
        t_out = self.instants(0, k)
        D = self.imu.decim
        j = np.arange(c * K * D, (c + 1) * K * D)
        t_grid = self.phase[0] + j / (INTERNAL_HZ * self.iclock.rate)
        da, dg = self.imu.pure_delays
        kin_a = self.motion.evaluate(t_grid - da)
        kin_g = kin_a if dg == da else self.motion.evaluate(t_grid - dg)
        a, g = self.imu.read(kin_a, kin_g)
        tr = kin_a if (da == 0.0 and D == 1) else self.motion.evaluate(t_out)
        ts = self.iclock.read(t_out + self.imu.stamp_jitter(K))
        t_tx = t_out + self.inet.imu_proc_s + self.inet.proc_jitter(K)
        tx = np.maximum(self.iclock.read(t_tx), ts)
        arr, kept, dup = self.inet.deliver(t_tx, "imu")
        seq = self.seq(0, k)
        sel = np.ones(K, bool) if end_s is None else t_out < end_s
        sends = self.iclock.sends(t_out)
        truth_ts = t0_us + np.rint(t_out * 1e6).astype(np.int64)
        self._emit(out, "imu", dev, sel & sends, kept, arr, dup, t0_us, ts,
                   lambda i, L: encode(Imu(dev, L[0][i], L[1][i], tuple(L[2][i]), tuple(L[3][i]), L[4][i])),
                   (seq.tolist(), ts.tolist(), a.tolist(), g.tolist(), tx.tolist()))
        tl = (truth_ts.tolist(), seq.tolist(), tr.p.tolist(), tr.q.tolist(), tr.v.tolist(), tr.w.tolist())
        for i in np.flatnonzero(sel).tolist():
            tsi = tl[0][i]
            out.append((tsi, 3, dev, 0, SimDatagram(tsi, "truth", dev, tsi, encode_truth(
                dev, tsi, tl[1][i], tl[2][i], tl[3][i], tl[4][i], tl[5][i]))))
        # ---- DMP
        n = np.arange(c * N, (c + 1) * N)
        t_d = self.instants(1, n)
        q = self.dmp.read(t_d, self.motion.orientation(t_d - self.dmp.latency_s))
        ts = self.iclock.read(t_d)
        t_tx = t_d + self.dmp.read_delay_s + self.inet.proc_jitter(N)
        tx = np.maximum(self.iclock.read(t_tx), ts)
        arr, kept, dup = self.inet.deliver(t_tx, "dmp")
        seq = self.seq(1, n)
        sel = (np.ones(N, bool) if end_s is None else t_d < end_s) & self.iclock.sends(t_d)
        self._emit(out, "dmp", dev, sel, kept, arr, dup, t0_us, ts,
                   lambda i, L: encode(Dmp(dev, L[0][i], L[1][i], tuple(L[2][i]), L[3][i])),
                   (seq.tolist(), ts.tolist(), q.tolist(), tx.tolist()))
        # ---- stereo
        fi = np.arange(c * F, (c + 1) * F)
        t_f = self.instants(2, fi)
        p, e = self.stereo.measure(t_f, self.motion.position(t_f))
        ts = self.vclock.read(t_f)
        t_tx = t_f + self.stereo.latencies(F)
        tx = np.maximum(self.vclock.read(t_tx), ts)
        arr, kept, dup = self.vnet.deliver(t_tx, "pos")
        seq = self.seq(2, fi)
        sel = (np.ones(F, bool) if end_s is None else t_f < end_s) & self.vclock.sends(t_f)
        seen = ~np.isnan(p[:, 0])
        markers = self.cfg.stereo.markers
        pl = [tuple(r) if s else None for r, s in zip(p.tolist(), seen.tolist())]
        el = [x if s else None for x, s in zip(e.tolist(), seen.tolist())]
        nl = [markers if s else 0 for s in seen.tolist()]
        self._emit(out, "pos", dev, sel, kept, arr, dup, t0_us, ts,
                   lambda i, L: encode(Pos(dev, L[0][i], L[1][i], L[2][i], L[3][i], L[4][i], L[5][i])),
                   (seq.tolist(), ts.tolist(), pl, tx.tolist(), el, nl))
        self.motion.trim(min(t_grid[0] - max(da, dg), t_d[0] - self.dmp.latency_s, t_f[0]) - 1.0)
        return out

    @staticmethod
    def _emit(out, stream, dev, sel, kept, arr, dup, t0_us, ts, make, lists) -> None:
        """Append the kept, in-session datagrams of one stream (and their duplicates) to ``out``."""
        rank = _RANK[stream]
        arr_us = (t0_us + np.rint(arr * 1e6).astype(np.int64)).tolist()
        dup_ok = ~np.isnan(dup)
        dup_us = (t0_us + np.rint(np.where(dup_ok, dup, 0.0) * 1e6).astype(np.int64)).tolist()
        tsl = ts.tolist()
        for i in np.flatnonzero(sel & kept).tolist():
            data = make(i, lists)
            out.append((arr_us[i], rank, dev, 0, SimDatagram(arr_us[i], stream, dev, tsl[i], data)))
            if dup_ok[i]:
                out.append((dup_us[i], rank, dev, 1, SimDatagram(dup_us[i], stream, dev, tsl[i], data)))


class _Generator:
    """Chunked generation for all styluses; iterate :meth:`datagrams`."""

    def __init__(self, seed: int, styluses: int, config: SimConfig, t0_us: int, duration_s: float | None) -> None:
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        if not 1 <= styluses <= 256:
            raise ValueError(f"styluses must be in 1..256 (dev ids 0..255), got {styluses}")
        if duration_s is not None and not duration_s > 0:
            raise ValueError(f"duration_s must be > 0 (or None for endless), got {duration_s}")
        if not isinstance(config, SimConfig):
            raise TypeError(f"config must be a SimConfig, got {type(config).__name__}")
        self.seed, self.config, self.t0_us, self.duration_s = int(seed), config, int(t0_us), duration_s
        self.styluses = [_Stylus(int(seed), d, config) for d in range(styluses)]
        self.params = [s.params for s in self.styluses]
        self.chunks_done = 0

    def datagrams(self) -> Iterator[SimDatagram]:
        pending: list[tuple] = []
        c = 0
        end = self.duration_s
        key = lambda r: r[:4]  # noqa: E731  (arrival, rank, dev, copy) then generation order
        while True:
            for s in self.styluses:
                pending.extend(s.chunk(c, self.t0_us, end))
            c += 1
            self.chunks_done = c
            bound = min(s.next_instant(c) for s in self.styluses)
            pending.sort(key=key)
            if end is not None and bound >= end:
                for r in pending:
                    yield r[4]
                return
            bound_us = self.t0_us + math.floor(bound * 1e6)
            cut = 0
            while cut < len(pending) and pending[cut][0] < bound_us:
                cut += 1
            for r in pending[:cut]:
                yield r[4]
            del pending[:cut]


def iter_datagrams(seed: int, styluses: int = 1, config: SimConfig = SimConfig(), t0_us: int = DEFAULT_T0_US,
                   duration_s: float | None = None) -> Iterator[SimDatagram]:
    """Simulated datagrams (imu, dmp, pos and truth) in arrival order, generated in chunks.

    Parameters
    ----------
    seed : int
        Non-negative seed; the same seed gives byte-identical datagrams.
    styluses : int
        Number of styluses (dev ids 0 .. styluses - 1).
    config : SimConfig
        Configuration.
    t0_us : int
        Session start on the daemon clock (UNIX epoch us).
    duration_s : float or None
        Session length, s (samples taken before ``t0 + duration``); None runs forever.

    Yields
    ------
    SimDatagram
        In ``arrival_us`` order (ties: imu, dmp, pos, truth; then dev).
    """
    return _Generator(seed, styluses, config, t0_us, duration_s).datagrams()


def simulate(seed: int, duration_s: float, styluses: int = 1, config: SimConfig = SimConfig(),
             t0_us: int = DEFAULT_T0_US, progress: bool = False) -> SimSession:
    """A whole simulated session in memory (deterministic for a seed).

    Parameters
    ----------
    seed, styluses, config, t0_us
        As :func:`iter_datagrams`.
    duration_s : float
        Session length, s.
    progress : bool
        Show a tqdm progress bar (simulated seconds).

    Returns
    -------
    SimSession
    """
    gen = _Generator(seed, styluses, config, t0_us, duration_s)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=round(duration_s, 3), unit="sim s", desc="simulate")
    sensors: list[SimDatagram] = []
    truth: list[SimDatagram] = []
    done = 0
    for d in gen.datagrams():
        (truth if d.stream == "truth" else sensors).append(d)
        if bar is not None and gen.chunks_done != done:
            bar.update(min(duration_s, gen.chunks_done * config.chunk_s) - min(duration_s, done * config.chunk_s))
            done = gen.chunks_done
    if bar is not None:
        bar.close()
    truth.sort(key=lambda d: (d.ts, d.dev))
    counts = {s: 0 for s in STREAMS}
    for d in sensors:
        counts[d.stream] += 1
    counts["truth"] = len(truth)
    return SimSession(datagrams=sensors, truth=truth, params=gen.params, config=config, seed=int(seed),
                      duration_s=float(duration_s), styluses=styluses, t0_us=int(t0_us), counts=counts)
