"""What drives the exoskeleton in a trial.

:class:`ExoDrive` and its kinds: none (``no_exo``), a prescribed ideal hip torque, and the
controller cascade (:class:`ControllerDrive`, built by :func:`make_drive`): the paper's, or
with a user controller (``TrialOptions.controller``, :mod:`exolift.controllers.interface`) in
place of one of its levels, always behind the cascade's safety layer.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from exolift.controllers.cascade import CONTRACT_COLUMNS, SAFETY_COLUMNS, ExoController
from exolift.controllers.faults import FaultInjector
from exolift.controllers.imu import ImuConfig
from exolift.controllers.interface import ControllerError, load_controller
from exolift.controllers.law import (
    PayloadGains,
    StaticPolicy,
    policy_for_condition,
)
from exolift.controllers.plant import SeaPlant
from exolift.controllers.rates import Rates
from exolift.controllers.safety import REACTIONS, FaultLog, SafetyLimits, TorqueLimiter, Watchdog
from exolift.experiments.trial.calibration import calibrate_subject
from exolift.experiments.trial.options import TrialOptions
from exolift.experiments.trial.spec import TrialSpec
from exolift.sim.scene import EXO_PREFIX

if TYPE_CHECKING:
    from exolift.experiments.trial.engine import Trial


class ExoDrive:
    """What drives the exoskeleton. Subclasses set actuator controls each physics step."""

    columns: tuple[str, ...] = ()

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData, trial: Trial) -> None:
        self.model, self.data, self.trial = model, data, trial

    def control(self, t: float) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def log(self) -> dict[str, float]:
        return {}

    def parameters(self) -> dict:
        return {}

    def faults(self) -> list[dict]:
        return []

    def payload_class_est(self) -> int:
        return -1


class NoDrive(ExoDrive):
    def control(self, t: float) -> None:
        return None


class PrescribedHipTorque(ExoDrive):
    """Ideal hip torque sources driven by a prescribed profile of the true trunk flexion.

    ``tau = peak_nm * clip(sin(theta_trunk), 0, 1)`` split evenly over both hips (extension),
    applied exactly between the exoskeleton's frame and thigh links (no SEA), through the
    same safety layer as the cascade (torque and torque-rate limits, the watchdog, the
    over-torque monitor on the torque delivered), so no profile exceeds the device's limits.
    """

    columns = SAFETY_COLUMNS

    def __init__(self, peak_nm: float = 20.0, limits: SafetyLimits | None = None) -> None:
        self.peak_nm = peak_nm
        self.limits = limits or SafetyLimits()
        self._log = FaultLog()
        self._tau = self._ref = 0.0
        self._scale = 1.0

    def bind(self, model, data, trial) -> None:
        super().bind(model, data, trial)
        self.act = [model.actuator(EXO_PREFIX + f"ideal_hip_{s}").id for s in ("l", "r")]
        self._log.reset()
        self.limiter = TorqueLimiter(self.limits, self._log, float(model.opt.timestep))
        self.watchdog = Watchdog(self.limits, self._log)
        self._tau = self._ref = 0.0
        self._scale = 1.0

    def control(self, t: float) -> None:
        theta = self.trial.trunk_flexion()
        self._tau = self.peak_nm * min(max(math.sin(theta), 0.0), 1.0)
        self._ref = self.limiter(t, self._scale * self._tau)
        over = abs(self._ref) > 1.1 * self.limits.max_torque_nm
        if over:  # cannot happen behind the limiter; kept as the cascade's monitor
            self._log.detect(t, "over_torque", REACTIONS["over_torque"])
            self._ref = 0.0
        for a in self.act:
            self.data.ctrl[a] = 0.5 * self._ref

    def log(self) -> dict[str, float]:
        return {
            "tau_adj_nm": self._ref,
            "tau_ref_limited_nm": self._ref,
            "watchdog_scale": self._scale,
        }

    def parameters(self) -> dict:
        return {
            "drive": "prescribed",
            "peak_nm": self.peak_nm,
            "ablations": ["sea"],
            "safety": self.limits.as_dict(),
        }

    def faults(self) -> list[dict]:
        return list(self._log.faults)


class ControllerDrive(ExoDrive):
    """The controller cascade driving the SEA (or the ideal source with ``--ablate sea``),
    fed the payload class by a perception source (adaptive) or by none (static levels)."""

    columns = CONTRACT_COLUMNS + SAFETY_COLUMNS

    def __init__(self, controller: ExoController, perception=None) -> None:
        self.ctl = controller
        self.perception = perception
        #: multi-rate (physics slower than the SEA loop, issue 15): the rotor and spring are
        #: integrated by a plant at the SEA rate (controllers/plant.py), bound in :meth:`bind`
        self.multirate = controller.rates.sea_substeps > 1
        self.plant: SeaPlant | None = None
        self._class = -1
        self._after_release = False
        self._perc_active: set[str] = set()
        if perception is not None and controller.injector is not None:
            perception.injector = controller.injector

    def bind(self, model, data, trial) -> None:
        super().bind(model, data, trial)
        self.ctl.reset()
        self.ctl.bind(model)
        if self.multirate:
            # the rotor and spring leave MuJoCo's dynamics for the plant (once per model: the
            # trial's model is its own copy, scenario.cached_model); the joint stays compiled
            if self.plant is None or self.plant.model is not model:
                self.plant = SeaPlant.from_model(model, self.ctl.sea.dt, prefix=EXO_PREFIX)
                self.plant.take_over()
            self.plant.reset_from(data)
        if self.ctl.cascade is not None:  # the trial's context for the cascade's observation
            ref = trial.reference
            self._cycles = [(c.start_s, c.end_s) for c in ref.cycles]
            self._duration = ref.duration_s
            self._phase_at = ref.phase_at
            self.ctl.context = self._context

    def _context(self, t: float, obs) -> None:
        from exolift.controllers.learned import trial_context

        obs.time_fraction, obs.cycle_fraction, obs.phase = trial_context(
            t, self._cycles, self._duration, self._phase_at
        )

    def control(self, t: float) -> None:
        if self.perception is not None:
            target = self.trial.reference.target_at(t)
            # the box is put down: the latch ends, and stays off until the subject heads for
            # the next box (it must not latch on the box it just put down)
            if self.trial.just_released:
                self._after_release = True
            elif target is not None:
                self._after_release = False
            k = self.perception.update(
                t,
                self.data,
                target_box=None if target is None else f"box_{target}",
                box_released=self._after_release,
            )
            if self.ctl.injector is not None:
                k = self._perception_monitors(t, k)
            if k != self._class:
                self._class = k
                self.ctl.set_payload_class(k)
        if self.multirate:
            tr = self.trial
            self.ctl.step_substeps(self.model, self.data, self.plant, tr.k % tr.steps_per_log == 0)
        else:
            self.ctl.step_mujoco(self.model, self.data)

    def _perception_monitors(self, t: float, k: int) -> int:
        """Frame and link health of the perception: on a problem, the safe fallback level."""
        fired = self.perception.health(t)
        log = self.ctl.fault_log
        for m in fired - self._perc_active:
            log.detect(t, m, REACTIONS[m], None, self.ctl._fault_start(t))
        for m in self._perc_active - fired:
            log.clear(t, f"detect:{m}")
        self._perc_active = fired
        return -1 if fired else k

    def payload_class_est(self) -> int:
        return self._class

    def log(self) -> dict[str, float]:
        c = self.ctl
        if self.multirate and c.first_tick is not None:
            # the row's time is the physics step's: its first SEA tick, not the last
            return dict(zip(_MULTIRATE_LOG, c.first_tick + (c.first_tick[9],), strict=True))
        return {
            "theta_est_rad": c.theta,
            "dtheta_est_rad_s": c.thd,
            "ddtheta_est_rad_s2": c.thdd,
            "tau_cmd_nm": c.tau_cmd,
            "k_pyl": c.k_pyl,
            "tau_adj_nm": c.tau_adj,
            "tau_spring_nm": c.tau_spring,
            "motor_current_a": c.motor_current,
            "dob_estimate_nm": c.dob_estimate,
            "tau_ref_nm": c.tau_ref,
            "tau_ref_limited_nm": c.tau_ref,
            "watchdog_scale": c.scale,
        }

    def parameters(self) -> dict:
        return self.ctl.parameters()

    def faults(self) -> list[dict]:
        inj = self.ctl.injector
        return (inj.records() if inj is not None else []) + list(self.ctl.faults)


#: The drive's log keys in the order of ``ExoController.first_tick`` (then the limited
#: reference again, as ``tau_ref_limited_nm``).
_MULTIRATE_LOG = (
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
    "watchdog_scale",
    "tau_ref_limited_nm",
)

#: ExoController keyword of each user controller level.
_LEVEL_ARG = {
    "law": "law",
    "policy": "user_policy",
    "torque_loop": "torque_loop",
    "cascade": "cascade",
}


def user_controller(opts: TrialOptions):
    """``(object, level)`` of ``opts.controller`` (built from its factory with
    ``opts.controller_kwargs``), or ``(None, None)`` for the paper's controller."""
    if opts.controller is None:
        if opts.controller_kwargs:
            raise ControllerError(
                f"a [controller] table ({', '.join(opts.controller_kwargs)}) needs "
                "--controller package.module:Factory"
            )
        return None, None
    return load_controller(opts.controller, opts.controller_kwargs)


