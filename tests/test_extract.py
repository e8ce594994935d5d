"""`qgf extract`: frozen visual tokens per stored frame, same z as online sampling, resumable, policy-checked."""

from __future__ import annotations

import copy

import h5py
import numpy as np
import pytest
import torch

from qgf_core.errors import QGFError
from recording_factory import make_recording, stats_policy_dir

EPISODES = [(60, "success"), (40, "failure"), (50, "timeout")]  # replan 10 -> 6 + 4 + 5 = 15 frames


@pytest.fixture(scope="session")
def policy(tmp_path_factory):
    from qgf_core.policy.loading import load_policy

    torch.set_num_threads(1)
    return load_policy(stats_policy_dir(tmp_path_factory.getbasetemp()), device="cpu")


@pytest.fixture(scope="module")
def raw(tmp_path_factory, policy):
    # 64 x 64 images: the tiny policy's own input size, so no resize hides a mismatch.
    return make_recording(tmp_path_factory.mktemp("raw") / "session_x", EPISODES, policy=policy.identity,
                          replan_every=10, hw=(64, 64))


@pytest.fixture
def store_path(raw, tmp_path):
    from qgf_core.chunks.align import align

    return align([raw], tmp_path / "chunks.h5", val_episodes=1).out


def test_tokens_equal_what_the_policy_computes_online(store_path, raw, policy):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from qgf_core.chunks.extract import extract

    summary = extract(store_path, policy, batch_size=4)
    assert summary.computed == summary.frames == 15 and summary.complete
    ds = LeRobotDataset("local/session_x", root=raw, return_uint8=True)
    with h5py.File(store_path) as f:
        tokens = f["tokens"]
        assert tokens.dtype == np.float16 and tokens.shape == (15, *policy.token_shape)
        assert f["tokens_done"][:].all()
        assert tokens.attrs["token_form"] == "connector-unscaled"
        assert '"fingerprint": "%s"' % policy.identity["fingerprint"] in tokens.attrs["policy"]
        e, i = f["frames/episode"][:], f["frames/frame_index"][:]
        for row in (0, 7, 14):
            # The online path: the raw recorded observation through the policy's sampler, as serving does.
            item = ds[int(ds.meta.episodes[int(e[row])]["dataset_from_index"] + i[row])]
            # lerobot gives PNG-stored frames as float [0, 1]; the robot gives uint8, exactly these values.
            obs = {k: (item[k] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy() for k in policy.camera_keys}
            obs["observation.state"] = item["observation.state"].numpy()
            online = policy.predict_chunk(policy.batch_from_observations(obs), generator=torch.Generator().manual_seed(0)).tokens[0]
            stored = torch.from_numpy(tokens[row].astype(np.float32))
            torch.testing.assert_close(stored, online.float(), rtol=1e-3, atol=1e-3)  # float16 rounding
            assert not torch.equal(stored, torch.from_numpy(tokens[(row + 1) % 15].astype(np.float32)))


def test_resume_does_only_what_is_missing(store_path, policy):
    from qgf_core.chunks.extract import extract

    first = extract(store_path, policy, batch_size=4, max_frames=6)  # an interrupted run
    assert (first.computed, first.already_done) == (6, 0)
    with h5py.File(store_path) as f:
        assert f["tokens_done"][:].tolist() == [1] * 6 + [0] * 9
        partial = f["tokens"][:6]
    second = extract(store_path, policy, batch_size=4)
    assert (second.already_done, second.computed) == (6, 9) and second.complete
    third = extract(store_path, policy, batch_size=4)
    assert third.computed == 0 and third.complete
    with h5py.File(store_path) as f:
        np.testing.assert_array_equal(f["tokens"][:6], partial)  # finished work untouched


def test_interrupted_run_keeps_finished_batches(store_path, policy):
    from qgf_core.chunks.extract import extract
    from qgf_core.chunks.store import open_store

    flaky = copy.copy(policy)
    calls = {"n": 0}

    def visual_tokens(batch):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # Ctrl-C in the middle of the third batch
        return policy.visual_tokens(batch)

    flaky.visual_tokens = visual_tokens
    with pytest.raises(KeyboardInterrupt):
        extract(store_path, flaky, batch_size=4)
    with open_store(store_path) as s:  # the file still opens, with both finished batches
        assert int(s.tokens_done().sum()) == 8
    rest = extract(store_path, policy, batch_size=4)
    assert (rest.already_done, rest.computed) == (8, 7)


def test_another_policy_is_refused(store_path, policy):
    from qgf_core.chunks.extract import extract

    other = copy.copy(policy)
    other.identity = dict(policy.identity, name="other-smolvla", fingerprint="fedcba9876543210")
    with pytest.raises(QGFError, match="aligned with policy .* but --policy is 'other-smolvla'"):
        extract(store_path, other)
    extract(store_path, policy, batch_size=8, max_frames=8)
    # Tokens made by one policy are never topped up by another, even if the store were relabelled.
    with h5py.File(store_path, "r+") as f:
        f.attrs["policy"] = f"{{\"name\": \"other-smolvla\", \"fingerprint\": \"fedcba9876543210\"}}"
    with pytest.raises(QGFError, match="already holds tokens from policy"):
        extract(store_path, other)


def test_policy_defaults_to_the_one_recorded_in_the_store(store_path, policy):
    from qgf_core.chunks.extract import extract

    summary = extract(store_path, None, batch_size=8, device="cpu", max_frames=2)
    assert summary.computed == 2


def test_foreign_file_is_refused(tmp_path, policy):
    from qgf_core.chunks.extract import extract
    from qgf_core.errors import SchemaMismatch

    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = np.zeros(2)
    with pytest.raises(SchemaMismatch, match="not a qgf chunk store"):
        extract(foreign, policy)


def test_realign_keeps_the_tokens_of_unchanged_frames(raw, policy, tmp_path):
    from typer.testing import CliRunner

    from qgf_cli.main import app
    from qgf_core.chunks.align import align
    from qgf_core.chunks.extract import extract

    out = tmp_path / "chunks.h5"
    align([raw], out, val_episodes=1)
    extract(out, policy, batch_size=8, max_frames=10)  # 10 of the 15 frames
    with h5py.File(out) as f:
        before = {(int(e), int(i)): f["tokens"][r] for r, (e, i, d) in
                  enumerate(zip(f["frames/episode"][:], f["frames/frame_index"][:], f["tokens_done"][:])) if d}
    # A second dataset joins: the first one's frames are unchanged, the new ones have no tokens yet.
    make_recording(tmp_path / "more" / "session_y", [(30, "success")], policy=policy.identity, replan_every=10, hw=(64, 64))
    result = CliRunner().invoke(app, ["align", str(raw), str(tmp_path / "more"), "--out", str(out), "--val-episodes", "1"])
    assert result.exit_code == 0, result.output + repr(result.exception)
    said = " ".join(result.output.split())  # rich wraps long lines
    assert "Kept the visual tokens of 10 unchanged frames" in said and "(8 frames still need tokens)" in said, said
    with h5py.File(out) as f:
        names = [n.decode() for n in f["episodes/dataset"][:]]
        done = f["tokens_done"][:]
        assert int(done.sum()) == 10 and f["tokens"].attrs["token_form"] == "connector-unscaled"
        for r in np.flatnonzero(done):
            episode = int(f["frames/episode"][r])
            assert names[episode] == "session_x"
            np.testing.assert_array_equal(f["tokens"][r], before[(episode, int(f["frames/frame_index"][r]))])
    rest = extract(out, policy, batch_size=8)
    assert (rest.already_done, rest.computed) == (10, 8) and rest.complete


def test_realign_with_another_policy_says_the_tokens_are_dropped(raw, store_path, policy):
    from qgf_core.chunks.align import align
    from qgf_core.chunks.extract import extract

    extract(store_path, policy, batch_size=8, max_frames=4)
    with h5py.File(store_path, "r+") as f:  # as if another policy had made them
        f["tokens"].attrs["policy"] = '{"name": "other-smolvla", "fingerprint": "fedcba9876543210"}'
    summary = align([raw], store_path, val_episodes=1)
    assert summary.tokens_kept == 0 and "other-smolvla" in summary.tokens_note
    with h5py.File(store_path) as f:
        assert "tokens" not in f
