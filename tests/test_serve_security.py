"""The server never runs a payload's code and refuses every malformed request in one bounded sentence.

- `safe_loads` round-trips what lerobot's clients send (pickle protocols 0-5, numpy, torch, builtins)
  and refuses code, class rewiring and memory bombs before anything is built;
- a malicious pickle (its `__reduce__` creates a marker file; the same payload does create it under
  plain `pickle.loads`) sent to SendPolicyInstructions (before and after Ready) and SendObservations
  runs nothing, is answered INVALID_ARGUMENT, and the server still serves;
- a bounded fuzz run over loopback covers each class of malformed request of issue 16 item 6 and
  asserts INVALID_ARGUMENT with a bounded sentence; what passes the door produces a chunk;
- an observation stream over the size limit is refused (RESOURCE_EXHAUSTED) before it is buffered.

Real pieces: the tiny SmolVLA (conftest), lerobot's gRPC stubs and dataclasses, a real server on a free port.
"""

from __future__ import annotations

import json
import os
import pickle
import random
import time
from pathlib import Path

import numpy as np
import pytest

TASK = "put the water bottle into the box"
MAX_DETAILS = 700  # the server cuts every refusal to 600 characters (+ its "... (N characters)" note)


def serve(tiny_policy, tmp_path, **kw):
    from qgf_core.serve import ServeConfig
    from qgf_core.serve.server import start_server

    config = ServeConfig(port=0, critic=None, log_path=tmp_path / "serve.jsonl", log_every=0, device="cpu", **kw)
    return start_server(config, say=lambda line: None, frozen=tiny_policy)


class _RunsCode:
    """Unpickling this object calls open(path, "w"): a marker file appears if the payload ran."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


class _RunsShell:
    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


class _RunsExec:
    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (exec, (f"open({self.path!r}, 'w').close()",))


class _ThroughTorchStorage:
    """torch's stock storage loader (`_load_from_bytes`) unpickles its bytes with weights_only=False."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        import torch

        return (torch.storage._load_from_bytes, (pickle.dumps(_RunsCode(self.path)),))


def malicious_payloads(marker: Path, one_marker_each: bool = False) -> dict[str, bytes]:
    """Each payload creates `marker` (or `marker`-<i>) when plain-unpickled: bare, and inside the protocol's own messages."""
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation

    good_features = {"observation.state": {"dtype": "float32", "shape": (1,), "names": ["j0"]}}
    makers = {
        "open()": lambda m: pickle.dumps(_RunsCode(m)),
        "os.system": lambda m: pickle.dumps(_RunsShell(m)),
        "exec": lambda m: pickle.dumps(_RunsExec(m), protocol=2),
        "torch storage": lambda m: pickle.dumps(_ThroughTorchStorage(m)),
        "inside a TimedObservation": lambda m: pickle.dumps(TimedObservation(timestamp=1.0, timestep=0, observation={"body": _RunsCode(m)}, must_go=True)),
        "inside an object array": lambda m: pickle.dumps(TimedObservation(timestamp=1.0, timestep=0, observation={"x": np.array([_RunsCode(m)], dtype=object)})),
        "inside a RemotePolicyConfig": lambda m: pickle.dumps(RemotePolicyConfig("smolvla", "qgf-served", {**good_features, "x": _RunsExec(m)}, 50, "cpu")),
        "protocol 0": lambda m: pickle.dumps(_RunsCode(m), protocol=0),
    }
    return {name: make(Path(f"{marker}-{i}") if one_marker_each else marker) for i, (name, make) in enumerate(makers.items())}


# --- the restricted unpickler on its own ------------------------------------------------------------


