"""`RemoteChunkSource`: the recorder's ChunkSource, answered by a `qgf serve` server over lerobot's protocol.

It speaks exactly what lerobot's `robot_client` speaks (lerobot's generated gRPC stubs, pickled
`RemotePolicyConfig`, `TimedObservation`, list of `TimedAction`), one observation at a time:
SendObservations (must_go) then GetActions. So an episode recorded through it is an episode of the
served path. The simulator's policy-keyed observation is turned into a robot's raw dict (one float
per state name, one image per camera) and announced with lerobot's `hw_to_dataset_features`.

The normalized chunk and the guidance diagnostics come back as extra attributes of the first
`TimedAction` (`qgf_chunk`, `qgf_diagnostics`), which only a qgf server sets. Replies are unpickled
through the server's own allow-list (`safe_pickle`), so a hostile server cannot run code here, and
then checked as strictly as the server checks requests (`reply_problem`: a list of exactly
actions_per_chunk TimedActions with consecutive timesteps from the observation's, finite timestamps,
every action and the normalized chunk finite numbers of shape (action_dim,) and (actions_per_chunk,
action_dim), diagnostics a small JSON-like dict with finite numbers); so is Ready's description of
what is served. A bad reply is one sentence naming the server, and nothing from it is recorded (the
recorder drops the episode in progress).
"""

from __future__ import annotations

import math
import numbers
import pickle  # nosec - what we send; replies are read through safe_pickle's allow-list
import time
from typing import Any

import numpy as np

from qgf_core.errors import QGFError
from qgf_core.rollouts.sources import ChunkOutput
from qgf_core.serve.configuration_serve import SERVED_METADATA, SERVED_POLICY

# Names under which the simulator's 8 state values travel (7 joints + gripper), like a lerobot robot's motors.
from qgf_core.sim.configuration_sim import STATE_NAMES as SIM_STATE_NAMES

IMAGES_PREFIX = "observation.images."
STATE_KEY = "observation.state"
MAX_DIAGNOSTIC_ITEMS = 20_000  # numbers and strings in one chunk's diagnostics (best-of-64 series are ~1,000)
Q_KEYS = ("q_unguided", "q_guided", "delta_q")


def _array(value: Any) -> np.ndarray | None:
    """A numeric numpy array of a numpy array or torch tensor; None for anything else."""
    if hasattr(value, "detach") and type(value).__module__.startswith("torch"):
        try:
            tensor = value.detach().cpu()
            if str(tensor.dtype) in ("torch.bfloat16", "torch.float16"):  # numpy has no bfloat16
                tensor = tensor.float()
            value = tensor.numpy()  # a bool tensor stays bool, and is refused below like a numpy one
        except Exception:  # noqa: BLE001 - a tensor numpy cannot hold is not an action
            return None
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "iuf":
        return None
    return value


def _finite_number(value: Any) -> bool:
    if not isinstance(value, numbers.Real) or isinstance(value, (bool, np.bool_)):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:  # an int beyond any float
        return False


def _diagnostics_problem(diagnostics: Any) -> str | None:
    """None for a dict of JSON-like values (finite numbers, str, bool, None, lists, dicts) of bounded size."""
    if diagnostics is None:
        return None
    if not isinstance(diagnostics, dict):
        return f"its diagnostics are a {type(diagnostics).__name__}, not a dict"
    for key in Q_KEYS:
        if diagnostics.get(key) is not None and not _finite_number(diagnostics[key]):
            return f"its diagnostics' {key} is {str(diagnostics[key])[:40]}, not a finite number"
    todo, seen = [diagnostics], 0
    while todo:
        item = todo.pop()
        seen += 1
        if seen > MAX_DIAGNOSTIC_ITEMS:
            return f"its diagnostics hold more than {MAX_DIAGNOSTIC_ITEMS} values"
        if isinstance(item, dict):
            if not all(isinstance(k, str) for k in item):
                return "its diagnostics have keys that are not strings"
            todo.extend(item.values())
        elif isinstance(item, (list, tuple)):
            todo.extend(item)
        elif isinstance(item, np.ndarray) and item.dtype.kind in "iuf" and item.size <= MAX_DIAGNOSTIC_ITEMS:
            if not np.isfinite(item).all():
                return "its diagnostics hold a number that is not finite"
        elif item is None or isinstance(item, (str, bool, np.bool_)):
            continue
        elif isinstance(item, numbers.Real):
            if not _finite_number(item):
                return "its diagnostics hold a number that is not finite"
        else:
            return f"its diagnostics hold a {type(item).__name__}"
    return None


