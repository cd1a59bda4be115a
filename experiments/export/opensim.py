"""``exolift export opensim``: a trial folder as OpenSim files.

From a trial folder (``summary.json`` + ``timeseries.parquet``) write, atomically, into a new
folder:

- ``model.osim``: the subject's human (OpenSim 4 XML), built from the same compiled MuJoCo
  model the trial ran: the same 16 bodies, masses, centres of mass, inertias, joint centres and
  axes, the free root as a 6-dof ``ground_pelvis`` joint, every hinge as a coordinate of the
  same name and sign, the joints' viscous damping as ``ExpressionBasedCoordinateForce`` s, and
  gravity ``0 0 -9.81`` (z up, as in exolift). No muscles (their activations are a table);
- ``kinematics.mot``: every coordinate over time (rad and m, ``inDegrees=no``);
- ``external_loads.xml`` + ``grf.mot``: the ground reaction of each foot (force, centre of
  pressure on the floor, free moment) and the held box's load on each hand (force at the
  grip, torque), all in the ground frame;
- ``moments.sto``: exolift's inverse-dynamics moments as generalised forces on the
  coordinates (OpenSim's sign: along the coordinate, i.e. flexion positive, the negative of the
  ``*_moment_nm`` columns, which are extension positive);
- ``activations.sto`` and ``emg.sto``: static optimisation's activations and the EMG proxy.

The name map (exolift column -> OpenSim coordinate) is :func:`coordinate_map`; see
docs/opensim.md.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from exolift.errors import ExoliftError, InvalidInputError
from exolift.sim.recorded import read_table  # noqa: F401  (the .mot/.sto reader, re-exported)

#: The root's coordinates: OpenSim name -> (timeseries column, unit kind); rotations are the
#: intrinsic z-y-x angles of the pelvis (yaw, forward tilt, roll), then the translations.
PELVIS_COORDINATES = {
    "pelvis_rotation": "pelvis_rotation_rad",
    "pelvis_tilt": "pelvis_tilt_rad",
    "pelvis_list": "pelvis_list_rad",
    "pelvis_tx": "pelvis_tx_m",
    "pelvis_ty": "pelvis_ty_m",
    "pelvis_tz": "pelvis_tz_m",
}

#: exolift's net-moment columns (extension positive) and the coordinate they act on.
MOMENT_COLUMNS = {
    "l5s1_moment_nm": "l5s1_flexion",
    "hip_moment_l_nm": "hip_flexion_l",
    "hip_moment_r_nm": "hip_flexion_r",
    "knee_moment_l_nm": "knee_flexion_l",
    "knee_moment_r_nm": "knee_flexion_r",
}

SIDES = ("l", "r")
#: The exoskeleton's couplings and the human body each one loads (zero loads without it).
EXO_BODIES = {"belt": "pelvis", "chest": "thorax", "cuff_l": "thigh_l", "cuff_r": "thigh_r"}
FILES = (
    "model.osim",
    "kinematics.mot",
    "external_loads.xml",
    "grf.mot",
    "moments.sto",
    "activations.sto",
    "emg.sto",
)


class ExportError(ExoliftError):
    """A trial folder that cannot be exported."""


class ExportInputError(ExportError, InvalidInputError):
    """Not a trial folder, or one without the columns the export needs."""


def coordinate_map(joints: Sequence[str] | None = None) -> dict[str, str]:
    """OpenSim coordinate -> exolift ``timeseries.parquet`` column: the pelvis' six, then one
    ``q_<joint>_rad`` per human joint (the coordinate keeps the joint's name and sign)."""
    if joints is None:
        from exolift.sim.human import joint_names

        joints = joint_names()
    out = dict(PELVIS_COORDINATES)
    out.update({j: f"q_{j}_rad" for j in joints})
    return out


# -- the model -------------------------------------------------------------------------------
def _v(xs) -> str:
    return " ".join(f"{float(x):.12g}" for x in xs)


def _complete_axes(axes: list[np.ndarray]) -> list[np.ndarray]:
    """Fill a list of 0-3 rotation axes up to three independent ones (for the unused slots)."""
    out = [np.asarray(a, dtype=float) / np.linalg.norm(a) for a in axes]
    for cand in np.eye(3):
        if len(out) == 3:
            break
        mat = np.array([*out, cand])
        if np.linalg.matrix_rank(mat, tol=1e-6) == len(out) + 1:
            out.append(cand)
    return out


def _transform_axis(name: str, coord: str | None, axis) -> str:
    if coord is None:
        fn = '<Constant name="function"><value>0</value></Constant>'
        coords = "<coordinates></coordinates>"
    else:
        fn = '<LinearFunction name="function"><coefficients>1 0</coefficients></LinearFunction>'
        coords = f"<coordinates>{coord}</coordinates>"
    return f'<TransformAxis name="{name}">{coords}<axis>{_v(axis)}</axis>{fn}</TransformAxis>\n'


def _coordinate(name: str, lo: float, hi: float, rotational: bool) -> str:
    return (
        f'<Coordinate name="{name}"><default_value>0</default_value>'
        f"<default_speed_value>0</default_speed_value><range>{lo:.9g} {hi:.9g}</range>"
        "<clamped>false</clamped><locked>false</locked></Coordinate>\n"
    )


def _quat_to_xyz(quat) -> tuple[float, float, float]:
    """OpenSim's frame orientation: body-fixed X-Y-Z Euler angles of a quaternion."""
    import mujoco

    r = np.empty(9)
    mujoco.mju_quat2Mat(r, np.asarray(quat, dtype=float))
    r = r.reshape(3, 3)
    b = math.asin(max(-1.0, min(1.0, r[0, 2])))
    a = math.atan2(-r[1, 2], r[2, 2])
    c = math.atan2(-r[0, 1], r[0, 0])
    return a, b, c


def human_model(subject):
    """The compiled MuJoCo model of ``subject``'s human alone (the trial scene's human)."""
    import mujoco

    from exolift.sim.human import human_mjcf

    return mujoco.MjModel.from_xml_string(human_mjcf(subject))


def osim_model_xml(model, *, name: str = "exolift_human", prefix: str = "") -> str:
    """OpenSim 4 model XML of the human in a compiled MuJoCo ``model`` (bodies named
    ``prefix + <body>``; the exoskeleton, boxes and muscles are not part of it)."""
    import mujoco

    bodies = [
        b
        for b in range(1, model.nbody)
        if model.body(b).name.startswith(prefix) and model.body(b).name != prefix + "world"
    ]
    names = {b: model.body(b).name[len(prefix) :] for b in bodies}
    body_xml, joint_xml, force_xml = [], [], []
    for b in bodies:
        mass = float(model.body_mass[b])
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, model.body_iquat[b])
        rot = rot.reshape(3, 3)
        inertia = rot @ np.diag(model.body_inertia[b]) @ rot.T
        ixx, iyy, izz = np.diag(inertia)
        body_xml.append(
            f'<Body name="{names[b]}"><mass>{mass:.12g}</mass>'
            f"<mass_center>{_v(model.body_ipos[b])}</mass_center>"
            f"<inertia>{_v([ixx, iyy, izz, inertia[0, 1], inertia[0, 2], inertia[1, 2]])}"
            "</inertia></Body>\n"
        )
        parent = int(model.body_parentid[b])
        pname = "ground" if parent == 0 else names[parent]
        ppath = "/ground" if parent == 0 else f"/bodyset/{pname}"
        jnts = [j for j in range(model.njnt) if model.jnt_bodyid[j] == b]
        jpos = model.jnt_pos[jnts[0]] if jnts else np.zeros(3)
        if jnts and any(np.abs(model.jnt_pos[j] - jpos).max() > 1e-12 for j in jnts):
            raise ExportError(f"body {names[b]}: joints at different points are not exported")
        # the joint's frame in the parent: the body's frame offset, at the joint's centre
        body_rot = np.empty(9)
        mujoco.mju_quat2Mat(body_rot, model.body_quat[b])
        ppos = model.body_pos[b] + body_rot.reshape(3, 3) @ jpos
        orient = _quat_to_xyz(model.body_quat[b])
        if jnts and model.jnt_type[jnts[0]] == mujoco.mjtJoint.mjJNT_FREE:
            ppos, orient = np.zeros(3), (0.0, 0.0, 0.0)  # a free joint's qpos is its pose
        jname = f"{pname}_{names[b]}"
        frames = (
            f'<frames><PhysicalOffsetFrame name="{pname}_offset">'
            f"<socket_parent>{ppath}</socket_parent><translation>{_v(ppos)}</translation>"
            f"<orientation>{_v(orient)}</orientation></PhysicalOffsetFrame>"
            f'<PhysicalOffsetFrame name="{names[b]}_offset">'
            f"<socket_parent>/bodyset/{names[b]}</socket_parent>"
            f"<translation>{_v(jpos)}</translation><orientation>0 0 0</orientation>"
            "</PhysicalOffsetFrame></frames>"
        )
        sockets = (
            f"<socket_parent_frame>{pname}_offset</socket_parent_frame>"
            f"<socket_child_frame>{names[b]}_offset</socket_child_frame>"
        )
        if not jnts:
            joint_xml.append(f'<WeldJoint name="{jname}">{sockets}{frames}</WeldJoint>\n')
            continue
        types = {int(model.jnt_type[j]) for j in jnts}
        coords, rot_axes, rot_coords, trans = [], [], [], [None, None, None]
        if types == {int(mujoco.mjtJoint.mjJNT_FREE)}:
            for c in ("pelvis_rotation", "pelvis_tilt", "pelvis_list"):
                coords.append(_coordinate(c, -2 * math.pi, 2 * math.pi, True))
            for c in ("pelvis_tx", "pelvis_ty", "pelvis_tz"):
                coords.append(_coordinate(c, -50.0, 50.0, False))
            rot_axes = [np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), np.array([1.0, 0, 0])]
            rot_coords = ["pelvis_rotation", "pelvis_tilt", "pelvis_list"]
            trans = ["pelvis_tx", "pelvis_ty", "pelvis_tz"]
        elif types == {int(mujoco.mjtJoint.mjJNT_HINGE)} and len(jnts) <= 3:
            for j in jnts:
                jn = model.joint(j).name[len(prefix) :]
                lo, hi = model.jnt_range[j] if model.jnt_limited[j] else (-math.pi, math.pi)
                coords.append(_coordinate(jn, lo, hi, True))
                rot_axes.append(model.jnt_axis[j].copy())
                rot_coords.append(jn)
                damping = float(model.dof_damping[model.jnt_dofadr[j]])
                if damping > 0:
                    force_xml.append(
                        f'<ExpressionBasedCoordinateForce name="damping_{jn}">'
                        f"<coordinate>{jn}</coordinate>"
                        f"<expression>-{damping:.12g}*qdot</expression>"
                        "</ExpressionBasedCoordinateForce>\n"
                    )
        else:
            raise ExportError(f"body {names[b]}: joint types {sorted(types)} are not exported")
        axes = _complete_axes(rot_axes)
        st = "".join(
            _transform_axis(f"rotation{k + 1}", rot_coords[k] if k < len(rot_coords) else None, a)
            for k, a in enumerate(axes)
        )
        st += "".join(
            _transform_axis(f"translation{k + 1}", trans[k], np.eye(3)[k]) for k in range(3)
        )
        joint_xml.append(
            f'<CustomJoint name="{jname}">{sockets}<coordinates>{"".join(coords)}</coordinates>'
            f"{frames}<SpatialTransform>{st}</SpatialTransform></CustomJoint>\n"
        )
    g = model.opt.gravity
    return (
        '<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="40000">\n'
        f'<Model name="{name}">\n'
        "<credits>exolift: the human of the MuJoCo model (de Leva 1996 segments)</credits>\n"
        "<publications>exolift docs/opensim.md</publications>\n"
        "<length_units>meters</length_units>\n<force_units>N</force_units>\n"
        f"<gravity>{_v(g)}</gravity>\n"
        '<Ground name="ground"/>\n'
        f'<BodySet name="bodyset"><objects>\n{"".join(body_xml)}</objects><groups/></BodySet>\n'
        f'<JointSet name="jointset"><objects>\n{"".join(joint_xml)}</objects><groups/>'
        "</JointSet>\n"
        f'<ForceSet name="forceset"><objects>\n{"".join(force_xml)}</objects><groups/>'
        "</ForceSet>\n"
        "</Model>\n</OpenSimDocument>\n"
    )