def test_safe_loads_round_trips_the_protocols_messages_at_every_pickle_protocol():
    import torch
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
    from lerobot.utils.feature_utils import hw_to_dataset_features

    from qgf_core.serve.safe_pickle import safe_loads

    raw = {
        "j0.pos": 0.5, "j1.pos": np.float32(-1.25), "j2.pos": np.int64(3), "j3.pos": torch.tensor(2.5),
        "body": np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3), "wrist": torch.arange(12, dtype=torch.uint8).reshape(2, 2, 3),
        "task": "pick", "names": np.array(["a", "bc"]), "extra": {1, 2}, "c": 1 + 2j, "b": b"\x00\x01", "ba": bytearray(b"xy"),
    }
    obs = TimedObservation(timestamp=12.5, timestep=7, observation=raw, must_go=True)
    features = hw_to_dataset_features({"j0.pos": float, "body": (4, 5, 3)}, "observation", use_video=False)
    config = RemotePolicyConfig("smolvla", "qgf-served", features, 50, "cpu", {"a": "b"})
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
        back = safe_loads(pickle.dumps(obs, protocol=protocol), "observation")
        assert type(back) is TimedObservation and (back.timestamp, back.timestep, back.must_go) == (12.5, 7, True)
        got = back.observation
        np.testing.assert_array_equal(got["body"], raw["body"])
        assert torch.equal(got["wrist"], raw["wrist"]) and torch.equal(got["j3.pos"], raw["j3.pos"])
        assert got["j1.pos"] == np.float32(-1.25) and got["j1.pos"].dtype == np.float32 and got["j2.pos"] == 3
        assert list(got["names"]) == ["a", "bc"] and got["extra"] == {1, 2} and got["c"] == 1 + 2j
        assert got["b"] == b"\x00\x01" and got["ba"] == bytearray(b"xy") and got["task"] == "pick"
        assert safe_loads(pickle.dumps(config, protocol=protocol), "policy instructions") == config


def test_safe_loads_refuses_code_class_rewiring_and_memory_bombs(tmp_path):
    from lerobot.async_inference.helpers import TimedObservation

    from qgf_core.serve.safe_pickle import RefusedPayload, safe_loads

    for name, payload in malicious_payloads(tmp_path / "marker").items():
        with pytest.raises(RefusedPayload, match="Refused the observation") as err:
            safe_loads(payload, "observation")
        assert len(str(err.value)) < MAX_DETAILS and "\n" not in str(err.value), name
    assert not (tmp_path / "marker").exists()

    # BUILD on the class itself would rewire TimedObservation for every later payload.
    key = b"get_timestep"
    rewire = (b"\x80\x02clerobot.async_inference.helpers\nTimedObservation\nN}X" + len(key).to_bytes(4, "little") + key
              + b"cbuiltins\nset\ns\x86b.")
    original = TimedObservation.get_timestep
    with pytest.raises(RefusedPayload, match="sets attributes on a type"):
        safe_loads(rewire, "observation")
    assert TimedObservation.get_timestep is original

    import tracemalloc

    terabyte = (10**12).to_bytes(6, "little")
    bombs = {  # 20 bytes of payload each, asking for a terabyte: refused for that reason, before any allocation
        "bytes(10**12)": (b"\x80\x02c__builtin__\nbytes\n\x8a\x06" + terabyte + b"\x85R.", "memory the payload does not contain"),
        "bytearray(10**12)": (b"\x80\x02c__builtin__\nbytearray\n\x8a\x06" + terabyte + b"\x85R.", "memory the payload does not contain"),
        "ndarray((10**12,), object)": (b"\x80\x02cnumpy\nndarray\n\x8a\x06" + terabyte + b"\x85\x85R.", "could not be unpickled"),
    }
    tracemalloc.start()
    try:
        for name, (payload, why) in bombs.items():
            with pytest.raises(RefusedPayload, match=why):
                safe_loads(payload, "observation")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20, f"refusing the bombs allocated {peak / 2**20:.0f} MiB"


