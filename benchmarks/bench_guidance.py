"""Chunk latency of the QGF guided sampler vs plain SmolVLA, side by side in one run.

Two policies: the tiny offline SmolVLA (64 px, ~0.4 M parameters) and the full smolvla_base
architecture built offline with random weights (SmolVLM2-500M sizes, 512 px, ~450 M parameters; skip
it with --skip-full). The critic is the project's `ChunkCritic` at the paper's size (Transformer, 3
layers, width 256, 4 heads over 1 state + 128 visual + 50 action tokens), random weights, eval mode.

Conditions, timed in interleaved rounds (so drifting machine load hits all of them alike):
  unguided        plain SmolVLA (no critic)
  guided          the paper's configuration (beta 2, clip 1, every step), diagnose_unguided off
  guided+diag     the same plus the unguided reference row for q_unguided (GuidanceConfig's default)
  guided-last3    the paper's configuration but only the last 3 of 10 flow steps guided
  best-of-N       V-GPS: N plain candidates in one batched pass, the critic picks one (N = 4 for both
                  policies; also 16 and 64 for the tiny one, the configurations measured in docs/results.md);
                  the VLM prefix runs once per observation and its key/value cache is shared by the rows
  best-of-N/rows  the same with the previous path, where every candidate row ran the VLM prefix itself
                  (restored here only for this comparison)

Prints a table and the guided/unguided ratios (medians of per-chunk process CPU time with one torch
thread, so other load on a shared machine does not skew them; wall times are in the JSON); writes
benchmarks/results/guidance.json.

    .venv/bin/python benchmarks/bench_guidance.py                # tiny + full (~ a few minutes on 2 CPU cores)
    .venv/bin/python benchmarks/bench_guidance.py --skip-full    # tiny only (~ 1 minute)
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import REPO, environment, parser, set_threads, write_result


def import_seconds(module: str) -> float:
    """Wall time of importing `module` in a fresh interpreter."""
    code = f"import time; t = time.perf_counter(); import {module}; print(time.perf_counter() - t)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    return float(out.stdout.strip().splitlines()[-1])


def observations(policy, rng, batch_size: int):
    import numpy as np

    size = policy.policy.config.resize_imgs_with_padding[0]
    return [
        {**{k: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for k in policy.camera_keys},
         "observation.state": rng.normal(size=policy.state_dim).astype(np.float32)}
        for _ in range(batch_size)
    ]


class prefix_per_row:
    """While active (and `on`), every best-of-N row runs the VLM prefix itself, as before the prefix
    key/value cache was shared: the baseline the shared path is measured against."""

    def __init__(self, on: bool):
        self.on = on

    def __enter__(self):
        if not self.on:
            return
        from lerobot.policies.smolvla.modeling_smolvla import VLAFlowMatching

        from qgf_core.guidance.modeling_guidance import _RUN_ATTR, GuidedVLAFlowMatching

        def embed_prefix(model, *args, **kwargs):
            out = VLAFlowMatching.embed_prefix(model, *args, **kwargs)
            run = model.__dict__.get(_RUN_ATTR)
            return out if run is None or run.rows is None else tuple(x.index_select(0, run.rows) for x in out)

        GuidedVLAFlowMatching.embed_prefix = embed_prefix  # prefix batch = rows, so no cache fan-out happens

    def __exit__(self, *exc):
        if self.on:
            from qgf_core.guidance.modeling_guidance import GuidedVLAFlowMatching

            del GuidedVLAFlowMatching.embed_prefix


def bench_policy(label: str, policy, reps: int, warmup: int, seed: int = 0, best_of: tuple[int, ...] = (4,)) -> dict:
    import numpy as np
    import torch

    from qgf_core.critic.configuration_critic import CriticConfig
    from qgf_core.critic.modeling_critic import build_critic
    from qgf_core.guidance.configuration_guidance import GuidanceConfig

    torch.manual_seed(seed)
    critic = build_critic(CriticConfig(), policy.state_dim, policy.token_shape, policy.action_dim, policy.chunk_size).eval()
    batch = policy.batch_from_observations(observations(policy, np.random.default_rng(seed), 1))
    gen = torch.Generator().manual_seed(seed)
    conditions = {
        "unguided": (None, None, 1),
        "guided": (GuidanceConfig(beta=2.0, diagnose_unguided=False), critic, 1),
        "guided+diag": (GuidanceConfig(beta=2.0), critic, 1),
        "guided-last3": (GuidanceConfig(beta=2.0, last_k_steps=3, diagnose_unguided=False), critic, 1),
        **{f"best-of-{n}": (GuidanceConfig(beta=float("inf"), best_of_n=n, best_of_n_guided=False), critic, n)
           for n in best_of},
    }
    conditions.update({f"{name}/rows": (*conditions[name], "rows") for name in list(conditions) if name.startswith("best-of-")})
    times: dict[str, list[float]] = {name: [] for name in conditions}
    cpu: dict[str, list[float]] = {name: [] for name in conditions}
    for round_ in range(warmup + reps):
        for name, (cfg, crit, n, *path) in conditions.items():
            noise = policy.make_noise(n, gen)
            with prefix_per_row(bool(path)):
                t, c = time.perf_counter(), time.process_time()
                policy.predict_chunk(batch, noise=noise, guidance=cfg, critic=crit)
                dt, dc = time.perf_counter() - t, time.process_time() - c
            if round_ >= warmup:
                times[name].append(dt)
                cpu[name].append(dc)
        print(f"  {label}: round {round_ + 1}/{warmup + reps} "
              + " ".join(f"{k}={v[-1] * 1e3:.0f}ms(cpu {cpu[k][-1] * 1e3:.0f})" for k, v in times.items() if v), flush=True)
    # With one torch thread, process CPU time is the compute a chunk needs, insensitive to other
    # processes on a shared machine; ratios are taken from it. Wall time is reported beside it.
    med = {k: statistics.median(v) for k, v in cpu.items()}
    return {
        "policy": label,
        "parameters": sum(p.numel() for p in policy.policy.parameters()),
        "critic_parameters": sum(p.numel() for p in critic.parameters()),
        "token_shape": list(policy.token_shape),
        "num_steps": policy.num_steps,
        "reps": reps,
        "median_cpu_s": med,
        "median_wall_s": {k: statistics.median(v) for k, v in times.items()},
        "all_cpu_s": cpu,
        "all_wall_s": times,
        "ratio_guided_vs_unguided": med["guided"] / med["unguided"],
        "ratio_guided_diag_vs_unguided": med["guided+diag"] / med["unguided"],
        "ratio_guided_last3_vs_unguided": med["guided-last3"] / med["unguided"],
        **{f"ratio_best_of_{n}_vs_unguided": med[f"best-of-{n}"] / med["unguided"] for n in best_of},
        **{f"ratio_best_of_{n}_rows_vs_shared_prefix": med[f"best-of-{n}/rows"] / med[f"best-of-{n}"] for n in best_of},
    }


def main() -> None:
    ap = parser(__doc__, "guidance", threads=1)
    ap.add_argument("--skip-full", action="store_true", help="skip the full smolvla_base architecture (~450 M parameters)")
    ap.add_argument("--reps-tiny", type=int, default=10, help="timed rounds for the tiny policy")
    ap.add_argument("--reps-full", type=int, default=2, help="timed rounds for the full architecture (~5-10 s per chunk on CPU)")
    ap.add_argument("--skip-tiny", action="store_true", help="skip the tiny policy")
    args = ap.parse_args()

    set_threads(args.threads)
    result = {
        "benchmark": "guidance",
        "environment": environment("cpu"),
        "import_s": {
            "qgf_core.policy (lazy API)": import_seconds("qgf_core.policy"),
            "qgf_core.policy.frozen (torch + lerobot smolvla)": import_seconds("qgf_core.policy.frozen"),
        },
        "policies": [],
    }
    print(f"import times: {result['import_s']}")

    from qgf_core.policy.frozen import FrozenPolicy

    from qgf_core.policy.loading import load_policy

    from qgf_core.policy.tiny import build_tiny_policy, make_smolvla
    from qgf_core.policy.tiny import SMOLVLA_BASE_SIZES

    if not args.skip_tiny:
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            path = build_tiny_policy(Path(tmp) / "tiny", seed=0)
            t_build = time.perf_counter() - t
            t = time.perf_counter()
            tiny = load_policy(path, device="cpu")
            t_load = time.perf_counter() - t
        result["tiny_build_s"], result["tiny_load_s"] = t_build, t_load
        result["policies"].append(bench_policy("tiny", tiny, args.reps_tiny, warmup=2, best_of=(4, 16, 64)))

    if not args.skip_full:
        t = time.perf_counter()
        full = FrozenPolicy(*make_smolvla(SMOLVLA_BASE_SIZES, expert_width_multiplier=0.75, seed=0), device="cpu")
        result["full_build_s"] = time.perf_counter() - t
        result["policies"].append(bench_policy("smolvla_base-architecture (random weights)", full, args.reps_full, warmup=1))
    result["environment"]["load_average_end"] = [round(x, 2) for x in os.getloadavg()]

    print()
    print("median process CPU time per chunk (1 torch thread):")
    for r in result["policies"]:
        m = r["median_cpu_s"]
        print(f"{r['policy']} ({r['parameters'] / 1e6:.1f}M parameters):")
        for name, seconds in m.items():
            ratio = "" if name == "unguided" else f"  {seconds / m['unguided']:.3f}x unguided"
            print(f"  {name:<17} {seconds * 1e3:>8.1f} ms{ratio}")
    write_result(args.out, result)


if __name__ == "__main__":
    main()
