"""Our client trusts no reply (issue 29 item 3): a hostile or broken server gets one sentence, nothing is recorded.

A real gRPC server on loopback speaks lerobot's async-inference protocol (lerobot's own stubs and
dataclasses) but answers GetActions with a crafted reply: a (50, 32) chunk, a non-action entry, an
all-NaN chunk, too few actions, ... `RemoteChunkSource` must refuse each with one sentence naming the
server; a real `qgf record --server` process against the all-NaN server exits 2 and records no episode.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import subprocess
import sys
import threading
from concurrent import futures
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
TASK = "put the water bottle into the box"
N, A = 50, 8  # actions per chunk, action dimension of the sim policy


def _served(**changes) -> dict:
    return {"policy": {"name": "p", "path": "p", "fingerprint": "0123456789abcdef"}, "critic": None, "guidance": None,
            "cameras": ["observation.images.body", "observation.images.wrist"], "state_dim": 8, "action_dim": A, "chunk_size": N,
            **changes}


def _reply(timestep: int, kind: str):
    """The pickled GetActions answer to the observation sent at `timestep`, spoiled as `kind` says."""
    import torch
    from lerobot.async_inference.helpers import TimedAction

    n = N - 1 if kind == "49 actions" else N
    timed = [TimedAction(timestamp=100.0 + i / 15, timestep=timestep + i, action=torch.zeros(A)) for i in range(n)]
    timed[0].qgf_chunk = np.zeros((n, A), dtype=np.float32)
    timed[0].qgf_diagnostics = {"guided": True, "q_unguided": 0.25, "q_guided": 0.5, "delta_q": 0.25, "grad_norm": [0.1, 0.2]}
    if kind == "chunk (50, 32)":
        timed[0].qgf_chunk = np.zeros((N, 32), dtype=np.float32)
    elif kind == "all-NaN chunk":
        timed[0].qgf_chunk = np.full((N, A), np.nan, dtype=np.float32)
    elif kind == "inf in an action":
        timed[3].action = torch.tensor([0, 0, float("inf"), 0, 0, 0, 0, 0])
    elif kind == "action (32,)":
        for t in timed:
            t.action = torch.zeros(32)
    elif kind == "a non-action entry":
        timed[5] = {"action": [0.0] * A}
    elif kind == "not a list":
        timed = {"actions": timed}
    elif kind == "timesteps of another observation":
        for i, t in enumerate(timed):
            t.timestep = timestep + 1000 + i
    elif kind == "NaN timestamp":
        timed[7].timestamp = float("nan")
    elif kind == "NaN q_guided":
        timed[0].qgf_diagnostics["q_guided"] = float("nan")
    elif kind == "a set in the diagnostics":
        timed[0].qgf_diagnostics["best_scores"] = {1.0, 2.0}
    elif kind == "a string action":
        timed[1].action = "forward"
    elif kind == "a bool chunk":
        timed[0].qgf_chunk = np.zeros((N, A), dtype=bool)
    elif kind == "a bool action":
        timed[2].action = torch.zeros(A, dtype=torch.bool)
    return pickle.dumps(timed)


BAD_REPLIES = {
    "chunk (50, 32)": r"normalized chunk has shape \(50, 32\), not \(50, 8\)",
    "all-NaN chunk": r"normalized chunk holds values that are not finite",
    "inf in an action": r"action 3 holds values that are not finite",
    "action (32,)": r"action 0 has shape \(32,\), not \(8,\)",
    "a non-action entry": r"entry 5 is a dict, not a lerobot TimedAction",
    "49 actions": r"it holds 49 actions, not the 50 asked for",
    "not a list": r"it is a dict, not a list of lerobot TimedActions",
    "timesteps of another observation": r"action 0 has timestep 1050, not 50",
    "NaN timestamp": r"action 7 has timestamp nan, not a finite number",
    "NaN q_guided": r"diagnostics' q_guided is nan, not a finite number",
    "a set in the diagnostics": r"diagnostics hold a set",
    "a string action": r"action 1 is a str, not a numeric tensor",
    "a bool chunk": r"normalized chunk is a ndarray, not a numeric array",
    "a bool action": r"action 2 is a Tensor, not a numeric tensor",
}


class HostileServer:
    """lerobot's AsyncInference service on a free loopback port, answering with `_reply(..., self.kind)`."""

    def __init__(self, kind: str = "good", served: dict | str | None = None):
        import grpc
        from lerobot.transport import services_pb2, services_pb2_grpc

        outer = self
        self.kind = kind
        self.served = json.dumps(_served()) if served is None else (served if isinstance(served, str) else json.dumps(served))
        self.timestep = None
        self.sent = threading.Event()

        class Servicer(services_pb2_grpc.AsyncInferenceServicer):
            def Ready(self, request, context):  # noqa: N802
                context.set_trailing_metadata((("qgf-served", outer.served),))
                return services_pb2.Empty()

            def SendPolicyInstructions(self, request, context):  # noqa: N802
                return services_pb2.Empty()

            def SendObservations(self, request_iterator, context):  # noqa: N802
                data = b"".join(item.data for item in request_iterator)
                outer.timestep = pickle.loads(data).timestep  # nosec - our own client's observation
                outer.sent.set()
                return services_pb2.Empty()

            def GetActions(self, request, context):  # noqa: N802
                if not outer.sent.wait(5):
                    return services_pb2.Actions(data=b"")
                outer.sent.clear()
                return services_pb2.Actions(data=_reply(outer.timestep, outer.kind))

        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
        services_pb2_grpc.add_AsyncInferenceServicer_to_server(Servicer(), self.server)
        self.port = self.server.add_insecure_port("127.0.0.1:0")
        self.address = f"127.0.0.1:{self.port}"
        self.server.start()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.server.stop(0)


