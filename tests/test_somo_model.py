"""The SOMO denoiser, DDPM/DDIM schedule and classifier-free guidance (``pipeline/somo``).

Known answers: AdaLN-Zero blocks are the identity at initialisation; padding, link permutation
and an unconditional example's object tokens change nothing they must not; DDIM with the true
noise recovers x0 — and so does DDIM fed the exact target of a v- or x0-predicting model, on the
linear and the cosine schedule; min-SNR-γ weights put min(SNR, γ) on the x0 error for every
target; the DDIM σ at η = 1 is the DDPM posterior variance; guidance at s = 0 / 1 is
the unconditional / conditional pass; the parameter count matches a formula written out here.
Models whose zero-initialised layers matter are randomised first so the checks are not vacuous.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shared_assets import REPO
from torch import nn

from pipeline.core.errors import InputError
from pipeline.somo.config import PRESETS, DenoiserConfig, DiffusionConfig, preset
from pipeline.somo.denoiser import SomoDenoiser, count_parameters
from pipeline.somo.guidance import draw_noise, guided_noise, sample_ddim
from pipeline.somo.schedule import DDPMSchedule

PAPER_PARAMETERS = 23.80e6          # SOMO Table 3 / §4.3


def randomised(cfg: DenoiserConfig, seed: int = 0) -> SomoDenoiser:
    """A denoiser whose zero-initialised layers (AdaLN modulations, head outputs) are drawn
    from N(0, 0.1²), so every branch and the condition contribute."""
    torch.manual_seed(seed)
    model = SomoDenoiser(cfg)
    for p in model.parameters():
        if not p.abs().sum():
            nn.init.normal_(p, std=0.1)
    return model.eval()


def inputs(lengths: list[int], P: int = 8, seed: int = 0, cfg: DenoiserConfig = PRESETS["cpu"]):
    """A padded batch of hands with the given link counts: pose (B, L, 6), link latent
    (B, L, C_l), mask (B, L), t (B,), object tokens (B, P, C_o). Padded entries hold junk."""
    g = torch.Generator().manual_seed(seed)
    B, L = len(lengths), max(lengths)
    mask = torch.arange(L)[None] < torch.tensor(lengths)[:, None]
    pose = torch.randn(B, L, 6, generator=g)
    latent = torch.randn(B, L, cfg.link_latent, generator=g)
    pose[~mask] = 1e3
    latent[~mask] = float("nan")
    t = torch.randint(0, 1000, (B,), generator=g)
    obj = torch.randn(B, P, cfg.object_latent, generator=g)
    return pose, latent, mask, t, obj


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """These small batches run fastest on one thread (more threads only add synchronisation;
    on a busy 2-core machine up to 100× slower)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def model() -> SomoDenoiser:
    return randomised(preset("cpu"))


# ---------------------------------------------------------------- configuration

def test_config_round_trip_presets_and_validation():
    for cfg in PRESETS.values():
        assert DenoiserConfig.from_dict(cfg.to_dict()) == cfg
    assert PRESETS["paper"].width == 384 and PRESETS["paper"].layers == 8
    assert PRESETS["paper"].link_latent == 64 and PRESETS["paper"].d_link == 128
    assert preset("cpu", layers=2).layers == 2
    # a checkpoint written before ffn_activation existed was made with DiT's tanh GELU
    old = {k: v for k, v in PRESETS["paper"].to_dict().items() if k != "ffn_activation"}
    assert DenoiserConfig.from_dict(old).ffn_activation == "gelu_tanh"
    gelus = [b.ffn[1].approximate for b in SomoDenoiser(preset("cpu", layers=1)).blocks] + [
        b.ffn[1].approximate for b in SomoDenoiser(preset("cpu", layers=1,
                                                          ffn_activation="gelu_tanh")).blocks]
    assert gelus == ["none", "tanh"]
    d = DiffusionConfig()
    assert DiffusionConfig.from_dict(d.to_dict()) == d
    assert (d.train_steps, d.beta_start, d.beta_end) == (1000, 1e-4, 0.02)
    for bad in (lambda: preset("huge"), lambda: DenoiserConfig(width=130, heads=4),
                lambda: DenoiserConfig(layers=0), lambda: DenoiserConfig(mlp_ratio=float("nan")),
                lambda: DenoiserConfig.from_dict({"depth": 3}),
                lambda: DenoiserConfig(ffn_activation="relu"),
                lambda: DiffusionConfig(beta_start=0.1, beta_end=0.01),
                lambda: DiffusionConfig(schedule="sigmoid")):
        with pytest.raises(InputError):
            bad()


