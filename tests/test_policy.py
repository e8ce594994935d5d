"""The frozen-SmolVLA policy layer on a tiny, offline-built SmolVLA (real lerobot classes)."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from qgf_core.errors import QGFError

REPO = Path(__file__).resolve().parents[1]


def _batch(policy, obs, n=2):
    import numpy as np

    rng = np.random.default_rng(1)
    many = [obs] + [
        {**{k: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for k in policy.camera_keys},
         "observation.state": rng.normal(size=8).astype(np.float32)}
        for _ in range(n - 1)
    ]
    return policy.batch_from_observations(many)


def test_policy_layer_import_is_light():
    code = "import sys, qgf_core.policy, qgf_core.guidance; print(sorted(m for m in ('torch', 'lerobot', 'mujoco') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert out.stdout.strip() == "[]"


def test_builds_offline_without_machine_paths(tiny_policy_dir):
    assert os.environ["HF_HUB_OFFLINE"] == "1"
    names = {p.name for p in tiny_policy_dir.iterdir()}
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json", "tiny_vlm"} <= names
    assert any(n.startswith("policy_preprocessor_step_") and n.endswith("normalizer_processor.safetensors") for n in names)
    cfg = json.loads((tiny_policy_dir / "config.json").read_text())
    assert cfg["type"] == "smolvla" and cfg["vlm_model_name"] == "tiny_vlm"
    for f in tiny_policy_dir.rglob("*.json"):
        text = f.read_text()
        for forbidden in (str(tiny_policy_dir.parent), "/tmp", str(REPO), os.path.expanduser("~")):
            assert forbidden not in text, f"{f} contains the machine path {forbidden}"


def test_frozen_attributes(tiny_policy):
    p = tiny_policy
    assert p.camera_keys == ["observation.images.body", "observation.images.wrist"]
    assert (p.state_dim, p.action_dim, p.chunk_size, p.num_steps) == (8, 8, 50, 10)
    assert p.token_shape == (128, 64) and p.token_form == "connector-unscaled"
    assert not p.policy.training
    assert all(not q.requires_grad for q in p.policy.parameters())
    assert len(p.identity["fingerprint"]) == 16 and p.identity["name"] == "tiny_smolvla"


def test_round_trip_from_another_directory_gives_identical_chunks(tiny_policy_dir, tiny_policy, tiny_observation, tmp_path, monkeypatch):
    import torch

    from qgf_core.policy.loading import load_policy, policy_identity

    moved = tmp_path / "elsewhere" / "copy"
    shutil.copytree(tiny_policy_dir, moved)
    monkeypatch.chdir(tmp_path)
    other = load_policy(moved, device="cpu")
    noise = tiny_policy.make_noise(2, torch.Generator().manual_seed(3))
    a = tiny_policy.predict_chunk(_batch(tiny_policy, tiny_observation), noise=noise)
    b = other.predict_chunk(_batch(other, tiny_observation), noise=noise)
    assert torch.equal(a.chunk, b.chunk) and torch.equal(a.tokens, b.tokens)
    assert policy_identity(moved)["fingerprint"] == tiny_policy.identity["fingerprint"]
    # The checkpoint also works without its own VLM copy: the packaged tiny VLM has the default sizes.
    shutil.rmtree(moved / "tiny_vlm")
    third = load_policy(moved, device="cpu")
    c = third.predict_chunk(_batch(third, tiny_observation), noise=noise)
    assert torch.equal(a.chunk, c.chunk)


def test_saved_weights_equal_in_memory_model(tiny_policy, tiny_observation):
    import torch

    from qgf_core.policy.frozen import FrozenPolicy

    from qgf_core.policy.tiny import make_tiny_smolvla

    fresh = FrozenPolicy(*make_tiny_smolvla(seed=0), device="cpu")
    noise = tiny_policy.make_noise(1, torch.Generator().manual_seed(0))
    a = tiny_policy.predict_chunk(tiny_policy.batch_from_observations(tiny_observation), noise=noise)
    b = fresh.predict_chunk(fresh.batch_from_observations(tiny_observation), noise=noise)
    assert torch.equal(a.chunk, b.chunk)


def test_chunk_and_token_shapes_and_same_pass_capture(tiny_policy, tiny_observation):
    import torch

    batch = _batch(tiny_policy, tiny_observation, n=3)
    out = tiny_policy.predict_chunk(batch, noise=tiny_policy.make_noise(3, torch.Generator().manual_seed(0)))
    assert out.chunk.shape == (3, 50, 8) and out.state.shape == (3, 8)
    assert out.tokens.shape == (3, 128, 64) and out.noise.shape == (3, 50, 32)
    assert out.diagnostics is None
    assert torch.equal(out.tokens, tiny_policy.visual_tokens(batch))
    # Token form: the prefix holds the same tokens times sqrt(D) (connector output before scaling).
    model = tiny_policy.policy.model
    images, masks = tiny_policy.policy.prepare_images(batch)
    with torch.no_grad():
        embs, _, _ = model.embed_prefix(images, masks, batch["observation.language.tokens"],
                                        batch["observation.language.attention_mask"], tiny_policy.policy.prepare_state(batch))
    torch.testing.assert_close(embs[:, :128], out.tokens * math.sqrt(64))


def test_noise_of_action_dim_is_zero_padded(tiny_policy, tiny_observation):
    import torch

    batch = tiny_policy.batch_from_observations(tiny_observation)
    noise = torch.randn(1, 50, 8, generator=torch.Generator().manual_seed(0))
    a = tiny_policy.predict_chunk(batch, noise=noise)
    b = tiny_policy.predict_chunk(batch, noise=torch.nn.functional.pad(noise, (0, 24)))
    assert torch.equal(a.chunk, b.chunk)
    with pytest.raises(ValueError):
        tiny_policy.predict_chunk(batch, noise=torch.randn(1, 50, 5))


def test_normalization_uses_the_policy_statistics_and_inverts():
    import torch

    from qgf_core.policy.frozen import FrozenPolicy

    from qgf_core.policy.tiny import make_tiny_smolvla

    stats = {
        "observation.state": {"mean": np.arange(8, dtype=np.float32), "std": np.full(8, 2.0, np.float32)},
        "action": {"mean": np.linspace(-1, 1, 8).astype(np.float32), "std": np.array([0.5] * 7 + [1e-5], np.float32)},
    }
    fp = FrozenPolicy(*make_tiny_smolvla(dataset_stats=stats, seed=1), device="cpu")
    state = np.arange(8, dtype=np.float32) + 4.0
    obs = {k: np.zeros((64, 64, 3), np.uint8) for k in fp.camera_keys} | {"observation.state": state}
    batch = fp.batch_from_observations(obs)
    torch.testing.assert_close(batch["observation.state"][0], torch.full((8,), 2.0))
    torch.testing.assert_close(fp.normalize_state(state), batch["observation.state"][0])
    out = fp.predict_chunk(batch, noise=fp.make_noise(1, torch.Generator().manual_seed(0)))
    robot = fp.unnormalize_actions(out.chunk)
    assert robot.shape == (1, 50, 8)
    torch.testing.assert_close(fp.normalize_actions(robot), out.chunk, rtol=1e-5, atol=1e-5)
    # std clamped from below at 1e-2 (the near-constant channel would otherwise blow up).
    torch.testing.assert_close(robot[..., 7], out.chunk[..., 7] * 1e-2 + 1.0)


def test_bad_observations_get_one_sentence(tiny_policy, tiny_observation):
    bad = dict(tiny_observation)
    bad["observation.images.wrist"] = bad["observation.images.wrist"].astype(np.float32) / 255
    with pytest.raises(QGFError, match="observation.images.wrist.*uint8"):
        tiny_policy.batch_from_observations(bad)
    missing = {k: v for k, v in tiny_observation.items() if k != "observation.images.body"}
    with pytest.raises(QGFError, match="observation.images.body"):
        tiny_policy.batch_from_observations(missing)
    with pytest.raises(QGFError, match="expects 8"):
        tiny_policy.batch_from_observations({**tiny_observation, "observation.state": np.zeros(3)})


def test_missing_path_unknown_hub_id_and_no_shipped_policy(tmp_path):
    from qgf_core.policy.loading import load_policy
    from qgf_core.policy.loading import shipped_policy_dir

    with pytest.raises(QGFError, match="does not exist") as e:
        load_policy(tmp_path / "no_such_policy", device="cpu")
    assert "\n" not in str(e.value)
    with pytest.raises(QGFError, match="hub") as e:
        load_policy("nobody-qgf-test/no-such-policy", device="cpu")
    assert "\n" not in str(e.value) and "no-such-policy" in str(e.value)
    (tmp_path / "empty").mkdir()
    with pytest.raises(QGFError, match="config.json"):
        load_policy(tmp_path / "empty", device="cpu")
    if not (shipped_policy_dir() / "config.json").is_file():
        with pytest.raises(QGFError, match="No shipped base policy"):
            load_policy(None, device="cpu")


def test_shipped_tiny_vlm_matches_the_code_that_makes_it(tmp_path):
    from qgf_core.policy.tiny import packaged_tiny_vlm_dir, regenerate_packaged_assets

    fresh = regenerate_packaged_assets(tmp_path / "tiny_vlm")
    shipped = packaged_tiny_vlm_dir()
    names = sorted(p.name for p in fresh.iterdir())
    assert names == sorted(p.name for p in shipped.iterdir())
    for name in names:
        assert (fresh / name).read_bytes() == (shipped / name).read_bytes(), name
