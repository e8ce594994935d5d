"""`qgf align`: recorded LeRobotDatasets -> one HDF5 chunk store of (s, a, r, d, s') chunk examples.

Read top to bottom:
  1. find the datasets and plan every episode from metadata only (labels, chunk points, split), so a
     missing label or a foreign policy is reported before any image is decoded;
  2. for each episode, read only the frames where a chunk was produced, normalize state and chunk
     with the *policy's* statistics, apply the paper's reward rule, and append to the store;
  3. copy over the visual tokens of unchanged frames from the store being replaced (so a re-run
     never silently drops `qgf extract`'s work), publish the finished file atomically and summarize
     it as the paper's Table I.

Reward rule (paper, docs/architecture.md): a chunk produced at frame f covers f..f+chunk_size-1; if
the episode's last frame lies inside, it is terminal with reward 1 iff the episode succeeded; else
reward 0 and the next observation is the next frame where a chunk was produced. The last chunk of
an episode is terminal even when its window ends earlier, because no later decision exists.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from qgf_core.chunks.schema import TRAIN, VAL
from qgf_core.errors import QGFError, SchemaMismatch

CHUNK_SIZE = 50  # SmolVLA's chunk length; also the horizon of the reward rule
IMAGE_PREFIX = "observation.images."
SOURCE_SAMPLER = "sampler"
SOURCE_REBUILT = "rebuilt-from-actions"


@dataclass
class EpisodePlan:
    """One episode to align: where it is, its outcome, split and chunk points (frame indices)."""

    dataset: Path  # dataset directory
    episode_index: int  # episode inside the dataset
    outcome: str  # success | failure | timeout
    length: int  # frames in the episode
    chunk_frames: np.ndarray  # frame indices (inside the episode) where a chunk was produced
    chunk_source: str  # SOURCE_SAMPLER or SOURCE_REBUILT
    rows: np.ndarray | None = None  # stored rows (inside the episode) of the chunk frames when they differ (decision-frames sessions)
    split: int = TRAIN  # TRAIN or VAL, set by split_episodes
    scene: int | None = None  # scene seed when the session repeated scenes (--scene-repeats): one scene, one side of the split


def _scene_seeds(root: Path) -> dict[int, int]:
    """episode -> scene seed, for sessions recorded with --scene-repeats > 1 (else empty)."""
    import json

    from qgf_core.rollouts.layout import session_path

    path = session_path(root)
    try:
        session = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if int((session.get("extra") or {}).get("scene_repeats", 1) or 1) <= 1:
        return {}
    return {int(e["episode_index"]): int(e["seed"]) for e in session.get("episodes", []) if e.get("seed") is not None}


@dataclass
class AlignSummary:
    """What `align` wrote: Table I of the file plus throughput figures."""

    out: Path  # the chunk store written
    table: Any  # StoreSummary of the finished file (qgf_core.chunks.store)
    skipped_unlabelled: list[str] = field(default_factory=list)  # "<dataset> episode <i>" left out (--skip-unlabelled)
    forced_terminal: int = 0  # chunks made terminal only because no later chunk exists in their episode
    frames: int = 0  # observation frames stored
    seconds: float = 0.0  # wall time of the whole call (imports and policy loading included)
    write_seconds: float = 0.0  # wall time reading episodes and writing the store (progress bar teardown excluded)
    frames_per_s: float = 0.0  # stored frames per second of write_seconds
    tokens_kept: int = 0  # frames whose visual tokens were carried over from the store replaced (unchanged frames)
    tokens_before: int = 0  # frames that had tokens in the store replaced
    tokens_note: str | None = None  # why the replaced store's tokens were not kept at all, if so
    removed_temps: list[Path] = field(default_factory=list)  # leftover temp files of killed runs, deleted


# --- 1. datasets and plans ----------------------------------------------------------------------
def is_dataset_dir(path: Path) -> bool:
    return (Path(path) / "meta" / "info.json").is_file()


def find_datasets(paths: list[Path]) -> list[Path]:
    """Each path is a LeRobotDataset directory or a folder of them (one level down), sorted by name."""
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise QGFError(f"{p} does not exist; pass a dataset directory written by `qgf record` or a folder of them.")
        if is_dataset_dir(p):
            found.append(p)
            continue
        inner = sorted(d for d in p.iterdir() if d.is_dir() and is_dataset_dir(d))
        if not inner:
            raise QGFError(f"{p} is neither a LeRobotDataset (no meta/info.json) nor a folder of them; pass a dataset directory.")
        found.extend(inner)
    names = [d.name for d in found]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise QGFError(f"Two datasets are named {dupes[0]!r}; episodes are keyed by dataset name, so rename one directory.")
    return found


def open_dataset(path: Path):
    """LeRobotDataset read from disk only (never the hub), decoding videos with PyAV as uint8."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.utils import CompatibilityError

    if not is_dataset_dir(path):
        raise QGFError(f"{path} is not a LeRobotDataset (no meta/info.json); pass a directory written by `qgf record` or `lerobot-record`.")
    try:
        return LeRobotDataset(repo_id=f"local/{path.name}", root=path, return_uint8=True, video_backend="pyav")
    except CompatibilityError as exc:  # another LeRobotDataset codebase version (lerobot says which and how to convert)
        raise QGFError(f"{path} is a LeRobotDataset of another format version: {str(exc).strip().splitlines()[0]}") from None
    except (OSError, ValueError, KeyError) as exc:
        raise QGFError(f"Could not read the LeRobotDataset in {path} ({exc.__class__.__name__}: {str(exc).splitlines()[0]}).") from None