def _expected_parameters(c: DenoiserConfig) -> int:
    """The architecture's trainable parameters, written out layer by layer."""
    d, h = c.width, c.ffn_hidden

    def lin(i: int, o: int) -> int:                                 # weight + bias
        return i * o + o

    block = (lin(d, 3 * d) + lin(d, d)                               # self-attention
             + lin(d, d) + lin(d, 2 * d) + lin(d, d)                 # cross-attention
             + lin(d, h) + lin(h, d)                                 # FFN
             + lin(d, 9 * d))                                        # AdaLN-Zero modulation
    return (lin(c.link_latent, c.d_link) + lin(c.d_link, c.d_link)   # φ_link
            + lin(c.pose_dim + c.d_link, d) + lin(c.object_latent, d)
            + lin(c.time_embed, d) + lin(d, d)                       # timestep MLP
            + c.layers * block
            + lin(d, 2 * d)                                          # final AdaLN
            + 2 * (lin(d, d) + lin(d, 3)))                           # two heads


def test_parameter_counts():
    counts = {}
    for name, cfg in PRESETS.items():
        with torch.device("meta"):
            counts[name] = count_parameters(SomoDenoiser(cfg))
        assert counts[name] == _expected_parameters(cfg)
    print(f"\nSOMO denoiser trainable parameters: paper preset {counts['paper']:,} "
          f"(paper: {PAPER_PARAMETERS / 1e6:.2f} M, {counts['paper'] / PAPER_PARAMETERS - 1:+.1%}),"
          f" cpu preset {counts['cpu']:,}")
    assert abs(counts["paper"] / PAPER_PARAMETERS - 1) < 0.15


# ---------------------------------------------------------------- the denoiser

def test_adaln_zero_blocks_are_identity_at_initialisation():
    torch.manual_seed(0)
    cfg = preset("cpu")
    model = SomoDenoiser(cfg)
    pose, latent, mask, t, obj = inputs([5, 3])
    B, L = mask.shape
    c = torch.randn(B, cfg.width)
    x = torch.randn(B, L, cfg.width)
    context = torch.randn(B, obj.shape[1], cfg.width)
    for block in model.blocks:
        assert not block.modulation.weight.any() and not block.modulation.bias.any()
        gates = block.modulation(c).chunk(9, dim=-1)[2::3]
        assert all(not g.any() for g in gates)
        rows = torch.tensor([0])                               # example 0 conditioned
        k, v = block.cross_attn.keys_values(context[rows])
        assert torch.equal(block(x, block.modulations(c), mask, rows, k, v), x)
    assert torch.equal(model(pose, latent, mask, t, obj), torch.zeros(B, L, 6))


def test_padding_with_a_longer_hand_changes_nothing(model):
    pose, latent, mask, t, obj = inputs([5, 11], seed=1)
    alone = model(pose[:1, :5], latent[:1, :5], mask[:1, :5], t[:1], obj[:1])
    padded = model(pose, latent, mask, t, obj)
    assert alone.abs().mean() > 0.05                     # the model is not trivial
    torch.testing.assert_close(padded[0, :5], alone[0], atol=1e-5, rtol=1e-5)
    assert torch.equal(padded[0, 5:], torch.zeros(6, 6))
    assert torch.isfinite(padded).all()


def test_permuting_links_permutes_outputs(model):
    pose, latent, mask, t, obj = inputs([9, 9], seed=2)
    perm = torch.randperm(9, generator=torch.Generator().manual_seed(3))
    out = model(pose, latent, mask, t, obj)
    out_perm = model(pose[:, perm], latent[:, perm], mask[:, perm], t, obj)
    torch.testing.assert_close(out_perm, out[:, perm], atol=1e-5, rtol=1e-5)
    assert (out[:, perm] - out).abs().max() > 0.01       # the links are distinguishable


