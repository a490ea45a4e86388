"""The sender loop over fake captures: every datagram must decode with the project codec."""

import socket

import numpy as np
import pytest

from fusiond.protocol.codec import decode
from fusiond.protocol.messages import Pos
from stereo.calibration import RigToEnu
from stereo.pipeline import VisualController
from stereo.sender import GrabError, SenderConfig, StereoSender
from stereo.synthetic import render_markers

from .conftest import stylus_points


class FakeCapture:
    """cv2.VideoCapture look-alike over a list of frames (None = failed grab)."""

    def __init__(self, frames, times=None):
        self.frames = list(frames)
        self.times = None if times is None else list(times)
        self.i = -1

    def frame_time_us(self):
        return None if self.times is None else self.times[self.i]

    def grab(self):
        self.i += 1
        return self.i < len(self.frames) and self.frames[self.i] is not None

    def retrieve(self):
        return True, self.frames[self.i]


class FakeClock:
    def __init__(self, start=5_000_000, step=250):
        self.t = start
        self.step = step

    def __call__(self):
        self.t += self.step
        return self.t


class ListSocket:
    def __init__(self):
        self.sent = []

    def sendto(self, data, addr):
        self.sent.append((data, addr))


@pytest.fixture(scope="module")
def scene(rig):
    R = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    calib = rig.calibration().with_rig_to_enu(RigToEnu(R, np.array([0.0, -400.0, 200.0])))
    tips = [np.array([70.0 + 5 * k, 20.0, 400.0]) for k in range(4)]
    axis = np.array([0.2, -1.0, 0.1])
    frames = []
    for k, tip in enumerate(tips):
        pts = stylus_points(tip, axis, calib.stylus.marker_offsets_mm)
        hidden = np.zeros(3, bool) if k == 2 else None  # frame 2: the hand covers the stylus in the left view
        frames.append(render_markers(calib, pts, seed=10 + k, visible_left=hidden))
    return calib, [calib.rig_to_enu.apply(t) for t in tips], frames


def test_sender_datagrams_decode_with_stamps_and_positions(scene):
    calib, tips_enu, frames = scene
    sock, clock = ListSocket(), FakeClock()
    cfg = SenderConfig(dev=3, capture_latency_us=1000)
    t_left = [5_000_000 + 50_000 * k for k in range(4)]
    t_right = [t + 800 for t in t_left]  # 0.8 ms skew: inside the bound
    s = StereoSender(FakeCapture([f[0] for f in frames], t_left), FakeCapture([f[1] for f in frames], t_right),
                     VisualController(calib), sock, ("127.0.0.1", 47800), cfg, clock_us=clock, sleep=lambda _: None)
    s.run(max_frames=4)
    msgs = [decode(d) for d, _ in sock.sent]
    assert all(addr == ("127.0.0.1", 47800) for _, addr in sock.sent)
    assert [type(m) for m in msgs] == [Pos] * 4
    assert [m.seq for m in msgs] == [0, 1, 2, 3]
    assert all(m.dev == 3 for m in msgs)
    # each frame carries its own capture time: ts = mean of the two stamps - latency
    assert [m.ts for m in msgs] == [t + 400 - 1000 for t in t_left]
    assert s.stats.last_skew_us == 800 and s.stats.skewed == 0
    assert all(b.ts > a.ts for a, b in zip(msgs, msgs[1:]))
    for k in (0, 1, 3):
        assert np.linalg.norm(np.array(msgs[k].p) - tips_enu[k]) < 1.0
        assert msgs[k].n == 3 and 0.0 <= msgs[k].e < 0.5
    assert msgs[2].p is None and msgs[2].n == 0 and msgs[2].e is None
    assert (s.stats.seen, s.stats.not_seen, s.stats.sent) == (3, 1, 4)


def test_sender_reaches_a_udp_listener_on_loopback(scene):
    calib, tips_enu, frames = scene
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s = StereoSender(FakeCapture([frames[0][0]]), FakeCapture([frames[0][1]]), VisualController(calib), tx,
                         rx.getsockname(), SenderConfig(dev=1), sleep=lambda _: None)
        s.run(max_frames=1)
        msg = decode(rx.recv(2048))
    finally:
        rx.close()
        tx.close()
    assert msg.dev == 1 and msg.seq == 0
    assert np.linalg.norm(np.array(msg.p) - tips_enu[0]) < 1.0


def test_tip_outside_the_workspace_is_sent_as_not_seen(scene):
    calib, _, frames = scene
    far = calib.with_rig_to_enu(RigToEnu(calib.rig_to_enu.R, np.array([5000.0, 0.0, 0.0])))
    sock = ListSocket()
    s = StereoSender(FakeCapture([frames[0][0]]), FakeCapture([frames[0][1]]), VisualController(far), sock,
                     ("h", 1), sleep=lambda _: None)
    s.run(max_frames=1)
    assert decode(sock.sent[0][0]).p is None
    assert s.stats.outside_workspace == 1


def test_sequence_number_wraps_at_2_pow_32(scene):
    calib, _, frames = scene
    sock = ListSocket()
    s = StereoSender(FakeCapture([frames[3][0]] * 2), FakeCapture([frames[3][1]] * 2), VisualController(calib),
                     sock, ("h", 1), sleep=lambda _: None)
    s.seq = 2**32 - 1
    s.run(max_frames=2)
    assert [decode(d).seq for d, _ in sock.sent] == [2**32 - 1, 0]


def test_cameras_that_stop_delivering_end_the_loop_with_an_error(scene):
    calib, _, frames = scene
    s = StereoSender(FakeCapture([frames[0][0]]), FakeCapture([frames[0][1]]), VisualController(calib),
                     ListSocket(), ("h", 1), SenderConfig(max_grab_failures=3), sleep=lambda _: None)
    with pytest.raises(GrabError, match="consecutive failed grabs"):
        s.run(max_frames=5)
    assert s.stats.sent == 1 and s.stats.grab_failures == 3


