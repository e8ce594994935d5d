"""Simulator benchmark: control steps/s with both cameras rendering, and the expert's success rate.

Runs the scripted expert on seeds 0..episodes-1 with the default SimConfig (both cameras at 64x64,
no shadows, no anti-aliasing) and reports success rate, control steps per second (expert IK + physics + two renders)
and the real-time factor at 15 Hz. Then, side by side on the same few seeds, the same episodes with
other image sizes and with shadows on, to show why the defaults are what they are.

    .venv/bin/python benchmarks/bench_sim.py --episodes 50
    .venv/bin/python benchmarks/bench_sim.py --episodes 5 --compare-episodes 2   # quick

Writes benchmarks/results/sim.json (atomically).
"""

from __future__ import annotations

import os
import time

from _common import environment, parser, write_result


def run(config, seeds) -> dict:
    from qgf_core.sim.env import BottleToBoxEnv
    from qgf_core.sim.expert import ScriptedExpert

    env = BottleToBoxEnv(config)
    expert = ScriptedExpert(env)
    outcomes, steps = [], 0
    t_expert = t_env = 0.0
    start, cpu_start = time.perf_counter(), time.process_time()
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            expert.reset()
            while True:
                t0 = time.perf_counter()
                action = expert.act(obs)
                t1 = time.perf_counter()
                obs, _, terminated, truncated, info = env.step(action)
                t_env += time.perf_counter() - t1
                t_expert += t1 - t0
                steps += 1
                if terminated or truncated:
                    break
            outcomes.append({"seed": seed, "outcome": info["outcome"], "failure_reason": info["failure_reason"], "steps": info["steps"]})
        wall = time.perf_counter() - start
        cpu = time.process_time() - cpu_start  # all threads of this process (llvmpipe's included)
        # Rendering share of env.step: time the two renders alone on the final state.
        n = 50
        t0 = time.perf_counter()
        for _ in range(n):
            env.render_cameras()
        render_ms = (time.perf_counter() - t0) / n * 1000
    finally:
        env.close()
    successes = sum(o["outcome"] == "success" for o in outcomes)
    return {
        "image_size": config.image_size,
        "shadows": config.shadows,
        "msaa_samples": config.msaa_samples,
        "cameras": list(config.cameras),
        "episodes": len(outcomes),
        "successes": successes,
        "success_rate": successes / len(outcomes),
        "steps": steps,
        "mean_steps_per_episode": steps / len(outcomes),
        "wall_s": wall,
        "control_steps_per_s": steps / wall,
        "cpu_s": cpu,
        "control_steps_per_cpu_s": steps / cpu,
        "real_time_factor": steps / wall / config.fps,
        "expert_ms_per_step": t_expert / steps * 1000,
        "env_step_ms": t_env / steps * 1000,
        "render_both_cameras_ms": render_ms,
        "failures": [o for o in outcomes if o["outcome"] != "success"],
    }


def main() -> None:
    ap = parser(__doc__, "sim")
    ap.add_argument("--episodes", type=int, default=50, help="expert episodes at the default settings")
    ap.add_argument("--compare-episodes", type=int, default=3, help="episodes per side-by-side setting (0: skip)")
    args = ap.parse_args()

    from qgf_core.sim.configuration_sim import SimConfig
    from qgf_core.sim.rendering import select_backend

    backend = select_backend()
    main_run = run(SimConfig(), range(args.episodes))
    print(
        f"default settings ({backend}, 2 cameras at 64x64, no shadows or anti-aliasing): success {main_run['successes']}/{main_run['episodes']}"
        f" ({main_run['success_rate']:.0%}), {main_run['mean_steps_per_episode']:.0f} steps/episode, "
        f"{main_run['control_steps_per_s']:.1f} control steps/s = {main_run['real_time_factor']:.1f}x real time "
        f"at load average {os.getloadavg()[0]:.1f} ({main_run['control_steps_per_cpu_s']:.1f} steps per CPU second) "
        f"(expert {main_run['expert_ms_per_step']:.1f} ms + env step {main_run['env_step_ms']:.1f} ms per step; "
        f"two renders {main_run['render_both_cameras_ms']:.1f} ms)"
    )
    for failure in main_run["failures"]:
        print(f"  seed {failure['seed']}: {failure['outcome']} ({failure['failure_reason']}) after {failure['steps']} steps")

    comparison = []
    if args.compare_episodes:
        seeds = range(1000, 1000 + args.compare_episodes)
        settings = [
            {},
            {"msaa_samples": 4},
            {"shadows": True},
            {"image_size": 128},
            {"image_size": 256},
        ]
        print(f"\nside by side on seeds {seeds.start}..{seeds.stop - 1}:")
        print(f"{'setting':>30} {'steps/s':>8} {'steps/cpu-s':>11} {'x real time':>11} {'renders ms':>10} {'cpu vs default':>14}")
        for overrides in settings:
            r = run(SimConfig(**overrides), seeds)
            r["overrides"] = overrides
            comparison.append(r)
            ratio = r["control_steps_per_cpu_s"] / comparison[0]["control_steps_per_cpu_s"]
            name = ", ".join(f"{k}={v}" for k, v in overrides.items()) or "default (64 px, no AA/shadows)"
            print(
                f"{name:>30} {r['control_steps_per_s']:>8.1f} {r['control_steps_per_cpu_s']:>11.1f} {r['real_time_factor']:>11.1f}"
                f" {r['render_both_cameras_ms']:>10.1f} {ratio:>14.2f}"
            )

    result = {
        "benchmark": "sim",
        "environment": environment(),
        "backend": backend,
        "command": f"benchmarks/bench_sim.py --episodes {args.episodes} --compare-episodes {args.compare_episodes}",
        "default": main_run,
        "comparison": comparison,
    }
    write_result(args.out, result)


if __name__ == "__main__":
    main()