def test_unconditional_output_ignores_object_tokens(model):
    pose, latent, mask, t, obj = inputs([6, 6], seed=4)
    cond = torch.tensor([False, True])
    out = model(pose, latent, mask, t, obj, cond)
    other = obj.clone()
    other[0] = torch.randn_like(other[0]) * 100
    other[0, 0, 0] = float("nan")
    other[1] = torch.randn_like(other[1])
    out_other = model(pose, latent, mask, t, other, cond)
    assert torch.equal(out_other[0], out[0])                      # exactly
    assert (out_other[1] - out[1]).abs().max() > 1e-3             # the condition does matter
    uncond = model(pose[:1], latent[:1], mask[:1], t[:1], obj[:1], torch.tensor([False]))
    assert torch.equal(uncond, model(pose[:1], latent[:1], mask[:1], t[:1], None))
    with pytest.raises(InputError):
        model(pose, latent, mask, t, None, cond)


def test_sampling_shortcuts_equal_the_general_path(model):
    """The batch-wide timestep modulation (every example at one step), the cross-attention on
    the batch's last rows (the guided 2B layout), a reused link context and the attention
    without autograd give the general path's prediction: a row's output does not depend on which of them its batch took."""
    pose, latent, mask, _, obj = inputs([7, 4, 7], seed=5)
    t = torch.full((3,), 417)
    cond = torch.tensor([False, True, True])                   # conditioned rows last
    fast = model(pose, latent, mask, t, obj, cond)
    assert model.object_context(obj, cond).tail == 1
    # the same rows in a batch whose steps differ (per-row modulation) and whose conditioned
    # rows are not last (gathered rows): row order [1, 0, 2] puts a conditioned row first
    order = torch.tensor([1, 0, 2])
    t_mixed = torch.tensor([417, 417, 417, 3])
    extra = inputs([7], seed=6)
    general = model(torch.cat([pose[order], extra[0]]), torch.cat([latent[order], extra[1]]),
                    torch.cat([mask[order], extra[2]]), t_mixed, torch.cat([obj[order], extra[4]]),
                    torch.cat([cond[order], torch.tensor([False])]))
    assert model.object_context(obj[order], cond[order]).tail is None
    torch.testing.assert_close(general[:3][torch.argsort(order)], fast, atol=1e-4, rtol=1e-4)
    assert fast.abs().mean() > 0.05
    links = model.link_context(latent, mask)
    torch.testing.assert_close(model(pose, None, mask, t, obj, cond, links=links), fast,
                               atol=1e-4, rtol=1e-4)
    with torch.no_grad():                   # per-head products on strided slices, −∞ bias
        torch.testing.assert_close(model(pose, latent, mask, t, obj, cond), fast,
                                   atol=1e-4, rtol=1e-4)
    with pytest.raises(InputError):
        model(pose, None, mask, t, obj, cond)                  # neither latent nor context
    with pytest.raises(InputError):
        model(pose[:2], None, mask[:2], t[:2], obj[:2], cond[:2], links=links)


def test_bad_denoiser_inputs_raise(model):
    pose, latent, mask, t, obj = inputs([4, 2])
    with pytest.raises(InputError):
        model(pose[:, :3], latent, mask, t, obj)
    with pytest.raises(InputError):
        model(pose, latent, torch.zeros_like(mask), t, obj)     # a hand without links
    with pytest.raises(InputError):
        model(pose, latent, mask, t, obj[..., :64])              # s_O missing


def test_cpu_preset_overfits_a_tiny_pose_set():
    torch.manual_seed(0)
    cfg = preset("cpu")
    model = SomoDenoiser(cfg)
    schedule = DDPMSchedule()
    g = torch.Generator().manual_seed(5)
    x0 = torch.randn(2, 5, 6, generator=g)
    latent = torch.randn(2, 5, cfg.link_latent, generator=g)
    obj = torch.randn(2, 8, cfg.object_latent, generator=g)
    mask = torch.ones(2, 5, dtype=torch.bool)
    t_fixed = torch.tensor([50, 200, 500, 800])

    def rows(x: torch.Tensor) -> torch.Tensor:                      # each example at each t
        return x.repeat_interleave(len(t_fixed), dim=0)

    t = t_fixed.repeat(2)
    eval_noise = torch.randn(8, 5, 6, generator=g)

    def loss(noise: torch.Tensor) -> torch.Tensor:
        x_t = schedule.q_sample(rows(x0), t, noise)
        return ((model(x_t, rows(latent), rows(mask), t, rows(obj)) - noise) ** 2).mean()

    with torch.no_grad():
        before = loss(eval_noise).item()
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    for _ in range(200):
        opt.zero_grad()
        loss(torch.randn(8, 5, 6, generator=g)).backward()
        opt.step()
    with torch.no_grad():
        after = loss(eval_noise).item()
    print(f"\noverfit: denoising loss {before:.3f} → {after:.3f}")
    assert after < before / 3