def refuse_unfinished_recording(path: Path) -> None:
    """Align reads recordings, never repairs them: one that is still being written, or that a kill tore
    (a half-saved last episode), is refused with the command that finishes or repairs it."""
    from qgf_core.rollouts.recovery import check_consistency

    report = check_consistency(path)
    if report.busy:
        raise QGFError(f"{path} is being recorded right now; align it once `qgf record` has finished (Ctrl-C keeps every finished episode).")
    if report.repairable:
        raise QGFError(f"{path} was interrupted while saving an episode ({report.problems[0].rstrip('.')}); "
                       f"`qgf label {path} --repair` rolls it back to its {report.episodes} complete episode(s), then align again.")


def dataset_cameras(ds) -> list[str]:
    keys = [k for k in ds.meta.camera_keys if k.startswith(IMAGE_PREFIX)]
    if not keys:
        raise QGFError(f"{ds.root} has no camera features ({IMAGE_PREFIX}<name>); the critic needs images.")
    return [k[len(IMAGE_PREFIX):] for k in keys]


def has_sampler_chunks(ds) -> bool:
    return "chunk.actions" in ds.meta.features and "chunk.produced" in ds.meta.features


def plan_dataset(rec: "Recording", *, labels: dict, replan_every: int, skip_unlabelled: bool, skipped: list[str],
                 session=None) -> list[EpisodePlan]:
    """Plan the episodes of one dataset from metadata and two small columns (no images).

    A session that stored decision frames only (`qgf record --frames decisions`) gives each frame's
    control step in `control_step` and each episode's length in qgf_session.json."""
    from qgf_core.rollouts.dataset import CONTROL_STEP

    ds = rec.ds
    root = Path(ds.root)
    for key in ("observation.state", "action"):
        if key not in ds.meta.features:
            raise QGFError(f"{root} has no {key!r} feature; it was not recorded with the qgf feature layout.")
    sampler = has_sampler_chunks(ds)
    produced_col = np.asarray(ds.hf_dataset.with_format("numpy")["chunk.produced"]).reshape(-1) if sampler else None
    steps_col, lengths = None, {}
    if CONTROL_STEP in ds.meta.features:
        if not sampler or session is None:
            raise QGFError(f"{root} stores decision frames only but has no sampler chunks or no qgf_session.json; it cannot be aligned.")
        steps_col = np.asarray(ds.hf_dataset.with_format("numpy")[CONTROL_STEP]).reshape(-1)
        lengths = {e.episode_index: int(e.steps) for e in session.episodes}
    unlabelled = []
    plans = []
    scenes = _scene_seeds(root)
    for ep in range(ds.meta.total_episodes):
        label = labels.get(ep)
        if label is None:
            unlabelled.append(ep)
            continue
        start, stop = rec.bounds(ep)
        length = stop - start
        rows = None
        if steps_col is not None:
            rows = np.flatnonzero(produced_col[start:stop] > 0.5)
            chunk_frames = steps_col[start:stop][rows].astype(np.int64)
            if ep not in lengths:
                raise QGFError(f"{root}: episode {ep} is not in qgf_session.json, so its length is unknown; "
                               f"`qgf label {root} --repair` rebuilds the session, then align again.")
            length = lengths[ep]
        elif sampler:
            chunk_frames = np.flatnonzero(produced_col[start:stop] > 0.5)
        else:
            chunk_frames = np.arange(0, length, replan_every)
        plans.append(EpisodePlan(root, ep, label.outcome, length, chunk_frames, SOURCE_SAMPLER if sampler else SOURCE_REBUILT,
                                 rows=rows, scene=scenes.get(ep)))
    if unlabelled:
        listed = ", ".join(map(str, unlabelled[:10])) + (" ..." if len(unlabelled) > 10 else "")
        if not skip_unlabelled:
            raise QGFError(
                f"{root}: episode(s) {listed} have no outcome label; label them with `qgf label {root}` or pass --skip-unlabelled."
            )
        skipped.extend(f"{root.name} episode {ep}" for ep in unlabelled)
    return plans


