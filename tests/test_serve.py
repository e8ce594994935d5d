"""`qgf serve` on loopback: lerobot's own robot client gets a guided 50-action chunk, --no-critic with fixed
noise equals in-process sampling, bad observations are refused without stopping the server, and the
server process stops cleanly on SIGINT / SIGTERM.

Real pieces throughout: the tiny SmolVLA (conftest), a small saved critic, lerobot's gRPC stubs and
RobotClient, a real gRPC server on a free port.
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from qgf_core.errors import QGFError
from qgf_core.serve import ServeConfig, check_bind_address

REPO = Path(__file__).resolve().parents[1]
TASK = "put the water bottle into the box"


@pytest.fixture(scope="module")
def critic_dir(tiny_policy, tmp_path_factory):
    import torch

    from qgf_core.critic.artifact import save_critic

    from qgf_core.critic.configuration_critic import CriticConfig

    from qgf_core.critic.modeling_critic import build_critic

    torch.manual_seed(0)
    p = tiny_policy
    q = build_critic(CriticConfig(dim_model=16, n_layers=1, n_heads=2, dim_feedforward=32, dropout=0.0), p.state_dim, p.token_shape, p.action_dim, p.chunk_size)
    out = tmp_path_factory.mktemp("data") / "critics" / "small"
    return save_critic(out, q, state_dim=p.state_dim, action_dim=p.action_dim, chunk_size=p.chunk_size, token_shape=p.token_shape,
                       token_form=p.token_form, policy=p.identity, chunk_file="chunks.h5", chunk_file_sha="0" * 64,
                       selected_epoch=0, val_td_loss=0.0, train={})


def serve(tiny_policy, tmp_path, critic=None, **kw):
    from qgf_core.serve.server import start_server

    config = ServeConfig(port=0, critic=str(critic) if critic else None, log_path=tmp_path / "serve.jsonl", log_every=0, device="cpu", **kw)
    return start_server(config, say=lambda line: None, frozen=tiny_policy)


def log_lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_bind_address_policy():
    assert check_bind_address("127.0.0.1", False) is None and check_bind_address("localhost", False) is None
    assert check_bind_address("::1", False) is None
    for host in ("0.0.0.0", "192.168.1.5", "robot-pc"):
        with pytest.raises(QGFError, match="allow-remote"):
            check_bind_address(host, False)
    assert "authentication" in check_bind_address("0.0.0.0", True) and "cannot run code" in check_bind_address("0.0.0.0", True)


# --- lerobot's own robot client -------------------------------------------------------------------


def _stock_robot_client_module(monkeypatch):
    """Import lerobot's robot_client without the log file its class body writes into ./logs."""
    from lerobot.async_inference import helpers

    original = helpers.get_logger
    monkeypatch.setattr(helpers, "get_logger", lambda name, log_to_file=True: original(name, log_to_file=False))
    from lerobot.async_inference import robot_client

    return robot_client


