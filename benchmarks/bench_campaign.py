"""Campaign throughput: simulated episodes per core-hour, before and after, side by side in one run.

What an evaluation campaign or critic-data collection pays for. Per condition (frozen, QGF one draw,
best-of-N) it records the same seeds with

  before: `--frames all`, one episode at a time (every frame rendered and stored: today's datasets);
  after:  `--frames decisions` (the cameras rendered only where the policy decides, only those stored);
  batched: `--frames decisions --batch K` (K episodes stepped together, their decisions in one policy call);

alternating before / after / batched episode block by episode block (A B C A B C: load on a shared
machine hits all alike), each into its own LeRobotDataset through the real writer (images, chunks,
labels, session), with one torch thread (one core). It prints episodes per core-hour (3600 / wall
seconds per episode, saving included), the ratios to `before`, whether outcomes agreed seed by seed,
and the time split: render (both cameras), policy (SmolVLA sampling, the critic's gradient included),
critic (its forward passes), physics (mj_step and outcome checks), write (frames and episode saves).

    .venv/bin/python benchmarks/bench_campaign.py                       # 8 episodes per condition and mode
    .venv/bin/python benchmarks/bench_campaign.py --episodes 12 --best-of-n 16 --conditions frozen,qgf

Uses the shipped base policy and the shipped critic (the timing of a real campaign). Writes
benchmarks/results/campaign.json (atomically).
"""

from __future__ import annotations

import collections
import contextlib
import functools
import shutil
import tempfile
import time
from pathlib import Path

from _common import environment, parser, set_threads, write_result

SPLIT = ("render", "policy", "critic", "physics", "write")