def split_episodes(plans: list[EpisodePlan], val_episodes: int | None, seed: int) -> None:
    """Episode-level split, reproducible from `seed`, stratified by success so validation sees both outcomes;
    episodes of one repeated scene always stay together.

    Default: 10% of the episodes (at least 1) go to validation. Sets `plan.split` in place.
    """
    n = len(plans)
    n_val = max(1, round(0.1 * n)) if val_episodes is None else int(val_episodes)
    if n_val < 0 or (n_val >= n and n > 0):
        raise QGFError(
            f"--val-episodes {n_val} leaves no training episodes out of {n}; pass a number from 0 to {max(n - 1, 0)}."
        )
    # A fixed order (dataset name, episode index) first, so the split depends only on the seed and the data.
    order = sorted(range(n), key=lambda i: (plans[i].dataset.name, plans[i].episode_index))
    success = [i for i in order if plans[i].outcome == "success"]
    other = [i for i in order if plans[i].outcome != "success"]
    rng = np.random.default_rng(seed)
    n_val_success = int(round(n_val * len(success) / n)) if n else 0
    n_val_success = min(n_val_success, len(success), n_val)
    n_val_other = min(n_val - n_val_success, len(other))
    n_val_success = n_val - n_val_other  # when one group is too small, the other makes up the rest
    chosen = set(rng.permutation(success)[:n_val_success].tolist()) | set(rng.permutation(other)[:n_val_other].tolist())
    if any(p.scene is not None for p in plans):
        # Repeated scenes start from the very same observation: a scene goes wholly to one side, or
        # validation would score first chunks the critic saw in training. Whole scenes are drawn in a
        # seeded order until the validation episodes are reached (no outcome stratification then).
        groups: dict[tuple, list[int]] = {}
        for i in order:
            # Keyed by the scene seed alone: the loop records one scene frozen and guided in two sessions,
            # and their first observations are identical, so the scene goes to one side in both.
            key = ("scene", plans[i].scene) if plans[i].scene is not None else (plans[i].dataset.name, "episode", plans[i].episode_index)
            groups.setdefault(key, []).append(i)
        keys = sorted(groups, key=str)
        chosen = set()
        for k in rng.permutation(len(keys)).tolist():
            if len(chosen) >= n_val:
                break
            chosen.update(groups[keys[k]])
    for i, plan in enumerate(plans):
        plan.split = VAL if i in chosen else TRAIN


# --- 2. the reward rule and the chunks of one episode ------------------------------------------
def chunk_transitions(chunk_frames: np.ndarray, length: int, success: bool, chunk_size: int = CHUNK_SIZE):
    """Reward, terminal flag and next chunk (local index, -1 when terminal) for an episode's chunks.

    Returns (reward float32, terminal uint8, next_local int64, forced_terminal count).
    """
    last = length - 1
    k = len(chunk_frames)
    in_horizon = chunk_frames + chunk_size - 1 >= last
    is_last = np.arange(k) == k - 1
    terminal = in_horizon | is_last
    reward = (terminal & success).astype(np.float32)
    next_local = np.where(terminal, -1, np.arange(k) + 1).astype(np.int64)
    forced = int((is_last & ~in_horizon).sum())
    return reward, terminal.astype(np.uint8), next_local, forced