def test_the_malicious_payloads_really_run_code_under_plain_pickle(tmp_path):
    """The payloads above are live: plain pickle (what lerobot's stock server calls) runs every one (harmlessly, here)."""
    payloads = malicious_payloads(tmp_path / "control", one_marker_each=True)
    for payload in payloads.values():
        try:
            pickle.loads(payload)  # nosec - our own payloads; each only creates its marker file
        except Exception:  # noqa: BLE001 - the code ran before any later type error
            pass
    ran = {name for i, name in enumerate(payloads) if Path(f"{tmp_path / 'control'}-{i}").exists()}
    assert ran == set(payloads)


# --- the server --------------------------------------------------------------------------------------


def _rpc_error(call):
    import grpc

    with pytest.raises(grpc.RpcError) as err:
        call()
    return err.value


def test_malicious_pickles_run_nothing_on_any_rpc_and_serving_continues(tiny_policy, tiny_observation, tmp_path):
    import grpc
    from lerobot.transport import services_pb2, services_pb2_grpc
    from lerobot.transport.utils import send_bytes_in_chunks

    from qgf_core.serve.client import RemoteChunkSource

    marker = tmp_path / "marker"
    payloads = malicious_payloads(marker)
    running = serve(tiny_policy, tmp_path)
    try:
        channel = grpc.insecure_channel(running.address)
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        refused = 0
        for name, payload in payloads.items():  # before any Ready
            err = _rpc_error(lambda: stub.SendPolicyInstructions(services_pb2.PolicySetup(data=payload), timeout=30))
            assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "nothing in it was run" in err.details(), name
            refused += 1
        remote = RemoteChunkSource(running.address)  # Ready, then valid instructions and one chunk
        assert remote.next_chunk(tiny_observation, TASK).actions.shape == (50, 8)
        for name, payload in payloads.items():
            err = _rpc_error(lambda: stub.SendPolicyInstructions(services_pb2.PolicySetup(data=payload), timeout=30))
            assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, name
            err = _rpc_error(lambda: stub.SendObservations(send_bytes_in_chunks(payload, services_pb2.Observation, silent=True), timeout=30))
            assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "nothing in it was run" in err.details(), name
            refused += 2
        assert not marker.exists()
        out = remote.next_chunk(tiny_observation, TASK)  # the refused instructions changed nothing: still serving
        assert out.actions.shape == (50, 8) and np.isfinite(out.actions).all()
        remote.close()
        channel.close()
    finally:
        running.stop()
    assert not marker.exists()
    records = [json.loads(line) for line in (tmp_path / "serve.jsonl").read_text().splitlines()]
    assert sum(r["event"] == "rejected" for r in records) == refused
    assert sum(r["event"] == "chunk" for r in records) == 2