# ---------------------------------------------------------------- the schedule

def test_schedule_known_values():
    s = DDPMSchedule()
    assert s.alphas_cumprod.dtype == torch.float64
    assert s.alphas_cumprod[0].item() == pytest.approx(1 - 1e-4, abs=1e-15)
    assert s.alphas_cumprod[-1].item() == pytest.approx(4.0358e-5, rel=1e-4)   # DDPM linear
    ts = s.ddim_timesteps(100)
    assert ts.tolist()[:3] == [999, 989, 979] and ts.tolist()[-2:] == [10, 0]
    assert len(ts) == 100 and bool((ts[1:] < ts[:-1]).all())
    assert s.ddim_timesteps(1).tolist() == [999]
    assert s.ddim_timesteps(1000).tolist() == list(range(999, -1, -1))


def test_q_sample_is_equation_5():
    s = DDPMSchedule()
    x0 = torch.randn(3, 4, 6, dtype=torch.float64)
    eps = torch.randn_like(x0)
    t = torch.tensor([0, 400, 999])
    ab = np.cumprod(1 - np.linspace(1e-4, 0.02, 1000))[t.numpy()]
    expected = np.sqrt(ab)[:, None, None] * x0.numpy() + np.sqrt(1 - ab)[:, None, None] * eps.numpy()
    np.testing.assert_allclose(s.q_sample(x0, t, eps).numpy(), expected, rtol=1e-12, atol=1e-12)


def test_ddim_with_the_true_noise_recovers_x0():
    s = DDPMSchedule()
    g = torch.Generator().manual_seed(6)
    x0 = torch.randn(4, 7, 6, generator=g, dtype=torch.float64)
    eps = torch.randn(4, 7, 6, generator=g, dtype=torch.float64)
    for t in (0, 10, 500, 999):
        tt = torch.full((4,), t)
        x_t = s.q_sample(x0, tt, eps)
        torch.testing.assert_close(s.predict_x0(x_t, eps, tt), x0, atol=1e-10, rtol=0)
        torch.testing.assert_close(s.ddim_step(x_t, eps, t, -1, eta=0.0), x0, atol=1e-10, rtol=0)
    for steps, eta in ((1, 0.0), (10, 0.0), (100, 0.0), (10, 1.0)):
        ts = s.ddim_timesteps(steps).tolist()
        x = s.q_sample(x0, torch.full((4,), ts[0]), eps)
        for i, t in enumerate(ts):
            ab = s.alphas_cumprod[t].item()
            oracle = (x - math.sqrt(ab) * x0) / math.sqrt(1 - ab)
            x = s.ddim_step(x, oracle, t, ts[i + 1] if i + 1 < len(ts) else -1, eta, g)
        torch.testing.assert_close(x, x0, atol=1e-8, rtol=0)


def test_ddim_sigma_at_eta_1_is_the_ddpm_posterior_variance():
    s = DDPMSchedule()
    zero = torch.zeros(2, 3, 6, dtype=torch.float64)
    for t in (1, 300, 999):
        got = s.ddim_step(zero, zero, t, t - 1, 1.0, torch.Generator().manual_seed(7))
        z = torch.randn(zero.shape, generator=torch.Generator().manual_seed(7),
                        dtype=torch.float64)
        ab, ab_prev, beta = (s.alphas_cumprod[t].item(), s.alphas_cumprod[t - 1].item(),
                             s.betas[t].item())
        torch.testing.assert_close(got, math.sqrt((1 - ab_prev) / (1 - ab) * beta) * z,
                                   atol=1e-12, rtol=1e-10)


def test_bad_schedule_arguments_raise():
    s = DDPMSchedule()
    x = torch.zeros(2, 3, 6)
    for bad in (lambda: s.ddim_timesteps(0), lambda: s.ddim_timesteps(1001),
                lambda: s.ddim_step(x, x, 10, 10, 0.0), lambda: s.ddim_step(x, x, 1000, 5, 0.0),
                lambda: s.ddim_step(x, x, 10, 5, -0.5), lambda: s.ddim_step(x, x, 10, 5, math.nan),
                lambda: s.q_sample(x, torch.tensor([0, 1000]), x),
                lambda: s.q_sample(x, torch.tensor([0.0, 1.0]), x)):
        with pytest.raises(InputError):
            bad()


