"""`qgf record` benchmark: wall time per simulated episode, baseline and guided, side by side.

Episodes alternate baseline / guided on the same seeds (so load on a shared machine hits both alike),
each into its own LeRobotDataset exactly as `qgf record` writes it (images, chunks, labels, session).
Per condition it prints wall and CPU seconds per episode, frames per second, the chunk latency (the
policy, or the policy + critic guidance) and the save time per episode (parquet write + finalize).

    .venv/bin/python benchmarks/bench_record.py --episodes 4 --timeout-s 10
    .venv/bin/python benchmarks/bench_record.py --policy PATH --critic data/critics/c1

Without --policy it uses the shipped base policy when installed, else builds the tiny test policy.
Without --critic it builds an untrained critic of the paper's size (timing only: its Q means nothing).
Writes benchmarks/results/record.json (atomically).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import environment, parser, set_threads, write_result


class TimedSource:
    """The real chunk source, with the time of each chunk kept."""

    def __init__(self, source):
        self.source = source
        self.latencies: list[float] = []

    def start_episode(self, seed):
        self.source.start_episode(seed)

    def next_chunk(self, observation, task):
        t0 = time.perf_counter()
        out = self.source.next_chunk(observation, task)
        self.latencies.append(time.perf_counter() - t0)
        return out


def load_policy_for_bench(spec: str | None, work: Path):
    from qgf_core.policy.loading import load_policy, shipped_policy_dir
    from qgf_core.policy.tiny import build_tiny_policy

    if spec is None and (shipped_policy_dir() / "config.json").is_file():
        return load_policy(None, device="cpu"), "shipped base policy"
    if spec is None:
        return load_policy(build_tiny_policy(work / "tiny_policy", seed=0), device="cpu"), "tiny test policy (random weights)"
    return load_policy(spec, device="cpu"), spec


def critic_for_bench(spec: str | None, policy, work: Path) -> tuple[Path, str]:
    if spec is not None:
        return Path(spec), spec
    import torch

    from qgf_core.critic.artifact import save_critic

    from qgf_core.critic.configuration_critic import CriticConfig

    from qgf_core.critic.modeling_critic import build_critic

    torch.manual_seed(0)
    critic = build_critic(CriticConfig(), policy.state_dim, policy.token_shape, policy.action_dim)
    path = save_critic(work / "critic", critic, state_dim=policy.state_dim, action_dim=policy.action_dim, chunk_size=50,
                       token_shape=policy.token_shape, token_form=policy.token_form, policy=policy.identity,
                       chunk_file="none", chunk_file_sha="none", selected_epoch=0, val_td_loss=float("nan"), train={})
    return path, "untrained critic, paper size (CriticConfig defaults)"


def main() -> None:
    ap = parser(__doc__, "record", threads=1)
    ap.add_argument("--episodes", type=int, default=4, help="episodes per condition")
    ap.add_argument("--timeout-s", type=float, default=10.0, help="episode clock (simulated seconds)")
    ap.add_argument("--replan-every", type=int, default=50)
    ap.add_argument("--beta", type=float, default=2.0)
    ap.add_argument("--policy", default=None)
    ap.add_argument("--critic", default=None)
    ap.add_argument("--seed", type=int, default=100_000)
    args = ap.parse_args()

    set_threads(args.threads)
    from qgf_core import __version__
    from qgf_core.critic.artifact import critic_identity, load_critic
    from qgf_core.guidance.configuration_guidance import GuidanceConfig
    from qgf_core.rollouts.dataset import RolloutWriter, rollout_features
    from qgf_core.rollouts.recorder import RecordConfig, SimEmbodiment, record_session
    from qgf_core.rollouts.session import Session, write_session
    from qgf_core.rollouts.sources import LocalPolicySource
    from qgf_core.sim.configuration_sim import SimConfig
    from qgf_core.sim.env import BottleToBoxEnv
    from qgf_core.sim.configuration_sim import ACTION_NAMES as SIM_ACTION_NAMES
    from qgf_core.sim.configuration_sim import CAMERAS as SIM_CAMERAS
    from qgf_core.sim.configuration_sim import STATE_NAMES as SIM_STATE_NAMES

    work = Path(tempfile.mkdtemp(prefix="qgf-bench-record-"))
    policy, policy_name = load_policy_for_bench(args.policy, work)
    critic_dir, critic_name = critic_for_bench(args.critic, policy, work)
    critic = load_critic(critic_dir, policy=policy.identity, token_form=policy.token_form, device="cpu")
    size = policy.policy.config.resize_imgs_with_padding[0] if policy.policy.config.resize_imgs_with_padding else 64
    conditions = {
        "baseline": LocalPolicySource(policy, seed=args.seed),
        f"qgf-beta{args.beta:g}": LocalPolicySource(policy, critic=critic, guidance=GuidanceConfig(beta=args.beta), seed=args.seed),
    }
    env = BottleToBoxEnv(SimConfig(image_size=size, timeout_s=args.timeout_s))
    embodiment = SimEmbodiment(env)
    features = rollout_features({c: (size, size) for c in SIM_CAMERAS}, list(SIM_STATE_NAMES), list(SIM_ACTION_NAMES))
    stats = {name: {"wall_s": [], "cpu_s": [], "save_s": [], "steps": [], "chunk_s": [], "outcomes": []} for name in conditions}
    writers, sessions, timed = {}, {}, {}
    for name, source in conditions.items():
        root = work / "raw" / name
        writers[name] = RolloutWriter(root, features)
        sessions[name] = Session(condition=name, policy=policy.identity, seed=args.seed, replan_every=args.replan_every,
                                 timeout_s=args.timeout_s, qgf_version=__version__,
                                 critic=critic_identity(critic_dir) if source.critic is not None else None)
        write_session(root, sessions[name])
        timed[name] = TimedSource(source)
    try:
        for i in range(args.episodes):
            for name in conditions:
                config = RecordConfig(episodes=1, seed=args.seed,  # episode i gets seed + i in both conditions
                                     
                                      replan_every=args.replan_every, timeout_s=args.timeout_s)
                wall0, cpu0 = time.perf_counter(), time.process_time()
                figures = record_session(embodiment, timed[name], writers[name], sessions[name], config)
                wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
                result = figures.results[0]
                s = stats[name]
                s["wall_s"].append(wall)
                s["cpu_s"].append(cpu)
                s["save_s"].append(wall - result.wall_s)
                s["steps"].append(result.steps)
                s["outcomes"].append(result.outcome)
                print(f"  episode {i} {name:>12}: {wall:6.2f} s wall, {cpu:6.2f} s CPU, {result.steps} frames, {result.outcome}", flush=True)
        for name in conditions:
            stats[name]["chunk_s"] = timed[name].latencies
    finally:
        env.close()
        shutil.rmtree(work, ignore_errors=True)

    print(f"\npolicy: {policy_name}; critic: {critic_name}; {args.episodes} episodes per condition, "
          f"timeout {args.timeout_s:g} s, replan every {args.replan_every}, torch threads {args.threads}")
    summary = {}
    for name, s in stats.items():
        steps = sum(s["steps"])
        summary[name] = {
            "wall_s_per_episode": float(np.mean(s["wall_s"])),
            "cpu_s_per_episode": float(np.mean(s["cpu_s"])),
            "frames_per_episode": float(np.mean(s["steps"])),
            "wall_ms_per_frame": 1000 * sum(s["wall_s"]) / steps,
            "chunk_ms_median": 1000 * float(np.median(s["chunk_s"])),
            "chunks": len(s["chunk_s"]),
            "save_s_per_episode": float(np.mean(s["save_s"])),
            "outcomes": s["outcomes"],
        }
        m = summary[name]
        print(f"{name:>12}: {m['wall_s_per_episode']:6.2f} s wall / episode ({m['cpu_s_per_episode']:.2f} s CPU), "
              f"{m['frames_per_episode']:.0f} frames, {m['wall_ms_per_frame']:.1f} ms / frame, "
              f"chunk {m['chunk_ms_median']:.0f} ms (median of {m['chunks']}), save {m['save_s_per_episode']:.2f} s")
    base, guided = summary["baseline"], summary[f"qgf-beta{args.beta:g}"]
    print(f"guided / baseline: {guided['wall_ms_per_frame'] / base['wall_ms_per_frame']:.2f}x wall per frame, "
          f"{guided['chunk_ms_median'] / base['chunk_ms_median']:.2f}x chunk latency")
    payload = {"benchmark": "record", "environment": environment("cpu"), "policy": policy_name,
               "critic": critic_name, "args": {k: str(v) for k, v in vars(args).items()}, "summary": summary}
    write_result(args.out, payload)


if __name__ == "__main__":
    main()
