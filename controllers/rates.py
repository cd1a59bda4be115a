"""Explicit loop rates of the controller cascade, validated once at start-up.

Every loop runs inside the physics loop, so each rate must divide the physics rate exactly (a
loop at ``r`` Hz runs every ``physics_hz / r`` physics steps). The SEA torque loop must run at
1 kHz or faster; the mid-level law no faster than the SEA loop; perception no faster than the
mid-level law.

Multi-rate (``sea_substeps`` > 1, issue 15): the physics steps slower than the SEA loop and the
SEA loop is sub-stepped, ``sea_substeps`` ticks per physics step, against a plant of the rotor
and spring integrated at its rate (controllers/plant.py, ``ExoController.step_substeps``). Then
``sea_hz = sea_substeps * physics_hz`` exactly, and the IMU, the law and perception still
divide the physics rate (their samples are the physics' sensors at a step).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from exolift.errors import ExoliftError

MIN_SEA_HZ = 1000.0
#: The loops that must divide the physics rate when the SEA loop is sub-stepped.
_SLOW = ("imu_hz", "mid_hz", "perception_hz")


class RateError(ExoliftError):
    """A loop rate that cannot run inside the physics loop."""


def _divisors_hz(physics_hz: float, at_least: float = 0.0) -> str:
    n = int(round(physics_hz))
    out = [n // k for k in range(1, n + 1) if n % k == 0 and n // k >= at_least]
    return ", ".join(f"{d:g}" for d in out[:8])


@dataclass(frozen=True)
class Rates:
    """Loop rates (Hz).

    Args:
        physics_hz: MuJoCo step rate, ``1 / model.opt.timestep``.
        sea_hz: SEA torque loop (PID + DOB, motor current command), >= 1 kHz.
        imu_hz: IMU sampling and the trunk estimator (complementary filter, derivative).
        mid_hz: mid-level assistance law, payload gain and safety limits of the reference.
        perception_hz: how often a payload class may be reported (the pipeline's 10 fps).
        sea_substeps: SEA ticks per physics step (1: the SEA loop divides the physics rate;
            > 1: multi-rate, ``sea_hz = sea_substeps * physics_hz``). Not a rate: not in
            :meth:`as_dict`.
    """

    physics_hz: float = 1000.0
    sea_hz: float = 1000.0
    imu_hz: float = 100.0
    mid_hz: float = 100.0
    perception_hz: float = 10.0
    sea_substeps: int = 1

    @classmethod
    def for_timestep(cls, physics_dt: float, **rates: float) -> Rates:
        """Rates for a physics timestep ``physics_dt`` (s), validated."""
        if not (
            isinstance(physics_dt, (int, float)) and math.isfinite(physics_dt) and physics_dt > 0
        ):
            raise RateError(
                f"physics timestep {physics_dt!r} s is not a positive number; "
                "set model.opt.timestep > 0"
            )
        return cls(physics_hz=1.0 / physics_dt, **rates).validate()

    @classmethod
    def multirate(cls, physics_dt: float, **rates: float) -> Rates:
        """:meth:`for_timestep`, with the SEA loop sub-stepped (``sea_substeps`` =
        ``sea_hz * physics_dt``) where the physics steps slower than the SEA loop."""
        sea_hz = rates.get("sea_hz", cls.sea_hz)
        n = 1
        if isinstance(physics_dt, (int, float)) and math.isfinite(physics_dt) and physics_dt > 0:
            n = max(1, int(round(sea_hz * physics_dt)))
        return cls.for_timestep(physics_dt, sea_substeps=n, **rates)

    def validate(self, physics_dt: float | None = None) -> Rates:
        """Check the rates; raise :class:`RateError` (one line naming the fix) if they fail."""
        n = self.sea_substeps
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise RateError(
                f"sea_substeps={n!r} must be a whole number >= 1 (SEA ticks per physics step)"
            )
        for name, value in self.as_dict(checked=False).items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise RateError(f"rate {name}={value!r} must be a positive number of Hz")
        if physics_dt is not None and abs(self.physics_hz * physics_dt - 1.0) > 1e-6:
            raise RateError(
                f"physics_hz={self.physics_hz:g} does not match the model timestep "
                f"{physics_dt:g} s; "
                f"set physics_hz={1.0 / physics_dt:g}"
            )
        if n > 1:
            self._check_substeps(n)
        for name in ("sea_hz", "imu_hz", "mid_hz", "perception_hz") if n == 1 else _SLOW:
            value = getattr(self, name)
            ratio = self.physics_hz / value
            if value > self.physics_hz * (1 + 1e-9) or abs(ratio - round(ratio)) > 1e-6 * ratio:
                sub, per = "", 1.0 / ratio
                if name == "sea_hz" and per >= 2 and abs(per - round(per)) <= 1e-6 * per:
                    sub = f", or sub-step the SEA loop (sea_substeps={round(per)})"
                raise RateError(
                    f"{name}={value:g} Hz is not an integer divisor of "
                    f"physics_hz={self.physics_hz:g} Hz; "
                    f"pick one of {_divisors_hz(self.physics_hz)} Hz or change the physics "
                    f"timestep{sub}"
                )
        if self.sea_hz < MIN_SEA_HZ:
            choices = _divisors_hz(self.physics_hz, MIN_SEA_HZ) or "none (use physics >= 1000 Hz)"
            raise RateError(
                f"sea_hz={self.sea_hz:g} Hz is below the {MIN_SEA_HZ:g} Hz the SEA loop needs; "
                f"pick one of {choices} Hz"
            )
        if self.mid_hz > self.sea_hz:
            raise RateError(
                f"mid_hz={self.mid_hz:g} Hz is faster than sea_hz={self.sea_hz:g} Hz; "
                "set mid_hz <= sea_hz"
            )
        if self.perception_hz > self.mid_hz:
            raise RateError(
                f"perception_hz={self.perception_hz:g} Hz is faster than "
                f"mid_hz={self.mid_hz:g} Hz; "
                "set perception_hz <= mid_hz"
            )
        return self

    def _check_substeps(self, n: int) -> None:
        """Multi-rate: the SEA loop ticks exactly ``n`` times per physics step."""
        want = n * self.physics_hz
        if abs(self.sea_hz - want) > 1e-6 * want:
            per = self.sea_hz / self.physics_hz
            fix = (
                f"set sea_substeps={round(per)}"
                if per >= 2 and abs(per - round(per)) <= 1e-6 * per
                else f"set sea_hz={want:g} or change the physics timestep"
            )
            raise RateError(
                f"sea_hz={self.sea_hz:g} Hz is not sea_substeps={n} x physics_hz="
                f"{self.physics_hz:g} Hz; {fix}"
            )

    def every(self, name: str) -> int:
        """Physics steps between two ticks of loop ``name`` (e.g. ``"sea_hz"``)."""
        return int(round(self.physics_hz / getattr(self, name)))

    def ticks(self, name: str) -> int:
        """Controller ticks (``ExoController._step`` calls: one per SEA tick when sub-stepped,
        else one per physics step) between two ticks of loop ``name``; :meth:`every` when
        ``sea_substeps`` is 1."""
        return int(round(self.physics_hz * self.sea_substeps / getattr(self, name)))

    def as_dict(self, checked: bool = True) -> dict[str, float]:
        """The rates (Hz) as floats (``sea_substeps`` is a count, not a rate: left out)."""
        d = {k: v for k, v in asdict(self).items() if k != "sea_substeps"}
        return {k: float(v) for k, v in d.items()} if checked else d
