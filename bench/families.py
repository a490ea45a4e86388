#!/usr/bin/env python3
"""Measured motion statistics of each simulator motion family: ``python bench/families.py``.

For each family of :data:`fusiond.sim.config.FAMILIES` (seed 1, 60 s of stylus 0 by
default) it evaluates the stylus' exact kinematics on the IMU's internal 1 kHz grid
and runs its raw MPU-6050 over them, then prints one markdown table row:

- lever arm drawn (tip -> IMU along the stylus), mm;
- tip speed, mm/s: peak and 95th percentile over all instants (pauses included);
- longest planned reach (one position segment, tremor excluded), mm;
- peak tip acceleration, m/s^2, and peak magnitude of the specific force at the IMU, m/s^2;
- tilt from vertical, deg (max);
- body angular rate, deg/s: peak and 95th percentile;
- largest accelerometer and gyro register values, in % of their int16 full scale
  (100 % would be saturation);
- share of 20 Hz stereo frames with the tip outside a camera image (occlusions off), %.

``docs/SIMULATOR.md`` "Motion families" quotes the output of the default run.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusiond.sim.config import FAMILIES, SimConfig, family_config, fixed  # noqa: E402
from fusiond.sim.imu import specific_force  # noqa: E402
from fusiond.sim.session import _Stylus  # noqa: E402

COLUMNS = ("family", "lever arm mm", "peak speed mm/s", "p95 speed mm/s", "longest reach mm",
           "peak tip accel m/s^2", "peak f at IMU m/s^2", "max tilt deg", "peak rate deg/s",
           "p95 rate deg/s", "accel reg % FS", "gyro reg % FS", "out of view %")


def family_stats(name: str, seed: int = 1, duration_s: float = 60.0) -> dict:
    """Measured statistics of one family for stylus 0 of ``seed`` over ``duration_s`` s.

    Parameters
    ----------
    name : str
        A family of :data:`FAMILIES`.
    seed : int
        Simulation seed (the same draws as ``simulate(seed, ..., config=family_config(name))``).
    duration_s : float
        Length, s.

    Returns
    -------
    dict
        One value per entry of :data:`COLUMNS` (after ``family``).
    """
    cfg = family_config(name)
    # The stereo rig's geometry does not depend on its noise / occlusion settings (drawn first).
    cfg = replace(cfg, stereo=replace(cfg.stereo, noise=False, occlusions_per_min=fixed(0.0)))
    sty = _Stylus(seed, 0, cfg)
    t = sty.phase[0] + np.arange(int(duration_s * 1000.0)) / (1000.0 * sty.iclock.rate)  # internal 1 kHz grid
    kin = sty.motion.evaluate(t)
    speed = np.linalg.norm(kin.v, axis=1)  # mm/s
    rate = np.degrees(np.linalg.norm(kin.w, axis=1))  # deg/s
    tilt = np.degrees(np.arccos(np.clip(kin.R[:, 2, 2], -1.0, 1.0)))  # angle of body z from vertical
    _, _, x0, x1 = sty.motion.pos.segments()
    f = specific_force(kin, sty.imu.r_body_m)
    a, g = sty.imu.read(kin, kin)
    t_f = sty.instants(2, np.arange(int(duration_s * cfg.stereo_rate_hz)))
    p_cam, _ = sty.stereo.measure(t_f, sty.motion.position(t_f))
    return {
        "lever arm mm": sty.imu.r_body_m[2] * 1e3,
        "peak speed mm/s": speed.max(), "p95 speed mm/s": np.percentile(speed, 95),
        "longest reach mm": float(np.linalg.norm(x1 - x0, axis=1).max()),
        "peak tip accel m/s^2": np.linalg.norm(kin.a, axis=1).max() * 1e-3,
        "peak f at IMU m/s^2": np.linalg.norm(f, axis=1).max(),
        "max tilt deg": tilt.max(), "peak rate deg/s": rate.max(), "p95 rate deg/s": np.percentile(rate, 95),
        "accel reg % FS": 100.0 * np.abs(a).max() * sty.imu.accel_lsb / 32767.0,
        "gyro reg % FS": 100.0 * np.abs(g).max() * sty.imu.gyro_lsb / 32767.0,
        "out of view %": 100.0 * np.isnan(p_cam[:, 0]).mean(),
    }


def main(argv: list[str] | None = None) -> int:
    """Print the statistics table (markdown)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1, help="simulation seed (default 1)")
    ap.add_argument("--duration", type=float, default=60.0, metavar="S", help="seconds per family (default 60)")
    args = ap.parse_args(argv)
    print(f"seed {args.seed}, {args.duration:g} s per family, stylus 0, IMU {SimConfig().imu_rate_hz:g} Hz")
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for name in FAMILIES:
        st = family_stats(name, args.seed, args.duration)
        cells = [f"{st[c]:.0f}" if st[c] >= 20 else f"{st[c]:.1f}" for c in COLUMNS[1:]]
        print(f"| {name} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