def _fuzz_cases(good: dict, chunk_size: int, rng: random.Random) -> list[tuple[str, str, object]]:
    """(class, rpc, payload) for each class of malformed request in issue 16 item 6, plus neighbours.

    rpc is "obs" (payload: a TimedObservation or bytes), "stream" (payload: a list of (transfer_state, bytes)),
    or "instructions" (payload: a RemotePolicyConfig or bytes).
    """
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
    from lerobot.transport import services_pb2
    from lerobot.utils.feature_utils import hw_to_dataset_features

    def timed(drop: tuple = (), **fields):
        obs = object.__new__(TimedObservation)
        obs.__dict__.update({"timestamp": time.time(), "timestep": 1, "observation": dict(good), "must_go": True, **fields})
        for name in drop:
            del obs.__dict__[name]
        return obs

    def with_obs(**changes):
        raw = {**good, **changes}
        return timed(observation={k: v for k, v in raw.items() if v is not _DROP})

    state = next(k for k in good if k.endswith(".pos"))  # a state value the client announced
    cam = "body"
    cases: list[tuple[str, str, object]] = []
    for seed in (2**70, 2**63, -1, "3", 1.5, True, [1], np.float64(2.0)):
        cases.append(("noise seed", "obs", with_obs(**{"qgf.noise_seed": seed})))
    for value in (1 + 2j, np.complex64(1), np.array([1.0, 2.0]), np.array([1.0]), np.zeros((2, 2)), "1.0", None, True,
                  {"a": 1}, float("inf"), 1e39, 10**400, np.array("x"), [0.5]):
        cases.append(("state entry", "obs", with_obs(**{state: value})))
    cases.append(("state entry", "obs", with_obs(**{state: _DROP})))
    for step in ("1", [1], None, -1, 1.5, True, 2**64, "x" * 1_000_000):
        cases.append(("timestep", "obs", timed(timestep=step)))
    for stamp in ("now", None, float("nan"), float("inf"), [1.0], True, "y" * 1_000_000):
        cases.append(("timestamp", "obs", timed(timestamp=stamp)))
    cases.append(("bare TimedObservation", "obs", object.__new__(TimedObservation)))
    for name in ("observation", "timestep", "timestamp"):
        cases.append(("bare TimedObservation", "obs", timed(drop=(name,))))
    cases.append(("bare TimedObservation", "obs", timed(evil=1)))
    import torch

    img = good[cam]
    for value in (img.tolist(), "pixels", _DROP, img.astype(np.float32), img[:10], np.array(img, dtype=object),
                  torch.from_numpy(img).to(torch.bfloat16), img[..., :2], np.uint8(3)):
        cases.append(("camera", "obs", with_obs(**{cam: value})))
    for must_go in (np.array([1, 2]), "yes", None):
        cases.append(("must_go", "obs", timed(must_go=must_go)))
    for observation in ([1, 2], None, "x"):
        cases.append(("observation not a dict", "obs", timed(observation=observation)))
    for task in (123, ["a"], "t" * 20_000):
        cases.append(("task", "obs", with_obs(task=task)))
    for payload in ({"not": "a TimedObservation"}, [1, 2], RemotePolicyConfig("smolvla", "x", {}, 50)):
        cases.append(("not a TimedObservation", "obs", pickle.dumps(payload)))
    valid = pickle.dumps(timed())
    for state_value in (0, 7, 99, -3):
        cases.append(("transfer_state", "stream", [(services_pb2.TransferState.TRANSFER_BEGIN, valid[:100]), (state_value, valid[100:])]))
    cases.append(("stream without TRANSFER_END", "stream", [(services_pb2.TransferState.TRANSFER_BEGIN, valid)]))
    cases.append(("stream without TRANSFER_END", "stream", []))
    for _ in range(80):
        cases.append(("truncated pickle", "obs", valid[: rng.randrange(1, len(valid) - 1)]))
    for _ in range(30):
        cases.append(("random bytes", "obs", bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))))

    hw = {k: (tuple(v.shape) if isinstance(v, np.ndarray) else float) for k, v in good.items() if k != "task"}
    features = hw_to_dataset_features(hw, "observation", use_video=False)

    def config(**changes):
        c = RemotePolicyConfig("smolvla", "qgf-served", features, chunk_size, "cpu")
        c.__dict__.update(changes)
        return c

    for n in ("abc", None, float("nan"), 0, -5, 1e9, 10**9, float(chunk_size), True, chunk_size + 1, "z" * 1_000_000):
        cases.append(("actions_per_chunk", "instructions", config(actions_per_chunk=n)))
    for changes in ({"policy_type": 5}, {"pretrained_name_or_path": None}, {"device": 5}, {"rename_map": [1]},
                    {"lerobot_features": "all"}, {"lerobot_features": {1: {}}},
                    {"lerobot_features": {**features, "observation.images.body": {"dtype": "image", "shape": "abc"}}},
                    {"lerobot_features": {**features, "observation.images.body": {"dtype": "image", "shape": (0, 0, 3)}}},
                    {"lerobot_features": {**features, "observation.state": {"dtype": "float32", "shape": (8,), "names": ["a"]}}},
                    {"lerobot_features": {**features, "observation.state": ("float32", 8)}}):
        cases.append(("malformed instructions", "instructions", config(**changes)))
    cases.append(("malformed instructions", "instructions", object.__new__(RemotePolicyConfig)))
    return cases