def rebuild_chunks(actions: np.ndarray, chunk_frames: np.ndarray, chunk_size: int = CHUNK_SIZE) -> np.ndarray:
    """(k, chunk_size, A) raw executed actions following each chunk point; past the end the last action repeats.

    Repeating the last action is what a position-controlled robot does when its queue runs dry.
    """
    idx = np.minimum(chunk_frames[:, None] + np.arange(chunk_size)[None, :], len(actions) - 1)
    return actions[idx]


def _numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float32)


class Recording:
    """A LeRobotDataset with its column views made once (building a `datasets` view costs ~10 ms each)."""

    def __init__(self, ds):
        self.ds = ds
        hf = ds.hf_dataset
        numeric = [c for c in ("observation.state", "action", "timestamp", "chunk.actions") if c in hf.column_names]
        self.numeric = hf.with_format("numpy", columns=numeric)
        image_keys = [k for k in ds.meta.image_keys if k in hf.column_names]
        self.images = hf.with_format(None, columns=image_keys) if image_keys else None
        eps = ds.meta.episodes  # one column read each: a row lookup here costs as much as a column
        self.starts = np.asarray(eps["dataset_from_index"], dtype=np.int64)
        self.stops = np.asarray(eps["dataset_to_index"], dtype=np.int64)
        self.video_from = {k: np.asarray(eps[f"videos/{k}/from_timestamp"], dtype=np.float64) for k in ds.meta.video_keys}

    def bounds(self, episode_index: int) -> tuple[int, int]:
        return int(self.starts[episode_index]), int(self.stops[episode_index])


def read_episode(rec: Recording, plan: EpisodePlan, cameras: list[str]) -> dict[str, Any]:
    """Raw state, images and chunks of an episode's chunk frames (images decoded only for those frames)."""
    ds = rec.ds
    start, stop = rec.bounds(plan.episode_index)
    rows = (start + (plan.chunk_frames if plan.rows is None else plan.rows)).tolist()
    k = len(rows)
    picked = rec.numeric[rows] if rows else {}
    out: dict[str, Any] = {"state": np.asarray(picked.get("observation.state", np.zeros((0, 1))), dtype=np.float32).reshape(k, -1)}
    if plan.chunk_source == SOURCE_SAMPLER:
        out["actions"] = np.asarray(picked.get("chunk.actions", np.zeros((0,))), dtype=np.float32).reshape(k, CHUNK_SIZE, -1)
    else:
        executed = np.asarray(rec.numeric[start:stop]["action"], dtype=np.float32)
        out["raw_actions"] = rebuild_chunks(executed, plan.chunk_frames)
    out["images"] = {}
    for cam in cameras:
        key = IMAGE_PREFIX + cam
        if not rows:
            h, w = ds.meta.features[key]["shape"][:2]
            out["images"][cam] = np.zeros((0, h, w, 3), np.uint8)
        elif key in ds.meta.video_keys:
            shift = float(rec.video_from[key][plan.episode_index])
            out["images"][cam] = _decode_video(ds, plan.episode_index, key, shift + np.asarray(picked["timestamp"]).reshape(-1))
        else:
            pil = rec.images[rows][key]
            out["images"][cam] = np.stack([np.asarray(im.convert("RGB"), dtype=np.uint8) for im in pil])
    return out


def _decode_video(ds, episode_index: int, key: str, timestamps: np.ndarray) -> np.ndarray:
    """Frames at these timestamps of the video file (already shifted to the file's time base)."""
    from lerobot.datasets.video_utils import decode_video_frames

    path = Path(ds.root) / ds.meta.get_video_file_path(episode_index, key)
    frames = decode_video_frames(path, [float(t) for t in timestamps], ds.tolerance_s, "pyav", return_uint8=True)
    return frames.permute(0, 2, 3, 1).contiguous().numpy()  # (k, C, H, W) -> (k, H, W, 3) as the env gives them


