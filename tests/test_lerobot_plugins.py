"""qgf's simulator robot, env and guided policy as lerobot plugins, run by lerobot's own entry points.

Fast: a fresh interpreter's `register_third_party_plugins()` finds all three; the "qgf" policy type with
guidance off equals stock SmolVLAPolicy bit for bit on the same noise (and on the same global seed);
guided, it is `FrozenPolicy.predict_chunk`'s guided chunk; `qgf export` writes and refuses folders.
Slow (`-m slow`): `lerobot-eval` (base policy and a guided folder), the stock async `robot_client`
against `qgf serve`, and `lerobot-rollout` recording a LeRobotDataset, each as a real process, offline.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ASSETS = REPO / "qgf_core" / "assets"
TASK = "put the water bottle into the box"
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "HF_DATASETS_DISABLE_PROGRESS_BARS": "1"}


def _run(args, cwd=REPO, timeout=600):
    result = subprocess.run([str(a) for a in args], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=timeout)
    return result, result.stdout + result.stderr


# ---------------------------------------------------------------------------------------------------
# fixtures
# ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def critic_dir(tiny_policy, tmp_path_factory):
    import torch

    from qgf_core.critic.artifact import save_critic
    from qgf_core.critic.configuration_critic import CriticConfig
    from qgf_core.critic.modeling_critic import build_critic

    torch.manual_seed(0)
    p = tiny_policy
    q = build_critic(CriticConfig(dim_model=16, n_layers=1, n_heads=2, dim_feedforward=32, dropout=0.0), p.state_dim, p.token_shape, p.action_dim, p.chunk_size)
    return save_critic(tmp_path_factory.mktemp("critics") / "small", q, state_dim=p.state_dim, action_dim=p.action_dim, chunk_size=p.chunk_size,
                       token_shape=p.token_shape, token_form=p.token_form, policy=p.identity, chunk_file="chunks.h5",
                       chunk_file_sha="0" * 64, selected_epoch=0, val_td_loss=0.0, train={})


def _batch(seed: int = 0) -> dict:
    """A raw lerobot observation batch, as lerobot-eval hands it to a policy's preprocessor."""
    import torch

    g = torch.Generator().manual_seed(seed)
    return {
        "observation.images.body": torch.rand(1, 3, 64, 64, generator=g),
        "observation.images.wrist": torch.rand(1, 3, 64, 64, generator=g),
        "observation.state": torch.randn(1, 8, generator=g),
        "task": [TASK],
    }


