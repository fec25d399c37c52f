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
conditioned rows), so its output does not depend on its object tokens at all. The object side of
the cross-attention (projection, keys, values) does not depend on the diffusion step: a sampler
computes it once (:meth:`SomoDenoiser.object_context`) and passes it to every step. So does the
robot side: φ_link(e_l) and its share of the robot-token projection do not depend on the step
either (:meth:`SomoDenoiser.link_context`). When every example of a batch is at the same
diffusion step (sampling), the timestep embedding and every AdaLN modulation are computed once,
for one row, and broadcast (the AdaLN shift / scale then fold into the layer norm's affine
parameters); when the conditioned examples are the batch's last rows (the guided 2B batch), the
cross-attention works on that slice, not on gathered / scattered rows; and when the two halves
of a guided batch are copies of one another (``twin``: the same poses, links and step, only the
condition differs), the first block's self-attention — the same for both — runs once, for one
half. These are the same operations in another order: outputs agree with the general path to
float rounding.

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


def adaln(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """LayerNorm without affine parameters (ε = 1e-6), then AdaLN: x (B, N, d); shift / scale
    (B, d), or (1, d) — one modulation for the whole batch, folded into the layer norm's own
    affine step (one pass over x instead of three) → (B, N, d)."""
    d = x.shape[-1]
    if shift.shape[0] == 1:
        return F.layer_norm(x, (d,), 1 + scale[0], shift[0], LN_EPS)
    return modulate(F.layer_norm(x, (d,), None, None, LN_EPS), shift, scale)


def gated(x: torch.Tensor, gate: torch.Tensor, branch: torch.Tensor) -> torch.Tensor:
    """The gated residual x + gate ⊙ branch: x, branch (B, N, d); gate (B, d) or (1, d)."""
    return torch.addcmul(x, gate[:, None], branch)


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
           key_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Multi-head softmax(q kᵀ / √d_h) v. q: (B, N, d); k, v: (B, M, d), head h being channels
    h·d_h … (h + 1)·d_h − 1 (d_h = d / heads) of each; key_mask: (B, M) bool, True = may be
    attended to → (B, N, d), the heads side by side.

    Training (autograd on) uses torch's fused kernel on the (B, H, N, d_h) view. Without
    autograd, each head's two products run on strided slices of q, k, v (batched GEMMs take the
    row stride as it is), with the mask as an additive −∞ bias: no head-major copies of q, k, v
    or of the output, which made about a fifth of the sampling time (measured, 512 × 4 heads ×
    22 links: 6–8 vs 7–11 ms on 2 threads, 11 vs 15–28 ms on one; the same numbers to the
    last bit). The fused kernel is faster with its backward pass (43 vs 57 ms)."""
    B, N, d = q.shape
    dh = d // heads
    if torch.is_grad_enabled():
        def split(x: torch.Tensor) -> torch.Tensor:
            return x.unflatten(-1, (heads, dh)).transpose(1, 2)        # (B, H, ·, d_h)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(split(q), split(k), split(v), attn_mask=mask)
        return out.transpose(1, 2).reshape(B, N, d)
    if key_mask is None:
        bias = q.new_zeros(1, 1, 1).expand(B, N, k.shape[1])
        beta = 0.0
    else:
        bias = q.new_zeros(B, 1, k.shape[1]).masked_fill(~key_mask[:, None], float("-inf"))
        beta = 1.0
    outs = []
    for h in range(heads):
        c = slice(h * dh, (h + 1) * dh)
        s = torch.baddbmm(bias, q[..., c], k[..., c].transpose(1, 2), beta=beta,
                          alpha=dh ** -0.5)
        outs.append(torch.bmm(s.softmax(-1), v[..., c]))
    return torch.cat(outs, dim=-1)


class SelfAttention(nn.Module):
    """Multi-head self-attention over the links of each hand (Eq. 2)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        """x: (B, L, d); key_mask: (B, L) bool, True = a valid link that may be attended to →
        (B, L, d). Padded keys get zero weight, so they cannot influence any query."""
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
                group: int = 1) -> torch.Tensor:
        """x: (B, L, d) queries; k, v: (B / group, P, d) from :meth:`keys_values`, one per run
        of ``group`` consecutive examples conditioned on the same object → (B, L, d). A run's
        queries attend as one (group · L)-row matrix: the same products as per example, in a
        few large matrix products instead of many small ones."""
        q = self.q(x)
        if group > 1:
            B, L, d = q.shape
            return self.out(attend(q.reshape(B // group, group * L, d), k, v,
                                   self.heads).reshape(B, L, d))
        return self.out(attend(q, k, v, self.heads))


@dataclass
class ObjectContext:
    """The object side of the cross-attention, computed once per batch of object tokens and
    reused at every denoising step (it does not depend on the step): ``rows`` (Bc,) long, the
    conditioned examples of the batch; ``keys`` / ``values``: per block (Bc / group, P, d);
    ``tail``: the index of the first conditioned row when they are the batch's last Bc rows
    (``rows`` = tail … B − 1, as in the guided 2B batch), else None; ``group``: with a tail,
    the conditioned rows come in runs of ``group`` consecutive examples with the same object
    tokens (a sampler's n grasps per object), keys / values held once per run."""

    rows: torch.Tensor
    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    tail: int | None = None
    group: int = 1


@dataclass
class LinkContext:
    """The robot side that does not depend on the diffusion step, computed once per batch of
    link latents: ``features`` (B, L, d) = the link-embedding share of the robot-token
    projection, W_φ · φ_link(e_l) + b (zero latent at padded links); ``link_mask`` (B, L) bool
    the mask it was computed with."""

    features: torch.Tensor
    link_mask: torch.Tensor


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

    def forward(self, x: torch.Tensor, c: torch.Tensor, link_mask: torch.Tensor,
                rows: torch.Tensor, k: torch.Tensor | None, v: torch.Tensor | None,
                tail: int | None = None, twin: bool = False, group: int = 1) -> torch.Tensor:
        """x: (B, L, d) link features; c: (B, d) timestep embedding c_m, or (1, d) when every
        example is at the same step; link_mask: (B, L) bool True = valid link; rows: (Bc,)
        long, the conditioned examples; k, v: (Bc, P, d) their object keys / values;
        tail: ``rows[0]`` when the rows are the batch's last Bc (:class:`ObjectContext`);
        group: with a tail, k / v are (Bc / group, P, d), one per run of ``group`` rows with one
        object. The cross-attention branch runs for those rows only: for the others
        (unconditional) it is skipped, i.e. contributes exactly 0.

        twin: the guided batch's first block — x is (B / 2, L, d), the features both halves
        share (B / 2 unconditional examples, then the same B / 2 conditioned: tail = B / 2,
        c (1, d)); its self-attention runs once for the two, then the conditioned copy gets the
        cross-attention → (B, L, d), what the full batch would give."""
        (shift1, scale1, gate1, shift2, scale2, gate2,
         shift3, scale3, gate3) = self.modulation(F.silu(c)).chunk(9, dim=-1)
        if twin:
            half = link_mask[:x.shape[0]]
            x = gated(x, gate1, self.self_attn(adaln(x, shift1, scale1), half))
            cross = gated(x, gate2, self.cross_attn(adaln(x, shift2, scale2), k, v, group))
            x = torch.cat([x, cross])
            return gated(x, gate3, self.ffn(adaln(x, shift3, scale3)))
        x = gated(x, gate1, self.self_attn(adaln(x, shift1, scale1), link_mask))
        if rows.numel():
            one = c.shape[0] == 1
            if tail is not None:
                s = tail
                xs = x[s:]
                sh, sc, g = (shift2, scale2, gate2) if one else (shift2[s:], scale2[s:],
                                                                  gate2[s:])
                cross = gated(xs, g, self.cross_attn(adaln(xs, sh, sc), k, v, group))
                x = torch.cat([x[:s], cross]) if s else cross
            else:
                sh, sc, g = (shift2, scale2, gate2) if one else (shift2[rows], scale2[rows],
                                                                  gate2[rows])
                cross = g[:, None] * self.cross_attn(adaln(x[rows], sh, sc), k, v)
                x = x.index_add(0, rows, cross)
        return gated(x, gate3, self.ffn(adaln(x, shift3, scale3)))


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

    @staticmethod
    def _is_twin_batch(pose: torch.Tensor, features: torch.Tensor, link_mask: torch.Tensor,
                       t: torch.Tensor, context: ObjectContext, one_step: bool) -> bool:
        """Whether a (2B, …) batch is B unconditional examples, then the same B conditioned."""
        B = pose.shape[0]
        h = B // 2
        return (B % 2 == 0 and h > 0 and one_step and context.tail == h
                and torch.equal(pose[:h], pose[h:]) and torch.equal(features[:h], features[h:])
                and torch.equal(link_mask[:h], link_mask[h:]))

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
        return ObjectContext(rows, [k for k, _ in kv], [v for _, v in kv], tail, group)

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
        return LinkContext(features, link_mask)

    def forward(self, pose: torch.Tensor, link_latent: torch.Tensor | None,
                link_mask: torch.Tensor,
                t: torch.Tensor, object_tokens: torch.Tensor | None = None,
                cond: torch.Tensor | None = None, *,
                context: ObjectContext | None = None,
                links: LinkContext | None = None, twin: bool = False) -> torch.Tensor:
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
            twin: the batch is a guided 2B batch — B unconditional examples, then the same B
                examples (pose, links, link_mask, t) conditioned (the cond rows its last B).
                The first block's self-attention, the same for both halves, is then computed
                once for B rows (checked: the halves must be equal; the outputs are the same).

        Returns:
            (B, L, 6) predicted noise [ε̂^t (3), ε̂^r (3)]; zero at padded links.
        """
        cfg = self.cfg
        B, L = link_mask.shape
        latent_ok = links is not None or (link_latent is not None and
                                          link_latent.shape == (B, L, cfg.link_latent))
        if pose.shape != (B, L, cfg.pose_dim) or not latent_ok or t.shape != (B,):
            raise InputError(f"denoiser inputs disagree: pose {tuple(pose.shape)}, link_latent "
                             f"{None if link_latent is None else tuple(link_latent.shape)}, "
                             f"link_mask {tuple(link_mask.shape)}, "
                             f"t {tuple(t.shape)}",
                             fix=f"pass pose (B, L, {cfg.pose_dim}), link_latent "
                                 f"(B, L, {cfg.link_latent}), link_mask (B, L), t (B,)")
        if link_mask.dtype != torch.bool:
            raise InputError(f"link_mask must be bool, got {link_mask.dtype}",
                             fix="pass link_mask as a bool tensor (True = valid link)")
        if not bool(link_mask.any(dim=1).all()):
            raise InputError("an example of the batch has no valid link",
                             fix="give every example at least one link (link_mask True)")
        if context is None:
            if cond is None:
                cond = torch.full((B,), object_tokens is not None, dtype=torch.bool,
                                  device=link_mask.device)
            if cond.shape != (B,):
                raise InputError(f"cond must be a (B,) = ({B},) bool tensor, got "
                                 f"{tuple(cond.shape)}", fix="pass one flag per example")
            context = self.object_context(object_tokens, cond)

        valid = link_mask[..., None]
        if links is None:
            links = self.link_context(link_latent, link_mask)
        elif links.features.shape != (B, L, cfg.width) or (
                links.link_mask is not link_mask and not torch.equal(links.link_mask, link_mask)):
            raise InputError(f"link context {tuple(links.features.shape)} does not match the "
                             f"batch ({B}, {L})", fix="compute it from this batch's link_latent")
        pose = torch.where(valid, pose, 0.0)
        w = self.robot_in.weight
        one_step = bool((t == t[0]).all())      # one step for the whole batch: one embedding
        if one_step:
            t = t[:1]
        features = links.features
        if twin:
            if not self._is_twin_batch(pose, features, link_mask, t, context, one_step):
                raise InputError("twin = True but the batch is not B unconditional examples "
                                 "followed by the same B conditioned",
                                 fix="build it as guidance.guided_noise does, or pass "
                                     "twin=False")
            pose, features = pose[:B // 2], features[:B // 2]
        x = features + F.linear(pose, w[:, :cfg.pose_dim])                  # (B | B/2, L, d)
        c = self.time_mlp(timestep_embedding(t, cfg.time_embed).to(x.dtype))    # (B | 1, d)
        for i, block in enumerate(self.blocks):
            kv = (context.keys[i], context.values[i]) if context.rows.numel() else (None, None)
            x = block(x, c, link_mask, context.rows, *kv, context.tail, twin=twin and i == 0,
                      group=context.group)
        shift, scale = self.modulation_out(F.silu(c)).chunk(2, dim=-1)
        h = adaln(x, shift, scale)
        eps = torch.cat([self.head_translation(h), self.head_rotation(h)], dim=-1)
        return torch.where(valid, eps, 0.0)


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
