"""``fusiond convert REC.mcap --foxglove OUT.mcap``: a recording with Foxglove's well-known schemas.

The raw-datagram recording (``fusiond run --record``, ``fusiond simulate --out``) stays the source of
truth; the output holds the same data as Foxglove messages (topics in :mod:`fusiond.foxglove_log`),
so it opens in Foxglove (3D panel: frame ``fusion``; plots of ``/stylus/N/sigma``):

- the fused poses the daemon published (the recording's ``pose`` topic), or, when it has none (a
  simulated session), the poses ``fusiond replay`` computes from its sensor datagrams;
- every stereo fix and DMP orientation at its arrival; the truth where the recording has it;
- a ``/scene`` at 20 Hz of log time: the workspace box (the recording's decode limits) and the styluses.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import msgpack

SCENE_PERIOD_US = 50_000  # the scene at 20 Hz of log time


def _events(path: Path, poses=None, limits=None):
    """``(log_us, order, kind, args)`` of everything the output holds, from the recording (and ``poses``)."""
    from fusiond.protocol.codec import decode
    from fusiond.protocol.limits import DEFAULT_LIMITS, ProtocolError
    from fusiond.protocol.messages import Dmp, Pos, Pose
    from fusiond.recording import read_datagrams

    limits = limits or DEFAULT_LIMITS
    out = []
    has_pose = False
    for i, d in enumerate(read_datagrams(path)):
        if d.stream == "truth":
            try:
                t = msgpack.unpackb(d.data, raw=False, strict_map_key=False)
                out.append((d.log_time_us, i, "truth", (int(t["dev"]), int(t["ts"]), t["p"], t["q"])))
            except Exception:
                continue
            continue
        try:
            msg = decode(d.data, limits)
        except ProtocolError:
            continue
        tm = type(msg)
        if tm is Pos and msg.p is not None:
            out.append((d.log_time_us, i, "stereo", (msg.dev, msg.ts, msg.p)))
        elif tm is Dmp:
            out.append((d.log_time_us, i, "dmp", (msg.dev, msg.ts, msg.q)))
        elif tm is Pose:
            has_pose = True
            out.append((d.log_time_us, i, "pose", (msg.dev, msg.ts, msg.p, msg.q, msg.p_sigma, msg.q_sigma, msg.m,
                                                 msg.lat)))
    if poses is not None and not has_pose:
        n = len(out)
        for j, pe in enumerate(poses):
            out.append((pe.arrival_us, n + j, "pose", (pe.dev, pe.ts_us, pe.p, pe.q, pe.p_sigma_mm, pe.q_sigma_deg,
                                                      pe.m, None)))
    out.sort(key=lambda e: (e[0], e[1]))
    return out, has_pose


def write_foxglove(out_path, events, workspace_mm=None, cameras_mm=()) -> dict:
    """Write ``events`` (from :func:`_events`) as Foxglove messages to the MCAP file ``out_path``.

    Returns the message count per topic.
    """
    import foxglove

    from fusiond.foxglove_log import FoxgloveLog

    ctx = foxglove.Context()
    writer = foxglove.open_mcap(str(out_path), allow_overwrite=True, context=ctx)
    log = FoxgloveLog(ctx, workspace_mm, cameras_mm)
    next_scene = None
    try:
        for log_us, _, kind, a in events:
            if kind == "pose":
                dev, ts, p, q, ps, qs, m, lat = a
                log.pose(dev, ts, p, q, ps, qs, m, lat, log_us)
                if next_scene is None or log_us >= next_scene:
                    log.scene(ts, log_us)
                    next_scene = log_us + SCENE_PERIOD_US
            elif kind == "stereo":
                log.stereo(a[0], a[1], a[2], log_us)
            elif kind == "dmp":
                log.dmp(a[0], a[1], a[2], log_us)
            elif kind == "truth":
                log.truth(a[0], a[1], a[2], a[3], log_us)
        if next_scene is None and workspace_mm is not None and events:  # no pose at all: the box alone
            log.scene(events[0][0], events[0][0])
    finally:
        log.close()
        writer.close()
    return dict(log.counts)


def convert(path, out_path, poses=None) -> dict:
    """Convert the recording ``path`` to a Foxglove MCAP at ``out_path``; the count per topic.

    ``poses`` (PoseEstimates) are used when the recording has no ``pose`` topic; None: replay it.
    """
    from fusiond.recording import read_metadata
    from fusiond.replay import limits_from_metadata

    path = Path(path)
    limits = limits_from_metadata(read_metadata(path))
    events, has_pose = _events(path, None, limits)
    if not has_pose:
        if poses is None:
            from fusiond.replay import replay

            poses = replay(path).poses
        events, _ = _events(path, poses, limits)
    return write_foxglove(out_path, events, (limits.workspace_min, limits.workspace_max))


def write_foxglove_poses(out_path, poses, limits=None) -> dict:
    """The fused track alone (``fusiond replay --out X.mcap --foxglove``), with the scene."""
    from fusiond.protocol.limits import DEFAULT_LIMITS

    limits = limits or DEFAULT_LIMITS
    events = sorted(((pe.arrival_us, i, "pose", (pe.dev, pe.ts_us, pe.p, pe.q, pe.p_sigma_mm, pe.q_sigma_deg,
                                                  pe.m, None)) for i, pe in enumerate(poses)),
                    key=lambda e: (e[0], e[1]))
    return write_foxglove(out_path, events, (limits.workspace_min, limits.workspace_max))


# ----------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``fusiond convert``."""
    parser.add_argument("recording", help="MCAP recording of raw datagrams (fusiond run --record, simulate --out)")
    parser.add_argument("--foxglove", required=True, metavar="OUT.mcap",
                        help="write the data with Foxglove's well-known schemas to this MCAP file")


def main(args: argparse.Namespace) -> int:
    """Run ``fusiond convert``; 0 ok, 2 bad input."""
    out = Path(args.foxglove)
    if out.suffix != ".mcap" or not out.parent.is_dir():
        print(f"fusiond convert: --foxglove {out}: an .mcap file name in an existing directory", file=sys.stderr)
        return 2
    if out.resolve() == Path(args.recording).resolve():
        print("fusiond convert: the output would overwrite the recording", file=sys.stderr)
        return 2
    try:
        import foxglove  # noqa: F401
    except ImportError:
        print("fusiond convert: needs the Foxglove SDK: pip install -e '.[foxglove]'", file=sys.stderr)
        return 2
    from fusiond.recording_cli import open_recording

    info = open_recording(args.recording, "convert")
    if info is None:
        from fusiond.recording import EXIT_BAD_RECORDING

        return EXIT_BAD_RECORDING
    counts = convert(info.path, out)
    print(f"{args.recording} -> {out}: " + ", ".join(f"{t} {n}" for t, n in sorted(counts.items())))
    return 0
