"""Serving throughput and chunk latency over loopback gRPC: frozen vs QGF-guided, side by side.

Two `qgf serve` servers run in this process on free loopback ports, sharing one tiny offline SmolVLA
(64 px, ~0.4 M parameters): one with --no-critic, one guided (beta 2, clip 1, every step, the
unguided reference row for Q-before-guidance on, as `qgf serve` defaults). The critic is the
project's `ChunkCritic` at the paper's size (width 256, 3 layers, 4 heads), random weights: its cost
does not depend on what it learned. A `RemoteChunkSource` (lerobot's gRPC stubs, pickled
TimedObservation / TimedAction) sends one observation and waits for its 50-action chunk; requests
alternate between the two servers so drifting machine load hits both alike. An in-process
unguided column shows what the protocol itself costs.

Figures: requests/s (1 / mean round trip, one client, back-to-back), p50 / p95 round-trip latency,
and the servers' own per-chunk split (policy vs guidance ms) from their JSONL logs.

    .venv/bin/python benchmarks/bench_serve.py                 # 20 timed requests per condition
    .venv/bin/python benchmarks/bench_serve.py --requests 50 --device cuda
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

from _common import environment, parser, set_threads, write_result
TASK = "put the water bottle into the box"


def percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    pos = (len(s) - 1) * q
    lo, hi = int(pos), min(int(pos) + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def summarize(seconds: list[float]) -> dict:
    return {
        "requests": len(seconds),
        "requests_per_s": len(seconds) / sum(seconds),
        "p50_ms": 1000 * percentile(seconds, 0.5),
        "p95_ms": 1000 * percentile(seconds, 0.95),
        "mean_ms": 1000 * statistics.fmean(seconds),
    }


def server_split(log_path: Path, skip: int) -> dict:
    rows = [json.loads(line) for line in log_path.read_text().splitlines()]
    chunks = [r for r in rows if r["event"] == "chunk"][skip:]
    return {k: statistics.fmean(r[k] for r in chunks) for k in ("policy_ms", "guidance_ms", "sample_ms", "total_ms")}


def main() -> None:
    ap = parser(__doc__, "serve", threads=1, device="cpu")
    ap.add_argument("--requests", type=int, default=20, help="timed requests per condition")
    ap.add_argument("--warmup", type=int, default=3, help="untimed requests per condition first")
    ap.add_argument("--critic-dim", type=int, default=256, help="critic width (paper: 256)")
    ap.add_argument("--critic-layers", type=int, default=3, help="critic encoder layers (paper: 3)")
    args = ap.parse_args()

    import numpy as np
    import torch

    set_threads(args.threads)
    from qgf_core.critic.artifact import save_critic
    from qgf_core.critic.configuration_critic import CriticConfig
    from qgf_core.critic.modeling_critic import build_critic
    from qgf_core.guidance.configuration_guidance import GuidanceConfig
    from qgf_core.policy.loading import load_policy
    from qgf_core.policy.tiny import build_tiny_policy
    from qgf_core.rollouts.sources import LocalPolicySource
    from qgf_core.serve import ServeConfig
    from qgf_core.serve.client import RemoteChunkSource
    from qgf_core.serve.server import start_server

    tmp = Path(tempfile.mkdtemp(prefix="bench_serve_"))
    policy = load_policy(build_tiny_policy(tmp / "tiny_smolvla", seed=0), device=args.device)
    torch.manual_seed(0)
    critic = build_critic(CriticConfig(dim_model=args.critic_dim, n_layers=args.critic_layers, dim_feedforward=4 * args.critic_dim, dropout=0.0), policy.state_dim, policy.token_shape, policy.action_dim, policy.chunk_size)
    critic_dir = save_critic(tmp / "critics" / "paper_size", critic, state_dim=policy.state_dim, action_dim=policy.action_dim,
                             chunk_size=policy.chunk_size, token_shape=policy.token_shape, token_form=policy.token_form,
                             policy=policy.identity, chunk_file="none", chunk_file_sha="0" * 64, selected_epoch=0,
                             val_td_loss=float("nan"), train={})
    guidance = GuidanceConfig(beta=2.0)
    servers = {
        "served, no critic": start_server(ServeConfig(port=0, critic=None, log_path=tmp / "frozen.jsonl", log_every=0, noise_seed=0), say=lambda _: None, frozen=policy),
        "served, guided (beta 2)": start_server(ServeConfig(port=0, critic=str(critic_dir), guidance=guidance, log_path=tmp / "guided.jsonl", log_every=0, noise_seed=0), say=lambda _: None, frozen=policy),
    }
    rng = np.random.default_rng(0)
    size = policy.policy.config.resize_imgs_with_padding[0]

    def observation() -> dict:
        obs = {k: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for k in policy.camera_keys}
        obs["observation.state"] = rng.normal(size=policy.state_dim).astype(np.float32)
        return obs

    clients = {name: RemoteChunkSource(s.address) for name, s in servers.items()}
    local = LocalPolicySource(policy, seed=0)
    sources = {**clients, "in-process, no critic": local}
    times: dict[str, list[float]] = {name: [] for name in sources}
    try:
        for i in range(args.warmup + args.requests):
            obs = observation()  # the same observation for every condition in a round
            for name, source in sources.items():
                t0 = time.perf_counter()
                out = source.next_chunk(obs, TASK)
                dt = time.perf_counter() - t0
                assert out.actions.shape == (policy.chunk_size, policy.action_dim)
                if i >= args.warmup:
                    times[name].append(dt)
    finally:
        for c in clients.values():
            c.close()
        for s in servers.values():
            s.stop()

    results = {name: summarize(t) for name, t in times.items()}
    for name, s in servers.items():
        results[name]["server"] = server_split(s.log_path, skip=args.warmup)
    frozen, guided = results["served, no critic"], results["served, guided (beta 2)"]
    ratios = {
        "guided_over_frozen_p50": guided["p50_ms"] / frozen["p50_ms"],
        "frozen_requests_per_s_over_guided": frozen["requests_per_s"] / guided["requests_per_s"],
        "served_over_in_process_p50": frozen["p50_ms"] / results["in-process, no critic"]["p50_ms"],
    }

    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"qgf serve over loopback, tiny SmolVLA, critic {args.critic_dim}x{args.critic_layers}, "
                        f"{args.requests} requests each ({args.device}, {args.threads} thread(s))")
    for col in ("condition", "req/s", "p50 ms", "p95 ms", "server policy ms", "server guidance ms"):
        table.add_column(col, justify="left" if col == "condition" else "right")
    for name, r in results.items():
        srv = r.get("server", {})
        table.add_row(name, f"{r['requests_per_s']:.2f}", f"{r['p50_ms']:.1f}", f"{r['p95_ms']:.1f}",
                      f"{srv['policy_ms']:.1f}" if srv else "", f"{srv['guidance_ms']:.1f}" if srv else "")
    console = Console()
    console.print(table)
    console.print(f"guided / frozen p50 latency: {ratios['guided_over_frozen_p50']:.2f}x; "
                  f"served / in-process p50 (protocol cost): {ratios['served_over_in_process_p50']:.2f}x")

    payload = {
        "benchmark": "serve",
        "policy": "tiny offline SmolVLA (qgf_core.policy.tiny.build_tiny_policy defaults)",
        "critic": f"ChunkCritic width {args.critic_dim}, {args.critic_layers} layers (paper: 256, 3), random weights",
        "guidance": guidance.to_dict(),
        "device": args.device,
        "torch_threads": args.threads,
        "requests": args.requests,
        "warmup": args.warmup,
        "environment": environment(args.device),
        "results": results,
        "ratios": ratios,
    }
    write_result(args.out, payload)


if __name__ == "__main__":
    main()
