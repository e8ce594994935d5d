"""`QGFPolicyServer`: lerobot's async-inference `PolicyServer`, serving the frozen SmolVLA with QGF guidance.

The stock `robot_client` (any robot lerobot drives) talks to it unchanged: Ready ->
SendPolicyInstructions -> SendObservations / GetActions, every payload a pickle. What changes is on
this side only:

- every payload is unpickled by `safe_pickle.safe_loads`, whose allow-list holds only what the
  protocol carries (lerobot's dataclasses, numpy arrays, torch tensors, plain builtins): a payload
  that names anything else is refused before it is built (INVALID_ARGUMENT), so it cannot run code;
  one gRPC message is at most 4 MiB and one observation stream at most `max_observation_bytes`;
- the policy (and the critic it belongs to) is loaded once at start-up through `load_policy` /
  `load_critic`; SendPolicyInstructions checks that the client asks for that policy and announces
  the cameras and state the policy needs, instead of loading whatever it names;
- every observation is checked (`validation.check_observation`: every field the prediction reads);
  a bad one is answered with INVALID_ARGUMENT and one sentence of bounded length, and the server
  keeps serving; one that passes produces a chunk;
- a chunk is `FrozenPolicy.sample_chunk` (the same call `qgf record` makes in process) with the critic
  and guidance config: the visual tokens come from that same forward pass (one image encoding per chunk, shared by policy and critic);
- every chunk is logged (latency split into policy and guidance time, Q before / after guidance) to
  JSONL, with a summary line every N chunks;
- the first returned `TimedAction` also carries `qgf_chunk` (the normalized chunk, numpy (n, A)) and
  `qgf_diagnostics`; a stock client ignores them, `RemoteChunkSource` records them.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import threading
import time
from concurrent import futures
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import grpc
import torch


def _import_policy_server():
    """lerobot's PolicyServer, imported without the ./logs/policy_server_<time>.log its class body creates."""
    from lerobot.async_inference import helpers

    if "lerobot.async_inference.policy_server" not in sys.modules:
        original = helpers.get_logger
        helpers.get_logger = lambda name, log_to_file=True: original(name, log_to_file=False)
        try:
            import lerobot.async_inference.policy_server  # noqa: F401
        finally:
            helpers.get_logger = original
    from lerobot.async_inference import policy_server

    return policy_server


_ps = _import_policy_server()
PolicyServer = _ps.PolicyServer

from lerobot.async_inference.configs import PolicyServerConfig  # noqa: E402
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation  # noqa: E402,F401
from lerobot.transport import services_pb2, services_pb2_grpc  # noqa: E402
from lerobot.utils.feature_utils import build_dataset_frame  # noqa: E402

from qgf_core.errors import QGFError  # noqa: E402
from qgf_core.serve.chunk_log import ChunkLog  # noqa: E402
from qgf_core.serve.configuration_serve import (  # noqa: E402
    DEFAULT_PORT,
    MAX_OBSERVATION_BYTES,
    SERVED_METADATA,
    SERVED_POLICY,
    ServeConfig,
    check_bind_address,
    default_log_path,
)
from qgf_core.serve.safe_pickle import RefusedPayload, safe_loads, short  # noqa: E402
from qgf_core.serve.validation import check_instructions, check_observation, check_policy_config  # noqa: E402

MAX_MESSAGE_BYTES = 4 * 1024 * 1024  # one gRPC message; lerobot streams observations in 2 MB chunks
MAX_REFUSAL_CHARS = 600  # a refusal sentence, client text included (gRPC metadata holds 8 KB)
_TRANSFER_BEGIN, _TRANSFER_MIDDLE, _TRANSFER_END = (
    services_pb2.TransferState.TRANSFER_BEGIN, services_pb2.TransferState.TRANSFER_MIDDLE, services_pb2.TransferState.TRANSFER_END,
)


def _sync(device) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


class _MarkBackward(torch.autograd.Function):
    """Identity on Q whose backward notes when the critic's gradient computation starts."""

    @staticmethod
    def forward(ctx, q, clock):
        ctx.clock = clock
        return q.view_as(q)

    @staticmethod
    def backward(ctx, grad):
        ctx.clock.backward_started()
        return grad, None


