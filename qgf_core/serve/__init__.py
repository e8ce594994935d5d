"""`qgf serve`: the frozen SmolVLA, guided by a critic, behind lerobot's async-inference gRPC protocol.

- `configuration_serve.ServeConfig`: what to serve and where (cheap to import).
- `safe_pickle`: the restricted unpickler every payload goes through.
- `validation`: checks a robot observation against what the client announced and the policy needs.
- `server`: `QGFPolicyServer`, a subclass of lerobot's `PolicyServer`, and `start_server(config)`.
- `client`: `RemoteChunkSource`, the recorder's `ChunkSource` over the same protocol.

lerobot's protocol pickles every payload; the server unpickles them through `safe_pickle`'s
allow-list (no code can run), and binds to loopback unless told otherwise (no authentication).
"""

from qgf_core.serve.configuration_serve import DEFAULT_PORT, SERVED_POLICY, ServeConfig, check_bind_address

__all__ = ["DEFAULT_PORT", "SERVED_POLICY", "ServeConfig", "check_bind_address"]
