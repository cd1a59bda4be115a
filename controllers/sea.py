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
from dataclasses import asdict, dataclass, replace

import numpy as np

from exolift.sim.exo import (
    CURRENT_NOISE_A,
    GEAR_BACKLASH_RAD,
    GEAR_COULOMB_FRICTION_NM,
    GEAR_LOAD_FRICTION,
    GEAR_RATIO,
    MAX_CURRENT_A,
    MAX_MOTOR_SPEED_RAD_S,
    MOTOR_COGGING_NM,
    MOTOR_COGGING_PERIODS_PER_REV,
    MOTOR_COULOMB_FRICTION_NM,
    MOTOR_ENCODER_COUNTS,
    MOTOR_TORQUE_CONSTANT_NM_A,
    MOTOR_VISCOUS_FRICTION_NMS_RAD,
    RATED_POWER_W,
    ROTOR_INERTIA_KG_M2,
    SEA_ENCODER_COUNTS,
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


#: Half-width (rad/s at the output) of the linear zone of the regularised Coulomb friction: below
#: it the friction is a stiff damper (Tc / this), so an explicit 1 kHz step does not chatter.
FRICTION_ZERO_SPEED_RAD_S = 0.05

#: The regularised Coulomb friction is a damper of slope ``Tc / w0`` within ``+-w0``; an
#: explicit step of it at the loop period ``dt`` on the output inertia ``J`` is stable without
#: overshoot for a slope up to ``J / dt``: ``w0`` widens to ``Tc dt / (this J)`` where the
#: (load-dependent) friction is large, so the slope stays at this fraction of ``J / dt``.
FRICTION_MAX_SLOPE_FRACTION = 0.5

#: MotorParams fields of the non-idealities (all zero: the ideal actuator).
NON_IDEAL_FIELDS = (
    "coulomb_friction_nm",
    "viscous_friction_nms_rad",
    "gear_coulomb_friction_nm",
    "gear_load_friction",
    "cogging_nm",
    "motor_encoder_counts",
    "sea_encoder_counts",
    "current_noise_a",
    "backlash_rad",
)


@dataclass(frozen=True)
class MotorParams:
    """The RMD-L-5015-class motor with the D-SEA reduction (sim/exo.py's constants), and its
    non-idealities: each 0 switches it off; all are on by default at the class values of
    sim/exo.py (sources there; :meth:`class_values` is the same), :meth:`ideal` is the actuator
    without them:

    * ``coulomb_friction_nm``, ``viscous_friction_nms_rad``: rotor-side friction, reflected
      to the output as ``N Tc`` and ``N^2 b``; ``gear_coulomb_friction_nm`` at the gear output;
    * ``gear_load_friction``: the gearhead's load-dependent (tooth-mesh) friction, ``mu |tau_s|``
      at the output (``mu`` < 1; from the gearhead's efficiency, sim/exo.py);
    * ``cogging_nm``: rotor-side cogging ``A sin(n phi)``, ``n = cogging_periods_per_rev``
      periods per rotor revolution (``N A`` at the output);
    * ``motor_encoder_counts`` (per rotor revolution; the speed is counts differenced per tick)
      and ``sea_encoder_counts`` (spring deflection, per revolution): quantisation
      ``2 pi / counts``;
    * ``current_noise_a``: current-sensor noise (1 sigma); the drive's current loop follows
      the noisy measurement, so the delivered current is off by the previous tick's noise;
      seeded by ``noise_seed`` or the ``rng`` argument of :class:`MotorModel`;
    * ``backlash_rad``: must stay 0 (not modelled; why: sim/exo.py ``GEAR_BACKLASH_RAD``).
    """

    kt_nm_a: float = MOTOR_TORQUE_CONSTANT_NM_A
    gear_ratio: float = GEAR_RATIO
    max_current_a: float = MAX_CURRENT_A
    max_rotor_speed_rad_s: float = MAX_MOTOR_SPEED_RAD_S
    rated_power_w: float = RATED_POWER_W
    # on by default at the class values (a real device has them; docs/controllers.md,
    # "Actuator non-idealities"); ideal() switches them off
    coulomb_friction_nm: float = MOTOR_COULOMB_FRICTION_NM
    viscous_friction_nms_rad: float = MOTOR_VISCOUS_FRICTION_NMS_RAD
    gear_coulomb_friction_nm: float = GEAR_COULOMB_FRICTION_NM
    gear_load_friction: float = GEAR_LOAD_FRICTION
    cogging_nm: float = MOTOR_COGGING_NM
    cogging_periods_per_rev: int = MOTOR_COGGING_PERIODS_PER_REV
    motor_encoder_counts: int = MOTOR_ENCODER_COUNTS
    sea_encoder_counts: int = SEA_ENCODER_COUNTS
    current_noise_a: float = CURRENT_NOISE_A
    noise_seed: int = 0
    backlash_rad: float = GEAR_BACKLASH_RAD

    def __post_init__(self) -> None:
        from exolift.errors import ExoliftError

        for name in (
            "kt_nm_a",
            "gear_ratio",
            "max_current_a",
            "max_rotor_speed_rad_s",
            "rated_power_w",
        ):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not (math.isfinite(v) and v > 0)
            ):
                raise ExoliftError(
                    f"MotorParams.{name}={v!r} must be a finite number > 0 (a motor's rating; "
                    "sim/exo.py has the class values)"
                )
        for name in NON_IDEAL_FIELDS:
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ExoliftError(f"MotorParams.{name}={v!r} must be finite and >= 0 (0: off)")
        if self.backlash_rad != 0.0:
            raise ExoliftError(
                "MotorParams.backlash_rad is not modelled (the plant has no rotor degree of "
                "freedom apart from the gear output); leave it 0"
            )
        if self.gear_load_friction >= 1.0:
            raise ExoliftError(
                f"MotorParams.gear_load_friction={self.gear_load_friction!r} must be < 1 "
                "(a fraction of the transmitted torque; 1/efficiency - 1)"
            )
        if self.cogging_nm and self.cogging_periods_per_rev < 1:
            raise ExoliftError("MotorParams.cogging_periods_per_rev must be >= 1 with cogging")

    @classmethod
    def class_values(cls, **kw) -> MotorParams:
        """All non-idealities at the class values of sim/exo.py (sources there)."""
        return cls(
            **{
                "coulomb_friction_nm": MOTOR_COULOMB_FRICTION_NM,
                "viscous_friction_nms_rad": MOTOR_VISCOUS_FRICTION_NMS_RAD,
                "gear_coulomb_friction_nm": GEAR_COULOMB_FRICTION_NM,
                "gear_load_friction": GEAR_LOAD_FRICTION,
                "cogging_nm": MOTOR_COGGING_NM,
                "cogging_periods_per_rev": MOTOR_COGGING_PERIODS_PER_REV,
                "motor_encoder_counts": MOTOR_ENCODER_COUNTS,
                "sea_encoder_counts": SEA_ENCODER_COUNTS,
                "current_noise_a": CURRENT_NOISE_A,
                "backlash_rad": GEAR_BACKLASH_RAD,
                **kw,
            }
        )

    @classmethod
    def ideal(cls, **kw) -> MotorParams:
        """The actuator without friction, cogging, quantisation or noise (limits kept)."""
        return cls(**{**{k: 0 for k in NON_IDEAL_FIELDS}, **kw})

    def without(self, *names: str) -> MotorParams:
        """A copy with the named non-idealities switched off."""
        return replace(self, **{n: 0 for n in names})

    @property
    def is_ideal(self) -> bool:
        return not any(getattr(self, k) for k in NON_IDEAL_FIELDS)

    @property
    def torque_per_amp(self) -> float:
        """Output torque per ampere, Kt * N (Nm/A): the actuator's gear."""
        return self.kt_nm_a * self.gear_ratio

    @property
    def coulomb_out_nm(self) -> float:
        """Coulomb friction at the gear output: rotor's reflected (N Tc) plus the gear's (Nm)."""
        return self.gear_ratio * self.coulomb_friction_nm + self.gear_coulomb_friction_nm

    @property
    def viscous_out_nms_rad(self) -> float:
        """Viscous friction at the gear output, N^2 b (Nm s/rad)."""
        return self.gear_ratio**2 * self.viscous_friction_nms_rad

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def quantise(x: float, step: float) -> float:
    """``x`` rounded to the nearest multiple of ``step`` (half up); ``step`` 0: ``x``."""
    if step <= 0.0:
        return x
    return step * math.floor(x / step + 0.5)


