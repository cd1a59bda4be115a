"""Low level: motor model and the SEA torque controller (PID on the spring torque + DOB).

Plant (hips held): the gearbox output (inertia ``J`` = rotor inertia * N^2, the ``motor``
joint's armature) drives the hips through the spring ``K`` (with damping ``b``)::

    J qdd_m = tau_m - K d - b dd,   d = q_m - (q_hl + q_hr)/2,   tau_s = K d
    => tau_s = P(s) (tau_m + w),     P_n(s) = K / (J s^2 + b s + K)

``w`` lumps what the nominal model leaves out: output-side (hip) motion (``-J qdd_hip``),
motor friction and damping, gear losses. ``P_n`` has a lightly damped pole pair at
``sqrt(K/J)`` = 76 rad/s (12.1 Hz, damping ratio 0.04).

Controller, at ``dt`` (the SEA rate)::

    e      = tau_ref - tau_s
    u_pid  = tau_ref + kp e + ki int(e) + kd D(c tau_ref - tau_s)   (feed-forward, P_n(0) = 1)
    w_hat  = Q(s) P_n^{-1}(s) tau_s - Q(s) z^{-1} u     (disturbance observer)
    u      = limits(u_pid - w_hat),   i_cmd = u / (Kt N)

``D`` is a derivative filtered at ``d_cutoff_hz`` with set-point weight ``c``
(``d_setpoint_weight``: 0 derivative on the measurement, no kick on steps; 1 on the error);
``Q(s) = wq^2 / (s^2 + 2 zeta wq s + wq^2)``
(relative degree 2 makes ``Q P_n^{-1}`` proper). Every continuous block is discretised by the
bilinear transform. The DOB sees the torque actually applied (after the motor limits), so
saturation does not wind it up; the integrator is frozen while the output saturates.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from exolift.sim.exo import (
    GEAR_RATIO,
    MAX_CURRENT_A,
    MAX_MOTOR_SPEED_RAD_S,
    MOTOR_TORQUE_CONSTANT_NM_A,
    RATED_POWER_W,
    ROTOR_INERTIA_KG_M2,
)

# limit flags of MotorModel.limit
CURRENT_LIMIT = 1
POWER_LIMIT = 2
SPEED_LIMIT = 4
NON_FINITE = 8
LIMIT_NAMES = {
    CURRENT_LIMIT: "current_limit",
    POWER_LIMIT: "power_limit",
    SPEED_LIMIT: "speed_limit",
    NON_FINITE: "non_finite_current",
}


@dataclass(frozen=True)
class MotorParams:
    """The RMD-L-5015-class motor with the D-SEA reduction (sim/exo.py's constants)."""

    kt_nm_a: float = MOTOR_TORQUE_CONSTANT_NM_A
    gear_ratio: float = GEAR_RATIO
    max_current_a: float = MAX_CURRENT_A
    max_rotor_speed_rad_s: float = MAX_MOTOR_SPEED_RAD_S
    rated_power_w: float = RATED_POWER_W

    @property
    def torque_per_amp(self) -> float:
        """Output torque per ampere, Kt * N (Nm/A): the actuator's gear."""
        return self.kt_nm_a * self.gear_ratio

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


class MotorModel:
    """Current limits of the motor: +-max current, the power envelope
    ``|tau_out * omega_out| <= P`` (i.e. ``|i| <= P / (Kt N |omega_out|)``, motoring and
    braking alike), and no current that accelerates the rotor beyond its speed limit."""

    __slots__ = ("p", "ktn", "imax", "wmax_out", "pmax")

    def __init__(self, params: MotorParams | None = None) -> None:
        self.p = params or MotorParams()
        self.ktn = self.p.torque_per_amp
        self.imax = self.p.max_current_a
        self.wmax_out = self.p.max_rotor_speed_rad_s / self.p.gear_ratio
        self.pmax = self.p.rated_power_w

    def limit(self, i_cmd: float, omega_out: float) -> tuple[float, int]:
        """(allowed current A, flags of the limits that cut it) for a commanded current and the
        gearbox output speed (rad/s)."""
        flags = 0
        i = i_cmd
        if not (math.isfinite(i) and math.isfinite(omega_out)):
            return 0.0, NON_FINITE
        if i > self.imax:
            i, flags = self.imax, CURRENT_LIMIT
        elif i < -self.imax:
            i, flags = -self.imax, CURRENT_LIMIT
        w = abs(omega_out)
        if w >= self.wmax_out and i * omega_out > 0.0:
            return 0.0, flags | SPEED_LIMIT
        if w > 0.0:
            ilim = self.pmax / (self.ktn * w)
            if i > ilim:
                i, flags = ilim, flags | POWER_LIMIT
            elif i < -ilim:
                i, flags = -ilim, flags | POWER_LIMIT
        return i, flags


def bilinear_biquad(num, den, dt: float) -> tuple[tuple[float, float, float], tuple[float, float]]:
    """Tustin discretisation of ``(n2 s^2 + n1 s + n0) / (d2 s^2 + d1 s + d0)``:
    ``(b0, b1, b2), (a1, a2)`` with ``a0 = 1``."""
    n2, n1, n0 = num
    d2, d1, d0 = den
    c = 2.0 / dt
    c2 = c * c
    B = (n2 * c2 + n1 * c + n0, 2.0 * (n0 - n2 * c2), n2 * c2 - n1 * c + n0)
    A = (d2 * c2 + d1 * c + d0, 2.0 * (d0 - d2 * c2), d2 * c2 - d1 * c + d0)
    return (B[0] / A[0], B[1] / A[0], B[2] / A[0]), (A[1] / A[0], A[2] / A[0])


class Biquad:
    """Direct form II transposed second-order section."""

    __slots__ = ("b0", "b1", "b2", "a1", "a2", "s1", "s2")

    def __init__(self, b, a) -> None:
        self.b0, self.b1, self.b2 = b
        self.a1, self.a2 = a
        self.s1 = self.s2 = 0.0

    def reset(self, x0: float = 0.0) -> None:
        """Steady state for a constant input ``x0``."""
        g = (self.b0 + self.b1 + self.b2) / (1.0 + self.a1 + self.a2)
        y0 = g * x0
        self.s2 = self.b2 * x0 - self.a2 * y0
        self.s1 = self.b1 * x0 - self.a1 * y0 + self.s2

    def __call__(self, x: float) -> float:
        y = self.b0 * x + self.s1
        self.s1 = self.b1 * x - self.a1 * y + self.s2
        self.s2 = self.b2 * x - self.a2 * y
        return y


@dataclass(frozen=True)
class SeaParams:
    """Nominal SEA model ``P_n``: stiffness (Nm/rad), output-side inertia (kg m^2: rotor
    inertia * N^2 plus the rotor body), spring damping (Nm s/rad)."""

    stiffness_nm_rad: float = 300.0
    inertia_kg_m2: float = ROTOR_INERTIA_KG_M2 * GEAR_RATIO**2 + 1.0e-5
    damping_nms_rad: float = 0.3

    @property
    def natural_hz(self) -> float:
        return math.sqrt(self.stiffness_nm_rad / self.inertia_kg_m2) / (2 * math.pi)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class SeaGains:
    """PID and DOB gains (kp -, ki 1/s, kd s; cut-offs Hz). See docs/controllers.md."""

    kp: float = 6.0
    ki: float = 20.0
    kd: float = 0.048
    d_cutoff_hz: float = 80.0
    d_setpoint_weight: float = 0.0
    feedforward: float = 1.0
    dob_cutoff_hz: float = 25.0
    dob_zeta: float = 0.7071

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


class SeaController:
    """PID (+ DOB) on the spring torque, commanding motor current at period ``dt_s``."""

    def __init__(
        self,
        *,
        dt_s: float,
        sea: SeaParams | None = None,
        gains: SeaGains | None = None,
        motor: MotorParams | None = None,
        dob: bool = True,
    ) -> None:
        self.dt = float(dt_s)
        self.sea = sea or SeaParams()
        self.gains = gains or SeaGains()
        self.motor = MotorModel(motor)
        self.dob = bool(dob)
        g, s = self.gains, self.sea
        wd = 2 * math.pi * g.d_cutoff_hz
        # D(s) = s / (s / wd + 1)
        self._d_filter = Biquad(*bilinear_biquad((0.0, 1.0, 0.0), (0.0, 1.0 / wd, 1.0), self.dt))
        wq = 2 * math.pi * g.dob_cutoff_hz
        qden = (1.0, 2.0 * g.dob_zeta * wq, wq * wq)
        K, J, b = s.stiffness_nm_rad, s.inertia_kg_m2, s.damping_nms_rad
        self._q_pinv = Biquad(
            *bilinear_biquad((wq * wq * J / K, wq * wq * b / K, wq * wq), qden, self.dt)
        )
        self._q_u = Biquad(*bilinear_biquad((0.0, 0.0, wq * wq), qden, self.dt))
        self.reset()

    def reset(self, tau_s0: float = 0.0) -> None:
        self._d_filter.reset((self.gains.d_setpoint_weight - 1.0) * tau_s0)
        self._q_pinv.reset(tau_s0)
        self._q_u.reset(tau_s0)
        self.integral = 0.0
        self.u_prev = tau_s0
        self.w_hat = 0.0
        self.current = 0.0
        self.flags = 0

    def step(self, tau_ref: float, tau_s: float, omega_out: float) -> float:
        """One loop tick: reference and measured spring torque (Nm), output speed (rad/s) ->
        motor current (A). ``self.w_hat`` is the DOB estimate (Nm), ``self.flags`` the motor
        limits hit."""
        g = self.gains
        e = tau_ref - tau_s
        de = self._d_filter(g.d_setpoint_weight * tau_ref - tau_s)
        u = g.feedforward * tau_ref + g.kp * e + g.ki * self.integral + g.kd * de
        if self.dob:
            w = self._q_pinv(tau_s) - self._q_u(self.u_prev)
            self.w_hat = w
            u -= w
        ktn = self.motor.ktn
        i, flags = self.motor.limit(u / ktn, omega_out)
        if flags & NON_FINITE:  # a state blew up (non-finite input): start the loop afresh
            self.reset(tau_s if math.isfinite(tau_s) else 0.0)
            self.current, self.flags = 0.0, flags
            return 0.0
        if not flags or e * u < 0.0:  # conditional integration (anti-windup)
            self.integral += e * self.dt
        self.u_prev = i * ktn
        self.current, self.flags = i, flags
        return i

    def open_loop(self, tau_ref: float, omega_out: float) -> float:
        """Feed-forward current only (used when the spring torque cannot be trusted); resets
        the loop's states."""
        self.reset()
        i, flags = self.motor.limit(tau_ref / self.motor.ktn, omega_out)
        self.current, self.flags = i, flags
        return i

    def parameters(self) -> dict:
        return {
            **{f"sea_{k}": v for k, v in self.gains.as_dict().items()},
            "sea_dob": self.dob,
            "sea_nominal": self.sea.as_dict(),
            "motor": self.motor.p.as_dict(),
        }