class _Drop:
    pass


_DROP = _Drop()


def test_fuzz_every_malformed_request_is_invalid_argument_with_a_bounded_sentence(tiny_policy, tiny_observation, tmp_path):
    import grpc
    import torch
    from lerobot.async_inference.helpers import TimedObservation
    from lerobot.transport import services_pb2, services_pb2_grpc
    from lerobot.transport.utils import send_bytes_in_chunks

    from qgf_core.serve.client import RemoteChunkSource

    running = serve(tiny_policy, tmp_path)
    t0 = time.perf_counter()
    classes: dict[str, int] = {}
    try:
        remote = RemoteChunkSource(running.address)
        remote.next_chunk(tiny_observation, TASK)  # announces the cameras and the 8 joints
        good = remote._raw_observation(tiny_observation, TASK)
        stub = services_pb2_grpc.AsyncInferenceStub(remote.channel)
        cases = _fuzz_cases(good, tiny_policy.chunk_size, random.Random(16))
        assert len(cases) >= 200
        for i, (kind, rpc, payload) in enumerate(cases):
            if rpc == "instructions":
                data = payload if isinstance(payload, bytes) else pickle.dumps(payload)
                call = lambda: stub.SendPolicyInstructions(services_pb2.PolicySetup(data=data), timeout=30)  # noqa: E731
            elif rpc == "stream":
                messages = [services_pb2.Observation(transfer_state=s, data=d) for s, d in payload]
                call = lambda: stub.SendObservations(iter(messages), timeout=30)  # noqa: E731
            else:
                data = payload if isinstance(payload, bytes) else pickle.dumps(payload)
                call = lambda: stub.SendObservations(send_bytes_in_chunks(data, services_pb2.Observation, silent=True), timeout=30)  # noqa: E731
            err = _rpc_error(call)
            assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, (kind, i, err.code(), err.details())
            details = err.details()
            assert 20 < len(details) <= MAX_DETAILS and "\n" not in details and "Traceback" not in details, (kind, details[:300])
            classes[kind] = classes.get(kind, 0) + 1
            if i % 25 == 0:  # still serving, the accepted instructions unchanged
                assert remote.next_chunk(tiny_observation, TASK).actions.shape == (50, 8)

        # What passes the door produces a chunk (nothing accepted then dropped): other real number types,
        # tensors, a seed at the top of its range, a long but bounded task.
        names = [k for k in good if k.endswith(".pos")]
        accepted = [
            {names[0]: np.float32(0.1), names[1]: np.int64(1), names[2]: torch.tensor(0.2), names[3]: 1},
            {"body": torch.from_numpy(good["body"]), "qgf.noise_seed": 2**63 - 1, "task": "t" * 9_000},
            {"qgf.noise_seed": np.int32(5), "task": ""},
        ]
        for j, changes in enumerate(accepted):
            obs = TimedObservation(timestamp=time.time(), timestep=10_000 + j, observation={**good, **changes}, must_go=True)
            stub.SendObservations(send_bytes_in_chunks(pickle.dumps(obs), services_pb2.Observation, silent=True), timeout=30)
            timed = remote.receive()
            assert len(timed) == 50 and timed[0].get_timestep() == 10_000 + j
            assert all(np.isfinite(np.asarray(a.get_action())).all() for a in timed)
        out = remote.next_chunk(tiny_observation, TASK)
        assert out.actions.shape == (50, 8) and np.isfinite(out.actions).all()
        remote.close()
    finally:
        running.stop()
    elapsed = time.perf_counter() - t0  # printed below, never asserted: the machine's load is not the server's
    for kind in ("noise seed", "state entry", "timestep", "timestamp", "bare TimedObservation", "camera", "transfer_state",
                 "actions_per_chunk"):
        assert classes.get(kind), kind
    records = [json.loads(line) for line in (tmp_path / "serve.jsonl").read_text().splitlines()]
    rejected = [r for r in records if r["event"] == "rejected"]
    assert len(rejected) == len(cases) and max(len(r["reason"]) for r in rejected) <= MAX_DETAILS
    assert max(len(line) for line in (tmp_path / "serve.jsonl").read_text().splitlines()) < 8192
    print(f"fuzz: {len(cases)} malformed requests in {elapsed:.1f} s, classes {classes}")


