"""Recovery of a recording torn by a kill (qgf_core.rollouts.recovery), on real lerobot datasets.

Each test starts from a real 3-episode recording written the way `qgf record` writes one
(`RolloutWriter`: one finalized episode at a time, then the label, then the session) and puts it in
one of the states a SIGKILL inside lerobot's save leaves: a 0-byte episode-metadata parquet with
info.json already counting the episode, a new data parquet without its footer and without metadata,
info.json without a session, a saved episode without its label. Recovery must drop exactly the torn
episode, say so in one line, and leave a dataset that lerobot reads offline with every earlier frame
intact and whose labels / session / metadata agree. The slow end-to-end kill harness is
tests/test_kill_record.py.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

HW = 16
LENGTHS = (12, 9, 10)  # frames of episodes 0, 1, 2 of the base recording
TASK = "put the water bottle into the box"


def features():
    from qgf_core.rollouts.dataset import rollout_features

    return rollout_features({"body": (HW, HW), "wrist": (HW, HW)}, [f"s{i}" for i in range(8)], [f"a{i}" for i in range(8)])


def frame(episode: int, i: int) -> dict:
    """Recognisable values: state 100 * e + i, wrist image (7 * e + i) % 256, a chunk every 5 frames."""
    produced = i % 5 == 0
    return {
        "observation.images.body": np.full((HW, HW, 3), (3 * episode + 2 * i) % 256, np.uint8),
        "observation.images.wrist": np.full((HW, HW, 3), (7 * episode + i) % 256, np.uint8),
        "observation.state": np.full(8, 100 * episode + i, np.float32),
        "action": np.full(8, 100 * episode + i + 0.5, np.float32),
        "chunk.actions": np.full((50, 8), 1000 * episode + i, np.float32) if produced else None,
        "chunk.produced": np.array([float(produced)], np.float32),
        "chunk.q_unguided": np.array([np.nan], np.float32),
        "chunk.q_guided": np.array([np.nan], np.float32),
        "task": TASK,
    }


def session_for(episodes: int):
    from qgf_core.rollouts.session import EpisodeRecord, Session

    return Session(condition="baseline", policy={"name": "tiny", "fingerprint": "abc"}, seed=5, timeout_s=1.0,
                   episodes=[EpisodeRecord(episode_index=e, seed=5 + e, sim_outcome="timeout", steps=n)
                             for e, n in enumerate(LENGTHS[:episodes])])


def save_dataset_part(writer, episode: int, length: int) -> int:
    for i in range(length):
        writer.add_frame(frame(episode, i))
    return writer.save_episode()


def record_episode(root: Path, writer, session, episode: int, length: int) -> None:
    """What the recorder does per episode: dataset (finalized), label, session."""
    from qgf_core.rollouts.labels import set_label
    from qgf_core.rollouts.session import EpisodeRecord, write_session

    assert save_dataset_part(writer, episode, length) == episode
    set_label(root, episode, "timeout", "simulator")
    session.episodes.append(EpisodeRecord(episode_index=episode, seed=5 + episode, sim_outcome="timeout", steps=length))
    write_session(root, session)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A clean 3-episode recording, plus what lerobot says of it (frames and stats) for comparisons."""
    from qgf_core.rollouts.dataset import RolloutWriter
    from qgf_core.rollouts.recovery import release_lock
    from qgf_core.rollouts.session import write_session

    root = tmp_path_factory.mktemp("recovery") / "base"
    writer = RolloutWriter(root, features())
    session = session_for(0)
    write_session(root, session)
    for e, n in enumerate(LENGTHS):
        record_episode(root, writer, session, e, n)
    writer.close()
    release_lock(root)
    return root


@pytest.fixture
def rec(base, tmp_path):
    """A private copy of the base recording (named like it, so lerobot's repo id is the same)."""
    root = tmp_path / "base"
    shutil.copytree(base, root)
    return root


