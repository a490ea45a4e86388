"""The sender loop over fake captures: every datagram must decode with the project codec."""

import socket

import numpy as np
import pytest

from fusiond.protocol import Pos, decode
from stereo.calibration import RigToEnu
from stereo.pipeline import VisualController
from stereo.sender import GrabError, SenderConfig, StereoSender
from stereo.synthetic import render_markers

from .conftest import stylus_points


class FakeCapture:
    """cv2.VideoCapture look-alike over a list of frames (None = failed grab)."""

    def __init__(self, frames):
        self.frames = list(frames)
        self.i = -1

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
    s = StereoSender(FakeCapture([f[0] for f in frames]), FakeCapture([f[1] for f in frames]),
                     VisualController(calib), sock, ("127.0.0.1", 47800), cfg, clock_us=clock, sleep=lambda _: None)
    s.run(max_frames=4)
    msgs = [decode(d) for d, _ in sock.sent]
    assert all(addr == ("127.0.0.1", 47800) for _, addr in sock.sent)
    assert [type(m) for m in msgs] == [Pos] * 4
    assert [m.seq for m in msgs] == [0, 1, 2, 3]
    assert all(m.dev == 3 for m in msgs)
    # clock ticks: grab start t0, grab end t0 + 250 -> ts = t0 + 125 - 1000, then tx after processing
    assert msgs[0].ts == 5_000_250 + 125 - 1000
    assert all(m.tx > m.ts + 1000 for m in msgs)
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
