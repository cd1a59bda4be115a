"""``exolift/Lift-v0`` env steps per second (one env, one thread), and the env's overhead over
the bare closed-loop trial it wraps."""

from __future__ import annotations

import time

import numpy as np

from exolift.experiments.envs.lift import LiftEnv


def _steps_per_s(env: LiftEnv, steps: int, seed: int, policy: str) -> float:
    env.reset(seed=seed)
    zero = np.zeros(1, np.float32)
    t0 = time.perf_counter()
    for _ in range(steps):
        a = env.baseline_action() if policy == "baseline" else zero
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def run(*, steps: int = 300, seed: int = 0) -> dict:
    """Env steps/s in both action modes (the paper's controller as the policy), the reset
    time, and the bare trial's physics steps/s on the same scene for comparison."""
    out: dict = {"steps": steps, "physics_steps_per_env_step": None}
    for action in ("gain", "torque"):
        env = LiftEnv(action, payloads_kg=(10.0,))
        t0 = time.perf_counter()
        env.reset(seed=seed)  # builds the scene (and the calibration, once per process)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        env.reset(seed=seed)
        again = time.perf_counter() - t0
        out[action] = {
            "env_steps_per_s": _steps_per_s(env, steps, seed, "baseline"),
            "first_reset_s": first,
            "reset_s": again,
        }
        out["physics_steps_per_env_step"] = env._n_sub
        if action == "gain":
            # the bare trial on the same scene: physics steps/s, no env bookkeeping
            env.reset(seed=seed)
            tr = env.trial
            n = steps * env._n_sub
            t0 = time.perf_counter()
            for _ in range(n):
                tr.step()
            out["trial_physics_steps_per_s"] = n / (time.perf_counter() - t0)
        env.close()
    env = LiftEnv("gain", payloads_kg=(10.0,), effort="activations")
    out["activations_effort_env_steps_per_s"] = _steps_per_s(env, steps // 3, seed, "baseline")
    env.close()
    bare = out["trial_physics_steps_per_s"] / out["physics_steps_per_env_step"]
    out["env_overhead_fraction"] = 1.0 - out["gain"]["env_steps_per_s"] / bare
    # simulated seconds per wall second (1 ms physics step)
    out["realtime_factor"] = (
        out["gain"]["env_steps_per_s"] * out["physics_steps_per_env_step"] / 1e3
    )
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