def test_a_good_reply_is_read_and_every_bad_one_is_one_sentence(tiny_observation):
    from qgf_core.errors import QGFError
    from qgf_core.serve.client import RemoteChunkSource

    with HostileServer() as server:
        remote = RemoteChunkSource(server.address)
        out = remote.next_chunk(tiny_observation, TASK)
        assert out.actions.shape == (N, A) and out.chunk.shape == (N, A) and out.diagnostics["q_guided"] == 0.5
        for kind, sentence in BAD_REPLIES.items():
            server.kind = kind
            with pytest.raises(QGFError) as err:
                remote.next_chunk(tiny_observation, TASK)
            message = str(err.value)
            assert message.startswith(f"The server at {server.address} sent a bad reply to observation #50 ("), (kind, message)
            assert message.endswith("); nothing from it was recorded.") and "\n" not in message, (kind, message)
            assert re.search(sentence, message), (kind, message)
        server.kind = "good"  # a refused reply changed nothing: the next good one is read
        assert remote.next_chunk(tiny_observation, TASK).actions.shape == (N, A)
        remote.close()


@pytest.mark.parametrize("served, problem", [
    ("{not json", "it is not JSON"),
    (json.dumps([1, 2]), "it is a list, not a JSON object"),
    (json.dumps(_served(policy={"name": "p"})), "its policy has no fingerprint"),
    (json.dumps(_served(critic="mine")), "its critic is a str, not an object or null"),
    (json.dumps(_served(action_dim=-1)), "its action_dim is -1"),
])
def test_a_bad_description_of_what_is_served_is_one_sentence(served, problem):
    from qgf_core.errors import QGFError
    from qgf_core.serve.client import RemoteChunkSource

    with HostileServer(served=served) as server:
        with pytest.raises(QGFError) as err:
            RemoteChunkSource(server.address)
    assert str(err.value) == f"The server at {server.address} describes what it serves badly ({problem}); nothing was recorded from it."


def test_record_from_a_server_that_sends_nan_chunks_exits_2_and_records_nothing(tmp_path):
    """Before issue 29 the all-NaN chunk was recorded with exit 0 (100% NaN action column)."""
    with HostileServer("all-NaN chunk") as server:
        out = subprocess.run([sys.executable, "-m", "qgf_cli.main", "record", "--server", server.address, "--episodes", "1",
                              "--timeout-s", "1", "--image-size", "32", "--data-dir", str(tmp_path / "data"), "--name", "nan"],
                             capture_output=True, text=True, cwd=tmp_path, env=ENV, timeout=300)
    text = out.stdout + out.stderr
    assert out.returncode == 2 and "Traceback" not in text, text[-3000:]
    assert f"The server at {server.address} sent a bad reply to observation #0 (its normalized chunk holds values that are not finite)" in text
    root = tmp_path / "data" / "raw" / "nan"
    assert not list(root.glob("data/**/*.parquet"))  # no frame of the episode was saved
    session = json.loads((root / "qgf_session.json").read_text()) if (root / "qgf_session.json").exists() else {"episodes": []}
    assert session["episodes"] == []
