"""A recording that survives `kill -9` at any instant: roll a dataset back to its last complete episode,
and check that the dataset, its labels and its session agree.

What saving one episode writes, in order (lerobot 0.6.1 through `RolloutWriter`: `LeRobotDataset.resume`,
`add_frame` per frame, `save_episode`, `finalize`; then the recorder's own files):

   1. images/<camera>/episode-NNNNNN/frame-*.png  per frame, while the episode runs (temporary)
   2. meta/tasks.parquet                          only when the episode brings a new task (in place)
   3. data/chunk-C/file-F.parquet                 a new file per episode: rows written, footer only at close
   4. videos/<camera>/chunk-C/file-F.mp4          video datasets only (encoded in a temp dir, then moved)
   5. meta/info.json                              total_episodes + 1, written in place (not atomic)
   6. meta/stats.json                             running statistics, in place
   7. images/... removed; data file closed (its parquet footer)
   8. meta/episodes/chunk-C/file-F.parquet        the episode's metadata row: created, written, closed
   9. meta/qgf_info_backup.json                   `RolloutWriter`: info.json as of the last complete episode
  10. qgf_labels.json, qgf_guidance.json, qgf_session.json   the recorder, each written atomically

A kill between or inside any of these leaves a torn last episode: a 0-byte or footer-less parquet file,
info.json counting an episode whose metadata was never written, a data file no metadata points to, a
saved episode without its label. `scan_recording` finds the complete prefix (every episode whose
metadata row, data rows and videos are all on disk and readable, and which is labelled when the
simulator labels it); `recover_recording` drops everything after it, rewrites info.json / stats.json
from the kept episodes, trims labels / session / guidance log to match, removes temporary leftovers,
and says in one line per episode what it dropped and why. Every step is idempotent, so a kill during
recovery is repaired by the next open.

A recording being written by a live process is never touched: `RolloutWriter` holds an exclusive
`flock` on the dataset directory while it records (the kernel drops it when the process dies, even
on SIGKILL), and recovery only proceeds when it can take that lock.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from qgf_core.errors import QGFError
from qgf_core.files import write_json_atomic
from qgf_core.rollouts.labels import read_labels, write_labels
from qgf_core.rollouts.layout import (
    GUIDANCE_FILE, INFO, INFO_BACKUP, LABELS_FILE, RECORDING_ENTRIES, SESSION_FILE, STATS, TASKS, check_dataset_path, session_path,
)
from qgf_core.rollouts.session import EpisodeRecord, read_session, write_session

# ----------------------------------------------------------------------------------------------- lock

_HELD: dict[str, tuple[int, int]] = {}  # resolved dataset dir -> (fd, inode) of the flock this process holds


def acquire_lock(root: Path) -> bool:
    """Take (and keep) the exclusive recording lock of `root`; False when another process holds it.

    Reentrant within a process. A directory that does not exist yet needs no lock (returns True).
    """
    root = Path(root)
    if not root.is_dir():
        return True
    key = str(root.resolve())
    inode = os.stat(root).st_ino
    held = _HELD.get(key)
    if held is not None:
        if held[1] == inode:
            return True
        release_lock(root)  # the directory was replaced (cleared and created again)
    fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return False
    _HELD[key] = (fd, inode)
    return True


def holds_lock(root: Path) -> bool:
    """True when this process holds the recording lock of `root` (on the directory that is there now)."""
    root = Path(root)
    held = _HELD.get(str(root.resolve()))
    try:
        return held is not None and held[1] == os.stat(root).st_ino
    except FileNotFoundError:
        return False


def release_lock(root: Path) -> None:
    held = _HELD.pop(str(Path(root).resolve()), None)
    if held is not None:
        os.close(held[0])  # closing the descriptor drops the flock


def is_busy(root: Path) -> bool:
    """True when another process is recording into `root` right now."""
    root = Path(root)
    if not root.is_dir() or holds_lock(root):
        return False
    if not acquire_lock(root):
        return True
    release_lock(root)
    return False


# ----------------------------------------------------------------------------------------------- scan


@dataclass
class EpisodeRow:
    """One row of the episode metadata (meta/episodes/chunk-*/file-*.parquet)."""

    index: int
    length: int
    start: int  # dataset_from_index
    stop: int  # dataset_to_index
    data_file: str  # relative path of its frames
    meta_file: str  # relative path of the metadata file holding this row
    videos: list[str] = field(default_factory=list)  # relative paths of its video files
    tasks: list[str] = field(default_factory=list)


@dataclass
class Scan:
    """What is on disk, read without lerobot and without changing anything."""

    root: Path
    info: dict | None = None  # meta/info.json (or its backup when info.json is damaged)
    info_problem: str | None = None  # why meta/info.json itself could not be used
    rows: dict[int, EpisodeRow] = field(default_factory=dict)
    torn: dict[str, str] = field(default_factory=dict)  # relative parquet path -> why it cannot be read
    complete: int = 0  # episodes 0..complete-1 are whole
    first_bad: str | None = None  # why episode `complete` is not
    session: Any = None  # qgf Session or None
    session_problem: str | None = None
    labels: dict = field(default_factory=dict)
    guidance: dict | None = None  # qgf_guidance.json payload or None
    leftovers: list[str] = field(default_factory=list)  # temporary files / dirs of an interrupted run
    orphans: list[str] = field(default_factory=list)  # readable data / video files no metadata row points to

    @property
    def seen(self) -> int:
        """One past the highest episode index that anything on disk mentions."""
        top = self.complete
        if self.info is not None:
            top = max(top, int(self.info.get("total_episodes", 0)))
        top = max([top, *(i + 1 for i in self.rows)])
        if self.session is not None:
            top = max([top, *(e.episode_index + 1 for e in self.session.episodes)])
        top = max([top, *(i + 1 for i in self.labels)])
        if (self.torn or self.orphans) and top == self.complete:
            top += 1  # a torn or unreferenced file of an episode nothing else mentions yet
        return top

    @property
    def frames(self) -> int:
        return sum(self.rows[i].length for i in range(self.complete))


def _parquet_problem(path: Path, exc: Exception) -> str:
    size = path.stat().st_size if path.exists() else 0
    if size == 0:
        return "is 0 bytes"
    text = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
    if "magic" in text.lower() or "footer" in text.lower():
        return f"is incomplete ({size} bytes, no parquet footer)"
    return f"cannot be read ({text})"


def _read_parquet(path: Path, columns: list[str] | None = None):
    import pyarrow.parquet as pq

    return pq.read_table(path, columns=columns)


def _json_or_none(path: Path) -> tuple[dict | None, str | None]:
    if not path.exists():
        return None, "is missing"
    try:
        text = path.read_text()
    except OSError as exc:
        return None, f"cannot be read ({exc.strerror})"
    if not text.strip():
        return None, "is empty"
    try:
        return json.loads(text), None
    except json.JSONDecodeError as exc:
        return None, f"is not valid JSON ({exc.msg})"


def _parquet_files(base: Path) -> list[Path]:
    return sorted(base.glob("*/*.parquet")) if base.is_dir() else []


def scan_recording(root: Path) -> Scan:
    """Read what a recording directory holds and find its complete prefix of episodes."""
    root = Path(root)
    scan = Scan(root=root)
    info, problem = _json_or_none(root / INFO)
    if info is None:
        scan.info_problem = f"{INFO} {problem}"
        backup, _ = _json_or_none(root / INFO_BACKUP)
        info = backup
    scan.info = info
    scan.leftovers = _leftovers(root)

    meta_cols = ["episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index", "data/file_index", "tasks"]
    for path in _parquet_files(root / "meta" / "episodes"):
        rel = str(path.relative_to(root))
        try:
            import pyarrow.parquet as pq

            names = pq.read_schema(path).names
            video_cols = [c for c in names if c.startswith("videos/") and c.endswith(("/chunk_index", "/file_index"))]
            table = _read_parquet(path, [c for c in meta_cols if c in names] + video_cols).to_pydict()
        except Exception as exc:  # noqa: BLE001 - any unreadable file is a torn one
            scan.torn[rel] = _parquet_problem(path, exc)
            continue
        for r in range(len(table["episode_index"])):
            videos = []
            video_path = (info or {}).get("video_path")
            for col in video_cols:
                if col.endswith("/chunk_index") and video_path:
                    key = col[len("videos/"):-len("/chunk_index")]
                    videos.append(video_path.format(video_key=key, chunk_index=table[col][r], file_index=table[f"videos/{key}/file_index"][r]))
            data_path = (info or {}).get("data_path", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
            index = int(table["episode_index"][r])
            scan.rows[index] = EpisodeRow(
                index=index, length=int(table["length"][r]), start=int(table["dataset_from_index"][r]),
                stop=int(table["dataset_to_index"][r]),
                data_file=data_path.format(chunk_index=table["data/chunk_index"][r], file_index=table["data/file_index"][r]),
                meta_file=rel, videos=videos, tasks=list(table.get("tasks", [[]] * (r + 1))[r] or []),
            )
    for path in _parquet_files(root / "data"):
        rel = str(path.relative_to(root))
        try:
            import pyarrow.parquet as pq

            pq.read_metadata(path)
        except Exception as exc:  # noqa: BLE001
            scan.torn[rel] = _parquet_problem(path, exc)

    referenced = {r.data_file for r in scan.rows.values()} | {v for r in scan.rows.values() for v in r.videos}
    scan.orphans = [str(p.relative_to(root)) for p in [*_parquet_files(root / "data"), *sorted((root / "videos").rglob("*.mp4"))]
                    if str(p.relative_to(root)) not in referenced and str(p.relative_to(root)) not in scan.torn]
    data_cache: dict[str, Any] = {}
    expected_start = 0
    i = 0
    while True:
        row = scan.rows.get(i)
        if row is None:
            scan.first_bad = _why_missing(scan, i)
            break
        why = _row_problem(scan, row, expected_start, data_cache)
        if why is not None:
            scan.first_bad = why
            break
        expected_start = row.stop
        i += 1
    scan.complete = i

    if session_path(root).exists():
        try:
            scan.session = read_session(root)
        except QGFError as exc:
            scan.session_problem = str(exc)
    scan.labels = read_labels(root)
    guidance, _ = _json_or_none(root / GUIDANCE_FILE)
    scan.guidance = guidance
    # A simulator episode is finished only once its outcome is written: one saved but never labelled
    # (killed between the two writes) is dropped, the simulator can record it again with the same seed.
    # Only the last episode can be in that state, and only when the session does not list it either.
    last = scan.complete - 1
    if (scan.session is not None and scan.session.source == "sim" and last >= 0 and last not in scan.labels
            and last not in {e.episode_index for e in scan.session.episodes} and (last == 0 or last - 1 in scan.labels)):
        scan.complete = last
        scan.first_bad = "it was saved but its outcome label was never written"
    return scan


def _why_missing(scan: Scan, i: int) -> str:
    for rel, why in scan.torn.items():
        if rel.startswith("meta/"):
            return f"its episode metadata {rel} {why}"
    for rel, why in scan.torn.items():
        return f"its frames file {rel} {why}"
    for rel in scan.orphans:
        return f"its frames file {rel} was written but its episode metadata never was"
    total = int((scan.info or {}).get("total_episodes", 0))
    if total > i:
        return f"{INFO} counts it but it has no episode metadata"
    return "it has no episode metadata"


def _row_problem(scan: Scan, row: EpisodeRow, expected_start: int, cache: dict) -> str | None:
    if row.start != expected_start or row.stop - row.start != row.length:
        return f"its metadata places it at frames {row.start}-{row.stop} but the previous episode ends at {expected_start}"
    if row.data_file in scan.torn:
        return f"its frames file {row.data_file} {scan.torn[row.data_file]}"
    path = scan.root / row.data_file
    if not path.exists():
        return f"its frames file {row.data_file} is missing"
    if row.data_file not in cache:
        try:
            cache[row.data_file] = _read_parquet(path, ["episode_index", "index", "frame_index"]).to_pydict()
        except Exception as exc:  # noqa: BLE001
            scan.torn[row.data_file] = _parquet_problem(path, exc)
            return f"its frames file {row.data_file} {scan.torn[row.data_file]}"
    table = cache[row.data_file]
    mine = [(idx, frame) for ep, idx, frame in zip(table["episode_index"], table["index"], table["frame_index"], strict=True) if ep == row.index]
    if len(mine) != row.length:
        return f"{row.data_file} holds {len(mine)} of its {row.length} frames"
    if [m[0] for m in mine] != list(range(row.start, row.stop)) or [m[1] for m in mine] != list(range(row.length)):
        return f"its frames in {row.data_file} are not numbered {row.start}-{row.stop - 1}"
    for video in row.videos:
        vpath = scan.root / video
        if not vpath.exists() or vpath.stat().st_size == 0:
            return f"its video {video} is missing or empty"
    return None


def _leftovers(root: Path) -> list[str]:
    """Temporary files and folders an interrupted run leaves: atomic-write temps, lerobot's image frames
    and video temp dirs."""
    found = []
    for base in (root, root / "meta"):
        if base.is_dir():
            found += [str(p.relative_to(root)) for p in base.glob(".*.tmp") if p.is_file()]
    if (root / "images").is_dir() and any(p.is_file() for p in (root / "images").rglob("*")):
        found.append("images")  # frames of an episode never saved (lerobot leaves the empty folders otherwise)
    if root.is_dir():
        found += [p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("tmp")]
    return sorted(found)


# ----------------------------------------------------------------------------------------------- recover


@dataclass
class RecoveryReport:
    root: Path
    kept: int = 0  # complete episodes the recording holds now
    dropped: list[tuple[int, str]] = field(default_factory=list)  # (episode index, why)
    removed: list[str] = field(default_factory=list)  # relative paths removed
    rebuilt: list[int] = field(default_factory=list)  # session records rebuilt from the dataset and labels
    notes: list[str] = field(default_factory=list)
    fresh: bool = False  # nothing was finished: the directory was cleared for a new start
    busy: bool = False  # another process is recording into it; nothing was touched

    @property
    def changed(self) -> bool:
        return bool(self.dropped or self.removed or self.rebuilt or self.notes or self.fresh)

    def lines(self) -> list[str]:
        out = []
        if self.busy:
            out.append(f"{self.root} is being recorded by another process right now; nothing was checked or rolled back.")
        for index, why in self.dropped:
            kept = f"episodes 0-{self.kept - 1} are kept" if self.kept else "no finished episode was lost"
            out.append(f"Dropped episode {index} of {self.root} ({why}): the recording was interrupted while saving it; {kept}.")
        for index in self.rebuilt:
            out.append(f"Episode {index} was saved and labelled but missing from {SESSION_FILE} (interrupted just before); its entry was rebuilt.")
        out += self.notes
        temps = [r for r in self.removed if Path(r).name.startswith((".", "tmp")) or r == "images"]
        if temps:
            out.append(f"Removed {len(temps)} leftover temporary file(s) of an interrupted run from {self.root}: {', '.join(temps[:4])}{' ...' if len(temps) > 4 else ''}.")
        return out


def recover_recording(root: Path, *, keep_lock: bool = False, clear_if_empty: bool = False) -> RecoveryReport:
    """Roll `root` back to its last complete episode (see the module docstring); returns what was done.

    `keep_lock`: keep the recording lock afterwards (the recorder, which goes on writing). `clear_if_empty`:
    when no episode is finished, clear the directory so a new recording can start there (only when it holds
    nothing but a recording's files).
    """
    root = Path(root)
    report = RecoveryReport(root=root)
    if not root.is_dir():
        return report
    held_before = holds_lock(root)
    if not acquire_lock(root):
        report.busy = True
        return report
    try:
        _recover_locked(root, report, clear_if_empty)
    finally:
        if report.fresh or not (keep_lock or held_before):  # never drop a lock this process held already
            release_lock(root)
    return report


def _recover_locked(root: Path, report: RecoveryReport, clear_if_empty: bool) -> None:
    if not (root / INFO).exists() and not (root / INFO_BACKUP).exists():
        if _only_recording_files(root) and not any((root / d).exists() for d in ("data", "videos")) \
                and not (root / SESSION_FILE).exists() and clear_if_empty and any(root.iterdir()):
            _clear(root, report)
        return  # not a LeRobotDataset (or an empty directory): nothing of ours to repair
    scan = scan_recording(root)
    if scan.info is None:
        if scan.rows or _parquet_files(root / "data"):
            raise QGFError(f"{root}/{scan.info_problem} and no backup of it exists, so the dataset cannot be repaired automatically; restore {INFO} from a copy.")
    keep = scan.complete
    nothing_finished = keep == 0 and not scan.rows and int((scan.info or {}).get("total_episodes", 0)) <= 1
    if nothing_finished and clear_if_empty and _only_recording_files(root):
        why = f"no {SESSION_FILE}" if scan.session is None else "no episode was saved"
        report.notes.append(f"{root} held only the start of a recording that was interrupted before its first episode was saved ({why}); it was cleared to start afresh.")
        _clear(root, report)
        return
    if nothing_finished and scan.session is None and scan.session_problem is None:
        report.notes.append(f"{root} holds no finished episode and no {SESSION_FILE} (a recording interrupted while starting); `qgf record --out {root}` starts it afresh.")
    beyond = sorted(i for i in scan.rows if i > keep)
    if beyond:  # a kill tears at most the episode being saved: more than that is not ours to drop
        raise QGFError(
            f"{root}: episode {keep} is incomplete ({scan.first_bad}) but episodes {_ranges(beyond)} after it look finished; "
            f"an interrupted recording leaves at most its last episode incomplete, so nothing was dropped. "
            f"See `qgf label {root} --list` for what disagrees."
        )
    seen = scan.seen
    for index in range(keep, seen):
        why = scan.first_bad if index == keep else f"it comes after the incomplete episode {keep}"
        report.dropped.append((index, why or "it is incomplete"))
    report.kept = keep
    _roll_back(scan, keep, report)


def _only_recording_files(root: Path) -> bool:
    for entry in root.iterdir():
        name = entry.name
        if name in RECORDING_ENTRIES or (name.startswith(".") and name.endswith(".tmp")) or (entry.is_dir() and name.startswith("tmp")):
            continue
        return False
    return True


def _clear(root: Path, report: RecoveryReport) -> None:
    release_lock(root)
    shutil.rmtree(root)
    report.fresh = True


def _unlink(root: Path, rel: str, report: RecoveryReport) -> None:
    path = root / rel
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()
    else:
        return
    report.removed.append(rel)


def _rewrite_parquet(path: Path, keep_mask) -> None:
    import pyarrow.parquet as pq

    table = pq.read_table(path).filter(keep_mask(pq.read_table(path, columns=["episode_index"])))
    tmp = path.with_name(f".{path.name}.recover.tmp")
    pq.write_table(table, tmp, compression="snappy")
    os.replace(tmp, path)


def _keep_below(keep: int):
    import pyarrow as pa
    import pyarrow.compute as pc

    return lambda t: pc.less(t.column("episode_index"), pa.scalar(keep, t.schema.field("episode_index").type))


def _roll_back(scan: Scan, keep: int, report: RecoveryReport) -> None:
    """Make every file agree on episodes 0..keep-1. Metadata goes first, so a kill during this leaves
    a state the next scan reads with the same complete prefix."""
    root = scan.root
    kept_rows = [scan.rows[i] for i in range(keep)]
    drop_rows = [r for i, r in scan.rows.items() if i >= keep]
    dataset_changed = bool(drop_rows) or bool(scan.torn) or scan.info_problem is not None

    # 1. episode metadata: files holding only dropped rows (or torn) go; mixed files are rewritten.
    kept_meta = {r.meta_file for r in kept_rows}
    for path in _parquet_files(root / "meta" / "episodes"):
        rel = str(path.relative_to(root))
        if rel not in kept_meta:
            _unlink(root, rel, report)
        elif any(r.meta_file == rel for r in drop_rows):
            _rewrite_parquet(path, _keep_below(keep))
    # 2. frames and videos nothing kept points to.
    kept_data = {r.data_file for r in kept_rows}
    for path in _parquet_files(root / "data"):
        rel = str(path.relative_to(root))
        if rel not in kept_data:
            _unlink(root, rel, report)
        elif any(r.data_file == rel for r in drop_rows):
            _rewrite_parquet(path, _keep_below(keep))
    kept_videos = {v for r in kept_rows for v in r.videos}
    if (root / "videos").is_dir():
        for path in sorted((root / "videos").rglob("*.mp4")):
            rel = str(path.relative_to(root))
            if rel not in kept_videos:
                _unlink(root, rel, report)
                dataset_changed = True
    # 3. temporary leftovers.
    for rel in scan.leftovers:
        _unlink(root, rel, report)
    # 4. info.json, stats.json, tasks.parquet from the kept episodes.
    info = dict(scan.info or {})
    frames = sum(r.length for r in kept_rows)
    tasks_total = _repair_tasks(root, kept_rows, report)
    wanted = {"total_episodes": keep, "total_frames": frames, "total_tasks": tasks_total, "splits": {"train": f"0:{keep}"}}
    if any(info.get(k) != v for k, v in wanted.items()) or scan.info_problem is not None:
        if scan.info_problem is not None:
            report.notes.append(f"{root}/{scan.info_problem}; it was rebuilt from {INFO_BACKUP} and the episode metadata.")
        info.update(wanted)
        write_json_atomic(root / INFO, info)
        dataset_changed = True
    stats, _ = _json_or_none(root / STATS)
    if dataset_changed or (keep > 0 and stats is None) or (keep == 0 and stats is not None):
        _repair_stats(root, kept_rows)
    if keep > 0 and _json_or_none(root / INFO_BACKUP)[0] != info:
        try:
            write_json_atomic(root / INFO_BACKUP, info)
        except OSError:
            pass  # a read-only dataset: the backup only helps a later repair
    # 5. the recorder's own files.
    _trim_qgf_files(scan, keep, report)


def _repair_tasks(root: Path, kept_rows: list[EpisodeRow], report: RecoveryReport) -> int:
    """meta/tasks.parquet (written in place by lerobot): rebuilt from the episodes' tasks when torn."""
    path = root / TASKS
    if path.exists():
        try:
            return _read_parquet(path).num_rows
        except Exception:  # noqa: BLE001
            pass
    if not kept_rows:
        if path.exists():
            _unlink(root, str(TASKS), report)
        return 0
    import pandas as pd

    tasks: list[str] = []
    for row in kept_rows:
        tasks += [t for t in row.tasks if t not in tasks]
    frame = pd.DataFrame({"task_index": range(len(tasks))}, index=pd.Index(tasks, name="task"))
    tmp = path.with_name(f".{path.name}.recover.tmp")
    frame.to_parquet(tmp)
    os.replace(tmp, path)
    report.notes.append(f"{root}/{TASKS} was damaged; it was rebuilt from the episode metadata ({len(tasks)} task(s)).")
    return len(tasks)


def episode_stats(root: Path, rows: list[EpisodeRow]) -> list[dict]:
    """Each episode's own statistics, as lerobot stored them in its metadata row (stats/<feature>/<stat>)."""
    import numpy as np

    out = []
    tables: dict[str, Any] = {}
    for row in rows:
        if row.meta_file not in tables:
            tables[row.meta_file] = _read_parquet(root / row.meta_file)
        table = tables[row.meta_file]
        position = table.column("episode_index").to_pylist().index(row.index)
        stats: dict[str, dict] = {}
        for name in table.column_names:
            if not name.startswith("stats/"):
                continue
            feature, stat = name[len("stats/"):].rsplit("/", 1)
            value = table.column(name)[position].as_py()
            if value is None:
                continue
            stats.setdefault(feature, {})[stat] = np.atleast_1d(np.asarray(value, dtype=np.float64 if stat != "count" else np.int64))
        out.append(stats)
    return out


def _repair_stats(root: Path, kept_rows: list[EpisodeRow]) -> None:
    """meta/stats.json = the aggregate of the kept episodes' own statistics (as lerobot computes it)."""
    path = root / STATS
    if not kept_rows:
        if path.exists():
            path.unlink()
        return
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.utils import serialize_dict

    write_json_atomic(path, serialize_dict(aggregate_stats(episode_stats(root, kept_rows))))


def _trim_qgf_files(scan: Scan, keep: int, report: RecoveryReport) -> None:
    root = scan.root
    if any(i >= keep for i in scan.labels):
        write_labels(root, {i: label for i, label in scan.labels.items() if i < keep})
    if scan.guidance is not None and any(int(k) >= keep for k in scan.guidance.get("episodes", {})):
        scan.guidance["episodes"] = {k: v for k, v in scan.guidance["episodes"].items() if int(k) < keep}
        write_json_atomic(root / GUIDANCE_FILE, scan.guidance)
    session = scan.session
    if session is None:
        return
    records = {e.episode_index: e for e in session.episodes if e.episode_index < keep}
    changed = len(records) != len(session.episodes)
    for index in range(keep):
        if index in records:
            continue
        length = scan.rows[index].length
        label = scan.labels.get(index)
        records[index] = EpisodeRecord(
            episode_index=index,
            seed=session.seed + index // max(1, int(session.extra.get("scene_repeats", 1))) if session.source == "sim" else None,
            sim_outcome=label.outcome if label is not None and label.source != "operator" else None,
            duration_s=round(length / session.fps, 4), steps=length,
        )
        report.rebuilt.append(index)
        changed = True
    if changed:
        session.episodes = [records[i] for i in sorted(records)]
        write_session(root, session)


# ----------------------------------------------------------------------------------------------- check


@dataclass
class ConsistencyReport:
    root: Path
    episodes: int = 0
    frames: int = 0
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    busy: bool = False
    repairable: bool = False  # some problem is what an interrupted recording leaves (`--repair` fixes it)

    @property
    def ok(self) -> bool:
        return not self.problems

    def lines(self) -> list[str]:
        if self.busy:
            return [f"{self.root} is being recorded right now; check it again once `qgf record` has finished."]
        if self.ok:
            return [f"Consistent: meta/info.json, the episode metadata, {SESSION_FILE} and {LABELS_FILE} agree on "
                    f"{self.episodes} episode(s), {self.frames} frames.", *self.notes]
        fix = [f"Fix: `qgf label {self.root} --repair` rolls the recording back to its {self.episodes} complete episode(s) "
               "and makes the files agree."] if self.repairable else []
        return [*(f"Inconsistent: {p}" for p in self.problems), *self.notes, *fix]


def check_consistency(root: Path) -> ConsistencyReport:
    """Do meta/info.json, the episode metadata, the frames, qgf_session.json and qgf_labels.json agree?
    Reads only; `recover_recording` repairs what a kill tore."""
    root = Path(root)
    report = ConsistencyReport(root=root)
    if is_busy(root):
        report.busy = True
        return report
    scan = scan_recording(root)
    keep = report.episodes = scan.complete
    report.frames = scan.frames
    problems = report.problems
    if scan.info_problem:
        problems.append(f"{scan.info_problem}.")
    for rel, why in sorted(scan.torn.items()):
        problems.append(f"{rel} {why}.")
    if scan.seen > keep:
        problems.append(f"episode {keep} is incomplete: {scan.first_bad}.")
    info = scan.info or {}
    if int(info.get("total_episodes", -1)) != keep:
        problems.append(f"{INFO} counts {info.get('total_episodes')} episode(s), {keep} are complete on disk.")
    if int(info.get("total_frames", -1)) != scan.frames:
        problems.append(f"{INFO} counts {info.get('total_frames')} frames, the complete episodes hold {scan.frames}.")
    extra_rows = sorted(i for i in scan.rows if i >= keep)
    if extra_rows:
        problems.append(f"the episode metadata has rows for episodes {extra_rows} beyond the complete ones.")
    if scan.session_problem:
        problems.append(scan.session_problem)
    elif scan.session is None:
        report.notes.append(f"(no {SESSION_FILE}: not recorded by `qgf record`, so only the dataset and labels were checked)")
    else:
        listed = [e.episode_index for e in scan.session.episodes]
        if listed != list(range(keep)):
            problems.append(f"{SESSION_FILE} lists episodes {_ranges(listed)}, the dataset holds {_ranges(range(keep))}.")
        for e in scan.session.episodes:
            row = scan.rows.get(e.episode_index)
            if row is not None and e.episode_index < keep and e.stored_frames != row.length:
                problems.append(f"episode {e.episode_index}: {SESSION_FILE} says {e.stored_frames} frames, the dataset holds {row.length}.")
        if int(info.get("fps", scan.session.fps)) != scan.session.fps:
            problems.append(f"{SESSION_FILE} says {scan.session.fps} fps, {INFO} says {info.get('fps')}.")
    unlabelled = [i for i in range(keep) if i not in scan.labels]
    if unlabelled and scan.session is None:
        report.notes.append(f"(episodes {_ranges(unlabelled)} have no label yet: `qgf label {root} --episode N --outcome ...`)")
    elif unlabelled:
        problems.append(f"episodes {_ranges(unlabelled)} have no label in {LABELS_FILE} (set them with `qgf label {root} --episode N --outcome ...`).")
    stray = sorted(i for i in scan.labels if i >= keep)
    if stray:
        problems.append(f"{LABELS_FILE} labels episodes {_ranges(stray)}, which the dataset does not hold.")
    if scan.guidance is not None:
        stray = sorted(int(k) for k in scan.guidance.get("episodes", {}) if int(k) >= keep)
        if stray:
            problems.append(f"{GUIDANCE_FILE} has diagnostics for episodes {_ranges(stray)}, which the dataset does not hold.")
    report.repairable = len(problems) > (1 if unlabelled and scan.session is not None else 0)
    if scan.leftovers:
        report.notes.append(f"({len(scan.leftovers)} temporary leftover(s) of an interrupted run: {', '.join(scan.leftovers[:4])}; removed on the next open)")
    return report


def _ranges(indices) -> str:
    indices = sorted(indices)
    if not indices:
        return "none"
    parts, start, prev = [], indices[0], indices[0]
    for i in [*indices[1:], None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ", ".join(parts)


# ----------------------------------------------------------------------------------------------- record


def open_recording(root: Path, *, resume: bool, episodes: int | None = None, say: Callable[[str], None] | None = None,
                   console=None) -> bool:
    """What `qgf record` does first: refuse an impossible path, roll a torn recording back (saying what
    was dropped), clear one that never finished an episode, and say what --episodes means here.
    Lines go to `say`, else to a rich `console`, else to stderr. Returns whether the run appends to an
    existing recording (False: it starts one)."""
    if say is None:
        say = (lambda line: print(line, file=sys.stderr)) if console is None else \
            (lambda line: console.print(line, markup=False, highlight=False, soft_wrap=True))
    root = Path(root)
    check_dataset_path(root)
    report = recover_recording(root, keep_lock=True, clear_if_empty=True)
    if report.busy:
        raise QGFError(f"Another process is recording into {root} right now; wait for it to finish, or record into another --name/--out.")
    for line in report.lines():
        say(line)
    if resume and report.kept > 0 and not (root / SESSION_FILE).exists():
        raise QGFError(
            f"{root} holds {report.kept} finished episode(s) but no {SESSION_FILE}, so qgf cannot check that this run's "
            f"policy and settings match theirs; record into a new --name/--out (those episodes stay readable: `qgf label {root} --list`)."
        )
    if report.fresh:
        if resume:
            say(f"Nothing to resume in {root}: recording {episodes or ''} episode(s) from the start instead.".replace("  ", " "))
        return False
    if resume and episodes is not None and root.is_dir():
        have = report.kept
        say(f"Resuming {root}: {have} finished episode(s) kept; --episodes {episodes} appends {episodes} more "
            f"(episodes {have}-{have + episodes - 1}), it is not a total.")
    return resume

