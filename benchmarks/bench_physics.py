"""mj_step per second of the full exolift scene beside dm_control's CMU humanoid (same run)."""

from __future__ import annotations

import time

import mujoco
import numpy as np


def steps_per_second(model: mujoco.MjModel, *, seconds: float = 2.0, seed: int = 0) -> float:
    """Raw ``mj_step`` rate under small random controls, single thread."""
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    for _ in range(200):  # warm-up
        mujoco.mj_step(model, data)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        data.ctrl[:] = lo + (hi - lo) * (0.5 + 0.02 * rng.standard_normal(model.nu))
        for _ in range(100):
            mujoco.mj_step(model, data)
        n += 100
    return n / (time.perf_counter() - t0)


def cmu_humanoid() -> mujoco.MjModel:
    from dm_control.suite import humanoid_CMU

    xml, assets = humanoid_CMU.get_model_and_assets()
    return mujoco.MjModel.from_xml_string(xml, assets)


def run(*, seconds: float = 2.0) -> dict:
    from exolift.sim.anthropometry import Subject
    from exolift.sim.scene import SceneConfig, build_model

    models = {
        "scene_full": build_model(Subject(1.76, 72.0), SceneConfig())[0],
        "scene_no_exo": build_model(Subject(1.76, 72.0), SceneConfig(exo=False))[0],
        "dm_control_cmu_humanoid": cmu_humanoid(),
    }
    out = {
        name: {
            "nv": model.nv,
            "timestep_s": model.opt.timestep,
            "mj_step_per_s": steps_per_second(model, seconds=seconds),
        }
        for name, model in models.items()
    }
    full = out["scene_full"]
    full["realtime_factor"] = full["mj_step_per_s"] * full["timestep_s"]
    full["ratio_to_cmu"] = full["mj_step_per_s"] / out["dm_control_cmu_humanoid"]["mj_step_per_s"]
    return out
