"""The visual controller's sender loop: two cameras -> ``pos`` datagrams at 20 Hz.

Timing
------
Free-running cameras are not synchronised: each ``grab()`` waits for *that*
camera's next frame, so the two frames of a pair can be up to a frame period
apart (a frame period: 50 ms at 20 fps, 10 mm of motion at 200 mm/s).  Each tick therefore grabs
both cameras first (``grab()`` latches a frame without decoding) and then
decodes both (``retrieve()``), and stamps each frame with its own capture
time: the source's ``frame_time_us()`` when it has one (the driver's buffer
time stamp, or a test's model), else the controller clock when that
camera's ``grab()`` returned.  The pair's skew ``t_right - t_left`` is
measured every tick.  When it exceeds ``max_skew_us`` the earlier camera is
grabbed once more (its next frame may be closer to the other one); a pair
still skewed is dropped and counted (``stats.skewed``), no datagram is sent
for it.  Cameras with a hardware trigger input, fired by one line, remove
the skew altogether (docs/CONTROLLERS.md).

The exposure instant is the mean of the two stamps minus
``capture_latency_us``, the rig's measured delay from exposure to the frame
reaching ``grab()`` (USB cameras: one frame period or more; measure it with
an LED, see docs/CONTROLLERS.md).  ``ts`` is that instant, ``tx`` the clock
just before the datagram is sent, both on the controller's clock
(``CLOCK_MONOTONIC`` by default, which never jumps; the daemon estimates the
offset).
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from fusiond.protocol.codec import encode
from fusiond.protocol.limits import DEFAULT_LIMITS, UINT32_MAX, Limits
from fusiond.protocol.messages import Pos
from stereo.pipeline import Measurement, VisualController


class FrameSource(Protocol):
    """What the sender needs from a camera (``cv2.VideoCapture`` has it).

    A source may also have ``frame_time_us() -> int | None``: the capture time
    of the frame the last ``grab()`` latched, on the controller clock, µs.
    """

    def grab(self) -> bool: ...

    def retrieve(self) -> tuple[bool, np.ndarray]: ...


def monotonic_us() -> int:
    """``CLOCK_MONOTONIC`` in integer microseconds."""
    return time.monotonic_ns() // 1000


def realtime_us() -> int:
    """UNIX epoch in integer microseconds."""
    return time.time_ns() // 1000


CLOCKS: dict[str, Callable[[], int]] = {"monotonic": monotonic_us, "realtime": realtime_us}


@dataclass(frozen=True)
class SenderConfig:
    """Sender loop parameters.

    Parameters
    ----------
    dev : int
        Stylus id (0..255).
    rate_hz : float
        Frame-pair rate, Hz.
    capture_latency_us : int
        Exposure -> ``grab()`` delay subtracted from the grab midpoint, µs.
    max_grab_failures : int
        Consecutive failed grabs after which the loop stops with an error
        (the CLI reopens the cameras instead, ``reopen`` below).
    max_skew_us : int or None
        Largest accepted ``|t_right - t_left|`` of a pair, µs; a pair more
        skewed is dropped (counted in ``stats.skewed``).  None: no check (image
        files, whose grab time is their decoding time, or triggered cameras).
    regrab_on_skew : bool
        Grab the earlier camera once more when a pair is too skewed.
    limits : Limits
        A tip outside ``limits``' workspace is sent as ``p: nil`` (the daemon would reject it).
    """

    dev: int = 0
    rate_hz: float = 20.0
    capture_latency_us: int = 0
    max_grab_failures: int = 20
    max_skew_us: int | None = 5000
    regrab_on_skew: bool = True
    limits: Limits = field(default_factory=lambda: DEFAULT_LIMITS)

    def __post_init__(self) -> None:
        if not 0 <= self.dev <= 255:
            raise ValueError(f"SenderConfig.dev must be in 0..255, got {self.dev}")
        if not 0.0 < self.rate_hz <= 200.0:
            raise ValueError(f"SenderConfig.rate_hz must be in (0, 200], got {self.rate_hz}")
        if self.capture_latency_us < 0:
            raise ValueError("SenderConfig.capture_latency_us must be >= 0")
        if self.max_skew_us is not None and self.max_skew_us < 0:
            raise ValueError(f"SenderConfig.max_skew_us must be >= 0 µs, got {self.max_skew_us}")


@dataclass
class SenderStats:
    """Counters of a sender run."""

    frames: int = 0
    sent: int = 0
    seen: int = 0
    not_seen: int = 0
    outside_workspace: int = 0
    grab_failures: int = 0
    late_ticks: int = 0
    skewed: int = 0
    regrabs: int = 0
    max_skew_us: int = 0
    last_skew_us: int = 0


class DriverStamped:
    """A ``cv2.VideoCapture`` whose frames carry the driver's capture time stamp.

    V4L2 stamps each buffer when the frame is captured, on ``CLOCK_MONOTONIC``,
    and OpenCV returns it as ``CAP_PROP_POS_MSEC`` after ``grab()``.  That is a
    better capture time than the instant ``grab()`` returned (it leaves out USB
    and decoding delays), but only on the monotonic clock, and only where the
    backend provides it: a zero or missing stamp falls back to the grab time.

    Parameters
    ----------
    cap : cv2.VideoCapture
        The opened camera.
    """

    def __init__(self, cap) -> None:
        self.cap = cap

    def grab(self) -> bool:
        return self.cap.grab()

    def retrieve(self):
        return self.cap.retrieve()

    def release(self) -> None:
        self.cap.release()

    def frame_time_us(self) -> int | None:
        import cv2

        ms = self.cap.get(cv2.CAP_PROP_POS_MSEC)
        return int(round(ms * 1000.0)) if ms and ms > 0 else None  # ms -> µs


class GrabError(RuntimeError):
    """The cameras stopped delivering frames."""


class StereoSender:
    """Grab, measure, stamp and send ``pos`` datagrams.

    Parameters
    ----------
    left, right : FrameSource
        The two cameras (``cv2.VideoCapture`` or a fake).
    controller : VisualController
        Frame-pair pipeline.
    sock : socket.socket
        A UDP socket.
    addr : (str, int)
        Destination, the daemon's ingest port.
    cfg : SenderConfig
        Loop parameters.
    clock_us : callable
        The controller clock, integer µs.
    sleep : callable
        ``sleep(seconds)``, replaceable in tests.
    """

    def __init__(
        self,
        left: FrameSource,
        right: FrameSource,
        controller: VisualController,
        sock: socket.socket,
        addr: tuple[str, int],
        cfg: SenderConfig = SenderConfig(),
        clock_us: Callable[[], int] = monotonic_us,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.left, self.right = left, right
        self.controller = controller
        self.sock, self.addr = sock, addr
        self.cfg = cfg
        self.clock_us = clock_us
        self.sleep = sleep
        self.seq = 0
        self.stats = SenderStats()
        self.last: Measurement | None = None
        self.skew_rejected = False

    def _stamp(self, cam: FrameSource) -> int:
        get = getattr(cam, "frame_time_us", None)
        t = get() if get is not None else None
        return self.clock_us() if t is None else int(t)

    def capture(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        """Grab both cameras, then retrieve both.

        Returns ``(ts_us, left, right)``; None if a camera failed (counted by
        the caller) or the pair is more skewed than ``max_skew_us`` (counted
        here in ``stats.skewed``; ``self.skew_rejected`` tells which).
        """
        self.skew_rejected = False
        ok_l = self.left.grab()
        t_l = self._stamp(self.left)
        ok_r = self.right.grab()
        t_r = self._stamp(self.right)
        if not (ok_l and ok_r):
            return None
        skew = t_r - t_l
        bound = self.cfg.max_skew_us
        if bound is not None and abs(skew) > bound and self.cfg.regrab_on_skew:
            self.stats.regrabs += 1
            if skew > 0:  # the left frame is the older one: take the left camera's next frame
                ok = self.left.grab()
                t_l = self._stamp(self.left)
            else:
                ok = self.right.grab()
                t_r = self._stamp(self.right)
            if not ok:
                return None
            skew = t_r - t_l
        self.stats.last_skew_us = skew
        self.stats.max_skew_us = max(self.stats.max_skew_us, abs(skew))
        if bound is not None and abs(skew) > bound:
            self.stats.skewed += 1
            self.skew_rejected = True
            return None
        ok_l, img_l = self.left.retrieve()
        ok_r, img_r = self.right.retrieve()
        if not (ok_l and ok_r) or img_l is None or img_r is None:
            return None
        ts = (t_l + t_r) // 2 - self.cfg.capture_latency_us  # exposure = mean of the two stamps - latency
        return max(ts, 0), img_l, img_r

    def _message(self, ts: int, m: Measurement) -> Pos:
        p = None
        if m.p is not None:
            lo, hi = self.cfg.limits.workspace_min, self.cfg.limits.workspace_max
            if all(lo[i] <= m.p[i] <= hi[i] for i in range(3)):
                p = (float(m.p[0]), float(m.p[1]), float(m.p[2]))
            else:
                self.stats.outside_workspace += 1
        if p is None:
            self.stats.not_seen += 1
            return Pos(self.cfg.dev, self.seq, ts, None, self.clock_us(), None, 0)
        self.stats.seen += 1
        return Pos(self.cfg.dev, self.seq, ts, p, self.clock_us(), float(m.e), int(m.n))

    def step(self) -> Pos | None:
        """One frame pair: capture, measure, send.  Returns the sent message (None if the grab failed)."""
        shot = self.capture()
        if shot is None:
            if not self.skew_rejected:
                self.stats.grab_failures += 1
            return None
        return self.send(*shot)

    def send(self, ts: int, img_l: np.ndarray, img_r: np.ndarray) -> Pos:
        """Measure one captured pair and send its datagram (also used for the first pair the CLI checks)."""
        self.stats.frames += 1
        m = self.controller.process(img_l, img_r, ts)
        self.last = m
        msg = self._message(ts, m)
        self.sock.sendto(encode(msg), self.addr)
        self.stats.sent += 1
        self.seq = (self.seq + 1) & UINT32_MAX  # wraps at 2^32
        return msg

    def run(self, max_frames: int | None = None, should_stop: Callable[[], bool] = lambda: False) -> SenderStats:
        """Send at ``rate_hz`` until ``max_frames`` pairs or ``should_stop()``.

        Raises
        ------
        GrabError
            After ``max_grab_failures`` consecutive failed grabs.
        """
        period = 1.0 / self.cfg.rate_hz
        deadline = time.monotonic()
        failures = 0
        while not should_stop() and (max_frames is None or self.stats.frames < max_frames):
            msg = self.step()
            if msg is None and not self.skew_rejected:
                failures += 1
                if failures >= self.cfg.max_grab_failures:
                    raise GrabError(
                        f"{failures} consecutive failed grabs: check the cameras (--left/--right) are connected"
                    )
            else:
                failures = 0
            deadline += period  # fixed-rate schedule, t_k = t_0 + k T
            delay = deadline - time.monotonic()
            if delay > 0:
                self.sleep(delay)
            elif delay < -period:
                self.stats.late_ticks += 1
                deadline = time.monotonic()  # fell behind by more than a frame: resynchronise
        return self.stats
