"""Safety layer: torque and torque-rate limits of the device, a sensor watchdog, a fault log.

* The assistance reference is clipped to ``+-max_torque_nm`` and its rate to
  ``+-max_torque_rate_nm_s`` (applied at the SEA rate, so the mid-level law's steps reach the
  SEA loop as ramps).
* The watchdog ramps assistance down linearly to zero over ``ramp_down_s`` as soon as a sensor
  is missing, non-finite or stale (its time stamp older than ``stale_timeout_s``); once every
  sensor has been good for ``recover_after_s`` it ramps back up over ``ramp_up_s``.
* Every limit hit and every fallback is one *episode* in :attr:`SafetyLayer.faults`:
  ``{"time_s", "kind": "limit" | "fallback", "cause", "value", "end_time_s", "ticks"}``
  (``end_time_s`` is ``None`` while it lasts), ready for ``summary.json``'s ``faults``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from exolift.errors import InvalidInputError


@dataclass(frozen=True)
class SafetyLimits:
    """Device limits (Nm, Nm/s) and watchdog timing (s)."""

    max_torque_nm: float = 30.0
    max_torque_rate_nm_s: float = 300.0
    stale_timeout_s: float = 0.05
    ramp_down_s: float = 0.3
    ramp_up_s: float = 1.0
    recover_after_s: float = 0.2

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (math.isfinite(value) and value > 0):
                raise InvalidInputError(f"SafetyLimits.{name}={value!r} must be a positive number")

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


class FaultLog:
    """Episodes of limit hits and fallbacks, one dict each (see module doc)."""

    def __init__(self) -> None:
        self.faults: list[dict] = []
        self._open: dict[str, dict] = {}

    def active(self, t: float, kind: str, cause: str, value: float | None = None) -> None:
        ep = self._open.get(cause)
        if ep is None:
            v = None if value is None or not math.isfinite(value) else float(value)
            ep = {
                "time_s": float(t),
                "kind": kind,
                "cause": cause,
                "value": v,
                "end_time_s": None,
                "ticks": 0,
            }
            self.faults.append(ep)
            self._open[cause] = ep
        ep["ticks"] += 1

    def clear(self, t: float, cause: str) -> None:
        ep = self._open.pop(cause, None)
        if ep is not None:
            ep["end_time_s"] = float(t)

    def update(
        self, t: float, kind: str, cause: str, hit: bool, value: float | None = None
    ) -> None:
        if hit:
            self.active(t, kind, cause, value)
        elif cause in self._open:
            self.clear(t, cause)

    def reset(self) -> None:
        self.faults.clear()
        self._open.clear()


class Watchdog:
    """Assistance scale in [0, 1], ramped down on bad sensor data and back up after recovery."""

    def __init__(self, limits: SafetyLimits, log: FaultLog) -> None:
        self.limits, self.log = limits, log
        self.reset()

    def reset(self) -> None:
        self.scale = 1.0
        self._t_last: float | None = None
        self._good_since: float | None = 0.0
        self._bad: set[str] = set()

    def update(self, t: float, problems: dict[str, str]) -> float:
        """``problems``: sensor -> ``"missing" | "non_finite" | "stale"`` for every bad sensor
        this tick (empty when all are good). Returns the assistance scale."""
        lim = self.limits
        dt = 0.0 if self._t_last is None else max(0.0, t - self._t_last)
        self._t_last = t
        now_bad = set()
        for sensor, what in problems.items():
            cause = f"{what}:{sensor}"
            now_bad.add(cause)
            self.log.active(t, "fallback", cause)
        for cause in self._bad - now_bad:
            self.log.clear(t, cause)
        self._bad = now_bad
        if now_bad:
            self._good_since = None
            self.scale = max(0.0, self.scale - dt / lim.ramp_down_s)
        else:
            if self._good_since is None:
                self._good_since = t
            if t - self._good_since >= lim.recover_after_s:
                self.scale = min(1.0, self.scale + dt / lim.ramp_up_s)
        return self.scale


class TorqueLimiter:
    """Clip a torque reference to +-max and its rate to +-max rate; log the hits."""

    def __init__(self, limits: SafetyLimits, log: FaultLog, dt_s: float) -> None:
        self.limits, self.log, self.dt = limits, log, float(dt_s)
        self.max_step = limits.max_torque_rate_nm_s * self.dt
        self.reset()

    def reset(self, tau0: float = 0.0) -> None:
        self.tau = float(tau0)

    def __call__(self, t: float, tau: float) -> float:
        tmax = self.limits.max_torque_nm
        hit_t = False
        bad = not math.isfinite(tau)
        self.log.update(t, "fallback", "non_finite:torque_reference", bad)
        if bad:
            tau = 0.0
        if tau > tmax:
            hit_t, v, tau = True, tau, tmax
        elif tau < -tmax:
            hit_t, v, tau = True, tau, -tmax
        self.log.update(t, "limit", "torque_limit", hit_t, v if hit_t else None)
        step = tau - self.tau
        ms = self.max_step
        hit_r = step > ms or step < -ms
        if hit_r:
            tau = self.tau + (ms if step > 0 else -ms)
        self.log.update(t, "limit", "torque_rate_limit", hit_r, step / self.dt if hit_r else None)
        self.tau = tau
        return tau
