"""Render a converted (Foxglove) MCAP headless, the way the saved layout shows it: docs/foxglove-view.png.

    fusiond simulate --out /tmp/demo.mcap --duration 10 --seed 7
    fusiond convert /tmp/demo.mcap --foxglove /tmp/demo-fox.mcap
    python tools/foxglove_snapshot.py /tmp/demo-fox.mcap docs/foxglove-view.png

Left: the 3D panel (fused tip track, stereo fixes, truth, the stylus drawn as in ``/scene`` every 0.5 s, the
workspace box's section); right: the tip position and the pose sigma over time.  Reads the file with the
``mcap`` reader and decodes each message with the schema stored in it (as Foxglove does).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mcap.reader import make_reader  # noqa: E402


def read(path: str) -> dict:
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    classes, out = {}, {}
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            if channel.message_encoding == "json":
                msg = json.loads(message.data)
            else:
                cls = classes.get(schema.id)
                if cls is None:
                    pool = descriptor_pool.DescriptorPool()
                    for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                        pool.Add(f)
                    cls = classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
                msg = cls.FromString(message.data)
            out.setdefault(channel.topic, []).append((message.log_time / 1e9, msg))
    return out


def main(src: str, dst: str, dev: int = 0) -> int:
    topics = read(src)
    pose = topics[f"/stylus/{dev}/pose"]
    t0 = pose[0][0]
    P = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in pose]) * 1e3  # mm
    T = np.array([t for t, _ in pose]) - t0
    fig = plt.figure(figsize=(12, 6))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot(P[:, 0], P[:, 1], P[:, 2], color="C0", lw=1, label="fused tip /stylus/0/pose")
    if f"/stylus/{dev}/truth" in topics:
        Q = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z]
                      for _, m in topics[f"/stylus/{dev}/truth"]]) * 1e3
        ax.plot(Q[:, 0], Q[:, 1], Q[:, 2], color="0.6", lw=2.5, alpha=0.6, label="truth")
    if f"/stylus/{dev}/stereo" in topics:
        S = np.array([[m.point.x, m.point.y, m.point.z] for _, m in topics[f"/stylus/{dev}/stereo"]]) * 1e3
        ax.scatter(S[:, 0], S[:, 1], S[:, 2], s=6, color="C3", label="stereo fixes")
    last = -1.0
    for t, scene in topics.get("/scene", []):
        if t - last < 0.5:
            continue
        last = t
        for e in scene.entities:
            for c in e.cylinders:  # the stylus: a segment along the cylinder's axis
                q = c.pose.orientation
                w, x, y, z = q.w, q.x, q.y, q.z
                axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
                centre = np.array([c.pose.position.x, c.pose.position.y, c.pose.position.z]) * 1e3
                half = axis * c.size.z * 1e3 / 2
                a, b = centre - half, centre + half
                ax.plot([a[0], b[0]], [a[1], b[1]], [a[2], b[2]], color="C1", lw=1, alpha=0.35)
    ax.plot([], [], color="C1", lw=2, label="stylus (/scene, every 0.5 s)")
    ax.set_xlabel("x east (mm)")
    ax.set_ylabel("y north (mm)")
    ax.set_zlabel("z up (mm)")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("3D panel (frame fusion)")
    ax1 = fig.add_subplot(2, 2, 2)
    for i, n in enumerate("xyz"):
        ax1.plot(T, P[:, i], lw=1, label=n)
    ax1.set_ylabel("tip (mm)")
    ax1.legend(fontsize=8, loc="upper right")
    ax1.set_title("/stylus/0/sigma.p_mm")
    ax2 = fig.add_subplot(2, 2, 4, sharex=ax1)
    sig = topics.get(f"/stylus/{dev}/sigma", [])
    ts = np.array([t for t, _ in sig]) - t0
    ax2.plot(ts, [m["ps_mm"] if m["ps_mm"] is not None else np.nan for _, m in sig], lw=1, label="ps (mm)")
    ax2.plot(ts, [m["qs_deg"] if m["qs_deg"] is not None else np.nan for _, m in sig], lw=1, label="qs (deg)")
    ax2.set_yscale("log")
    ax2.set_xlabel("time (s)")
    ax2.legend(fontsize=8, loc="upper right")
    ax2.set_title("pose sigma")
    fig.suptitle(f"fusiond in Foxglove: {Path(src).name} (rendered headless from the converted MCAP)")
    fig.tight_layout()
    fig.savefig(dst, dpi=80)
    print(f"wrote {dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
