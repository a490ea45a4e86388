"""Position labels from the RTS-smoothed Kalman filter (``WindowConfig(pos_spline="kalman")``)."""

import numpy as np
import pytest

from fusiond.learn.labels import stylus_series
from fusiond.learn.windows import WindowConfig
from fusiond.recording import load_recording, write_session
from fusiond.sim import simulate


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    p = tmp_path_factory.mktemp("kl") / "s.mcap"
    write_session(p, simulate(seed=2150, duration_s=30.0, styluses=1))
    return p


def _incr_err(series, n=10, skip=1000):
    lab, tru = series.label, series.truth
    ok = np.all(np.isfinite(lab), 1) & np.all(np.isfinite(tru), 1)
    ok[:skip] = False
    e = np.arange(n, lab.shape[0])
    e = e[ok[e] & ok[e - n]]
    return np.abs((lab[e] - lab[e - n]) - (tru[e] - tru[e - n])).mean(), e.size


def test_kalman_labels_follow_the_true_increments_closer_than_the_smoothing_spline(session):
    rec = load_recording(session)
    spline = stylus_series(rec, 0, WindowConfig(target="position", n=10, pos_spline="smoothing"))
    kal = stylus_series(rec, 0, WindowConfig(target="position", n=10, pos_spline="kalman"))
    e_spline, w1 = _incr_err(spline)
    e_kal, w2 = _incr_err(kal)
    assert w2 > 0.5 * w1 > 0
    assert e_kal < 0.7 * e_spline, (e_kal, e_spline)  # measured ~0.05 against ~0.15 mm per 10 steps


def test_kalman_labels_are_undefined_where_the_splines_are(session):
    """Same runs of fixes: no label interval reaches into an occlusion."""
    rec = load_recording(session)
    spline = stylus_series(rec, 0, WindowConfig(target="position", n=10, pos_spline="smoothing"))
    kal = stylus_series(rec, 0, WindowConfig(target="position", n=10, pos_spline="kalman"))
    np.testing.assert_array_equal(np.isfinite(kal.label[:, 0]), np.isfinite(spline.label[:, 0]))


def test_unknown_position_label_kind_names_the_choices():
    with pytest.raises(ValueError, match="pos_spline.*kalman"):
        WindowConfig(target="position", pos_spline="rts")


def test_kalman_labels_without_a_dmp_stream_are_undefined_not_a_spline(session):
    rec = load_recording(session)
    rec.dmp.pop(0)
    kal = stylus_series(rec, 0, WindowConfig(target="position", n=10, pos_spline="kalman"))
    assert not np.isfinite(kal.label).any()