# -- tables ----------------------------------------------------------------------------------
def write_table(
    path: Path,
    name: str,
    time_s: np.ndarray,
    columns: Mapping[str, np.ndarray],
    *,
    in_degrees: bool = False,
    units: str | None = None,
) -> None:
    """An OpenSim ``.mot``/``.sto`` table: the header (``version=1``, ``nRows``, ``nColumns``
    with time, ``inDegrees``, ``endheader``), then tab-separated rows."""
    data = np.column_stack(
        [np.asarray(time_s, float)] + [np.asarray(v, float) for v in columns.values()]
    )
    lines = [
        name,
        "version=1",
        f"nRows={data.shape[0]}",
        f"nColumns={data.shape[1]}",
        f"inDegrees={'yes' if in_degrees else 'no'}",
    ]
    if units:
        lines.append(f"units={units}")
    lines += ["endheader", "\t".join(["time", *columns])]
    body = "\n".join("\t".join(f"{x:.10g}" for x in row) for row in np.nan_to_num(data))
    path.write_text("\n".join(lines) + "\n" + body + "\n")


def external_loads_xml(datafile: str = "grf.mot") -> str:
    """``ExternalLoads``: one ``ExternalForce`` per foot (ground reaction) and per hand (box)."""
    forces = []
    for side in SIDES:
        forces.append(
            (
                f"ground_{side}",
                f"foot_{side}",
                f"ground_force_{side}_v",
                f"ground_force_{side}_p",
                f"ground_torque_{side}_",
            )
        )
    for side in SIDES:
        forces.append(
            (
                f"box_on_hand_{side}",
                f"hand_{side}",
                f"hand_force_{side}_v",
                f"hand_force_{side}_p",
                f"hand_torque_{side}_",
            )
        )
    for c, body in EXO_BODIES.items():
        forces.append(
            (f"exo_{c}", body, f"exo_{c}_force_v", f"exo_{c}_force_p", f"exo_{c}_torque_")
        )
    objs = "".join(
        f'<ExternalForce name="{n}"><applied_to_body>{body}</applied_to_body>'
        "<force_expressed_in_body>ground</force_expressed_in_body>"
        "<point_expressed_in_body>ground</point_expressed_in_body>"
        f"<force_identifier>{fi}</force_identifier><point_identifier>{pi}</point_identifier>"
        f"<torque_identifier>{ti}</torque_identifier><data_source_name>{datafile}"
        "</data_source_name></ExternalForce>\n"
        for n, body, fi, pi, ti in forces
    )
    return (
        '<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="40000">\n'
        f'<ExternalLoads name="externalloads"><objects>\n{objs}</objects><groups/>'
        f"<datafile>{datafile}</datafile></ExternalLoads>\n</OpenSimDocument>\n"
    )