PREDICTION_CASES = [DiffusionConfig(prediction=p, schedule=k) for p in ("epsilon", "v", "sample")
                    for k in ("linear", "cosine")]


def test_cosine_schedule_is_nichol_dhariwal_eq_17():
    s = DDPMSchedule(DiffusionConfig(schedule="cosine"))

    def f(u: float) -> float:
        return math.cos((u / 1000 + 0.008) / 1.008 * math.pi / 2) ** 2

    ab = s.alphas_cumprod.numpy()
    assert s.betas.dtype == torch.float64 and s.betas.max().item() == pytest.approx(0.999)
    for t in (0, 1, 250, 500, 900, 990):           # no β capped before the last steps
        assert ab[t] == pytest.approx(f(t + 1) / f(0), rel=1e-12)
    assert ab[0] == pytest.approx(0.99996, abs=1e-5) and bool(np.all(np.diff(ab) < 0))
    assert s.betas[-1].item() == pytest.approx(0.999)                # f(T) = 0: capped


@pytest.mark.parametrize("cfg", PREDICTION_CASES, ids=lambda c: f"{c.prediction}-{c.schedule}")
def test_each_prediction_target_gives_back_the_noise_and_the_oracle_recovers_x0(cfg):
    """ε̂ of the exact target is ε; DDIM (η = 0) fed the exact target of each step ends at x0."""
    s = DDPMSchedule(cfg)
    g = torch.Generator().manual_seed(21)
    x0 = torch.randn(3, 5, 6, generator=g, dtype=torch.float64)
    eps = torch.randn(3, 5, 6, generator=g, dtype=torch.float64)
    for t in (0, 10, 500, 999):
        tt = torch.full((3,), t)
        x_t = s.q_sample(x0, tt, eps)
        out = s.training_target(x0, eps, tt)
        torch.testing.assert_close(s.epsilon(out, x_t, t), eps, atol=1e-8, rtol=0)
    ts = s.ddim_timesteps(10).tolist()
    x = s.q_sample(x0, torch.full((3,), ts[0]), eps)
    for i, t in enumerate(ts):
        ab = s.alphas_cumprod[t].item()
        eps_t = (x - math.sqrt(ab) * x0) / math.sqrt(1 - ab)       # the noise x holds now
        out = s.training_target(x0, eps_t, torch.full((3,), t))
        x = s.ddim_step(x, s.epsilon(out, x, t), t, ts[i + 1] if i + 1 < len(ts) else -1, 0.0)
    torch.testing.assert_close(x, x0, atol=1e-8, rtol=0)


@pytest.mark.parametrize("prediction", ["epsilon", "v", "sample"])
def test_min_snr_weights_put_min_snr_gamma_on_the_x0_error(prediction):
    """w(t) · ‖out − target‖² = min(SNR_t, γ) · ‖x̂0 − x0‖² whatever the denoiser predicts, and
    guidance mixing outputs before the conversion equals mixing the ε̂ (Eq. 8)."""
    s = DDPMSchedule(DiffusionConfig(prediction=prediction))
    g = torch.Generator().manual_seed(22)
    t = torch.tensor([0, 30, 300, 999])
    x0, eps, out, out2 = (torch.randn(4, 5, 6, generator=g, dtype=torch.float64)
                          for _ in range(4))
    x_t = s.q_sample(x0, t, eps)
    err = ((out - s.training_target(x0, eps, t)) ** 2).sum((1, 2))
    x0_hat = torch.stack([s.predict_x0(x_t[i:i + 1], s.epsilon(out[i:i + 1], x_t[i:i + 1],
                                                               int(t[i])), t[i:i + 1])[0]
                          for i in range(4)])
    snr = s.snr(t)
    for gamma in (1.0, 5.0):
        torch.testing.assert_close(s.loss_weight(t, gamma) * err,
                                   torch.clamp(snr, max=gamma) * ((x0_hat - x0) ** 2).sum((1, 2)),
                                   rtol=1e-9, atol=1e-12)
    for i in range(4):
        k, sc = int(t[i]), 1.25
        mixed = s.epsilon((1 - sc) * out[i] + sc * out2[i], x_t[i], k)
        torch.testing.assert_close(mixed, (1 - sc) * s.epsilon(out[i], x_t[i], k)
                                   + sc * s.epsilon(out2[i], x_t[i], k), rtol=1e-9, atol=1e-9)
    if prediction == "epsilon":                     # γ above every SNR: the paper's Eq. 6
        assert torch.equal(s.loss_weight(t, math.inf), torch.ones(4, dtype=torch.float64))


