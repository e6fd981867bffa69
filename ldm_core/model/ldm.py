"""LDM: one transition = one token, a Llama backbone, a linear action decoder. The whole model in one file.

Data flow for a `Batch` of B windows × T steps (see ldm_core/data/batch.py):

1. **Transition token.** Token t stacks obs dims (≤128) of step t with the previous step's action dims (≤28),
   reward and termination/truncation flags (a learned "no previous" row where ``first``), plus the CNN
   embedding of the step's 64x64x3 image when the env has one (the transition contract, ``ldm_core.transition``:
   images are resized at recording time, so shards, batches and deployment all carry 64x64x3 uint8). The paper
   maps the stack of per-dim embeddings to the token with a linear layer. Because each per-dim embedding is a
   table lookup, ``W · concat_d(E_d[v_d])`` equals ``Σ_d F[d, v_d]`` with ``F[d] = W_d · E_d`` — so the model
   stores the *fused* tables F directly (one row per (position, value)) and computes the token with one
   ``embedding_bag(mode="sum")`` over ≤158 indices per token.
   No (tokens, 128, dim) tensor is ever built. Absent dims point at a zero padding row and contribute nothing.
   Value spaces per position: obs dims ``n_bins`` μ-law bins + ``MAX_CATEGORIES`` categories (separate tables
   for continuous and discrete inputs, as in the paper); previous action dims the ``n_bins`` action classes the
   decoder predicts (bin for continuous, category for discrete); reward ``n_bins`` bins; flags 4 rows.
   With ``embed_dim < dim`` (small presets) the tables are ``embed_dim`` wide and a shared linear maps the sum
   to ``dim`` — a low-rank form of the same linear layer.
2. **Backbone.** Decoder-only Llama: pre-RMSNorm blocks, rotary embeddings, causal SDPA attention, SwiGLU MLP.
   Positions run 0..T-1 inside each window (training) and inside each env's cache (deployment).
3. **Decoder.** Linear ``dim → MAX_ACT_DIMS × n_bins`` logits. `loss` is cross-entropy over the real action dims
   of the valid steps only (mean over target dims), categorical dims masked to their first n classes, computed
   in token chunks that also accumulate the gradients (`ChunkedCrossEntropy`), so the full logits tensor never
   exists and nothing is recomputed. Only decoder dims real in some sequence of the batch are computed.

Padding steps (``valid`` False) must trail the real ones: attention is causal, so trailing padding never
influences a real step.

FLOPs (`LDM.flops_per_transition`): training = ``6·N + 12·L·dim·T`` per transition, forward = ``2·N + 4·L·dim·T``,
where N counts the parameters used in matmuls (backbone, decoder, embedding projection; table lookups are not
FLOPs), L layers, T the sequence length; attention is counted at full T×T as in PaLM / nanoGPT / nanochat, so
MFU figures are comparable with theirs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ldm_core.data.batch import Batch
from ldm_core.model import tokenizer as tok
from ldm_core.model.tokenizer import TokenizerConfig
from ldm_core.transition import IMAGE_SHAPE, MAX_ACT_DIMS, MAX_CATEGORIES, MAX_OBS_DIMS

STACK = MAX_OBS_DIMS + MAX_ACT_DIMS + 2  # indices per transition: obs dims, prev action dims, reward, flags


@dataclass
class LDMConfig:
    """Architecture of an LDM (saved with every checkpoint)."""

    n_layer: int = 12
    n_head: int = 12
    dim: int = 768
    context: int = 2048
    intermediate: int | None = None  # SwiGLU width; None = Llama's rule (8/3·dim rounded up to 256)
    embed_dim: int | None = None  # width of the fused tables; None = dim (no projection)
    image_channels: tuple[int, int, int] = (32, 64, 64)
    rope_theta: float = 10000.0
    norm_eps: float = 1e-5
    loss_chunk_logits: int = 1 << 24  # max logits materialised at once by `LDM.loss`
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)

    def __post_init__(self) -> None:
        if isinstance(self.tokenizer, dict):
            self.tokenizer = TokenizerConfig(**self.tokenizer)
        self.image_channels = tuple(self.image_channels)  # type: ignore[assignment]
        if self.intermediate is None:
            self.intermediate = 256 * math.ceil(8 * self.dim / 3 / 256)
        if self.embed_dim is None:
            self.embed_dim = self.dim
        if self.dim % self.n_head or (self.dim // self.n_head) % 2:
            raise ValueError(f"dim={self.dim} must split into n_head={self.n_head} heads of even size")
        if min(self.n_layer, self.context, self.embed_dim, self.loss_chunk_logits) < 1:
            raise ValueError("n_layer, context, embed_dim and loss_chunk_logits must be >= 1")

    @property
    def head_dim(self) -> int:
        """Width of one attention head."""
        return self.dim // self.n_head

    def to_json(self) -> dict:
        """JSON-able form."""
        return dataclasses.asdict(self)


class Rows:
    """Row layout of the fused transition tables: one block of rows per (position, value space)."""

    def __init__(self, cfg: TokenizerConfig) -> None:
        self.n_bins = cfg.n_bins
        self.v_obs = cfg.n_bins + MAX_CATEGORIES
        self.v_act = cfg.n_bins
        self.obs = torch.arange(MAX_OBS_DIMS) * self.v_obs
        self.act = MAX_OBS_DIMS * self.v_obs + torch.arange(MAX_ACT_DIMS) * self.v_act
        self.reward = MAX_OBS_DIMS * self.v_obs + MAX_ACT_DIMS * self.v_act
        self.flags = self.reward + cfg.n_bins
        self.no_prev = self.flags + 4
        self.pad = self.no_prev + 1
        self.total = self.pad + 1


# ---------------------------------------------------------------------------------------------- building blocks
class ImageEncoder(nn.Module):
    """64x64x3 uint8 image → dim vector (Nature-DQN-style CNN)."""

    def __init__(self, channels: tuple[int, int, int], dim: int) -> None:
        super().__init__()
        c1, c2, c3 = channels
        self.convs = nn.Sequential(
            nn.Conv2d(3, c1, 8, stride=4),
            nn.ReLU(),
            nn.Conv2d(c1, c2, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(c2, c3, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        self.out = nn.Linear(c3 * 4 * 4, dim)

    def forward(self, img: Tensor) -> Tensor:
        """(N, 64, 64, 3) uint8 → (N, dim)."""
        x = img.permute(0, 3, 1, 2).to(self.out.weight.dtype) / 255.0
        return self.out(self.convs(x))

    def flops(self) -> int:
        """Forward FLOPs of one image."""
        total, side = 0, IMAGE_SHAPE[0]
        for conv in self.convs:
            if isinstance(conv, nn.Conv2d):
                side = (side - conv.kernel_size[0]) // conv.stride[0] + 1
                total += 2 * conv.in_channels * conv.out_channels * conv.kernel_size[0] ** 2 * side * side
        return total + 2 * self.out.in_features * self.out.out_features


def rope_tables(cfg: LDMConfig) -> Tensor:
    """Rotary embedding rotations (context, head_dim/2, 2) as (cos, sin) pairs.

    Kept real so that ``module.to(dtype)`` cannot drop the imaginary part; train in fp32 weights + autocast.
    """
    inv = 1.0 / cfg.rope_theta ** (torch.arange(0, cfg.head_dim, 2, dtype=torch.float64) / cfg.head_dim)
    angles = torch.outer(torch.arange(cfg.context, dtype=torch.float64), inv)
    return torch.stack([angles.cos(), angles.sin()], dim=-1).float()


def apply_rope(x: Tensor, rot: Tensor) -> Tensor:
    """Rotate consecutive pairs of the last dim (…, T, head_dim) by `rot` broadcast as (…, T, head_dim/2)."""
    pairs = torch.view_as_complex(x.float().reshape(*x.shape[:-1], -1, 2))
    return torch.view_as_real(pairs * rot).flatten(-2).type_as(x)


class KVCache:
    """Keys/values of `rows` sequences for every layer, `context` slots each (deployment only)."""

    def __init__(self, cfg: LDMConfig, rows: int, device: torch.device | str, dtype: torch.dtype) -> None:
        shape = (cfg.n_layer, rows, cfg.n_head, cfg.context, cfg.head_dim)
        self.k = torch.zeros(shape, device=device, dtype=dtype)
        self.v = torch.zeros(shape, device=device, dtype=dtype)


class StepView:
    """Cache access for one new token per cache row `rows` (B,) at positions `pos` (B,).

    The token is written at its slot; attention covers slots <= pos of its row.
    """

    def __init__(self, cache: KVCache, pos: Tensor, rows: Tensor | None = None) -> None:
        n_rows = cache.k.shape[1]
        self.cache, self.pos = cache, pos
        self.rows = torch.arange(n_rows, device=pos.device) if rows is None else rows
        self.all_rows = rows is None or torch.equal(rows.cpu(), torch.arange(n_rows))
        slots = torch.arange(cache.k.shape[3], device=pos.device)
        self.mask = (slots[None, :] <= pos[:, None])[:, None, None, :]

    def update(self, layer: int, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """Store (B, H, 1, D) k/v; return the rows' whole cache of this layer and the attention mask."""
        self.cache.k[layer][self.rows, :, self.pos] = k[:, :, 0]
        self.cache.v[layer][self.rows, :, self.pos] = v[:, :, 0]
        if self.all_rows:
            return self.cache.k[layer], self.cache.v[layer], self.mask
        return self.cache.k[layer][self.rows], self.cache.v[layer][self.rows], self.mask


