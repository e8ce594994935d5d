"""How good is a critic at the job guidance gives it? Figures on the validation episodes of its chunk store.

Three questions, each answered by numbers that `qgf train` prints, saves as quality.json (and in
config.json's "quality") and plots as quality.png beside the critic:

1. Does Q know which chunks lead to success? AUROC of Q for the episode's eventual success, at matched
   phase (chunks grouped by their index in the episode, so "late in the episode" is not the signal),
   and over all chunks.
2. Is Q calibrated? Mean Q on terminal-failure chunks (target exactly 0), on reward chunks (target 1),
   per episode outcome, against the realized discounted return.
3. Does Q depend on the action? For validation observations, the spread (std) of Q over N chunks the
   frozen sampler draws for that same observation, beside the spread of Q across observations. A
   critic whose within-observation spread is ~0 cannot steer anything, however well it ranks states.
"""

from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path

import numpy as np

QUALITY_FILE = "quality.json"


def auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    """P(score of a random positive > score of a random negative) (ties count half), via Mann-Whitney U."""
    from scipy.stats import mannwhitneyu

    pos, neg = scores[positive], scores[~positive]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    u = mannwhitneyu(pos, neg, alternative="two-sided").statistic
    return float(u / (len(pos) * len(neg)))


def matched_phase_auroc(scores: np.ndarray, positive: np.ndarray, phase: np.ndarray) -> tuple[float, int]:
    """AUROC within each phase bin that holds both classes, averaged weighted by the bin's size.

    Returns (AUROC, chunks in bins that counted)."""
    total, weight = 0.0, 0
    for p in np.unique(phase):
        sel = phase == p
        a = auroc(scores[sel], positive[sel])
        if math.isfinite(a):
            total += a * int(sel.sum())
            weight += int(sel.sum())
    return (total / weight if weight else float("nan")), weight


def same_observation_ranking(q: np.ndarray, success: np.ndarray, keys: list[bytes]) -> dict:
    """How Q ranks different chunks taken from the very same observation (repeated scenes start from one).

    Over groups of chunks with an identical observation whose episodes had both outcomes: the fraction
    of (success, failure) pairs Q orders correctly (ties half), and the success of the critic's pick
    per group beside the group's mean success (what a random pick gets) and its best (the oracle).
    """
    groups: dict[bytes, list[int]] = {}
    for i, key in enumerate(keys):
        groups.setdefault(key, []).append(i)
    right, pairs, pick, mean, groups_used = 0.0, 0, [], [], 0
    for rows in groups.values():
        if len(rows) < 2:
            continue
        rows = np.asarray(rows)
        s, qs = success[rows], q[rows]
        if s.all() or not s.any():
            continue
        groups_used += 1
        for a in qs[s]:
            for b in qs[~s]:
                right += 1.0 if a > b else 0.5 if a == b else 0.0
                pairs += 1
        pick.append(float(s[np.argmax(qs)]))
        mean.append(float(s.mean()))
    return {
        "same_obs_groups": groups_used,
        "same_obs_pairs": pairs,
        "same_obs_rank_accuracy": right / pairs if pairs else float("nan"),
        "same_obs_pick_success": float(np.mean(pick)) if pick else float("nan"),
        "same_obs_random_success": float(np.mean(mean)) if mean else float("nan"),
    }


def by_policy(q: np.ndarray, success: np.ndarray, returns: np.ndarray, phase: np.ndarray, guided: np.ndarray,
              keys: list[bytes]) -> dict:
    """The figures that matter for guidance, on the frozen policy's chunks and on guided ones apart.

    Guidance takes Q where the frozen data never was; a critic is only as good as its figures on the
    chunks the guided sampler picks, against their realized outcomes: AUROC, calibration (mean Q
    beside the mean realized return, the share above 1 where a success target lives in [0, 1]), the
    first chunk (which decides most episodes) and same-observation ranking. "mixed_first_chunks" ranks
    the first chunks of scenes recorded by both policies (same scene and noise) against each other.
    """
    out: dict[str, dict] = {}
    first = phase == 0
    for name, sel in (("frozen", ~guided), ("guided", guided)):
        if not sel.any():
            continue
        rows = np.flatnonzero(sel)
        out[name] = {
            "chunks": int(sel.sum()),
            "auroc_all": auroc(q[sel], success[sel]),
            "q_mean": float(q[sel].mean()),
            "return_mean": float(returns[sel].mean()),
            "q_above_1": float((q[sel] > 1).mean()),
            "q_return_mse": float(np.mean((q[sel] - returns[sel]) ** 2)),
            "first_chunk_q": float(q[sel & first].mean()) if (sel & first).any() else float("nan"),
            "first_chunk_success": float(success[sel & first].mean()) if (sel & first).any() else float("nan"),
            **same_observation_ranking(q[rows], success[rows], [keys[i] for i in rows]),
        }
    if guided.any() and (~guided).any():
        rows = np.flatnonzero(first)
        out["mixed_first_chunks"] = same_observation_ranking(q[rows], success[rows], [keys[i] for i in rows])
    return out


