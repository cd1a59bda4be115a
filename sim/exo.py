"""The exoskeleton: the MJCF of ``assets/exo/exo.xml`` fitted to a subject and coupled to a human.

The device is a belt on the pelvis, a back frame hinged to the belt at the exoskeleton's hip axis
and strapped to the thorax, and two thigh links with cuffs. One motor drives a differential series
elastic actuator (D-SEA): a fixed tendon ``sea`` of length ``q_motor - (q_hip_l + q_hip_r) / 2``
with a stiffness, so the spring torque ``k * deflection`` is split equally over both hips and the
thighs can swing in opposite directions without stretching the spring.

The couplings to the human are soft equality constraints between sites (a weld at the belt,
point connections at the chest pad and both thigh cuffs); their constraint forces are the
human-exoskeleton interaction forces.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from exolift.errors import InvalidInputError
from exolift.sim.anthropometry import Subject
from exolift.sim.paths import asset_path

#: Motor of the RMD-L-5015 class (120 W) with the D-SEA's reduction. The manufacturer's
#: datasheet could not be consulted offline: these are class values, see assets/exo/README.md.
MOTOR_TORQUE_CONSTANT_NM_A = 0.1
GEAR_RATIO = 36.0
ROTOR_INERTIA_KG_M2 = 4.0e-5
MAX_CURRENT_A = 12.0
RATED_POWER_W = 120.0
MAX_MOTOR_SPEED_RAD_S = 220.0  # ~2100 rpm at the rotor
NOMINAL_ASSIST_TORQUE_NM = 30.0

#: Actuator non-idealities (controllers/sea.py: MotorParams; docs/controllers.md). No datasheet of
#: the exact parts could be consulted offline: these are CLASS VALUES for a 120 W brushless motor
#: with a 2-stage planetary gearhead and magnetic/incremental encoders, each with its source.
#: Rotor-side Coulomb friction (Nm). maxon's "Key information" (catalogue, "The motor as an energy
#: converter") treats an EC motor's friction and iron losses as a friction torque
#: M_R = k_M * I_0 (no-load current). maxon EC 45 flat 30 W, 24 V (part 200142): I_0 = 73 mA,
#: 4380 rpm -> k_M = 52 mNm/A -> M_R = 3.8 mNm; a 120 W motor of the same flat iron-core class has
#: ~3x the torque: class value 15 mNm of no-load loss, 2/3 of it Coulomb (10 mNm) ...
MOTOR_COULOMB_FRICTION_NM = 0.010
#: ... and 1/3 viscous at the 220 rad/s rotor speed limit: 5 mNm / 220 rad/s (Nm s/rad, rotor).
MOTOR_VISCOUS_FRICTION_NMS_RAD = 2.3e-5
#: Gearhead Coulomb friction at its output (Nm): class value for a 42 mm 2-stage planetary
#: gearhead (maxon GP 42 C class, max. efficiency 81 % for 2 stages in the catalogue); ~1 % of the
#: 30 Nm nominal output torque as no-load running torque (not a datasheet figure).
GEAR_COULOMB_FRICTION_NM = 0.25
#: Load-dependent gearhead friction (fraction of the transmitted torque, at the output). The same
#: catalogue class gives a 2-stage planetary's maximum efficiency, eta = 81 % (maxon GP 42 C,
#: 2 stages), i.e. a loss at the rated torque tau_r of tau_r (1/eta - 1): tooth-mesh friction grows
#: with the transmitted torque (Coulomb friction with a load-proportional normal force). With the
#: no-load part above, Tc_gear + mu tau_r = tau_r (1/eta - 1) at tau_r = NOMINAL_ASSIST_TORQUE_NM:
#: mu = 1/0.81 - 1 - 0.25/30 = 0.226 (7.0 Nm of gear loss at 30 Nm; 4.8 Nm at 20 Nm).
GEAR_EFFICIENCY = 0.81
#: (derived from GEAR_EFFICIENCY, GEAR_COULOMB_FRICTION_NM and NOMINAL_ASSIST_TORQUE_NM below)
GEAR_LOAD_FRICTION: float
#: Cogging torque amplitude at the rotor (Nm): class value, ~1 % of a ~0.4 Nm continuous torque
#: (slotted iron-core BLDC motors list 0.5-2 % of rated torque; skewed or slotless ones less).
MOTOR_COGGING_NM = 0.004
#: Cogging periods per rotor revolution: LCM(12 slots, 14 poles) = 84, the common 12N14P layout
#: of 50 mm outrunner (gimbal-class) motors like the RMD-L-5015 (layout assumed, not confirmed).
MOTOR_COGGING_PERIODS_PER_REV = 84
#: Motor encoder counts per rotor revolution: incremental 1024 CPT x 4 (quadrature) = 4096, the
#: class of maxon's ENX 16 EASY / MR encoders (1024 CPT variants).
MOTOR_ENCODER_COUNTS = 4096
#: Spring-deflection encoder counts per revolution: 14-bit on-axis magnetic encoder (ams
#: AS5047P-class, 16384 counts/rev): 0.38 mrad, i.e. 0.115 Nm at 300 Nm/rad.
SEA_ENCODER_COUNTS = 16384
#: Current-sensor noise (A, 1 sigma, white at the 1 kHz loop): class value, ~2 LSB of a 12-bit
#: ADC over a +-20 A shunt/Hall channel (9.8 mA LSB) of a servo drive of this class.
CURRENT_NOISE_A = 0.02
#: Gear backlash (rad at the output): not modelled (0). A planetary gearhead of this class lists
#: ~1 deg no-load backlash, but it acts between the rotor and the spring, which needs a rotor
#: degree of freedom separate from the gear output that this plant (one ``motor`` joint, the
#: rotor reflected as armature) does not have; in lifting the spring torque keeps one sign, so
#: the backlash is crossed only near zero assistance.
GEAR_BACKLASH_RAD = 0.0


GEAR_LOAD_FRICTION = (
    1.0 / GEAR_EFFICIENCY - 1.0 - GEAR_COULOMB_FRICTION_NM / NOMINAL_ASSIST_TORQUE_NM
)


@dataclass(frozen=True)
class ExoConfig:
    """How the exoskeleton is built and worn.

    Args:
        misalignment_m: offset (forward, up) of the exoskeleton hip axis from the human hip
            joint centres (m), in the pelvis frame.
        sea_stiffness_nm_rad: D-SEA spring stiffness at the output (Nm/rad).
        sea_damping_nms_rad: spring damping (Nm s/rad).
        coupling_timeconst_s: time constant of the soft couplings (MuJoCo ``solref``), the larger
            the softer (straps and soft tissue).
        coupling_dampratio: damping ratio of the couplings.
    """

    misalignment_m: tuple[float, float] = (0.0, 0.0)
    sea_stiffness_nm_rad: float = 300.0
    sea_damping_nms_rad: float = 0.3
    coupling_timeconst_s: float = 0.02
    coupling_dampratio: float = 1.0

    def __post_init__(self) -> None:
        dx, dz = self.misalignment_m
        if max(abs(dx), abs(dz)) > 0.08:
            raise InvalidInputError(
                f"misalignment {self.misalignment_m} m exceeds the 0.08 m the frame can take; "
                "pass offsets within +-0.08 m"
            )
        if self.sea_stiffness_nm_rad <= 0:
            raise InvalidInputError("sea_stiffness_nm_rad must be positive (Nm/rad)")
        if self.coupling_timeconst_s < 0.002:
            raise InvalidInputError(
                "coupling_timeconst_s must be at least 2 physics steps (0.002 s)"
            )


def _scale_positions(spec: mujoco.MjSpec, s: float) -> None:
    """Scale every position of the exoskeleton by ``s`` (its sizes and masses stay)."""
    for body in spec.bodies:
        if body.name == "world":
            continue
        body.pos = np.asarray(body.pos) * s
        body.ipos = np.asarray(body.ipos) * s
    for geom in spec.geoms:
        geom.pos = np.asarray(geom.pos) * s
        fromto = np.asarray(geom.fromto)
        if not np.isnan(fromto[0]):
            geom.fromto = fromto * s
    for site in spec.sites:
        site.pos = np.asarray(site.pos) * s
    for cam in spec.cameras:
        cam.pos = np.asarray(cam.pos) * s


def exo_spec(subject: Subject, config: ExoConfig | None = None) -> mujoco.MjSpec:
    """The exoskeleton's MjSpec fitted to ``subject``, in the frame of the human pelvis."""
    config = config or ExoConfig()
    spec = mujoco.MjSpec.from_file(str(asset_path("exo", "exo.xml")))
    _scale_positions(spec, subject.length_scale)
    dx, dz = config.misalignment_m
    offset = np.array([dx, 0.0, dz])
    # Move the hip axis; the strap and cuff anchors stay on the human's landmarks.
    spec.body("trunk_frame").pos = np.asarray(spec.body("trunk_frame").pos) + offset
    for name in ("back_plate", "motor_rotor"):
        spec.body(name).pos = np.asarray(spec.body(name).pos) - offset
    for side in ("l", "r"):
        spec.body(f"cuff_{side}").pos = np.asarray(spec.body(f"cuff_{side}").pos) - offset
    # The motor: one source of truth for its constants (the XML's values are placeholders).
    spec.joint("motor").armature = ROTOR_INERTIA_KG_M2 * GEAR_RATIO**2
    motor = spec.actuator("motor")
    motor.gear = [MOTOR_TORQUE_CONSTANT_NM_A * GEAR_RATIO, 0, 0, 0, 0, 0]
    motor.ctrlrange = [-MAX_CURRENT_A, MAX_CURRENT_A]
    tendon = spec.tendon("sea")
    tendon.stiffness = [config.sea_stiffness_nm_rad, 0.0, 0.0]
    tendon.damping = [config.sea_damping_nms_rad, 0.0, 0.0]
    return spec


