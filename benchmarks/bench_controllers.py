"""Controller cascade cost per tick, the closed-loop step's cost relative to raw mj_step, and the
SEA loop's bandwidth and tracking RMSE with and without the DOB (MuJoCo test bench)."""

from __future__ import annotations

import time

import mujoco
import numpy as np


def _per_call_us(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def run(*, steps: int = 5000) -> dict:
    from exolift.controllers.cascade import ExoController
    from exolift.controllers.imu import ImuConfig
    from exolift.controllers.sea import SeaController
    from exolift.controllers.testbench import (
        SeaRig,
        bandwidth_hz,
        half_sine,
        lifting_hip_angle,
        sea_bench,
    )
    from exolift.sim.anthropometry import Subject
    from exolift.sim.scene import SceneConfig, build_model

    model, _ = build_model(Subject(1.76, 72.0), SceneConfig(boxes=()))
    data = mujoco.MjData(model)
    out: dict = {}

    # raw mj_step vs mj_step + the cascade writing data.ctrl (same state trajectory start)
    mujoco.mj_resetData(model, data)
    raw_us = _per_call_us(lambda: mujoco.mj_step(model, data), steps)
    mujoco.mj_resetData(model, data)
    c = ExoController(physics_dt=model.opt.timestep, imu_config=ImuConfig(), seed=0)

    def closed():
        c.step_mujoco(model, data)
        mujoco.mj_step(model, data)

    closed_us = _per_call_us(closed, steps)
    # the cascade alone, from mjData (state frozen) and from a sensor dict
    c.reset()
    ctrl_us = _per_call_us(lambda: c.step_mujoco(model, data), steps)
    c.reset()
    s = {
        "imu_gyro": [0.0, 0.3, 0.0],
        "imu_accel": [-4.0, 0.0, 9.0],
        "sea_deflection": 0.02,
        "motor_velocity": 0.5,
    }
    t = [0.0]

    def dict_step():
        t[0] += 0.001
        c.step(t[0], s)

    dict_us = _per_call_us(dict_step, steps)
    c.keep_log = False
    c.reset()
    nolog_us = _per_call_us(lambda: c.step_mujoco(model, data), steps)
    out["cascade_tick_us"] = ctrl_us
    out["cascade_tick_us_no_log"] = nolog_us
    out["cascade_tick_us_dict"] = dict_us
    out["scene_mj_step_us"] = raw_us
    out["scene_closed_loop_step_us"] = closed_us
    out["closed_loop_to_raw_step_ratio"] = closed_us / raw_us
    out["closed_loop_realtime_factor_physics_only"] = model.opt.timestep * 1e6 / closed_us

    # SEA bench: bandwidth and tracking with / without DOB
    rig = SeaRig(sea_bench())
    rig_f = SeaRig(sea_bench(motor_friction_nm=1.5, motor_damping_nms=0.5))
    bench_raw = _per_call_us(lambda: mujoco.mj_step(rig.model, rig.data), steps)
    sea = {}
    for dob in (True, False):
        ctl = SeaController(dt_s=rig.model.opt.timestep, dob=dob)
        bw, _ = bandwidth_hz(rig, ctl, f_lo=5.0, f_hi=150.0, n=12)
        rig_f.reset(lifting_hip_angle(0.0))
        ctl.reset()
        t0 = time.perf_counter()
        o = rig_f.run(ctl, half_sine, duration_s=2.0, hip=lifting_hip_angle)
        loop_us = (time.perf_counter() - t0) / len(o) * 1e6
        rmse = float(np.sqrt(np.mean((o[:, 1] - o[:, 2]) ** 2)))
        rig.reset()
        ctl.reset()
        o = rig.run(
            ctl, lambda t: 10.0, duration_s=0.6, disturbance=lambda t: 3.0 if t >= 0.2 else 0.0
        )
        m = o[:, 0] >= 0.2
        dist = float(np.sqrt(np.mean((o[m, 1] - o[m, 2]) ** 2)))
        sea["dob" if dob else "pid_only"] = {
            "bandwidth_hz": bw,
            "lift_tracking_rmse_nm": rmse,
            "step_disturbance_rmse_nm": dist,
            "bench_loop_step_us": loop_us,
        }
    sea["bench_mj_step_us"] = bench_raw
    sea["bench_loop_to_raw_step_ratio"] = sea["dob"]["bench_loop_step_us"] / bench_raw
    out["sea"] = sea
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
