"""``exolift bench``: run every benchmark and print its figures (optionally write JSON)."""

from __future__ import annotations

import json
import platform
from pathlib import Path

from exolift.benchmarks import bench_physics, bench_static_opt

#: The further benchmarks, each ``run() -> dict``; printed as they come.
EXTRA = (
    ("trial", "exolift.benchmarks.bench_trial", "closed-loop 30 s baseline trial vs raw mj_step"),
    ("controllers", "exolift.benchmarks.bench_controllers", "controller cascade step cost"),
    ("perception", "exolift.benchmarks.bench_perception", "hip camera rendering and inference"),
    ("video", "exolift.benchmarks.bench_video", "trial video frames per second"),
    ("gym", "exolift.benchmarks.bench_gym", "Gymnasium Lift-v0 steps per second"),
)


def main(*, out: Path | None = None, campaigns: bool = False, campaign_subjects: int = 12) -> int:
    results = {
        "machine": platform.processor() or platform.machine(),
        "physics": bench_physics.run(),
    }
    p = results["physics"]
    print("physics (single thread, raw mj_step under small random controls):")
    for name, r in p.items():
        print(
            f"  {name:26s} nv={r['nv']:3d} dt={r['timestep_s'] * 1e3:.1f} ms  "
            f"{r['mj_step_per_s']:9.0f} steps/s"
        )
    f = p["scene_full"]
    print(
        f"  full scene: {f['realtime_factor']:.1f}x real time, "
        f"{f['ratio_to_cmu']:.2f}x the CMU humanoid's step rate"
    )
    so = bench_static_opt.run()
    results["static_optimisation"] = so
    print(
        f"static optimisation ({so['joints']} joints, {so['muscles']} muscles): "
        f"{so['frames_per_s']:.0f} frames/s, {so['converged_fraction']:.1%} converged"
    )
    import importlib

    for key, module, what in EXTRA:
        r = importlib.import_module(module).run()
        results[key] = r
        print(f"{what}:")
        for k, v in r.items():
            if isinstance(v, int | float):
                print(f"  {k:34s} {v:12.4g}")
    if campaigns:
        from exolift.benchmarks import bench_campaign

        r = bench_campaign.run(subjects=campaign_subjects)
        results["campaigns"] = r
        print(f"whole campaigns ({r['subjects']} subjects, local backend):")
        for protocol in ("baseline", "validation"):
            c = r[protocol]
            many = c[f"w{r['workers']}"]
            print(
                f"  {protocol:10s} 1 worker {c['w1']['wall_s']:7.0f} s, {r['workers']} workers "
                f"{many['wall_s']:7.0f} s ({c['speedup']:.2f}x), {many['trials']} trials"
            )
    if out is not None:
        from exolift.io import write_text_atomic
        from exolift.provenance import provenance

        write_text_atomic(out, json.dumps({**results, "versions": provenance()}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