def states(root: Path) -> dict[int, np.ndarray]:
    """episode -> its (frames, 8) states, read with lerobot itself (offline)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")
    out = {}
    for e in range(ds.num_episodes):
        start, stop = int(ds.meta.episodes[e]["dataset_from_index"]), int(ds.meta.episodes[e]["dataset_to_index"])
        out[e] = np.stack([ds[i]["observation.state"].numpy() for i in range(start, stop)])
        wrist = ds[stop - 1]["observation.images.wrist"]  # (3, H, W) float in [0, 1]
        assert round(float(wrist[0, 0, 0]) * 255) == (7 * e + (stop - start - 1)) % 256
    return out


def expected_states(episodes: int) -> dict[int, np.ndarray]:
    return {e: np.stack([np.full(8, 100 * e + i, np.float32) for i in range(LENGTHS[e])]) for e in range(episodes)}


def assert_intact(root: Path, episodes: int = 3) -> None:
    from qgf_core.rollouts.recovery import check_consistency

    got = states(root)
    want = expected_states(episodes)
    assert sorted(got) == sorted(want)
    for e in want:
        np.testing.assert_array_equal(got[e], want[e])
    check = check_consistency(root)
    assert check.ok, check.problems
    assert check.episodes == episodes and check.frames == sum(LENGTHS[:episodes])


def lerobot_refuses(root: Path) -> bool:
    """The torn state is really torn: lerobot cannot open it from disk."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")
        _ = [ds[i] for i in range(len(ds))]
    except Exception:  # noqa: BLE001 - pyarrow, the hub client (offline) or an index error
        return True
    return False


def tear_after_dataset_save(root: Path, length: int = 8) -> None:
    """Save episode 3 into the dataset only (as if the process died right after lerobot's finalize)."""
    from qgf_core.rollouts.dataset import RolloutWriter
    from qgf_core.rollouts.recovery import release_lock

    writer = RolloutWriter(root, features(), resume=True)
    save_dataset_part(writer, 3, length)
    release_lock(root)


def test_zero_byte_episode_metadata_is_rolled_back(rec):
    from qgf_core.rollouts.recovery import recover_recording

    stats_before = json.loads((rec / "meta" / "stats.json").read_text())
    tear_after_dataset_save(rec)
    meta = rec / "meta" / "episodes" / "chunk-000" / "file-003.parquet"
    assert meta.exists() and json.loads((rec / "meta" / "info.json").read_text())["total_episodes"] == 4
    meta.write_bytes(b"")  # killed while lerobot wrote the episode's metadata parquet (failure 2)
    assert lerobot_refuses(rec)

    report = recover_recording(rec)
    assert report.kept == 3 and [i for i, _ in report.dropped] == [3]
    [line] = [line for line in report.lines() if line.startswith("Dropped")]
    assert "episode 3" in line and "meta/episodes/chunk-000/file-003.parquet is 0 bytes" in line and "episodes 0-2 are kept" in line
    assert not (rec / "data" / "chunk-000" / "file-003.parquet").exists()
    assert_intact(rec)
    stats_after = json.loads((rec / "meta" / "stats.json").read_text())
    for key in ("observation.state", "action", "observation.images.wrist"):  # the dropped episode is out of the stats
        for stat in ("mean", "std", "min", "max", "count"):
            np.testing.assert_allclose(stats_after[key][stat], stats_before[key][stat], rtol=1e-6)
    assert recover_recording(rec).changed is False  # idempotent