def grf_columns(ts: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The ``grf.mot`` columns (N, m, Nm; ground frame) from a trial's table."""
    out: dict[str, np.ndarray] = {}
    zero = np.zeros(len(ts["time_s"]))
    for side in SIDES:
        for ax in "xyz":
            out[f"ground_force_{side}_v{ax}"] = ts[f"grf_{side}_{ax}_n"]
        for ax in "xyz":
            out[f"ground_force_{side}_p{ax}"] = ts[f"cop_{side}_{ax}_m"]
        out[f"ground_torque_{side}_x"] = zero
        out[f"ground_torque_{side}_y"] = zero
        out[f"ground_torque_{side}_z"] = ts[f"free_moment_{side}_nm"]
    for side in SIDES:
        for ax in "xyz":
            out[f"hand_force_{side}_v{ax}"] = ts[f"hand_force_{side}_{ax}_n"]
        for ax in "xyz":
            out[f"hand_force_{side}_p{ax}"] = ts[f"hand_point_{side}_{ax}_m"]
        for ax in "xyz":
            out[f"hand_torque_{side}_{ax}"] = ts[f"hand_torque_{side}_{ax}_nm"]
    for c in EXO_BODIES:
        for ax in "xyz":
            out[f"exo_{c}_force_v{ax}"] = ts[f"exo_{c}_force_{ax}_n"]
        for ax in "xyz":
            out[f"exo_{c}_force_p{ax}"] = ts[f"exo_{c}_point_{ax}_m"]
        for ax in "xyz":
            out[f"exo_{c}_torque_{ax}"] = ts[f"exo_{c}_torque_{ax}_nm"]
    return out


# -- the export ------------------------------------------------------------------------------
def load_trial(trial_dir: str | Path) -> tuple[dict, dict[str, np.ndarray]]:
    """``summary.json`` and the columns of ``timeseries.parquet`` of a trial folder."""
    trial_dir = Path(trial_dir)
    summary_path, ts_path = trial_dir / "summary.json", trial_dir / "timeseries.parquet"
    if not summary_path.is_file() or not ts_path.is_file():
        raise ExportInputError(
            f"{trial_dir} is not a trial folder (needs summary.json and timeseries.parquet); "
            "pass the --out folder of `exolift trial`"
        )
    try:
        summary = json.loads(summary_path.read_text())
        import pyarrow.parquet as pq

        table = pq.read_table(ts_path)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is bad input
        raise ExportInputError(f"cannot read the trial folder {trial_dir}: {exc}") from None
    ts = {c: table.column(c).to_numpy() for c in table.column_names}
    return summary, ts


def subject_of(summary: Mapping):
    from exolift.sim.anthropometry import Subject

    s = summary.get("subject") or {}
    try:
        return Subject(
            height_m=float(s["height_m"]),
            mass_kg=float(s["mass_kg"]),
            id=str(s.get("id", "S00")),
            sex=str(s.get("sex", "male")),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ExportInputError(f"summary.json has no usable subject ({exc})") from None


def kinematics_columns(ts: Mapping[str, np.ndarray], joints=None) -> dict[str, np.ndarray]:
    """The ``kinematics.mot`` columns (coordinate -> values; rad, m): the pelvis yaw unwrapped."""
    cmap = coordinate_map(joints)
    missing = [c for c in cmap.values() if c not in ts]
    if missing:
        raise ExportInputError(
            f"the trial's table lacks {missing[:4]}{'...' if len(missing) > 4 else ''}; "
            "rerun the trial with this exolift (older trials lack the full kinematics)"
        )
    out = {k: np.asarray(ts[c], float) for k, c in cmap.items()}
    out["pelvis_rotation"] = np.unwrap(out["pelvis_rotation"])
    return out


def export_opensim(trial_dir: str | Path, out: str | Path, *, overwrite: bool = False):
    """Write the OpenSim files of a trial folder into ``out`` (atomically); returns their
    paths. Raises :class:`ExportInputError` on a folder that is not a (recent) trial."""
    from exolift.io import atomic_dir

    summary, ts = load_trial(trial_dir)
    subject = subject_of(summary)
    kin = kinematics_columns(ts)
    missing = [
        c
        for c in ("grf_l_z_n", "hand_force_l_x_n", "exo_belt_force_x_n", *MOMENT_COLUMNS)
        if c not in ts
    ]
    if missing:
        raise ExportInputError(f"the trial's table lacks {missing}; rerun the trial")
    model = human_model(subject)
    xml = osim_model_xml(model, name=f"exolift_{subject.id}")
    t = np.asarray(ts["time_s"], float)
    moments = {f"{j}_moment": -np.asarray(ts[c], float) for c, j in MOMENT_COLUMNS.items()}
    acts = {c[4:]: ts[c] for c in ts if c.startswith("act_")}
    emg = {c[4:]: ts[c] for c in ts if c.startswith("emg_")}
    with atomic_dir(out, overwrite=overwrite, kind="opensim export") as tmp:
        (tmp / "model.osim").write_text(xml)
        write_table(tmp / "kinematics.mot", "Coordinates", t, kin, units="rad, m")
        write_table(
            tmp / "grf.mot", "ExternalLoads", t, grf_columns(ts), units="N, m, Nm (ground frame)"
        )
        (tmp / "external_loads.xml").write_text(external_loads_xml("grf.mot"))
        write_table(
            tmp / "moments.sto",
            "exolift inverse dynamics",
            t,
            moments,
            units="Nm (generalised force along the coordinate)",
        )
        write_table(tmp / "activations.sto", "Activations", t, acts, units="1 (0-1)")
        write_table(tmp / "emg.sto", "EMG proxy", t, emg, units="fraction of MVC")
    return [Path(out) / f for f in FILES]


def opensim_inverse_dynamics(
    export_dir: str | Path, *, lowpass_hz: float = -1.0, results: str | Path | None = None
) -> dict[str, np.ndarray]:
    """Run OpenSim's own ``InverseDynamicsTool`` on an export's model, kinematics and
    external loads; returns its generalised forces (``<coordinate>_moment`` /
    ``_force`` -> values, with ``time``). Needs the ``opensim`` package (extra ``[opensim]``).

    ``lowpass_hz``: the tool's low-pass of the coordinates (-1: none; the accelerations are
    then the derivatives of its splines through the samples)."""
    import tempfile

    import opensim as osim

    export_dir = Path(export_dir).resolve()
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = Path(results).resolve() if results is not None else Path(tmp)
        model = osim.Model(str(export_dir / "model.osim"))
        model.initSystem()
        tool = osim.InverseDynamicsTool()
        tool.setModel(model)
        tool.setCoordinatesFileName(str(export_dir / "kinematics.mot"))
        tool.setExternalLoadsFileName(str(export_dir / "external_loads.xml"))
        _, kin = read_table(export_dir / "kinematics.mot")
        tool.setStartTime(float(kin["time"][0]))
        tool.setEndTime(float(kin["time"][-1]))
        tool.setLowpassCutoffFrequency(lowpass_hz)
        tool.setResultsDir(str(out_dir))
        tool.setOutputGenForceFileName("inverse_dynamics.sto")
        excluded = osim.ArrayStr()
        tool.setExcludedForces(excluded)
        if not tool.run():
            raise ExportError("OpenSim's InverseDynamicsTool failed")
        _, cols = read_table(out_dir / "inverse_dynamics.sto")
    return cols
