"""The SOMO denoiser f_θ (SOMO §3.1, Eq. 1–4: ``../shared/reference/somo_paper.md``).

Shapes (B batch, L links — padded to the longest hand in the batch, P object tokens, d width,
C_l = ``link_latent``, C_o = ``object_latent``):

- robot token (Eq. 1): ``[p_l (6), φ_link(e_l) (d_link)]``, p_l the noisy pose
  [t̃ (3), r̃ (3)], φ_link a two-layer MLP C_l → d_link → d_link (SiLU between), then a linear
  projection to d. No positional encoding: a hand's links are a set and the link embedding
  carries their identity, so permuting a hand's links permutes the outputs;
- object tokens: a linear projection C_o → d (the encoder's 64 channels + s_O);
- timestep: sinusoidal embedding (``time_embed``) → MLP → c_m (B, d); every block maps
  SiLU(c_m) to shift/scale/gate for its three sub-blocks (AdaLN-Zero, DiT);
- block (Eq. 2–4): self-attention over the valid links of each hand (key-padding mask), then
  cross-attention from links to object tokens, then the FFN, each pre-normalised by AdaLN and
  gated;
- output: final AdaLN, then two separate MLP heads d → d → 3 for the translation and rotation
  noise, concatenated → (B, L, 6); zero at padded links.

Classifier-free guidance (§3.3): an example with ``cond = False`` is unconditional — its object
tokens are not used (V_O ← 0) and its cross-attention sub-block is skipped (computed only for the
conditioned rows), so its output does not depend on its object tokens at all.

Two entry points. :meth:`SomoDenoiser.forward` is the general one (training: every example at its
own step, any mix of conditioned rows, inputs checked at every call). :meth:`SomoDenoiser.predict`
is the sampler's: every example at one step, and what does not change over a sampling run
computed once for it — the object side of the cross-attention (projection, keys, values, split
per head: :meth:`~SomoDenoiser.object_context`), the robot side (φ_link(e_l) and its share of the
robot-token projection: :meth:`~SomoDenoiser.link_context`) and every step's timestep embedding
and AdaLN modulations (the shift / scale folded into the layer norm's affine parameters:
:meth:`~SomoDenoiser.step_conditioning`). It takes the guided 2B batch as the B
examples once: the conditioned copy is the batch's last B rows, so the cross-attention works on
that slice, and the first block's self-attention — the same for both copies — runs once
(``twin``); a batch without padding skips the masks. These are the same operations in another
order: the outputs are the general path's (tested to float rounding; equal to the bit in the
default sample stage).

Initialisation (DiT): linear layers Xavier-uniform with zero bias, timestep MLP N(0, 0.02²); every
AdaLN modulation layer and the last layer of both heads are zero, so at initialisation every gate
is 0 (each block is the identity) and the predicted noise is 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from pipeline.core.errors import InputError
from pipeline.somo.config import DenoiserConfig


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """t: (B,) diffusion steps (any numeric dtype) → (B, dim) float32 [cos(t·f), sin(t·f)],
    f = max_period^(−k/(dim/2)), k = 0 … dim/2 − 1 (DiT / ADM)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period)
                      * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """AdaLN: x (B, N, d) normalised features, shift / scale (B, d) or (1, d) → x·(1 + scale) +
    shift."""
    return x * (1 + scale[:, None]) + shift[:, None]


LN_EPS = 1e-6


