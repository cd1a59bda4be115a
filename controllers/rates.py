"""Explicit loop rates of the controller cascade, validated once at start-up.

Every loop runs inside the physics loop, so each rate must divide the physics rate exactly (a
loop at ``r`` Hz runs every ``physics_hz / r`` physics steps). The SEA torque loop must run at
1 kHz or faster; the mid-level law no faster than the SEA loop; perception no faster than the
mid-level law.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from exolift.errors import ExoliftError

MIN_SEA_HZ = 1000.0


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
    """

    physics_hz: float = 1000.0
    sea_hz: float = 1000.0
    imu_hz: float = 100.0
    mid_hz: float = 100.0
    perception_hz: float = 10.0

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

    def validate(self, physics_dt: float | None = None) -> Rates:
        """Check the rates; raise :class:`RateError` (one line naming the fix) if they fail."""
        for name, value in asdict(self).items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise RateError(f"rate {name}={value!r} must be a positive number of Hz")
        if physics_dt is not None and abs(self.physics_hz * physics_dt - 1.0) > 1e-6:
            raise RateError(
                f"physics_hz={self.physics_hz:g} does not match the model timestep "
                f"{physics_dt:g} s; "
                f"set physics_hz={1.0 / physics_dt:g}"
            )
        for name in ("sea_hz", "imu_hz", "mid_hz", "perception_hz"):
            value = getattr(self, name)
            ratio = self.physics_hz / value
            if value > self.physics_hz * (1 + 1e-9) or abs(ratio - round(ratio)) > 1e-6 * ratio:
                raise RateError(
                    f"{name}={value:g} Hz is not an integer divisor of "
                    f"physics_hz={self.physics_hz:g} Hz; "
                    f"pick one of {_divisors_hz(self.physics_hz)} Hz or change the physics timestep"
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

    def every(self, name: str) -> int:
        """Physics steps between two ticks of loop ``name`` (e.g. ``"sea_hz"``)."""
        return int(round(self.physics_hz / getattr(self, name)))

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}