def test_sender_config_rejects_a_bad_dev():
    with pytest.raises(ValueError, match="dev must be in 0..255"):
        SenderConfig(dev=300)


class StampClock:
    """Controller clock that reads each grab's return time from a list (grab-return stamping)."""

    def __init__(self, times):
        self.times = list(times)

    def __call__(self):
        return self.times.pop(0) if self.times else 10**9


def test_frames_without_driver_stamps_are_stamped_when_their_grab_returns(scene):
    calib, tips_enu, frames = scene
    sock = ListSocket()
    # left grab returns at 1.000 s, right at 1.002 s, then the tx read
    s = StereoSender(FakeCapture([frames[0][0]]), FakeCapture([frames[0][1]]), VisualController(calib), sock,
                     ("h", 1), SenderConfig(), clock_us=StampClock([1_000_000, 1_002_000]), sleep=lambda _: None)
    msg = s.step()
    assert msg.ts == 1_001_000 and s.stats.last_skew_us == 2000


def _moving_stylus_frames(calib, t_left_s, t_right_s, speed_mm_s=200.0):
    axis = np.array([0.2, -1.0, 0.1])
    out = []
    for k, (tl, tr) in enumerate(zip(t_left_s, t_right_s)):
        at = lambda t: stylus_points(np.array([40.0, 20.0, 400.0]) + [speed_mm_s * t, 0, 0], axis,
                                     calib.stylus.marker_offsets_mm)
        out.append(render_markers(calib, at(tl), seed=30 + k, points_right=at(tr)))
    return out


def test_a_pair_skewed_beyond_the_bound_is_dropped_and_counted(scene):
    calib = scene[0]
    # 200 mm/s; the second pair's right frame is 33 ms late (6.6 mm of motion), the others 1 ms
    t_left = [0.00, 0.05, 0.10]
    t_right = [0.001, 0.083, 0.101]
    frames = _moving_stylus_frames(calib, t_left, t_right)
    sock = ListSocket()
    us = lambda ts: [int(t * 1e6) + 1_000_000 for t in ts]
    s = StereoSender(FakeCapture([f[0] for f in frames], us(t_left)), FakeCapture([f[1] for f in frames], us(t_right)),
                     VisualController(calib), sock, ("h", 1), SenderConfig(max_skew_us=5000, regrab_on_skew=False),
                     sleep=lambda _: None)
    s.run(max_frames=2)
    msgs = [decode(d) for d, _ in sock.sent]
    assert len(msgs) == 2 and s.stats.skewed == 1 and s.stats.max_skew_us == 33_000
    for m, t in zip(msgs, (0.0005, 0.1005)):  # the tip at the mean of the two exposures
        truth = calib.rig_to_enu.apply(np.array([40.0 + 200.0 * t, 20.0, 400.0]))
        assert np.linalg.norm(np.array(m.p) - truth) < 1.0


def test_the_earlier_camera_is_grabbed_again_when_the_pair_is_skewed(scene):
    calib = scene[0]
    # left frames at 0 and 21 ms, the right one at 20 ms: the first pairing is 20 ms apart, the re-grab 1 ms
    frames_l = _moving_stylus_frames(calib, [0.0, 0.021], [0.0, 0.021])
    frames_r = _moving_stylus_frames(calib, [0.020], [0.020])
    sock = ListSocket()
    s = StereoSender(FakeCapture([f[0] for f in frames_l], [1_000_000, 1_021_000]),
                     FakeCapture([frames_r[0][1]], [1_020_000]), VisualController(calib), sock, ("h", 1),
                     SenderConfig(max_skew_us=5000), sleep=lambda _: None)
    msg = s.step()
    assert s.stats.regrabs == 1 and s.stats.skewed == 0 and s.stats.last_skew_us == -1000
    assert msg.ts == 1_020_500
    truth = calib.rig_to_enu.apply(np.array([40.0 + 200.0 * 0.0205, 20.0, 400.0]))
    assert np.linalg.norm(np.array(msg.p) - truth) < 1.0


class StampedCap(FakeCapture):
    """A VideoCapture look-alike answering CAP_PROP_POS_MSEC like V4L2 (0 when the backend has no stamp)."""

    def get(self, prop):
        import cv2

        assert prop == cv2.CAP_PROP_POS_MSEC
        return self.times[self.i] / 1000.0

    def release(self):
        pass


def test_driver_stamps_are_the_frames_capture_times(scene):
    from stereo.sender import DriverStamped

    calib, tips_enu, frames = scene
    left = DriverStamped(StampedCap([frames[0][0]], [2_000_000]))
    right = DriverStamped(StampedCap([frames[0][1]], [2_001_500]))
    s = StereoSender(left, right, VisualController(calib), ListSocket(), ("h", 1), SenderConfig(),
                     clock_us=StampClock([9_000_000, 9_000_100]), sleep=lambda _: None)
    msg = s.step()
    assert msg.ts == 2_000_750 and s.stats.last_skew_us == 1500  # the driver's stamps, not the grab times


def test_a_missing_driver_stamp_falls_back_to_the_grab_time(scene):
    from stereo.sender import DriverStamped

    calib, _, frames = scene
    left = DriverStamped(StampedCap([frames[0][0]], [0]))
    right = DriverStamped(StampedCap([frames[0][1]], [0]))
    s = StereoSender(left, right, VisualController(calib), ListSocket(), ("h", 1), SenderConfig(),
                     clock_us=StampClock([3_000_000, 3_000_400]), sleep=lambda _: None)
    assert s.step().ts == 3_000_200
