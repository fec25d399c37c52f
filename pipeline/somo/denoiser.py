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
tokens are replaced by zeros (V_O ← 0) and its cross-attention branch is multiplied by 0 (the
sub-block is skipped), so its output does not depend on its object tokens at all.

Initialisation (DiT): linear layers Xavier-uniform with zero bias, timestep MLP N(0, 0.02²); every
AdaLN modulation layer and the last layer of both heads are zero, so at initialisation every gate
is 0 (each block is the identity) and the predicted noise is 0.
"""

from __future__ import annotations

import math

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
    """AdaLN: x (B, N, d) normalised features, shift / scale (B, d) → x·(1 + scale) + shift."""
    return x * (1 + scale[:, None]) + shift[:, None]


class Mlp(nn.Module):
    """Two linear layers with SiLU between: (..., d_in) → (..., d_hidden) → (..., d_out)."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.fc2 = nn.Linear(d_hidden, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., d_in) → (..., d_out)."""
        return self.fc2(F.silu(self.fc1(x)))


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
        B, L, d = x.shape
        q, k, v = self.qkv(x).view(B, L, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask[:, None, None, :])
        return self.out(out.transpose(1, 2).reshape(B, L, d))


class CrossAttention(nn.Module):
    """Multi-head cross-attention from link features to object features (Eq. 3)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """x: (B, L, d) queries; context: (B, P, d) object features → (B, L, d)."""
        B, L, d = x.shape
        H, hd = self.heads, d // self.heads
        q = self.q(x).view(B, L, H, hd).transpose(1, 2)
        k, v = self.kv(context).view(B, context.shape[1], 2, H, hd).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.out(out.transpose(1, 2).reshape(B, L, d))


class SomoBlock(nn.Module):
    """One AdaLN-Zero transformer layer: Eq. 2 (self-attention), Eq. 3 (cross-attention),
    Eq. 4 (FFN), each ``x + g ⊙ branch(AdaLN(x, c_m))``."""

    def __init__(self, cfg: DenoiserConfig) -> None:
        super().__init__()
        d = cfg.width
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.self_attn = SelfAttention(d, cfg.heads)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.cross_attn = CrossAttention(d, cfg.heads)
        self.norm3 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.ffn = nn.Sequential(nn.Linear(d, cfg.ffn_hidden), nn.GELU(approximate="tanh"),
                                 nn.Linear(cfg.ffn_hidden, d))
        # SiLU(c_m) → shift, scale, gate for each of the three sub-blocks (zero-initialised)
        self.modulation = nn.Linear(d, 9 * d)

    def forward(self, x: torch.Tensor, c: torch.Tensor, link_mask: torch.Tensor,
                context: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x: (B, L, d) link features; c: (B, d) timestep embedding c_m; link_mask: (B, L) bool
        True = valid link; context: (B, P, d) projected object tokens (of zeros for
        unconditional examples); cond: (B,) bool, False = the cross-attention branch of that
        example is multiplied by 0 (skipped) → (B, L, d)."""
        (shift1, scale1, gate1, shift2, scale2, gate2,
         shift3, scale3, gate3) = self.modulation(F.silu(c)).chunk(9, dim=-1)
        x = x + gate1[:, None] * self.self_attn(modulate(self.norm1(x), shift1, scale1),
                                                link_mask)
        cross = self.cross_attn(modulate(self.norm2(x), shift2, scale2), context)
        x = x + cond.to(x.dtype)[:, None, None] * gate2[:, None] * cross
        return x + gate3[:, None] * self.ffn(modulate(self.norm3(x), shift3, scale3))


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
        self.norm_out = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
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

    def forward(self, pose: torch.Tensor, link_latent: torch.Tensor, link_mask: torch.Tensor,
                t: torch.Tensor, object_tokens: torch.Tensor | None = None,
                cond: torch.Tensor | None = None) -> torch.Tensor:
        """Predict the noise added to every valid link's pose.

        Args:
            pose: (B, L, 6) noisy poses p^(m) = [t̃ (3), r̃ (3)] (object-centric frame).
            link_latent: (B, L, link_latent) frozen encoder token of each link.
            link_mask: (B, L) bool, True = valid link, False = padding; every example needs at
                least one valid link. Values at padded positions are ignored.
            t: (B,) long diffusion step index in [0, T).
            object_tokens: (B, P, object_latent) object patch tokens with s_O appended, or None
                when the whole batch is unconditional.
            cond: (B,) bool, True = conditioned on the object, False = unconditional (object
                tokens zeroed, cross-attention skipped). Default: all True when
                ``object_tokens`` is given, else all False.

        Returns:
            (B, L, 6) predicted noise [ε̂^t (3), ε̂^r (3)]; zero at padded links.
        """
        cfg = self.cfg
        B, L = link_mask.shape
        if pose.shape != (B, L, cfg.pose_dim) or link_latent.shape != (B, L, cfg.link_latent) \
                or t.shape != (B,):
            raise InputError(f"denoiser inputs disagree: pose {tuple(pose.shape)}, link_latent "
                             f"{tuple(link_latent.shape)}, link_mask {tuple(link_mask.shape)}, "
                             f"t {tuple(t.shape)}",
                             fix=f"pass pose (B, L, {cfg.pose_dim}), link_latent "
                                 f"(B, L, {cfg.link_latent}), link_mask (B, L), t (B,)")
        if link_mask.dtype != torch.bool:
            raise InputError(f"link_mask must be bool, got {link_mask.dtype}",
                             fix="pass link_mask as a bool tensor (True = valid link)")
        if not bool(link_mask.any(dim=1).all()):
            raise InputError("an example of the batch has no valid link",
                             fix="give every example at least one link (link_mask True)")
        if cond is None:
            cond = torch.full((B,), object_tokens is not None, dtype=torch.bool,
                              device=link_mask.device)
        if cond.shape != (B,) or cond.dtype != torch.bool:
            raise InputError(f"cond must be a (B,) = ({B},) bool tensor, got "
                             f"{tuple(cond.shape)} {cond.dtype}", fix="pass one flag per example")
        if object_tokens is None:
            if bool(cond.any()):
                raise InputError("cond asks for object conditioning but object_tokens is None",
                                 fix="pass object_tokens, or cond all False")
            object_tokens = link_latent.new_zeros(B, 1, cfg.object_latent)
        elif object_tokens.ndim != 3 or object_tokens.shape[0] != B \
                or object_tokens.shape[2] != cfg.object_latent:
            raise InputError(f"object_tokens must be (B, P, {cfg.object_latent}) with B = {B}, "
                             f"got {tuple(object_tokens.shape)}",
                             fix=f"append s_O to the {cfg.object_latent - 1} encoder channels")

        valid = link_mask[..., None]
        pose = torch.where(valid, pose, 0.0)
        link_latent = torch.where(valid, link_latent, 0.0)
        object_tokens = torch.where(cond[:, None, None], object_tokens, 0.0)      # V_O ← 0

        x = self.robot_in(torch.cat([pose, self.link_mlp(link_latent)], dim=-1))  # (B, L, d)
        context = self.object_in(object_tokens)                                  # (B, P, d)
        c = self.time_mlp(timestep_embedding(t, cfg.time_embed).to(x.dtype))    # (B, d)
        for block in self.blocks:
            x = block(x, c, link_mask, context, cond)
        shift, scale = self.modulation_out(F.silu(c)).chunk(2, dim=-1)
        h = modulate(self.norm_out(x), shift, scale)
        eps = torch.cat([self.head_translation(h), self.head_rotation(h)], dim=-1)
        return torch.where(valid, eps, 0.0)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters (``requires_grad``) of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