def _q_values(critic, view, device: str, batch_size: int = 512) -> np.ndarray:
    import torch

    out = []
    with torch.no_grad():
        for start in range(0, len(view), batch_size):
            b = view.__getitems__(list(range(start, min(start + batch_size, len(view)))))
            q = critic(b["state"].to(device), b["tokens"].to(device), b["actions"].to(device))
            out.append((q.mean(dim=-1) if q.ndim == 2 else q).float().cpu().numpy())
    return np.concatenate(out) if out else np.zeros(0, dtype=np.float32)


def action_spread(critic, chunk_file: Path, frames: np.ndarray, policy, n_chunks: int = 8, device: str = "cpu", seed: int = 0) -> dict:
    """Std of Q over `n_chunks` sampler draws per observation (stored frames), and across observations."""
    import torch

    from qgf_core.chunks.store import open_store

    from qgf_core.guidance.configuration_guidance import GuidanceConfig

    generator = torch.Generator().manual_seed(seed)
    eps = policy._normalizer.eps
    spread = GuidanceConfig(best_of_n=n_chunks, best_of_n_guided=False, diagnose_unguided=False)
    within, per_obs_mean = [], []
    with open_store(chunk_file) as store:
        cameras = json.loads(store.f.attrs["cameras"]) if isinstance(store.f.attrs["cameras"], str) else list(store.f.attrs["cameras"])
        for f in frames:
            f = int(f)
            state_norm = torch.from_numpy(np.asarray(store.f["frames/state"][f], dtype=np.float32))
            mean, std = policy._stats("observation.state", state_norm)
            raw_state = (state_norm * (std + eps) + mean).numpy()
            obs = {f"observation.images.{c}": np.asarray(store.f[f"frames/images/{c}"][f]) for c in cameras}
            obs["observation.state"] = raw_state
            # The best-of-N path samples the N candidates in one batch from one image encoding and
            # scores every one of them (best_scores): the same code `--best-of-n` runs.
            batch = policy.batch_from_observations(obs)
            result = policy.predict_chunk(batch, noise=policy.make_noise(n_chunks, generator), guidance=spread, critic=critic)
            q = result.diagnostics.best_scores[0].float().cpu().numpy()
            within.append(float(q.std()))
            per_obs_mean.append(float(q.mean()))
    within, per_obs_mean = np.asarray(within), np.asarray(per_obs_mean)
    return {
        "action_spread": float(within.mean()) if len(within) else float("nan"),  # mean over obs of std over draws
        "action_spread_median": float(np.median(within)) if len(within) else float("nan"),
        "state_spread": float(per_obs_mean.std()) if len(per_obs_mean) else float("nan"),  # std across obs of mean Q
        "action_spread_observations": int(len(within)),
        "action_spread_draws": int(n_chunks),
    }


def critic_quality(critic_dir: str | os.PathLike, chunk_file: str | os.PathLike | None = None, *, policy=None,
                   n_chunks: int = 8, n_observations: int = 24, device: str = "cpu", seed: int = 0) -> dict:
    """All the figures above for the critic in `critic_dir`, on the validation split of its chunk store.

    policy: a FrozenPolicy for the action-spread figure (None: that figure is left out).
    """
    from qgf_core.chunks.dataset import ChunkDataset, TransitionView
    from qgf_core.chunks.schema import VAL
    from qgf_core.chunks.store import open_store
    from qgf_core.critic.artifact import load_critic, read_critic_config

    critic_dir = Path(critic_dir)
    config = read_critic_config(critic_dir)
    chunk_file = Path(chunk_file or config["chunk_file"])
    discount = float(config.get("train", {}).get("discount", 0.99))
    critic = load_critic(critic_dir, device=device)
    view = TransitionView(ChunkDataset(chunk_file, VAL), discount)
    d = view.dataset
    q = _q_values(critic, view, device)
    with open_store(chunk_file) as store:
        episode = np.asarray(store.f["chunks/episode"][:])[d.rows]
        outcomes = np.asarray([o.decode() if isinstance(o, bytes) else str(o) for o in store.f["episodes/outcome"][:]])
        frame_index = np.asarray(store.f["frames/frame_index"][:])[d.frame]
        guided = store.episode_guided()[episode]
    outcome = outcomes[episode]
    success = outcome == "success"
    chunk_size = int(config.get("chunk_size", 50))
    phase = frame_index // chunk_size
    terminal = d.terminal.astype(bool)
    reward = d.reward > 0
    auc_phase, counted = matched_phase_auroc(q, success, phase)
    figures = {
        "val_chunks": int(len(q)),
        "val_episodes": int(len(np.unique(episode))),
        "auroc": auc_phase,
        "auroc_chunks_counted": counted,
        "auroc_all": auroc(q, success),
        "q_mean": float(q.mean()),
        "return_mean": float(view.returns.mean()),
        "q_terminal_failure": float(q[terminal & ~reward].mean()) if (terminal & ~reward).any() else float("nan"),
        "q_reward": float(q[reward].mean()) if reward.any() else float("nan"),
        **{f"q_{name}": float(q[outcome == name].mean()) for name in ("success", "failure", "timeout") if (outcome == name).any()},
        "q_return_mse": float(np.mean((q - view.returns) ** 2)),
    }
    # Chunks from identical observations (the first chunk of a repeated scene): does Q rank the actions?
    keys = view.observation_keys()
    figures.update(same_observation_ranking(q, success, keys))
    figures["by_policy"] = by_policy(q, success, view.returns, phase, guided, keys)
    if policy is not None:
        rng = np.random.default_rng(seed)
        frames = np.unique(d.frame)
        pick = rng.choice(frames, size=min(n_observations, len(frames)), replace=False)
        figures.update(action_spread(critic, chunk_file, np.sort(pick), policy, n_chunks=n_chunks, device=device, seed=seed))
    view.close()
    figures["_plot"] = {"q": q.tolist(), "returns": view.returns.tolist(), "phase": phase.tolist(), "success": success.tolist()}
    return figures


