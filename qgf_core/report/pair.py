"""A paired episode to look at: the frozen and the guided policy on the same scene and sampler noise.

Paired seeds (`qgf record --seed S` in both conditions) start two episodes from the very same scene and
noise, so where the frozen policy fails and the guided one succeeds the difference is guidance's doing.
`find_pairs` lists such seeds from two sessions' outcomes; `pair_picture` draws the two episodes of one
seed (recorded with every frame): camera frames side by side over time, and the critic's Q of each
chunk the two policies executed.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from qgf_core.errors import QGFError


def _outcomes_by_seed(root: Path) -> dict[int, str]:
    from qgf_core.rollouts.labels import read_labels
    from qgf_core.rollouts.session import read_session

    session = read_session(root)
    labels = read_labels(root)
    out = {}
    for e in session.episodes:
        label = labels.get(e.episode_index)
        if e.seed is not None and label is not None:
            out[int(e.seed)] = label.outcome
    return out


def find_pairs(baseline: str | os.PathLike, guided: str | os.PathLike) -> list[int]:
    """Seeds on which the baseline session failed (or timed out) and the guided one succeeded, in order."""
    a, b = _outcomes_by_seed(Path(baseline)), _outcomes_by_seed(Path(guided))
    return sorted(s for s in a.keys() & b.keys() if a[s] != "success" and b[s] == "success")


def _episode(root: Path) -> dict:
    """Images, chunk frames and the Q of executed chunks of a one-episode every-frame dataset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")
    if "control_step" in ds.meta.features:
        raise QGFError(f"{root} stores decision frames only; record the episode again with `--frames all` to picture it.")
    hf = ds.hf_dataset.with_format("numpy")
    produced = np.asarray(hf["chunk.produced"]).reshape(-1) > 0.5
    q_guided = np.asarray(hf["chunk.q_guided"]).reshape(-1)
    q_unguided = np.asarray(hf["chunk.q_unguided"]).reshape(-1)
    q = np.where(np.isfinite(q_guided), q_guided, q_unguided)  # the executed chunk's Q (unguided runs: q_unguided)
    cams = [k for k in ds.meta.camera_keys if k.startswith("observation.images.")]
    images = {k: ds.hf_dataset.with_format(None)[k] for k in cams}
    from qgf_core.rollouts.session import read_session

    outcome = read_session(root).episodes[0].sim_outcome
    return {"images": images, "chunk_frames": np.flatnonzero(produced), "q": q[produced], "frames": len(produced),
            "outcome": outcome, "fps": ds.meta.fps}


def pair_picture(frozen: str | os.PathLike, guided: str | os.PathLike, out: str | os.PathLike, *, columns: int = 6,
                 title: str | None = None) -> Path:
    """PNG at `out`: for each policy a row per camera at `columns` moments of its episode, and a panel
    with the critic's Q of every chunk each policy executed (x: seconds into the episode)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qgf_core.files import write_bytes_atomic

    eps = {"frozen": _episode(Path(frozen)), "guided": _episode(Path(guided))}
    cams = list(eps["frozen"]["images"])
    rows = len(cams) * 2
    fig = plt.figure(figsize=(1.6 * columns + 0.6, 1.6 * rows + 2.6), dpi=110)
    grid = fig.add_gridspec(rows + 1, columns, height_ratios=[1] * rows + [1.5])
    for r_policy, (name, ep) in enumerate(eps.items()):
        moments = np.linspace(0, ep["frames"] - 1, columns).round().astype(int)
        for r_cam, cam in enumerate(cams):
            row = r_policy * len(cams) + r_cam
            for c, frame in enumerate(moments):
                ax = fig.add_subplot(grid[row, c])
                ax.imshow(np.asarray(ep["images"][cam][int(frame)].convert("RGB")))
                ax.set_xticks([]), ax.set_yticks([])
                if row == 0 or (r_cam == 0 and r_policy == 1):
                    ax.set_title(f"{frame / ep['fps']:.1f} s", fontsize=8)
                if c == 0:
                    ax.set_ylabel(f"{name}\n{cam.removeprefix('observation.images.')}", fontsize=8)
    ax = fig.add_subplot(grid[rows, :])
    for name, color in (("frozen", "#7f8c8d"), ("guided", "#2f7ed8")):
        ep = eps[name]
        ax.plot(ep["chunk_frames"] / ep["fps"], ep["q"], marker="o", color=color, label=f"{name}: {ep['outcome']}")
    ax.set_xlabel("seconds into the episode (one point per executed chunk)"), ax.set_ylabel("critic Q")
    ax.legend(fontsize=8), ax.grid(alpha=0.3)
    fig.suptitle(title or "the same scene and sampler noise, frozen vs guided", fontsize=10)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise QGFError(f"{out}: the picture is written as PNG; give a file name ending in .png.")
    write_bytes_atomic(out, buffer.getvalue())
    return out


def replay_pair(baseline: str | os.PathLike, guided: str | os.PathLike, seed: int, out_dir: str | os.PathLike,
                console=None) -> tuple[Path, Path]:
    """Record seed `seed` again with every frame, as each session ran it: the baseline's policy (its chunks
    scored by the guided session's critic, which does not steer them) and the guided session's policy,
    critic and guidance. Same scene and noise, so the outcomes are the sessions' own."""
    from qgf_core.guidance.configuration_guidance import GuidanceConfig
    from qgf_core.rollouts.command import RecordRequest, record
    from qgf_core.rollouts.session import read_session

    runs = {"frozen": read_session(Path(baseline)), "guided": read_session(Path(guided))}
    for name, s in runs.items():
        if s.source != "sim":
            raise QGFError(f"{name} session {baseline if name == 'frozen' else guided} was recorded on a robot; only simulator episodes replay.")
        if int(s.extra.get("scene_repeats", 1) or 1) != 1:
            raise QGFError(f"{name} session was recorded with --scene-repeats; pick sessions with one episode per scene.")
    critic = runs["guided"].critic or {}
    if not critic.get("path"):
        raise QGFError(f"{guided} was not recorded with a critic; pass a guided session as the second dataset.")
    guidance = GuidanceConfig.from_dict(runs["guided"].guidance or {})
    out_dir = Path(out_dir)
    roots = []
    for name, s in runs.items():
        root = out_dir / f"seed-{seed}-{name}"
        if root.exists():
            import shutil

            shutil.rmtree(root)  # ours: a picture's replay, made again from the seed
        scoring = GuidanceConfig(beta=float("inf"))  # the critic scores the frozen chunks without steering them
        record(RecordRequest(root=root, episodes=1, policy=(s.policy or {}).get("path"), critic_dir=Path(critic["path"]),
                             guidance=guidance if name == "guided" else scoring, condition=f"pair-{name}", seed=seed,
                             timeout_s=s.timeout_s, replan_every=s.replan_every, distractor=s.distractor, device="cpu"),
               console=console)
        roots.append(root)
    return roots[0], roots[1]