def reply_problem(timed: Any, *, actions_per_chunk: int, action_dim: int | None, timestep: int) -> str | None:
    """What is wrong with a GetActions reply to the observation sent at `timestep` (None: a good qgf chunk)."""
    from lerobot.async_inference.helpers import TimedAction

    if not isinstance(timed, list):
        return f"it is a {type(timed).__name__}, not a list of lerobot TimedActions"
    if len(timed) != actions_per_chunk:
        return f"it holds {len(timed)} actions, not the {actions_per_chunk} asked for"
    for i, action in enumerate(timed):
        if type(action) is not TimedAction:
            return f"entry {i} is a {type(action).__name__}, not a lerobot TimedAction"
        step, stamp = getattr(action, "timestep", None), getattr(action, "timestamp", None)
        if not isinstance(step, (int, np.integer)) or isinstance(step, (bool, np.bool_)) or int(step) != timestep + i:
            return f"action {i} has timestep {str(step)[:40]}, not {timestep + i}"
        if not _finite_number(stamp):
            return f"action {i} has timestamp {str(stamp)[:40]}, not a finite number"
        values = _array(getattr(action, "action", None))
        if values is None:
            return f"action {i} is a {type(getattr(action, 'action', None)).__name__}, not a numeric tensor"
        action_dim = values.shape[0] if action_dim is None and values.ndim == 1 else action_dim
        if values.shape != (action_dim,):
            return f"action {i} has shape {tuple(values.shape)}, not ({action_dim},)"
        if not np.isfinite(values).all():
            return f"action {i} holds values that are not finite"
    if not hasattr(timed[0], "qgf_chunk"):
        return None  # not a qgf server: `next_chunk` says so
    chunk = _array(timed[0].qgf_chunk)
    if chunk is None:
        return f"its normalized chunk is a {type(timed[0].qgf_chunk).__name__}, not a numeric array"
    if chunk.shape != (actions_per_chunk, action_dim):
        return f"its normalized chunk has shape {tuple(chunk.shape)}, not ({actions_per_chunk}, {action_dim})"
    if not np.isfinite(chunk).all():
        return "its normalized chunk holds values that are not finite"
    return _diagnostics_problem(getattr(timed[0], "qgf_diagnostics", None))


def served_problem(served: Any) -> str | None:
    """What is wrong with Ready's `qgf-served` description (what the session will record as policy and critic)."""
    if not isinstance(served, dict):
        return f"it is a {type(served).__name__}, not a JSON object"
    policy = served.get("policy")
    if not isinstance(policy, dict) or not isinstance(policy.get("fingerprint"), str) or not policy["fingerprint"]:
        return "its policy has no fingerprint"
    for key in ("critic", "guidance"):
        if served.get(key) is not None and not isinstance(served[key], dict):
            return f"its {key} is a {type(served[key]).__name__}, not an object or null"
    cameras = served.get("cameras")
    if cameras is not None and (not isinstance(cameras, list) or not all(isinstance(c, str) for c in cameras)):
        return "its cameras are not a list of names"
    dim = served.get("action_dim")
    if dim is not None and (not isinstance(dim, int) or isinstance(dim, bool) or not 1 <= dim <= 4096):
        return f"its action_dim is {str(dim)[:40]}"
    return None