def _finite_or_none(value):
    """Strict JSON: a figure that could not be computed (NaN) is null, at any depth."""
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_quality(critic_dir: str | os.PathLike, figures: dict) -> Path:
    """quality.json (figures), quality.png (Q vs realized return; Q by phase for success / failure),
    and the figures into config.json under "quality" (so `qgf critics` lists them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qgf_core.critic.artifact import read_critic_config
    from qgf_core.files import write_bytes_atomic, write_json_atomic

    critic_dir = Path(critic_dir)
    plot = figures.get("_plot")
    clean = _finite_or_none({k: v for k, v in figures.items() if k != "_plot"})
    write_json_atomic(critic_dir / QUALITY_FILE, clean)
    config = read_critic_config(critic_dir)
    config["quality"] = clean
    write_json_atomic(critic_dir / "config.json", config)
    if plot:
        q, ret, phase, success = (np.asarray(plot[k]) for k in ("q", "returns", "phase", "success"))
        fig, (ax_cal, ax_phase) = plt.subplots(1, 2, figsize=(9, 3.5))
        ax_cal.scatter(ret, q, s=6, alpha=0.4)
        lo, hi = min(ret.min(initial=0), q.min(initial=0)), max(ret.max(initial=1), q.max(initial=1))
        ax_cal.plot([lo, hi], [lo, hi], color="grey", lw=1)
        ax_cal.set_xlabel("realized discounted return"), ax_cal.set_ylabel("Q"), ax_cal.set_title("calibration (validation)")
        for flag, label, color in ((True, "success episodes", "tab:green"), (False, "failed episodes", "tab:red")):
            sel = success == flag
            if sel.any():
                phases = np.unique(phase[sel])
                ax_phase.plot(phases, [q[sel & (phase == p)].mean() for p in phases], marker="o", color=color, label=label)
        ax_phase.set_xlabel("chunk index in episode"), ax_phase.set_ylabel("mean Q")
        auc = figures.get("auroc")
        ax_phase.set_title(f"Q by phase (AUROC {auc:.2f})" if auc is not None and math.isfinite(auc) else "Q by phase")
        ax_phase.legend()
        fig.tight_layout()
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=100)
        plt.close(fig)
        write_bytes_atomic(critic_dir / "quality.png", buffer.getvalue())
    return critic_dir / QUALITY_FILE


def measure_and_save(critic_dir: str | os.PathLike, *, device: str = "cpu", console=None, policy=None, **kwargs) -> dict:
    """`critic_quality` + `write_quality`, loading the critic's own policy for the action-spread figure
    (left out, with a note, when that policy cannot be loaded here)."""
    from qgf_core.critic.artifact import read_critic_config
    from qgf_core.device import resolve_device
    from qgf_core.errors import QGFError

    device = resolve_device(device)
    if policy is None:
        ident = read_critic_config(critic_dir).get("policy") or {}
        try:
            from qgf_core.policy.loading import load_policy

            policy = load_policy(ident.get("path") or ident.get("name"), device=device)
            if policy.identity.get("fingerprint") != ident.get("fingerprint"):
                raise QGFError(f"the policy at {ident.get('path')} is not the one the critic was trained against")
        except QGFError as exc:
            policy = None
            if console is not None:
                console.print(f"[yellow]Action spread left out: {exc}[/yellow]")
    figures = critic_quality(critic_dir, policy=policy, device=device, **kwargs)
    write_quality(critic_dir, figures)
    return {k: v for k, v in figures.items() if k != "_plot"}