@dataclass(frozen=True)
class AdaLN:
    """One sub-block's AdaLN-Zero modulation (shift, scale, gate from c_m), ready to apply to
    features x (B, N, d).

    Per example (``folded`` False): ``shift`` / ``scale`` (B, d), ``gate`` (B, 1, d). One
    modulation for the whole batch (every example at one step; ``folded`` True): ``scale``
    holds 1 + scale and, with ``shift``, (d,) — the layer norm's own affine parameters (one
    pass over x instead of three); ``gate`` (1, 1, d). ``gate`` is None for the output layer
    (no residual)."""

    shift: torch.Tensor
    scale: torch.Tensor
    gate: torch.Tensor | None
    folded: bool

    @classmethod
    def of(cls, shift: torch.Tensor, scale: torch.Tensor,
           gate: torch.Tensor | None = None) -> AdaLN:
        """From shift / scale / gate (B, d), or (1, d) for one modulation of the batch."""
        g = None if gate is None else gate[:, None]
        if shift.shape[0] == 1:
            return cls(shift[0], 1 + scale[0], g, True)
        return cls(shift, scale, g, False)

    def norm(self, x: torch.Tensor) -> torch.Tensor:
        """LayerNorm without affine parameters (ε = 1e-6), then x·(1 + scale) + shift:
        (B, N, d) → (B, N, d)."""
        d = x.shape[-1]
        if self.folded:
            return F.layer_norm(x, (d,), self.scale, self.shift, LN_EPS)
        return modulate(F.layer_norm(x, (d,), None, None, LN_EPS), self.shift, self.scale)

    def residual(self, x: torch.Tensor, branch: torch.Tensor) -> torch.Tensor:
        """The gated residual x + gate ⊙ branch: x, branch (B, N, d)."""
        return torch.addcmul(x, self.gate, branch)

    def rows(self, r: slice | torch.Tensor) -> AdaLN:
        """The modulation of some rows of the batch (itself when folded)."""
        if self.folded:
            return self
        return AdaLN(self.shift[r], self.scale[r], None if self.gate is None else self.gate[r],
                     False)


@dataclass(frozen=True)
class StepConditioning:
    """Everything the diffusion step decides, per layer: ``blocks`` the (self-attention,
    cross-attention, FFN) modulations of every block, ``out`` the output layer's. Built by
    :meth:`SomoDenoiser.conditioning` (per example, or folded for one step) and, once per
    sampling run for all its steps, by :meth:`SomoDenoiser.step_conditioning`."""

    blocks: list[tuple[AdaLN, AdaLN, AdaLN]]
    out: AdaLN


class Mlp(nn.Module):
    """Two linear layers with SiLU between: (..., d_in) → (..., d_hidden) → (..., d_out)."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.fc2 = nn.Linear(d_hidden, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., d_in) → (..., d_out)."""
        return self.fc2(F.silu(self.fc1(x)))


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int,
           key_mask: torch.Tensor | None = None, *,
           kv_heads: tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]] | None = None
           ) -> torch.Tensor:
    """Multi-head softmax(q kᵀ / √d_h) v. q: (B, N, d); k, v: (B, M, d), head h being channels
    h·d_h … (h + 1)·d_h − 1 (d_h = d / heads) of each; key_mask: (B, M) bool, True = may be
    attended to → (B, N, d), the heads side by side.

    Training (autograd on) uses torch's fused kernel on the (B, H, N, d_h) view. Without
    autograd, each head's two products run on strided slices of q, k, v (batched GEMMs take the
    row stride as it is), with the mask as an additive −∞ bias: no head-major copies of q, k, v
    or of the output, which made about a fifth of the sampling time (measured, 512 × 4 heads ×
    22 links: 6–8 vs 7–11 ms on 2 threads, 11 vs 15–28 ms on one; the same numbers to the
    last bit). The fused kernel is faster with its backward pass (43 vs 57 ms).

    kv_heads: (without autograd) the keys already split per head and transposed, (B, d_h, M)
    each, and the values per head (B, M, d_h) — :func:`split_heads` of k, v, made once when
    they serve many calls (an object's, over the denoising steps)."""
    B, N, d = q.shape
    dh = d // heads
    if torch.is_grad_enabled():
        def split(x: torch.Tensor) -> torch.Tensor:
            return x.unflatten(-1, (heads, dh)).transpose(1, 2)        # (B, H, ·, d_h)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(split(q), split(k), split(v), attn_mask=mask)
        return out.transpose(1, 2).reshape(B, N, d)
    kt, vs = split_heads(k, v, heads) if kv_heads is None else kv_heads
    if key_mask is None:
        bias, beta = q.new_zeros(()), 0.0          # ignored (beta = 0); baddbmm needs one
    else:
        bias = q.new_zeros(B, 1, key_mask.shape[1]).masked_fill(~key_mask[:, None],
                                                                 float("-inf"))
        beta = 1.0
    outs = [torch.bmm(torch.baddbmm(bias, qh, kh, beta=beta, alpha=dh ** -0.5).softmax(-1), vh)
            for qh, kh, vh in zip(q.split(dh, -1), kt, vs)]
    return torch.cat(outs, dim=-1)


