"""What `qgf serve` serves and where: a plain dataclass, no torch."""

from __future__ import annotations

import ipaddress
import os
from dataclasses import dataclass, field
from pathlib import Path

from qgf_core.errors import QGFError
from qgf_core.guidance.configuration_guidance import GuidanceConfig
from qgf_core.serve.validation import MAX_ABS_STATE, MAX_TIMESTAMP_S

DEFAULT_PORT = 8080
"""lerobot's own default: `robot_client --server_address` defaults to localhost:8080."""

SERVED_POLICY = "qgf-served"
"""A robot client may send this as `pretrained_name_or_path` to mean "whatever this server serves"."""

SERVED_METADATA = "qgf-served"
"""gRPC trailing-metadata key on Ready's answer: JSON of the served policy, critic and guidance."""

UNPICKLE_WARNING = (
    "lerobot's async-inference protocol has no authentication or encryption: anyone who can reach this port "
    "can drive the policy, read the actions it sends, reset the connected robot's session and use this machine's "
    "accelerator (payloads are unpickled by an allow-list, so they cannot run code); expose it only on a trusted network."
)
"""The warning printed for a non-loopback bind (the name is historical: payloads are no longer plainly unpickled)."""

MAX_OBSERVATION_BYTES = 64 * 1024 * 1024
"""One observation stream at most (three 1080p RGB cameras are 19 MB); larger ones are refused."""


@dataclass
class ServeConfig:
    """Everything `qgf serve` needs; the CLI fills it from its options."""

    host: str = "127.0.0.1"  # address to bind; a non-loopback address needs allow_remote
    port: int = DEFAULT_PORT  # TCP port; 0 picks a free one (the bound port is reported)
    allow_remote: bool = False  # permit binding to a non-loopback address (the protocol has no authentication)
    policy: str | None = None  # SmolVLA checkpoint dir or hub id; None: the critic's policy, else the shipped one
    critic: str | None = "latest"  # critic directory, "latest" (newest under data/critics/), or None: frozen baseline
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)  # beta, clipping, ensemble, gate, best-of-N
    device: str = "auto"  # torch device for policy and critic
    fps: int = 15  # control rate of the robot: spacing of the returned actions' timestamps
    log_every: int = 10  # print a summary line every N chunks (0: only at shutdown)
    log_path: Path | None = None  # per-chunk JSONL log; None: data/serve/<time>-<critic>.jsonl
    data_dir: Path | None = None  # data directory (critics, serve logs); None: $QGF_DATA_DIR or ./data
    noise_seed: int | None = None  # seed of the sampler noise, reset at each client's Ready; None: fresh randomness
    obs_queue_timeout: float = 2.0  # seconds GetActions waits for an observation before answering empty
    max_workers: int = 4  # gRPC worker threads (lerobot's stock server uses 4)
    max_observation_bytes: int = MAX_OBSERVATION_BYTES  # one observation stream; larger ones are refused (RESOURCE_EXHAUSTED)
    max_abs_state: float = MAX_ABS_STATE  # every state value within +-this (robot units), else INVALID_ARGUMENT; raise it for encoder ticks
    max_timestamp_s: float = MAX_TIMESTAMP_S  # an observation's timestamp in [0, this] (time.time() seconds; 2**32 is the year 2106)

    def __post_init__(self) -> None:
        if not 0 <= int(self.port) <= 65535:
            raise QGFError(f"--port {self.port} is not a TCP port; use 1-65535 (or 0 for any free port).")
        if self.log_every < 0:
            raise QGFError(f"--log-every must be >= 0 (got {self.log_every}).")
        if self.fps <= 0:
            raise QGFError(f"--fps must be positive (got {self.fps}).")
        if not int(self.max_observation_bytes) > 0:
            raise QGFError(f"max_observation_bytes must be positive (got {self.max_observation_bytes}).")
        for name in ("max_abs_state", "max_timestamp_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 < value < float("inf")):
                raise QGFError(f"ServeConfig.{name} must be a positive finite number (got {value!r}).")


def is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1 and `localhost` are loopback; everything else (0.0.0.0 included) is not."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def check_bind_address(host: str, allow_remote: bool) -> str | None:
    """Refuse a non-loopback bind without allow_remote; with it, return the warning to print (else None)."""
    if is_loopback(host):
        return None
    if not allow_remote:
        raise QGFError(
            f"Refusing to bind to {host}: the async-inference protocol has no authentication or encryption, so anyone who can "
            "reach the port could drive the policy and reset the robot's session; pass --allow-remote on a trusted network, "
            "or keep 127.0.0.1 and use an SSH tunnel."
        )
    return f"Serving on {host}, reachable from other machines: {UNPICKLE_WARNING}"


def default_log_path(data_dir: str | os.PathLike | None, critic_dir: Path | None) -> Path:
    from datetime import datetime, timezone

    from qgf_core.paths import serve_dir

    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return serve_dir(data_dir) / f"{stamp}-{critic_dir.name if critic_dir else 'no-critic'}.jsonl"
