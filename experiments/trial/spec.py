"""What a trial runs: :class:`TrialSpec` (protocol, condition, payload, subject, seeds, rates)."""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

from exolift.errors import ExoliftError
from exolift.sim.anthropometry import Subject
from exolift.sim.motion import MotionParams
from exolift.vocabulary import CONDITIONS, PAYLOADS_KG, PROTOCOLS

#: The paper's protocols plus ``hold`` (a static hold of a posture, for the checks).
TRIAL_PROTOCOLS = (*PROTOCOLS, "hold")


class TrialError(ExoliftError):
    """Bad trial settings."""


@dataclass(frozen=True)
class TrackingGains:
    """Computed-torque feedback: natural frequency (rad/s) and damping ratio of the error."""

    omega_n: float = 20.0
    zeta: float = 1.0


@dataclass
class TrialSpec:
    """What a trial runs. ``exo_drive`` decides what drives the exoskeleton (see ExoDrive)."""

    protocol: str = "baseline"
    condition: str = "no_exo"
    payload_kg: float = 10.0
    subject: Subject = field(default_factory=lambda: Subject(height_m=1.76, mass_kg=72.0))
    seed: int = 0
    motion: MotionParams = field(default_factory=MotionParams)
    physics_dt_s: float = 0.001
    log_hz: float = 200.0
    tracking: TrackingGains = field(default_factory=TrackingGains)
    box_type: str | None = None  # baseline: the box's type (default: first training type)
    hold_depth: float = 0.5  # "hold" protocol (static hold of a posture, for checks): depth
    human_control_hz: float = 250.0  # rate of the computed-torque update of the human
    #: seed of the subject's own way of moving and of its calibration (None: from the subject's
    #: id and body), so a subject lifts alike in all its conditions; ``seed`` drives the noise
    subject_seed: int | None = None
    #: validation boxes of the held-out types and layouts (never seen by the vision models)
    held_out_boxes: bool = False

    def __post_init__(self) -> None:
        if self.protocol not in TRIAL_PROTOCOLS:
            raise TrialError(f"unknown protocol {self.protocol!r}; use baseline or validation")
        if self.condition not in CONDITIONS:
            raise TrialError(
                f"unknown condition {self.condition!r}; use one of {', '.join(CONDITIONS)}"
            )
        if self.protocol != "validation" and self.payload_kg not in PAYLOADS_KG:
            raise TrialError(
                f"payload {self.payload_kg:g} kg is not one of 5, 10, 15; pass --payload-kg 5|10|15"
            )
        steps_per_ctl = 1.0 / (self.physics_dt_s * self.human_control_hz)
        if abs(steps_per_ctl - round(steps_per_ctl)) > 1e-9 or round(steps_per_ctl) < 1:
            raise TrialError(
                f"human control rate {self.human_control_hz:g} Hz is not an integer divisor of "
                f"the physics rate {1 / self.physics_dt_s:g} Hz; choose e.g. 250 or 500 Hz"
            )
        steps_per_log = 1.0 / (self.physics_dt_s * self.log_hz)
        if abs(steps_per_log - round(steps_per_log)) > 1e-9 or round(steps_per_log) < 1:
            raise TrialError(
                f"log rate {self.log_hz:g} Hz is not an integer divisor of the physics rate "
                f"{1 / self.physics_dt_s:g} Hz; choose e.g. 100 or 200 Hz"
            )

    @property
    def exo(self) -> bool:
        return self.condition != "no_exo"

    @property
    def motion_seed(self) -> int:
        if self.subject_seed is not None:
            return int(self.subject_seed)
        key = f"{self.subject.id}|{self.subject.height_m:.6f}|{self.subject.mass_kg:.6f}"
        return zlib.crc32(key.encode())
