"""`qgf probe`: the true success probability of sampled chunks, measured by restoring the simulator.

For each probed state (an observation of a held-out episode, at a chunk boundary):
  1. bring the simulator to that state: replay the recorded episode's executed actions from its seed
     (a session; the replayed joint state must equal the recorded one bit for bit) or run the frozen
     policy from a fresh seed exactly as `qgf record --seed` would; snapshot it with
     `BottleToBoxEnv.get_state()` and check that `set_state()` renders the same observation bit for bit;
  2. draw N chunks from the frozen sampler for that observation (one batched pass, seeded noise) and,
     with a critic, score them: Q(s, z, a) (the mean over ensemble members);
  3. roll each chunk out K times from the restored state: its first `replan_every` actions, then the
     frozen policy to the end of the episode (success, failure or the recorded timeout). Rollout k of
     every chunk uses the same continuation-noise seed (common random numbers), different for each k;
  4. p_i = successes_i / K estimates chunk i's true success probability. Reported per state: the
     spread of p (headroom), the best-of-N oracle max p, and with a critic the Spearman rank
     correlation of Q with p, the p of the critic's argmax and the regret max p - p[argmax Q].

max p over N noisy estimates is optimistic (K rollouts each); `oracle_heldout` picks the best chunk
on the first half of the rollouts and scores it on the other half, an unbiased figure for K >= 2.

Results are written to the JSON after every finished state, so an interrupted probe keeps them and
rerunning the same command resumes. Workers are processes (spawned), each with its own policy,
critic and simulator; states are independent, so the result does not depend on the worker count.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from qgf_core.errors import QGFError
from qgf_core.files import write_json_atomic
from qgf_core.probe.configuration_probe import ProbeConfig

FORMAT, VERSION = "qgf-probe", 1
_CHUNK_NOISE, _ROLLOUT_NOISE, _FRAME = 1, 2, 3  # stream tags of derived seeds


def derive_seed(*parts: int) -> int:
    """A 31-bit seed from integers (numpy's SeedSequence: independent streams per part tuple)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, np.uint32)[0] & 0x7FFFFFFF)


def _clean(x: Any) -> Any:
    """JSON has no NaN: undefined numbers become null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return _clean(x.item())
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


# ----------------------------------------------------------------------------- which states


@dataclass
class Setup:
    """What every worker needs besides the config (resolved once in the main process)."""

    timeout_s: float  # the episode clock's limit
    image_size: int  # camera size of the simulator
    distractor: bool  # tape-measure distractor in the scene
    fps: int  # control rate
    task: str  # language instruction
    source: dict  # what the states come from (kind, session, condition, policy of the episodes)


def _session_frames(root: Path) -> dict[int, dict[str, np.ndarray]]:
    """Per episode: executed actions, recorded joint states and chunk-boundary frames (pyarrow only)."""
    import pyarrow.parquet as pq

    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise QGFError(f"{root} holds no episode data (no data/chunk-*/file-*.parquet); record episodes with `qgf record`.")
    per: dict[int, list] = {}
    for path in files:
        names = pq.read_schema(path).names
        columns = ["episode_index", "frame_index", "action", "observation.state"] + (["chunk.produced"] if "chunk.produced" in names else [])
        table = pq.read_table(path, columns=columns).to_pydict()
        produced = table.get("chunk.produced")
        for row in range(len(table["episode_index"])):
            flag = None if produced is None else float(np.asarray(produced[row]).reshape(-1)[0])
            per.setdefault(int(table["episode_index"][row]), []).append(
                (int(table["frame_index"][row]), table["action"][row], table["observation.state"][row], flag))
    episodes = {}
    for index, rows in per.items():
        rows.sort(key=lambda r: r[0])
        episodes[index] = {
            "actions": np.asarray([r[1] for r in rows], dtype=np.float32),
            "states": np.asarray([r[2] for r in rows], dtype=np.float32),
            "chunk_frames": np.asarray([r[0] for r in rows if r[3] == 1.0], dtype=np.int64) if rows[0][3] is not None else None,
        }
    return episodes


def plan_states(config: ProbeConfig) -> tuple[Setup, list[dict]]:
    """The resolved setup and one spec per state: {index, episode_index, seed, frame (None: chosen by the worker)}."""
    from qgf_core.rollouts.dataset import FPS

    task = "put the water bottle into the box"
    if config.session is None:
        setup = Setup(timeout_s=float(config.timeout_s or 180.0), image_size=config.image_size, distractor=config.distractor,
                      fps=FPS, task=task, source={"kind": "seeds", "first_seed": config.seed})
        return setup, [{"index": j, "episode_index": None, "seed": config.seed + j, "frame": None} for j in range(config.states)]

    from qgf_core.rollouts.dataset import read_info
    from qgf_core.rollouts.session import read_session

    root = Path(config.session)
    session = read_session(root)
    if session.source != "sim":
        raise QGFError(
            f"{root} was recorded on a robot (source {session.source!r}), and `qgf probe` works only on simulator sessions "
            "because it restores the simulator's exact state; probe a session recorded in simulation, or fresh episodes with --seed."
        )
    info = read_info(root)
    body = info["features"].get("observation.images.body") or next(
        v for k, v in info["features"].items() if k.startswith("observation.images."))
    episodes = [e for e in sorted(session.episodes, key=lambda e: e.episode_index) if e.seed is not None]
    if not episodes:
        raise QGFError(f"{root} has no episode with a recorded seed; record simulator episodes with `qgf record` first.")
    data = _session_frames(root)
    episodes = [e for e in episodes if e.episode_index in data]
    if config.at == "start" and config.states > len(episodes):
        raise QGFError(f"--at start gives one state per episode and {root} has {len(episodes)}; ask for at most {len(episodes)} --states.")
    setup = Setup(timeout_s=float(config.timeout_s or session.timeout_s), image_size=int(body["shape"][0]),
                  distractor=bool(session.distractor), fps=int(session.fps), task=task,
                  source={"kind": "session", "session": str(root), "name": root.name, "condition": session.condition,
                          "policy": session.policy, "critic": session.critic, "replan_every": session.replan_every})
    specs = []
    for j in range(config.states):
        record = episodes[j % len(episodes)]
        ep = data[record.episode_index]
        frames = ep["chunk_frames"]
        if frames is None or len(frames) == 0:
            frames = np.arange(0, len(ep["actions"]), session.replan_every)
        frames = frames[frames < len(ep["actions"])]
        if config.at == "start":
            frame = 0
        else:
            order = np.random.default_rng(derive_seed(config.seed, _FRAME, record.episode_index)).permutation(frames)
            frame = int(order[(j // len(episodes)) % len(order)])
        specs.append({"index": j, "episode_index": record.episode_index, "seed": int(record.seed), "frame": frame})
    return setup, specs


# ----------------------------------------------------------------------------- one worker


@dataclass
class RolloutResult:
    outcome: str  # success | failure | timeout
    steps: int  # the episode's frame count at the end (restored frame + rollout steps)
    qpos: np.ndarray  # final MuJoCo qpos (determinism checks)


class Prober:
    """One process's policy, critic and simulator; `probe(spec)` measures one state."""

    def __init__(self, config: ProbeConfig, setup: Setup, policy=None, critic=None):
        from qgf_core.device import resolve_device
        from qgf_core.sim.configuration_sim import SimConfig
        from qgf_core.sim.env import BottleToBoxEnv

        self.config, self.setup = config, setup
        device = resolve_device(config.device)
        if policy is None:
            from qgf_core.policy.loading import load_policy

            policy = load_policy(config.policy, device=device)
        self.policy = policy
        if critic is None and config.critic is not None:
            from qgf_core.critic.artifact import load_critic

            critic = load_critic(config.critic, policy=policy.identity, token_form=policy.token_form, device=device)
        self.critic = critic
        self.env = BottleToBoxEnv(SimConfig(image_size=setup.image_size, distractor=setup.distractor, timeout_s=setup.timeout_s))
        self._episodes: dict[int, dict] | None = None

    def close(self) -> None:
        self.env.close()

    # -- sampling
    def observation(self, obs: dict) -> dict:
        from qgf_core.rollouts.recorder import policy_observation

        return policy_observation(obs["pixels"], obs["agent_pos"])

    def chunk(self, observation: dict, generator) -> np.ndarray:
        """One frozen-policy chunk in robot units, exactly as `qgf record` draws it (LocalPolicySource)."""
        batch = self.policy.batch_from_observations(observation, self.setup.task)
        noise = self.policy.make_noise(1, generator=generator)
        result = self.policy.predict_chunk(batch, noise=noise)
        return self.policy.unnormalize_actions(result.chunk).detach().float().cpu().numpy()[0]

    def candidates(self, observation: dict, n: int, seed: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """(actions (N, 50, A) robot units, Q (N,) or None, Q std over members (N,) or None) for one observation."""
        import torch

        generator = torch.Generator(device="cpu")
        generator.manual_seed(int(seed))
        batch = self.policy.batch_from_observations([observation] * n, self.setup.task)
        noise = self.policy.make_noise(n, generator=generator)
        result = self.policy.predict_chunk(batch, noise=noise)
        actions = self.policy.unnormalize_actions(result.chunk).detach().float().cpu().numpy()
        if self.critic is None:
            return actions, None, None
        with torch.no_grad():
            q = self.critic(result.state, result.tokens, result.chunk).float()
        if q.ndim == 2:
            return actions, q.mean(1).cpu().numpy(), q.std(1, unbiased=False).cpu().numpy()
        return actions, q.reshape(-1).cpu().numpy(), None

    # -- reaching a state
    def _done(self, outcome: str | None) -> str | None:
        if outcome is not None:
            return outcome
        return "timeout" if self.env.steps / self.setup.fps >= self.setup.timeout_s else None

    def fresh_state(self, spec: dict) -> dict:
        """Run the frozen policy from the spec's seed (as `qgf record --seed` does) and keep one chunk boundary:
        frame 0 (`--at start`) or one drawn uniformly over the episode's boundaries (reservoir sampling)."""
        import torch

        env, replan = self.env, self.config.replan_every
        obs, _ = env.reset(seed=spec["seed"])
        observation = self.observation(obs)
        generator = torch.Generator(device="cpu")
        generator.manual_seed(int(spec["seed"]))
        rng = np.random.default_rng(derive_seed(self.config.seed, _FRAME, spec["index"]))
        kept = {"frame": 0, "snapshot": env.get_state(), "observation": observation}
        boundaries, queue, outcome = 0, [], None
        while outcome is None:
            if not queue:
                boundaries += 1
                if boundaries > 1 and self.config.at == "random" and rng.random() < 1.0 / boundaries:
                    kept = {"frame": env.steps, "snapshot": env.get_state(), "observation": observation}
                queue = list(self.chunk(observation, generator)[:replan])
            obs, _, _, _, info = env.step(queue.pop(0))
            observation = self.observation(obs)
            outcome = self._done(info["outcome"])
        kept.update(episode_outcome=outcome, episode_steps=env.steps, replay_exact=None)
        return kept

    def session_state(self, spec: dict) -> dict:
        """Replay the recorded episode's executed actions from its seed up to the spec's frame."""
        if self._episodes is None:
            self._episodes = _session_frames(Path(self.config.session))
        ep = self._episodes[spec["episode_index"]]
        obs, _ = self.env.reset(seed=spec["seed"])
        for action in ep["actions"][: spec["frame"]]:
            obs, *_ = self.env.step(action)
        observation = self.observation(obs)
        replay_exact = bool(np.array_equal(observation["observation.state"], ep["states"][spec["frame"]]))
        return {"frame": spec["frame"], "snapshot": self.env.get_state(), "observation": observation,
                "episode_outcome": None, "episode_steps": len(ep["actions"]), "replay_exact": replay_exact}

    def restores_exactly(self, state: dict) -> bool:
        """set_state() then a fresh render gives the captured observation, bit for bit."""
        self.env.set_state(state["snapshot"])
        again = self.observation(self.env.observe())
        return all(np.array_equal(again[k], v) for k, v in state["observation"].items())

    # -- rolling out
    def rollout(self, snapshot: dict, actions: np.ndarray, noise_seed: int) -> RolloutResult:
        """From the snapshot: the chunk's first `replan_every` actions, then the frozen policy to the end."""
        import torch

        env, replan = self.env, self.config.replan_every
        env.set_state(snapshot)
        generator = torch.Generator(device="cpu")
        generator.manual_seed(int(noise_seed))
        queue = list(np.asarray(actions, dtype=np.float32)[:replan])
        observation, outcome = None, self._done(env.outcome)
        while outcome is None:
            if not queue:
                queue = list(self.chunk(observation, generator)[:replan])  # the first chunk is the candidate
            obs, _, _, _, info = env.step(queue.pop(0))
            observation = self.observation(obs)
            outcome = self._done(info["outcome"])
        return RolloutResult(outcome, env.steps, env.data.qpos.copy())

    def probe(self, spec: dict, tick: Callable[[], None] | None = None) -> dict:
        cfg = self.config
        started = time.perf_counter()
        state = self.fresh_state(spec) if spec["frame"] is None else self.session_state(spec)
        exact = self.restores_exactly(state)
        actions, q, q_std = self.candidates(state["observation"], cfg.chunks, derive_seed(cfg.seed, _CHUNK_NOISE, spec["index"]))
        rollout_started = time.perf_counter()
        outcomes, steps = [], []
        for i in range(cfg.chunks):
            row, row_steps = [], []
            for k in range(cfg.rollouts):
                result = self.rollout(state["snapshot"], actions[i], derive_seed(cfg.seed, _ROLLOUT_NOISE, spec["index"], k))
                row.append(result.outcome)
                row_steps.append(result.steps - state["frame"])
                if tick is not None:
                    tick()
            outcomes.append(row)
            steps.append(row_steps)
        rollout_wall = time.perf_counter() - rollout_started
        record = {
            "index": spec["index"], "episode_index": spec["episode_index"], "episode_seed": spec["seed"],
            "frame": state["frame"], "elapsed_s": state["frame"] / self.setup.fps,
            "episode_outcome": state["episode_outcome"], "episode_steps": state["episode_steps"],
            "replay_exact": state["replay_exact"], "restore_exact": exact,
            "q": None if q is None else [float(x) for x in q],
            "q_member_std": None if q_std is None else [float(x) for x in q_std],
            "chunk_digest": chunk_digest(actions), "outcomes": outcomes, "rollout_steps": steps,
            "wall_s": time.perf_counter() - started, "rollout_wall_s": rollout_wall,
            "rollout_frames": int(sum(map(sum, steps))),
        }
        record.update(state_statistics(outcomes, q))
        return record


def chunk_digest(actions: np.ndarray) -> str:
    """A short fingerprint of a state's candidate chunks: a rescored probe proves it drew the same ones."""
    import hashlib

    return hashlib.sha256(np.ascontiguousarray(actions, dtype=np.float32).tobytes()).hexdigest()[:16]


# ----------------------------------------------------------------------------- statistics


def state_statistics(outcomes: list[list[str]], q) -> dict:
    """Per-state figures from the (N, K) outcomes and the critic's (N,) scores (or None)."""
    success = np.asarray([[o == "success" for o in row] for row in outcomes], dtype=np.float64)
    p = success.mean(axis=1)
    k = success.shape[1]
    stats: dict[str, Any] = {
        "p": [float(x) for x in p],
        "mean_p": float(p.mean()),
        "oracle": float(p.max()),
        "p_spread": float(p.max() - p.min()),
        "p_std": float(p.std()),
        "has_spread": bool(p.max() > p.min()),
        "timeouts": int(sum(o == "timeout" for row in outcomes for o in row)),
    }
    if k >= 2:
        half = k // 2
        pick = int(np.argmax(success[:, :half].mean(axis=1)))
        held = success[:, half:].mean(axis=1)
        stats["oracle_heldout"] = float(held[pick])
        stats["mean_p_heldout"] = float(held.mean())
    else:
        stats["oracle_heldout"] = stats["mean_p_heldout"] = None
    if q is not None:
        from scipy.stats import spearmanr

        q = np.asarray(q, dtype=np.float64)
        choice = int(np.argmax(q))
        if stats["has_spread"] and np.ptp(q) > 0:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rho = spearmanr(q, p)
            spearman, spearman_p = float(rho.statistic), float(rho.pvalue)
        else:
            spearman = spearman_p = None  # a constant p (or Q) has no ranking
        stats.update(critic_choice=choice, critic_p=float(p[choice]), regret=float(p.max() - p[choice]),
                     spearman=spearman, spearman_pvalue=spearman_p)
    return stats


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def summarize(states: list[dict], with_critic: bool) -> dict:
    """Averages over the finished states."""
    if not states:
        return {"states": 0}
    rollouts = sum(len(row) for s in states for row in s["outcomes"])
    wall = sum(s["rollout_wall_s"] for s in states)
    frames = sum(s["rollout_frames"] for s in states)
    summary = {
        "states": len(states),
        "rollouts": rollouts,
        "mean_p": _mean(s["mean_p"] for s in states),
        "oracle": _mean(s["oracle"] for s in states),
        "oracle_heldout": _mean(s["oracle_heldout"] for s in states),
        "mean_p_heldout": _mean(s["mean_p_heldout"] for s in states),
        "headroom": _mean(s["oracle"] - s["mean_p"] for s in states),
        "p_spread": _mean(s["p_spread"] for s in states),
        "p_std": _mean(s["p_std"] for s in states),
        "states_with_spread": sum(s["has_spread"] for s in states),
        "timeouts": sum(s["timeouts"] for s in states),
        "restore_exact": all(s["restore_exact"] for s in states),
        "replay_exact": None if all(s["replay_exact"] is None for s in states) else all(s["replay_exact"] is not False for s in states),
        "rollout_wall_s": wall,
        "wall_per_rollout_s": wall / rollouts if rollouts else None,
        "rollouts_per_s": rollouts / wall if wall > 0 else None,
        "frames_per_s": frames / wall if wall > 0 else None,
    }
    if with_critic:
        rhos = [s["spearman"] for s in states if s.get("spearman") is not None]
        summary.update(
            spearman=_mean(rhos), states_with_spearman=len(rhos),
            critic_p=_mean(s["critic_p"] for s in states),
            regret=_mean(s["regret"] for s in states),
            critic_gain=_mean(s["critic_p"] - s["mean_p"] for s in states),
            critic_picks_best=sum(s["regret"] == 0 for s in states),
        )
    return summary


# ----------------------------------------------------------------------------- the run


def _settings(config: ProbeConfig, setup: Setup, policy_id: dict | None, critic_id: dict | None) -> dict:
    """Everything that decides each state's numbers (not the worker count, nor how many states: state j is the
    same in a longer probe, so a finished probe can be extended): a resumed file must match it."""
    d = config.to_dict()
    for key in ("states", "workers", "device", "policy", "critic"):
        d.pop(key)
    d.update(timeout_s=setup.timeout_s, image_size=setup.image_size, distractor=setup.distractor,
             policy_fingerprint=(policy_id or {}).get("fingerprint"), critic_fingerprint=(critic_id or {}).get("fingerprint"))
    return d


def _payload(config, setup, settings, policy_id, critic_id, states, complete, wall_s, notes) -> dict:
    states = sorted(states, key=lambda s: s["index"])
    return _clean({
        "format": FORMAT, "version": VERSION, "complete": complete,
        "settings": settings, "config": config.to_dict(), "source": setup.source,
        "policy": policy_id, "critic": critic_id,
        "summary": summarize(states, critic_id is not None), "wall_s": wall_s, "notes": notes, "states": states,
    })


def _read_existing(out: Path, settings: dict) -> list[dict]:
    import json

    if not out.exists():
        return []
    try:
        old = json.loads(out.read_text())
    except json.JSONDecodeError:
        raise QGFError(f"{out} exists but is not valid JSON; pass another --out or delete it.") from None
    if old.get("format") != FORMAT:
        raise QGFError(f"{out} exists and is not a probe result; pass another --out.")
    if old.get("settings") != settings:
        changed = sorted(k for k in set(settings) | set(old.get("settings") or {}) if settings.get(k) != (old.get("settings") or {}).get(k))
        raise QGFError(f"{out} holds a probe with other settings ({', '.join(changed)}); rerun with the same options to resume, or pass another --out.")
    return list(old.get("states") or [])


# Worker-process globals (spawned processes: one Prober each).
_WORKER: Prober | None = None
_TICKS = None


def _init_worker(config: ProbeConfig, setup: Setup, ticks) -> None:
    global _WORKER, _TICKS
    import torch

    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    _WORKER, _TICKS = Prober(config, setup), ticks


def _probe_in_worker(spec: dict) -> dict:
    return _WORKER.probe(spec, tick=lambda: _TICKS.put(spec["index"]))


def identities(config: ProbeConfig) -> tuple[dict, dict | None]:
    """(policy identity, critic identity or None) without loading the models."""
    from qgf_core.policy.loading import policy_identity, shipped_policy_dir

    if config.policy is None:
        policy_id = policy_identity(shipped_policy_dir(), name="qgf-base-policy")
    elif Path(config.policy).expanduser().is_dir():
        policy_id = policy_identity(Path(config.policy).expanduser())
    else:
        policy_id = None  # a hub id: known once loaded
    critic_id = None
    if config.critic is not None:
        from qgf_core.critic.artifact import critic_identity

        critic_id = critic_identity(config.critic)
    return policy_id, critic_id


def run_probe(config: ProbeConfig, out: Path, on_progress: Callable[[dict], None] | None = None,
              prober: Prober | None = None) -> dict:
    """Probe every planned state not already in `out`; writes `out` after each state; returns the payload.

    on_progress({"states_done", "states_total", "rollouts_done", "rollouts_total", "rollouts_per_s"}) is
    called after every rollout (and every state). `prober` reuses a loaded one (workers = 1 only).
    """
    started = time.perf_counter()
    out = Path(out)
    setup, specs = plan_states(config)
    policy_id, critic_id = identities(config)
    if prober is not None:
        policy_id = prober.policy.identity
    settings = _settings(config, setup, policy_id, critic_id)
    done = {s["index"]: s for s in _read_existing(out, settings) if s["index"] < config.states}
    todo = [s for s in specs if s["index"] not in done]
    notes = []
    episode_policy = (setup.source.get("policy") or {}).get("fingerprint")
    if episode_policy and policy_id and episode_policy != policy_id.get("fingerprint"):
        notes.append(f"The session's episodes were recorded with policy {setup.source['policy'].get('name')!r}; "
                     f"chunks and rollouts here come from {policy_id.get('name')!r}.")
    per_state = config.chunks * config.rollouts
    figures = {"states_done": len(done), "states_total": len(specs), "rollouts_done": len(done) * per_state,
               "rollouts_total": len(specs) * per_state, "rollouts_per_s": 0.0, "resumed": len(done)}
    fresh_rollouts, t0 = 0, None  # the rate counts from when probing starts (the models loaded)

    def tick() -> None:
        nonlocal fresh_rollouts
        fresh_rollouts += 1
        figures["rollouts_done"] += 1
        figures["rollouts_per_s"] = fresh_rollouts / max(time.perf_counter() - (t0 or started), 1e-9)
        if on_progress is not None:
            on_progress(figures)

    def finished(record: dict) -> None:
        done[record["index"]] = record
        figures["states_done"] = len(done)
        write_json_atomic(out, _payload(config, setup, settings, policy_id, critic_id, list(done.values()), False,
                                        time.perf_counter() - started, notes))
        if on_progress is not None:
            on_progress(figures)

    workers = min(config.workers, max(1, len(todo)))
    if workers <= 1:
        own = prober is None
        prober = prober or Prober(config, setup)
        t0 = time.perf_counter()
        try:
            for spec in todo:
                finished(prober.probe(spec, tick=tick))
        finally:
            if own:
                prober.close()
    elif todo:
        t0 = time.perf_counter()
        _run_pool(config, setup, todo, workers, tick, finished)
    payload = _payload(config, setup, settings, policy_id, critic_id, list(done.values()), True, time.perf_counter() - started, notes)
    write_json_atomic(out, payload)
    return payload


def read_probe_result(path: Path) -> dict:
    """A finished probe's JSON, or one sentence saying why the file is not one."""
    import json

    try:
        payload = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise QGFError(f"Cannot read the probe result {path} ({exc.__class__.__name__}); pass a JSON written by `qgf probe`.") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT or not payload.get("states"):
        raise QGFError(f"{path} is not a probe result with finished states; pass a JSON written by `qgf probe`.")
    return payload


def rescore_probe(truth: Path, critic: Path, out: Path, *, device: str = "cpu",
                  on_progress: Callable[[int, int], None] | None = None) -> dict:
    """Score another critic against a finished probe's ground truth, without rolling anything out.

    Each state is reached again from its seed (as the probe reached it), its N candidate chunks are drawn
    again from the same seeded noise (their digest must match the file's, where the file has one), and
    only Q is new: the outcomes are the file's. Seconds per critic instead of the probe's rollout hours.
    """
    truth = Path(truth)
    old = read_probe_result(truth)
    from dataclasses import fields

    known = {f.name for f in fields(ProbeConfig)}
    stored = {k: v for k, v in dict(old["config"]).items() if k in known}
    config = ProbeConfig(**{**stored, "session": stored.get("session") and Path(stored["session"]), "critic": Path(critic),
                            "workers": 1, "device": device, "states": max(s["index"] for s in old["states"]) + 1})
    started = time.perf_counter()
    setup, specs = plan_states(config)
    policy_id, critic_id = identities(config)
    if policy_id and (old.get("policy") or {}).get("fingerprint") not in (None, policy_id.get("fingerprint")):
        raise QGFError(f"{truth} was probed with policy {old['policy'].get('name')!r}, not the one loaded here; rescore it where that policy is.")
    prober = Prober(config, setup)
    states, mismatched = [], []
    try:
        for n, record in enumerate(sorted(old["states"], key=lambda s: s["index"])):
            spec = specs[record["index"]]
            state = prober.fresh_state(spec) if spec["frame"] is None else prober.session_state(spec)
            actions, q, q_std = prober.candidates(state["observation"], config.chunks, derive_seed(config.seed, _CHUNK_NOISE, spec["index"]))
            digest = chunk_digest(actions)
            if record.get("chunk_digest") not in (None, digest):
                mismatched.append(record["index"])
            new = {**record, "q": [float(x) for x in q], "q_member_std": None if q_std is None else [float(x) for x in q_std],
                   "chunk_digest": digest}
            for key in ("critic_choice", "critic_p", "regret", "spearman", "spearman_pvalue"):
                new.pop(key, None)
            new.update(state_statistics(record["outcomes"], q))
            states.append(new)
            if on_progress is not None:
                on_progress(n + 1, len(old["states"]))
    finally:
        prober.close()
    if mismatched:
        raise QGFError(f"The chunks drawn here for states {mismatched[:5]} differ from the ones {truth} rolled out "
                       "(another torch or machine?); its outcomes cannot score them, so nothing was written.")
    notes = list(old.get("notes") or []) + [f"Outcomes reused from {truth} (rescored, no new rollouts)."]
    payload = _payload(config, setup, _settings(config, setup, policy_id, critic_id), policy_id, critic_id, states,
                       bool(old.get("complete")), time.perf_counter() - started, notes)
    payload["rescored_from"] = str(truth)
    write_json_atomic(Path(out), payload)
    return payload


def _run_pool(config, setup, todo, workers, tick, finished) -> None:
    import multiprocessing as mp
    import queue as queue_mod
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")  # MuJoCo's GL contexts and torch threads do not survive fork
    ticks = ctx.Queue()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(config, setup, ticks)) as pool:
        pending = {pool.submit(_probe_in_worker, spec) for spec in todo}
        try:
            while pending:
                ready, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                while True:
                    try:
                        ticks.get_nowait()
                    except queue_mod.Empty:
                        break
                    tick()
                for future in ready:
                    finished(future.result())
        except BaseException:
            for future in pending:
                future.cancel()
            raise


__all__ = ["Prober", "RolloutResult", "Setup", "derive_seed", "plan_states", "run_probe", "state_statistics", "summarize"]