def test_stock_robot_client_gets_a_guided_50_action_chunk(tiny_policy, critic_dir, tiny_observation, tmp_path, monkeypatch):
    import torch
    from lerobot.robots import Robot, RobotConfig

    robot_client = _stock_robot_client_module(monkeypatch)
    joints = [f"j{i}.pos" for i in range(8)]
    raw_obs = {name: float(v) for name, v in zip(joints, tiny_observation["observation.state"])}
    raw_obs |= {cam: tiny_observation[f"observation.images.{cam}"] for cam in ("body", "wrist")}

    class LoopbackRobot(Robot):
        """A lerobot Robot whose camera frames and joints are fixed; it records what it is told to do."""

        name = "loopback_test_robot"
        config_class = RobotConfig

        def __init__(self, config):
            super().__init__(config)
            self.sent: list[dict] = []
            self._connected = False

        observation_features = property(lambda self: {**{j: float for j in joints}, "body": (64, 64, 3), "wrist": (64, 64, 3)})
        action_features = property(lambda self: {j: float for j in joints})
        is_connected = property(lambda self: self._connected)
        is_calibrated = property(lambda self: True)

        def connect(self, calibrate=True):
            self._connected = True

        def calibrate(self):
            pass

        def configure(self):
            pass

        def get_observation(self):
            return dict(raw_obs)

        def send_action(self, action):
            self.sent.append(action)
            return action

        def disconnect(self):
            self._connected = False

    robot = LoopbackRobot(_robot_config(tmp_path))
    monkeypatch.setattr(robot_client, "make_robot_from_config", lambda cfg: robot)
    running = serve(tiny_policy, tmp_path, critic=critic_dir, noise_seed=0)
    try:
        cfg = robot_client.RobotClientConfig(
            policy_type="smolvla", pretrained_name_or_path=str(tiny_policy.identity["path"]), robot=_robot_config(tmp_path),
            actions_per_chunk=50, task=TASK, server_address=running.address, fps=30,
        )
        client = robot_client.RobotClient(cfg)
        assert client.start()
        threads = [threading.Thread(target=client.receive_actions, daemon=True), threading.Thread(target=client.control_loop, args=(TASK,), daemon=True)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 60
        while not robot.sent and time.monotonic() < deadline:
            time.sleep(0.05)
        client.shutdown_event.set()
        for t in threads:
            t.join(timeout=10)
        client.channel.close()
    finally:
        running.stop()
    assert client.action_chunk_size == 50
    assert robot.sent, "the robot never received an action"

    # The first action the robot executed is the first of the guided chunk for this observation and noise seed.
    batch = tiny_policy.batch_from_observations(tiny_observation, TASK)
    from qgf_core.critic.artifact import load_critic
    from qgf_core.guidance.configuration_guidance import GuidanceConfig

    critic = load_critic(critic_dir, policy=tiny_policy.identity, token_form=tiny_policy.token_form)
    noise = tiny_policy.make_noise(1, torch.Generator().manual_seed(0))
    result = tiny_policy.predict_chunk(batch, noise=noise, guidance=GuidanceConfig(beta=2.0), critic=critic)
    expected = tiny_policy.unnormalize_actions(result.chunk)[0, 0].numpy()
    np.testing.assert_allclose([robot.sent[0][j] for j in joints], expected, rtol=1e-5, atol=1e-6)

    chunks = [r for r in log_lines(tmp_path / "serve.jsonl") if r["event"] == "chunk"]
    first = chunks[0]
    assert first["guided"] and first["actions"] == 50
    assert first["q_unguided"] == pytest.approx(float(result.diagnostics.q_unguided[0]), rel=1e-5)
    assert first["q_guided"] == pytest.approx(float(result.diagnostics.q_guided[0]), rel=1e-5)
    assert first["guidance_ms"] > 0 and first["policy_ms"] > 0
    assert first["policy_ms"] + first["guidance_ms"] == pytest.approx(first["sample_ms"], rel=1e-6)


def _robot_config(tmp_path):
    from lerobot.robots import RobotConfig

    cfg = object.__new__(RobotConfig)  # the abstract base config is enough: make_robot_from_config is bypassed
    cfg.id, cfg.calibration_dir = "loopback", tmp_path / "calibration"
    return cfg


# --- our client: same protocol, fixed noise -------------------------------------------------------


def test_no_critic_fixed_noise_equals_in_process_sampling(tiny_policy, tiny_observation, tmp_path):
    from qgf_core.rollouts.sources import LocalPolicySource
    from qgf_core.serve.client import RemoteChunkSource

    running = serve(tiny_policy, tmp_path, critic=None, noise_seed=7)
    try:
        remote = RemoteChunkSource(running.address)
        assert remote.critic_identity is None and remote.policy_identity["fingerprint"] == tiny_policy.identity["fingerprint"]
        local = LocalPolicySource(tiny_policy, seed=7)
        got, want = remote.next_chunk(tiny_observation, TASK), local.next_chunk(tiny_observation, TASK)
        assert got.actions.shape == (50, 8) and got.chunk.shape == (50, 8) and got.diagnostics is None
        np.testing.assert_array_equal(got.chunk, want.chunk)
        np.testing.assert_allclose(got.actions, want.actions, rtol=0, atol=1e-6)
        # An episode seed reseeds both the same way.
        remote.start_episode(3)
        local.start_episode(3)
        got, want = remote.next_chunk(tiny_observation, TASK), local.next_chunk(tiny_observation, TASK)
        np.testing.assert_array_equal(got.chunk, want.chunk)
        remote.close()
    finally:
        running.stop()
    events = [r["event"] for r in log_lines(tmp_path / "serve.jsonl")]
    assert events[0] == "started" and events.count("chunk") == 2 and events[-1] == "stopped"


def test_visual_tokens_are_encoded_once_per_chunk(tiny_policy, critic_dir, tiny_observation, tmp_path):
    from qgf_core.serve.client import RemoteChunkSource

    calls = []
    connector = tiny_policy.policy.model.vlm_with_expert.get_vlm_model().connector
    hook = connector.register_forward_hook(lambda *_: calls.append(1))
    running = serve(tiny_policy, tmp_path, critic=critic_dir, noise_seed=0)
    try:
        with RemoteChunkSource(running.address) as remote:
            out = remote.next_chunk(tiny_observation, TASK)
    finally:
        running.stop()
        hook.remove()
    assert out.diagnostics["guided"] and out.diagnostics["q_guided"] is not None
    assert len(calls) == len(tiny_policy.camera_keys)  # one encoding per camera, shared by policy and critic


# --- bad input --------------------------------------------------------------------------------------


def test_malformed_observations_are_refused_and_serving_continues(tiny_policy, critic_dir, tiny_observation, tmp_path):
    import grpc
    from lerobot.transport import services_pb2
    from lerobot.transport.utils import send_bytes_in_chunks

    from qgf_core.serve.client import RemoteChunkSource

    running = serve(tiny_policy, tmp_path, critic=critic_dir)
    try:
        with pytest.raises(QGFError, match="serves policy"):
            RemoteChunkSource(running.address, policy="someone/other_policy").next_chunk(tiny_observation, TASK)
        remote = RemoteChunkSource(running.address)
        remote.next_chunk(tiny_observation, TASK)  # announces 64x64 cameras and 8 joints
        good = remote._raw_observation(tiny_observation, TASK)

        def bad(**changes):
            raw = {**good, **changes}
            return {k: v for k, v in raw.items() if v is not None}

        cases = {
            "no camera 'wrist'": bad(wrist=None),
            "dtype float32": bad(body=good["body"].astype(np.float32) / 255),
            "shape (32, 32, 3)": bad(body=good["body"][:32, :32]),
            "must be finite": bad(**{"joint3.pos": float("nan")}),
            "lacks state values": bad(**{"gripper.pos": None}),
        }
        for message, raw in cases.items():
            with pytest.raises(QGFError, match=message.replace("(", r"\(").replace(")", r"\)")):
                remote.send(raw)
        for payload, message in ((pickle.dumps({"not": "a TimedObservation"}), "not a lerobot TimedObservation"), (b"\x80garbage", "could not be unpickled")):
            with pytest.raises(grpc.RpcError) as err:
                remote.stub.SendObservations(send_bytes_in_chunks(payload, services_pb2.Observation, silent=True))
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and message in err.value.details()
        out = remote.next_chunk(tiny_observation, TASK)  # still serving
        assert out.actions.shape == (50, 8) and np.isfinite(out.actions).all()
        remote.close()
    finally:
        running.stop()
    records = log_lines(tmp_path / "serve.jsonl")
    assert sum(r["event"] == "rejected" for r in records) == 1 + len(cases) + 2
    assert sum(r["event"] == "chunk" for r in records) == 2


def test_wrong_cameras_are_refused_at_instructions(tiny_policy, tiny_observation, tmp_path):
    from qgf_core.serve.client import RemoteChunkSource

    running = serve(tiny_policy, tmp_path)
    try:
        obs = {k.replace("wrist", "gripper_cam"): v for k, v in tiny_observation.items()}
        with pytest.raises(QGFError, match="missing \\['wrist'\\]"):
            RemoteChunkSource(running.address).next_chunk(obs, TASK)
    finally:
        running.stop()


def test_client_without_server_says_so():
    from qgf_core.serve.client import RemoteChunkSource

    with pytest.raises(QGFError, match="No qgf server answered"):
        RemoteChunkSource("127.0.0.1:1", timeout_s=2)


# --- the server process -----------------------------------------------------------------------------


# Each case starts a fresh `qgf serve` process (imports + policy load); SIGTERM runs with `-m slow`.
@pytest.mark.parametrize("sig", [pytest.param(signal.SIGTERM, marks=pytest.mark.slow), signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_serve_process_stops_cleanly_on_signal(sig, tiny_policy_dir, critic_dir, tiny_observation, tmp_path):
    from qgf_core.serve.client import RemoteChunkSource

    log = tmp_path / "serve.jsonl"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "qgf_cli.main", "serve", "--policy", str(tiny_policy_dir), "--critic", str(critic_dir),
           "--port", "0", "--device", "cpu", "--log-file", str(log), "--log-every", "1"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env={**env, "PYTHONPATH": str(REPO)}, stderr=subprocess.PIPE, text=True)
    lines = []
    try:
        address = None
        deadline = time.monotonic() + 120
        while address is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith("Listening on "):
                address = line.split()[2].rstrip(";")
        assert address, "".join(lines)
        with RemoteChunkSource(address) as remote:
            assert remote.next_chunk(tiny_observation, TASK).actions.shape == (50, 8)
        proc.send_signal(sig)
        _, rest = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, "".join(lines) + rest
    assert "Stopped. chunks 1" in rest and "Traceback" not in rest
    records = log_lines(log)
    assert [r["event"] for r in records][-1] == "stopped" and records[-1]["chunks"] == 1
    assert not (tmp_path / "logs").exists()  # lerobot's per-import log file is not dropped into the cwd


def test_chunk_log_lines_and_summary(tmp_path):
    from qgf_core.serve.chunk_log import ChunkLog

    log = ChunkLog(tmp_path / "s.jsonl")
    for i, ms in enumerate([10.0, 20.0, 30.0, 40.0]):
        log.chunk({"total_ms": ms, "policy_ms": ms - 5, "guidance_ms": 5.0, "q_unguided": 0.1 * i, "q_guided": 0.1 * i + 0.2, "beta": float("inf")})
    log.reject("bad camera", "ipv4:127.0.0.1:1")
    line = log.summary()
    assert line.startswith("chunks 4 |") and "p50 25 ms" in line and "guidance 5" in line and "Q 0.150 -> 0.350" in line and "rejected 1" in line
    log.close()
    records = log_lines(tmp_path / "s.jsonl")
    assert [r["event"] for r in records] == ["chunk"] * 4 + ["rejected"] and records[0]["beta"] == "inf"


def test_cli_refuses_a_remote_host_before_loading_anything(tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    out = subprocess.run([sys.executable, "-m", "qgf_cli.main", "serve", "--host", "0.0.0.0", "--no-critic", "--data-dir", str(tmp_path)],
                         capture_output=True, text=True, cwd=REPO, env=env, timeout=60)
    assert out.returncode == 2 and "--allow-remote" in out.stderr and "authentication" in out.stderr and "Traceback" not in out.stderr


# --- the chunk log on a full disk -------------------------------------------------------------------


def test_chunk_log_that_cannot_be_written_is_one_sentence_before_serving(tmp_path):
    from qgf_core.serve.chunk_log import ChunkLog

    log = ChunkLog(Path("/dev/full"))
    with pytest.raises(QGFError, match=r"Cannot write the chunk log /dev/full \(No space left on device\)"):
        log.start(policy={"name": "p"})
    log.close()
    (tmp_path / "file").write_text("x")
    with pytest.raises(QGFError, match="Cannot open the chunk log"):
        ChunkLog(tmp_path / "file" / "serve.jsonl")


_DISK_FILLS = r"""
import json, os, resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG, like ENOSPC on a full disk
from qgf_core.serve.chunk_log import ChunkLog
path = sys.argv[1]
warnings = []
log = ChunkLog(path, warn=warnings.append)
log.start(policy={"name": "p"})
soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
resource.setrlimit(resource.RLIMIT_FSIZE, (os.path.getsize(path) + 1500, hard))
for i in range(20):
    log.chunk({"total_ms": 10.0 + i, "policy_ms": 8.0, "guidance_ms": 2.0, "q_unguided": 0.1, "q_guided": 0.2, "pad": "x" * 200})
full = log.lost_lines
resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))  # room again
log.chunk({"total_ms": 1.0, "policy_ms": 1.0, "guidance_ms": 0.0})
log.close()
print(json.dumps({"chunks": log.chunks, "lost_while_full": full, "lost": log.lost_lines, "warnings": warnings, "summary": log.summary()}))
"""


def test_chunk_log_keeps_serving_when_the_disk_fills(tmp_path):
    path = tmp_path / "serve.jsonl"
    out = subprocess.run([sys.executable, "-c", _DISK_FILLS, str(path)], capture_output=True, text=True, cwd=REPO, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    result = json.loads(out.stdout)
    assert result["chunks"] == 21  # every chunk counted (and served); only log lines were lost
    assert 10 <= result["lost_while_full"] == result["lost"] < 20
    assert len(result["warnings"]) == 1 and "cannot be written (File too large)" in result["warnings"][0]
    assert f"log lines lost {result['lost']}" in result["summary"]
    lines = path.read_text().splitlines()
    records = []
    for line in lines:
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    assert len(lines) - len(records) <= 1  # at most the one line cut by the full disk
    assert records[0]["event"] == "started" and records[-1]["total_ms"] == 1.0  # the line after the disk had room again


@pytest.mark.slow
def test_cli_serve_with_an_unwritable_log_is_one_sentence(tiny_policy_dir, tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-m", "qgf_cli.main", "serve", "--policy", str(tiny_policy_dir), "--no-critic", "--port", "0",
                          "--device", "cpu", "--log-file", "/dev/full"], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=600)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert "Cannot write the chunk log /dev/full (No space left on device)" in out.stderr


@pytest.mark.slow
def test_serve_process_keeps_serving_when_its_disk_fills(tiny_policy_dir, tiny_observation, tmp_path):
    import resource

    from qgf_core.serve.client import RemoteChunkSource

    def limit_file_size():  # files may grow to 2.5 KB: the "started" line (~300 B) and ~5 chunk lines (~350 B) fit, 7 do not
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (2500, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))

    log = tmp_path / "serve.jsonl"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "qgf_cli.main", "serve", "--policy", str(tiny_policy_dir), "--no-critic", "--port", "0", "--device", "cpu",
           "--log-file", str(log), "--log-every", "0"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stderr=subprocess.PIPE, text=True, preexec_fn=limit_file_size)
    lines = []
    try:
        address = None
        deadline = time.monotonic() + 600
        while address is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith("Listening on "):
                address = line.split()[2].rstrip(";")
        assert address, "".join(lines)
        with RemoteChunkSource(address) as remote:
            for _ in range(12):
                assert remote.next_chunk(tiny_observation, TASK).actions.shape == (50, 8)  # every chunk served
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = "".join(lines) + rest
    assert proc.returncode == 2 and "Traceback" not in text, text
    assert text.count("cannot be written") == 1 and "Stopped. chunks 12" in text
    assert "of the chunk log" in rest and "could not be written (File too large); the log is incomplete." in rest