class Clock:
    """Seconds accumulated per part of an episode (patched around the real calls)."""

    def __init__(self):
        self.seconds = collections.Counter()

    @contextlib.contextmanager
    def part(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t0

    def wrap(self, obj, method: str, name: str) -> None:
        inner = getattr(obj, method)

        def timed(*args, **kwargs):
            with self.part(name):
                return inner(*args, **kwargs)

        setattr(obj, method, timed)


class TimedCritic:
    """The critic with its forward passes timed (its gradient is counted in the policy's time)."""

    def __init__(self, critic, clock: Clock):
        self.critic, self.clock = critic, clock

    def __call__(self, *args):
        with self.clock.part("critic"):
            return self.critic(*args)

    def __getattr__(self, name):
        return getattr(self.critic, name)


def main() -> None:
    ap = parser(__doc__, "campaign", threads=1)
    ap.add_argument("--episodes", type=int, default=8, help="episodes per condition and mode")
    ap.add_argument("--block", type=int, default=4, help="episodes per block in the A B C A B C alternation (>= --batch)")
    ap.add_argument("--batch", type=int, default=4, help="episodes stepped together in the batched mode (0: leave it out)")
    ap.add_argument("--timeout-s", type=float, default=180.0, help="episode clock (simulated seconds)")
    ap.add_argument("--best-of-n", type=int, default=16, help="N of the best-of-N condition")
    ap.add_argument("--beta", type=float, default=None, help="guidance beta (default: the critic's own)")
    ap.add_argument("--conditions", default="frozen,qgf,best-of-n", help="comma-separated subset of frozen,qgf,best-of-n")
    ap.add_argument("--seed", type=int, default=300_000)
    args = ap.parse_args()
    set_threads(args.threads)

    import numpy as np

    from qgf_core import __version__
    from qgf_core.critic.artifact import critic_identity, load_critic
    from qgf_core.guidance.configuration_guidance import GuidanceConfig
    from qgf_core.paths import shipped_critic_dir
    from qgf_core.policy.loading import load_policy
    from qgf_core.rollouts.dataset import RolloutWriter, rollout_features
    from qgf_core.rollouts.recorder import RecordConfig, SimEmbodiment, record_batched, record_session
    from qgf_core.rollouts.session import Session, write_session
    from qgf_core.rollouts.sources import LocalPolicySource
    from qgf_core.sim.configuration_sim import ACTION_NAMES, CAMERAS, STATE_NAMES, SimConfig
    from qgf_core.sim.env import BottleToBoxEnv

    policy = load_policy(None, device="cpu")
    critic_dir = shipped_critic_dir()
    clock = Clock()
    critic = TimedCritic(load_critic(critic_dir, policy=policy.identity, token_form=policy.token_form, device="cpu"), clock)
    beta = args.beta if args.beta is not None else _critic_beta(critic_dir)
    guidance = {
        "frozen": None,
        "qgf": GuidanceConfig(beta=beta),
        "best-of-n": GuidanceConfig(beta=beta, best_of_n=args.best_of_n, best_of_n_guided=False),
    }
    conditions = [c for c in args.conditions.split(",") if c]
    modes = ["before", "after"] + (["batched"] if args.batch > 1 else [])
    work = Path(tempfile.mkdtemp(prefix="qgf-bench-campaign-"))
    env = BottleToBoxEnv(SimConfig(timeout_s=args.timeout_s))
    clock.wrap(env, "render_cameras", "render")
    clock.wrap(env, "advance", "physics")
    clock.wrap(policy, "sample_chunks", "policy")  # sample_chunk goes through it too
    size = env.config.image_size
    runs = {}
    for cond in conditions:
        for mode in modes:
            frames = "all" if mode == "before" else "decisions"
            root = work / f"{cond}-{mode}"
            features = rollout_features({c: (size, size) for c in CAMERAS}, list(STATE_NAMES), list(ACTION_NAMES),
                                        decision_frames=frames == "decisions")
            writer = RolloutWriter(root, features)
            clock.wrap(writer, "add_frame", "write")
            clock.wrap(writer, "save_episode", "write")
            session = Session(condition=cond, policy=policy.identity, seed=args.seed, timeout_s=args.timeout_s, frames=frames,
                              critic=critic_identity(critic_dir) if guidance[cond] else None, qgf_version=__version__)
            write_session(root, session)
            source = LocalPolicySource(policy, critic=critic if guidance[cond] else None, guidance=guidance[cond], seed=args.seed)
            runs[cond, mode] = {"writer": writer, "session": session, "source": source, "frames": frames,
                                "wall_s": 0.0, "episodes": 0, "split": collections.Counter(), "outcomes": []}

    def record_block(cond: str, mode: str, count: int) -> None:
        run = runs[cond, mode]
        config = RecordConfig(episodes=count, seed=args.seed, timeout_s=args.timeout_s, frames=run["frames"],
                              batch=args.batch if mode == "batched" else 1)
        before = collections.Counter(clock.seconds)
        t0 = time.perf_counter()
        figures = record_session(SimEmbodiment(env), run["source"], run["writer"], run["session"], config,
                                 run_episodes=None if mode != "batched" else functools.partial(
                                     record_batched, embodiment=SimEmbodiment(env), source=run["source"],
                                     embodiment_factory=lambda: _KeptOpen(timed_env())))
        run["wall_s"] += time.perf_counter() - t0
        run["episodes"] += figures.done
        run["outcomes"] += [r.outcome for r in figures.results]
        run["split"].update(collections.Counter(clock.seconds) - before)

    extra_envs: list = []

    def timed_env():
        # Batched lanes beyond the first get their own simulators, built once and reused block after block.
        if len(extra_envs) < args.batch - 1 or not extra_envs:
            e = BottleToBoxEnv(SimConfig(timeout_s=args.timeout_s))
            clock.wrap(e, "render_cameras", "render")
            clock.wrap(e, "advance", "physics")
            extra_envs.append(e)
            return e
        e = extra_envs.pop(0)
        extra_envs.append(e)
        return e

    try:
        done = 0
        while done < args.episodes:
            count = min(args.block, args.episodes - done)
            for cond in conditions:
                for mode in modes:
                    record_block(cond, mode, count)
                    r = runs[cond, mode]
                    print(f"  {cond:>9} {mode:>7}: {r['episodes']:3d} episodes, {r['wall_s'] / r['episodes']:6.2f} s each", flush=True)
            done += count
    finally:
        env.close()
        shutil.rmtree(work, ignore_errors=True)

    print(f"\nshipped policy and critic {critic_dir.name}, beta {beta:g}, best-of-{args.best_of_n}; {args.episodes} episodes "
          f"per condition and mode (seeds {args.seed}..{args.seed + args.episodes - 1}), timeout {args.timeout_s:g} s, "
          f"torch threads {args.threads}, batch {args.batch}")
    header = f"{'condition':>9} {'mode':>7} {'s/episode':>9} {'episodes/core-h':>15} {'x before':>8} {'same outcomes':>13}  " + \
             "  ".join(f"{p:>7}" for p in SPLIT)
    print(header)
    summary = {}
    for cond in conditions:
        base = runs[cond, "before"]
        for mode in modes:
            r = runs[cond, mode]
            per_ep = r["wall_s"] / r["episodes"]
            rate = 3600.0 / per_ep
            same = sum(a == b for a, b in zip(r["outcomes"], base["outcomes"]))
            split = {p: r["split"][p] / r["episodes"] for p in SPLIT}
            if cond != "frozen":
                split["policy"] = max(0.0, split["policy"] - split["critic"])
            ratio = (base["wall_s"] / base["episodes"]) / per_ep
            print(f"{cond:>9} {mode:>7} {per_ep:9.2f} {rate:15.0f} {ratio:8.2f} {same:>6}/{len(r['outcomes']):<6}  "
                  + "  ".join(f"{split[p]:7.2f}" for p in SPLIT))
            summary[f"{cond}/{mode}"] = {"s_per_episode": per_ep, "episodes_per_core_hour": rate, "x_before": ratio,
                                         "same_outcomes": same, "episodes": r["episodes"], "split_s_per_episode": split,
                                         "successes": int(np.sum([o == "success" for o in r["outcomes"]]))}
    print("(split: seconds per episode; the rest of s/episode is the loop itself, labels and the session file)")
    write_result(args.out, {"benchmark": "campaign", "environment": environment("cpu"),
                            "args": {k: str(v) for k, v in vars(args).items()}, "summary": summary})


class _KeptOpen:
    """A batched lane's simulator, kept open from block to block (a real run builds its lanes once)."""

    def __new__(cls, env):
        from qgf_core.rollouts.recorder import SimEmbodiment

        class Kept(SimEmbodiment):
            def close(self) -> None:
                pass

        return Kept(env)


def _critic_beta(critic_dir: Path) -> float:
    """The beta `qgf record --critic` uses when none is typed: the critic's own, else the paper's."""
    from qgf_core.critic.artifact import guidance_for
    from qgf_core.guidance.configuration_guidance import GuidanceConfig

    return guidance_for(critic_dir, GuidanceConfig(), beta_given=False)[0].beta


if __name__ == "__main__":
    main()