def test_bad_diffusion_configs_raise():
    for kw in ({"schedule": "sigmoid"}, {"prediction": "score"}, {"cosine_s": -0.1},
               {"cosine_s": 1.0}):
        with pytest.raises(InputError):
            DiffusionConfig(**kw)
    assert DiffusionConfig.from_dict({"schedule": "linear"}) == DiffusionConfig()   # old files


# ---------------------------------------------------------------- guidance and sampling

def test_guidance_is_equation_8_in_one_batched_forward(model):
    pose, latent, mask, t, obj = inputs([5, 8, 3], seed=8)
    B = mask.shape[0]
    eps_u = model(pose, latent, mask, t, obj, torch.zeros(B, dtype=torch.bool))
    eps_c = model(pose, latent, mask, t, obj, torch.ones(B, dtype=torch.bool))
    assert (eps_c - eps_u).abs().max() > 1e-3
    calls = []
    hook = model.register_forward_hook(lambda m, a, o: calls.append(a[0].shape[0]))
    try:
        for s in (0.0, 1.0, 1.25, -0.5):
            torch.testing.assert_close(guided_noise(model, pose, latent, mask, t, obj, s),
                                       (1 - s) * eps_u + s * eps_c, atol=1e-4, rtol=1e-4)
    finally:
        hook.remove()
    assert calls == [2 * B] * 4
    with pytest.raises(InputError):
        guided_noise(model, pose, latent, mask, t, obj, float("nan"))


def test_sample_ddim_shapes_padding_and_determinism(model):
    _, latent, mask, _, obj = inputs([4, 7], seed=9)

    def run(o: torch.Tensor | None, **kw) -> torch.Tensor:
        return sample_ddim(model, DDPMSchedule(), latent, mask, o, steps=4,
                           generator=torch.Generator().manual_seed(10), **kw)

    x = run(obj)
    assert x.shape == (2, 7, 6) and torch.isfinite(x).all()
    assert torch.equal(x[0, 4:], torch.zeros(3, 6)) and x[0, :4].abs().min() > 0
    assert torch.equal(run(obj), x)
    assert not torch.equal(run(obj, scale=0.0), x)
    prior = run(None, eta=0.0)
    assert prior.shape == (2, 7, 6) and torch.equal(prior[0, 4:], torch.zeros(3, 6))
    for kw in ({"steps": 0}, {"scale": math.nan}, {"eta": 2.0}):
        with pytest.raises(InputError):
            sample_ddim(model, DDPMSchedule(), latent, mask, obj, **kw)


@pytest.mark.parametrize("prediction", ["v", "sample"])
def test_sample_ddim_turns_each_guided_output_into_noise(model, prediction):
    """The sampler of a v- or x0-model is the DDIM loop on ε̂ = schedule.epsilon(guided output)."""
    _, latent, mask, _, obj = inputs([4, 6], seed=12)
    s = DDPMSchedule(DiffusionConfig(prediction=prediction, schedule="cosine"))
    noise = draw_noise(s, (2, 6, 6), 4, 0.0, torch.Generator().manual_seed(13))
    got = sample_ddim(model, s, latent, mask, obj, steps=4, eta=0.0, noise=noise)
    valid = mask[..., None].float()
    x = noise.x_T * valid
    ts = s.ddim_timesteps(4).tolist()
    with torch.no_grad():
        for i, t in enumerate(ts):
            out = guided_noise(model, x, latent, mask, torch.full((2,), t), obj, 1.25)
            x = s.ddim_step(x, s.epsilon(out, x, t), t, ts[i + 1] if i + 1 < len(ts) else -1,
                            0.0) * valid
    torch.testing.assert_close(got, x, atol=1e-4, rtol=1e-4)
    eps_model = sample_ddim(model, DDPMSchedule(DiffusionConfig(schedule="cosine")), latent,
                            mask, obj, steps=4, eta=0.0, noise=noise)
    assert (eps_model - got).abs().max() > 1e-3          # the conversion is not a no-op


