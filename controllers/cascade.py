"""The whole cascade: IMU -> estimator -> mid-level law -> payload gain -> safety -> SEA loop.

:class:`ExoController` is called once per physics step, with MuJoCo's sensors either as a dict
(:meth:`ExoController.step`) or straight from ``mjData`` (:meth:`ExoController.step_mujoco`,
which also writes ``data.ctrl``). Loops run at the :class:`~controllers.rates.Rates` they are
given, counted in physics ticks from :meth:`reset`:

* every ``physics/imu`` ticks: an IMU sample and the trunk estimator update;
* every ``physics/mid`` ticks: ``tau_cmd`` (the law), ``k_pyl`` (the policy) and ``tau_adj``;
* every ``physics/sea`` ticks: the watchdog, the torque / torque-rate limits, the SEA loop, one
  log row; the motor current is held in between.

Sensor dict keys (the MuJoCo sensor names without the ``exo/`` prefix): ``imu_gyro`` (3),
``imu_accel`` (3), ``sea_deflection``, ``motor_velocity``; optional ``imu_stamp_s`` and
``sea_stamp_s``: when the values were sampled (for the staleness check; default: now).

User controllers (:mod:`controllers.interface`) take the place of one level: ``law`` (an
:class:`~controllers.interface.AssistanceLaw` instead of the paper's law), ``policy`` (a
:class:`~controllers.interface.PayloadPolicy`), ``torque_loop`` (a
:class:`~controllers.interface.TorqueLoop` instead of the SEA PID + DOB) or ``cascade`` (a
:class:`~controllers.interface.CascadeController`: everything above the torque loop). The
safety layer is the controller's own and always stays between their output and the motor:
the watchdog's scale, the torque and torque-rate limits and the monitors act on every torque
reference; the motor model's current, power and speed limits (``MotorModel.limit``) and its
non-idealities on every current, whatever computed it.

Ablations (the ``--ablate`` names): ``dob`` (PID only), ``velocity_term`` (``k_theta*theta``
only), ``payload_gain`` (``k_pyl = 1``), ``sea`` (ideal torque source: the output is the hip
torque, both hips together, for ``exo/ideal_hip_l/r``, half each; motor current 0).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from exolift.controllers.estimation import COMPLEMENTARY_ALPHA, DERIVATIVE_TAU_S, TrunkEstimator
from exolift.controllers.faults import FaultInjector
from exolift.controllers.imu import ImuConfig, ImuModel
from exolift.controllers.interface import (
    AssistanceLaw,
    CascadeController,
    ControllerError,
    Observation,
    PayloadPolicy,
    TorqueLoop,
    check_ablations,
    checked_parameters,
)
from exolift.controllers.law import (
    AdaptivePolicy,
    LawParams,
    PaperLaw,
    PayloadGains,
    StaticPolicy,
)
from exolift.controllers.rates import Rates
from exolift.controllers.safety import (
    REACTIONS,
    SS1_TORQUE_RATE_FRACTION,
    FaultLog,
    Monitors,
    SafetyLimits,
    TorqueLimiter,
    Watchdog,
)
from exolift.controllers.sea import (
    LIMIT_NAMES,
    NON_FINITE,
    MotorParams,
    SeaController,
    SeaGains,
    SeaParams,
)
from exolift.errors import ExoliftError
from exolift.vocabulary import ABLATIONS

#: Columns of :meth:`ExoController.log_arrays` (the contract's controller columns, then extras).
LOG_COLUMNS = (
    "time_s",
    "theta_est_rad",
    "dtheta_est_rad_s",
    "ddtheta_est_rad_s2",
    "tau_cmd_nm",
    "k_pyl",
    "tau_adj_nm",
    "tau_spring_nm",
    "motor_current_a",
    "dob_estimate_nm",
    "tau_ref_nm",
    "assist_scale",
)
#: Safety columns of ``timeseries.parquet`` (the limited torque reference, the watchdog scale).
SAFETY_COLUMNS = ("tau_ref_limited_nm", "watchdog_scale")
#: The contract's controller columns (``timeseries.parquet``), in :data:`LOG_COLUMNS` order.
CONTRACT_COLUMNS = LOG_COLUMNS[1:10]
_LIMIT_BITS = tuple(LIMIT_NAMES.items())
#: Plausibility ranges of the sensors (beyond them a reading counts as a fault, "out_of_range"):
#: gyro +-2000 deg/s and accelerometer +-16 g (the IMU's full scale), spring deflection
#: +-0.5 rad (150 Nm, five times the nominal torque), motor output speed +-30 rad/s.
GYRO_RANGE_RAD_S = 34.9
ACCEL_RANGE_M_S2 = 157.0
DEFLECTION_RANGE_RAD = 0.5
SPEED_RANGE_RAD_S = 30.0
#: The motor driver's command timeout: with no new current command for this long (the control
#: loop overran), the driver switches the current off (safe torque off) until commands resume.
#: Class value: two SEA periods, the heartbeat/command timeout a 1 kHz current-mode servo
#: drive is set to (CANopen heartbeat consumer, e.g. maxon EPOS4 class).
COMMAND_TIMEOUT_S = 0.002
#: IMU plausibility monitors specific enough to latch the IMU out for the rest of the run.
LATCHED_IMU_MONITORS = frozenset(
    {"imu_gyro_noise", "imu_gyro_stuck", "imu_accel_stuck", "imu_gravity"}
)
#: Monitors whose reaction cuts the motor current (REACTIONS ``cut+...``).
CUT_MONITORS = frozenset({"over_torque", "torque_runaway", "motor_no_current", "loop_overrun"})


class SeaTorqueLoop(SeaController):
    """The paper's SEA loop (PID + DOB, :class:`~controllers.sea.SeaController`) as a
    :class:`~controllers.interface.TorqueLoop`: ``motor_current_a`` is its ``step``."""

    motor_current_a = SeaController.step


class ExoController:
    """The exoskeleton's controller cascade.

    Args:
        params: mid-level law gains.
        physics_dt: MuJoCo timestep (s); ``step`` must be called once per physics step.
        rates: loop rates; default :class:`Rates` at ``1/physics_dt`` (validated).
        ablations: any of :data:`ABLATIONS`.
        imu_config: IMU noise (default :class:`ImuConfig`; :meth:`ImuConfig.ideal` for none).
        seed: int (``reset`` replays the same noise) or a numpy Generator.
        payload_gains: ``k_pyl`` light / medium / heavy (default all 1; see
            :func:`controllers.law.calibrate_payload_gains`).
        policy: ``"adaptive"`` (level of the class reported, ``-1`` -> ``fallback_level``),
            ``"static"`` (``static_level`` always), or a policy object with ``gain(k)``.
        sea_gains, sea_params, motor, limits: low-level and safety settings.
        log: keep one row per SEA tick (:meth:`log_arrays`).
        law: an :class:`~controllers.interface.AssistanceLaw` in place of the paper's
            (:class:`~controllers.law.PaperLaw` of ``params``).
        user_policy: a user's :class:`~controllers.interface.PayloadPolicy` (replaces
            ``policy``).
        torque_loop: a :class:`~controllers.interface.TorqueLoop` in place of the SEA PID +
            DOB (the motor model, its limits and the fallbacks stay).
        cascade: a :class:`~controllers.interface.CascadeController` whose torque reference
            replaces ``tau_adj`` (the paper's law still runs: ``tau_cmd`` is logged and is in
            its :class:`~controllers.interface.Observation`).
        name: the user controller's import path (``summary.json`` ``controller.name``).
    """

    #: the trial's context for a cascade's observation: ``context(t, obs)`` sets its
    #: ``time_fraction``, ``cycle_fraction`` and ``phase`` (set by the trial's drive)
    context = None

    #: ``tau_adj`` in force instead of the law's ``tau_cmd * k_pyl`` (Nm), or None (the law).
    #: Set it with :meth:`override_tau_adj`; the watchdog scale, the limits, the SEA loop and
    #: the motor model act on it as on the law's output.
    tau_adj_override: float | None = None

    def __init__(
        self,
        params: LawParams | None = None,
        *,
        physics_dt: float,
        rates: Rates | None = None,
        ablations: Iterable[str] = (),
        imu_config: ImuConfig | None = None,
        seed: int | np.random.Generator = 0,
        payload_gains: PayloadGains | None = None,
        policy="adaptive",
        static_level: str = "light",
        fallback_level: str = "light",
        sea_gains: SeaGains | None = None,
        sea_params: SeaParams | None = None,
        motor: MotorParams | None = None,
        limits: SafetyLimits | None = None,
        log: bool = True,
        faults: FaultInjector | None = None,
        law: AssistanceLaw | None = None,
        user_policy: PayloadPolicy | None = None,
        torque_loop: TorqueLoop | None = None,
        cascade: CascadeController | None = None,
        name: str | None = None,
    ) -> None:
        self.params = params or LawParams()
        if rates is None:
            rates = Rates.for_timestep(physics_dt)
        self.rates = rates.validate(physics_dt)
        self.physics_dt = float(physics_dt)
        abl = tuple(dict.fromkeys(ablations))
        bad = [a for a in abl if a not in ABLATIONS]
        if bad:
            raise ExoliftError(f"unknown ablation {bad[0]!r}; choose from {', '.join(ABLATIONS)}")
        self.ablations = abl
        _check_user(law, AssistanceLaw, "law", "assistance_torque_nm")
        _check_user(torque_loop, TorqueLoop, "torque_loop", "motor_current_a")
        _check_user(cascade, CascadeController, "cascade", "torque_reference_nm")
        if law is not None:
            check_ablations("law", abl)
        if torque_loop is not None:
            check_ablations("torque_loop", abl)
        self.user_law = law
        self.law = (
            law
            if law is not None
            else PaperLaw(self.params, velocity_term="velocity_term" not in abl)
        )
        self._law_torque = self.law.assistance_torque_nm
        _check_user(user_policy, PayloadPolicy, "user_policy", "gain")
        self.user_policy = user_policy
        if user_policy is not None:
            policy = user_policy
        self.torque_loop = torque_loop
        self.cascade = cascade
        self.name = name
        self.obs = Observation()
        self._g = self._a = _ZERO3
        self.imu_config = imu_config or ImuConfig()
        self.seed = seed
        self.payload_gains = payload_gains or PayloadGains()
        if policy == "adaptive":
            policy = AdaptivePolicy(self.payload_gains, fallback_level)
        elif policy == "static":
            policy = StaticPolicy(self.payload_gains, static_level)
        elif not callable(getattr(policy, "gain", None)):
            raise ExoliftError(
                f"policy {policy!r} must be 'adaptive', 'static' or an object with gain(k)"
            )

        self.policy = policy
        self.limits = limits or SafetyLimits()
        self.keep_log = bool(log)

        # (in controller ticks: physics steps, or SEA sub-steps when multi-rate; Rates.ticks)
        self._imu_every = self.rates.ticks("imu_hz")
        self._mid_every = self.rates.ticks("mid_hz")
        self._sea_every = self.rates.ticks("sea_hz")
        self._substeps = int(self.rates.sea_substeps)
        #: multi-rate: the log fields of a physics step's first SEA tick (step_substeps)
        self.first_tick: tuple | None = None
        imu_dt = 1.0 / self.rates.imu_hz
        self._fault_log = FaultLog()
        self.sea = SeaTorqueLoop(
            dt_s=1.0 / self.rates.sea_hz,
            sea=sea_params,
            gains=sea_gains,
            motor=MotorParams() if motor is None else motor,
            dob="dob" not in abl,
        )
        self.estimator = TrunkEstimator(imu_dt, alpha=COMPLEMENTARY_ALPHA, tau_s=DERIVATIVE_TAU_S)
        self.watchdog = Watchdog(self.limits, self._fault_log)
        self.limiter = TorqueLimiter(self.limits, self._fault_log, 1.0 / self.rates.sea_hz)
        self.monitors = Monitors(self.limits, sea_dt=1.0 / self.rates.sea_hz, imu_dt=imu_dt)
        #: faults injected in closed loop (None: none; controllers/faults.py)
        self.injector = faults if faults else None
        self._fixed_gain = "payload_gain" in abl
        self._ideal = "sea" in abl
        self._k_spring = self.sea.sea.stiffness_nm_rad
        #: the Safe Stop 1 ramp of the current (A/s)
        self._ss1_rate_a = (
            SS1_TORQUE_RATE_FRACTION * self.limits.max_torque_rate_nm_s / self.sea.motor.ktn
        )
        self._bound = None
        self.reset()

    # -- state -------------------------------------------------------------------------------
    def reset(self) -> None:
        rng = (
            self.seed
            if isinstance(self.seed, np.random.Generator)
            else np.random.default_rng(self.seed)
        )
        self.imu = ImuModel(self.imu_config, rate_hz=self.rates.imu_hz, rng=rng)
        self.estimator.reset()
        self.sea.reset()
        if self.user_law is not None:
            self.law.reset()
        if self.torque_loop is not None:
            self.torque_loop.reset(0.0)
        if self.cascade is not None:
            self.cascade.reset()
            self.obs = Observation()
        self._g = self._a = _ZERO3
        self.watchdog.reset()
        self.limiter.reset()
        self._fault_log.reset()
        self._tick = 0
        self.payload_class = -1
        self.theta = self.thd = self.thdd = 0.0
        self.tau_cmd = self.tau_adj = self.tau_ref = 0.0
        self._tau_adj_law = 0.0
        if self.tau_adj_override is not None:
            self.tau_adj = self.tau_adj_override
        self.k_pyl = 1.0 if self._fixed_gain else self.policy.gain(-1)
        self.tau_spring = 0.0
        self.output = 0.0  # motor current (A), or the ideal hip torque (Nm) with the sea ablation
        self.motor_current = 0.0
        self.dob_estimate = 0.0
        self.scale = 1.0
        self._prev_flags = 0
        self._imu_bad = None
        self._rows: list[tuple] = []
        self.monitors.reset()
        self._active: set[str] = set()
        self._imu_mon: set[str] = set()
        # when the injected sensors last delivered a fresh sample: never yet, so a dropout in
        # force from the first tick is stale at once (it has no sample to hold)
        self._imu_stamp = self._sea_stamp = self._motor_stamp = -math.inf
        self._hold_until = -1.0
        self._hold_from = -1.0
        self._restart = False  # the low level resumes after a hold or a cut: bumpless restart
        self._cut_until = -1.0
        self._imu_hold_until = -1.0
        self._imu_latched = False
        self._distrust = None
        self._cut = False
        self.motor_gain = 1.0
        self._i_sense = 0.0
        self._load = 0.0
        self._plant_i = 0.0  # the winding's current (A; ideal hip torque with the sea ablation)
        self._passive_nm = 0.0  # friction and cogging on the rotor (Nm)
        self._i_drive = 0.0  # the current the driver is commanded (A), and since when
        self._t_drive = None  # when the driver last stepped (None: not since the reset)

    @property
    def faults(self) -> list[dict]:
        """Limit hits and fallbacks, one episode each (see controllers/safety.py)."""
        return self._fault_log.faults

    @property
    def fault_log(self) -> FaultLog:
        return self._fault_log

    def _fault_start(self, t: float) -> float | None:
        return None if self.injector is None else self.injector.started(t)

    def _monitor(self, t: float, fired: set[str], scope: set[str]) -> None:
        """Log the monitors of ``scope`` that fire (once per episode) and close the others."""
        log = self._fault_log
        for m in fired - self._active:
            log.detect(t, m, REACTIONS.get(m, "ramp_down"), None, self._fault_start(t))
        for m in fired & self._active:
            log.active(t, "detection", f"detect:{m}")
        for m in (self._active & scope) - fired:
            log.clear(t, f"detect:{m}")
        self._active = (self._active - scope) | fired

    @property
    def output_kind(self) -> str:
        return "ideal_hip_torque_nm" if self._ideal else "motor_current_a"

    def set_payload_class(self, k: int) -> None:
        """The payload class the perception reports: 0 light, 1 medium, 2 heavy, -1 none."""
        if k not in (-1, 0, 1, 2):
            raise ExoliftError(
                f"payload class {k!r} must be -1 (none), 0 light, 1 medium or 2 heavy"
            )
        self.payload_class = int(k)

    def override_tau_adj(self, value: float | None) -> None:
        """Replace the mid-level output ``tau_adj`` by ``value`` (Nm) from the next SEA tick
        on, and until changed (kept by :meth:`reset`); ``None`` restores the law's output."""
        self.tau_adj_override = None if value is None else float(value)
        self.tau_adj = self._tau_adj_law if value is None else self.tau_adj_override

    # -- the loop ----------------------------------------------------------------------------
    def step(self, t_s: float, sensors: Mapping) -> float:
        """One physics step -> motor current (A) (``sea`` ablation: the hip torque, Nm)."""
        get = sensors.get
        return self._step(
            t_s,
            get("imu_gyro"),
            get("imu_accel"),
            get("sea_deflection"),
            get("motor_velocity"),
            get("imu_stamp_s"),
            get("sea_stamp_s"),
            get("motor_angle"),
            _link(get("hip_angle_l"), get("hip_angle_r")),
        )

    def _imu_problem(self, t, gyro, accel, stamp):
        if gyro is None or accel is None:
            return "missing"
        if len(gyro) < 3 or len(accel) < 3:
            return "missing"
        try:
            for v in (gyro[0], gyro[1], gyro[2]):
                if not math.isfinite(v):
                    return "non_finite"
                if abs(v) > GYRO_RANGE_RAD_S:
                    return "out_of_range"
            for v in (accel[0], accel[1], accel[2]):
                if not math.isfinite(v):
                    return "non_finite"
                if abs(v) > ACCEL_RANGE_M_S2:
                    return "out_of_range"
        except TypeError:
            return "non_finite"
        if stamp is not None and not (t - stamp <= self.limits.stale_timeout_s):
            return "stale"
        return None

    def _step(
        self,
        t,
        gyro,
        accel,
        defl,
        vel,
        imu_stamp=None,
        sea_stamp=None,
        q_motor=None,
        q_link=None,
    ) -> float:
        tick = self._tick
        self._tick = tick + 1
        imu_tick = tick % self._imu_every == 0
        sea_tick = tick % self._sea_every == 0
        if not (imu_tick or sea_tick or tick % self._mid_every == 0):
            return self.output
        # the torque the gear transmits (its load-dependent friction): the spring's, as the
        # plant has it (before any injected sensor fault)
        self._load = self._k_spring * _finite(defl)
        inj = self.injector
        if inj is not None:
            # the loop overran: no tick runs until it is done; the driver holds the last
            # current command, and stops the current once the command has timed out
            if t < self._hold_until:
                if t - self._hold_from >= COMMAND_TIMEOUT_S:
                    # the command timed out: the driver's Safe Stop 1 ramps the current down
                    # (then safe torque off) until commands resume; on resumption the loop
                    # restarts from the measured torque (the ideal torque source: off at once)
                    if self._ideal:
                        self.output = self._plant_i = 0.0
                    else:
                        self._to_plant(self._ss1(t, vel))
                    self._restart = True
                return self.output
            over = inj.overrun_s(t)
            if over > 0.0 and sea_tick:
                self._hold_until = t + over
                self._hold_from = t
            self.motor_gain = inj.motor_gain(t)
        mon = self.monitors
        if imu_tick:
            fresh_imu = True
            if inj is not None and gyro is not None and accel is not None:
                gyro, fg = inj.sensor("imu_gyro", t, gyro)
                accel, fa = inj.sensor("imu_accel", t, accel)
                fresh_imu = fg and fa
                if fresh_imu:
                    self._imu_stamp = t
                imu_stamp = self._imu_stamp if imu_stamp is None else imu_stamp
            self._imu_bad = self._imu_problem(t, gyro, accel, imu_stamp)
            if self._imu_bad is None:
                g, a = self.imu.sample(gyro, accel)
                self._g, self._a = g, a
                if fresh_imu:
                    self._imu_mon = mon.imu_check(g, a, q_link)
                self.theta, self.thd, self.thdd = self.estimator.update(g, a)
            else:
                self._imu_mon = set()
        if self._imu_mon & LATCHED_IMU_MONITORS:
            # an IMU found noisy or stuck stays distrusted for the rest of the run, as an
            # encoder found inconsistent does (the bias check is not latched: it fires briefly
            # in nominal walking and turning, docs/controllers.md)
            self._imu_latched = True
        if self._imu_latched and self._imu_bad is None:
            self._imu_bad = "implausible"
        problems = None if self._imu_bad is None else {"imu": self._imu_bad}
        if self._imu_bad is not None or self._imu_mon:
            # distrusted trunk estimates: the law's last output is held (and ramped down by the
            # watchdog) instead of following estimates that a faulty IMU may have turned around
            self._imu_hold_until = t + self.limits.recover_after_s
        if tick % self._mid_every == 0 and t >= self._imu_hold_until:
            self.tau_cmd = self._law_torque(self.theta, self.thd, self.thdd)
            self.k_pyl = 1.0 if self._fixed_gain else self.policy.gain(self.payload_class)
            law = self.tau_cmd * self.k_pyl
            self._tau_adj_law = law
            if self.cascade is None:
                self.tau_adj = law if self.tau_adj_override is None else self.tau_adj_override
        if not sea_tick:
            return self.output

        # SEA tick: sensors, monitors, watchdog, limits, low level
        fresh_sea = fresh_motor = True
        if inj is not None:
            if defl is not None:
                defl, fresh_sea = inj.sensor("sea_encoder", t, defl)
                if fresh_sea:
                    self._sea_stamp = t
                sea_stamp = self._sea_stamp if sea_stamp is None else sea_stamp
            if q_motor is not None and vel is not None:
                (q_motor, vel), fresh_motor = inj.sensor("motor_encoder", t, [q_motor, vel])
                if fresh_motor:
                    self._motor_stamp = t
        sea_bad = None
        if defl is None or vel is None:
            sea_bad = "missing"
        else:
            try:
                defl = float(defl[0]) if hasattr(defl, "__len__") else float(defl)
                vel = float(vel[0]) if hasattr(vel, "__len__") else float(vel)
            except (TypeError, ValueError, IndexError):
                defl = vel = float("nan")
            if not (math.isfinite(defl) and math.isfinite(vel)):
                sea_bad = "non_finite"
            elif abs(defl) > DEFLECTION_RANGE_RAD or abs(vel) > SPEED_RANGE_RAD_S:
                sea_bad = "out_of_range"
            elif sea_stamp is not None and not (t - sea_stamp <= self.limits.stale_timeout_s):
                sea_bad = "stale"
        fired = set(self._imu_mon)
        if problems is not None and self._imu_bad != "implausible":
            fired.add("imu_sensor")  # (a latched implausible IMU was logged by its monitor)
        if sea_bad is not None:
            problems = problems or {}
            problems["sea"] = sea_bad
            fired.add("sea_sensor")
        # the spring deflection: from the spring encoder, or (redundant) motor - link angle
        d_use = None if sea_bad is not None else defl
        if q_motor is not None and q_link is not None:
            motor_ok = fresh_motor or t - self._motor_stamp <= self.limits.stale_timeout_s
            d_red = float(q_motor) - float(q_link)
            d_use, enc = mon.encoder_check(
                None if sea_bad is not None else defl,
                d_red if math.isfinite(d_red) else None,
                enc_ok=sea_bad is None,
                red_ok=motor_ok and math.isfinite(d_red),
            )
            fired |= enc
            if mon.distrust != self._distrust:  # measurement source switched: bumpless restart
                self._distrust = mon.distrust
                if d_use is not None and not self._ideal:
                    self._loop_reset(self._k_spring * d_use)
        if inj is not None:
            fired |= mon.loop_check(t)
        # torque and actuator monitors need the full sensor set (both encoders: a real device)
        if d_use is not None and not self._ideal and q_motor is not None:
            fired |= mon.torque_check(self._k_spring * d_use, self.tau_ref)
            fired |= mon.actuator_check(
                self.motor_current,
                self._i_sense,
                self.motor_current * self.sea.motor.ktn,
                self.dob_estimate,
            )
        # monitors other than the sensors' own problems bring the watchdog down too
        extra = fired - {"imu_sensor", "sea_sensor"}
        if fired or self._active:
            self._monitor(t, fired, set(REACTIONS))
            if extra:
                problems = problems or {}
                problems["monitor"] = "detected"
        # a cut is latched: the current stays off until its monitors have been quiet for the
        # watchdog's recovery time, so an intermittent fault cannot pulse the motor
        if fired & CUT_MONITORS:
            self._cut_until = t + self.limits.recover_after_s
        # ... and a Safe Stop 1 once started runs to its end (0 current) before a restart
        cut = t < self._cut_until or (self._cut and self._i_drive != 0.0)
        if self._cut and not cut:
            self._restart = True
        self._cut = cut
        if self._restart and not cut and d_use is not None and not self._ideal:
            # resume from what the spring measures: the PID integrator and the DOB restart
            # there and the reference ramps from it at the rate limit, so no jolt follows
            tau_meas = self._k_spring * d_use
            self._loop_reset(tau_meas)
            self.limiter.reset(tau_meas)
            self._restart = False
        if self.cascade is not None:
            self._cascade_step(t, d_use, vel)
        if problems is not None or self.scale < 1.0 or self.watchdog._bad:
            self.scale = self.watchdog.update(t, problems or {})
        else:
            self.watchdog._t_last = t
        ref = self.limiter(t, self.scale * self.tau_adj)
        self.tau_ref = ref
        if self._ideal:
            self.tau_spring = ref
            self.motor_current = 0.0
            self.dob_estimate = 0.0
            self.output = self._plant_i = ref
            self._passive_nm = 0.0
        else:
            sea = self.sea
            if self._cut:  # Safe Stop 1: the current ramps to 0, then safe torque off
                i = self._ss1(t, vel)
                self.tau_spring = float("nan") if d_use is None else self._k_spring * d_use
            elif d_use is not None:
                tau_s = self._k_spring * d_use
                if self.torque_loop is None:
                    i = sea.step(ref, tau_s, vel, None, self._load)
                else:
                    i = self._user_loop_step(ref, tau_s, vel)
                self.tau_spring = tau_s
            else:
                i = sea.open_loop(
                    ref, 0.0 if vel is None or not math.isfinite(vel) else vel, self._load
                )
                self.tau_spring = float("nan")
            if not self._cut:  # the current the driver holds and, on a stop, ramps down
                self._i_drive, self._t_drive = sea.current, t
            flags = sea.flags
            if flags or self._prev_flags:
                for bit, name in _LIMIT_BITS:
                    self._fault_log.update(t, "limit", name, bool(flags & bit), i)
                self._prev_flags = flags
            self._to_plant(i)
            self.dob_estimate = sea.w_hat
        self._i_sense = self.output if self.motor_gain > 0.0 else 0.0
        if self.keep_log:
            self._rows.append(
                (
                    t,
                    self.theta,
                    self.thd,
                    self.thdd,
                    self.tau_cmd,
                    self.k_pyl,
                    self.tau_adj,
                    self.tau_spring,
                    self.motor_current,
                    self.dob_estimate,
                    ref,
                    self.scale,
                )
            )
        return self.output

    def _to_plant(self, applied: float) -> None:
        """Split the loop's torque-equivalent current ``applied`` into what the plant takes:
        the winding's current (the command less the current sensor's noise; ``exo/motor``'s
        control) and the passive friction and cogging torque (Nm, on the rotor's dof). The
        output (logged ``motor_current_a``, the return of :meth:`step`) is the commanded current,
        within the motor's current, power and speed limits."""
        motor = self.sea.motor
        passive = 0.0 if motor.ideal else motor.passive_a
        i = applied - passive
        self._plant_i = min(max(i, -motor.imax), motor.imax)  # the drive's (and ctrlrange's)
        self._passive_nm = passive * motor.ktn
        self.output = self.motor_current = self.sea.current

    # -- the motor driver's stop ---------------------------------------------------------------
    def _ss1(self, t: float, vel) -> float:
        """One tick of the driver's Safe Stop 1 (IEC 61800-5-2 SS1-t: a controlled stop, then
        safe torque off): the commanded current ramps to 0 at :data:`SS1_TORQUE_RATE_FRACTION`
        of the torque-rate limit and stays there. A step to 0 would release the spring against
        the free rotor (it rings through zero at ``tau_s sqrt(K/J)``, ~1,500 Nm/s from 20 Nm);
        a ramp of rate ``r`` keeps the spring torque's rate within ``[-2r, 0]`` and leaves a
        swing of at most ``2r/sqrt(K/J)`` (docs/controllers.md, "Safe Stop 1"). Returns the
        current for the plant's actuator (the motor model's limits and non-idealities act)."""
        sea = self.sea
        motor = sea.motor
        w = _finite(vel)
        dt = 0.0 if self._t_drive is None else max(0.0, t - self._t_drive)
        self._t_drive = t
        step = self._ss1_rate_a * dt
        i = self._i_drive
        i = 0.0 if not math.isfinite(i) or abs(i) <= step else i - math.copysign(step, i)
        if not motor.ideal and dt > 0.0:  # (no time passed: the encoder has nothing to count)
            motor.advance(w, dt)
        i, flags = motor.limit(i, w)
        self._i_drive = i
        sea.current, sea.flags, sea.w_hat = i, flags, 0.0
        sea.applied = a = motor.apply(i, w, w * dt, self._load)
        return a

    # -- user controllers --------------------------------------------------------------------
    def _loop_reset(self, tau0: float) -> None:
        self.sea.reset(tau0)
        if self.torque_loop is not None:
            self.torque_loop.reset(tau0)

    def _cascade_step(self, t: float, d_use, vel) -> None:
        """The user cascade's torque reference from this tick's observation -> ``tau_adj``
        (then the watchdog, the limits and the torque loop act on it as on the law's)."""
        o = self.obs
        o.time_s = t
        o.imu_gyro_rad_s, o.imu_accel_m_s2 = self._g, self._a
        o.tau_spring_nm = float("nan") if d_use is None else self._k_spring * d_use
        o.motor_speed_rad_s = vel if vel is not None else float("nan")
        o.theta_rad, o.dtheta_rad_s, o.ddtheta_rad_s2 = self.theta, self.thd, self.thdd
        o.tau_cmd_nm = self.tau_cmd
        o.tau_ref_nm = self.tau_ref
        o.payload_class = self.payload_class
        if self.context is not None:
            self.context(t, o)
        if self.tau_adj_override is not None:
            self.tau_adj = self.tau_adj_override
            return
        try:
            self.tau_adj = float(self.cascade.torque_reference_nm(o))
        except (TypeError, ValueError):  # not a number: the limiter's non-finite fallback
            self.tau_adj = float("nan")

    def _user_loop_step(self, ref: float, tau_s: float, vel: float) -> float:
        """The user torque loop's current, through the motor model's sensing (encoder
        quantisation), its current / power / speed limits and its non-idealities."""
        sea = self.sea
        motor = sea.motor
        tau_m, w = tau_s, vel
        if not motor.ideal:
            tau_m = motor.sense_spring_torque(tau_s, self._k_spring)
            w = motor.advance(vel, sea.dt, None)
        try:
            i_cmd = float(self.torque_loop.motor_current_a(ref, tau_m, w))
        except (TypeError, ValueError):
            i_cmd = float("nan")
        i, flags = motor.limit(i_cmd, w)
        sea.current, sea.flags = i, flags
        sea.u_prev = i * motor.ktn
        sea.w_hat = 0.0
        if flags & NON_FINITE:
            sea.applied = motor.passive_a = 0.0
            return 0.0
        sea.applied = a = motor.apply(i, vel, vel * sea.dt, self._load)
        return a

    # -- MuJoCo ------------------------------------------------------------------------------
    def bind(self, model, *, prefix: str | None = None) -> None:
        """Resolve sensor and actuator addresses in ``model`` (prefix ``exo/`` or none, guessed)."""
        if prefix is None:
            prefix = "exo/" if _has(model, "sensor", "exo/imu_gyro") else ""

        def sadr(name):
            return int(model.sensor_adr[model.sensor(prefix + name).id])

        self._motor_dof = int(model.joint(prefix + "motor").dofadr[0])
        self._bound = (
            model,
            sadr("imu_gyro"),
            sadr("imu_accel"),
            sadr("sea_deflection"),
            sadr("motor_velocity"),
            model.actuator(prefix + "motor").id,
            model.actuator(prefix + "ideal_hip_l").id,
            model.actuator(prefix + "ideal_hip_r").id,
        )
        # the redundant encoders (motor angle, hip link angles), where the model has them
        names = ("motor_angle", "hip_angle_l", "hip_angle_r")
        self._enc = (
            tuple(sadr(n) for n in names)
            if all(_has(model, "sensor", prefix + n) for n in names)
            else None
        )

    def step_mujoco(self, model, data) -> float:
        """One physics step from ``data.sensordata``; writes ``data.ctrl`` of ``exo/motor`` (or
        ``exo/ideal_hip_l/r`` with the ``sea`` ablation) and the rotor's friction and cogging
        torque into ``data.qfrc_applied`` of the ``motor`` dof. Call before ``mj_step``."""
        if self._bound is None or self._bound[0] is not model:
            self.bind(model)
        if self._substeps != 1:
            raise ExoliftError(
                f"sea_substeps={self._substeps}: the SEA loop is sub-stepped; call "
                "step_substeps(model, data, plant) (controllers/plant.py), not step_mujoco"
            )
        _, g, a, dfl, v, am, al, ar = self._bound
        sd = data.sensordata
        tick = self._tick
        if tick % self._imu_every == 0:
            gyro = sd[g : g + 3].tolist()
            accel = sd[a : a + 3].tolist()
        else:
            gyro = accel = _ZERO3
        enc = self._enc
        if enc is None:
            qm = ql = None
        else:
            qm = sd[enc[0]].item()
            ql = 0.5 * (sd[enc[1]].item() + sd[enc[2]].item())
        out = self._step(data.time, gyro, accel, sd[dfl].item(), sd[v].item(), None, None, qm, ql)
        ctrl = data.ctrl
        # the motor delivers motor_gain of the torque commanded (1 unless a motor fault)
        # the winding's current (off by the current sensor's noise), and the rotor's friction
        # and cogging, which act whatever the winding delivers
        act = self._plant_i if self.motor_gain == 1.0 else self._plant_i * self.motor_gain
        if self._ideal:
            ctrl[al] = ctrl[ar] = 0.5 * act
            ctrl[am] = 0.0
        else:
            ctrl[am] = act
            data.qfrc_applied[self._motor_dof] = self._passive_nm
        return out

    def step_substeps(self, model, data, plant, keep_first: bool = False) -> float:
        """One physics step of the multi-rate mode (``rates.sea_substeps`` SEA ticks per
        physics step, issue 15); call where :meth:`step_mujoco` is called (after ``mj_step1``).

        ``plant`` (:class:`~controllers.plant.SeaPlant`, bound to ``model`` and taken over)
        integrates the rotor and spring at the SEA rate against the physics' mean hip angle,
        extrapolated with its velocity. Each tick sees the plant's sensors as the MuJoCo
        sensors would read them (``sea_deflection``, ``motor_velocity``, ``motor_angle``,
        the hip angles; the IMU's at the physics step, where its ticks fall), runs
        :meth:`_step` (faults, monitors, Safe Stop 1 as at 1 ms) and drives the plant with the
        winding's current (scaled by a motor fault) and the friction and cogging torque. The
        hips get the spring's mean torque over the step (its impulse; with the ``sea``
        ablation plus the ideal torque's mean) through ``exo/ideal_hip_l/r``, half each;
        ``exo/motor`` and the rotor's applied force stay 0. ``keep_first``: keep the first
        tick's log fields in :attr:`first_tick` (the state at the physics step's time)."""
        if self._bound is None or self._bound[0] is not model:
            self.bind(model)
        _, g, a, _, _, am, al, ar = self._bound
        sd = data.sensordata
        h = self.sea.dt
        enc = self._enc is not None
        q_hip, v_hip = plant.hips(data)
        plant.begin(q_hip, v_hip)
        t0 = data.time
        ideal = self._ideal
        held = 0.0
        out = self.output
        for j in range(self._substeps):
            if self._tick % self._imu_every == 0:
                gyro = sd[g : g + 3].tolist()
                accel = sd[a : a + 3].tolist()
            else:
                gyro = accel = _ZERO3
            qm = plant.q
            ql = q_hip + v_hip * (j * h)
            out = self._step(
                t0 + j * h,
                gyro,
                accel,
                qm - ql,
                plant.w,
                None,
                None,
                qm if enc else None,
                ql if enc else None,
            )
            act = self._plant_i if self.motor_gain == 1.0 else self._plant_i * self.motor_gain
            if ideal:  # the ideal hip torque; the free rotor still rides on the spring
                held += act
                plant.substep(0.0, 0.0)
            else:
                plant.substep(act, self._passive_nm)
            if keep_first and j == 0:
                self.first_tick = (
                    self.theta,
                    self.thd,
                    self.thdd,
                    self.tau_cmd,
                    self.k_pyl,
                    self.tau_adj,
                    self.tau_spring,
                    self.motor_current,
                    self.dob_estimate,
                    self.tau_ref,
                    self.scale,
                )
        tau = plant.mean_torque() + held / self._substeps
        ctrl = data.ctrl
        ctrl[al] = ctrl[ar] = 0.5 * tau
        ctrl[am] = 0.0
        data.qfrc_applied[self._motor_dof] = 0.0
        return out

    # -- records -----------------------------------------------------------------------------
    def log_arrays(self) -> dict[str, np.ndarray]:
        """The per-tick log as columns (:data:`LOG_COLUMNS`)."""
        arr = np.asarray(self._rows, dtype=float).reshape(-1, len(LOG_COLUMNS))
        return {name: arr[:, k].copy() for k, name in enumerate(LOG_COLUMNS)}

    def parameters(self) -> dict:
        """The parameters in force, for ``summary.json``'s ``controller``."""
        pol = (
            self.policy.as_dict()
            if hasattr(self.policy, "as_dict")
            else {"kind": type(self.policy).__name__}
        )
        g = self.sea.gains
        user = {}
        law = self.params.as_dict()
        for level, obj in (
            ("law", self.user_law),
            ("policy", self.user_policy),
            ("torque_loop", self.torque_loop),
            ("cascade", self.cascade),
        ):
            if obj is not None:
                user = {"name": self.name or type(obj).__name__, "level": level}
                user.update(checked_parameters(user["name"], obj, level))
                if level in ("law", "cascade"):
                    law = {}
        out = {
            **law,
            "k_pyl": self.payload_gains.as_dict(),
            "payload_policy": pol,
            "pid": {
                "kp": g.kp,
                "ki_1_s": g.ki,
                "kd_s": g.kd,
                "d_cutoff_hz": g.d_cutoff_hz,
                "d_setpoint_weight": g.d_setpoint_weight,
                "feedforward": g.feedforward,
            },
            "dob": {
                "enabled": self.sea.dob,
                "q_cutoff_hz": g.dob_cutoff_hz,
                "q_zeta": g.dob_zeta,
                "nominal": self.sea.sea.as_dict(),
            },
            "motor": self.sea.motor.p.as_dict(),
            "complementary_alpha": COMPLEMENTARY_ALPHA,
            "derivative_tau_s": DERIVATIVE_TAU_S,
            "rates_hz": self.rates.as_dict(),
            "imu": self.imu_config.as_dict(),
            "safety": self.limits.as_dict(),
            "ablations": list(self.ablations),
            "output": self.output_kind,
        }
        if not user:
            return out
        if self.torque_loop is not None:
            del out["pid"], out["dob"]
        if self.user_policy is not None:
            del out["payload_policy"]
        return {**out, **user}


_ZERO3 = (0.0, 0.0, 0.0)


def _check_user(obj, proto, what: str, method: str) -> None:
    if obj is not None and not isinstance(obj, proto):
        raise ControllerError(
            f"{what}={type(obj).__name__} is not a {proto.__name__}: it needs {method}() "
            "(controllers/interface.py)"
        )


def _finite(vel) -> float:
    """A reading (a number or its first element) as a finite float (0 if none or not finite)."""
    try:
        w = float(vel[0]) if hasattr(vel, "__len__") else float(vel)
    except (TypeError, ValueError, IndexError):
        return 0.0
    return w if math.isfinite(w) else 0.0


def _link(left, right):
    """Mean of the two hip link angles (the SEA's output side), or None."""
    if left is None or right is None:
        return None
    left = left[0] if hasattr(left, "__len__") else left
    right = right[0] if hasattr(right, "__len__") else right
    return 0.5 * (float(left) + float(right))


def _has(model, kind: str, name: str) -> bool:
    try:
        getattr(model, kind)(name)
        return True
    except KeyError:
        return False
