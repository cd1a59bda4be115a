"""Recorded motions in: an OpenSim ``.mot`` of coordinates as the human's reference motion.

:func:`reference_from_mot` reads a motion file (OpenSim's ``.mot``/``.sto`` table: a header
ending in ``endheader``, ``inDegrees=yes|no``, then a ``time`` column and one column per
coordinate), maps its columns onto the human's generalised coordinates by a name map
(:data:`COORDINATES`, the names ``exolift export opensim`` writes), resamples it at
:data:`~exolift.sim.motion.SAMPLE_HZ` and returns a :class:`~exolift.sim.motion.Reference`
that the trial's computed-torque controller tracks like a scripted one. The grasps, releases,
lift phases and the box in the hands come from a ``base`` reference (the trial's own scripted
motion, so the protocol's box schedule is kept; see ``TrialSpec.motion_file``) sampled at the
recorded times; without one the subject stands (feet planted, no box).

The name map, file column -> (exolift coordinate, scale): the pelvis ``pelvis_tx``,
``pelvis_ty``, ``pelvis_tz`` (m, world x forward, y left, z up), ``pelvis_rotation`` (yaw
about z), ``pelvis_tilt`` (forward tilt about the yawed y), ``pelvis_list`` (roll; exolift's
references have none, so it must stay below :data:`MAX_LIST_RAD`), and every human joint by
its own name (``l5s1_flexion``, ``hip_flexion_l``, ...; flexion positive, see
:mod:`exolift.sim.human`). Rotations in rad, or degrees with ``inDegrees=yes``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from exolift.errors import InvalidInputError
from exolift.sim.human import joint_names
from exolift.sim.motion import SAMPLE_HZ, MotionError, Reference

#: The root's coordinates in a motion file, in the reference's order (x, y, z, yaw, pitch).
PELVIS = ("pelvis_tx", "pelvis_ty", "pelvis_tz", "pelvis_rotation", "pelvis_tilt")
TRANSLATIONS = frozenset({"pelvis_tx", "pelvis_ty", "pelvis_tz"})
#: The largest pelvis roll (rad) a recorded motion may have: exolift's root has no roll.
MAX_LIST_RAD = 0.05


class MotionFileError(MotionError, InvalidInputError):
    """A motion file that cannot drive the human (unreadable, bad table, missing coordinates)."""


def coordinates() -> list[str]:
    """Every coordinate a motion file must give, in the reference's column order."""
    return [*PELVIS, *joint_names()]


#: The default name map: file column -> (coordinate, scale); the identity on exolift's names.
COORDINATES: dict[str, tuple[str, float]] = {c: (c, 1.0) for c in coordinates()}


