"""The chunk critic Q(s, z, a), the value model V(s, z), and a K-member ensemble.

Both models are one Transformer encoder over a token sequence with a learned CLS token in front:

    Q: [CLS, state, z_1 .. z_N, a_1 .. a_50]      V: [CLS, state, z_1 .. z_N]

Each input is projected to the model width, a learned position embedding (one per sequence slot) and
a learned type embedding (cls / state / visual / action) are added, and a linear head reads the CLS
output. `arch="mlp"` is the small alternative: every visual token is normalized and projected to a
few features, and [state, projected tokens, flat chunk] goes through an MLP (same head).
Call signature everywhere: critic(state (B, S), tokens (B, N, D), actions (B, T, A)) -> (B,).

`zero_init_head` starts the head at zero, so a fresh critic outputs exactly 0 for every input: with a
random head the normalized CLS output times the head weights is a near-constant offset (-0.66 to
+0.82 across seeds for 128 x 2), which bootstrapped targets with discount 0.99 and Polyak 0.005
forget only over ~10^4 steps.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from qgf_core.critic.configuration_critic import CriticConfig

TYPE_CLS, TYPE_STATE, TYPE_VISUAL, TYPE_ACTION = 0, 1, 2, 3


class _ChunkEncoder(nn.Module):
    """CLS + state + visual tokens (+ action tokens) -> one scalar per example."""

    def __init__(self, config: CriticConfig, state_dim: int, token_shape: tuple[int, int], action_dim: int | None, chunk_size: int | None):
        super().__init__()
        self.config = config
        n_tokens, token_dim = token_shape
        width = config.dim_model
        self.n_tokens, self.token_dim = int(n_tokens), int(token_dim)
        self.state_dim = int(state_dim)
        self.has_actions = action_dim is not None
        self.action_dim = int(action_dim) if self.has_actions else None
        self.chunk_size = int(chunk_size) if self.has_actions else 0

        self.cls = nn.Parameter(torch.zeros(1, 1, width))
        self.state_proj = nn.Linear(self.state_dim, width)
        self.token_norm = nn.LayerNorm(self.token_dim) if config.token_norm else nn.Identity()
        self.token_proj = nn.Linear(self.token_dim, width)
        if self.has_actions:
            self.action_proj = nn.Linear(self.action_dim, width)

        types = [TYPE_CLS, TYPE_STATE] + [TYPE_VISUAL] * self.n_tokens + [TYPE_ACTION] * self.chunk_size
        self.register_buffer("types", torch.tensor(types, dtype=torch.long), persistent=False)
        self.position = nn.Parameter(torch.zeros(1, len(types), width))
        self.type_embedding = nn.Embedding(4, width)
        nn.init.normal_(self.position, std=0.02)
        nn.init.normal_(self.cls, std=0.02)

        layer = nn.TransformerEncoderLayer(
            d_model=width,
            nhead=config.n_heads,
            dim_feedforward=config.dim_feedforward,
            dropout=config.dropout,
            batch_first=True,
            norm_first=config.norm_first,
        )
        # enable_nested_tensor only matters for padding masks (we have none) and warns with norm_first.
        self.encoder = nn.TransformerEncoder(layer, num_layers=config.n_layers, enable_nested_tensor=False)
        self.out_norm = nn.LayerNorm(width) if config.norm_first else nn.Identity()
        self.head = nn.Linear(width, 1)
        if config.zero_init_head:
            nn.init.zeros_(self.head.weight), nn.init.zeros_(self.head.bias)

    def _sequence(self, state: Tensor, tokens: Tensor, actions: Tensor | None) -> Tensor:
        batch = state.shape[0]
        parts = [
            self.cls.expand(batch, -1, -1),
            self.state_proj(state).unsqueeze(1),
            self.token_proj(self.token_norm(tokens)),
        ]
        if self.has_actions:
            parts.append(self.action_proj(actions))
        x = torch.cat(parts, dim=1)
        return x + self.position + self.type_embedding(self.types)

    def _check(self, state: Tensor, tokens: Tensor, actions: Tensor | None) -> None:
        if state.shape[-1] != self.state_dim or tuple(tokens.shape[1:]) != (self.n_tokens, self.token_dim):
            raise ValueError(
                f"critic expects state (B, {self.state_dim}) and tokens (B, {self.n_tokens}, {self.token_dim}); "
                f"got {tuple(state.shape)} and {tuple(tokens.shape)}"
            )
        if self.has_actions and (actions is None or tuple(actions.shape[1:]) != (self.chunk_size, self.action_dim)):
            got = None if actions is None else tuple(actions.shape)
            raise ValueError(f"critic expects actions (B, {self.chunk_size}, {self.action_dim}); got {got}")

    def _score(self, state: Tensor, tokens: Tensor, actions: Tensor | None) -> Tensor:
        self._check(state, tokens, actions)
        dtype = self.head.weight.dtype
        x = self._sequence(state.to(dtype), tokens.to(dtype), None if actions is None else actions.to(dtype))
        h = self.out_norm(self.encoder(x)[:, 0])
        return self.head(h).squeeze(-1)


class _MLPEncoder(_ChunkEncoder):
    """[state, per-token projected z (flattened), flat chunk] -> MLP -> one scalar per example."""

    def __init__(self, config: CriticConfig, state_dim: int, token_shape: tuple[int, int], action_dim: int | None, chunk_size: int | None):
        nn.Module.__init__(self)
        self.config = config
        self.n_tokens, self.token_dim = int(token_shape[0]), int(token_shape[1])
        self.state_dim = int(state_dim)
        self.has_actions = action_dim is not None
        self.action_dim = int(action_dim) if self.has_actions else None
        self.chunk_size = int(chunk_size) if self.has_actions else 0
        width, proj = config.dim_model, config.token_proj_dim
        self.token_norm = nn.LayerNorm(self.token_dim) if config.token_norm else nn.Identity()
        self.token_proj = nn.Linear(self.token_dim, proj)
        n_in = self.state_dim + self.n_tokens * proj + (self.chunk_size * self.action_dim if self.has_actions else 0)
        layers: list[nn.Module] = [nn.Linear(n_in, width), nn.GELU()]
        for _ in range(config.n_layers - 1):
            layers += [nn.Dropout(config.dropout), nn.Linear(width, width), nn.GELU()]
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(width, 1)
        if config.zero_init_head:
            nn.init.zeros_(self.head.weight), nn.init.zeros_(self.head.bias)

    def _score(self, state: Tensor, tokens: Tensor, actions: Tensor | None) -> Tensor:
        self._check(state, tokens, actions)
        dtype = self.head.weight.dtype
        z = self.token_proj(self.token_norm(tokens.to(dtype))).flatten(1)
        parts = [state.to(dtype), z] + ([actions.to(dtype).flatten(1)] if self.has_actions else [])
        return self.head(self.body(torch.cat(parts, dim=1))).squeeze(-1)


class _Q:
    """Q(s, z, a) on top of an encoder (the class after this one in the bases)."""

    def __init__(self, config: CriticConfig, state_dim: int, token_shape: tuple[int, int], action_dim: int, chunk_size: int = 50):
        super().__init__(config, state_dim, token_shape, action_dim, chunk_size)

    def forward(self, state: Tensor, tokens: Tensor, actions: Tensor) -> Tensor:
        return self._score(state, tokens, actions)


class _V:
    """V(s, z) on top of an encoder built without action inputs."""

    def __init__(self, config: CriticConfig, state_dim: int, token_shape: tuple[int, int]):
        super().__init__(config, state_dim, token_shape, None, None)

    def forward(self, state: Tensor, tokens: Tensor) -> Tensor:
        return self._score(state, tokens, None)


class ChunkCritic(_Q, _ChunkEncoder):
    """Q(s, z, a): the action-chunk critic that guidance differentiates with respect to `actions`."""


class ValueModel(_V, _ChunkEncoder):
    """V(s, z): the same encoder without action tokens; used only during IQL training."""


class MLPChunkCritic(_Q, _MLPEncoder):
    """Q(s, z, a) as an MLP (arch="mlp"); same call signature as ChunkCritic."""


class MLPValueModel(_V, _MLPEncoder):
    """V(s, z) as an MLP (arch="mlp")."""


class CriticEnsemble(nn.Module):
    """K critic members evaluated on the same inputs: (B, K). State-dict keys are `members.<k>.*`."""

    def __init__(self, members: list[ChunkCritic]):
        super().__init__()
        if not members:
            raise ValueError("a critic ensemble needs at least one member")
        self.members = nn.ModuleList(members)

    @property
    def num_members(self) -> int:
        return len(self.members)

    def forward(self, state: Tensor, tokens: Tensor, actions: Tensor) -> Tensor:
        return torch.stack([member(state, tokens, actions) for member in self.members], dim=-1)


def build_critic(config: CriticConfig, state_dim: int, token_shape: tuple[int, int], action_dim: int, chunk_size: int = 50) -> nn.Module:
    cls = MLPChunkCritic if config.arch == "mlp" else ChunkCritic
    return cls(config, state_dim, tuple(token_shape), action_dim, chunk_size)


def build_value(config: CriticConfig, state_dim: int, token_shape: tuple[int, int]) -> nn.Module:
    cls = MLPValueModel if config.arch == "mlp" else ValueModel
    return cls(config, state_dim, tuple(token_shape))
