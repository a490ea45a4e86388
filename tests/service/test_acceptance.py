"""Acceptance of the daemon: the real ``fusiond run`` subprocess on loopback, fed a paced simulated session.

Two live runs of the same two-stylus session (default randomised imperfections),
each recorded with ``--record``:

* ``clean``: the session as simulated;
* ``dirty``: the same with 10 % malformed datagrams interleaved (every rejection
  reason of the codec in turn, each a corrupted copy of a real datagram that
  claims to be its stylus's next sample, sent right after it).

Checked: a pose for every IMU sample after initialization per stylus, accuracy
against the simulator truth, the ``m`` flags against the core's cases and the fix
rates, the status document, a clean SIGTERM, replay of the recording equal to the
published poses field for field, and that the malformed datagrams are counted
exactly and change no published pose.

The models are the shipped ``models/`` once they are committed, else small
untrained cells exported here (close to holding the newest fix); the accuracy
bounds are set per model set from measured values with margin.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field

import numpy as np
import pytest

# the core imported at collection, close to the daemons' start, so the replays here run the code they ran
import fusiond.core.cells  # noqa: F401
import fusiond.core.fusion  # noqa: F401
from fusiond.protocol.codec import decode
from fusiond.protocol.limits import REASONS, ProtocolError
from fusiond.protocol.messages import M_ORI, M_POS
from helpers.live import PoseReceiver, addr_of, start_daemon, status_or_none, stop_all
from helpers.live import wait_for as _wait

pytestmark = pytest.mark.integration

DURATION_S = 4.0
STYLUSES = 2
SEED = 21
IMU_HZ, DMP_HZ, POS_HZ = 200.0, 100.0, 20.0

# Accuracy bounds of the daemon's default engine (the physics-first filter, which uses no cells, so the
# model set does not matter), over both styluses of the SEED session, live (pos mm, ori deg). Measured
# values (stylus 0 / stylus 1) in the comments (2026-12-16); the margin (~1.5x) covers pacing jitter on
# a loaded machine. Orientation is scored with the world-side offset removed only, so the DMP's body-side
# mounting (2 deg on stylus 1) stays in it.
BOUNDS = {"pos_mae_mm": 0.65,  # 0.283 / 0.420
          "pos_p99_mm": 5.0,  # 1.53 / 3.31
          "ori_mae_deg": 1.1,  # 0.177 / 0.720
          "ori_p99_deg": 1.7}  # 0.395 / 1.12
# Fused MAE / hold-newest-fix MAE, both against the truth (measured stylus 0 / stylus 1).
RATIO_TO_HOLD = {"pos": 0.85,  # 0.568 / 0.583
                 "ori": 0.95}  # 0.454 / 0.677


# ----------------------------------------------------------------------------
# a live run


@dataclass
class LiveRun:
    """What one live run produced."""

    poses: list  # protocol Pose messages in receive order
    status: dict  # status document once every datagram was handled
    status_before: dict  # status document right after start (nothing sent yet)
    sent: dict  # valid datagrams sent per stream
    shift_us: int  # daemon clock - simulated daemon clock (the pacing offset), us
    rc: int
    term_s: float  # SIGTERM -> exit, s
    stderr: str
    record: object  # path of the --record file
    imu_seqs: dict = field(default_factory=dict)  # dev -> sorted distinct IMU seqs sent


def live_run(tmp_path, model_dir, items, n_bad: int) -> LiveRun:
    """Start ``fusiond run --record``, send ``items`` at their arrival instants, collect, stop with SIGTERM."""
    status_path = str(tmp_path / "status.sock")
    rec_path = tmp_path / "live.mcap"
    proc, before = start_daemon(["--model", str(model_dir), "--record", str(rec_path)], status_path, tmp_path,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    receiver = None
    try:
        ingest, publish = addr_of(before["ingest"]), addr_of(before["publish"])
        receiver = PoseReceiver(publish)
        receiver.start()
        _wait(lambda: receiver.acks >= 1, 10, "the subscription's ack")

        sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t0 = items[0].log_time_us
        start_us = time.time_ns() // 1000
        for it in items:  # paced at real time: each sent at its simulated arrival instant
            lag = (it.log_time_us - t0 + start_us - time.time_ns() // 1000) / 1e6
            if lag > 0:
                time.sleep(lag)
            sensor.sendto(it.data, ingest)
        sensor.close()
        sent = {k: 0 for k in ("imu", "dmp", "pos")}
        imu_seqs: dict[int, set] = {}
        for it in items:
            try:
                m = decode(it.data)
            except ProtocolError:
                continue
            sent[it.stream] += 1
            if it.stream == "imu":
                imu_seqs.setdefault(m.dev, set()).add(m.seq)

        def handled():
            d = status_or_none(status_path)
            if d and all(d["sources"][k]["packets"] == sent[k] for k in sent) \
                    and sum(d["rejected"].values()) >= n_bad:
                return d
            return None

        doc = _wait(handled, 15, "every datagram handled")
        _wait(lambda: len(receiver.poses) >= doc["published"], 10, "every pose received")
        receiver.stop.set()
        receiver.join(2)
        t_term = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=15)
        term_s = time.monotonic() - t_term
        err = proc.stderr.read()
    finally:
        stop_all(proc, receiver)
    return LiveRun(poses=list(receiver.poses), status=doc, status_before=before, sent=sent,
                   shift_us=start_us - t0, rc=rc, term_s=term_s, stderr=err, record=rec_path,
                   imu_seqs={d: sorted(s) for d, s in imu_seqs.items()})


# ----------------------------------------------------------------------------
# fixtures: one session, two live runs


@pytest.fixture(scope="module")
def model_set(request, acc):
    """(model set name, directory): the shipped models once committed, else small exported cells.

    ``FUSIOND_ACCEPTANCE_MODELS=small`` forces the small cells (to check the suite without the shipped ones).
    """
    if acc.shipped_models_present() and os.environ.get("FUSIOND_ACCEPTANCE_MODELS") != "small":
        return "shipped", request.getfixturevalue("shipped_model_dir")
    return "small", request.getfixturevalue("small_model_dir")


@pytest.fixture(scope="module")
def session(acc):
    from fusiond.sim import simulate

    sess = simulate(seed=SEED, duration_s=DURATION_S, styluses=STYLUSES)
    return sess, acc.session_items(sess)


@pytest.fixture(scope="module")
def clean(tmp_path_factory, model_set, session):
    _, items = session
    return live_run(tmp_path_factory.mktemp("clean"), model_set[1], items, 0)


@pytest.fixture(scope="module")
def dirty(tmp_path_factory, model_set, session, acc):
    _, items = session
    dirty_items, injected = acc.interleave_malformed(items, fraction=0.1, seed=3)
    run = live_run(tmp_path_factory.mktemp("dirty"), model_set[1], dirty_items, sum(injected.values()))
    return run, injected


def truth_arrays(sess, dev: int):
    from fusiond.recording import decode_truth

    rows = [decode_truth(d.data) for d in sess.truth if d.dev == dev]
    return (np.array([r["ts"] for r in rows], dtype=np.int64), np.array([r["p"] for r in rows]),
            np.array([r["q"] for r in rows]))


def live_errors(run: LiveRun, sess, dev: int) -> dict:
    """Errors of a live run's poses of ``dev`` against the truth (shifted onto the run's daemon clock)."""
    from fusiond.metrics import pose_errors

    ts, p, q = truth_arrays(sess, dev)
    mine = [m for m in run.poses if m.dev == dev]
    return pose_errors(np.array([m.ts for m in mine]), np.array([m.p for m in mine]), np.array([m.q for m in mine]),
                       ts + run.shift_us, p, q)


def assert_same_fields(got, want, what: str) -> None:
    """Equal pose fields in the same order; on failure, name the first difference."""
    a, b = [fields(p) for p in got], [fields(p) for p in want]
    if a != b:
        i = next((k for k, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
        raise AssertionError(f"{what}: {len(a)} vs {len(b)} poses, first difference at {i}:\n"
                             f"  {a[i] if i < len(a) else None}\n  {b[i] if i < len(b) else None}\n"
                             "(if fusiond/core changed on disk during the run, the daemon and the replay ran "
                             "different code)")


def per_dev(poses, dev):
    return [p for p in poses if p.dev == dev]


def fields(p) -> tuple:
    """Every pose field a replay must reproduce (``lat`` and ``seq`` are the live run's own)."""
    if hasattr(p, "ts_us"):  # a PoseEstimate
        ts, ps, qs = p.ts_us, p.p_sigma_mm, p.q_sigma_deg
    else:  # a protocol Pose
        ts, ps, qs = p.ts, p.p_sigma, p.q_sigma
    return (p.dev, p.imu_seq, ts, tuple(p.p), tuple(p.q), tuple(p.ypr), int(p.m), ps, qs)


# ----------------------------------------------------------------------------
# 3. integration: coverage, accuracy, flags, status, SIGTERM


def test_each_stylus_gets_a_pose_for_every_imu_sample_after_initialization(clean):
    for dev in range(STYLUSES):
        got = [p.imu_seq for p in clean.poses if p.dev == dev]
        assert got, f"no pose for stylus {dev}"
        assert got == sorted(set(got)), "poses out of order or repeated"
        expected = [s for s in clean.imu_seqs[dev] if s >= got[0]]
        # a sample the daemon merged into the next tick because it fell behind (a loaded machine; the pose
        # carries ov, docs/PROTOCOL.md) is accounted for by that pose
        covered = {p.imu_seq - k for p in clean.poses if p.dev == dev for k in range(p.ov or 1)}
        missing = sorted(set(expected) - covered)
        assert not missing, (dev, missing[:10])
        assert len(got) > (DURATION_S - 1.0) * IMU_HZ  # initialized within the first second
        assert [p.seq for p in clean.poses if p.dev == dev] == list(range(len(got)))


def test_live_accuracy_against_the_simulator_truth_within_bounds(clean, session, model_set):
    sess, _ = session
    bounds = BOUNDS  # the filter engine: no cells, whatever the model set
    for dev in range(STYLUSES):
        e = live_errors(clean, sess, dev)
        print(f"{model_set[0]} models, stylus {dev}: pos MAE {e['pos_mae_mm']:.3f} mm p99 {e['pos_p99_mm']:.3f} mm, "
              f"ori MAE {e['ori_mae_deg']:.3f} deg p99 {e['ori_p99_deg']:.3f} deg over {e['n']} poses")
        assert e["n"] > (DURATION_S - 1.0) * IMU_HZ
        for k, bound in bounds.items():
            assert e[k] < bound, f"stylus {dev}: {k} {e[k]:.3f} >= {bound}"


def test_live_fused_poses_against_holding_the_newest_fix(clean, session, model_set):
    """Fused error / hold-newest-fix error, both against the truth, per stylus (position and orientation).

    The baseline holds, at each pose's IMU arrival, the newest stereo position and DMP
    orientation that had arrived by then (from the live recording).
    """
    from fusiond.metrics import hold_newest, pose_errors
    from fusiond.recording import load_recording
    from fusiond.replay import replay

    sess, _ = session
    rec = load_recording(clean.record)
    res = replay(clean.record, model_set[1])  # the live poses with their arrival times
    max_ratio = RATIO_TO_HOLD
    for dev in range(STYLUSES):
        mine = per_dev(res.poses, dev)
        arr = np.array([p.arrival_us for p in mine])
        ts = np.array([p.ts_us for p in mine])
        hp, vp = hold_newest(arr, rec.pos[dev]["arrival"], rec.pos[dev]["p"])
        hq, vq = hold_newest(arr, rec.dmp[dev]["arrival"], rec.dmp[dev]["q"])
        ok = vp & vq
        t_ts, t_p, t_q = truth_arrays(sess, dev)
        fused = pose_errors(ts[ok], np.array([p.p for p in mine])[ok], np.array([p.q for p in mine])[ok],
                            t_ts + clean.shift_us, t_p, t_q)
        hold = pose_errors(ts[ok], hp[ok], hq[ok], t_ts + clean.shift_us, t_p, t_q)
        rp, ro = fused["pos_mae_mm"] / hold["pos_mae_mm"], fused["ori_mae_deg"] / hold["ori_mae_deg"]
        print(f"{model_set[0]} models, stylus {dev}: position MAE {fused['pos_mae_mm']:.3f} mm vs hold "
              f"{hold['pos_mae_mm']:.3f} mm (x{rp:.3f}); orientation {fused['ori_mae_deg']:.4f} deg vs hold "
              f"{hold['ori_mae_deg']:.4f} deg (x{ro:.3f})")
        assert rp < max_ratio["pos"] and ro < max_ratio["ori"], (rp, ro)


def test_m_flags_mark_fix_ticks_as_the_cases_count_them_at_the_fix_rates(clean):
    for dev in range(STYLUSES):
        mine = per_dev(clean.poses, dev)
        st = clean.status["styluses"][str(dev)]
        cases, applied = st["cases"], st["applied"]
        n_pos = sum(1 for p in mine if p.m & M_POS)
        n_ori = sum(1 for p in mine if p.m & M_ORI)
        span_s = (mine[-1].ts - mine[0].ts) / 1e6
        print(f"stylus {dev}: M_POS on {n_pos} poses ({n_pos / span_s:.1f} Hz), cases {cases}, applied {applied}; "
              f"M_ORI on {n_ori} ({n_ori / span_s:.1f} Hz)")
        # the status counts the published poses by the flags they carry (late fixes where they took effect)
        assert sum(cases.values()) == len(mine)
        assert cases["pos_fix"] + cases["both"] == n_pos and cases["ori_fix"] + cases["both"] == n_ori
        assert mine[0].m == M_POS | M_ORI  # the initial pose is set from measurements
        # a flag per pose that follows one or more fixes taking effect (+1: the initial pose)
        assert n_pos <= applied["pos"] + 1 and n_ori <= applied["ori"] + 1
        drops = st["drops"]
        # about one flag per fix that arrived (fixes lost on the link, occluded or duplicated carry none)
        assert n_pos == pytest.approx(POS_HZ * span_s, rel=0.3)
        assert n_ori == pytest.approx(DMP_HZ * span_s, rel=0.2)
        assert n_pos <= clean.status["styluses"][str(dev)]["packets"]["pos"] - drops["pos_nil"]


def test_m_flags_are_set_exactly_on_poses_whose_tick_took_a_fix(clean, model_set):
    """Per pose, against the core's own counters: drive the core over the live recording datagram by datagram.

    The core's definition: bit 1 (2) is set on a pose when a stereo (DMP) fix took effect since
    the previous pose (status ``applied``: taken at its tick, or placed at its instant by a rewind
    that reached the present).
    """
    from fusiond.core.cells import load_cells
    from fusiond.core.fusion import Fusion
    from fusiond.recording import read_datagrams, read_metadata
    from fusiond.replay import fusion_config_from_metadata

    fusion = Fusion(fusion_config_from_metadata(read_metadata(clean.record)), load_cells(model_set[1]))

    def counters(dev):
        st = fusion.tracker(dev).status(0)
        return (st["applied"]["pos"], st["applied"]["ori"])

    prev = {dev: (0, 0) for dev in range(STYLUSES)}
    out = []
    for d in read_datagrams(clean.record, ("imu", "dmp", "pos")):
        msg = decode(d.data)
        for pose in fusion.ingest(msg, d.log_time_us):
            now = counters(pose.dev)
            delta = [a - b for a, b in zip(now, prev[pose.dev])]
            prev[pose.dev] = now
            out.append((pose, delta))
        fusion.settle()  # deferred fix work runs after the poses, as the daemon does after publishing
    for dev in range(STYLUSES):
        mine = [(p, dl) for p, dl in out if p.dev == dev]
        assert_same_fields([p for p, _ in mine], per_dev(clean.poses, dev), f"stylus {dev} core vs live")
        first, rest = mine[0], mine[1:]
        assert first[0].m == M_POS | M_ORI  # the initial pose is set from measurements
        for bit, k in ((M_POS, 0), (M_ORI, 1)):
            for p, dl in rest:
                assert bool(p.m & bit) == (dl[k] > 0), f"stylus {dev} seq {p.imu_seq}: m={p.m}, applied {dl}"
        st = clean.status["styluses"][str(dev)]
        assert fusion.tracker(dev).status(0)["cases"] == st["cases"]  # the live status counted the same ticks
        assert fusion.tracker(dev).status(0)["applied"] == st["applied"]


def test_status_document_has_the_required_keys(clean):
    for doc in (clean.status_before, clean.status):
        for key in ("state", "uptime_s", "ticks", "published", "subscribers", "sources", "rejected",
                    "tick_latency_us", "model"):
            assert key in doc, key
        assert set(doc["sources"]) == {"imu", "dmp", "pos"}
        for src in doc["sources"].values():
            assert {"packets", "rate_hz", "last_age_ms"} <= set(src)
        assert {"p50", "p99", "max"} <= set(doc["tick_latency_us"])
        assert doc["model"]["name"] and len(doc["model"]["sha256"]) == 64
        assert set(REASONS) <= set(doc["rejected"])
    assert clean.status_before["state"] == "initializing" and clean.status_before["ticks"] == 0
    doc = clean.status
    assert doc["state"] in ("tracking", "degraded")  # degraded once the streams have stopped
    assert doc["ticks"] == doc["published"] == len(clean.poses)
    assert doc["subscribers"] == 1
    assert all(doc["sources"][k]["packets"] == clean.sent[k] for k in clean.sent)
    assert not any(doc["rejected"].values())
    assert set(doc["styluses"]) == {str(d) for d in range(STYLUSES)}


def test_sigterm_exits_0_within_1_s(clean):
    print(f"SIGTERM -> exit {clean.rc} in {clean.term_s:.3f} s")
    assert clean.rc == 0, clean.stderr
    assert clean.term_s < 1.0  # the acceptance criterion itself (recorder flush included)


# ----------------------------------------------------------------------------
# 5. replay determinism, every field


def test_replay_of_the_live_recording_gives_every_published_pose_field_for_field(clean, model_set):
    from fusiond.recording import load_recording
    from fusiond.replay import replay

    res = replay(clean.record, model_set[1])
    for dev in range(STYLUSES):
        # values and order: dev, imu_seq, ts, p, q, ypr, m
        assert_same_fields(per_dev(res.poses, dev), per_dev(clean.poses, dev), f"stylus {dev} replay vs live")
    # the recorded pose channel holds what was sent, in the order it was sent
    rec = load_recording(clean.record)
    for dev in range(STYLUSES):
        live = per_dev(clean.poses, dev)
        r = rec.pose[dev]
        np.testing.assert_array_equal(r["seq"], [p.seq for p in live])
        np.testing.assert_array_equal(r["lat"], [p.lat for p in live])
        np.testing.assert_array_equal(r["ypr"], [p.ypr for p in live])
    # across styluses too: the daemon publishes a batch in one-by-one order, so the whole
    # stream, interleaving included, is the replay's
    assert [fields(p) for p in res.poses] == [fields(p) for p in clean.poses]


# ----------------------------------------------------------------------------
# 2. live: 10 % malformed datagrams


def test_live_daemon_counts_each_malformed_reason_exactly_as_injected(dirty):
    run, injected = dirty
    assert min(injected.values()) > 0
    assert {k: run.status["rejected"][k] for k in REASONS} == injected
    others = {k: v for k, v in run.status["rejected"].items() if k not in REASONS and v}
    assert not others, others
    assert run.rc == 0, run.stderr


def test_live_malformed_datagrams_change_no_published_pose(dirty, model_set, tmp_path, acc):
    """The live poses equal, bit for bit, a replay of the same arrivals with the malformed datagrams removed."""
    from fusiond.recording import read_datagrams
    from fusiond.replay import replay

    run, injected = dirty
    recorded = list(read_datagrams(run.record, ("imu", "dmp", "pos")))

    def valid(d) -> bool:
        try:
            decode(d.data)
            return True
        except ProtocolError:
            return False

    kept = [d for d in recorded if valid(d)]
    assert len(recorded) - len(kept) == sum(injected.values())  # every malformed one was recorded
    stripped = acc.write_items(tmp_path / "stripped.mcap", kept)
    res = replay(stripped, model_set[1])
    for dev in range(STYLUSES):
        assert_same_fields(per_dev(res.poses, dev), per_dev(run.poses, dev), f"stylus {dev} stripped replay vs live")


def test_live_coverage_and_accuracy_unchanged_by_malformed_datagrams(clean, dirty, session):
    sess, _ = session
    run, _ = dirty
    for dev in range(STYLUSES):
        a, b = per_dev(clean.poses, dev), per_dev(run.poses, dev)
        # coverage: both runs account for every IMU sample after initialization (same count up to the init
        # tick), with a pose of its own or merged into the next one's (ov) where the daemon fell behind
        for r, mine in ((clean, a), (run, b)):
            covered = {p.imu_seq - k for p in mine for k in range(p.ov or 1)}
            assert {s for s in r.imu_seqs[dev] if s >= mine[0].imu_seq} <= covered
        na, nb = sum(p.ov or 1 for p in a), sum(p.ov or 1 for p in b)
        assert abs(na - nb) <= 10, (na, nb)
        ea, eb = live_errors(clean, sess, dev), live_errors(run, sess, dev)
        print(f"stylus {dev}: clean pos MAE {ea['pos_mae_mm']:.3f} mm ori {ea['ori_mae_deg']:.3f} deg; "
              f"with 10 % malformed pos MAE {eb['pos_mae_mm']:.3f} mm ori {eb['ori_mae_deg']:.3f} deg")
        # within the noise of two live runs (arrival jitter only)
        assert eb["pos_mae_mm"] == pytest.approx(ea["pos_mae_mm"], rel=0.15, abs=0.05)
        assert eb["ori_mae_deg"] == pytest.approx(ea["ori_mae_deg"], rel=0.15, abs=0.05)