def test_new_data_file_without_metadata_is_rolled_back_and_resume_keeps_earlier_episodes(rec):
    """Failure 3: killed ~10 ms after data/chunk-000/file-003.parquet appeared, then resumed."""
    from qgf_core.rollouts.dataset import RolloutWriter
    from qgf_core.rollouts.recovery import recover_recording, release_lock

    done = rec / "data" / "chunk-000" / "file-002.parquet"
    torn = rec / "data" / "chunk-000" / "file-003.parquet"
    torn.write_bytes(done.read_bytes()[: done.stat().st_size // 2])  # header and some rows, no footer
    info = json.loads((rec / "meta" / "info.json").read_text())
    info["total_episodes"], info["total_frames"] = 4, info["total_frames"] + 7  # lerobot bumps info before the metadata
    (rec / "meta" / "info.json").write_text(json.dumps(info))
    assert lerobot_refuses(rec)

    report = recover_recording(rec)
    assert [i for i, _ in report.dropped] == [3]
    assert "data/chunk-000/file-003.parquet is incomplete" in report.dropped[0][1] or "data/chunk-000/file-003.parquet" in report.dropped[0][1]
    assert_intact(rec)

    # resuming appends episode 3 after the kept ones, without touching episode 2
    writer = RolloutWriter(rec, features(), resume=True)
    assert writer.num_episodes == 3
    record_episode(rec, writer, _stored_session(rec), 3, 6)
    release_lock(rec)
    got = states(rec)
    np.testing.assert_array_equal(got[2], expected_states(3)[2])
    np.testing.assert_array_equal(got[3], np.stack([np.full(8, 300 + i, np.float32) for i in range(6)]))


def _stored_session(root: Path):
    from qgf_core.rollouts.session import read_session

    return read_session(root)


def test_saved_but_unlabelled_episode_is_dropped_and_labelled_but_unlisted_is_kept(rec, tmp_path):
    from qgf_core.rollouts.labels import set_label
    from qgf_core.rollouts.recovery import recover_recording

    other = tmp_path / "other" / "base"
    shutil.copytree(rec, other)
    tear_after_dataset_save(rec)  # killed between lerobot's finalize and the label
    report = recover_recording(rec)
    assert [i for i, _ in report.dropped] == [3] and "label was never written" in report.dropped[0][1]
    assert_intact(rec)

    tear_after_dataset_save(other)  # killed between the label and the session
    set_label(other, 3, "success", "simulator")
    report = recover_recording(other)
    assert report.dropped == [] and report.rebuilt == [3]
    assert any("rebuilt" in line for line in report.lines())
    session = _stored_session(other)
    assert [e.episode_index for e in session.episodes] == [0, 1, 2, 3]
    assert session.episodes[3].steps == 8 and session.episodes[3].sim_outcome == "success" and session.episodes[3].seed == 8


def test_leftover_temporary_files_and_empty_info_are_repaired(rec):
    from qgf_core.rollouts.recovery import recover_recording

    (rec / ".qgf_session.json.k2j3h4.tmp").write_text("{")
    (rec / ".qgf_labels.json.abcd.tmp").write_text("")
    frames_dir = rec / "images" / "observation.images.body" / "episode-000003"
    frames_dir.mkdir(parents=True)
    (frames_dir / "frame-000000.png").write_bytes(b"png")
    (rec / "tmpa1b2c3").mkdir()
    (rec / "meta" / "info.json").write_text("")  # killed inside lerobot's in-place write_info
    assert lerobot_refuses(rec)

    report = recover_recording(rec)
    assert report.dropped == []
    assert sorted(report.removed) == [".qgf_labels.json.abcd.tmp", ".qgf_session.json.k2j3h4.tmp", "images", "tmpa1b2c3"]
    text = "\n".join(report.lines())
    assert "Removed 4 leftover temporary file(s)" in text and "meta/info.json is empty" in text
    assert not list(rec.glob(".*.tmp"))
    assert_intact(rec)


def test_info_without_session_is_not_a_dead_end(tmp_path):
    """Failure 4: killed after lerobot created meta/info.json, before qgf_session.json was written."""
    from qgf_core.errors import QGFError
    from qgf_core.rollouts.dataset import RolloutWriter
    from qgf_core.rollouts.recovery import check_consistency, open_recording, release_lock

    for resume in (True, False):
        root = tmp_path / f"dead-{resume}"
        RolloutWriter(root, features())
        release_lock(root)
        assert (root / "meta" / "info.json").exists() and not (root / "qgf_session.json").exists()
        with pytest.raises(QGFError, match="pass --resume"):
            RolloutWriter(root, features())  # what a plain rerun hit before
        lines = []
        assert open_recording(root, resume=resume, episodes=2, say=lines.append) is False
        assert not root.exists()  # cleared: the run starts it afresh
        assert any("cleared to start afresh" in line for line in lines)
        if resume:
            assert any("Nothing to resume" in line for line in lines)
        RolloutWriter(root, features())  # and a new recording starts there
        release_lock(root)

    keep = tmp_path / "not-qgf"
    RolloutWriter(keep, features())
    release_lock(keep)
    (keep / "notes.txt").write_text("mine")  # something that is not a recording's: never cleared
    assert open_recording(keep, resume=True, episodes=1, say=lambda _line: None) is True
    assert (keep / "notes.txt").exists()
    assert check_consistency(keep).episodes == 0


def test_resume_says_that_episodes_are_appended(rec):
    from qgf_core.rollouts.recovery import open_recording, release_lock

    lines = []
    assert open_recording(rec, resume=True, episodes=4, say=lines.append) is True
    release_lock(rec)
    assert lines == [f"Resuming {rec}: 3 finished episode(s) kept; --episodes 4 appends 4 more (episodes 3-6), it is not a total."]


def test_record_under_a_regular_file_is_one_sentence(tmp_path):
    from qgf_core.errors import QGFError
    from qgf_core.rollouts.recovery import open_recording

    blocker = tmp_path / "data"
    blocker.write_text("not a folder")
    with pytest.raises(QGFError, match=r"sits under .*/data, which is a regular file, not a directory"):
        open_recording(blocker / "raw" / "run1", resume=False)


def _hold_lock(root: Path) -> subprocess.Popen:
    """Another process that holds `root`'s recording lock (as a live `qgf record` does) until killed."""
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import fcntl, os, time
        fd = os.open({str(root)!r}, os.O_RDONLY | os.O_DIRECTORY)
        fcntl.flock(fd, fcntl.LOCK_EX)
        print("locked", flush=True)
        time.sleep(60)
    """)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    return holder


def test_a_live_recording_is_never_touched(rec):
    """Another process holding the recording lock: recovery and the check leave everything alone."""
    from qgf_core.rollouts.recovery import check_consistency, recover_recording

    (rec / "meta" / "episodes" / "chunk-000" / "file-002.parquet").write_bytes(b"")  # looks torn
    holder = _hold_lock(rec)
    try:
        report = recover_recording(rec)
        assert report.busy and not report.dropped and not report.removed
        assert (rec / "meta" / "episodes" / "chunk-000" / "file-002.parquet").stat().st_size == 0
        assert check_consistency(rec).busy
    finally:
        holder.kill()
        holder.wait()
    report = recover_recording(rec)  # the holder died: now it is repaired
    assert [i for i, _ in report.dropped] == [2]


def test_a_lock_this_process_holds_is_kept_by_a_read(rec):
    """`qgf record` holds the lock; a read in the same process (open_dataset) must not release it."""
    from qgf_core.rollouts.dataset import open_dataset
    from qgf_core.rollouts.recovery import acquire_lock, holds_lock, is_busy, release_lock

    assert acquire_lock(rec) and holds_lock(rec)
    assert open_dataset(rec).num_episodes == 3
    assert holds_lock(rec)
    probe = subprocess.run([sys.executable, "-c", f"from qgf_core.rollouts.recovery import is_busy; print(is_busy({str(rec)!r}))"],
                           capture_output=True, text=True, timeout=600)
    assert probe.stdout.strip() == "True", probe.stderr  # another process sees the recording as live
    release_lock(rec)
    assert not holds_lock(rec) and not is_busy(rec)


def qgf(*args):
    from qgf_cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=True)


def test_label_list_reports_agreement_and_disagreement(rec):
    from qgf_core.rollouts.labels import read_labels

    result = qgf("label", rec, "--list")
    assert result.exit_code == 0, result.output
    assert "Consistent:" in result.output and "agree on 3 episode(s), 31 frames" in result.output

    tear_after_dataset_save(rec)
    (rec / "meta" / "episodes" / "chunk-000" / "file-003.parquet").write_bytes(b"")
    result = qgf("label", rec, "--list")  # reads a torn recording without a traceback, changes nothing
    assert result.exit_code == 1, result.output + repr(result.exception)  # issue 29 item 5: it printed "Fix: ... --repair" and exited 0
    assert "Inconsistent:" in result.output and "file-003.parquet is 0 bytes" in result.output
    assert "counts 4 episode(s), 3 are complete" in result.output
    assert f"qgf label {rec} --repair" in " ".join(result.output.split())
    assert (rec / "meta" / "episodes" / "chunk-000" / "file-003.parquet").exists()

    result = qgf("label", rec, "--repair")
    assert result.exit_code == 0, result.output
    assert "Dropped episode 3" in result.output and "Consistent:" in result.output
    assert_intact(rec)

    from qgf_core.rollouts.labels import Label, write_labels

    labels = read_labels(rec)
    labels[7] = Label(outcome="success", source="operator", set_at="2026-01-01T00:00:00+00:00")
    write_labels(rec, labels)
    result = qgf("label", rec, "--list")
    assert "Inconsistent:" in result.output and "labels episodes 7" in " ".join(result.output.split())
    assert result.exit_code == 1, result.output


def test_disk_full_while_saving_keeps_earlier_episodes(rec):
    """A real write failure from the kernel (the file-size limit, EFBIG) while lerobot saves episode 3:
    one sentence, episode 3 rolled back, episodes 0-2 readable without a resume."""
    script = textwrap.dedent(f"""
        import resource, signal, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        from test_record_recovery import features, frame
        from qgf_core.errors import QGFError
        from qgf_core.rollouts.dataset import RolloutWriter
        writer = RolloutWriter({str(rec)!r}, features(), resume=True)
        rng = __import__("numpy").random.default_rng(0)
        for i in range(150):  # incompressible images: a data file far above the limit
            f = frame(3, i)
            f["observation.images.body"] = rng.integers(0, 256, ({HW}, {HW}, 3), dtype="uint8")
            writer.add_frame(f)
        resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, resource.RLIM_INFINITY))
        try:
            writer.save_episode()
        except QGFError as exc:
            print("QGFError:", exc)
            sys.exit(3)
        print("saved")
    """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=1200)  # 20 s of CPU; minutes on a loaded machine
    assert run.returncode == 3, run.stdout + run.stderr
    message = run.stdout.strip().removeprefix("QGFError: ")
    assert "\n" not in message and "Could not save episode 3" in message and "--resume" in message
    assert "Traceback" not in run.stderr
    assert_intact(rec)


def test_disk_that_fills_while_recording_stops_with_one_sentence(tmp_path):
    """A real full disk (a 300 KB tmpfs; needs root to mount it, skipped otherwise): recording stops at
    the first failed write with one sentence, and every episode saved before stays readable."""
    from qgf_core.errors import QGFError
    from qgf_core.rollouts.dataset import RolloutWriter
    from qgf_core.rollouts.recovery import check_consistency, recover_recording, release_lock
    from qgf_core.rollouts.session import write_session

    mount = tmp_path / "small"
    mount.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mount)],
                                           capture_output=True).returncode != 0:
        pytest.skip("needs permission to mount a small tmpfs")
    try:
        root = mount / "base"
        writer = RolloutWriter(root, features())
        session = session_for(0)
        write_session(root, session)
        rng = np.random.default_rng(0)
        with pytest.raises(QGFError) as err:
            for e in range(100):
                for i in range(10):
                    f = frame(e, i)
                    f["observation.images.body"] = rng.integers(0, 256, (HW, HW, 3), dtype=np.uint8)  # incompressible
                    writer.add_frame(f)
                from qgf_core.rollouts.labels import set_label
                from qgf_core.rollouts.session import EpisodeRecord

                assert writer.save_episode() == e
                set_label(root, e, "timeout", "simulator")
                session.episodes.append(EpisodeRecord(episode_index=e, seed=5 + e, sim_outcome="timeout", steps=10))
                write_session(root, session)
        writer.discard_episode()  # what the recorder does with the episode in progress
        message = str(err.value)
        assert "no space is left on the disk" in message and "--resume" in message and "\n" not in message
        finished = len(session.episodes)
        assert finished >= 1
        release_lock(root)
        recover_recording(root)  # a failure in the label / session write leaves one saved, unreported episode
        check = check_consistency(root)
        assert check.ok and check.episodes == finished, check.problems
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")
        assert ds.num_episodes == finished and len(ds) == 10 * finished
        assert float(ds[len(ds) - 1]["observation.state"][0]) == 100 * (finished - 1) + 9
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)


def test_align_refuses_a_torn_or_live_recording_and_touches_nothing(rec, tmp_path):
    """`qgf align` reads recordings: a torn one is refused with the repair command, a live one with a wait."""
    from qgf_core.chunks.align import align
    from qgf_core.errors import QGFError

    tear_after_dataset_save(rec)
    meta = rec / "meta" / "episodes" / "chunk-000" / "file-003.parquet"
    meta.write_bytes(b"")
    with pytest.raises(QGFError, match=r"interrupted while saving an episode .*qgf label .* --repair` rolls it back to its 3 complete"):
        align([rec], tmp_path / "chunks.h5")
    assert meta.stat().st_size == 0 and not (tmp_path / "chunks.h5").exists()

    holder = _hold_lock(rec)
    try:
        with pytest.raises(QGFError, match=r"is being recorded right now; align it once `qgf record` has finished"):
            align([rec], tmp_path / "chunks.h5")
    finally:
        holder.kill()
        holder.wait()


def test_episode_metadata_cache_reads_what_lerobot_reads(rec):
    """The writer's reopen reads only new or rewritten metadata files, and gives lerobot's own table."""
    import pyarrow.parquet as pq
    from lerobot.datasets.io_utils import load_episodes

    from qgf_core.rollouts.dataset import EpisodeMetadataCache

    cache = EpisodeMetadataCache()
    first = cache(rec)
    expected = load_episodes(rec)
    assert len(first) == len(LENGTHS) and first.features == expected.features
    assert first.to_list() == expected.to_list()
    files = sorted((rec / "meta" / "episodes").glob("*/*.parquet"))
    assert len(files) == len(LENGTHS)  # one file per saved episode (what makes the cache pay)
    # A rollback rewrites the last file: it is read again, the others are not.
    last = pq.read_table(files[-1])
    pq.write_table(last.set_column(last.schema.get_field_index("length"), "length", [[999]]), files[-1])
    read = []
    real_read = pq.read_table
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pq, "read_table", lambda path, **kw: read.append(Path(path)) or real_read(path, **kw))
        again = cache(rec)
    assert read == [files[-1]]
    assert again["length"] == [*LENGTHS[:-1], 999] == load_episodes(rec)["length"]