# --- 3. the whole alignment -------------------------------------------------------------------
def _previous_store(out: Path, policy):
    """The store about to be replaced, open for reading, when it holds tokens of this policy; else (None, why not).

    A file that is not a readable store is simply replaced; one that another process has open for
    writing (a running `qgf extract`) is refused, so its tokens are never lost mid-run.
    """
    from qgf_core.chunks.schema import TOKEN_FORM
    from qgf_core.chunks.store import open_store

    if not Path(out).exists():
        return None, None
    try:
        old = open_store(out)
    except SchemaMismatch:
        return None, None
    if not old.has_tokens or not old.tokens_done().any():
        old.close()
        return None, None
    made_by = old.tokens_policy or {}
    if made_by.get("fingerprint") != policy.identity.get("fingerprint") or old.token_form != TOKEN_FORM:
        why = (f"its visual tokens came from policy {made_by.get('name')!r} (form {old.token_form!r}), not the aligning policy "
               f"{policy.identity.get('name')!r}, so none were kept")
        old.close()
        return None, why
    return old, None


def align(
    datasets: list[Path],
    out: Path,
    *,
    policy=None,
    val_episodes: int | None = None,
    seed: int = 0,
    skip_unlabelled: bool = False,
    replan_every: int | None = None,
    console=None,
) -> AlignSummary:
    """Align recorded datasets into a chunk store at `out` (written to a temp file, then renamed).

    `policy`: a FrozenPolicy, a checkpoint spec, or None for the policy named in each qgf_session.json.
    `replan_every`: chunk spacing for datasets without stored chunks (default: the session's, else 50).
    """
    from qgf_core.chunks.store import StoreWriter, open_store
    from qgf_core.policy.loading import resolve_policy
    from qgf_core.progress import progress
    from qgf_core.rollouts.labels import read_labels
    from qgf_core.rollouts.layout import session_path
    from qgf_core.rollouts.session import read_session

    t0 = time.perf_counter()
    datasets = find_datasets(datasets)
    if not datasets:
        raise QGFError("No datasets to align; pass a dataset directory or a folder of them.")
    if replan_every is not None and replan_every < 1:
        raise QGFError(f"--replan-every must be at least 1, got {replan_every}.")
    for path in datasets:
        refuse_unfinished_recording(path)
    sessions = {p: read_session(p) if session_path(p).exists() else None for p in datasets}
    policy = resolve_policy(
        policy, {p: s.policy if s is not None else None for p, s in sessions.items()}, made="recorded",
        remedy="pass the recording policy or align its datasets separately",
    )

    # 1. plans from metadata only
    opened, recordings, plans, skipped = {}, {}, [], []
    for path in datasets:
        opened[path] = ds = open_dataset(path)
        recordings[path] = rec = Recording(ds)
        every = _replan_every(replan_every, sessions[path])
        plans += plan_dataset(rec, labels=read_labels(path), replan_every=every, skip_unlabelled=skip_unlabelled, skipped=skipped,
                              session=sessions[path])
    if not plans:
        raise QGFError("No labelled episodes to align; label them with `qgf label`.")
    split_episodes(plans, val_episodes, seed)
    cameras, fps, state_dim, action_dim, image_hw = _common_layout(opened)
    sources = {p.chunk_source for p in plans}
    chunk_source = sources.pop() if len(sources) == 1 else "mixed"

    # 2. episodes -> store; the visual tokens of unchanged frames come along from the store replaced
    previous, tokens_note = _previous_store(out, policy)
    old_rows = previous.token_rows() if previous is not None else {}
    old_state = previous.states() if previous is not None else None
    carry_new, carry_old = [], []
    writer = StoreWriter(out, cameras={c: image_hw[c] for c in cameras}, state_dim=state_dim, action_dim=action_dim, chunk_size=CHUNK_SIZE)
    forced = 0
    t_write = time.perf_counter()  # throughput excludes imports and policy loading
    try:
        total_frames = sum(len(p.chunk_frames) for p in plans)
        with progress(console) as bar:
            task = bar.add_task("align", total=total_frames, info="")
            for plan in plans:
                ep = read_episode(recordings[plan.dataset], plan, cameras)
                state = _numpy(policy.normalize_state(ep["state"])).reshape(len(plan.chunk_frames), state_dim)
                if plan.chunk_source == SOURCE_SAMPLER:
                    actions = ep["actions"]  # the sampler's output: already normalized by this policy
                else:
                    raw = ep["raw_actions"]
                    actions = _numpy(policy.normalize_actions(raw.reshape(-1, action_dim))).reshape(raw.shape)
                reward, terminal, next_local, n_forced = chunk_transitions(plan.chunk_frames, plan.length, plan.outcome == "success")
                forced += n_forced
                for i, frame in enumerate(plan.chunk_frames):  # unchanged: same dataset, episode, frame, policy and state
                    row = old_rows.get((plan.dataset.name, plan.episode_index, int(frame)))
                    if row is not None and np.allclose(state[i], old_state[row], rtol=1e-6, atol=1e-6):
                        carry_new.append(writer.num_frames + i)
                        carry_old.append(row)
                writer.add_episode(
                    dataset=plan.dataset.name, episode_index=plan.episode_index, outcome=plan.outcome, split=plan.split,
                    chunk_source=plan.chunk_source, images=ep["images"], state=state, frame_index=plan.chunk_frames,
                    next_local=next_local, actions=actions, reward=reward, terminal=terminal,
                )
                done = writer.num_frames
                rate = done / max(time.perf_counter() - t_write, 1e-9)
                bar.update(task, completed=done, info=f"{rate:,.0f} frames/s")
            loop_seconds = time.perf_counter() - t_write  # before the bar's own teardown
        # Chunk spacing used for each rebuilt dataset (sampler datasets keep the points they recorded).
        rebuilt = sorted({p.dataset for p in plans if p.chunk_source == SOURCE_REBUILT})
        extra = {"replan_every": {p.name: _replan_every(replan_every, sessions[p]) for p in rebuilt},
                 "sessions": {p.name: session_provenance(sessions[p], sum(q.dataset == p for q in plans)) for p in datasets}}
        t_commit = time.perf_counter()
        if previous is not None:
            writer.carry_tokens(previous, np.array(carry_new, np.int64), np.array(carry_old, np.int64))
            previous.close()
        writer.commit(policy=policy.identity, chunk_source=chunk_source, fps=fps, split_seed=seed, extra=extra)
        write_seconds = loop_seconds + time.perf_counter() - t_commit
    except BaseException:
        writer.abort()
        if previous is not None:
            previous.close()
        raise

    # 3. Table I of the finished file
    with open_store(out) as store:
        table = store.summary()
    return AlignSummary(out=Path(out), table=table, skipped_unlabelled=skipped, forced_terminal=forced,
                        frames=table.frames, seconds=time.perf_counter() - t0, write_seconds=write_seconds,
                        frames_per_s=table.frames / max(write_seconds, 1e-9), tokens_kept=len(carry_new),
                        tokens_before=len(old_rows), tokens_note=tokens_note, removed_temps=writer.removed_temps)