def read_table(path: str | Path) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """Read an OpenSim ``.mot``/``.sto`` table: ``(header key=values, columns)``; the columns
    include ``time``.

    Raises:
        MotionFileError: not such a file (no ``endheader``, ragged or non-numeric rows).
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MotionFileError(f"cannot read motion file {path}: {exc}") from None
    lines = text.splitlines()
    try:
        end = next(i for i, ln in enumerate(lines) if ln.strip().lower() == "endheader")
    except StopIteration:
        raise MotionFileError(
            f"{path} is not an OpenSim .mot/.sto file (no 'endheader' line)"
        ) from None
    header = {}
    for ln in lines[:end]:
        if "=" in ln:
            k, _, v = ln.partition("=")
            header[k.strip()] = v.strip()
    rows = [ln for ln in lines[end + 1 :] if ln.strip()]
    if len(rows) < 2:
        raise MotionFileError(f"{path} has no data rows after its column labels")
    labels = rows[0].split()
    try:
        data = np.array([[float(x) for x in r.split()] for r in rows[1:]])
    except ValueError as exc:
        raise MotionFileError(f"{path}: non-numeric data ({exc})") from None
    if data.ndim != 2 or data.shape[1] != len(labels):
        raise MotionFileError(
            f"{path}: rows do not have one value per column label ({len(labels)} labels)"
        )
    if labels[0].lower() != "time":
        raise MotionFileError(f"{path}: the first column is {labels[0]!r}, not 'time'")
    cols = {lab: data[:, k] for k, lab in enumerate(labels)}
    cols["time"] = cols.pop(labels[0])
    return header, cols


def reference_from_mot(
    path: str | Path,
    *,
    base: Reference | None = None,
    name_map: Mapping[str, tuple[str, float]] | None = None,
) -> Reference:
    """The reference motion of a recorded OpenSim motion file (see the module docstring).

    Args:
        path: the ``.mot`` file (e.g. ``kinematics.mot`` of ``exolift export opensim``).
        base: the reference whose phases, box in the hands, targets, grasp/release events,
            lift cycles and box positions the recorded motion keeps (sampled at its times).
        name_map: file column -> (exolift coordinate, scale) (default :data:`COORDINATES`);
            columns not in it are ignored.

    Raises:
        MotionFileError: an unreadable or malformed file, a missing coordinate, too few or
            non-increasing times, non-finite values, or a pelvis roll exolift cannot follow.
    """
    path = Path(path)
    header, cols = read_table(path)
    name_map = COORDINATES if name_map is None else name_map
    deg = header.get("inDegrees", "no").strip().lower() == "yes"
    values: dict[str, np.ndarray] = {}
    for col, (coord, scale) in name_map.items():
        if col in cols:
            v = cols[col] * float(scale)
            if deg and coord not in TRANSLATIONS and coord != "time":
                v = np.deg2rad(v)
            values[coord] = v
    missing = [c for c in coordinates() if c not in values]
    if missing:
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise MotionFileError(
            f"{path} lacks the coordinates {', '.join(missing[:5])}{more}; "
            "name its columns as docs/opensim.md's name map says"
        )
    t = np.asarray(cols["time"], float)
    if len(t) < 4 or not np.all(np.diff(t) > 0):
        raise MotionFileError(f"{path}: needs at least 4 rows at strictly increasing times")
    data = np.column_stack([values[c] for c in coordinates()])
    if not np.all(np.isfinite(data)) or not np.all(np.isfinite(t)):
        raise MotionFileError(f"{path}: non-finite values")
    roll = values.get("pelvis_list")
    if roll is None and "pelvis_list" in cols:
        roll = np.deg2rad(cols["pelvis_list"]) if deg else cols["pelvis_list"]
    if roll is not None and np.max(np.abs(roll)) > MAX_LIST_RAD:
        raise MotionFileError(
            f"{path}: pelvis_list reaches {np.max(np.abs(roll)):.3f} rad; exolift's pelvis has "
            f"no roll (at most {MAX_LIST_RAD} rad accepted)"
        )
    t = t - t[0]
    n = int(np.floor(t[-1] * SAMPLE_HZ + 1e-9)) + 1
    times = np.arange(n) / SAMPLE_HZ
    on_grid = len(t) == n and np.allclose(t, times, atol=1e-6)
    coords = data if on_grid else CubicSpline(t, data, axis=0)(times)
    if base is None:
        phases = np.zeros(n, dtype=np.int8)
        held = np.zeros(n)
        targets: list = [None] * n
        events, cycles, boxes = [], [], {}
        names = joint_names()
    else:
        i = np.clip(np.round(times * SAMPLE_HZ).astype(int), 0, len(base.phases) - 1)
        phases = base.phases[i].copy()
        held = base.held_kg[i].copy()
        targets = [base.targets[k] for k in i]
        events, cycles = list(base.events), list(base.cycles)
        boxes = dict(base.box_positions)
        names = list(base.joint_names)
    return Reference(
        times=times,
        coords=coords,
        phases=phases,
        held_kg=held,
        targets=targets,
        events=events,
        cycles=cycles,
        joint_names=names,
        box_positions=boxes,
    )
