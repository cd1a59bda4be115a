"""The payload-gain calibration: the law on the subject's own 5 and 15 kg calibration lifts."""

from __future__ import annotations

import numpy as np

from exolift.controllers.law import (
    MEDIUM_FRACTION_BASELINE,
    MEDIUM_FRACTION_VALIDATION,
    Calibration,
    LawParams,
    assistance_torque,
    calibrate_payload_gains,
)
from exolift.sim.anthropometry import Subject
from exolift.sim.boxes import load_catalogue
from exolift.sim.motion import MotionParams, baseline_reference


def calibration_peaks(subject: Subject, law: LawParams, *, seed: int) -> tuple[float, float]:
    """Peak ``tau_cmd`` (k_pyl = 1) of the subject's calibration lifts at 5 and 15 kg.

    The calibration lifts are the subject's own baseline lifts (one cycle each, its motion
    seed) with the law evaluated on the true trunk tilt and its derivatives: the controller
    output a perfect IMU would give. The payload changes the motion through the balance.
    """
    cat = load_catalogue()
    types, _ = cat.split(held_out=False)
    peaks = []
    for payload in (5.0, 15.0):
        layout = cat.layout(cat.layouts_for(payload, held_out=False)[0])
        ref, _ = baseline_reference(
            subject,
            box_type=cat.box_type(types[0]),
            box_mass_kg=layout.payload_kg,
            params=MotionParams(cycles=1, duration_s=8.0),
            rng=np.random.default_rng([seed, 1]),
        )
        t = ref.times
        c, cd, cdd = ref._spline(t), ref._d1(t), ref._d2(t)
        theta, thd, thdd = c[:, 4] + c[:, 5], cd[:, 4] + cd[:, 5], cdd[:, 4] + cdd[:, 5]
        tau = [assistance_torque(a, b, g, law) for a, b, g in zip(theta, thd, thdd, strict=True)]
        peaks.append(float(np.max(tau)))
    return peaks[0], peaks[1]


def calibrate_subject(
    subject: Subject, law: LawParams, *, motion_seed: int, protocol: str
) -> Calibration:
    """The subject's payload gains ``k_pyl``, calibrated once per subject and protocol.

    The calibration targets are drawn from the paper's values with the subject's own seed
    (``[motion_seed, 3]``) and the medium level is the protocol's fraction of the range
    (:data:`MEDIUM_FRACTION_BASELINE` for the baseline study, otherwise
    :data:`MEDIUM_FRACTION_VALIDATION`), so every trial of a subject gets the same gains.
    """
    peak5, peak15 = calibration_peaks(subject, law, seed=motion_seed)
    frac = MEDIUM_FRACTION_BASELINE if protocol == "baseline" else MEDIUM_FRACTION_VALIDATION
    rng = np.random.default_rng([motion_seed, 3])
    return calibrate_payload_gains(peak5, peak15, rng=rng, medium_fraction=frac)