def split_heads(k: torch.Tensor, v: torch.Tensor, heads: int
                ) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
    """k, v: (B, M, d) → per head, kᵀ (B, d_h, M) and v (B, M, d_h) (strided views)."""
    dh = k.shape[-1] // heads
    return k.transpose(1, 2).split(dh, 1), v.split(dh, -1)


class SelfAttention(nn.Module):
    """Multi-head self-attention over the links of each hand (Eq. 2)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None) -> torch.Tensor:
        """x: (B, L, d); key_mask: (B, L) bool, True = a valid link that may be attended to, or
        None when every link is valid → (B, L, d). Padded keys get zero weight, so they cannot
        influence any query."""
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        return self.out(attend(q, k, v, self.heads, key_mask))


class CrossAttention(nn.Module):
    """Multi-head cross-attention from link features to object features (Eq. 3)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def keys_values(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """context: (B, P, d) object features → keys, values (B, P, d) each (heads side by
        side, as :func:`attend` takes them)."""
        k, v = self.kv(context).chunk(2, dim=-1)
        return k, v

    def forward(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                group: int = 1, kv_heads: tuple | None = None) -> torch.Tensor:
        """x: (B, L, d) queries; k, v: (B / group, P, d) from :meth:`keys_values`, one per run
        of ``group`` consecutive examples conditioned on the same object (``kv_heads``: them
        split per head, :func:`split_heads`) → (B, L, d). A run's queries attend as one
        (group · L)-row matrix: the same products as per example, in a few large matrix
        products instead of many small ones."""
        q = self.q(x)
        if group > 1:
            B, L, d = q.shape
            return self.out(attend(q.reshape(B // group, group * L, d), k, v, self.heads,
                                   kv_heads=kv_heads).reshape(B, L, d))
        return self.out(attend(q, k, v, self.heads, kv_heads=kv_heads))


@dataclass
class ObjectContext:
    """The object side of the cross-attention, computed once per batch of object tokens and
    reused at every denoising step (it does not depend on the step): ``rows`` (Bc,) long, the
    conditioned examples of the batch; ``keys`` / ``values``: per block (Bc / group, P, d);
    ``tail``: the index of the first conditioned row when they are the batch's last Bc rows
    (``rows`` = tail … B − 1, as in the guided 2B batch), else None; ``group``: with a tail,
    the conditioned rows come in runs of ``group`` consecutive examples with the same object
    tokens (a sampler's n grasps per object), keys / values held once per run; ``heads``: per
    block, the keys and values split per head (:func:`split_heads`), or None to split them at
    every call."""

    rows: torch.Tensor
    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    tail: int | None = None
    group: int = 1
    heads: list[tuple] | None = None

    def block(self, i: int) -> tuple[torch.Tensor | None, torch.Tensor | None, tuple | None]:
        """Block i's keys, values and their heads (None, None, None without conditioned
        rows)."""
        if not self.rows.numel():
            return None, None, None
        return self.keys[i], self.values[i], None if self.heads is None else self.heads[i]


@dataclass
class LinkContext:
    """The robot side that does not depend on the diffusion step, computed once per batch of
    link latents: ``features`` (B, L, d) = the link-embedding share of the robot-token
    projection, W_φ · φ_link(e_l) + b (zero latent at padded links); ``link_mask`` (B, L) bool
    the mask it was computed with; ``padded``: whether any link is padding (else the masks are
    skipped: a sampler's batches hold one link count)."""

    features: torch.Tensor
    link_mask: torch.Tensor
    padded: bool = True


class SomoBlock(nn.Module):
    """One AdaLN-Zero transformer layer: Eq. 2 (self-attention), Eq. 3 (cross-attention),
    Eq. 4 (FFN), each ``x + g ⊙ branch(AdaLN(x, c_m))``."""

    def __init__(self, cfg: DenoiserConfig) -> None:
        super().__init__()
        d = cfg.width
        self.self_attn = SelfAttention(d, cfg.heads)
        self.cross_attn = CrossAttention(d, cfg.heads)
        self.ffn = nn.Sequential(
            nn.Linear(d, cfg.ffn_hidden),
            nn.GELU(approximate="tanh" if cfg.ffn_activation == "gelu_tanh" else "none"),
            nn.Linear(cfg.ffn_hidden, d))
        # SiLU(c_m) → shift, scale, gate for each of the three sub-blocks (zero-initialised)
        self.modulation = nn.Linear(d, 9 * d)

    def modulations(self, c: torch.Tensor) -> tuple[AdaLN, AdaLN, AdaLN]:
        """c: (B, d) timestep embeddings c_m, or (1, d) for the whole batch → the
        self-attention, cross-attention and FFN modulations."""
        m = self.modulation(F.silu(c)).chunk(9, dim=-1)
        return AdaLN.of(*m[0:3]), AdaLN.of(*m[3:6]), AdaLN.of(*m[6:9])

    def forward(self, x: torch.Tensor, mod: tuple[AdaLN, AdaLN, AdaLN],
                key_mask: torch.Tensor | None, rows: torch.Tensor, k: torch.Tensor | None,
                v: torch.Tensor | None, tail: int | None = None, twin: bool = False,
                group: int = 1, kv_heads: tuple | None = None) -> torch.Tensor:
        """x: (B, L, d) link features; mod: :meth:`modulations` (per example, or folded for
        the batch); key_mask: (B, L) bool True = valid link, or None when no link is padding;
        rows: (Bc,) long, the conditioned examples; k, v: (Bc, P, d) their object keys /
        values; tail: ``rows[0]`` when the rows are the batch's last Bc
        (:class:`ObjectContext`); group: with a tail, k / v are (Bc / group, P, d), one per
        run of ``group`` rows with one object (``kv_heads``: them split per head). The
        cross-attention branch runs for those rows only: for the others (unconditional) it is
        skipped, i.e. contributes exactly 0.

        twin: the guided batch's first block — x is (B / 2, L, d), the features both halves
        share (B / 2 unconditional examples, then the same B / 2 conditioned: tail = B / 2,
        folded modulations); key_mask is then that of the B / 2; its self-attention runs once
        for the two, then the conditioned copy gets the cross-attention → (B, L, d), what the
        full batch would give."""
        m1, m2, m3 = mod
        x = m1.residual(x, self.self_attn(m1.norm(x), key_mask))
        if twin:
            cross = m2.residual(x, self.cross_attn(m2.norm(x), k, v, group, kv_heads))
            x = torch.cat([x, cross])
        elif rows.numel():
            if tail is not None:
                xs, m = x[tail:], m2.rows(slice(tail, None))
                cross = m.residual(xs, self.cross_attn(m.norm(xs), k, v, group, kv_heads))
                x = torch.cat([x[:tail], cross]) if tail else cross
            else:
                m = m2.rows(rows)
                x = x.index_add(0, rows, m.gate * self.cross_attn(m.norm(x[rows]), k, v,
                                                                  kv_heads=kv_heads))
        return m3.residual(x, self.ffn(m3.norm(x)))


class SomoDenoiser(nn.Module):
    """f_θ: noisy link poses + link / object tokens + diffusion step → predicted noise ε̂."""

    def __init__(self, cfg: DenoiserConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.width
        self.link_mlp = Mlp(cfg.link_latent, cfg.d_link, cfg.d_link)          # φ_link
        self.robot_in = nn.Linear(cfg.pose_dim + cfg.d_link, d)
        self.object_in = nn.Linear(cfg.object_latent, d)
        self.time_mlp = Mlp(cfg.time_embed, d, d)
        self.blocks = nn.ModuleList([SomoBlock(cfg) for _ in range(cfg.layers)])
        self.modulation_out = nn.Linear(d, 2 * d)
        self.head_translation = Mlp(d, d, 3)
        self.head_rotation = Mlp(d, d, 3)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """DiT initialisation (see the module docstring): AdaLN-Zero modulations and the last
        layer of both heads are zero, everything else Xavier-uniform / N(0, 0.02²)."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        for lin in (self.time_mlp.fc1, self.time_mlp.fc2):
            nn.init.normal_(lin.weight, std=0.02)
        zero = [b.modulation for b in self.blocks] + [
            self.modulation_out, self.head_translation.fc2, self.head_rotation.fc2]
        for lin in zero:
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def object_context(self, object_tokens: torch.Tensor | None, cond: torch.Tensor
                       ) -> ObjectContext:
        """The cross-attention keys / values of the conditioned examples, per block.

        Args:
            object_tokens: (B, P, object_latent) object patch tokens with s_O appended, or None
                (then ``cond`` must be all False).
            cond: (B,) bool, True = conditioned on the object.
        """
        B = cond.shape[0]
        if cond.dtype != torch.bool or cond.ndim != 1:
            raise InputError(f"cond must be a (B,) bool tensor, got {tuple(cond.shape)} "
                             f"{cond.dtype}", fix="pass one flag per example")
        rows = cond.nonzero().squeeze(1)
        if not rows.numel():
            return ObjectContext(rows, [], [])
        if object_tokens is None:
            raise InputError("cond asks for object conditioning but object_tokens is None",
                             fix="pass object_tokens, or cond all False")
        if object_tokens.ndim != 3 or object_tokens.shape[0] != B \
                or object_tokens.shape[2] != self.cfg.object_latent:
            raise InputError(f"object_tokens must be (B, P, {self.cfg.object_latent}) with "
                             f"B = {B}, got {tuple(object_tokens.shape)}",
                             fix=f"append s_O to the {self.cfg.object_latent - 1} encoder "
                                 "channels")
        tail = B - len(rows) if bool(cond[B - len(rows):].all()) else None
        tokens = object_tokens[rows] if tail is None else object_tokens[tail:]
        group = 1 if tail is None else _run_length(tokens)
        context = self.object_in(tokens[::group])
        kv = [block.cross_attn.keys_values(context) for block in self.blocks]  # (Bc/g, P, d)
        heads = [split_heads(k, v, self.cfg.heads) for k, v in kv]
        return ObjectContext(rows, [k for k, _ in kv], [v for _, v in kv], tail, group, heads)

    def link_context(self, link_latent: torch.Tensor, link_mask: torch.Tensor) -> LinkContext:
        """The step-independent share of the robot tokens (:class:`LinkContext`).

        Args:
            link_latent: (B, L, link_latent) frozen encoder token of each link (values at
                padded links ignored).
            link_mask: (B, L) bool, True = valid link.
        """
        cfg = self.cfg
        if link_latent.shape != (*link_mask.shape, cfg.link_latent):
            raise InputError(f"link_latent {tuple(link_latent.shape)} does not match link_mask "
                             f"{tuple(link_mask.shape)}",
                             fix=f"pass link_latent (B, L, {cfg.link_latent})")
        latent = torch.where(link_mask[..., None], link_latent, 0.0)
        w = self.robot_in.weight                                # (d, pose_dim + d_link)
        features = F.linear(self.link_mlp(latent), w[:, cfg.pose_dim:], self.robot_in.bias)
        return LinkContext(features, link_mask, not bool(link_mask.all()))

    def conditioning(self, t: torch.Tensor) -> StepConditioning:
        """t: (B,) long diffusion steps → the modulations of every layer: folded (one row for
        the batch) when every example is at the same step, else per example."""
        if bool((t == t[0]).all()):
            t = t[:1]
        c = self.time_mlp(timestep_embedding(t, self.cfg.time_embed).to(
            self.robot_in.weight.dtype))                                        # (B | 1, d)
        blocks = [b.modulations(c) for b in self.blocks]    # before the output layer's: the
        shift, scale = self.modulation_out(F.silu(c)).chunk(2, dim=-1)  # order gradients sum in
        return StepConditioning(blocks, AdaLN.of(shift, scale))

    def step_conditioning(self, steps: list[int]) -> list[StepConditioning]:
        """The folded modulations of a sampling run's diffusion steps, one per step in order —
        each computed as :meth:`forward` computes a one-step batch's (one row through the
        timestep MLP and the modulation layers: a GEMM of S rows rounds differently), so a
        sampler's predictions equal forward's to the bit. Computed once per run and shared by
        its batches."""
        dev = self.robot_in.weight.device
        return [self.conditioning(torch.tensor([t], dtype=torch.long, device=dev))
                for t in steps]

    def _validate(self, pose: torch.Tensor, link_latent: torch.Tensor | None,
                  links: LinkContext | None, link_mask: torch.Tensor, t: torch.Tensor) -> None:
        """forward's input checks (shapes, mask dtype, at least one link per example)."""
        cfg = self.cfg
        B, L = link_mask.shape
        latent_ok = links is not None or (link_latent is not None and
                                          link_latent.shape == (B, L, cfg.link_latent))
        if pose.shape != (B, L, cfg.pose_dim) or not latent_ok or t.shape != (B,):
            raise InputError(f"denoiser inputs disagree: pose {tuple(pose.shape)}, link_latent "
                             f"{None if link_latent is None else tuple(link_latent.shape)}, "
                             f"link_mask {tuple(link_mask.shape)}, t {tuple(t.shape)}",
                             fix=f"pass pose (B, L, {cfg.pose_dim}), link_latent "
                                 f"(B, L, {cfg.link_latent}), link_mask (B, L), t (B,)")
        if link_mask.dtype != torch.bool:
            raise InputError(f"link_mask must be bool, got {link_mask.dtype}",
                             fix="pass link_mask as a bool tensor (True = valid link)")
        if not bool(link_mask.any(dim=1).all()):
            raise InputError("an example of the batch has no valid link",
                             fix="give every example at least one link (link_mask True)")

    def _heads(self, x: torch.Tensor, out: AdaLN) -> torch.Tensor:
        """x: (B, L, d) final features → (B, L, 6) [ε̂^t, ε̂^r]."""
        h = out.norm(x)
        return torch.cat([self.head_translation(h), self.head_rotation(h)], dim=-1)

    def forward(self, pose: torch.Tensor, link_latent: torch.Tensor | None,
                link_mask: torch.Tensor,
                t: torch.Tensor, object_tokens: torch.Tensor | None = None,
                cond: torch.Tensor | None = None, *,
                context: ObjectContext | None = None,
                links: LinkContext | None = None) -> torch.Tensor:
        """Predict the noise added to every valid link's pose.

        Args:
            pose: (B, L, 6) noisy poses p^(m) = [t̃ (3), r̃ (3)] (object-centric frame).
            link_latent: (B, L, link_latent) frozen encoder token of each link (None when
                ``links`` is given).
            link_mask: (B, L) bool, True = valid link, False = padding; every example needs at
                least one valid link. Values at padded positions are ignored.
            t: (B,) long diffusion step index in [0, T).
            object_tokens: (B, P, object_latent) object patch tokens with s_O appended, or None
                when the whole batch is unconditional.
            cond: (B,) bool, True = conditioned on the object, False = unconditional (object
                tokens unused, cross-attention skipped: V_O ← 0). Default: all True when
                ``object_tokens`` is given, else all False.
            context: :meth:`object_context` of (object_tokens, cond), computed once and reused
                over the denoising steps (then ``object_tokens`` / ``cond`` are not needed).
            links: :meth:`link_context` of (link_latent, link_mask), computed once and reused
                over the steps (then ``link_latent`` is not read and may be None).

        Returns:
            (B, L, 6) predicted noise [ε̂^t (3), ε̂^r (3)]; zero at padded links.
        """
        cfg = self.cfg
        B, L = link_mask.shape
        self._validate(pose, link_latent, links, link_mask, t)
        if context is None:
            if cond is None:
                cond = torch.full((B,), object_tokens is not None, dtype=torch.bool,
                                  device=link_mask.device)
            if cond.shape != (B,):
                raise InputError(f"cond must be a (B,) = ({B},) bool tensor, got "
                                 f"{tuple(cond.shape)}", fix="pass one flag per example")
            context = self.object_context(object_tokens, cond)
        if links is None:
            links = self.link_context(link_latent, link_mask)
        elif links.features.shape != (B, L, cfg.width) or (
                links.link_mask is not link_mask and not torch.equal(links.link_mask, link_mask)):
            raise InputError(f"link context {tuple(links.features.shape)} does not match the "
                             f"batch ({B}, {L})", fix="compute it from this batch's link_latent")
        valid = link_mask[..., None]
        pose = torch.where(valid, pose, 0.0)
        x = links.features + F.linear(pose, self.robot_in.weight[:, :cfg.pose_dim])  # (B, L, d)
        step = self.conditioning(t)
        for i, block in enumerate(self.blocks):
            k, v, kv_heads = context.block(i)
            x = block(x, step.blocks[i], link_mask, context.rows, k, v, context.tail,
                      group=context.group, kv_heads=kv_heads)
        return torch.where(valid, self._heads(x, step.out), 0.0)

    def predict(self, pose: torch.Tensor, links: LinkContext, step: StepConditioning,
                context: ObjectContext | None = None) -> torch.Tensor:
        """The sampler's forward: every example at one diffusion step, its step-independent
        inputs computed once per run (their checks with them).

        Args:
            pose: (B, L, 6) noisy poses (normalised object-centric frame).
            links: :meth:`link_context` of the B examples.
            step: the step's folded modulations (:meth:`step_conditioning`).
            context: None — the B examples unconditional; or the object context of the guided
                2B batch (``guidance.guidance_context``: B unconditional rows, then the B
                conditioned, ``tail`` = B). The two copies share the pose and links, so the
                first block's self-attention runs once for both (``twin``).

        Returns:
            (B, L, 6) ε̂ (unconditional), or (2B, L, 6): the B unconditional predictions, then
            the B conditioned; zero at padded links. What :meth:`forward` gives for the same
            examples (the guided batch: repeated twice, conditioned as ``context`` says), to
            float rounding.
        """
        B, L = links.link_mask.shape
        if pose.shape != (B, L, self.cfg.pose_dim):
            raise InputError(f"pose {tuple(pose.shape)} does not match the link context "
                             f"({B}, {L})", fix=f"pass pose (B, L, {self.cfg.pose_dim})")
        guided = context is not None and context.rows.numel() > 0
        if guided and context.tail != B:
            raise InputError(f"a guided batch's context must condition its last {B} of "
                             f"{2 * B} rows, got tail {context.tail}",
                             fix="build it with guidance.guidance_context")
        key_mask = links.link_mask if links.padded else None
        if links.padded:
            pose = torch.where(links.link_mask[..., None], pose, 0.0)
        x = links.features + F.linear(pose, self.robot_in.weight[:, :self.cfg.pose_dim])
        if not guided:
            none = torch.empty(0, dtype=torch.long, device=x.device)       # no conditioned row
            for i, block in enumerate(self.blocks):
                x = block(x, step.blocks[i], key_mask, none, None, None)
        else:
            twice = None if key_mask is None else key_mask.repeat(2, 1)
            for i, block in enumerate(self.blocks):
                k, v, kv_heads = context.block(i)
                x = block(x, step.blocks[i], key_mask if i == 0 else twice, context.rows, k, v,
                          B, twin=i == 0, group=context.group, kv_heads=kv_heads)
            key_mask = twice
        eps = self._heads(x, step.out)
        return eps if key_mask is None else torch.where(key_mask[..., None], eps, 0.0)


def _run_length(tokens: torch.Tensor) -> int:
    """g > 1 when tokens (B, P, C) come in runs of g consecutive equal examples (B / g runs),
    else 1."""
    B = tokens.shape[0]
    same = (tokens[1:] == tokens[:-1]).flatten(1).all(dim=1)           # (B − 1,)
    g = int(same.long().cumprod(0).sum()) + 1                          # the first run's length
    if g == 1 or B % g:
        return 1
    runs = tokens.view(B // g, g, *tokens.shape[1:])
    return g if bool((runs == runs[:, :1]).all()) else 1


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters (``requires_grad``) of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
