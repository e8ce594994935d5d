"""The built-in simulator: determinism, cameras, outcomes driven through the state, expert, distractor."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from qgf_core.errors import QGFError  # noqa: E402
from qgf_core.sim import GYM_ID
from qgf_core.sim.configuration_sim import TASK, SimConfig  # noqa: E402

SMALL = 32  # image size for tests that do not look at pixels


@pytest.fixture(scope="module")
def env():
    from qgf_core.sim.env import BottleToBoxEnv

    env = BottleToBoxEnv(SimConfig(image_size=SMALL))
    yield env
    env.close()


def hold(env, gripper: float = 0.0) -> np.ndarray:
    """An action that keeps the arm where it is."""
    return np.append(env.joint_positions(), gripper).astype(np.float32)


def test_import_is_light():
    import subprocess
    import sys

    code = "import sys, qgf_core.sim; print(sorted(m for m in ('torch', 'mujoco', 'lerobot') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_reset_is_deterministic_for_a_seed(env):
    obs_a, _ = env.reset(seed=7)
    bottle_a, box_a = env.bottle_position(), env.box_position()
    obs_b, _ = env.reset(seed=7)
    for camera in ("body", "wrist"):
        np.testing.assert_array_equal(obs_a["pixels"][camera], obs_b["pixels"][camera])
    np.testing.assert_array_equal(obs_a["agent_pos"], obs_b["agent_pos"])
    np.testing.assert_array_equal(bottle_a, env.bottle_position())
    np.testing.assert_array_equal(box_a, env.box_position())
    env.reset(seed=8)
    assert not np.allclose(bottle_a, env.bottle_position())


def test_placement_follows_the_jitter_knobs():
    from qgf_core.sim.env import BottleToBoxEnv

    cfg = SimConfig(image_size=8, cameras=("body",), bottle_jitter_m=0.0, box_jitter_m=0.1)
    env = BottleToBoxEnv(cfg)
    try:
        bottles, boxes = [], []
        for seed in range(12):
            env.reset(seed=seed)
            bottles.append(env.bottle_position()[:2])
            boxes.append(env.box_position()[:2])
    finally:
        env.close()
    np.testing.assert_allclose(np.array(bottles), np.tile(cfg.bottle_xy, (12, 1)), atol=1e-6)
    spread = np.abs(np.array(boxes) - np.asarray(cfg.box_xy))
    assert spread.max() <= 0.1 + 1e-9 and spread.max() > 0.05  # the wide jitter is really used


def test_observation_shapes_and_cameras_differ():
    from qgf_core.sim.env import BottleToBoxEnv

    env = BottleToBoxEnv(SimConfig(image_size=48))
    try:
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        assert env.task_description == TASK
        assert info["outcome"] is None and info["is_success"] is False
        for camera in ("body", "wrist"):
            image = obs["pixels"][camera]
            assert image.shape == (48, 48, 3) and image.dtype == np.uint8
            assert image.std() > 5  # a scene, not a blank frame
        assert np.abs(obs["pixels"]["body"].astype(int) - obs["pixels"]["wrist"].astype(int)).mean() > 10
        assert obs["agent_pos"].shape == (8,) and obs["agent_pos"].dtype == np.float32
        assert obs["agent_pos"][7] == 0.0
        obs, *_ = env.step(hold(env, gripper=1.0))
        assert obs["agent_pos"][7] == 1.0  # gripper-closed flag follows the command
    finally:
        env.close()


@pytest.mark.parametrize("lying", [False, True], ids=["upright", "sideways"])
def test_success_when_released_in_the_box(env, lying):
    env.reset(seed=1)
    radius, height = env.bottle_size()
    box = env.box_position()
    if lying:  # on its side, rotated 90 degrees about x
        env.set_bottle_pose(box + [0, 0, 0.01 + radius + 0.001], [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
    else:
        env.set_bottle_pose(box + [0, 0, 0.01 + height / 2 + 0.001])
    _, reward, terminated, truncated, info = env.step(hold(env, gripper=1.0))
    assert not info["is_success"] and info["outcome"] is None  # gripper closed: not released yet
    for _ in range(3):
        _, reward, terminated, truncated, info = env.step(hold(env, gripper=0.0))
        if terminated:
            break
    assert info["is_success"] and info["outcome"] == "success" and reward == 1.0
    assert terminated and not truncated


def test_a_tall_bottle_standing_in_the_box_counts():
    from qgf_core.sim.env import BottleToBoxEnv

    env = BottleToBoxEnv(SimConfig(image_size=8, cameras=("body",), bottle_height=0.2))  # taller than the walls x 2
    try:
        env.reset(seed=0)
        env.set_bottle_pose(env.box_position() + [0, 0, 0.01 + 0.1 + 0.001])
        assert env.bottle_in_box()
        # The same bottle lying at rim height over the box is not in it.
        env.set_bottle_pose(env.box_position() + [0, 0, 0.1 + 0.03 + 0.001], [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
        assert not env.bottle_in_box()
    finally:
        env.close()


def test_no_success_beside_the_box(env):
    env.reset(seed=2)
    for _ in range(5):
        _, reward, terminated, truncated, info = env.step(hold(env))
    assert not env.bottle_in_box() and info["outcome"] is None and reward == 0.0
    assert not terminated and not truncated
    assert info["elapsed_s"] == pytest.approx(5 / 15)


def test_bottle_off_the_table_fails_early(env):
    env.reset(seed=3)
    env.set_bottle_pose([0.35, 0.62, 0.1])  # beyond the table edge (y = 0.45): it falls
    for step in range(30):
        _, reward, terminated, truncated, info = env.step(hold(env))
        if terminated:
            break
    assert terminated and not truncated and step < 10
    assert info["outcome"] == "failure" and info["failure_reason"] == "bottle_off_table"
    assert reward == 0.0 and not info["is_success"]


def test_bottle_knocked_over_on_the_table_fails_after_a_while(env):
    env.reset(seed=3)
    radius, _ = env.bottle_size()
    lying = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]
    env.set_bottle_pose([0.45, 0.2, radius + 0.001], lying)
    needed = round(env.config.knocked_over_s * env.config.fps)
    for step in range(1, needed + 10):
        _, reward, terminated, truncated, info = env.step(hold(env))
        if terminated:
            break
    assert terminated and needed - 3 <= step <= needed + 3  # rests within a few steps of landing
    assert info["outcome"] == "failure" and info["failure_reason"] == "bottle_knocked_over"


def test_a_carried_bottle_is_never_knocked_over(env):
    env.reset(seed=3)
    radius, _ = env.bottle_size()
    env.set_bottle_pose([0.45, 0.2, 0.25], [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])  # sideways, in the air
    assert not env.bottle_knocked_over()


def test_timeout_is_a_truncation_with_its_own_outcome():
    from qgf_core.sim.env import BottleToBoxEnv

    env = BottleToBoxEnv(SimConfig(image_size=8, cameras=("body",), timeout_s=0.4))
    try:
        assert env.config.max_steps == 6
        assert SimConfig().max_steps == 2700
        env.reset(seed=0)
        for step in range(1, 7):
            _, reward, terminated, truncated, info = env.step(hold(env))
            assert truncated == (step == 6) and not terminated
        assert info["outcome"] == "timeout" and info["elapsed_s"] == pytest.approx(0.4)
    finally:
        env.close()


def test_expert_succeeds_on_a_few_seeds(env):
    from qgf_core.sim.expert import ScriptedExpert
    from qgf_core.sim.expert import run_expert_episode

    expert = ScriptedExpert(env)
    results = [run_expert_episode(env, seed, expert) for seed in (100, 101, 102)]
    assert [r["outcome"] for r in results] == ["success"] * 3, results
    assert all(40 < r["steps"] < 300 for r in results)


def test_expert_actions_are_in_the_action_space(env):
    from qgf_core.sim.expert import ScriptedExpert

    obs, _ = env.reset(seed=5)
    expert = ScriptedExpert(env)
    for _ in range(25):
        action = expert.act(obs)
        assert action.shape == (8,) and env.action_space.contains(action)
        obs, *_ = env.step(action)


def _yellow(image: np.ndarray) -> int:
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return int(np.sum((r > 180) & (g > 140) & (b < 90)))


def test_distractor_appears_in_the_body_camera():
    from qgf_core.sim.env import BottleToBoxEnv

    counts = {}
    for distractor in (False, True):
        env = BottleToBoxEnv(SimConfig(image_size=64, distractor=distractor))
        try:
            obs, _ = env.reset(seed=4)
            counts[distractor] = _yellow(obs["pixels"]["body"])
            placement = (env.bottle_position(), env.box_position())
        finally:
            env.close()
        counts[f"placement{distractor}"] = placement
    assert counts[False] == 0 and counts[True] >= 10, counts
    # Same seed, same bottle and box with or without the distractor (paired comparisons).
    np.testing.assert_array_equal(counts["placementFalse"][0], counts["placementTrue"][0])
    assert SimConfig(perturbations=("distractor",)).with_distractor


def test_lighting_and_table_texture_change_the_image():
    from qgf_core.sim.env import BottleToBoxEnv

    images = {}
    for perturbations in ((), ("lighting",), ("table_texture",)):
        env = BottleToBoxEnv(SimConfig(image_size=32, cameras=("body",), perturbations=perturbations))
        try:
            images[perturbations] = env.reset(seed=0)[0]["pixels"]["body"].astype(int)
        finally:
            env.close()
    assert np.abs(images[("lighting",)] - images[()]).mean() > 2
    assert np.abs(images[("table_texture",)] - images[()]).mean() > 2


def test_bad_config_is_one_clear_error():
    with pytest.raises(QGFError, match="perturbations"):
        SimConfig(perturbations=("fog",))
    with pytest.raises(QGFError, match="cameras"):
        SimConfig(cameras=("top",))


def test_gymnasium_env_checker_passes():
    import warnings

    from gymnasium.utils.env_checker import check_env

    from qgf_core.sim.env import BottleToBoxEnv

    env = BottleToBoxEnv(SimConfig(image_size=16))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # advice about unnormalised action ranges, not errors
            check_env(env)  # spaces, seeding determinism, step/reset signatures, render
    finally:
        env.close()


def test_gym_registration():
    import gymnasium as gym

    env = gym.make(GYM_ID, config=SimConfig(image_size=16))
    try:
        obs, _ = env.reset(seed=0)
        assert obs["pixels"]["wrist"].shape == (16, 16, 3)
        assert env.unwrapped.get_wrapper_attr("task_description") == TASK
    finally:
        env.close()


def test_check_rendering_reports_the_backend():
    from qgf_core.sim.doctor import check_rendering

    result = check_rendering(size=16)
    assert result["ok"], result
    assert result["backend"] in ("egl", "osmesa")


def _render_in_fresh_process(**env_vars) -> tuple[str, float]:
    import subprocess
    import sys

    code = (
        "from qgf_core.sim.configuration_sim import SimConfig; from qgf_core.sim.env import BottleToBoxEnv; e = BottleToBoxEnv(SimConfig(image_size=16));"
        "o, _ = e.reset(seed=0); e.close(); import os, hashlib; b = o['pixels']['body'];"
        "print(os.environ['MUJOCO_GL'], b.std(), hashlib.sha256(b.tobytes() + o['agent_pos'].tobytes()).hexdigest())"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env.update(env_vars)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    backend, std, digest = out.stdout.split()
    return backend, float(std), digest


def test_backend_is_chosen_automatically_and_falls_back_to_osmesa():
    import hashlib

    from qgf_core.sim.env import BottleToBoxEnv

    backend, std, digest = _render_in_fresh_process()
    assert backend == "egl" and std > 0
    if os.environ["MUJOCO_GL"] == "egl":  # same seed, same backend: the same image in another process
        env = BottleToBoxEnv(SimConfig(image_size=16))
        obs, _ = env.reset(seed=0)
        env.close()
        assert hashlib.sha256(obs["pixels"]["body"].tobytes() + obs["agent_pos"].tobytes()).hexdigest() == digest
    # glvnd without any EGL vendor library: EGL really fails, so OSMesa must take over.
    backend, std, _ = _render_in_fresh_process(__EGL_VENDOR_LIBRARY_FILENAMES="/nonexistent/egl_vendor.json")
    assert backend == "osmesa" and std > 0
    # A stale PYOPENGL_PLATFORM from a parent that used EGL does not break an explicit choice.
    backend, std, _ = _render_in_fresh_process(MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="egl")
    assert backend == "osmesa" and std > 0


def test_broken_rendering_is_one_clear_error():
    import subprocess
    import sys

    code = (
        "from qgf_core.errors import QGFError\nfrom qgf_core.sim.configuration_sim import SimConfig\nfrom qgf_core.sim.env import BottleToBoxEnv\n"
        "try:\n    BottleToBoxEnv(SimConfig(image_size=8)).reset(seed=0)\nexcept QGFError as e:\n    print(e)"
    )
    env = dict(os.environ, MUJOCO_GL="egl", __EGL_VENDOR_LIBRARY_FILENAMES="/nonexistent/egl_vendor.json")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "Offscreen rendering failed (MUJOCO_GL=egl" in out.stdout and "libosmesa6" in out.stdout


def test_cli_snapshot_writes_one_png_per_camera(tmp_path):
    from PIL import Image
    from typer.testing import CliRunner

    from qgf_cli.commands.sim import app

    result = CliRunner().invoke(app, ["snapshot", "--out", str(tmp_path), "--image-size", "24", "--prefix", "sim_"])
    assert result.exit_code == 0, result.output
    for camera in ("body", "wrist"):
        image = np.array(Image.open(tmp_path / f"sim_{camera}.png"))
        assert image.shape == (24, 24, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sim_body.png", "sim_wrist.png"]


def test_cli_expert_prints_success_and_speed():
    from typer.testing import CliRunner

    from qgf_cli.commands.sim import app

    result = CliRunner().invoke(app, ["expert", "--episodes", "1", "--seed", "3", "--image-size", "16"])
    assert result.exit_code == 0, result.output
    assert "success 1/1" in result.output and "control steps/s" in result.output


@pytest.mark.slow  # importing lerobot's env factory takes 15-40 s on a loaded 2-core machine
def test_lerobot_env_config_builds_a_vector_env():
    pytest.importorskip("lerobot")
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import preprocess_observation

    import qgf_core.sim.lerobot_env  # noqa: F401 - registers "qgf_bottle_box"

    cfg = EnvConfig.get_choice_class("qgf_bottle_box")(image_size=16, timeout_s=2.0)
    vec = make_env(cfg, n_envs=1)["qgf_bottle_box"][0]
    try:
        obs, _ = vec.reset(seed=[0])
        batch = preprocess_observation(obs)
        assert tuple(batch["observation.images.body"].shape) == (1, 3, 16, 16)
        assert tuple(batch["observation.state"].shape) == (1, 8)
        assert vec.call("task_description")[0] == TASK
        assert vec.call("_max_episode_steps")[0] == 30
    finally:
        vec.close()
