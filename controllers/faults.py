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
        out.append(FaultSpec(target, kind, start, duration, value))
    return tuple(out)
