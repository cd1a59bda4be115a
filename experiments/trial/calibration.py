"""The payload-gain calibration: the subject's own 5 and 15 kg lifts in closed loop.

The paper's low and strong levels are the peak hip torques the subjects *received* (they chose
them on the device, within its 10-30 Nm range, paper section "Assistance levels"), so ``k_pyl``
is calibrated on the torque the exoskeleton delivers in closed loop, not on the law's command
with the true trunk angle: the IMU filtering, the derivative estimate and the SEA's lag all
take their share of the command before it reaches the hips (13 % of the strong level with the
kinematic calibration, issue 12).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from exolift.controllers.law import (
    MEDIUM_FRACTION_BASELINE,
    MEDIUM_FRACTION_VALIDATION,
    Calibration,
    LawParams,
    calibrate_payload_gains,
)
from exolift.sim.anthropometry import Subject
from exolift.sim.motion import MotionParams

#: The calibration lift: one baseline cycle (7.5 s at 35 bpm with its lead-in) in 8 s.
CALIBRATION_MOTION = MotionParams(cycles=1, duration_s=8.0)
#: ``k_pyl`` of the calibration lifts: low enough that no torque or rate limit is reached
#: (the law's peak is ~30 Nm at k_pyl = 1, the device's limit 30 Nm), so the delivered peak
#: scales with ``k_pyl`` and ``P(1) = P(k) / k``.
PROBE_K_PYL = 0.25


def delivered_peak_nm(
    subject: Subject, law: LawParams, payload_kg: float, *, seed: int, k_pyl: float = 1.0
) -> float:
    """Peak extension torque the exoskeleton delivers to the hips (both together, Nm) in one
    closed-loop calibration lift of ``payload_kg`` with the payload gain fixed at ``k_pyl``.

    The device is the nominal one (SEA with PID + DOB, the default IMU noise, the safety
    layer), whatever the trial's ablations, so that an ablation changes what is delivered for
    the same calibrated gains. The lift is the subject's own (``seed`` is its motion seed).
    """
    # imported here: the trial's drives import this module
    from exolift.controllers.cascade import ExoController
    from exolift.controllers.imu import ImuConfig
    from exolift.controllers.law import PayloadGains
    from exolift.experiments.trial.drives import ControllerDrive
    from exolift.experiments.trial.engine import Trial
    from exolift.experiments.trial.spec import TrialSpec

    spec = TrialSpec(
        protocol="baseline",
        condition="strong",
        payload_kg=payload_kg,
        subject=subject,
        seed=seed,
        motion=CALIBRATION_MOTION,
        subject_seed=seed,
    )
    k = float(k_pyl)
    ctl = ExoController(
        law,
        physics_dt=spec.physics_dt_s,
        imu_config=ImuConfig(),
        seed=int(np.random.default_rng([seed, 5]).integers(2**31)),
        payload_gains=PayloadGains(light=k, medium=k, heavy=k),
        policy="static",
    )
    trial = Trial(spec, ControllerDrive(ctl))
    trial.start()
    while not trial.done:
        trial.step()
    # (the logs alone: finish() would also build the muscled model, not needed here)
    return float(np.max(trial.recorder.logs()["exo_hip_torque_nm"]))


#: The :mod:`exolift.cache` kind of the calibration peaks.
CACHE_KIND = "calibration_peaks"
#: The calibration lifts' payloads (kg).
CALIBRATION_PAYLOADS_KG = (5.0, 15.0)


def cache_inputs(subject: Subject, law: LawParams, seed: int) -> dict:
    """Everything :func:`calibration_peaks` depends on besides exolift's code and assets (which
    the cache key covers too): the subject, the law's parameters, the motion seed, the probe
    gain, the payloads and the calibration motion."""
    return {
        "subject": dataclasses.asdict(subject),
        "law": law.as_dict(),
        "seed": int(seed),
        "probe_k_pyl": PROBE_K_PYL,
        "payloads_kg": list(CALIBRATION_PAYLOADS_KG),
        "motion": dataclasses.asdict(CALIBRATION_MOTION),
    }


@functools.lru_cache(maxsize=64)
def calibration_peaks(subject: Subject, law: LawParams, *, seed: int) -> tuple[float, float]:
    """Delivered peak hip torque per unit ``k_pyl`` of the subject's calibration lifts at 5
    and 15 kg, measured at :data:`PROBE_K_PYL` (:func:`delivered_peak_nm`). Memoised: it is
    deterministic, so every trial of a subject in a process reuses it, and across processes
    (campaign workers, one ``exolift trial`` after another) through :mod:`exolift.cache`,
    keyed by :func:`cache_inputs` and exolift's code: bitwise the value computed."""
    from exolift import cache

    inputs = cache_inputs(subject, law, seed)
    hit = cache.lookup(CACHE_KIND, inputs)
    if hit is not None and len(hit) == len(CALIBRATION_PAYLOADS_KG):
        return tuple(hit)
    k = PROBE_K_PYL
    peaks = tuple(
        delivered_peak_nm(subject, law, payload, seed=seed, k_pyl=k) / k
        for payload in CALIBRATION_PAYLOADS_KG
    )
    cache.store(CACHE_KIND, inputs, peaks)
    return peaks


def calibrate_subject(
    subject: Subject, law: LawParams, *, motion_seed: int, protocol: str
) -> Calibration:
    """The subject's payload gains ``k_pyl``, calibrated once per subject and protocol.

    ``k_low = T_low / P_5``, ``k_strong = T_strong / P_15`` with ``P`` the delivered peaks per
    unit ``k_pyl`` (:func:`calibration_peaks`): the delivered torque is proportional to
    ``k_pyl`` while no limit is reached (the law, the estimator and the SEA loop are linear in
    it), which tests/test_calibration.py checks in closed loop. The targets are drawn from the
    paper's values with the subject's own seed (``[motion_seed, 3]``) and the medium level is
    the protocol's fraction of the range (:data:`MEDIUM_FRACTION_BASELINE` for the baseline
    study, otherwise :data:`MEDIUM_FRACTION_VALIDATION`), so every trial of a subject gets the
    same gains.
    """
    peak5, peak15 = calibration_peaks(subject, law, seed=motion_seed)
    frac = MEDIUM_FRACTION_BASELINE if protocol == "baseline" else MEDIUM_FRACTION_VALIDATION
    rng = np.random.default_rng([motion_seed, 3])
    return calibrate_payload_gains(peak5, peak15, rng=rng, medium_fraction=frac)
