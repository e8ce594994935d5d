"""`qgf align`: tiny real LeRobotDatasets -> the HDF5 chunk store, checked against the data contract."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from qgf_core.chunks.schema import TRAIN, VAL
from qgf_core.errors import QGFError, SchemaMismatch
from recording_factory import ACTION_MEAN, ACTION_STD, STATE_MEAN, STATE_STD, make_recording, stats_policy_dir, wrist_value

# (length, outcome) per episode; replan 25 makes consecutive chunks overlap (chunk size 50).
EPISODES = [(120, "success"), (80, "failure"), (100, "timeout"), (60, "success")]
# Worked out by hand from the paper's rule: a chunk at frame f is terminal iff f + 49 >= last frame.
EXPECTED = {
    0: ([0, 25, 50, 75, 100], [0, 0, 0, 1, 1], [0, 0, 0, 1, 1]),  # success, last frame 119
    1: ([0, 25, 50, 75], [0, 0, 1, 1], [0, 0, 0, 0]),  # failure, last frame 79
    2: ([0, 25, 50, 75], [0, 0, 1, 1], [0, 0, 0, 0]),  # timeout, last frame 99
    3: ([0, 25, 50], [0, 1, 1], [0, 1, 1]),  # success, last frame 59
}


@pytest.fixture(scope="session")
def policy(tmp_path_factory):
    from qgf_core.policy.loading import load_policy

    return load_policy(stats_policy_dir(tmp_path_factory.getbasetemp()), device="cpu")


@pytest.fixture(scope="module")
def raw(tmp_path_factory, policy):
    root = tmp_path_factory.mktemp("raw")
    make_recording(root / "session_a", EPISODES, policy=policy.identity, replan_every=25)
    return root


@pytest.fixture(scope="module")
def store(raw, tmp_path_factory):
    from qgf_core.chunks.align import align

    out = tmp_path_factory.mktemp("chunks") / "chunks.h5"
    summary = align([raw], out, seed=3)  # the policy comes from qgf_session.json
    return summary


def _episode_chunks(f, e):
    rows = np.flatnonzero(f["chunks/episode"][:] == e)
    frames = f["chunks/frame"][:][rows]
    return rows, f["frames/frame_index"][:][frames]


def test_chunk_count_equals_chunk_producing_frames(store, raw):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/session_a", root=raw / "session_a")
    produced = int((np.asarray(ds.hf_dataset.with_format("numpy")["chunk.produced"]) > 0.5).sum())
    with h5py.File(store.out) as f:
        assert f["chunks/frame"].shape[0] == produced == sum(len(v[0]) for v in EXPECTED.values())
        assert f["frames/state"].shape[0] == produced  # each chunk frame stored once
        assert f.attrs["chunk_source"] == "sampler"
    assert store.table.chunks == produced


def test_rewards_terminal_flags_success_failure_timeout_overlapping(store):
    with h5py.File(store.out) as f:
        assert [o.decode() for o in f["episodes/outcome"][:]] == [o for _, o in EPISODES]
        for e, (frames, terminal, reward) in EXPECTED.items():
            rows, frame_index = _episode_chunks(f, e)
            assert frame_index.tolist() == frames
            assert f["chunks/terminal"][:][rows].tolist() == terminal, f"episode {e}"
            assert f["chunks/reward"][:][rows].tolist() == reward, f"episode {e}"
    assert store.forced_terminal == 0


def test_next_observation_links(store):
    with h5py.File(store.out) as f:
        nxt, frame, term = f["chunks/next_frame"][:], f["chunks/frame"][:], f["chunks/terminal"][:]
        ep_of_frame, index = f["frames/episode"][:], f["frames/frame_index"][:]
        assert (nxt[term == 1] == -1).all()
        live = np.flatnonzero(term == 0)
        assert live.size > 0
        assert (ep_of_frame[nxt[live]] == ep_of_frame[frame[live]]).all()  # never into another episode
        assert (index[nxt[live]] == index[frame[live]] + 25).all()  # the next point where a chunk was produced


def test_values_are_normalized_with_the_policy_statistics(store):
    with h5py.File(store.out) as f:
        e, i = f["frames/episode"][:], f["frames/frame_index"][:]
        raw_state = 100.0 * e + i
        np.testing.assert_allclose(f["frames/state"][:, 0], (raw_state - STATE_MEAN) / STATE_STD, rtol=1e-6)
        # The sampler's chunk is already normalized: stored exactly as recorded.
        chunk_frame = f["chunks/frame"][:]
        np.testing.assert_array_equal(f["chunks/actions"][:, 7, 3], 1000.0 * e[chunk_frame] + i[chunk_frame])
        wrist = f["frames/images/wrist"]
        assert wrist.dtype == np.uint8 and wrist.compression == "gzip" and wrist.chunks[0] == 1
        assert [int(v) for v in wrist[:, 0, 0, 0]] == [wrist_value(a, b) for a, b in zip(e, i)]
        assert f["frames/images/body"].shape[1:] == (16, 16, 3)


def test_split_is_by_episode_stored_and_reproducible(store, raw, tmp_path):
    from qgf_core.chunks.align import align

    with h5py.File(store.out) as f:
        ep_split = f["episodes/split"][:]
        assert (f["chunks/split"][:] == ep_split[f["chunks/episode"][:]]).all()
        assert int((ep_split == VAL).sum()) == 1  # default: 10% of 4 episodes, at least 1
        assert int(f.attrs["split_seed"]) == 3
    again = align([raw], tmp_path / "again.h5", seed=3, val_episodes=2)
    other = align([raw], tmp_path / "again2.h5", seed=3, val_episodes=2)
    with h5py.File(again.out) as a, h5py.File(other.out) as b:
        assert int((a["episodes/split"][:] == VAL).sum()) == 2
        np.testing.assert_array_equal(a["episodes/split"][:], b["episodes/split"][:])
        np.testing.assert_array_equal(a["chunks/split"][:], b["chunks/split"][:])


def test_split_function_reproducible_stratified_and_seed_dependent():
    from qgf_core.chunks.align import EpisodePlan, split_episodes

    def plans():
        return [EpisodePlan(Path(f"d{e % 3}"), e, "success" if e % 2 else "failure", 10, np.arange(1), "sampler") for e in range(40)]

    splits = []
    for seed in (0, 0, 1):
        p = plans()
        split_episodes(p, None, seed)
        splits.append([x.split for x in p])
        val = [x for x in p if x.split == VAL]
        assert len(val) == 4 and {x.outcome for x in val} == {"success", "failure"}
    assert splits[0] == splits[1] and splits[0] != splits[2]
    with pytest.raises(QGFError, match="leaves no training episodes"):
        split_episodes(plans(), 40, 0)


def test_repeated_scenes_stay_on_one_side_of_the_split():
    from qgf_core.chunks.align import EpisodePlan, split_episodes

    # 40 episodes, 4 per scene (scene seed = e // 4), as `qgf record --scene-repeats 4` makes them
    plans = [EpisodePlan(Path("d"), e, "success" if e % 3 else "failure", 10, np.arange(1), "sampler", scene=e // 4) for e in range(40)]
    split_episodes(plans, 8, 0)
    for scene in range(10):
        assert len({p.split for p in plans if p.scene == scene}) == 1, scene
    assert sum(p.split == VAL for p in plans) == 8


def test_table_one(store):
    t = store.table
    assert (t.episodes, t.successes, t.failures, t.timeouts) == (4, 2, 2, 1)
    assert t.train_episodes + t.val_episodes == 4 and t.train_chunks + t.val_chunks == t.chunks == 16
    assert t.train_positive + t.val_positive == 4
    rows = dict(t.table_rows())
    assert rows["Aligned chunks"] == "16" and rows["Episodes (success/failure)"] == "4 (2/2, 1 timeout)"


def test_plain_lerobot_record_dataset_rebuilds_chunks_from_actions(tmp_path, policy):
    from qgf_core.chunks.align import align

    raw = make_recording(tmp_path / "plain", [(70, "success"), (40, "failure")], policy=None, sampler=False, session=False)
    with pytest.raises(QGFError, match="pass --policy"):
        align([raw], tmp_path / "c.h5")
    summary = align([raw], tmp_path / "c.h5", policy=policy, val_episodes=1, replan_every=30)
    with h5py.File(summary.out) as f:
        assert f.attrs["chunk_source"] == "rebuilt-from-actions"
        assert f["frames/frame_index"][:].tolist() == [0, 30, 60, 0, 30]
        a = f["chunks/actions"][:]
        # chunk at frame 30 of episode 0 = executed actions 30..79, the last one (frame 69) repeated past the end
        executed = np.minimum(np.arange(30, 80), 69) + 0.5
        np.testing.assert_allclose(a[1, :, 0], (executed - ACTION_MEAN) / ACTION_STD, rtol=1e-6)
        assert f["chunks/terminal"][:].tolist() == [0, 1, 1, 1, 1]  # 40 frames: the chunk at 0 already reaches the end
        assert f["chunks/reward"][:].tolist() == [0, 1, 1, 0, 0]


def test_video_dataset_reads_the_same_frames_as_lerobot(tmp_path, policy):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from qgf_core.chunks.align import align

    raw = make_recording(tmp_path / "video", [(30, "success"), (20, "failure")], policy=policy.identity,
                         replan_every=10, use_videos=True, hw=(64, 64))
    summary = align([raw], tmp_path / "v.h5", val_episodes=1)
    ds = LeRobotDataset("local/video", root=raw, return_uint8=True, video_backend="pyav")
    with h5py.File(summary.out) as f:
        e, i = f["frames/episode"][:], f["frames/frame_index"][:]
        assert f["frames/images/wrist"].shape == (5, 64, 64, 3)
        for row in (0, 2, 4):
            item = ds[int(ds.meta.episodes[int(e[row])]["dataset_from_index"] + i[row])]
            for cam in ("body", "wrist"):
                expected = item[f"observation.images.{cam}"].permute(1, 2, 0).numpy()
                np.testing.assert_array_equal(f[f"frames/images/{cam}"][row], expected)


def test_unlabelled_episodes_refused_by_name_or_skipped(tmp_path, policy):
    from qgf_core.chunks.align import align

    raw = make_recording(tmp_path / "partly", [(30, "success"), (30, None), (30, "failure")], policy=policy.identity)
    out = tmp_path / "chunks.h5"
    out.write_bytes(b"earlier work")
    with pytest.raises(QGFError, match=r"partly: episode\(s\) 1 have no outcome label.*--skip-unlabelled"):
        align([raw], out)
    assert out.read_bytes() == b"earlier work"  # a failed run never destroys the previous file
    summary = align([raw], out, skip_unlabelled=True)
    assert summary.skipped_unlabelled == ["partly episode 1"]
    assert summary.table.episodes == 2
    assert [p.name for p in tmp_path.iterdir() if p.suffix == ".tmp"] == []


def test_recording_policy_mismatch_is_refused(tmp_path, policy):
    from qgf_core.chunks.align import align

    other = dict(policy.identity, fingerprint="ffffffffffffffff", name="someone-else")
    raw = make_recording(tmp_path / "foreign", [(30, "success"), (30, "failure")], policy=other)
    with pytest.raises(QGFError, match="recorded with policy 'someone-else'"):
        align([raw], tmp_path / "c.h5", policy=policy)


def test_corrupt_or_foreign_files_give_one_clear_error(tmp_path, store):
    from qgf_core.chunks.store import open_store

    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not an hdf5 file at all")
    with pytest.raises(SchemaMismatch, match="not a readable HDF5 file"):
        open_store(garbage)
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["data"] = np.zeros(3)
    with pytest.raises(SchemaMismatch, match="not a qgf chunk store"):
        open_store(foreign)
    newer = tmp_path / "newer.h5"
    shutil.copy(store.out, newer)
    with h5py.File(newer, "r+") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(SchemaMismatch, match="schema version 99.*re-run `qgf align`"):
        open_store(newer)
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(Path(store.out).read_bytes()[:2048])
    with pytest.raises(SchemaMismatch):
        open_store(truncated)
    with pytest.raises(QGFError, match="does not exist"):
        open_store(tmp_path / "missing.h5")


def test_cli_error_is_one_red_line(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"garbage")
    result = subprocess.run([sys.executable, "-m", "qgf_cli", "extract", str(bad)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    lines = [l for l in result.stderr.strip().splitlines() if l.strip()]
    assert "Traceback" not in result.stderr and lines[0].startswith("Error:") and "bad.h5" in result.stderr


def test_store_reader_transitions(store):
    from qgf_core.chunks.store import open_store

    with open_store(store.out) as s:
        train, val = s.transitions(TRAIN), s.transitions(VAL)
        assert train["actions"].shape[1:] == (50, 8) and len(train["reward"]) + len(val["reward"]) == s.num_chunks
        assert sorted(np.concatenate([train["chunk"], val["chunk"]]).tolist()) == list(range(s.num_chunks))
        np.testing.assert_array_equal(train["actions"], s.f["chunks/actions"][:][train["chunk"]])
        live = train["next_frame"] >= 0
        assert (train["terminal"][~live] == 1).all() and (train["terminal"][live] == 0).all()
        assert s.states().shape == (s.num_frames, 8) and s.states().dtype == np.float32


def test_last_chunk_is_terminal_even_when_its_window_ends_early():
    from qgf_core.chunks.align import chunk_transitions

    # chunks at 0 and 50 in a 120-frame episode: the one at 50 covers 50..99, but nothing follows it
    reward, terminal, nxt, forced = chunk_transitions(np.array([0, 50]), 120, success=True)
    assert terminal.tolist() == [0, 1] and nxt.tolist() == [1, -1] and reward.tolist() == [0, 1] and forced == 1
    # the window's edge: a chunk at 50 covers frames 50..99 exactly (last frame 99 inside, 100 outside)
    assert chunk_transitions(np.array([50, 60]), 100, success=True)[1].tolist() == [1, 1]
    assert chunk_transitions(np.array([50, 60]), 101, success=True)[1].tolist() == [0, 1]
    reward, terminal, nxt, forced = chunk_transitions(np.array([0, 25, 50, 75]), 100, success=False)
    assert terminal.tolist() == [0, 0, 1, 1] and nxt.tolist() == [1, 2, -1, -1] and reward.sum() == 0 and forced == 0


def test_cli_align_prints_table_one(raw, tmp_path):
    from typer.testing import CliRunner

    from qgf_cli.main import app

    out = tmp_path / "cli.h5"
    result = CliRunner().invoke(app, ["align", str(raw), "--out", str(out), "--val-episodes", "1", "--seed", "5"])
    assert result.exit_code == 0, result.output + repr(result.exception)
    for item in ("Episodes (success/failure)", "Aligned chunks", "Train/validation episodes", "Train/validation chunks",
                 "Positive-reward chunks"):
        assert item in result.output
    assert "4 (2/2, 1 timeout)" in result.output
    with h5py.File(out) as f:
        assert int(f.attrs["split_seed"]) == 5 and f["chunks/frame"].shape[0] == 16


def test_recorded_policy_missing_on_this_machine_names_it(tmp_path, policy):
    from qgf_core.chunks.align import align

    moved = dict(policy.identity, path=str(tmp_path / "gone" / "smolvla"))
    raw = make_recording(tmp_path / "elsewhere", [(30, "success"), (30, "failure")], policy=moved)
    with pytest.raises(QGFError, match=r"gone/smolvla does not exist.*recorded with policy 'tiny_stats_smolvla'; pass --policy"):
        align([raw], tmp_path / "c.h5")
    assert align([raw], tmp_path / "c.h5", policy=policy).table.episodes == 2  # same fingerprint: accepted


def test_store_has_ordinary_permissions_and_old_temp_files_are_cleaned(raw, tmp_path):
    import os
    import time

    from qgf_core.chunks.align import align

    out = tmp_path / "chunks.h5"
    killed = tmp_path / ".chunks.h5.k1ll3d.tmp"  # what a killed align leaves behind
    killed.write_bytes(b"half a store")
    os.utime(killed, (time.time() - 3600, time.time() - 3600))
    fresh = tmp_path / ".chunks.h5.running.tmp"  # seconds old: may be another align's file in progress
    fresh.write_bytes(b"")
    other = tmp_path / ".other.h5.k1ll3d.tmp"
    other.write_bytes(b"")
    os.utime(other, (time.time() - 3600, time.time() - 3600))
    summary = align([raw], out, val_episodes=1)
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(out).st_mode & 0o777 == 0o666 & ~umask  # like any file this process creates, not mkstemp's 0600
    assert summary.removed_temps == [killed] and not killed.exists()
    assert fresh.exists() and other.exists()  # too young to be a leftover; another target's file


def test_store_open_for_writing_elsewhere_is_not_replaced(raw, store, tmp_path):
    from qgf_core.chunks.align import align

    out = tmp_path / "busy.h5"
    shutil.copy(store.out, out)
    inode = out.stat().st_ino
    holder = subprocess.Popen(  # e.g. a `qgf extract` still writing tokens into it
        [sys.executable, "-c", f"import h5py, sys, time; f = h5py.File({str(out)!r}, 'r+'); print('open', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "open"
        with pytest.raises(QGFError, match="open in another process"):
            align([raw], out, seed=3)
    finally:
        holder.kill()
        holder.wait()
    assert out.stat().st_ino == inode and [p.name for p in tmp_path.iterdir()] == ["busy.h5"]  # not replaced, no temp left