class PrefillView:
    """Cache access for a whole window of one row from position 0: causal attention, then stored."""

    def __init__(self, cache: KVCache, row: int) -> None:
        self.cache, self.row = cache, row

    def update(self, layer: int, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """Store (1, H, T, D) k/v at slots 0..T-1 of the row; attend causally within the window."""
        n = k.shape[2]
        self.cache.k[layer, self.row, :, :n] = k[0]
        self.cache.v[layer, self.row, :, :n] = v[0]
        return k, v, None


class Attention(nn.Module):
    """Multi-head causal self-attention with rotary embeddings."""

    def __init__(self, cfg: LDMConfig, layer: int) -> None:
        super().__init__()
        self.layer, self.n_head, self.head_dim = layer, cfg.n_head, cfg.head_dim
        self.wqkv = nn.Linear(cfg.dim, 3 * cfg.dim, bias=False)
        self.wo = nn.Linear(cfg.dim, cfg.dim, bias=False)

    def forward(self, x: Tensor, rot: Tensor, cache: StepView | PrefillView | None) -> Tensor:
        """(B, T, dim) → (B, T, dim)."""
        b, t, d = x.shape
        qkv = self.wqkv(x).view(b, t, 3, self.n_head, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(qkv[:2], rot).unbind(0)
        v = qkv[2]
        mask = None
        if cache is not None:
            k, v, mask = cache.update(self.layer, k, v)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=mask is None)
        return self.wo(y.transpose(1, 2).reshape(b, t, d))


class SwiGLU(nn.Module):
    """Llama MLP: w2(silu(w1 x) * w3 x), w1 and w3 fused in one matmul."""

    def __init__(self, cfg: LDMConfig) -> None:
        super().__init__()
        assert cfg.intermediate is not None  # LDMConfig.__post_init__ fills it in
        self.w13 = nn.Linear(cfg.dim, 2 * cfg.intermediate, bias=False)
        self.w2 = nn.Linear(cfg.intermediate, cfg.dim, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        """(…, dim) → (…, dim)."""
        gate, up = self.w13(x).chunk(2, dim=-1)
        return self.w2(F.silu(gate) * up)


class Block(nn.Module):
    """Pre-norm Llama block."""

    def __init__(self, cfg: LDMConfig, layer: int) -> None:
        super().__init__()
        self.attn_norm = nn.RMSNorm(cfg.dim, eps=cfg.norm_eps)
        self.attn = Attention(cfg, layer)
        self.mlp_norm = nn.RMSNorm(cfg.dim, eps=cfg.norm_eps)
        self.mlp = SwiGLU(cfg)

    def forward(self, x: Tensor, rot: Tensor, cache: StepView | PrefillView | None) -> Tensor:
        """(B, T, dim) → (B, T, dim)."""
        x = x + self.attn(self.attn_norm(x), rot, cache)
        return x + self.mlp(self.mlp_norm(x))


# -------------------------------------------------------------------------------------------------------- model
class LDM(nn.Module):
    """The Large Decision Model: transition tokens → Llama backbone → action logits."""

    rope: Tensor  # a registered (non-persistent) buffer

    def __init__(self, cfg: LDMConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.rows = Rows(cfg.tokenizer)
        assert cfg.embed_dim is not None  # LDMConfig.__post_init__ fills it in
        self.table = nn.EmbeddingBag(self.rows.total, cfg.embed_dim, mode="sum", padding_idx=self.rows.pad)
        self.proj = nn.Linear(cfg.embed_dim, cfg.dim, bias=False) if cfg.embed_dim != cfg.dim else None
        self.token_bias = nn.Parameter(torch.zeros(cfg.dim))
        self.image = ImageEncoder(cfg.image_channels, cfg.dim)
        self.layers = nn.ModuleList(Block(cfg, i) for i in range(cfg.n_layer))
        self.norm = nn.RMSNorm(cfg.dim, eps=cfg.norm_eps)
        self.decoder = nn.Linear(cfg.dim, MAX_ACT_DIMS * cfg.tokenizer.n_bins, bias=False)
        self.register_buffer("rope", rope_tables(cfg), persistent=False)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """GPT-2-style init: N(0, 0.02), residual output projections scaled by 1/sqrt(2·n_layer)."""
        for name, p in self.named_parameters():
            if p.dim() < 2 or name.startswith("image.convs"):
                continue
            std = 0.02 / math.sqrt(2 * self.cfg.n_layer) if name.endswith(("wo.weight", "w2.weight")) else 0.02
            nn.init.normal_(p, std=std)
        with torch.no_grad():
            self.table.weight[self.rows.pad].zero_()

    # --------------------------------------------------------------------------------------- tokenization
    def transition_indices(self, batch: Batch) -> Tensor:
        """(B, T, STACK) int64 rows of the fused tables for every token (padding row for absent entries)."""
        cfg, rows = self.cfg.tokenizer, self.rows
        dev = batch.obs.device
        b, t = batch.shape
        valid = batch.valid[..., None]
        first = batch.first[..., None]
        pad = torch.full((), rows.pad, device=dev, dtype=torch.long)

        sizes = batch.obs_sizes[:, None, :].expand(b, t, MAX_OBS_DIMS)
        present = (sizes >= 0) & valid
        tok.check_finite("obs", batch.obs, present)
        cat = tok.encode_category("obs", batch.obs, sizes, present & (sizes > 0)) + cfg.n_bins
        value = torch.where(sizes > 0, cat, tok.encode_continuous(batch.obs, cfg))
        obs = torch.where(present, rows.obs.to(dev) + value, pad)

        act = self.encode_actions("prev_action", batch.prev_action, batch, present=valid & ~first)
        act = torch.where(act >= 0, rows.act.to(dev) + act, pad)

        prev = (valid & ~first)[..., 0]
        tok.check_finite("prev_reward", batch.prev_reward, prev)
        reward = rows.reward + tok.encode_continuous(batch.prev_reward, cfg)
        reward = torch.where(batch.first, rows.no_prev, reward)
        flags = rows.flags + 2 * batch.prev_terminated.long() + batch.prev_truncated.long()
        flags = torch.where(batch.first, pad, flags)
        prev_scalars = torch.where(valid, torch.stack([reward, flags], dim=-1), pad)  # padding steps: bias only
        return torch.cat([obs, act, prev_scalars], dim=-1)

    def encode_actions(self, name: str, actions: Tensor, batch: Batch, present: Tensor) -> Tensor:
        """(B, T, 28) raw actions → class indices (bin for continuous, category for discrete); -1 where absent.

        `present` (broadcastable to (B, T, 1)) selects the steps whose actions must be real values.
        """
        b, t = batch.shape
        sizes = batch.act_sizes[:, None, :].expand(b, t, MAX_ACT_DIMS)
        real = (sizes >= 0) & present
        tok.check_finite(name, actions, real)
        cat = tok.encode_category(name, actions, sizes, real & (sizes > 0))
        cont = tok.encode_action(actions, batch.act_low[:, None, :], batch.act_high[:, None, :], self.cfg.tokenizer)
        return torch.where(real, torch.where(sizes > 0, cat, cont), -1)

    def embed(self, batch: Batch) -> Tensor:
        """Transition tokens (B, T, dim)."""
        b, t = batch.shape
        x = self.table(self.transition_indices(batch).view(b * t, STACK))
        if self.proj is not None:
            x = self.proj(x)
        x = x.view(b, t, self.cfg.dim) + self.token_bias
        if bool(batch.has_image.any()):
            if batch.image is None:
                raise ValueError("batch.has_image marks sequences with images but batch.image is None")
            seqs = batch.has_image.nonzero().squeeze(1)
            img = self.image(batch.image[seqs].reshape(-1, *IMAGE_SHAPE)).view(len(seqs), t, -1)
            x = x.index_add(0, seqs, img.to(x.dtype))
        return x

    # ------------------------------------------------------------------------------------------- backbone
    def backbone(self, x: Tensor, pos: Tensor | None = None, cache: StepView | PrefillView | None = None) -> Tensor:
        """Tokens (B, T, dim) → normalised hidden states. `pos` (B,) is the position of a single-token step."""
        if pos is None:
            t = x.shape[1]
            if t > self.cfg.context:
                raise ValueError(f"sequence of {t} transitions exceeds the model context {self.cfg.context}")
            rot = torch.view_as_complex(self.rope[:t].float())
        else:
            rot = torch.view_as_complex(self.rope[pos].float())[:, None, None]
        for layer in self.layers:
            x = layer(x, rot, cache)
        return self.norm(x)

    def forward(self, batch: Batch) -> Tensor:
        """Hidden states (B, T, dim) of every step (full causal forward)."""
        return self.backbone(self.embed(batch))

    def logits(self, hidden: Tensor, dims: Tensor | None = None) -> Tensor:
        """(…, dim) → (…, A, n_bins) raw logits of action dims `dims` (default: all 28), for small inputs."""
        n_bins = self.cfg.tokenizer.n_bins
        if dims is None:
            return self.decoder(hidden).view(*hidden.shape[:-1], MAX_ACT_DIMS, n_bins)
        weight = self.decoder.weight.view(MAX_ACT_DIMS, n_bins, -1)[dims].reshape(len(dims) * n_bins, -1)
        return (hidden @ weight.t()).view(*hidden.shape[:-1], len(dims), n_bins)

    # ----------------------------------------------------------------------------------------------- loss
    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        """Mean cross-entropy over the real action dims of valid steps, and detached metrics.

        Metrics: ``loss``, ``acc`` (fraction of target dims predicted right), ``acc_action`` (fraction of steps
        with every dim right), ``targets`` (count of target dims), ``seq_correct`` / ``seq_targets`` (B,) for
        per-env accuracy.
        """
        n_bins = self.cfg.tokenizer.n_bins
        b, t = batch.shape
        target = self.encode_actions("target", batch.target, batch, present=batch.valid[..., None])
        active = (batch.act_sizes >= 0).any(0).nonzero().squeeze(1)  # decoder dims real somewhere in the batch
        sel = batch.valid.reshape(-1)
        hidden = self.forward(batch).reshape(b * t, -1)[sel]
        seq = torch.arange(b, device=sel.device).repeat_interleave(t)[sel]
        target = target.reshape(b * t, MAX_ACT_DIMS)[sel][:, active]
        sizes = batch.act_sizes[:, active]
        n_cls = torch.where(sizes > 0, sizes, n_bins)[seq]  # absent dims keep all classes (ignored anyway)
        weight = self.decoder.weight
        if len(active) < MAX_ACT_DIMS:
            weight = weight.view(MAX_ACT_DIMS, n_bins, -1)[active].reshape(len(active) * n_bins, -1)

        chunk = max(1, self.cfg.loss_chunk_logits // max(1, len(active) * n_bins))
        total, pred = ChunkedCrossEntropy.apply(hidden, weight, target, n_cls, n_bins, chunk)
        is_target = target >= 0
        n_targets = is_target.sum()
        loss = total / n_targets.clamp_min(1)
        correct = (pred == target) & is_target
        has_target = is_target.any(-1)
        action_ok = (correct | ~is_target).all(-1) & has_target
        metrics = {
            "loss": loss.detach(),
            "acc": correct.sum() / n_targets.clamp_min(1),
            "acc_action": action_ok.sum() / has_target.sum().clamp_min(1),
            "targets": n_targets,
            "seq_correct": torch.zeros(b, dtype=torch.long, device=sel.device).index_add(0, seq, correct.sum(-1)),
            "seq_targets": torch.zeros(b, dtype=torch.long, device=sel.device).index_add(0, seq, is_target.sum(-1)),
        }
        return loss, metrics

    # -------------------------------------------------------------------------------------------- counting
    def param_breakdown(self) -> dict[str, int]:
        """Parameter counts: embeddings (tables, projection, image CNN, bias), backbone, decoder, total."""

        def count(module: nn.Module | None) -> int:
            return 0 if module is None else sum(p.numel() for p in module.parameters())

        out = {
            "embedding_tables": count(self.table),
            "embedding_projection": count(self.proj),
            "image_encoder": count(self.image),
            "token_bias": self.token_bias.numel(),
            "backbone": count(self.layers) + count(self.norm),
            "decoder": count(self.decoder),
        }
        out["embeddings"] = sum(
            out[k] for k in ("embedding_tables", "embedding_projection", "image_encoder", "token_bias")
        )
        out["total"] = out["embeddings"] + out["backbone"] + out["decoder"]
        return out

    def optimizer_groups(self, weight_decay: float) -> list[dict]:
        """AdamW parameter groups: `weight_decay` on the matmul weights (backbone, decoder, projection, CNN),
        none on norms, biases and the fused lookup tables.

        The tables are excluded because decoupled decay shrinks every row each step while a batch touches only
        the rows of the values it holds: the rows of rare values would decay towards zero between their uses.
        """
        decay: list[nn.Parameter] = []
        rest: list[nn.Parameter] = []
        for name, p in self.named_parameters():
            (decay if p.dim() >= 2 and not name.startswith("table.") else rest).append(p)
        return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]

    def matmul_params(self) -> int:
        """Parameters used in a matmul per transition (vector obs): backbone, decoder, projection."""
        p = self.param_breakdown()
        return p["backbone"] + p["decoder"] + p["embedding_projection"]

    def flops_per_transition(self, seq_len: int | None = None, image: bool = False, train: bool = True) -> int:
        """Model FLOPs per transition: 6·N + 12·L·dim·T (train) or 2·N + 4·L·dim·T (forward); see module doc."""
        t = self.cfg.context if seq_len is None else seq_len
        per = 2 * self.matmul_params() + 4 * self.cfg.n_layer * self.cfg.dim * t
        if image:
            per += self.image.flops()
        return 3 * per if train else per


class ChunkedCrossEntropy(torch.autograd.Function):
    """Summed masked cross-entropy of ``hidden @ weight.T`` over token chunks, and the argmax predictions.

    Inputs: hidden (n, dim), weight (A·n_bins, dim), target (n, A) class or -1 (not a target), n_cls (n, A)
    valid classes per dim. Each chunk's logits are formed once; the gradients w.r.t. hidden and weight are
    accumulated chunk by chunk in the forward pass (only when autograd needs them), so at most one chunk of
    logits ever exists and nothing is recomputed: 6·(A·n_bins·dim) FLOPs per token, like a plain linear.
    """

    @staticmethod
    def forward(
        ctx, hidden: Tensor, weight: Tensor, target: Tensor, n_cls: Tensor, n_bins: int, chunk: int
    ) -> tuple[Tensor, Tensor]:
        """Summed cross-entropy over the real targets and the argmax prediction per (token, dim)."""
        n, a = target.shape
        need_grad = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        total = torch.zeros((), device=hidden.device, dtype=torch.float32)
        grad_h = torch.zeros_like(hidden) if need_grad else None
        grad_w = torch.zeros(weight.shape, device=weight.device, dtype=torch.float32) if need_grad else None
        classes = torch.arange(n_bins, device=hidden.device)
        preds = []
        for s in range(0, n, chunk):
            h, tgt = hidden[s : s + chunk], target[s : s + chunk]
            logits = (h @ weight.t()).float().view(len(h), a, n_bins)
            logits.masked_fill_(classes >= n_cls[s : s + chunk, :, None], float("-inf"))
            lse = logits.logsumexp(-1)
            is_target = (tgt >= 0)[..., None]
            picked = logits.gather(-1, tgt.clamp_min(0)[..., None])
            total += ((lse[..., None] - picked) * is_target).sum()
            preds.append(logits.argmax(-1))
            if need_grad:  # d(CE)/d(logits) = softmax - one_hot(target), zero for non-targets
                assert grad_h is not None and grad_w is not None
                g = (logits - lse[..., None]).exp_()
                g.scatter_add_(-1, tgt.clamp_min(0)[..., None], -torch.ones_like(picked))
                g = (g * is_target).view(len(h), a * n_bins)
                grad_h[s : s + chunk] = g.to(h.dtype) @ weight.to(h.dtype)
                grad_w += (g.t().to(h.dtype) @ h).float()
        ctx.save_for_backward(grad_h, grad_w)
        ctx.weight_dtype = weight.dtype
        pred = torch.cat(preds) if preds else target.new_zeros(target.shape)
        ctx.mark_non_differentiable(pred)
        return total, pred

    @staticmethod
    def backward(ctx, grad_total: Tensor, grad_pred: Tensor):
        """Scale the gradients accumulated in the forward pass by the incoming gradient of the loss."""
        grad_h, grad_w = ctx.saved_tensors
        return grad_h * grad_total, (grad_w * grad_total).to(ctx.weight_dtype), None, None, None, None


def masked_argmax(logits: Tensor, sizes: Tensor, cont_range: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """Deterministic action classes under the action-space mask.

    `logits` (…, A, n_bins), `sizes` (…, A) with 0 continuous, n>0 categorical (classes < n), -1 absent (class 0
    returned). Continuous dims keep the classes ``cont_range`` = (first, last) (…, A) — the bins inside the Box,
    `tokenizer.action_class_range` — or every bin when it is None. NaN logits count as -inf, so the result is
    always a valid class.
    """
    n_bins = logits.shape[-1]
    classes = torch.arange(n_bins, device=logits.device)
    first = torch.zeros_like(sizes)
    last = torch.where(sizes > 0, sizes - 1, torch.where(sizes == 0, n_bins - 1, 0))
    if cont_range is not None:
        first = torch.where(sizes == 0, cont_range[0], first)
        last = torch.where(sizes == 0, cont_range[1], last)
    invalid = (classes < first[..., None]) | (classes > last[..., None])
    clean = logits.float().nan_to_num(nan=float("-inf")).masked_fill(invalid, float("-inf"))
    best, picked = clean.max(-1)
    return torch.where(best == float("-inf"), first, picked)  # nothing valid is finite: the first valid class