class MotorModel:
    """The actuator: current limits of the motor, and its non-idealities.

    Limits (:meth:`limit`): +-max current, the power envelope ``|tau_out * omega_out| <= P``
    (i.e. ``|i| <= P / (Kt N |omega_out|)``, motoring and braking alike), and no current that
    accelerates the rotor beyond its speed limit.

    Non-idealities (:class:`MotorParams`), all at the gear output: friction
    (:meth:`friction_torque`), cogging (:meth:`cogging_torque`), encoder quantisation
    (:meth:`sense_spring_torque`, :meth:`sense_speed`) and current noise (:meth:`apply`, which
    turns the commanded current into the torque-equivalent current the plant's ``motor``
    actuator, gear ``Kt N``, takes). ``rng``: seed or generator of the noise (default
    ``params.noise_seed``); :meth:`reset` restarts it, so runs from a reset repeat exactly.
    """

    __slots__ = (
        "p",
        "ktn",
        "imax",
        "wmax_out",
        "pmax",
        "ideal",
        "tc_out",
        "b_out",
        "mu_load",
        "slope_max",
        "cog_out",
        "cog_n_out",
        "motor_step_out",
        "defl_step",
        "_rng_arg",
        "rng",
        "angle_out",
        "_counts_prev",
        "_noise_prev",
        "_omega_prev",
        "passive_a",
    )

    def __init__(
        self,
        params: MotorParams | None = None,
        rng: int | np.random.Generator | None = None,
        dt_s: float = 0.001,
    ) -> None:
        self.p = p = params or MotorParams()
        # the steepest friction slope an explicit step at dt_s takes (Nm s/rad, output)
        self.slope_max = FRICTION_MAX_SLOPE_FRACTION * ROTOR_INERTIA_KG_M2 * p.gear_ratio**2 / dt_s
        self.ktn = p.torque_per_amp
        self.imax = p.max_current_a
        self.wmax_out = p.max_rotor_speed_rad_s / p.gear_ratio
        self.pmax = p.rated_power_w
        self.ideal = p.is_ideal
        self.tc_out = p.coulomb_out_nm
        self.b_out = p.viscous_out_nms_rad
        self.mu_load = p.gear_load_friction
        self.cog_out = p.gear_ratio * p.cogging_nm  # amplitude at the output (Nm)
        self.cog_n_out = p.gear_ratio * p.cogging_periods_per_rev  # periods per output rad*2pi
        # quantisation steps: the motor encoder's at the output, the spring encoder's
        self.motor_step_out = (
            2 * math.pi / (p.motor_encoder_counts * p.gear_ratio) if p.motor_encoder_counts else 0.0
        )
        self.defl_step = 2 * math.pi / p.sea_encoder_counts if p.sea_encoder_counts else 0.0
        self._rng_arg = rng
        self.reset()

    def reset(self) -> None:
        """Rotor angle 0, encoder at rest, noise stream restarted."""
        rng = self._rng_arg
        if isinstance(rng, np.random.Generator):
            self.rng = rng
        else:
            self.rng = np.random.default_rng(self.p.noise_seed if rng is None else rng)
        self.angle_out = 0.0
        self._counts_prev = 0.0
        self._noise_prev = 0.0
        self._omega_prev = 0.0
        self.passive_a = 0.0

    # -- the non-idealities, each a pure function of its inputs ------------------------------
    def friction_torque(self, omega_out: float, load_nm: float = 0.0) -> float:
        """Friction torque at the gear output (Nm) for output speed ``omega_out`` (rad/s) and
        the torque the gear transmits ``load_nm`` (the spring torque):
        ``-((Tc_out + mu |load|) sgn(omega) + b_out omega)``, ``Tc_out = N Tc + Tc_gear``,
        ``b_out = N^2 b``; ``sgn`` is linear within +-FRICTION_ZERO_SPEED_RAD_S (wider where the
        friction is large: FRICTION_MAX_SLOPE_FRACTION)."""
        tc = self.tc_out
        if self.mu_load and math.isfinite(load_nm):
            tc += self.mu_load * abs(load_nm)
        w0 = max(FRICTION_ZERO_SPEED_RAD_S, tc / self.slope_max)
        x = omega_out / w0
        sgn = 1.0 if x >= 1.0 else (-1.0 if x <= -1.0 else x)
        return -(tc * sgn + self.b_out * omega_out)

    def cogging_torque(self, angle_out: float, delta_out: float = 0.0) -> float:
        """Cogging torque at the output (Nm), ``N A sin(n N angle_out)`` (``n`` periods per
        rotor revolution); with ``delta_out`` (the angle travelled in the tick) its mean over
        ``[angle, angle + delta]``: the impulse of a ripple faster than the loop is kept, not
        aliased."""
        if not self.cog_out:
            return 0.0
        n = self.cog_n_out
        x = n * delta_out
        if not (math.isfinite(x) and math.isfinite(angle_out)):  # an absurd speed: no ripple
            return 0.0
        if abs(x) < 1e-6:
            return self.cog_out * math.sin(n * (angle_out + 0.5 * delta_out))
        a = n * angle_out
        return self.cog_out * (math.cos(a) - math.cos(a + x)) / x

    def sense_spring_torque(self, tau_s: float, stiffness: float) -> float:
        """The spring torque as the quantised deflection encoder reports it."""
        if not self.defl_step or not math.isfinite(tau_s):
            return tau_s
        return stiffness * quantise(tau_s / stiffness, self.defl_step)

    def advance(self, omega_out: float, dt: float, angle_out: float | None = None) -> float:
        """Move the rotor (angle ``angle_out`` when known, else integrate ``omega_out``); returns
        the output speed the motor encoder reports (counts differenced over ``dt``)."""
        if angle_out is None:  # the speed held over the last tick
            angle_out = self.angle_out + self._omega_prev * dt
        if not math.isfinite(angle_out) or (
            self.motor_step_out and not math.isfinite(angle_out / self.motor_step_out)
        ):
            # the angle overflowed (absurd speeds held): the encoder reports no speed, which
            # the cascade's sensor checks refuse, and the rotor angle stays at its last value
            self._omega_prev = 0.0
            return float("nan")
        self.angle_out = angle_out
        self._omega_prev = omega_out if math.isfinite(omega_out) else 0.0
        if not self.motor_step_out:
            return omega_out
        c = math.floor(angle_out / self.motor_step_out + 0.5)
        w = (c - self._counts_prev) * self.motor_step_out / dt
        self._counts_prev = c
        return w if math.isfinite(omega_out) else omega_out

    def apply(
        self, i_cmd: float, omega_out: float, delta_out: float = 0.0, load_nm: float = 0.0
    ) -> float:
        """The torque-equivalent current the plant's actuator takes for commanded current
        ``i_cmd``: the delivered current (off by the previous tick's sensor noise) plus
        (friction at the gear load ``load_nm`` + cogging over ``[angle, angle + delta_out]``)
        / (Kt N), within +-max current."""
        if self.ideal:
            return i_cmd
        i = i_cmd - self._noise_prev
        if self.p.current_noise_a:
            self._noise_prev = float(self.rng.normal(0.0, self.p.current_noise_a))
        tau = self.cogging_torque(self.angle_out, delta_out)
        if math.isfinite(omega_out):
            tau += self.friction_torque(omega_out, load_nm)
        self.passive_a = tau / self.ktn  # the mechanical part (acts without winding current)
        i += self.passive_a
        return min(max(i, -self.imax), self.imax)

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
    """PID (+ DOB) on the spring torque, commanding motor current at period ``dt_s``.

    ``motor``: the actuator's :class:`MotorParams`; None (the loop on its own: the bench and
    the design figures) is :meth:`MotorParams.ideal`; the device's cascade passes
    ``MotorParams()``, the class values."""

    def __init__(
        self,
        *,
        dt_s: float,
        sea: SeaParams | None = None,
        gains: SeaGains | None = None,
        motor: MotorParams | None = None,
        dob: bool = True,
        rng: int | np.random.Generator | None = None,
    ) -> None:
        self.dt = float(dt_s)
        self.sea = sea or SeaParams()
        self.gains = gains or SeaGains()
        # the loop on its own (the bench, the design figures) drives the ideal actuator unless
        # given one; the device (controllers/cascade.py) gives MotorParams(), the class values
        self.motor = MotorModel(MotorParams.ideal() if motor is None else motor, rng, self.dt)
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

    def reset(self, tau_s0: float = 0.0, *, actuator: bool = True) -> None:
        """Loop states at rest at spring torque ``tau_s0``; ``actuator``: the motor model too
        (rotor angle, encoder, noise stream restarted)."""
        if actuator:
            self.motor.reset()
        self.applied = 0.0
        self._d_filter.reset((self.gains.d_setpoint_weight - 1.0) * tau_s0)
        self._q_pinv.reset(tau_s0)
        self._q_u.reset(tau_s0)
        self.integral = 0.0
        self.u_prev = tau_s0
        self.w_hat = 0.0
        self.current = 0.0
        self.flags = 0

    def step(
        self,
        tau_ref: float,
        tau_s: float,
        omega_out: float,
        angle_out: float | None = None,
        load_nm: float | None = None,
    ) -> float:
        """One loop tick: reference and true spring torque (Nm), output speed (rad/s) and,
        when known, output angle (rad; else integrated from the speed) -> the current for the
        plant's ``motor`` actuator (A).

        The loop sees the spring torque and speed through the encoders' quantisation; the
        return is the commanded current (``self.current``, after the limits) as the actuator
        delivers it: with current noise, friction and cogging as torque-equivalent current
        (``self.applied``; equal to ``self.current`` with :meth:`MotorParams.ideal`).
        ``self.w_hat`` is the DOB estimate (Nm), ``self.flags`` the motor limits hit.
        ``load_nm``: the torque the gear transmits, for its load-dependent friction (default
        ``tau_s``, the true spring torque)."""
        g = self.gains
        motor = self.motor
        omega_true = omega_out
        load = tau_s if load_nm is None else load_nm
        if not motor.ideal:
            tau_s = motor.sense_spring_torque(tau_s, self.sea.stiffness_nm_rad)
            omega_out = motor.advance(omega_out, self.dt, angle_out)
        e = tau_ref - tau_s
        de = self._d_filter(g.d_setpoint_weight * tau_ref - tau_s)
        u = g.feedforward * tau_ref + g.kp * e + g.ki * self.integral + g.kd * de
        if self.dob:
            w = self._q_pinv(tau_s) - self._q_u(self.u_prev)
            self.w_hat = w
            u -= w
        ktn = motor.ktn
        i, flags = motor.limit(u / ktn, omega_out)
        if flags & NON_FINITE:  # a state blew up (non-finite input): start the loop afresh
            self.reset(tau_s if math.isfinite(tau_s) else 0.0, actuator=False)
            self.current, self.flags = 0.0, flags
            motor.passive_a = 0.0
            return 0.0
        if not flags or e * u < 0.0:  # conditional integration (anti-windup)
            self.integral += e * self.dt
        self.u_prev = i * ktn
        self.current, self.flags = i, flags
        self.applied = a = motor.apply(i, omega_true, omega_true * self.dt, load)
        return a

    def open_loop(self, tau_ref: float, omega_out: float, load_nm: float = 0.0) -> float:
        """Feed-forward current only (used when the spring torque cannot be trusted); resets
        the loop's states (the actuator's non-idealities still act)."""
        self.reset(actuator=False)
        motor = self.motor
        omega_meas = omega_out if motor.ideal else motor.advance(omega_out, self.dt)
        i, flags = motor.limit(tau_ref / motor.ktn, omega_meas)
        self.current, self.flags = i, flags
        self.applied = a = motor.apply(i, omega_out, omega_out * self.dt, load_nm)
        return a

    def parameters(self) -> dict:
        return {
            **{f"sea_{k}": v for k, v in self.gains.as_dict().items()},
            "sea_dob": self.dob,
            "sea_nominal": self.sea.as_dict(),
            "motor": self.motor.p.as_dict(),
        }