def test_oversized_messages_are_refused_before_they_are_buffered(tiny_policy, tiny_observation, tmp_path):
    import grpc
    from lerobot.transport import services_pb2

    from qgf_core.serve.client import RemoteChunkSource

    running = serve(tiny_policy, tmp_path, max_observation_bytes=2**20)
    sent = []

    def stream():  # 1 GB in 2 MB messages, if the server kept reading
        for i in range(500):
            sent.append(i)
            state = services_pb2.TransferState.TRANSFER_BEGIN if i == 0 else services_pb2.TransferState.TRANSFER_MIDDLE
            yield services_pb2.Observation(transfer_state=state, data=b"\x00" * (2**21 - 64))

    try:
        remote = RemoteChunkSource(running.address)
        remote.next_chunk(tiny_observation, TASK)
        err = _rpc_error(lambda: remote.stub.SendObservations(stream(), timeout=60))
        assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "limit of 1 MiB" in err.details()
        assert len(sent) < 20  # refused at the first message over the limit, not after the whole stream
        err = _rpc_error(lambda: remote.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=b"\x80" * (5 * 2**20)), timeout=60))
        assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED  # gRPC's own 4 MiB message limit
        assert remote.next_chunk(tiny_observation, TASK).actions.shape == (50, 8)
        remote.close()
    finally:
        running.stop()


# --- our client reads replies through the same allow-list -----------------------------------------


def test_client_reads_a_qgf_reply_and_refuses_a_hostile_one(tmp_path):
    """A served chunk (TimedActions with the qgf extras) round-trips; a reply that would run code is refused."""
    import torch
    from lerobot.async_inference.helpers import TimedAction
    from lerobot.transport import services_pb2

    from qgf_core.errors import QGFError
    from qgf_core.serve.client import RemoteChunkSource

    timed = [TimedAction(timestamp=1.0 + i, timestep=i, action=torch.full((8,), float(i))) for i in range(3)]
    timed[0].qgf_chunk = np.arange(24, dtype=np.float32).reshape(3, 8)
    timed[0].qgf_diagnostics = {"guided": True, "q_unguided": 0.25, "delta_q": np.float32(0.5), "sample_ms": 3.0, "best": None}
    replies = [pickle.dumps(timed)]

    class Stub:  # stands in for the gRPC stub: GetActions answers the next queued reply
        def GetActions(self, _request):
            return services_pb2.Actions(data=replies.pop(0))

    source = object.__new__(RemoteChunkSource)  # no channel: only `receive` is exercised
    source.host_port, source.timeout_s, source.stub = "127.0.0.1:1", 5.0, Stub()
    source._rpc = lambda what, call, *args: call(*args)
    back = source.receive()
    assert [type(t) for t in back] == [TimedAction] * 3 and [t.get_timestep() for t in back] == [0, 1, 2]
    np.testing.assert_array_equal(back[0].qgf_chunk, timed[0].qgf_chunk)
    assert back[0].qgf_diagnostics == timed[0].qgf_diagnostics and torch.equal(back[2].get_action(), timed[2].get_action())

    marker = tmp_path / "marker"
    replies.append(pickle.dumps([_RunsCode(marker)]))
    with pytest.raises(QGFError, match=r"Refused the reply: it refers to \S*open, .*nothing in it was run \(sent by the server at 127\.0\.0\.1:1\)\.$"):
        source.receive()
    assert not marker.exists()