def session_provenance(session, episodes: int) -> dict:
    """What the store keeps about the session a dataset came from: the loop's critic data mixes the frozen
    policy's rollouts with guided ones, and training and quality figures tell them apart by this."""
    if session is None:
        return {"condition": None, "critic": None, "beta": None, "episodes": episodes}
    critic = session.critic or None
    return {
        "condition": session.condition,
        "critic": None if critic is None else {k: critic.get(k) for k in ("name", "fingerprint")},
        "beta": session.beta,
        "guidance": session.guidance,
        "frames": session.frames,
        "episodes": episodes,
    }


def _replan_every(given: int | None, session) -> int:
    """Chunk spacing for a dataset without stored chunks: --replan-every, else the session's, else 50."""
    if given is not None:
        return given
    return session.replan_every if session is not None else CHUNK_SIZE


def _common_layout(opened: dict) -> tuple[list[str], int, int, int, dict[str, tuple[int, int]]]:
    """Cameras, fps, state/action dims and image sizes shared by every dataset (one file, one layout)."""
    first_path, first = next(iter(opened.items()))
    cameras = dataset_cameras(first)
    layout = None
    for path, ds in opened.items():
        cams = dataset_cameras(ds)
        this = (
            cams, int(ds.meta.fps), int(ds.meta.features["observation.state"]["shape"][0]),
            int(ds.meta.features["action"]["shape"][0]),
            {c: tuple(int(v) for v in ds.meta.features[IMAGE_PREFIX + c]["shape"][:2]) for c in cams},
        )
        if layout is None:
            layout = this
        elif this != layout:
            raise QGFError(
                f"{path} differs from {first_path} in cameras, fps, state/action size or image size; align them into separate files."
            )
    return cameras, layout[1], layout[2], layout[3], layout[4]