def _stock_smolvla(checkpoint: Path, monkeypatch):
    """lerobot's own SmolVLAPolicy + processors; the checkpoint's relative VLM name resolves from its directory."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    monkeypatch.chdir(checkpoint)
    cfg = PreTrainedConfig.from_pretrained(str(checkpoint))
    cfg.device = "cpu"
    policy = SmolVLAPolicy.from_pretrained(str(checkpoint), config=cfg).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(checkpoint))
    return policy, pre, post


def _qgf_policy(folder: Path):
    """The "qgf" type as lerobot loads a --policy.path: registry -> get_policy_class -> from_pretrained, processors."""
    import lerobot_policy_qgf  # noqa: F401 - what register_third_party_plugins imports
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(str(folder))
    cfg.pretrained_path = folder
    policy = get_policy_class(cfg.type).from_pretrained(str(folder), config=cfg)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(folder))
    return policy, pre, post


def _export(folder: Path, **kw) -> Path:
    from qgf_core.lerobot_policy.export import write_policy_folder

    return write_policy_folder(folder, device="cpu", **kw)


# ---------------------------------------------------------------------------------------------------
# fast
# ---------------------------------------------------------------------------------------------------


def test_lerobot_discovers_the_three_plugins_in_a_fresh_process():
    """What every lerobot script does first; nothing of qgf is imported by hand."""
    code = (
        "import sys; from lerobot.utils.import_utils import register_third_party_plugins\n"
        "assert not any(m.startswith('qgf_core') for m in sys.modules), 'qgf imported before discovery'\n"
        "register_third_party_plugins()\n"
        "from lerobot.robots.config import RobotConfig; from lerobot.envs.configs import EnvConfig\n"
        "from lerobot.configs.policies import PreTrainedConfig; from lerobot.policies.factory import get_policy_class\n"
        "from lerobot.robots.utils import make_robot_from_config\n"
        "robot = make_robot_from_config(RobotConfig.get_choice_class('qgf_sim')(image_size=16))\n"
        "print(type(robot).__name__, EnvConfig.get_choice_class('qgf_bottle_box').__name__, get_policy_class('qgf').__name__)\n"
    )
    result, out = _run([sys.executable, "-c", code], timeout=900)  # seconds on an idle machine; minutes on a loaded one
    assert result.returncode == 0, out[-3000:]
    assert result.stdout.split() == ["SimRobot", "BottleToBoxEnvConfig", "QGFPolicy"], out[-3000:]


def test_guidance_off_is_stock_smolvla_bit_for_bit(tiny_policy_dir, critic_dir, tmp_path, monkeypatch):
    import torch

    from qgf_core.guidance.configuration_guidance import GuidanceConfig

    stock, pre, post = _stock_smolvla(Path(tiny_policy_dir), monkeypatch)
    unguided = [_export(tmp_path / "frozen", policy=str(tiny_policy_dir)),
                _export(tmp_path / "beta_inf", policy=str(tiny_policy_dir), critic=critic_dir, guidance=GuidanceConfig(beta=float("inf")))]
    noise = torch.randn(1, 50, 32, generator=torch.Generator().manual_seed(3))
    expected = post(stock.predict_action_chunk(pre(_batch()), noise=noise.clone()))
    for folder in unguided:
        policy, qpre, qpost = _qgf_policy(folder)
        got = qpost(policy.predict_action_chunk(qpre(_batch()), noise=noise.clone()))
        assert got.shape == (1, 50, 8)
        assert torch.equal(got, expected), folder.name

    # lerobot-eval's path: select_action with no noise, the same global seed, one action per call.
    policy, qpre, qpost = _qgf_policy(unguided[0])
    stock.reset(), policy.reset()
    torch.manual_seed(7)
    stock_actions = [post(stock.select_action(pre(_batch(i)))) for i in range(51)]
    torch.manual_seed(7)
    with torch.inference_mode():  # as lerobot-eval and lerobot-rollout call it
        qgf_actions = [qpost(policy.select_action(qpre(_batch(i)))) for i in range(51)]
    assert all(torch.equal(a, b) for a, b in zip(stock_actions, qgf_actions))
    assert not torch.equal(qgf_actions[0], qgf_actions[50])  # the 51st action is a new chunk


def test_guided_folder_runs_the_guided_sampler(tiny_policy, tiny_policy_dir, critic_dir, tmp_path):
    """Same noise: the folder's chunk is FrozenPolicy.predict_chunk's guided chunk, and differs from the unguided one."""
    import torch

    from qgf_core.critic.artifact import load_critic
    from qgf_core.guidance.configuration_guidance import GuidanceConfig

    guidance = GuidanceConfig(beta=0.05, diagnose_unguided=False)
    policy, qpre, qpost = _qgf_policy(_export(tmp_path / "guided", policy=str(tiny_policy_dir), critic=critic_dir, guidance=guidance))
    assert policy.config.guidance == guidance and policy.critic is not None
    noise = torch.randn(1, 50, 32, generator=torch.Generator().manual_seed(5))
    with torch.inference_mode():
        got = qpost(policy.predict_action_chunk(qpre(_batch()), noise=noise.clone()))

    critic = load_critic(critic_dir, policy=tiny_policy.identity)
    batch = tiny_policy.preprocessor(_batch())
    direct = tiny_policy.predict_chunk(batch, noise=noise.clone(), guidance=guidance, critic=critic)
    plain = tiny_policy.predict_chunk(tiny_policy.preprocessor(_batch()), noise=noise.clone())
    assert direct.diagnostics is not None and direct.diagnostics.guided
    assert torch.equal(got, tiny_policy.unnormalize_actions(direct.chunk))
    assert not torch.equal(got, tiny_policy.unnormalize_actions(plain.chunk))


def test_export_writes_a_folder_lerobot_parses(tiny_policy_dir, critic_dir, tmp_path):
    import lerobot_policy_qgf  # noqa: F401
    from lerobot.configs.policies import PreTrainedConfig

    folder = tmp_path / "copied"
    result, out = _run([BIN / "qgf", "export", folder, "--critic", critic_dir, "--policy", tiny_policy_dir, "--beta", "4",
                        "--best-of-n", "3", "--copy", "--noise-seed", "11", "--device", "cpu"], timeout=300)
    assert result.returncode == 0, out[-3000:]
    names = {p.name for p in folder.iterdir()}
    assert {"config.json", "policy_preprocessor.json", "policy_postprocessor.json", "qgf_export.json", "smolvla", "critic"} <= names
    cfg = PreTrainedConfig.from_pretrained(str(folder), cli_overrides=["--guidance.beta=8"])  # lerobot's CLI override
    assert (cfg.type, cfg.smolvla, cfg.critic, cfg.noise_seed, cfg.guidance.best_of_n, cfg.guidance.beta) == ("qgf", "smolvla", "critic", 11, 3, 8.0)
    info = json.loads((folder / "qgf_export.json").read_text())
    assert info["policy"]["fingerprint"] and info["critic"]["policy_fingerprint"] == info["policy"]["fingerprint"]

    # A critic that belongs to other weights is refused with one sentence and exit code 2.
    result, out = _run([BIN / "qgf", "export", tmp_path / "bad", "--critic", critic_dir, "--policy", ASSETS / "base_policy"], timeout=300)
    assert result.returncode == 2 and "was trained for policy" in out and "Traceback" not in out, out[-2000:]
    assert not (tmp_path / "bad").exists()


# ---------------------------------------------------------------------------------------------------
# slow: lerobot's entry points as real processes, on the shipped base policy
# ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def base_critic_dir(tmp_path_factory):
    """A small random critic for the shipped base policy (the fingerprint check passes; the values are arbitrary)."""
    import torch

    from qgf_core.critic.artifact import save_critic
    from qgf_core.critic.configuration_critic import CriticConfig
    from qgf_core.critic.modeling_critic import build_critic
    from qgf_core.policy.loading import load_policy

    p = load_policy(None, device="cpu")
    torch.manual_seed(0)
    q = build_critic(CriticConfig(dim_model=16, n_layers=1, n_heads=2, dim_feedforward=32, dropout=0.0), p.state_dim, p.token_shape, p.action_dim, p.chunk_size)
    return save_critic(tmp_path_factory.mktemp("base_critics") / "random", q, state_dim=p.state_dim, action_dim=p.action_dim,
                       chunk_size=p.chunk_size, token_shape=p.token_shape, token_form=p.token_form, policy=p.identity,
                       chunk_file="chunks.h5", chunk_file_sha="0" * 64, selected_epoch=0, val_td_loss=0.0, train={})


@pytest.fixture(scope="module")
def guided_folder(base_critic_dir, tmp_path_factory):
    from qgf_core.guidance.configuration_guidance import GuidanceConfig

    return _export(tmp_path_factory.mktemp("policies") / "guided", critic=base_critic_dir, guidance=GuidanceConfig(beta=0.5))


def _lerobot_eval(policy_path, out: Path, cwd: Path) -> dict:
    """2 episodes of 4 s (60 steps: a full 50-action chunk, then a replan) on scenes 0 and 1."""
    result, text = _run([BIN / "lerobot-eval", f"--policy.path={policy_path}", "--env.type=qgf_bottle_box", "--env.timeout_s=4",
                         "--eval.n_episodes=2", "--eval.batch_size=1", "--seed=0", f"--output_dir={out}"], cwd=cwd, timeout=900)
    assert result.returncode == 0, text[-4000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2 and len(info["per_task"][0]["metrics"]["successes"]) == 2, info
    return info


@pytest.mark.slow
def test_lerobot_eval_runs_the_shipped_base_policy(tmp_path):
    # Stock type "smolvla": lerobot resolves the checkpoint's relative VLM name ("tiny_vlm") from the working directory.
    _lerobot_eval(".", tmp_path / "eval", cwd=ASSETS / "base_policy")


@pytest.mark.slow
def test_lerobot_eval_runs_a_guided_policy_folder(guided_folder, tmp_path):
    _lerobot_eval(guided_folder, tmp_path / "eval", cwd=tmp_path)  # any working directory


def _lines(proc, sink: list[str]) -> None:
    for line in proc.stdout:
        sink.append(line)


def _wait_for(sink: list[str], pattern: str, proc, deadline: float):
    while time.time() < deadline:
        for line in list(sink):
            if m := re.search(pattern, line):
                return m
        if proc.poll() is not None:
            break
        time.sleep(0.5)
    return None


def _served_chunks(log: Path) -> list[dict]:
    if not log.exists():
        return []
    return [json.loads(line) for line in log.read_text().splitlines() if line.startswith('{"event": "chunk"')]


@pytest.mark.slow
def test_stock_robot_client_drives_qgf_sim_against_qgf_serve(base_critic_dir, tmp_path):
    import threading

    log = tmp_path / "serve.jsonl"
    server = subprocess.Popen([str(BIN / "qgf"), "serve", "--critic", str(base_critic_dir), "--beta", "0.5", "--port", "0", "--seed", "0",
                               "--log-file", str(log), "--log-every", "0", "--device", "cpu"],
                              cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    server_out: list[str] = []
    threading.Thread(target=_lines, args=(server, server_out), daemon=True).start()
    client = None
    client_out: list[str] = []
    try:
        m = _wait_for(server_out, r"Listening on (\S+)", server, time.time() + 600)
        assert m, "".join(server_out)[-3000:]
        client = subprocess.Popen([sys.executable, "-m", "lerobot.async_inference.robot_client", "--robot.type=qgf_sim",
                                   f"--robot.calibration_dir={tmp_path / 'calibration'}", f"--server_address={m.group(1)}",
                                   "--policy_type=smolvla", "--pretrained_name_or_path=qgf-served", "--actions_per_chunk=50",
                                   "--chunk_size_threshold=0", "--fps=15", f"--task={TASK}", "--policy_device=cpu"],
                                  cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        threading.Thread(target=_lines, args=(client, client_out), daemon=True).start()
        # The client stamps each observation with the index of the last action it performed, and with
        # chunk_size_threshold=0 it sends one only when its queue is empty: a chunk served for an observation
        # of timestep >= 49 means the robot executed a full 50-action chunk and asked for the next.
        deadline = time.time() + 600
        while time.time() < deadline and client.poll() is None and not any(c["timestep"] >= 49 for c in _served_chunks(log)):
            time.sleep(1.0)
        chunks = _served_chunks(log)
        assert any(c["timestep"] >= 49 for c in chunks), ("".join(client_out)[-3000:], chunks)
    finally:
        for proc in (client, server):  # SIGTERM: a Python started in the background ignores SIGINT
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    proc.kill()
    assert chunks[0]["timestep"] == 0 and all(c["actions"] == 50 and c["guided"] for c in chunks), chunks


@pytest.mark.slow
def test_lerobot_rollout_records_the_guided_policy_on_qgf_sim(guided_folder, tmp_path):
    """lerobot 0.6.1's `lerobot-record` is teleoperation-only; recording with a policy is `lerobot-rollout`."""
    from lerobot.datasets import LeRobotDataset

    root = tmp_path / "dataset"
    result, text = _run([BIN / "lerobot-rollout", "--strategy.type=episodic", "--robot.type=qgf_sim",
                         f"--robot.calibration_dir={tmp_path / 'calibration'}", f"--policy.path={guided_folder}",
                         f"--robot.dataset_root={root}", "--dataset.fps=15",
                         "--dataset.repo_id=local/rollout_qgf", f"--dataset.root={root}", "--dataset.no_stamp=true",
                         "--dataset.num_episodes=1", "--dataset.episode_time_s=20", "--dataset.reset_time_s=0",
                         f"--dataset.single_task={TASK}", "--dataset.push_to_hub=false", "--dataset.video=false",
                         "--fps=15", "--play_sounds=false"], cwd=tmp_path, timeout=900)
    assert result.returncode == 0, text[-4000:]
    ds = LeRobotDataset("local/rollout_qgf", root=root)
    assert ds.num_episodes == 1 and ds.num_frames >= 1
    assert {"observation.images.body", "observation.images.wrist", "observation.state", "action"} <= set(ds.features)
    frame = ds[0]
    assert frame["action"].shape == (8,) and frame["observation.images.body"].shape == (3, 64, 64)
    assert frame["task"] == TASK
    assert ds.meta.fps == 15  # the loop's rate, not lerobot's default 30
    from qgf_core.rollouts.labels import read_labels

    label = read_labels(root)[0]  # the robot labelled the saved episode with the simulator's verdict
    assert label.outcome in ("success", "failure", "timeout") and label.source in ("simulator", "clock")
