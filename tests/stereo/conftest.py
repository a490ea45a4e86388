"""Shared synthetic rigs for the stereo tests."""

import numpy as np
import pytest

from stereo.synthetic import SyntheticRig


@pytest.fixture(scope="session")
def rig() -> SyntheticRig:
    # mild barrel distortion so undistortion is exercised
    return SyntheticRig(dist=(-0.08, 0.02, 0.0, 0.0, 0.0))


def stylus_points(tip: np.ndarray, axis: np.ndarray, offsets) -> np.ndarray:
    """Marker centres ``tip + d_i u`` (mm)."""
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.asarray(tip, float) + np.outer(offsets, u)
