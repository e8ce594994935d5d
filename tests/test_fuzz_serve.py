"""Seeded fuzz of `qgf serve`'s door (issue 29): every hostile observation is INVALID_ARGUMENT in one bounded
sentence, or it is served; nothing else (no UNKNOWN / INTERNAL, no crash, no hang), and serving goes on
bit for bit.

Real pieces: lerobot's gRPC stubs and dataclasses, the restricted unpickler and `check_observation`
inside a real server on loopback (the tiny SmolVLA, 16 px cameras so that byte mutations hit the pickle's
structure rather than pixels). Cases come from tests/fuzz_requests.py. The fast test (default suite)
sends 1,200 cases to an in-process server; the slow one (`-m slow`) 20,000 to a real `qgf serve`
process and also watches its memory. Each prints its figures (cases, statuses, families, crashes, time).
"""

from __future__ import annotations

import collections
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SIDE = 16
MAX_DETAILS = 700


def _observation(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    obs = {f"observation.images.{cam}": rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8) for cam in ("body", "wrist")}
    obs["observation.state"] = rng.normal(size=8).astype(np.float32)
    return obs


def _reference(remote) -> np.ndarray:
    """The chunk for one fixed observation and noise seed: must be bit-identical before and after the fuzz."""
    remote.start_episode(12345)
    return remote.next_chunk(_observation(1), "put the water bottle into the box").actions


def fuzz(address: str, n: int, seed: int) -> dict:
    """Send `n` seeded cases to the server at `address`; returns the figures; raises AssertionError on a crash."""
    import grpc
    from fuzz_requests import cases, is_finite_chunk
    from lerobot.transport import services_pb2
    from lerobot.transport.utils import send_bytes_in_chunks

    from qgf_core.serve.client import RemoteChunkSource
    from qgf_core.serve.safe_pickle import safe_loads

    remote = RemoteChunkSource(address, timeout_s=30)
    before = _reference(remote)
    good = remote._raw_observation(_observation(0), "put the water bottle into the box")
    stub = remote.stub
    statuses, families, accepted, crashes = collections.Counter(), collections.Counter(), collections.Counter(), []
    t0 = time.perf_counter()
    for i, case in enumerate(cases(random.Random(seed), good, 1_000_000, n, SIDE)):
        families[case.family] += 1
        try:
            stub.SendObservations(send_bytes_in_chunks(case.data, services_pb2.Observation, silent=True), timeout=30)
            code, details = grpc.StatusCode.OK, ""
        except grpc.RpcError as err:
            code, details = err.code(), err.details() or ""
        statuses[code.name] += 1
        if code == grpc.StatusCode.INVALID_ARGUMENT:
            if not (20 < len(details) <= MAX_DETAILS) or "\n" in details or "Traceback" in details:
                crashes.append((i, case.family, "bad sentence", details[:300]))
        elif code == grpc.StatusCode.OK:
            accepted[case.family] += 1
            reply = stub.GetActions(services_pb2.Empty(), timeout=30)
            if reply.data:
                timed = safe_loads(reply.data, "reply")
                if len(timed) != 50 or not is_finite_chunk(timed):
                    crashes.append((i, case.family, "bad chunk", len(timed)))
            elif case.must_chunk:  # let in with must_go, yet no chunk: accepted then dropped
                crashes.append((i, case.family, "accepted but no chunk", ""))
        else:
            crashes.append((i, case.family, code.name, details[:300]))
        if case.family == "valid" and code != grpc.StatusCode.OK:
            crashes.append((i, case.family, "a valid observation was refused", details[:300]))
    elapsed = time.perf_counter() - t0
    remote._timestep += 50  # fresh timesteps for the reference
    after = _reference(remote)
    remote.close()
    figures = {"cases": n, "seconds": round(elapsed, 1), "statuses": dict(statuses), "families": dict(families),
               "accepted": dict(accepted), "crashes": crashes, "reference_identical": bool(np.array_equal(before, after))}
    print(f"fuzz seed {seed}: {figures}")
    return figures


def _assert_clean(figures: dict) -> None:
    assert not figures["crashes"], figures["crashes"][:10]
    assert set(figures["statuses"]) <= {"OK", "INVALID_ARGUMENT"}, figures["statuses"]
    assert figures["reference_identical"]
    assert all(figures["families"].get(f) for f in ("field", "valid", "bytes", "dtype", "global")), figures["families"]
    assert figures["accepted"].get("valid") == figures["families"]["valid"]  # what must pass does pass


def test_fast_fuzz_of_the_door_1200_seeded_cases(tiny_policy, tmp_path):
    from qgf_core.serve import ServeConfig
    from qgf_core.serve.server import start_server

    config = ServeConfig(port=0, critic=None, log_path=tmp_path / "serve.jsonl", log_every=0, device="cpu", noise_seed=0,
                         obs_queue_timeout=0.05)
    running = start_server(config, say=lambda line: None, frozen=tiny_policy)
    try:
        figures = fuzz(running.address, 1200, seed=29)
    finally:
        running.stop()
    _assert_clean(figures)
    assert figures["statuses"]["INVALID_ARGUMENT"] > 600 and figures["statuses"]["OK"] > 50


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


@pytest.mark.slow
def test_long_fuzz_against_a_real_serve_process(tiny_policy_dir, tmp_path):
    """20,000 cases in 4 seeded rounds against `qgf serve`; its memory after the last round stays near the first."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "qgf_cli.main", "serve", "--policy", str(tiny_policy_dir), "--no-critic", "--port", "0",
           "--device", "cpu", "--seed", "0", "--log-file", str(tmp_path / "serve.jsonl"), "--log-every", "0"]
    console = tmp_path / "serve.stderr"  # a file, not a pipe: a refusal is a warning line, and a full pipe would stall the server
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stderr=console.open("w"), text=True)
    try:
        address, deadline = None, time.monotonic() + 300
        while address is None:
            assert proc.poll() is None and time.monotonic() < deadline, console.read_text()[-3000:]
            lines = [line for line in console.read_text().splitlines() if line.startswith("Listening on ")]
            address = lines[0].split()[2].rstrip(";") if lines else None
            time.sleep(0.1)
        rounds, memory = [], []
        for seed in range(4):
            rounds.append(fuzz(address, 5000, seed=1000 + seed))
            memory.append(_rss_kib(proc.pid))
        assert proc.poll() is None, "the server died"
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    for figures in rounds:
        _assert_clean(figures)
    print(f"server RSS after each round (KiB): {memory}")
    assert memory[-1] < memory[0] * 1.25 + 50_000, memory  # flat: no growth per request