#: (human site, exoskeleton site, constraint type) of each coupling.
COUPLINGS = (
    ("belt", "pelvis_belt", "belt_anchor", mujoco.mjtEq.mjEQ_WELD),
    ("chest", "thorax_pad", "chest_anchor", mujoco.mjtEq.mjEQ_CONNECT),
    ("cuff_l", "thigh_l_cuff", "cuff_anchor_l", mujoco.mjtEq.mjEQ_CONNECT),
    ("cuff_r", "thigh_r_cuff", "cuff_anchor_r", mujoco.mjtEq.mjEQ_CONNECT),
)


def couple(
    spec: mujoco.MjSpec,
    *,
    config: ExoConfig | None = None,
    human_prefix: str = "human/",
    exo_prefix: str = "exo/",
) -> None:
    """Add the soft human-exoskeleton couplings to a composed scene ``spec``.

    Each coupling is an equality constraint named ``coupling_<name>`` between a human site and
    an exoskeleton site that coincide in the initial pose.
    """
    config = config or ExoConfig()
    for name, human_site, exo_site, eq_type in COUPLINGS:
        eq = spec.add_equality()
        eq.name = f"coupling_{name}"
        eq.type = eq_type
        eq.objtype = mujoco.mjtObj.mjOBJ_SITE
        eq.name1 = human_prefix + human_site
        eq.name2 = exo_prefix + exo_site
        # Site-based constraints make the two sites coincide (a weld: their frames too); the
        # default data (torque scale 1) is what we want.
        eq.solref = [config.coupling_timeconst_s, config.coupling_dampratio]
        eq.solimp = [0.95, 0.99, 0.001, 0.5, 2.0]
