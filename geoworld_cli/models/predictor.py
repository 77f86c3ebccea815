"""Action-conditioned predictor: a pre-norm transformer over per-step tokens [a_t, s_t].

Layout (after V-JEPA 2-AC, docs/REFERENCES.md §3, without patch tokens): step t
contributes two tokens, the action token a_t (``nn.Embedding`` for discrete step labels, a
``Linear`` for continuous actions) followed by the state token s_t (``Linear`` of the state's
tangent coordinates); both get the temporal position of step t (a learned table of
``max_steps`` rows, or fixed sinusoids). The mask is block-causal: a token of step t attends to
every token of steps <= t, including its own pair. The output at the state token of step t,
after a final LayerNorm and a Linear, is the raw head vector w_t (B, S) for the next state;
:class:`~geoworld_cli.models.world_model.WorldModel` turns it into a point (the predictor itself
knows no geometry).

State inputs are *tangent coordinates at the origin*, logmap0(s_t) (identity for Euclidean):
a flat chart whose scale is bounded by the tangent clip, which is what a Linear layer wants.

Two ways to run it, equal to float64 rounding (tested):

* :meth:`ACPredictor.forward` — the full sequence at once (training, teacher forcing). The
  last block computes its output for the state tokens only (the action tokens' last outputs
  are never read; their keys and values are still computed). With ``keep_prefix`` it also
  returns every block's keys and values (:class:`PrefixKV`).
* :meth:`ACPredictor.branch` — the training rollouts' second steps: step j + 1 (0-based) with
  a new (predicted) state token ŝ, attending to the teacher-forced pass's keys and values of
  steps 0..j. Under the block-causal mask those are exactly what a pass over the sequence
  [s_1..s_{j+1}, ŝ] would compute for its first j + 1 steps, so one branch step replaces that
  whole pass (tested against it in float64).
* :meth:`ACPredictor.step` — one step with a :class:`KVCache`: only the two new tokens are
  computed, attending to the cached keys/values of all earlier steps (planning rollouts).

Blocks: x += Attn(LN(x)); x += MLP(LN(x)), GELU MLP, qkv bias, attention through
``F.scaled_dot_product_attention``. Initialisation as in V-JEPA 2-AC: truncated normal std 0.02,
zero biases, the output projections of block i (1-based) divided by sqrt(2·i), and a zero
output head (the untrained geodesic head predicts "no change").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geoworld_cli.errors import ConfigError
from geoworld_cli.models.config import ModelConfig


def block_causal_mask(steps: int, tokens_per_step: int = 2, device=None) -> Tensor:
    """(N, N) bool, N = steps·tokens_per_step: True where q may attend k (step_k <= step_q)."""
    step = torch.arange(steps * tokens_per_step, device=device) // tokens_per_step
    return step[None, :] <= step[:, None]


def sinusoidal_positions(positions: Tensor, width: int) -> Tensor:
    """(n,) integer positions -> (n, width) sin/cos table (Transformer convention)."""
    half, dev = width // 2, positions.device
    idx = torch.arange(half, dtype=torch.float32, device=dev)
    freq = torch.exp(-math.log(10000.0) * idx / half)
    angle = positions.to(torch.float32)[:, None] * freq[None, :]
    table = torch.zeros(positions.shape[0], width, device=dev)
    table[:, 0 : 2 * half : 2] = angle.sin()
    table[:, 1 : 2 * half : 2] = angle.cos()
    return table


#: The state tokens of the interleaved [a_1, s_1, a_2, s_2, ...] sequence: the only outputs read.
_STATE_TOKENS = slice(1, None, 2)


def branch_mask(branches: int, steps: int, device=None) -> Tensor:
    """(2·branches, 2·steps + 2·branches) bool mask of :meth:`ACPredictor.branch`: the two
    tokens of branch j (its step j + 1) see the prefix tokens of steps 0..j and each other."""
    row = torch.arange(2 * branches, device=device) // 2  # branch j of each new token
    prefix = torch.arange(2 * steps, device=device) // 2  # step of each prefix token
    new = torch.arange(2 * branches, device=device) // 2
    return torch.cat([prefix[None, :] <= row[:, None], new[None, :] == row[:, None]], dim=1)


@dataclass
class PrefixKV:
    """Every block's keys and values of a teacher-forced pass over t steps: per block
    (B, heads, 2t, head_dim), in token order [a_1, s_1, a_2, ...] (:meth:`ACPredictor.forward`
    with ``keep_prefix``; read by :meth:`ACPredictor.branch`)."""

    steps: int
    keys: list[Tensor]
    values: list[Tensor]


@dataclass
class KVCache:
    """Keys and values of the steps seen so far, one (k, v) pair per block.

    Each tensor is (B, heads, 2·steps, head_dim). ``steps`` is the number of steps cached (the
    temporal position of the next step). Tensors grow by concatenation, so the cache also works
    under autograd (GRL rollouts backpropagate through it).
    """

    steps: int = 0
    keys: list[Tensor] = field(default_factory=list)
    values: list[Tensor] = field(default_factory=list)


class Attention(nn.Module):
    """Multi-head self-attention with an optional key/value prefix (the cache)."""

    def __init__(self, width: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.dropout = dropout

    def forward(
        self,
        x: Tensor,
        mask: Tensor | None = None,
        past: tuple[Tensor, Tensor] | None = None,
        rows: slice | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """x (B, n, W) -> (out (B, n', W), k, v) with k, v (B, H, n_past + n, W/H): n' = n,
        or only the tokens ``rows`` selects (their queries; keys and values of all n).
        ``mask`` (n, n_past + n) bool, True where a query may attend a key (rows: all n)."""
        b, n, w = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, w // self.heads).permute(2, 0, 3, 1, 4)
        if rows is not None:
            q = q[:, :, rows]
            mask = None if mask is None else mask[rows]
        if past is not None:
            k = torch.cat([past[0], k], dim=2)
            v = torch.cat([past[1], v], dim=2)
        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        return self.proj(out.transpose(1, 2).reshape(b, q.shape[2], w)), k, v


class Block(nn.Module):
    """Pre-norm transformer block with a GELU MLP."""

    def __init__(self, width: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        hidden = int(round(width * mlp_ratio))
        self.norm1 = nn.LayerNorm(width)
        self.attn = Attention(width, heads, dropout)
        self.norm2 = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, hidden)
        self.fc2 = nn.Linear(hidden, width)
        self.drop = nn.Dropout(dropout)

    def forward(
        self, x: Tensor, mask=None, past=None, rows: slice | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """x (B, n, W) -> (x' (B, n', W), k, v): n' = n, or the tokens ``rows`` selects (the
        others' keys and values are still in k, v; :meth:`Attention.forward`)."""
        a, k, v = self.attn(self.norm1(x), mask=mask, past=past, rows=rows)
        x = (x if rows is None else x[:, rows]) + self.drop(a)
        x = x + self.drop(self.fc2(F.gelu(self.fc1(self.norm2(x)))))
        return x, k, v


class ACPredictor(nn.Module):
    """Block-causal transformer predictor; see the module docstring for the token layout.

    Shapes: B sequences, t steps, S = ``config.state_dim``, W = ``config.width``; actions are
    (B, t) long for discrete step labels or (B, t, A) float for continuous actions.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        w, s = config.width, config.state_dim
        if config.discrete:
            self.action_encoder: nn.Module = nn.Embedding(config.num_actions, w)
        else:
            self.action_encoder = nn.Linear(config.action_dim, w)
        self.state_encoder = nn.Linear(s, w)
        if config.positional == "learned":
            self.pos_embed = nn.Parameter(torch.zeros(config.max_steps, w))
        self.blocks = nn.ModuleList(
            Block(w, config.heads, config.mlp_ratio, config.dropout) for _ in range(config.depth)
        )
        self.norm = nn.LayerNorm(w)
        self.head = nn.Linear(w, s)
        # Tangent vectors of norm ~1 have coordinates ~S^(-1/2): scale them to unit size on the
        # way in and back on the way out (without this the geodesic head learns several times
        # slower: the state token is drowned and Adam's steps on the head are too coarse).
        self.in_scale, self.out_scale = s**0.5, s**-0.5
        self.register_buffer(
            "mask", block_causal_mask(config.max_steps), persistent=False
        )  # built once for max_steps and sliced (notes/vjepa2.md pitfall 5)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Embedding):
                nn.init.trunc_normal_(m.weight, std=0.02)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        if self.config.positional == "learned":
            nn.init.trunc_normal_(self.pos_embed, std=0.02)
        # Zero head: the first prediction is w = 0, i.e. ŝ_{t+1} = s_t for the geodesic head
        # (a random head would start with geodesic steps of length ~2·0.02·sqrt(W·S)).
        nn.init.zeros_(self.head.weight)
        with torch.no_grad():
            for i, block in enumerate(self.blocks, start=1):
                block.attn.proj.weight.div_(math.sqrt(2.0 * i))
                block.fc2.weight.div_(math.sqrt(2.0 * i))

    # ---------------------------------------------------------------- tokens
    def _positions(self, start: int, steps: int, like: Tensor) -> Tensor:
        """(steps, W) temporal embeddings of steps start .. start+steps-1."""
        if start + steps > self.config.max_steps and self.config.positional == "learned":
            raise ConfigError(
                f"sequence of {start + steps} steps exceeds max_steps = {self.config.max_steps} "
                f"of this model; use a shorter horizon or train with a larger max_steps"
            )
        if self.config.positional == "learned":
            return self.pos_embed[start : start + steps]
        idx = torch.arange(start, start + steps, device=like.device)
        return sinusoidal_positions(idx, self.config.width).to(like.dtype)

    def _check(self, states: Tensor, actions: Tensor) -> None:
        b, t = states.shape[:2]
        if self.config.discrete:
            if actions.dtype not in (torch.int64, torch.int32) or actions.shape != (b, t):
                raise ValueError(
                    f"discrete actions must be integer ({b}, {t}), got {tuple(actions.shape)} "
                    f"{actions.dtype}"
                )
            if actions.numel() and (actions.min() < 0 or actions.max() >= self.config.num_actions):
                lo, hi = int(actions.min()), int(actions.max())
                raise ConfigError(
                    f"action ids must be in [0, {self.config.num_actions}) for this model, "
                    f"got range [{lo}, {hi}] (a different step vocabulary?)"
                )
        elif actions.shape != (b, t, self.config.action_dim) or not actions.is_floating_point():
            raise ValueError(
                f"continuous actions must be float ({b}, {t}, {self.config.action_dim}), "
                f"got {tuple(actions.shape)} {actions.dtype}"
            )

    def _tokens(self, states: Tensor, actions: Tensor, start: int) -> Tensor:
        """states (B, t, S), actions (B, t[, A]) -> (B, 2t, W) interleaved [a_1, s_1, a_2, ...]."""
        self._check(states, actions)
        b, t = states.shape[:2]
        a = self.action_encoder(actions)
        s = self.state_encoder(states * self.in_scale)
        x = torch.stack([a, s], dim=2)  # (B, t, 2, W)
        x = x + self._positions(start, t, s)[None, :, None, :]
        return x.reshape(b, 2 * t, -1)

    def _out(self, x: Tensor) -> Tensor:
        """State-token outputs (B, t, W) -> head vectors (B, t, S)."""
        return self.head(self.norm(x)) * self.out_scale

    # --------------------------------------------------------------- running
    def forward(
        self, states: Tensor, actions: Tensor, keep_prefix: bool = False
    ) -> Tensor | tuple[Tensor, PrefixKV]:
        """Teacher forcing. states (B, t, S) tangent coordinates of s_1..s_t, actions (B, t[, A])
        -> (B, t, S): head vector w_k for s_{k+1}, computed from steps 1..k only; with
        ``keep_prefix`` also every block's keys and values (:class:`PrefixKV`, for
        :meth:`branch`). The last block computes the state tokens' outputs only."""
        x = self._tokens(states, actions, start=0)
        n = x.shape[1]
        mask = self.mask[:n, :n] if n <= self.mask.shape[0] else block_causal_mask(n // 2)
        mask = mask.to(x.device)
        keys, values = [], []
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            x, k, v = block(x, mask=mask, rows=_STATE_TOKENS if i == last else None)
            keys.append(k)
            values.append(v)
        w = self._out(x)  # the last block returned the state tokens only
        return (w, PrefixKV(n // 2, keys, values)) if keep_prefix else w

    def branch(self, states: Tensor, actions: Tensor, prefix: PrefixKV) -> Tensor:
        """Branches off a teacher-forced pass: states (B, k, S) tangent coordinates, actions
        (B, k[, A]), prefix of that pass over t >= k steps (``forward(..., keep_prefix=True)``)
        -> (B, k, S): row j is the head vector of step j + 1 (0-based) with state token
        ``states[:, j]`` and action ``actions[:, j]``, after the pass's steps 0..j — the output
        a full pass over [s_1..s_{j+1}, states[:, j]] would give at its last step."""
        k = states.shape[1]
        if k > prefix.steps:
            raise ValueError(f"{k} branches need a prefix of >= {k} steps, got {prefix.steps}")
        x = self._tokens(states, actions, start=1)
        mask = branch_mask(k, prefix.steps, device=x.device)
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            past = (prefix.keys[i], prefix.values[i])
            x, _, _ = block(x, mask=mask, past=past, rows=_STATE_TOKENS if i == last else None)
        return self._out(x)

    def new_cache(self) -> KVCache:
        """An empty cache for :meth:`step`."""
        return KVCache()

    def step(self, state: Tensor, action: Tensor, cache: KVCache) -> Tensor:
        """One incremental step. state (B, S) tangent coordinates of s_t, action (B,) or (B, A),
        cache holding steps 1..t-1 -> head vector w_t (B, S); the cache then holds 1..t."""
        x = self._tokens(state[:, None], action[:, None], start=cache.steps)
        first = cache.steps == 0
        for i, block in enumerate(self.blocks):
            past = None if first else (cache.keys[i], cache.values[i])
            # The two new tokens see every cached step and each other: no mask needed.
            x, k, v = block(x, past=past)
            if first:
                cache.keys.append(k)
                cache.values.append(v)
            else:
                cache.keys[i], cache.values[i] = k, v
        cache.steps += 1
        return self._out(x[:, 1])