def check_controller(opts: TrialOptions, condition: str | None = None) -> dict:
    """The door check of ``opts.controller``: it loads, satisfies one protocol, combines with
    the ablations, and its ``parameters()`` is a JSON-serialisable dict without exolift's own
    keys; ``condition``, when given, has the exoskeleton on. Returns ``summary.json``'s
    ``controller.name``/``level`` and parameters (``{}`` for the paper's controller)."""
    import json

    from exolift.controllers.interface import check_ablations, checked_parameters

    user, level = user_controller(opts)
    if user is None:
        return {}
    if condition == "no_exo":
        raise ControllerError(
            f"--controller {opts.controller} needs a condition with the exoskeleton on; "
            "no_exo has no controller"
        )
    if opts.drive == "prescribed":
        raise ControllerError(
            f"--controller {opts.controller} and the prescribed drive exclude each other; drop one"
        )
    check_ablations(level, opts.ablations)
    params = checked_parameters(f"--controller {opts.controller}", user, level)
    try:
        json.dumps(params, allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise ControllerError(
            f"--controller {opts.controller}: parameters() is not JSON-serialisable ({exc}); "
            "return numbers, strings, lists and dicts"
        ) from None
    return {"name": opts.controller, "level": level, **params}


def make_drive(spec: TrialSpec, opts: TrialOptions):
    """The drive and the calibration record for a condition.

    With a user controller (``opts.controller``): a law or a whole cascade commands the torque
    itself (``k_pyl = 1`` in every class, no calibration: the paper's calibration scales the
    paper's law); a payload policy replaces the condition's; a torque loop replaces the SEA
    PID + DOB under the paper's law and calibrated policy."""
    if not spec.exo:
        return None, None
    if opts.drive == "prescribed" and opts.controller is None:
        return PrescribedHipTorque(opts.prescribed_peak_nm), None
    user, level = user_controller(opts)
    faults = (
        FaultInjector(opts.faults, np.random.default_rng([spec.seed, 6])) if opts.faults else None
    )
    if level in ("law", "cascade"):
        calib = None
        gains = PayloadGains()
        policy = StaticPolicy(gains, "light")
    else:
        # a subject is calibrated once: its targets and lifts depend on the subject, not the trial
        calib = calibrate_subject(
            spec.subject, opts.law, motion_seed=spec.motion_seed, protocol=spec.protocol
        )
        gains: PayloadGains = calib.gains
        policy = policy_for_condition(spec.condition, gains)
    extra = {} if user is None else {_LEVEL_ARG[level]: user, "name": opts.controller}
    imu = ImuConfig() if opts.imu_noise else ImuConfig.ideal()
    ctl = ExoController(
        opts.law,
        physics_dt=spec.physics_dt_s,
        # physics slower than the 1 kHz SEA loop: sub-stepped (multi-rate, controllers/plant.py)
        rates=Rates.multirate(spec.physics_dt_s),
        ablations=opts.ablations,
        imu_config=imu,
        seed=int(np.random.default_rng([spec.seed, 4]).integers(2**31)),
        payload_gains=gains,
        policy=policy,
        faults=faults,
        **extra,
    )
    return ctl, calib