def test_sampler_forward_is_the_general_forward(model):
    """predict — the sampler's forward: one step for the batch, its modulations computed for
    the whole run, the guided 2B batch as twins (the first block's self-attention once for
    both copies) — gives what forward gives for the 2B rows, padded or not; its inputs must
    match."""
    from pipeline.somo.guidance import guidance_context
    for lengths in ([5, 8, 3], [6, 6]):                     # padded, then no padding
        pose, latent, mask, _, obj = inputs(lengths, seed=12)
        B = mask.shape[0]
        t = torch.full((B,), 417)
        context = guidance_context(model, obj)
        links = model.link_context(latent, mask)
        assert links.padded == (len(set(lengths)) > 1)
        steps = model.step_conditioning([999, 417, 0])
        twice = model.link_context(latent.repeat(2, 1, 1), mask.repeat(2, 1))
        general = model(pose.repeat(2, 1, 1), None, twice.link_mask, t.repeat(2),
                        context=context, links=twice)
        assert general[:B].abs().max() > 1e-3 and (general[:B] - general[B:]).abs().max() > 1e-3
        fast = model.predict(pose, links, steps[1], context)
        torch.testing.assert_close(fast, general, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(model.predict(pose, links, steps[1]),
                                   model(pose, latent, mask, t), atol=1e-5, rtol=1e-5)
        assert not fast[0, lengths[0]:].any()                 # padded links (if any)
    with pytest.raises(InputError):                          # pose of another batch
        model.predict(pose[:1], links, steps[0], context)
    with pytest.raises(InputError):                          # not the guided 2B context
        model.predict(pose, links, steps[0], model.object_context(obj, torch.ones(B).bool()))


def test_grasps_of_one_object_share_one_cross_attention_product(model):
    """A guided batch whose conditioned rows come in runs of one object (a sampler's n grasps
    per object) keeps keys / values once per object and gives what per-example keys give."""
    from pipeline.somo.denoiser import ObjectContext
    from pipeline.somo.guidance import guidance_context
    pose, latent, mask, t, obj = inputs([5, 8, 3, 8, 2, 6], seed=17)
    runs = obj[::2].repeat_interleave(2, 0)              # 3 objects × 2 grasps each
    t = torch.full((6,), 333)
    context = guidance_context(model, runs)
    assert context.group == 2 and context.keys[0].shape[0] == 3
    per_example = ObjectContext(context.rows, [k.repeat_interleave(2, 0) for k in context.keys],
                                [v.repeat_interleave(2, 0) for v in context.values],
                                context.tail, 1)
    grouped = guided_noise(model, pose, latent, mask, t, None, 1.25, context=context)
    single = guided_noise(model, pose, latent, mask, t, None, 1.25, context=per_example)
    assert single.abs().max() > 1e-3
    torch.testing.assert_close(grouped, single, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grouped, guided_noise(model, pose, latent, mask, t, runs, 1.25),
                               atol=0, rtol=0)
    assert guidance_context(model, obj).group == 1              # every row its own object
    assert guidance_context(model, torch.cat([runs[:4], obj[4:]])).group == 1   # uneven runs


def test_sample_ddim_threads_cut_the_batch_without_changing_the_samples(model):
    """Every random number is drawn before the batch is cut: 1, 2 or 3 threads (one torch
    thread each, as the test module runs) give the same samples, conditioned or not — to the
    float rounding of matrix products with fewer rows (a part of one example)."""
    _, latent, mask, _, obj = inputs([4, 7, 7, 2, 5], seed=13)
    for o, eta in ((obj, 1.0), (None, 1.0), (obj, 0.0)):
        runs = [sample_ddim(model, DDPMSchedule(), latent, mask, o, steps=5, eta=eta,
                            generator=torch.Generator().manual_seed(14), threads=k)
                for k in (1, 2, 3)]
        scale = runs[0].abs().max()
        for other in runs[1:]:
            torch.testing.assert_close(other / scale, runs[0] / scale, atol=1e-5, rtol=0)
        assert torch.equal(runs[0][3, 2:], torch.zeros(5, 6))
    assert torch.get_num_threads() == 1          # the caller's count is restored
    with pytest.raises(InputError):
        sample_ddim(model, DDPMSchedule(), latent, mask, obj, steps=2, threads=0)


def test_sampler_runs_batches_side_by_side_with_the_samples_of_one_after_another(model):
    """cfg.threads = 2: the batches (one per link count) run in two threads; every batch's noise
    is drawn first in batch order, so the poses equal those of a one-thread run, and the
    sampling wall time is shared by every example."""
    from pipeline.somo.config import SampleConfig
    from pipeline.somo.dataset import HandTokens
    from pipeline.somo.sampler import ObjectCondition, sample_link_poses
    g = np.random.default_rng(15)
    hands = [HandTokens(f"h{L}", tuple(f"l{i}" for i in range(L)),
                        g.standard_normal((L, 64)).astype(np.float32)) for L in (6, 3, 6, 2)]
    conds = [ObjectCondition(f"o{i}", g.standard_normal((8, 65)).astype(np.float32),
                             g.standard_normal(3), 0.05 + 0.01 * i) for i in range(2)]
    pairs = [(h, o) for h in range(4) for o in range(2)]
    runs = []
    for threads in (1, 2, 3):
        cfg = SampleConfig(steps=3, batch_size=5, threads=threads)
        runs.append(sample_link_poses(model, DDPMSchedule(), hands, conds, pairs, 3, cfg,
                                      torch.Generator().manual_seed(16)))
    for poses, secs in runs[1:]:
        assert all(np.array_equal(a, b) for a, b in zip(poses, runs[0][0]))
        assert secs.shape == (24,) and np.all(secs == secs[0]) and secs[0] > 0
    assert [p.shape for p in runs[0][0]] == [(3, L, 6) for L in (6, 6, 3, 3, 6, 6, 2, 2)]
    assert torch.get_num_threads() == 1
    with pytest.raises(InputError):
        SampleConfig(threads=-1)


def test_sampled_grasps_do_not_depend_on_the_threads_their_ik_overlaps(model):
    """sample_grasps on two real hands: with two threads a hand's IK runs as soon as its batch
    is denoised, beside the other batch — the same poses, joints and iterations as one thread;
    the run's wall time is split between sampling and IK, both shares positive."""
    from pipeline.hands.ik import IKConfig
    from pipeline.hands.kinematics import HandKinematics
    from pipeline.hands.model import load_hand
    from pipeline.somo.config import SampleConfig
    from pipeline.somo.dataset import HandTokens
    from pipeline.somo.sampler import ObjectCondition, sample_grasps
    g = np.random.default_rng(18)
    kins = [HandKinematics(load_hand(REPO / "data" / "hands" / name).kinematic_spec(),
                           dtype=torch.float64) for name in ("gen_parallel_jaw", "gen_three_finger")]
    hands = [HandTokens(f"h{i}", tuple(k.spec.token_links),
                        g.standard_normal((len(k.spec.token_links), 64)).astype(np.float32))
             for i, k in enumerate(kins)]
    conds = [ObjectCondition("o", g.standard_normal((8, 65)).astype(np.float32),
                             np.zeros(3), 0.05)]
    pairs = [(0, 0), (1, 0)]
    runs = [sample_grasps(model, DDPMSchedule(), hands, kins, conds, pairs, 3,
                          SampleConfig(steps=3, threads=t), IKConfig(max_iterations=8),
                          torch.Generator().manual_seed(19)) for t in (1, 2)]
    for a, b in zip(*runs):
        assert (a.hand, a.object_id) == (b.hand, b.object_id)
        for f in ("link_pose", "q", "root_pose", "iterations", "converged", "position_error"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), f
        assert b.sample_seconds[0] > 0 and b.ik_seconds[0] > 0
    assert [r.q.shape for r in runs[0]] == [(3, k.spec.n_joints) for k in kins]
    assert torch.get_num_threads() == 1


def test_sampler_batches_never_mix_link_counts():
    from pipeline.somo.sampler import batches
    lengths = [21, 21, 5, 17, 21, 5, 13]
    assert batches(lengths, 2) == [[0, 1], [4], [3], [6], [2, 5]]
    assert batches(lengths, 256) == [[0, 1, 4], [3], [6], [2, 5]]
    assert sorted(i for b in batches(lengths, 3) for i in b) == list(range(len(lengths)))
    assert batches([], 4) == []
