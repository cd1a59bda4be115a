"""Faults to inject in closed loop: what can fail, how, when; declared in ``--config``.

A fault is one ``[[faults]]`` table of a trial's config::

    [[faults]]
    target = "sea_encoder"   # what fails (TARGETS)
    kind = "sign_flip"       # how it fails (KINDS; only the kinds APPLICABLE to the target)
    start_s = 6.0            # when it starts (simulated time)
    duration_s = 2.0         # how long it lasts (> 0)
    value = 0.0              # the kind's parameter (offset, bias, spike size, noise SD, ...)

:func:`parse_faults` checks a list of such tables at the door (unknown targets, kinds or
keys, a kind that makes no sense for its target, non-finite or negative times are refused
with a one-line error naming the fault, the key and the fix) and returns :class:`FaultSpec`
records that the injection points read.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

from exolift.errors import InvalidInputError

#: What can fail.
TARGETS: tuple[str, ...] = (
    "imu_gyro",
    "imu_accel",
    "sea_encoder",
    "motor_encoder",
    "motor",
    "camera",
    "tof",
    "perception_link",
    "control_loop",
)
#: How it can fail.
KINDS: tuple[str, ...] = (
    "dropout",
    "stuck",
    "offset",
    "bias_step",
    "spike",
    "sign_flip",
    "noise",
    "derate",
    "disconnect",
    "blackout",
    "latency_spike",
    "overrun",
)
_SENSOR = ("dropout", "stuck", "offset", "bias_step", "spike", "sign_flip", "noise")
#: The kinds that make sense for each target.
APPLICABLE: dict[str, tuple[str, ...]] = {
    "imu_gyro": _SENSOR,
    "imu_accel": _SENSOR,
    "sea_encoder": _SENSOR,
    "motor_encoder": _SENSOR,
    "motor": ("derate", "disconnect"),
    "camera": ("blackout", "dropout"),
    "tof": ("blackout", "dropout", "noise"),
    "perception_link": ("disconnect", "latency_spike", "dropout"),
    "control_loop": ("overrun",),
}
#: Keys of a ``[[faults]]`` table (``value`` may be left out: 0).
KEYS: tuple[str, ...] = ("target", "kind", "start_s", "duration_s", "value")


@dataclass(frozen=True)
class FaultSpec:
    """One fault: ``target`` fails as ``kind`` over ``[start_s, start_s + duration_s)``."""

    target: str
    kind: str
    start_s: float
    duration_s: float
    value: float = 0.0

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t: float) -> bool:
        """Whether the fault is in force at simulated time ``t``."""
        return self.start_s <= t < self.end_s

    def as_dict(self) -> dict:
        return asdict(self)


def _number(where: str, key: str, value, *, minimum: float | None, strict: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidInputError(f"{where}: {key} = {value!r} must be a number")
    v = float(value)
    if not math.isfinite(v):
        raise InvalidInputError(f"{where}: {key} = {value!r} must be finite")
    if minimum is not None and (v <= minimum if strict else v < minimum):
        bound = f"> {minimum:g}" if strict else f">= {minimum:g}"
        raise InvalidInputError(f"{where}: {key} = {value!r} must be {bound}")
    return v


#: ``value`` of the kinds whose value has a meaning that bounds it: ``(low, high, the fix)``.
VALUE_RANGES = {
    "derate": (0.0, 1.0, "the fraction of the commanded torque the motor still delivers, 0 to 1"),
    "noise": (0.0, math.inf, "the noise's standard deviation, >= 0"),
    "overrun": (0.0, math.inf, "the overrun in s, >= 0 (0: the default 20 ms)"),
}


def parse_faults(tables: Sequence[Mapping], *, source: str = "config") -> tuple[FaultSpec, ...]:
    """Check ``[[faults]]`` tables and return their :class:`FaultSpec` records.

    Raises:
        InvalidInputError: naming the fault (``faults[i]``), the key, the value and the fix.
    """
    if isinstance(tables, Mapping) or not isinstance(tables, Sequence):
        raise InvalidInputError(
            f"{source}: faults must be an array of tables ([[faults]]), got {type(tables).__name__}"
        )
    out = []
    for i, table in enumerate(tables):
        where = f"{source}: faults[{i}]"
        if not isinstance(table, Mapping):
            raise InvalidInputError(f"{where} must be a table with keys {', '.join(KEYS)}")
        unknown = [k for k in table if k not in KEYS]
        if unknown:
            raise InvalidInputError(
                f"{where}: unknown key {unknown[0]!r}; the keys are {', '.join(KEYS)}"
            )
        missing = [k for k in KEYS[:4] if k not in table]
        if missing:
            raise InvalidInputError(f"{where}: missing key {missing[0]!r}")
        target, kind = table["target"], table["kind"]
        if target not in TARGETS:
            raise InvalidInputError(
                f"{where}: unknown target {target!r}; use one of {', '.join(TARGETS)}"
            )
        if kind not in KINDS:
            raise InvalidInputError(
                f"{where}: unknown kind {kind!r}; use one of {', '.join(KINDS)}"
            )
        if kind not in APPLICABLE[target]:
            raise InvalidInputError(
                f"{where}: kind {kind!r} makes no sense for target {target!r}; "
                f"use one of {', '.join(APPLICABLE[target])}"
            )
        start = _number(where, "start_s", table["start_s"], minimum=0.0, strict=False)
        duration = _number(where, "duration_s", table["duration_s"], minimum=0.0, strict=True)
        value = _number(where, "value", table.get("value", 0.0), minimum=None, strict=False)
        rule = VALUE_RANGES.get(kind)
        if rule is not None and not rule[0] <= value <= rule[1]:
            raise InvalidInputError(
                f"{where}: value = {table.get('value', 0.0)!r} is out of range for {kind!r}: "
                f"give {rule[2]}"
            )
        out.append(FaultSpec(target, kind, start, duration, value))
    return tuple(out)


#: Targets read by the controller cascade (the rest by the perception pipeline).
CONTROLLER_TARGETS = (
    "imu_gyro",
    "imu_accel",
    "sea_encoder",
    "motor_encoder",
    "motor",
    "control_loop",
)
PERCEPTION_TARGETS = ("camera", "tof", "perception_link")


class FaultInjector:
    """Corrupts sensor readings, the motor and the loop timing while a fault is in force.

    One injector per trial, shared by the cascade and the perception pipeline; ``rng`` draws
    the ``noise`` kind. What each kind does to a reading ``x`` (a number or a 3-vector):

    * ``dropout``: no new sample arrives; the last one is held with its old time stamp (the
      stale check sees it age), :meth:`sensor` returns ``(x_last, False)``;
    * ``stuck``: the value at the fault's start is repeated, as fresh samples;
    * ``offset`` / ``bias_step``: ``x + value`` (every axis);
    * ``spike``: ``x + value`` on the first sample of the fault only;
    * ``sign_flip``: ``-x``; ``noise``: ``x + N(0, value^2)``.

    ``motor``: ``derate`` scales the torque constant by ``value``, ``disconnect`` delivers no
    torque (the current sense reads 0). ``control_loop`` ``overrun``: while in force the cascade
    runs once every ``value`` s (default 0.02 s) and holds its output in between.
    :attr:`applied` records when each fault first acted (for ``summary["faults"]``).
    """

    def __init__(self, faults: Sequence[FaultSpec] = (), rng=None) -> None:
        import numpy as np

        self.faults = tuple(faults)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.by_target: dict[str, tuple[FaultSpec, ...]] = {}
        for f in self.faults:
            self.by_target[f.target] = (*self.by_target.get(f.target, ()), f)
        self.applied: dict[int, float] = {}
        self._held: dict[str, object] = {}
        self._last: dict[str, object] = {}
        self._spiked: set[int] = set()

    def __bool__(self) -> bool:
        return bool(self.faults)

    def has(self, *targets: str) -> bool:
        return any(t in self.by_target for t in targets)

    def active(self, target: str, t: float) -> FaultSpec | None:
        """The first fault of ``target`` in force at ``t`` (None if none)."""
        for f in self.by_target.get(target, ()):
            if f.active(t):
                self.applied.setdefault(id(f), float(t))
                return f
        return None

    def started(self, t: float, targets: Sequence[str] | None = None) -> float | None:
        """Start time of the latest fault (of ``targets``) started at or before ``t``."""
        starts = [
            f.start_s
            for f in self.faults
            if f.start_s <= t + 1e-12 and (targets is None or f.target in targets)
        ]
        return max(starts) if starts else None

    def sensor(self, target: str, t: float, x):
        """``(reading, fresh)``: ``x`` as the faulty sensor delivers it at ``t``."""
        f = self.active(target, t)
        if f is None:
            self._held.pop(target, None)
            self._last[target] = x
            return x, True
        k, v = f.kind, f.value
        if k == "dropout":
            return self._last.get(target, x), False
        vec = hasattr(x, "__len__")
        if k == "stuck":
            if target not in self._held:
                self._held[target] = self._last.get(target, x)
            y = self._held[target]
        elif k in ("offset", "bias_step"):
            y = [xi + v for xi in x] if vec else x + v
        elif k == "spike":
            if id(f) in self._spiked:
                y = x
            else:
                self._spiked.add(id(f))
                y = [xi + v for xi in x] if vec else x + v
        elif k == "sign_flip":
            y = [-xi for xi in x] if vec else -x
        elif k == "noise":
            n = self.rng.normal(0.0, abs(v), len(x) if vec else None)
            y = [xi + float(ni) for xi, ni in zip(x, n, strict=True)] if vec else x + float(n)
        else:
            y = x
        self._last[target] = y
        return y, True

    def motor_gain(self, t: float) -> float:
        """Torque delivered per torque commanded: ``value`` (derate), 0 (disconnect) or 1."""
        f = self.active("motor", t)
        if f is None:
            return 1.0
        return 0.0 if f.kind == "disconnect" else max(0.0, f.value)

    def overrun_s(self, t: float) -> float:
        """How long a loop tick starting at ``t`` overruns (0: on time)."""
        f = self.active("control_loop", t)
        return 0.0 if f is None else (f.value if f.value > 0 else 0.02)

    def records(self) -> list[dict]:
        """What was injected, for ``summary["faults"]``."""
        out = []
        for f in self.faults:
            out.append(
                {
                    "time_s": f.start_s,
                    "kind": "injected",
                    "cause": f"{f.target}:{f.kind}",
                    "target": f.target,
                    "fault": f.kind,
                    "value": f.value,
                    "end_time_s": f.end_s,
                    "first_applied_s": self.applied.get(id(f)),
                }
            )
        return out
