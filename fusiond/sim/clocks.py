"""Controller clocks and the LAN between a controller and the daemon.

The simulation's true time is the daemon clock (UNIX epoch, us).  Internally
times are seconds since the session start ``t0`` (float64, exact enough).
A controller's clock counts microseconds since its boot and runs fast or slow
by ``drift_ppm``::

    c(t) = boot + (t - t0) (1 + drift)                    (before a restart)
    c(t) = restart_to + (t - t_restart) (1 + drift)       (after it)

A reboot (``restart_silent_s`` > 0, ``restart_seq`` set) also sends nothing for
``restart_silent_s`` before the restart and starts the seq counters again at
``restart_seq`` (:meth:`ControllerClock.seq` and :meth:`ControllerClock.sends`).

A message carries ``ts`` (sampling instant on ``c``) and ``tx`` (``c`` at
transmission); it reaches the daemon after a LAN delay ``base + Exp(jitter)``.
A link is a FIFO per stream, as one sender's datagrams through one switched
path are: a datagram never arrives before one its controller sent earlier,
``arrival_i = max(t_tx_i + base + Exp(jitter), arrival_{i-1})``.
"""

from __future__ import annotations

import numpy as np

from fusiond.sim.config import ControllerClockConfig, NetworkConfig

_U32 = 1 << 32


class ControllerClock:
    """One controller's clock (offset, drift, optional restart).

    Parameters
    ----------
    cfg : ControllerClockConfig
        Ranges for the boot offset and drift; optional restart event.
    rng : numpy.random.Generator
        Draws the offset and the drift.
    randomize : bool
        Draw from the ranges (else nominal).
    """

    def __init__(self, cfg: ControllerClockConfig, rng: np.random.Generator, randomize: bool) -> None:
        self.boot_us = float(round(cfg.boot_s.draw(rng, randomize) * 1e6))
        self.drift = cfg.drift_ppm.draw(rng, randomize) * 1e-6  # fractional rate error
        self.restart_at = cfg.restart_at_s
        self.restart_to_us = float(round(cfg.restart_to_s * 1e6))
        self.silent_s = float(cfg.restart_silent_s)
        self.restart_seq = cfg.restart_seq
        self.params = {"boot_us": int(self.boot_us), "drift_ppm": self.drift * 1e6,
                       "restart_at_s": self.restart_at, "restart_to_us": int(self.restart_to_us),
                       "restart_silent_s": self.silent_s, "restart_seq": self.restart_seq}

    @property
    def rate(self) -> float:
        """Controller seconds per true second, ``1 + drift``."""
        return 1.0 + self.drift

    def read(self, t: np.ndarray) -> np.ndarray:
        """Clock value (int64 us) at true instants ``t`` (s since t0)."""
        t = np.asarray(t, dtype=float)
        c = self.boot_us + t * 1e6 * self.rate  # c = boot + (t - t0)(1 + drift)
        if self.restart_at is not None:
            after = t >= self.restart_at
            c = np.where(after, self.restart_to_us + (t - self.restart_at) * 1e6 * self.rate, c)
        return np.rint(c).astype(np.int64)


    def sends(self, t: np.ndarray) -> np.ndarray:
        """False for samples at true instants ``t`` (s) inside a reboot's silence, ``[restart_at - silent, restart_at)``."""
        t = np.asarray(t, dtype=float)
        if self.restart_at is None or self.silent_s <= 0:
            return np.ones(t.shape, bool)
        return ~((t >= self.restart_at - self.silent_s) & (t < self.restart_at))

    def seq(self, seq0: int, idx: np.ndarray, first_after: int) -> np.ndarray:
        """The seq (uint32) of samples ``idx`` of a stream counting from ``seq0``.

        ``seq0 + idx`` (wrapping); with ``restart_seq``, the samples from ``first_after`` (the
        stream's first sample at or after the restart) on count again from it:
        ``restart_seq + idx - first_after``.
        """
        idx = np.asarray(idx, dtype=np.int64)
        if self.restart_at is None or self.restart_seq is None:
            return (seq0 + idx) % _U32
        return np.where(idx >= first_after, self.restart_seq + idx - first_after, seq0 + idx) % _U32


class Link:
    """Processing delay before ``tx`` and LAN delay to the daemon, with loss and duplicates.

    Parameters
    ----------
    cfg : NetworkConfig
        Delay, loss and duplicate parameters.
    rng : numpy.random.Generator
        Draws the session's parameters and, later, every per-message delay.
    randomize : bool
        Draw the session's parameters from their ranges (else nominal).
    """

    def __init__(self, cfg: NetworkConfig, rng: np.random.Generator, randomize: bool) -> None:
        self.cfg = cfg
        self.rng = rng
        self.base_s = cfg.base_delay_us.draw(rng, randomize) * 1e-6
        self.jitter_s = cfg.jitter_us.draw(rng, randomize) * 1e-6
        self.loss = cfg.loss.draw(rng, randomize)
        self.duplicate = cfg.duplicate.draw(rng, randomize)
        self.imu_proc_s = cfg.imu_proc_us.draw(rng, randomize) * 1e-6
        self.params = {"base_delay_us": self.base_s * 1e6, "jitter_us": self.jitter_s * 1e6,
                       "loss": self.loss, "duplicate": self.duplicate, "imu_proc_us": self.imu_proc_s * 1e6}
        self._last_arrival: dict[str, float] = {}  # per stream, for FIFO delivery across chunks

    def proc_jitter(self, n: int) -> np.ndarray:
        """Extra processing delays (s) before ``tx``, Exp(mean ``proc_jitter_us``)."""
        return self.rng.exponential(self.cfg.proc_jitter_us * 1e-6, n)

    def deliver(self, t_tx: np.ndarray, stream: str = "") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arrival instants of messages sent, in this order, at true instants ``t_tx`` (s).

        ``stream`` names the FIFO: successive calls for one stream keep its order.

        Returns
        -------
        arrival : ndarray [n]
            Arrival, s since t0 (``t_tx + base + Exp(jitter)``, held back behind
            the previous datagram of the stream: FIFO).
        kept : ndarray of bool [n]
            False for lost datagrams.
        dup_arrival : ndarray [n]
            Arrival of a second copy, NaN when not duplicated.
        """
        n = len(t_tx)
        arrival = t_tx + self.base_s + self.rng.exponential(self.jitter_s, n) if self.jitter_s > 0 else t_tx + self.base_s
        if n:
            # FIFO: arrival_i = max(raw_i, arrival_{i-1}), across chunk boundaries too
            arrival = np.maximum.accumulate(np.concatenate(([self._last_arrival.get(stream, -np.inf)], arrival)))[1:]
            self._last_arrival[stream] = float(arrival[-1])
        kept = self.rng.random(n) >= self.loss
        dup = self.rng.random(n) < self.duplicate
        extra = self.rng.exponential(max(self.jitter_s, 1e-6), n)
        dup_arrival = np.where(dup & kept, arrival + extra, np.nan)
        return arrival, kept, dup_arrival
