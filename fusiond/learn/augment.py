"""Symmetry augmentation of the orientation cell's training windows (``TrainConfig.augment``).

The mirror
----------
Reflect the whole motion across the vertical east-up plane of the ENU frame (north -> -north) and the stylus'
body frame across its own x-z plane (body y -> -body y): with ``S = diag(1, -1, 1)`` the orientation
``R`` (body -> ENU) becomes ``R' = S R S``, again a proper rotation, and the trajectory ``p' = S p``.
Gravity (along ENU up) lies in the mirror plane, so the mirrored motion is as physically valid as the original;
only the handedness of the path changes (a left turn becomes a right turn).  Per IMU sample:

- specific force ``a`` (a true vector, body frame): ``a' = R'^T S f = S a``: ``(a_x, -a_y, a_z)``;
- angular rate ``g`` (a pseudo-vector): ``[g']_x = R'^T dR'/dt = S [g]_x S = [det(S) S g]_x``, so
  ``g' = -S g``: ``(-g_x, g_y, -g_z)``;
- the ENU up axis seen in the body (``ag_up``'s ``up = R^T e_z``): ``up' = S R^T S e_z = S up``:
  ``(up_x, -up_y, up_z)``;
- the orientation quaternion (wxyz): ``R(u, alpha)`` -> ``R(-S u, alpha)``: ``(w, -x, y, -z)``;
- the labels, intrinsic Z-Y'-X'' ``[yaw, pitch, roll]``: ``S Rz(psi) S = Rz(-psi)``, ``S Ry(theta) S =
  Ry(theta)``, ``S Rx(phi) S = Rx(-phi)``, so ``R' = Rz(-psi) Ry(theta) Rx(-phi)``: ``(-yaw, pitch, -roll)``,
  exactly (no small-angle step), and the n-step increments alike: ``(-dyaw, dpitch, -droll)``.

``tests/learn/test_augment.py`` checks all of this numerically against an independently mirrored trajectory.
The label is the DMP's orientation, not the truth; the mirror is exact for it as far as the DMP's own fusion
treats left and right alike (it fuses gyro and accelerometer, both mirrored consistently).

Rotating the motion about the vertical instead (yaw) changes nothing the orientation cell sees: ``ag_up`` is
body-frame only and the yaw increment is invariant, so that augmentation would be the identity.
"""

from __future__ import annotations

import numpy as np

AUGMENTS = ("none", "mirror")

#: per-feature sign of the mirror, per layout the orientation cell can use
_FEATURE_SIGNS = {
    "ag": (1, -1, 1, -1, 1, -1),
    "ag_up": (1, -1, 1, -1, 1, -1, 1, -1, 1),
}
#: the mirror of [yaw, pitch, roll] (and of their increments)
LABEL_SIGNS = (-1, 1, -1)
#: the mirror of a wxyz quaternion (body -> ENU)
QUAT_SIGNS = (1, -1, 1, -1)
#: the mirror of raw [a, g] IMU rows
IMU_SIGNS = (1, -1, 1, -1, 1, -1)


def feature_signs(layout: str) -> np.ndarray:
    """The mirror of ``layout``'s feature rows as a per-column sign (float32 [F])."""
    if layout not in _FEATURE_SIGNS:
        raise ValueError(f"no mirror for feature layout {layout!r} (orientation layouts only: {sorted(_FEATURE_SIGNS)})")
    return np.asarray(_FEATURE_SIGNS[layout], dtype=np.float32)


def mirror_features(layout: str, x):
    """Mirrored feature rows ``x [..., F]`` (numpy or torch; physical units, not normalised)."""
    s = feature_signs(layout)
    if hasattr(x, "new_tensor"):  # torch
        s = x.new_tensor(s)
    return x * s


def mirror_labels(y):
    """Mirrored ``[yaw, pitch, roll]`` values or increments ``y [..., 3]`` (deg; numpy or torch)."""
    s = np.asarray(LABEL_SIGNS, dtype=np.float32)
    if hasattr(y, "new_tensor"):
        s = y.new_tensor(s)
    return y * s


def mirror_windows(w):
    """A ``Windows`` object of orientation windows mirrored (IMU rows, quaternions and every label field)."""
    import dataclasses

    lab = np.asarray(LABEL_SIGNS, dtype=np.float32)
    return dataclasses.replace(
        w, imu=w.imu * np.asarray(IMU_SIGNS, dtype=np.float32), q=w.q * np.asarray(QUAT_SIGNS, dtype=np.float32),
        y=w.y * lab, y_prev=w.y_prev * lab, y0=w.y0 * lab, y_truth=w.y_truth * lab)


__all__ = ["AUGMENTS", "LABEL_SIGNS", "QUAT_SIGNS", "IMU_SIGNS", "feature_signs", "mirror_features", "mirror_labels",
           "mirror_windows"]