class RemoteChunkSource:
    """ChunkSource over gRPC: `next_chunk(observation, task) -> ChunkOutput` from a `qgf serve` at host:port."""

    def __init__(
        self,
        host_port: str,
        *,
        policy: str = SERVED_POLICY,
        state_names: tuple[str, ...] | None = None,
        actions_per_chunk: int = 50,
        timeout_s: float = 30.0,
    ):
        import grpc
        from lerobot.transport import services_pb2_grpc
        from lerobot.transport.utils import grpc_channel_options

        self.host_port = host_port
        self.policy = policy
        self.state_names = state_names
        self.actions_per_chunk = actions_per_chunk
        self.timeout_s = timeout_s
        self.channel = grpc.insecure_channel(host_port, grpc_channel_options())
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)
        self._features: dict | None = None
        self._timestep = 0
        self._seed: int | None = None
        served = self._ready()
        self.served = served
        self.policy_identity: dict = served["policy"]  # what the recorder stores in the session
        self.critic_identity: dict | None = served.get("critic")
        self.guidance: dict | None = served.get("guidance")
        self.camera_keys: list[str] = list(served.get("cameras") or [])

    # ------------------------------------------------------------------ protocol helpers

    def _rpc(self, what: str, call, *args):
        import grpc

        try:
            return call(*args, timeout=self.timeout_s)
        except grpc.RpcError as exc:
            code = exc.code()
            if code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED):
                raise QGFError(f"No qgf server answered at {self.host_port} ({what}: {code.name}); start one with `qgf serve` or check --server.") from None
            raise QGFError(f"The server at {self.host_port} refused {what}: {exc.details()}") from None

    def _raw_observation(self, observation: dict[str, Any], task: str) -> dict[str, Any]:
        state = np.asarray(observation[STATE_KEY], dtype=np.float32).reshape(-1)
        names = self.state_names or (SIM_STATE_NAMES if state.shape[0] == len(SIM_STATE_NAMES) else tuple(f"state_{i}" for i in range(state.shape[0])))
        if len(names) != state.shape[0]:
            raise QGFError(f"The observation has {state.shape[0]} state values but {len(names)} state names were given.")
        raw: dict[str, Any] = {name: float(v) for name, v in zip(names, state)}
        for key, value in observation.items():
            if key.startswith(IMAGES_PREFIX):
                raw[key.removeprefix(IMAGES_PREFIX)] = np.asarray(value)
        raw["task"] = task
        return raw

    def _ready(self) -> dict:
        """Ready (the handshake every lerobot client starts with); a qgf server answers with what it serves."""
        import json

        from lerobot.transport import services_pb2

        _, call = self._rpc("Ready", self.stub.Ready.with_call, services_pb2.Empty())
        for key, value in call.trailing_metadata() or ():
            if key == SERVED_METADATA:
                try:
                    served = json.loads(value)
                except (ValueError, TypeError):
                    served = None
                problem = "it is not JSON" if served is None else served_problem(served)
                if problem:
                    raise QGFError(f"The server at {self.host_port} describes what it serves badly ({problem}); nothing was recorded from it.")
                return served
        raise QGFError(f"The server at {self.host_port} answers lerobot's protocol but is not a qgf server; start it with `qgf serve`.")

    def _connect(self, raw: dict[str, Any]) -> None:
        """SendPolicyInstructions, announcing this observation's cameras and state like a lerobot robot."""
        from lerobot.async_inference.helpers import RemotePolicyConfig
        from lerobot.transport import services_pb2
        from lerobot.utils.feature_utils import hw_to_dataset_features

        hw = {k: (tuple(v.shape) if isinstance(v, np.ndarray) else float) for k, v in raw.items() if k != "task"}
        features = hw_to_dataset_features(hw, "observation", use_video=False)
        config = RemotePolicyConfig("smolvla", self.policy, features, self.actions_per_chunk, "cpu")
        self._rpc("the policy instructions", self.stub.SendPolicyInstructions, services_pb2.PolicySetup(data=pickle.dumps(config)))
        self._features = features

    # ------------------------------------------------------------------ ChunkSource

    def start_episode(self, seed: int | None) -> None:
        """The server reseeds its noise from the next observation's `qgf.noise_seed` (reproducible episodes)."""
        self._seed = None if seed is None else int(seed)

    def send(self, raw: dict[str, Any]) -> None:
        """Send one raw observation (must_go, so the server never skips it)."""
        from lerobot.async_inference.helpers import TimedObservation
        from lerobot.transport import services_pb2
        from lerobot.transport.utils import send_bytes_in_chunks

        obs = TimedObservation(timestamp=time.time(), timestep=self._timestep, observation=raw, must_go=True)
        payload = pickle.dumps(obs)  # nosec
        self._rpc(f"observation #{self._timestep}", self.stub.SendObservations, send_bytes_in_chunks(payload, services_pb2.Observation, silent=True))

    def receive(self) -> list:
        """GetActions until the chunk comes (the server answers empty while it waits for an observation)."""
        from lerobot.transport import services_pb2

        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            reply = self._rpc("GetActions", self.stub.GetActions, services_pb2.Empty())
            if reply.data:
                from qgf_core.serve.safe_pickle import RefusedPayload, safe_loads

                try:  # the same allow-list the server applies: a reply cannot run code here either
                    return safe_loads(reply.data, "reply")
                except RefusedPayload as exc:
                    raise QGFError(f"{str(exc).rstrip('.')} (sent by the server at {self.host_port}).") from None
        raise QGFError(f"The server at {self.host_port} sent no chunk within {self.timeout_s:.0f} s; see its console for the error.")

    def next_chunk(self, observation: dict[str, Any], task: str) -> ChunkOutput:
        raw = self._raw_observation(observation, task)
        if self._features is None:
            self._connect(raw)
        if self._seed is not None:
            raw["qgf.noise_seed"] = self._seed
            self._seed = None
        sent = self._timestep
        self.send(raw)
        timed = self.receive()
        problem = reply_problem(timed, actions_per_chunk=self.actions_per_chunk, action_dim=self.served.get("action_dim"), timestep=sent)
        if problem:
            raise QGFError(f"The server at {self.host_port} sent a bad reply to observation #{sent} ({problem}); nothing from it was recorded.")
        self._timestep += len(timed)
        if not hasattr(timed[0], "qgf_chunk"):
            raise QGFError(f"The server at {self.host_port} is not a qgf server (its actions carry no normalized chunk); start it with `qgf serve`.")
        actions = np.stack([_array(a.get_action()).astype(np.float32) for a in timed])
        chunk = _array(timed[0].qgf_chunk).astype(np.float32)
        diagnostics = getattr(timed[0], "qgf_diagnostics", None)
        # Like the in-process source: diagnostics only when a critic scored the chunk.
        scored = diagnostics is not None and diagnostics.get("q_unguided") is not None or (diagnostics or {}).get("q_guided") is not None
        return ChunkOutput(actions=actions, chunk=chunk, diagnostics=diagnostics if scored else None)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
