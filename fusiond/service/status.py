"""The status document (the status socket's answer), the one-word state and its reason, the IMU-rate check.

:class:`Status` is a part of :class:`fusiond.service.daemon.Daemon` (a mixin: its state lives on the daemon).
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import time

import fusiond
from fusiond.service.net import _sockname
from fusiond.service.stats import SourceStats
from fusiond.shared import jsonable, nan_to_none

log = logging.getLogger("fusiond")

STATUS_CLIENT_TIMEOUT_S = 1.0
_time_ns = time.time_ns


class Status:
    """The daemon's status: the document, the status socket's client, the sd_notify line, the IMU-rate check."""

    def status_document(self, now_us: int | None = None) -> dict:
        """The JSON status document (keys of the protocol's status document, and more)."""
        now = _time_ns() // 1000 if now_us is None else now_us
        core: dict = {}
        if self.fusion is not None:
            try:
                core = self.fusion.status(now)
            except Exception as exc:  # status must answer even when the core misbehaves
                core = {"error": f"{type(exc).__name__}: {exc}"}
        styluses = core.get("styluses", {}) if isinstance(core, dict) else {}
        return {
            "state": overall_state(styluses, self.sources["imu"], now),
            "state_reason": state_reason(styluses, self.sources, now),
            "uptime_s": round(time.monotonic() - self.started_mono, 3),
            "ticks": self.ticks,
            "published": self.published,
            "subscribers": len(self.leases),
            "sources": {s: st.to_dict(now) for s, st in self.sources.items()},
            "rejected": dict(self.rejected),
            "tick_latency_us": self.latency.summary(),
            "model": self.model,
            "model_loaded_at": self.model_loaded_at,
            "warnings": list(self.warnings.values()),
            "styluses": jsonable(styluses, nonfinite=nan_to_none),
            "core": jsonable({k: v for k, v in core.items() if k != "styluses"}, nonfinite=nan_to_none),
            "datagrams_sent": self.datagrams_sent,
            "batches": {"count": self.batches, "datagrams": self.batched, "coalesced_wakeups": self.coalesced},
            "overload": {**self.overload, "max_imu_age_ms": self.max_age_us / 1000,
                         "reason": ("the core fell behind the sensors: stale IMU samples were merged"
                                    if self.overload["events"] else None)},
            "scheduling": self.rt_guard.status(),
            "send_errors": dict(self.send_errors),
            "socket_errors": dict(self.socket_errors),
            "static_destinations": len(self.static_cfg),
            "cookies": self.cookies.status(),
            "foxglove": None if self.view is None else self.view.url,
            "foxglove_view": None if self.view is None else self.view.status(),
            "leases": [{"addr": f"{lease.addr[0]}:{lease.addr[1]}", "dev": lease.dev,
                        "expires_in_s": round((lease.expires_us - now) / 1e6, 2)} for lease in self.leases.leases()],
            "ingest": _sockname(self.ingest_sock) or self.cfg.ingest.listen,
            "publish": _sockname(self.publish_sock) or self.cfg.publish.listen,
            "rcvbuf_bytes": self.rcvbuf_granted,
            "record": None if self.recorder is None else {"path": self.recorder.path,
                                                          "written": self.recorder.written,
                                                          "errors": self.recorder.errors},
            "version": fusiond.__version__,
            "pid": os.getpid(),
            "now_us": now,
        }

    async def _status_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            writer.write(json.dumps(self.status_document(), separators=(",", ":")).encode() + b"\n")
            await writer.drain()
            if writer.can_write_eof():
                writer.write_eof()
            # read the optional "status\n" (or the client's close) so nothing is left unread
            await asyncio.wait_for(reader.read(256), STATUS_CLIENT_TIMEOUT_S)
        except (asyncio.TimeoutError, ConnectionError, OSError):
            pass
        except asyncio.CancelledError:
            pass  # the daemon is stopping while a client holds its connection: it has its answer
        finally:
            writer.close()

    def _check_imu_rates(self) -> None:
        """Warn (once per stylus, and in the status document) when a stylus's IMU rate is not its cells'.

        Only an engine that runs cells cares: the cascade (its two cells), or the filter with
        its residual cells; the filter alone integrates whatever period the stream has.
        """
        fusion = self.fusion
        devs = getattr(fusion, "devs", None)
        if not devs:
            return
        cfg = getattr(fusion, "config", None)
        rates = {}
        if cfg is None or cfg.estimator == "cascade":
            rates = {role: (self.model.get(role) or {}).get("imu_rate_hz") for role in ("orientation", "position")}
        elif cfg.residual_cells and getattr(fusion.cells, "residual", None):
            rates = {f"residual {c.target}": c.imu_rate_hz for c in fusion.cells.residual}
        if not rates:
            return
        from fusiond.core.cells import imu_rate_mismatch

        for dev, period in fusion.imu_periods().items():
            key = f"imu_rate.{dev}"
            if key in self.warnings:
                continue
            for role, want in rates.items():
                got = imu_rate_mismatch(want, period)
                if got is not None:
                    tool = ("tools/train_residual.py" if role.startswith("residual")
                            else f"tools/train_shipped.py --imu-rate {got:.0f}")
                    msg = (f"stylus {dev} sends IMU samples at {got:.0f} Hz but the {role} model was trained at "
                           f"{want:.0f} Hz: its per-step increments are wrong at this rate. Train models for "
                           f"it ({tool} --out DIR, then --model DIR) or set the controller to {want:.0f} Hz")
                    self.warnings[key] = msg
                    log.warning("%s", msg)
                    break

    def _status_line(self) -> str:
        doc_state = "initializing" if self.ticks == 0 else self.status_document()["state"]
        return (f"{doc_state}; ticks {self.ticks}, published {self.published}, "
                f"subscribers {len(self.leases)}, rejected {sum(self.rejected.values())}")



def overall_state(per_dev: dict, imu: SourceStats, now_us: int, stale_us: int = 1_000_000) -> str:
    """One word for the whole daemon from the styluses' states.

    ``degraded`` when a stylus is degraded or the IMU stream stopped (no packet for
    ``stale_us``); ``tracking`` when every stylus tracks; else ``initializing``.
    """
    states = [v.get("state") for v in per_dev.values() if isinstance(v, dict) and "state" in v]
    if not states:
        return "initializing"
    if "degraded" in states or (imu.last_us is not None and now_us - imu.last_us > stale_us):
        return "degraded"
    if all(s == "tracking" for s in states):
        return "tracking"
    return "initializing"


_REASON_WORDS = {"vision": "no stereo fix", "dmp": "no DMP orientation", "imu": "no IMU sample"}
_REASON_AGE = {"vision": "pos", "dmp": "dmp", "imu": "imu"}


def state_reason(per_dev: dict, sources: dict, now_us: int, stale_us: int = 1_000_000) -> str | None:
    """Why :func:`overall_state` reads what it does, in one line (None while every stylus tracks).

    ``no sensor data for N s`` when every stream stopped (a sender that ended or a cable); else the
    styluses that are not tracking and why (from their ``degraded`` reasons and fix ages).
    """
    ages = {k: (now_us - st.last_us) / 1e6 for k, st in sources.items() if st.last_us is not None}
    if not ages:
        return "no sensor data yet"
    imu_age = ages.get("imu")
    if imu_age is not None and imu_age > stale_us / 1e6:
        if all(a > stale_us / 1e6 for a in ages.values()):
            return f"no sensor data for {min(ages.values()):.1f} s: every stream stopped"
        return f"no IMU data for {imu_age:.1f} s"
    parts = []
    for dev, st in sorted(per_dev.items(), key=lambda kv: str(kv[0])):
        if not isinstance(st, dict) or st.get("state") == "tracking":
            continue
        if st.get("state") == "initializing":
            parts.append(f"stylus {dev} initializing (needs IMU samples, a DMP orientation and a stereo fix)")
            continue
        fix_age = st.get("last_fix_age_ms") or {}
        why = []
        for r in st.get("degraded") or ():
            a = fix_age.get(_REASON_AGE.get(r, ""))
            why.append(_REASON_WORDS.get(r, str(r)) + ("" if a is None else f" for {a / 1000:.1f} s"))
        parts.append(f"stylus {dev} degraded: {', '.join(why) or '?'}")
    if not parts:
        return None if per_dev else "no stylus seen yet"
    return "; ".join(parts)