# --- numpy dtypes: only what numpy itself pickles (issue 29 item 2) --------------------------------


class _ForgedDtype:
    """Pickles as `numpy.dtype(spec)` followed by BUILD with `state` (what a hostile payload writes)."""

    def __init__(self, spec, state):
        self.spec, self.state = spec, state

    def __reduce__(self):
        return (np.dtype, (self.spec, False, True), self.state)


class _ArrayOf:
    """Pickles as a 4-element numpy array whose dtype is `dtype` (a `_ForgedDtype` or a real one)."""

    def __init__(self, dtype, raw=b"\x01\x02\x03\x04"):
        self.dtype, self.raw = dtype, raw

    def __reduce__(self):
        try:
            from numpy._core.multiarray import _reconstruct
        except ImportError:
            from numpy.core.multiarray import _reconstruct
        return (_reconstruct, (np.ndarray, (0,), b"b"), (1, (4,), self.dtype, False, self.raw))


CANONICAL_U1 = (3, "|", None, None, None, -1, -1, 0)
DTYPE_TRICKS = {
    "NPY_ITEM_REFCOUNT flag on uint8": _ForgedDtype("u1", (3, "|", None, None, None, -1, -1, 1)),
    "every flag on uint8": _ForgedDtype("u1", (3, "|", None, None, None, -1, -1, 0xFF)),
    "another item size": _ForgedDtype("u1", (3, "|", None, None, None, 8, -1, 0)),
    "another alignment": _ForgedDtype("u1", (3, "|", None, None, None, -1, 16, 0)),
    "fields on a void": _ForgedDtype("V4", (3, "|", None, ("a",), {"a": (np.dtype("float32"), 0)}, 4, 1, 16)),
    "a subarray": _ForgedDtype("V4", (3, "|", (np.dtype("u1"), (4,)), None, None, 4, 1, 0)),
    "state version 4": _ForgedDtype("u1", (4, "|", None, None, None, -1, -1, 0)),
    "a short state (old numpy form)": _ForgedDtype("u1", (3, "|", None, None, None)),
    "a state that is not a tuple": _ForgedDtype("u1", {"flags": 1}),
    "a structured spec": _ForgedDtype([("a", "u1"), ("b", "u1"), ("c", "u2")], CANONICAL_U1),
    "a byte order numpy never writes": _ForgedDtype("u1", (3, "=", None, None, None, -1, -1, 0)),
}


@pytest.mark.parametrize("trick", sorted(DTYPE_TRICKS))
def test_a_forged_numpy_dtype_state_is_refused(trick):
    """Before issue 29 each of these was built; numpy then failed inside (get_clear_loop) or hung at exit."""
    from lerobot.async_inference.helpers import TimedObservation

    from qgf_core.serve.safe_pickle import RefusedPayload, safe_loads

    forged = DTYPE_TRICKS[trick]
    for payload in (pickle.dumps(forged), pickle.dumps(_ArrayOf(forged)),
                    pickle.dumps(TimedObservation(timestamp=1.0, timestep=0, observation={"body": _ArrayOf(forged)}, must_go=True))):
        with pytest.raises(RefusedPayload, match=r"^Refused the observation: it (sets the state of|builds) a numpy .*; nothing in it was run\.$"):
            safe_loads(payload, "observation")


def test_canonical_dtypes_of_every_byte_order_still_round_trip():
    from qgf_core.serve.safe_pickle import safe_loads

    for dt in ("u1", "<f4", ">f4", ">i8", "<U3", ">U3", "b1", "c8", "S2", "V4", "O"):
        value = np.zeros(3, dtype=dt)
        for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
            data = pickle.dumps(value, protocol=protocol)
            back, plain = safe_loads(data, "observation"), pickle.loads(data)  # nosec - our own array
            assert (back.dtype.str, back.dtype.flags) == (plain.dtype.str, plain.dtype.flags), (dt, protocol)
            np.testing.assert_array_equal(back, plain)
            assert safe_loads(pickle.dumps(np.dtype(dt), protocol=protocol)) == np.dtype(dt)
    assert safe_loads(pickle.dumps(_ArrayOf(_ForgedDtype("u1", CANONICAL_U1)))).tolist() == [1, 2, 3, 4]


