"""Rerun recordings of trials: ``trial.rrd`` of ``exolift trial --rerun`` (rerun-sdk 0.41).

Everything is on the ``sim_time`` timeline (simulated seconds, a duration). Entity paths:

* ``world/bodies/<body>`` (body name with ``/`` as ``_``, e.g. ``world/bodies/human_pelvis``):
  a ``Transform3D`` per pose sample (``pose_hz``) and, static below it, ``.../geoms``: the
  body's boxes, capsules (cylinders drawn as capsules) and spheres/ellipsoids;
  ``world/skeleton``: line strips from each body to its parent (a quick stick figure);
* ``world/hip_rgb`` (camera pose + ``Pinhole``), ``world/hip_rgb/image`` (JPEG-compressed RGB),
  ``world/hip_rgb/detections`` (``Boxes2D``: the boxes seen, the selected one, and while a
  decision is in force the box with its predicted class), ``world/hip_tof`` +
  ``world/hip_tof/depth`` (the 8-bit ToF frame as a PNG-encoded 16-bit depth image, mm), at
  ``image_hz``, rendered in a spawned process like the videos (scenes with the exoskeleton);
* ``exo/<column>`` (the controller's torques and estimates: ``tau_adj_nm``, ``tau_cmd_nm``,
  ``exo_hip_torque_nm``, ``tau_spring_nm``, ``theta_est_rad``, ``k_pyl``,
  ``payload_class_est``, ...), ``human/<column>`` (``trunk_flexion_rad``, moments,
  ``box_in_hands_kg``, ``lift_phase``, ...), ``muscles/act/<m>`` and ``muscles/emg/<m>``:
  ``Scalars`` at the log rate (muscles at ``pose_hz``; columns that are all NaN are left out);
* ``events``: ``TextLog`` of lift onsets and perception decisions.

The whole recording is written by a spawned process from copies of the run's arrays, with a
file sink (``RecordingStream.save``): no viewer is started, and the run is only read.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from exolift.controllers.cascade import CONTRACT_COLUMNS
from exolift.experiments.media.video import (
    CLASS_COLORS,
    CLASS_NAMES,
    DETECTION_MODES,
    VideoError,
    _load_model,
    _spawned,
    decision_at,
    frame_indices,
    trial_payload,
)

__all__ = ["EXO_COLUMNS", "blueprint", "write_rrd"]

#: Time-series columns logged under ``exo/`` (the rest of the numeric ones go under ``human/``
#: or ``muscles/``).
EXO_COLUMNS = (
    *CONTRACT_COLUMNS,
    "exo_hip_torque_nm",
    "exo_l5s1_moment_nm",
    "exo_hip_moment_l_nm",
    "exo_hip_moment_r_nm",
    "payload_class_est",
)
TIMELINE = "sim_time"


def entity_for_column(col: str) -> str:
    """Where a time-series column is logged."""
    if col.startswith("act_"):
        return f"muscles/act/{col[4:]}"
    if col.startswith("emg_"):
        return f"muscles/emg/{col[4:]}"
    if col in EXO_COLUMNS:
        return f"exo/{col}"
    return f"human/{col}"


#: Muscles of the back (erector spinae longissimus / iliocostalis, multifidus): the rest of
#: the EMG columns are the legs' and the abdominals'.
BACK_PREFIXES = ("esl", "esi", "mf")


def blueprint(columns):
    """The viewer's layout for a trial: what a person looks at first.

    Left the 3D scene (bodies, the hip cameras' frusta); right the hip camera with its
    detections, then the torque commanded by the law, the reference after the safety layer
    and what the device delivered, back vs leg EMG, and the lift phase; the event log below.
    """
    import rerun.blueprint as rrb

    cols = list(columns)
    emg = [c for c in cols if c.startswith("emg_")]
    back = [entity_for_column(c) for c in emg if c[4:].startswith(BACK_PREFIXES)]
    legs = [entity_for_column(c) for c in emg if not c[4:].startswith(BACK_PREFIXES)]
    torque = [
        entity_for_column(c)
        for c in ("tau_cmd_nm", "tau_adj_nm", "tau_spring_nm", "exo_hip_torque_nm")
        if c in cols
    ]
    series = [
        rrb.TimeSeriesView(name="Assistance torque (Nm): commanded vs delivered", contents=torque),
        rrb.TimeSeriesView(name="Back EMG (fraction of MVC)", contents=back),
        rrb.TimeSeriesView(name="Leg and trunk-flexor EMG (fraction of MVC)", contents=legs),
    ]
    if "lift_phase" in cols:
        series.append(
            rrb.TimeSeriesView(name="Lift phase", contents=[entity_for_column("lift_phase")])
        )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="Scene", origin="world"),
                rrb.TextLogView(name="Events", origin="events"),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                rrb.Spatial2DView(name="Hip camera", origin="world/hip_rgb"),
                *series,
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def body_entity(name: str) -> str:
    return "world/bodies/" + (name.replace("/", "_") or "world")


def write_rrd(
    path: str | Path,
    run: dict,
    *,
    pose_hz: float = 50.0,
    image_hz: float = 10.0,
    images: bool = True,
    detections: str = "auto",
    jpeg_quality: int = 80,
) -> dict:
    """Write a trial's rerun recording (in a spawned process; the run is only read).

    Args:
        path: the ``.rrd`` to write.
        run: what :func:`experiments.run_trial.run_trial` returned.
        pose_hz: rate of the body poses, Hz (at most the log rate).
        image_hz: rate of the hip RGB / ToF frames and detections, Hz.
        images: render and log the hip camera frames (scenes with the exoskeleton).
        detections: the boxes logged with the frames, one of
            :data:`experiments.video.DETECTION_MODES`.
        jpeg_quality: JPEG quality of the RGB frames, 1-100.

    Returns:
        ``{"path", "pose_samples", "image_frames", "scalars", "bytes", "wall_s"}``.
    """
    for name, v in (("pose_hz", pose_hz), ("image_hz", image_hz)):
        if not (isinstance(v, int | float) and 0 < v <= 1000):
            raise VideoError(f"{name} must lie in (0, 1000] Hz, got {v!r}")
    if detections not in DETECTION_MODES:
        raise VideoError(
            f"unknown detections mode {detections!r}; use one of {', '.join(DETECTION_MODES)}"
        )
    if not 1 <= int(jpeg_quality) <= 100:
        raise VideoError(f"jpeg_quality must lie in 1-100, got {jpeg_quality!r}")
    ts = run["timeseries"]
    payload = trial_payload(run, float(pose_hz))
    times = np.asarray(ts["time_s"], dtype=np.float64)
    scalars = {}
    for col, arr in ts.items():
        a = np.asarray(arr)
        if col == "time_s" or a.ndim != 1 or not np.issubdtype(a.dtype, np.number):
            continue
        a = a.astype(np.float64)
        if np.isfinite(a).any():
            scalars[col] = a.copy()
    img_t, img_idx = frame_indices(times, float(image_hz))
    cycles = [
        {"box": c.box, "start_s": c.start_s, "onset_s": c.onset_s, "end_s": c.end_s}
        for c in run["result"].reference.cycles
    ]
    payload.update(
        path=str(path),
        log_times_s=times.copy(),
        scalars=scalars,
        image_times_s=img_t,
        image_qpos=np.asarray(run["result"].qpos)[img_idx].copy(),
        image_class=np.asarray(ts["payload_class_est"])[img_idx].astype(int).copy(),
        images=bool(images),
        detections=detections,
        jpeg_quality=int(jpeg_quality),
        cycles=cycles,
        render_quality="fast",
    )
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return _spawned(record_payload, payload)


# ---------------------------------------------------------------------------------------------
# The recorder side (runs in the spawned process)


def _rgba(model, g: int) -> list[int]:
    m = model.geom_matid[g]
    c = model.mat_rgba[m] if m >= 0 else model.geom_rgba[g]
    return [int(round(255 * float(np.clip(v, 0, 1)))) for v in c]


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1, 4)
    return q[:, [1, 2, 3, 0]]


def _log_geometry(rec, rr, mujoco, model) -> None:
    """Static primitives of each body's visible geoms, in the body frame."""
    T = mujoco.mjtGeom
    for b in range(1, model.nbody):
        boxes, caps, ells = [], [], []
        for g in range(model.ngeom):
            if model.geom_bodyid[g] != b or model.geom_group[g] > 2 or model.geom_rgba[g, 3] == 0:
                continue
            t, size = model.geom_type[g], model.geom_size[g]
            pos, quat = model.geom_pos[g], model.geom_quat[g]
            color = _rgba(model, g)
            if t == T.mjGEOM_BOX:
                boxes.append((size.copy(), pos, quat, color))
            elif t in (T.mjGEOM_CAPSULE, T.mjGEOM_CYLINDER):
                R = np.zeros(9)
                mujoco.mju_quat2Mat(R, quat)
                axis = R.reshape(3, 3)[:, 2]
                caps.append((2 * size[1], size[0], pos - axis * size[1], quat, color))
            elif t == T.mjGEOM_SPHERE:
                ells.append((np.full(3, size[0]), pos, quat, color))
            elif t == T.mjGEOM_ELLIPSOID:
                ells.append((size.copy(), pos, quat, color))
        path = body_entity(model.body(b).name) + "/geoms"
        if boxes:
            rec.log(
                path + "/boxes",
                rr.Boxes3D(
                    half_sizes=[x[0] for x in boxes],
                    centers=[x[1] for x in boxes],
                    quaternions=_xyzw(np.array([x[2] for x in boxes])),
                    colors=[x[3] for x in boxes],
                    fill_mode="solid",
                ),
                static=True,
            )
        if caps:
            rec.log(
                path + "/capsules",
                rr.Capsules3D(
                    lengths=[x[0] for x in caps],
                    radii=[x[1] for x in caps],
                    translations=[x[2] for x in caps],
                    quaternions=_xyzw(np.array([x[3] for x in caps])),
                    colors=[x[4] for x in caps],
                ),
                static=True,
            )
        if ells:
            rec.log(
                path + "/ellipsoids",
                rr.Ellipsoids3D(
                    half_sizes=[x[0] for x in ells],
                    centers=[x[1] for x in ells],
                    quaternions=_xyzw(np.array([x[2] for x in ells])),
                    colors=[x[3] for x in ells],
                    fill_mode="solid",
                ),
                static=True,
            )


def record_payload(payload: dict) -> dict:
    """Write the recording described by ``payload`` (see :func:`write_rrd`)."""
    t_start = time.perf_counter()
    model = _load_model(payload)
    import cv2
    import mujoco
    import rerun as rr

    from exolift.perception.hipview import HipView, set_state

    rec = rr.RecordingStream("exolift")
    rec.save(payload["path"], default_blueprint=blueprint(payload["scalars"]))
    rec.send_property("trial", rr.AnyValues(label=payload["label"]))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    _log_geometry(rec, rr, mujoco, model)

    # body poses, as columns
    data = mujoco.MjData(model)
    pt = payload["times_s"]
    n = len(pt)
    xpos = np.zeros((n, model.nbody, 3))
    xquat = np.zeros((n, model.nbody, 4))
    for k in range(n):
        set_state(model, data, payload["qpos"][k])
        xpos[k], xquat[k] = data.xpos, data.xquat
    pose_time = [rr.TimeColumn(TIMELINE, duration=pt)]
    for b in range(1, model.nbody):
        rec.send_columns(
            body_entity(model.body(b).name),
            indexes=pose_time,
            columns=rr.Transform3D.columns(translation=xpos[:, b], quaternion=_xyzw(xquat[:, b])),
        )
    parents = [b for b in range(1, model.nbody) if model.body_parentid[b] > 0]
    for k in range(n):
        rec.set_time(TIMELINE, duration=float(pt[k]))
        strips = [[xpos[k, model.body_parentid[b]], xpos[k, b]] for b in parents]
        rec.log("world/skeleton", rr.LineStrips3D(strips, radii=0.01, colors=[40, 40, 40]))

    # time series
    # (muscle activations and EMG, ~70 columns, at the pose rate: they dominate the file)
    log_t = payload["log_times_s"]
    step = max(1, int(round(len(log_t) / max(len(pt), 1))))
    for col, arr in payload["scalars"].items():
        t = log_t
        if col.startswith(("act_", "emg_")):
            t, arr = t[::step], arr[::step]
        ok = np.isfinite(arr)
        rec.send_columns(
            entity_for_column(col),
            indexes=[rr.TimeColumn(TIMELINE, duration=t[ok])],
            columns=rr.Scalars.columns(scalars=arr[ok]),
        )

    # events
    for c in payload["cycles"]:
        rec.set_time(TIMELINE, duration=float(c["onset_s"]))
        rec.log("events", rr.TextLog(f"lift onset (box {c['box']})", level="INFO"))
    for d in payload["decisions"]:
        rec.set_time(TIMELINE, duration=d["decided_at_s"])
        rec.log(
            "events",
            rr.TextLog(
                f"perception: {d['box']} -> {CLASS_NAMES[d['predicted_class']]} "
                f"(true {CLASS_NAMES[d['true_class']]})",
                level="INFO",
            ),
        )

    # hip camera frames
    frames = 0
    has_hip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "exo/hip_rgb") >= 0
    if payload["images"] and has_hip:
        from exolift.perception.sensors import TOF_SIZE

        with HipView(model, detections=payload["detections"], seed=payload["seed"]) as hip:
            w, h = hip.rgb_size
            s = hip.sensors
            rec.log(
                "world/hip_rgb",
                rr.Pinhole(
                    focal_length=s.rgb_focal_px,
                    width=w,
                    height=h,
                    camera_xyz=rr.ViewCoordinates.RUB,
                    image_plane_distance=0.3,
                ),
                static=True,
            )
            rec.log(
                "world/hip_tof",
                rr.Pinhole(
                    focal_length=s.tof_focal_px,
                    width=TOF_SIZE[0],
                    height=TOF_SIZE[1],
                    camera_xyz=rr.ViewCoordinates.RUB,
                    image_plane_distance=0.3,
                ),
                static=True,
            )
            for k, t in enumerate(payload["image_times_s"]):
                set_state(model, data, payload["image_qpos"][k])
                rec.set_time(TIMELINE, duration=float(t))
                for ent, cam in (("world/hip_rgb", s.rgb_cam), ("world/hip_tof", s.tof_cam)):
                    rec.log(
                        ent,
                        rr.Transform3D(
                            translation=data.cam_xpos[cam], mat3x3=data.cam_xmat[cam].reshape(3, 3)
                        ),
                    )
                rgb = hip.rgb(data)
                depth = hip.depth(data)
                rec.log(
                    "world/hip_rgb/image",
                    rr.Image(rgb).compress(jpeg_quality=payload["jpeg_quality"]),
                )
                ok, png = cv2.imencode(".png", np.rint(depth * 1000.0).astype(np.uint16))
                rec.log(
                    "world/hip_tof/depth",
                    rr.EncodedDepthImage(blob=png.tobytes(), media_type="image/png", meter=1000.0),
                )
                if payload["detections"] != "none":
                    det = hip.detect(data, rgb, depth)
                    cls = int(payload["image_class"][k])
                    dec = decision_at(payload["decisions"], float(t), cls)
                    rec.log("world/hip_rgb/detections", _boxes2d(rr, det, dec))
                frames += 1
    rec.flush()
    rec.disconnect()
    return {
        "path": payload["path"],
        "pose_samples": n,
        "image_frames": frames,
        "scalars": len(payload["scalars"]),
        "bytes": Path(payload["path"]).stat().st_size,
        "wall_s": time.perf_counter() - t_start,
    }


def _boxes2d(rr, det, dec):
    labels, colors = [], []
    for i, _b in enumerate(det.boxes):
        name = det.names[i] if i < len(det.names) else None
        if dec is not None and name == dec["box"]:
            labels.append(
                f"{name}: {CLASS_NAMES[dec['predicted_class']]}"
                f" (true {CLASS_NAMES[dec['true_class']]})"
            )
            colors.append(CLASS_COLORS[dec["predicted_class"]])
        elif i == det.selected:
            trig = " trigger" if det.trigger else ""
            labels.append(f"selected {det.distance_m[i]:.2f} m{trig}")
            colors.append((255, 230, 0))
        else:
            labels.append(f"{name or 'box'} {det.scores[i]:.2f}")
            colors.append((0, 200, 255))
    return rr.Boxes2D(
        array=det.boxes.reshape(-1, 4),
        array_format=rr.Box2DFormat.XYXY,
        labels=labels,
        colors=colors,
    )
