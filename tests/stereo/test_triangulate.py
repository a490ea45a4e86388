"""Projection, epipolar distances and the stylus ordering against their reference computations."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from stereo.calibration import CameraModel
from stereo.stylus import _order_along
from stereo.synthetic import SyntheticRig
from stereo.triangulate import epipolar_distances, project

DISTORTIONS = {
    4: (-0.08, 0.02, 0.001, -0.002),
    5: (-0.08, 0.02, 0.001, -0.002, 0.01),
    8: (-0.08, 0.02, 0.001, -0.002, 0.01, 0.1, -0.02, 0.003),  # rational model
    12: (-0.08, 0.02, 0.001, -0.002, 0.01, 0.1, -0.02, 0.003, 0.001, -0.001, 0.002, -0.002),  # thin prism: OpenCV
}


@pytest.mark.parametrize("n", sorted(DISTORTIONS))
def test_projection_equals_opencv_project_points(n):
    calib = SyntheticRig().calibration()
    left = CameraModel(calib.left.K, np.array(DISTORTIONS[n]))
    right = CameraModel(calib.right.K * [[1.01, 1, 1], [1, 0.99, 1], [1, 1, 1]], np.array(DISTORTIONS[n]) * 0.5)
    calib = replace(calib, left=left, right=right)
    X = np.random.default_rng(n).uniform([-150, -120, 250], [300, 120, 700], size=(9, 3))
    X[0, 2] = 0.0  # on the left image plane: OpenCV takes Z = 0 as 1
    ul, ur = project(calib, X)
    wl, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), left.K, left.dist)
    wr, _ = cv2.projectPoints(X, calib.rvec, calib.T.astype(np.float64), right.K, right.dist)
    np.testing.assert_allclose(ul, wl.reshape(-1, 2), rtol=0, atol=1e-9)
    np.testing.assert_allclose(ur, wr.reshape(-1, 2), rtol=0, atol=1e-9)
    assert project(calib, np.zeros((0, 3)))[0].shape == (0, 2)


def test_epipolar_distances_equal_the_homogeneous_formula():
    rng = np.random.default_rng(2)
    F = rng.normal(size=(3, 3))
    x1, x2 = rng.uniform(0, 640, (5, 2)), rng.uniform(0, 480, (4, 2))
    h1, h2 = np.hstack([x1, np.ones((5, 1))]), np.hstack([x2, np.ones((4, 1))])
    alg = np.abs(h2 @ F @ h1.T).T  # |x2_j^T F x1_i|, i x j
    want = 0.5 * alg * (1 / np.linalg.norm((h1 @ F.T)[:, :2], axis=1)[:, None]
                        + 1 / np.linalg.norm((h2 @ F)[:, :2], axis=1)[None, :])
    np.testing.assert_allclose(epipolar_distances(F, x1, x2), want, rtol=1e-12)
    assert epipolar_distances(F, x1[:0], x2).shape == (0, 4)


def test_markers_are_ordered_along_their_principal_direction():
    rng = np.random.default_rng(5)
    for _ in range(200):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        n = int(rng.integers(3, 5))
        d = np.sort(rng.choice(np.arange(0.0, 130.0, 20.0), n, replace=False))  # >= 20 mm apart
        p = rng.uniform(-200, 200, 3) + np.outer(d, u) + rng.normal(0, 1.0, (n, 3))  # 1 mm noise
        perm = rng.permutation(n)
        q = p[perm]
        c = q - q.mean(0)
        w = np.linalg.svd(c)[2][0]
        want = list(np.argsort(c @ w))
        got = _order_along(q.tolist())
        assert got == want or got == want[::-1]