# --- bounds at the door (issue 29 item 7) -----------------------------------------------------------


def test_absurd_states_timestamps_and_a_missing_task_are_refused_and_bounds_are_configurable(tiny_policy, tiny_observation, tmp_path):
    """Before issue 29 a state of 1e30 was served (Q = 2.7e28 in the log), timestamps -1 and 1e300 and no task too."""
    import grpc
    from lerobot.async_inference.helpers import TimedObservation
    from lerobot.transport import services_pb2
    from lerobot.transport.utils import send_bytes_in_chunks

    from qgf_core.errors import QGFError
    from qgf_core.serve import ServeConfig
    from qgf_core.serve.client import RemoteChunkSource

    for bad in ({"max_abs_state": float("nan")}, {"max_abs_state": 0}, {"max_timestamp_s": float("inf")}):
        with pytest.raises(QGFError, match=f"ServeConfig.{next(iter(bad))} must be a positive finite number"):
            ServeConfig(**bad)

    def send(remote, good, step, stamp=None, drop=(), **changes):
        raw = {k: v for k, v in {**good, **changes}.items() if k not in drop}
        obs = TimedObservation(timestamp=time.time() if stamp is None else stamp, timestep=step, observation=raw, must_go=True)
        return remote.stub.SendObservations(send_bytes_in_chunks(pickle.dumps(obs), services_pb2.Observation, silent=True), timeout=30)

    running = serve(tiny_policy, tmp_path)
    try:
        remote = RemoteChunkSource(running.address)
        remote.next_chunk(tiny_observation, TASK)
        good = remote._raw_observation(tiny_observation, TASK)
        joint = next(k for k in good if k.endswith(".pos"))
        refused = {
            "state 1e30": dict(changes={joint: 1e30}, says=f"state value '{joint}' is 1e+30, beyond this server's bound of +-1e+06"),
            "state 3e38": dict(changes={joint: np.float32(3e38)}, says="beyond this server's bound of +-1e+06"),
            "state -2e6": dict(changes={joint: -2e6}, says="is -2e+06, beyond this server's bound"),
            "timestamp -1": dict(stamp=-1.0, says="has timestamp -1; it must be seconds since the epoch as time.time() gives them, from 0 to 4.29497e+09"),
            "timestamp 1e300": dict(stamp=1e300, says="has timestamp 1e+300"),
            "no task": dict(drop=("task",), says="has no task; send the instruction text under 'task'"),
            "task None": dict(changes={"task": None}, says="task is a NoneType; it must be the instruction text"),
        }
        for name, case in refused.items():
            err = _rpc_error(lambda: send(remote, good, 7, case.get("stamp"), case.get("drop", ()), **case.get("changes", {})))
            assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and case["says"] in err.details(), (name, err.details())
        for step, (stamp, changes) in enumerate([(0.0, {joint: 1e5}), (None, {"task": ""}), (2.0**32, {joint: -1e6})]):
            send(remote, good, 100 + step, stamp, **changes)  # inside the bounds: served, "" is the policy's own task
            assert len(remote.receive()) == 50
        remote.close()
    finally:
        running.stop()

    running = serve(tiny_policy, tmp_path, max_abs_state=1e31, max_timestamp_s=1e301)  # a robot that needs more
    try:
        remote = RemoteChunkSource(running.address)
        remote.next_chunk(tiny_observation, TASK)
        send(remote, good, 3, 1e300, **{joint: 1e30})
        assert len(remote.receive()) == 50
        remote.close()
    finally:
        running.stop()
