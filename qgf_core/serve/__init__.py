"""`qgf serve`: the frozen SmolVLA, guided by a critic, behind lerobot's async-inference gRPC protocol.

- `configuration_serve.ServeConfig`: what to serve and where (cheap to import).
- `validation`: checks a robot observation against what the client announced and the policy needs.
- `server`: `QGFPolicyServer`, a subclass of lerobot's `PolicyServer`, and `start_server(config)`.
- `client`: `RemoteChunkSource`, the recorder's `ChunkSource` over the same protocol.

The protocol unpickles every payload (lerobot's design), so the server binds to loopback unless
told otherwise.
"""

from qgf_core.serve.configuration_serve import DEFAULT_PORT, SERVED_POLICY, ServeConfig, check_bind_address

__all__ = ["DEFAULT_PORT", "SERVED_POLICY", "ServeConfig", "check_bind_address"]