class TimedCritic:
    """The critic, with the time spent in it (forward passes and their gradients) added up per chunk.

    Guidance time = time inside this wrapper; policy time = the rest of sampling. Everything else is
    delegated to the wrapped critic, so the guided sampler sees the same module.
    """

    def __init__(self, critic, device):
        self.critic = critic
        self.device = device
        self.seconds = 0.0
        self._backward_t0 = 0.0

    def __getattr__(self, name):  # training / eval / train / qgf_config ... of the wrapped critic
        return getattr(self.__dict__["critic"], name)

    def __call__(self, state, tokens, actions):
        _sync(self.device)
        t0 = time.perf_counter()
        q = self.critic(state, tokens, actions)
        if actions.requires_grad and torch.is_grad_enabled():
            q = _MarkBackward.apply(q, self)
            actions.register_hook(self._backward_done)  # fires once d q / d actions is computed
        _sync(self.device)
        self.seconds += time.perf_counter() - t0
        return q

    def backward_started(self) -> None:
        _sync(self.device)
        self._backward_t0 = time.perf_counter()

    def _backward_done(self, grad):
        _sync(self.device)
        self.seconds += time.perf_counter() - self._backward_t0
        return None


class QGFPolicyServer(PolicyServer):
    """lerobot's PolicyServer with a preloaded frozen SmolVLA, QGF guidance, checks and a chunk log."""

    prefix = "qgf_serve"
    logger = logging.getLogger("qgf.serve")  # lerobot's INFO line per observation would drown the summary

    def __init__(
        self,
        frozen,
        critic=None,
        guidance=None,
        *,
        fps: int = 15,
        obs_queue_timeout: float = 2.0,
        noise_seed: int | None = None,
        chunk_log: ChunkLog | None = None,
        log_every: int = 10,
        say: Callable[[str], None] = print,
        critic_dir: Path | None = None,
        max_observation_bytes: int = MAX_OBSERVATION_BYTES,
    ):
        super().__init__(PolicyServerConfig(port=DEFAULT_PORT, fps=fps, inference_latency=0.0, obs_queue_timeout=obs_queue_timeout))
        self.logger.setLevel(logging.WARNING)
        self.frozen = frozen
        self.critic = TimedCritic(critic, frozen.device) if critic is not None else None
        self.guidance = guidance if critic is not None else None
        self.critic_dir = critic_dir
        # What the stock PolicyServer would have set in SendPolicyInstructions.
        self.policy = frozen.policy
        self.policy_type = "smolvla"
        self.device = frozen.device
        self.preprocessor, self.postprocessor = frozen.preprocessor, frozen.postprocessor
        self.actions_per_chunk = frozen.chunk_size
        self.rename_map: dict[str, str] = {}
        self.noise_seed = noise_seed
        self.generator = torch.Generator(device="cpu")
        self._reseed()
        self.chunk_log = chunk_log or ChunkLog(None)
        self.log_every = log_every
        self.say = say
        self._predict_lock = threading.Lock()  # one model, one noise generator: one chunk at a time
        self._served_json = json.dumps(self.served())
        self.max_observation_bytes = int(max_observation_bytes)

    # ------------------------------------------------------------------ protocol

    def _reseed(self) -> None:
        if self.noise_seed is not None:
            self.generator.manual_seed(int(self.noise_seed))
        else:
            self.generator.seed()

    def _refuse(self, context, code, message: str):
        message = short(message, MAX_REFUSAL_CHARS)
        self.logger.warning(message)
        self.chunk_log.reject(message, context.peer())
        context.abort(code, message)  # raises: gRPC answers the client with this status and sentence

    def served(self) -> dict:
        """What this server serves, sent to clients as `qgf-served` metadata on Ready (stock clients ignore it)."""
        from qgf_core.critic.artifact import critic_identity

        return {
            "policy": self.frozen.identity,
            "critic": critic_identity(self.critic_dir) if self.critic_dir is not None else None,
            "guidance": self.guidance.to_dict() if self.guidance is not None else None,
            "cameras": list(self.frozen.camera_keys),
            "state_dim": self.frozen.state_dim,
            "chunk_size": self.frozen.chunk_size,
        }

    def Ready(self, request, context):  # noqa: N802
        out = super().Ready(request, context)
        self._reseed()  # a new client starts from the same noise stream
        self.chunk_log.event("ready", client=context.peer())
        context.set_trailing_metadata(((SERVED_METADATA, self._served_json),))
        return out

    def served_policy_mismatch(self, spec: str) -> str | None:
        """None when `spec` names the served policy (path, name, same weights, or SERVED_POLICY)."""
        ident = self.frozen.identity
        if spec in (SERVED_POLICY, ident.get("path"), ident.get("name")):
            return None
        try:  # a client's path: too long, a NUL byte, unreadable ... is simply not the served policy
            path = Path(str(spec)).expanduser()
            served = Path(str(ident.get("path"))).expanduser()
            if path.exists() and served.exists() and path.resolve() == served.resolve():
                return None
            if (path / "model.safetensors").is_file():
                from qgf_core.policy.loading import policy_identity

                if policy_identity(path)["fingerprint"] == ident.get("fingerprint"):
                    return None
        except (OSError, ValueError, RuntimeError):
            pass
        guided = f" guided by critic {self.critic_dir.name}" if self.critic_dir else ""
        return (
            f"This server serves policy {ident.get('name')!r} (fingerprint {ident.get('fingerprint')}){guided}, not {short(spec)!r}; "
            f"start the robot client with --pretrained_name_or_path={ident.get('path')} (or {SERVED_POLICY})."
        )

    def _check(self, what: str, check, *args) -> str | None:
        """A validation function's sentence; a check that itself fails is still the client's payload, never UNKNOWN."""
        try:
            return check(*args)
        except Exception as exc:  # noqa: BLE001
            return f"The {what} could not be checked ({type(exc).__name__}: {short(str(exc), 120)}); send what lerobot's robot client sends."

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        if not self.running:
            self._refuse(context, grpc.StatusCode.FAILED_PRECONDITION, "The server is resetting; call Ready before sending policy instructions.")
        try:
            specs = safe_loads(request.data, "policy instructions")  # never plain pickle: a payload must not run code
        except RefusedPayload as exc:
            self._refuse(context, grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        problem = self._check("policy instructions", check_policy_config, specs, self.frozen.chunk_size)
        if problem:
            self._refuse(context, grpc.StatusCode.INVALID_ARGUMENT, problem)
        if specs.policy_type != "smolvla":
            self._refuse(context, grpc.StatusCode.INVALID_ARGUMENT, f"This server serves a SmolVLA; start the robot client with --policy_type=smolvla (got {short(specs.policy_type)!r}).")
        rename_map = dict(getattr(specs, "rename_map", None) or {})
        problem = self.served_policy_mismatch(specs.pretrained_name_or_path) or self._check(
            "policy instructions", check_instructions, specs.lerobot_features, self.frozen.camera_keys, self.frozen.state_dim, rename_map
        )
        if problem:
            self._refuse(context, grpc.StatusCode.FAILED_PRECONDITION, problem)
        device = getattr(specs, "device", "cpu")
        if str(device) != str(self.frozen.device):
            self.logger.warning(f"The client asked for device {short(device)!r}; this server runs the policy on {self.frozen.device!r}.")
        self.lerobot_features = specs.lerobot_features
        self.rename_map = rename_map
        self.actions_per_chunk = int(specs.actions_per_chunk)  # checked: 1 <= n <= chunk_size, refused otherwise
        self.chunk_log.event("instructions", client=context.peer(), policy=short(specs.pretrained_name_or_path), actions_per_chunk=self.actions_per_chunk)
        return services_pb2.Empty()

    def _receive_observation(self, request_iterator, context) -> bytearray:
        """lerobot's chunked stream (TRANSFER_BEGIN / _MIDDLE / _END), capped at max_observation_bytes."""
        buffer = bytearray()
        for item in request_iterator:
            if self.shutdown_event.is_set():
                self._refuse(context, grpc.StatusCode.UNAVAILABLE, "The server was reset by a new client (Ready) or is stopping; this observation was not used, send it again.")
            state = item.transfer_state
            if state not in (_TRANSFER_BEGIN, _TRANSFER_MIDDLE, _TRANSFER_END):
                self._refuse(
                    context, grpc.StatusCode.INVALID_ARGUMENT,
                    f"The observation stream has transfer_state {short(state)}; lerobot sends TRANSFER_BEGIN, TRANSFER_MIDDLE, then TRANSFER_END.",
                )
            if state == _TRANSFER_BEGIN:
                buffer.clear()
            if len(buffer) + len(item.data) > self.max_observation_bytes:
                self._refuse(
                    context, grpc.StatusCode.RESOURCE_EXHAUSTED,
                    f"The observation is larger than this server's limit of {self.max_observation_bytes / 2**20:g} MiB; "
                    "send smaller camera frames (or raise ServeConfig.max_observation_bytes).",
                )
            buffer += item.data
            if state == _TRANSFER_END:
                return buffer
        self._refuse(context, grpc.StatusCode.INVALID_ARGUMENT, "The observation stream ended before TRANSFER_END; send it with lerobot's send_bytes_in_chunks.")

    def SendObservations(self, request_iterator, context):  # noqa: N802
        if self.lerobot_features is None:
            self._refuse(context, grpc.StatusCode.FAILED_PRECONDITION, "No policy instructions yet; send SendPolicyInstructions (the robot client does it in start()) before observations.")
        data = self._receive_observation(request_iterator, context)
        try:
            observation = safe_loads(data, "observation")  # never plain pickle: a payload must not run code
        except RefusedPayload as exc:
            self._refuse(context, grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        problem = self._check("observation", check_observation, observation, self.lerobot_features, self.frozen.camera_keys, self.rename_map)
        if problem:
            self._refuse(context, grpc.StatusCode.INVALID_ARGUMENT, problem)
        self.fps_tracker.calculate_fps_metrics(observation.get_timestamp())
        self._enqueue_observation(observation)
        return services_pb2.Empty()

    # ------------------------------------------------------------------ one chunk

    def _policy_observation(self, raw: dict) -> dict:
        """The robot's raw dict -> {"observation.images.<cam>": uint8 HxWx3, "observation.state": (S,)}."""
        frame = build_dataset_frame(self.lerobot_features, raw, prefix="observation")
        frame = {self.rename_map.get(k, k): v for k, v in frame.items()}
        return {k: (v.detach().cpu().numpy() if hasattr(v, "detach") else v) for k, v in frame.items()}

    def _predict_action_chunk(self, observation_t: TimedObservation) -> list[TimedAction]:
        with self._predict_lock:
            return self._predict_locked(observation_t)

    def _predict_locked(self, observation_t: TimedObservation) -> list[TimedAction]:
        frozen = self.frozen
        raw = observation_t.get_observation()
        t0 = time.perf_counter()
        # The stock client sends task "" when none is configured; SmolVLA then gets the policy's own task.
        task = raw.get("task") if isinstance(raw.get("task"), str) and raw.get("task").strip() else frozen.task
        if raw.get("qgf.noise_seed") is not None:  # a qgf client starting an episode: reproducible noise
            self.generator.manual_seed(int(raw["qgf.noise_seed"]))
        observation = self._policy_observation(raw)
        if self.critic is not None:
            self.critic.seconds = 0.0
        # The same call `qgf record` makes in process: a served and a local episode are the same code.
        out = frozen.sample_chunk(observation, self.generator, critic=self.critic, guidance=self.guidance, task=task)
        n = self.actions_per_chunk
        self.last_processed_obs = observation_t
        timed = self._time_action_chunk(observation_t.get_timestamp(), list(torch.from_numpy(out.actions[:n])), observation_t.get_timestep())
        diagnostics = out.diagnostics or {"guided": False, "q_unguided": None, "q_guided": None, "delta_q": None}
        # Extra attribute, ignored by lerobot's client, recorded by ours: the whole normalized chunk as one
        # numpy array on the first action (50 more pickled tensors would double the payload's cost).
        timed[0].qgf_chunk = out.chunk[:n]
        guidance_s = self.critic.seconds if self.critic is not None else 0.0
        sample_ms = out.timing["sample_ms"]
        timing = {
            "total_ms": 1000 * (time.perf_counter() - t0),
            "preprocess_ms": out.timing["preprocess_ms"],
            "sample_ms": sample_ms,
            "policy_ms": sample_ms - 1000 * guidance_s,
            "guidance_ms": 1000 * guidance_s,
            "postprocess_ms": out.timing["postprocess_ms"],
        }
        timed[0].qgf_diagnostics = {**diagnostics, **timing}
        self.chunk_log.chunk({"time": time.time(), "timestep": observation_t.get_timestep(), "actions": n, **timing, **diagnostics})
        if self.log_every and self.chunk_log.chunks % self.log_every == 0:
            self.say(self.chunk_log.summary(window=self.log_every))
        return timed


# ---------------------------------------------------------------------------------------------------
# Starting and stopping
# ---------------------------------------------------------------------------------------------------


@dataclass
class RunningServer:
    servicer: QGFPolicyServer
    grpc_server: grpc.Server
    host: str
    port: int  # the bound port (the real one when 0 was asked for)
    log_path: Path | None
    warning: str | None  # the non-loopback warning, when one applies

    @property
    def address(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"

    def stop(self, grace: float = 2.0) -> None:
        """Finish in-flight calls (up to `grace` s), then close the log."""
        self.servicer.stop()
        self.grpc_server.stop(grace).wait()
        self.servicer.chunk_log.event("stopped", chunks=self.servicer.chunk_log.chunks, rejected=self.servicer.chunk_log.rejected)
        self.servicer.chunk_log.close()


def _policy_spec(config: ServeConfig, critic_dir: Path | None) -> str | None:
    """--policy, else the policy recorded in the critic, else None (the shipped policy)."""
    if config.policy is not None or critic_dir is None:
        return config.policy
    from qgf_core.critic.artifact import read_critic_config

    ident = read_critic_config(critic_dir).get("policy") or {}
    path = ident.get("path")
    if not path or not Path(path).expanduser().exists():
        from qgf_core.policy.loading import fingerprint, shipped_policy_dir

        shipped = shipped_policy_dir() / "model.safetensors"
        if shipped.exists() and ident.get("fingerprint") == fingerprint(shipped):
            return None  # a critic of the shipped base policy (e.g. the shipped critic): load it from the package
        raise QGFError(
            f"Critic {critic_dir} belongs to policy {ident.get('name')!r} at {path!r}, which is not on this machine; "
            "pass --policy with that checkpoint directory (its fingerprint is checked)."
        )
    return path


def start_server(config: ServeConfig, say: Callable[[str], None] = print, frozen=None) -> RunningServer:
    """Load policy and critic, bind, start serving in gRPC's threads; returns at once.

    `frozen` lets a caller (tests, benchmarks) pass an already-loaded FrozenPolicy.
    """
    from qgf_core.paths import resolve_critic

    warning = check_bind_address(config.host, config.allow_remote)
    critic_dir = resolve_critic(config.critic, config.data_dir) if config.critic is not None else None
    if frozen is None:
        from qgf_core.policy.loading import load_policy

        frozen = load_policy(_policy_spec(config, critic_dir), device=config.device)
    critic = None
    if critic_dir is not None:
        from qgf_core.critic.artifact import load_critic

        critic = load_critic(critic_dir, policy=frozen.identity, token_form=frozen.token_form, device=frozen.device)
    log_path = config.log_path or default_log_path(config.data_dir, critic_dir)
    chunk_log = ChunkLog(log_path, warn=say)  # a disk that fills while serving: one warning, serving goes on
    servicer = QGFPolicyServer(
        frozen,
        critic,
        config.guidance if critic is not None else None,
        fps=config.fps,
        obs_queue_timeout=config.obs_queue_timeout,
        noise_seed=config.noise_seed,
        chunk_log=chunk_log,
        log_every=config.log_every,
        say=say,
        critic_dir=critic_dir,
        max_observation_bytes=config.max_observation_bytes,
    )
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=config.max_workers),
        options=[("grpc.max_receive_message_length", MAX_MESSAGE_BYTES), ("grpc.max_send_message_length", MAX_MESSAGE_BYTES)],
    )
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    host = config.host
    target = f"[{host}]:{config.port}" if ":" in host else f"{host}:{config.port}"
    try:
        port = server.add_insecure_port(target)
    except RuntimeError:
        port = 0
    if port == 0:
        chunk_log.close()
        raise QGFError(f"Could not bind {target} (port in use or address not on this machine); pick another --port or --host.")
    try:  # the first line must reach the log (a full disk, /dev/full: one sentence) before any client is served
        chunk_log.start(
            address=target if config.port else f"{host}:{port}",
            policy=frozen.identity,
            critic=str(critic_dir) if critic_dir else None,
            guidance=config.guidance.to_dict() if critic is not None else None,
            device=str(frozen.device),
        )
    except QGFError:
        server.stop(0)
        chunk_log.close()
        raise
    server.start()
    return RunningServer(servicer, server, host, port, log_path, warning)
