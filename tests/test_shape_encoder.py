"""The TripoSG-architecture shape encoder: checkpoint layout, head regrouping, loading.

The released checkpoint cannot be downloaded here: its encoder key table (from
../shared/reference/shape_encoder.md, written out below independently of the module) is checked
on the meta device, and every numerical check uses a naive re-implementation written from the
reference's description, with explicit per-head loops.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from cli import run
from safetensors.torch import save_file

from pipeline.core.errors import InputError
from pipeline.shape.checkpoint import (
    config_to_triposg,
    load_encoder,
    load_vae,
    read_encoder_tensors,
    save_checkpoint,
)
from pipeline.shape.encoder import (
    PRESETS,
    Attention,
    FrequencyEmbedding,
    ShapeVAE,
    count_parameters,
    farthest_point_sample,
    preset,
    select_queries,
)


def released_encoder_table() -> dict[str, tuple[int, ...]]:
    """The 125 encoder tensors of TripoSG's vae/ (reference §2), written out by hand."""
    t: dict[str, tuple[int, ...]] = {"encoder.proj_in.weight": (512, 54),
                                     "encoder.proj_in.bias": (512,)}
    b0 = "encoder.blocks.0."
    for n in ("norm2", "attn2.norm_cross"):
        t[b0 + n + ".weight"] = (512,)
        t[b0 + n + ".bias"] = (512,)
    for n in ("to_q", "to_k", "to_v"):
        t[b0 + f"attn2.{n}.weight"] = (512, 512)
    t[b0 + "attn2.to_out.0.weight"] = (512, 512)
    t[b0 + "attn2.to_out.0.bias"] = (512,)
    for i in range(9):
        b = f"encoder.blocks.{i}."
        t[b + "norm3.weight"] = (512,)
        t[b + "norm3.bias"] = (512,)
        t[b + "ff.net.0.proj.weight"] = (2048, 512)
        t[b + "ff.net.0.proj.bias"] = (2048,)
        t[b + "ff.net.2.weight"] = (512, 2048)
        t[b + "ff.net.2.bias"] = (512,)
        if i:
            t[b + "norm1.weight"] = (512,)
            t[b + "norm1.bias"] = (512,)
            for n in ("to_q", "to_k", "to_v"):
                t[b + f"attn1.{n}.weight"] = (512, 512)
            t[b + "attn1.to_out.0.weight"] = (512, 512)
            t[b + "attn1.to_out.0.bias"] = (512,)
    t["encoder.norm_out.weight"] = (512,)
    t["encoder.norm_out.bias"] = (512,)
    t["quant.weight"] = (128, 512)
    t["quant.bias"] = (128,)
    return t


def test_released_configuration_matches_the_checkpoint_key_table():
    table = released_encoder_table()
    assert len(table) == 125
    with torch.device("meta"):
        full = ShapeVAE(PRESETS["triposg"])
    sd = full.state_dict()
    enc = {k: tuple(v.shape) for k, v in sd.items() if k.startswith(("encoder.", "quant."))}
    assert enc == table
    assert count_parameters(full) == 28_453_504
    assert sum(p.numel() for p in full.parameters()) == 242_662_017   # both halves of the file
    # decoder side as listed in the reference
    assert tuple(sd["post_quant.weight"].shape) == (1024, 64)
    assert tuple(sd["decoder.proj_query.weight"].shape) == (1024, 51)
    assert tuple(sd["decoder.proj_out.weight"].shape) == (1, 1024)
    assert tuple(sd["decoder.blocks.16.attn2.norm_cross.weight"].shape) == (1024,)
    assert "decoder.blocks.15.attn1.to_q.weight" in sd and "decoder.blocks.16.attn1.to_q.weight" not in sd
    # the Fourier frequencies are not persisted
    assert not any("frequencies" in k for k in sd)
    # the reduced presets keep the latent width and the 51-channel embedding
    for name, n in (("tiny", 617_728), ("small", 2_257_472)):
        with torch.device("meta"):
            m = ShapeVAE(PRESETS[name], decoder=False)
        assert count_parameters(m) == n
        assert m.quant.out_features == 128 and m.encoder.proj_in.in_features == 54


def test_fourier_embedding_is_coordinate_major_without_pi():
    x = torch.tensor([[0.1, -0.2, 0.3]])
    e = FrequencyEmbedding(8)(x)
    assert e.shape == (1, 51)
    f = [2.0 ** k for k in range(8)]
    want = [0.1, -0.2, 0.3]
    want += [math.sin(c * fk) for c in (0.1, -0.2, 0.3) for fk in f]
    want += [math.cos(c * fk) for c in (0.1, -0.2, 0.3) for fk in f]
    assert torch.allclose(e[0], torch.tensor(want), atol=1e-6)


def _naive_attention(x, y, W, heads, cross):
    """Per-head loops from the reference's description (W: the module's weights)."""
    d = x.shape[-1]
    hd = d // heads
    outs = []
    for h in range(heads):
        if cross:
            Wq = W["to_q"].view(heads, hd, d)[h]
            Wkv = torch.cat([W["to_k"], W["to_v"]]).view(heads, 2, hd, d)[h]
            Wk, Wv = Wkv[0], Wkv[1]
            ctx = torch.nn.functional.layer_norm(y, (d,), W["nc_w"], W["nc_b"])
        else:
            Wqkv = torch.cat([W["to_q"], W["to_k"], W["to_v"]]).view(heads, 3, hd, d)[h]
            Wq, Wk, Wv = Wqkv[0], Wqkv[1], Wqkv[2]
            ctx = x
        Q, K, V = x @ Wq.T, ctx @ Wk.T, ctx @ Wv.T
        A = torch.softmax(Q @ K.transpose(-1, -2) / math.sqrt(hd), dim=-1)
        outs.append(A @ V)
    return torch.cat(outs, dim=-1) @ W["out_w"].T + W["out_b"]


@pytest.mark.parametrize("cross", [False, True])
def test_head_regrouping_matches_a_naive_reference(cross):
    torch.manual_seed(0)
    d, H = 64, 4
    att = Attention(d, H, cross=cross)
    with torch.no_grad():
        for p in att.parameters():
            p.normal_(0, 0.3)
    x, y = torch.randn(2, 7, d), torch.randn(2, 11, d)
    W = {"to_q": att.to_q.weight, "to_k": att.to_k.weight, "to_v": att.to_v.weight,
         "out_w": att.to_out[0].weight, "out_b": att.to_out[0].bias}
    if cross:
        W.update(nc_w=att.norm_cross.weight, nc_b=att.norm_cross.bias)
    with torch.no_grad():
        got = att(x, y if cross else None)
        want = _naive_attention(x, y, W, H, cross)
        # the plain split (what a standard implementation does) differs: regrouping matters
        ctx = att.norm_cross(y) if cross else x
        q = att.to_q(x).view(2, 7, H, 16).transpose(1, 2)
        k = att.to_k(ctx).view(2, -1, H, 16).transpose(1, 2)
        v = att.to_v(ctx).view(2, -1, H, 16).transpose(1, 2)
        plain = torch.nn.functional.scaled_dot_product_attention(q, k, v)
        plain = att.to_out[0](plain.transpose(1, 2).reshape(2, 7, d))
    assert torch.allclose(got, want, atol=1e-5)
    assert (plain - want).abs().max() > 1e-2


def _naive_encoder(sd, x, queries, heads, layers):
    """Whole encoder forward from the state dict alone (reference §1)."""
    def lin(t, n, bias=True):
        return t @ sd[n + ".weight"].T + (sd[n + ".bias"] if bias else 0)

    def ln(t, n):
        return torch.nn.functional.layer_norm(t, (t.shape[-1],), sd[n + ".weight"], sd[n + ".bias"])

    def embed(p):
        f = 2.0 ** torch.arange(8.0)
        e = (p[..., :3, None] * f).flatten(-2)
        return torch.cat([p[..., :3], e.sin(), e.cos(), p[..., 3:]], dim=-1)

    def attn(t, ctx, pre, cross):
        W = {"to_q": sd[pre + ".to_q.weight"], "to_k": sd[pre + ".to_k.weight"],
             "to_v": sd[pre + ".to_v.weight"], "out_w": sd[pre + ".to_out.0.weight"],
             "out_b": sd[pre + ".to_out.0.bias"]}
        if cross:
            W.update(nc_w=sd[pre + ".norm_cross.weight"], nc_b=sd[pre + ".norm_cross.bias"])
        return _naive_attention(t, ctx, W, heads, cross)

    def ff(t, b):
        return lin(torch.nn.functional.gelu(lin(t, b + ".ff.net.0.proj")), b + ".ff.net.2")

    kv = lin(embed(x), "encoder.proj_in")
    h = lin(embed(queries), "encoder.proj_in")
    b = "encoder.blocks.0"
    h = h + attn(ln(h, b + ".norm2"), kv, b + ".attn2", True)
    h = h + ff(ln(h, b + ".norm3"), b)
    for i in range(1, layers + 1):
        b = f"encoder.blocks.{i}"
        h = h + attn(ln(h, b + ".norm1"), None, b + ".attn1", False)
        h = h + ff(ln(h, b + ".norm3"), b)
    return lin(ln(h, "encoder.norm_out"), "quant")


def _random_cloud(b: int, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xyz = torch.randn(b, n, 3, generator=g)
    xyz = xyz / xyz.norm(dim=-1, keepdim=True)
    return torch.cat([xyz * 0.8, xyz], dim=-1)       # a sphere of radius 0.8 with its normals


def test_encoder_forward_matches_the_naive_reference():
    torch.manual_seed(1)
    cfg = preset("tiny", width=64, heads=4, layers=2, num_tokens=16)
    m = ShapeVAE(cfg, decoder=False).eval()
    x = _random_cloud(2, 300, 0)
    q = select_queries(x, 16, seed=3)
    with torch.no_grad():
        got = torch.cat([m.encode_with_queries(x, q).mean,
                         m.encode_with_queries(x, q).logvar], dim=-1)
        want = _naive_encoder(m.state_dict(), x, q, 4, 2)
    mean, logvar = want.chunk(2, dim=-1)
    assert torch.allclose(got[..., :64], mean, atol=1e-5)
    assert torch.allclose(got[..., 64:], logvar.clamp(-30, 20), atol=1e-5)


def test_query_selection_is_seeded_farthest_point_sampling():
    x = _random_cloud(3, 500, 2)
    a = select_queries(x, 32, seed=7)
    assert torch.equal(a, select_queries(x, 32, seed=7))          # eval mode: deterministic
    assert not torch.equal(a, select_queries(x, 32, seed=8))
    # the same pre-subset indices for every batch element: identical clouds → identical queries
    same = x[:1].expand(3, -1, -1).contiguous()
    qs = select_queries(same, 32, seed=7)
    assert torch.equal(qs[0], qs[1]) and torch.equal(qs[1], qs[2])
    # FPS property: each chosen point is the farthest from the ones before it
    pts = torch.rand(1, 200, 3, generator=torch.Generator().manual_seed(0))
    idx = farthest_point_sample(pts, 10)[0]
    assert idx[0] == 0
    for i in range(1, 10):
        d = torch.cdist(pts[0], pts[0, idx[:i]]).min(dim=1).values
        assert d[idx[i]] == d.max()
    # fewer points than 4·M: drawn with replacement, still M queries
    assert select_queries(_random_cloud(1, 50, 0), 32, seed=0).shape == (1, 32, 6)


def _save_triposg_layout(model: ShapeVAE, folder):
    """A file laid out like TripoSG's vae/: full state dict, no metadata, config.json beside."""
    folder.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()},
              str(folder / "diffusion_pytorch_model.safetensors"))
    (folder / "config.json").write_text(json.dumps(config_to_triposg(model.config)))
    return folder / "diffusion_pytorch_model.safetensors"


def test_a_triposg_layout_checkpoint_round_trips_through_encoder_load(tmp_path):
    torch.manual_seed(2)
    cfg = preset("tiny", num_tokens=64)
    src = ShapeVAE(cfg, decoder=True).eval()
    path = _save_triposg_layout(src, tmp_path / "vae")
    tensors = read_encoder_tensors(path)
    assert tensors and all(k.startswith(("encoder.", "quant.")) for k in tensors)
    loaded, digest = load_encoder(path)
    x = _random_cloud(2, 512, 5)
    with torch.no_grad():
        assert torch.equal(loaded.encode(x, seed=0).mean, src.encode(x, seed=0).mean)
        assert torch.equal(loaded.encode(x, seed=0).logvar, src.encode(x, seed=0).logvar)
    # the CLI writes an encoder-only project checkpoint with the same digest and outputs
    out = tmp_path / "encoder.safetensors"
    r = run("encoder", "load", path, "--out", out)
    assert r.exit_code == 0, r.output
    again, digest2 = load_encoder(out)
    assert digest2 == digest
    with torch.no_grad():
        assert torch.equal(again.encode(x, seed=0).mean, src.encode(x, seed=0).mean)
    # without config.json, a width-128 file needs --heads; with it, loads
    (tmp_path / "vae" / "config.json").unlink()
    with pytest.raises(InputError, match="--heads"):
        load_encoder(path)
    inferred, _ = load_encoder(path, heads=4)       # num_tokens not in the file: 2048 default
    with torch.no_grad():
        assert torch.equal(inferred.encode(x, num_tokens=64, seed=0).mean,
                           src.encode(x, seed=0).mean)
    # wrong heads → a different (wrong) model is detectable only numerically; wrong widths fail
    bad = tmp_path / "bad.safetensors"
    sd = {k: v for k, v in src.state_dict().items() if k != "quant.bias"}
    save_file({k: v.contiguous() for k, v in sd.items()}, str(bad))
    with pytest.raises(InputError, match="missing"):
        load_encoder(bad, heads=4)
    r = run("encoder", "load", bad, "--heads", "4", "--out", tmp_path / "x.safetensors")
    assert r.exit_code == 2 and r.output.strip().startswith("error:")
    assert not (tmp_path / "x.safetensors").exists()


def test_project_checkpoint_round_trip_keeps_the_decoder(tmp_path):
    torch.manual_seed(3)
    m = ShapeVAE(preset("tiny"), decoder=True).eval()
    digest = save_checkpoint(tmp_path / "vae.safetensors", m, metadata={"note": "test"})
    back, meta = load_vae(tmp_path / "vae.safetensors")
    assert meta["note"] == "test" and meta["somo.encoder_digest"] == digest
    for k, v in m.state_dict().items():
        assert torch.equal(v, back.state_dict()[k]), k


def test_a_short_overfit_on_one_shape_cuts_the_sdf_loss_twofold():
    """One sphere of radius 0.6: 300 steps of the real trainer."""
    from pipeline.shape.pretraining import PretrainConfig, pretrain

    rng = np.random.default_rng(0)
    n = rng.normal(size=(4096, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    q = rng.uniform(-1.05, 1.05, size=(4096, 3))

    class Sphere:
        kind = "link"
        surface = np.concatenate([0.6 * n, n], axis=1).astype(np.float32)
        queries = q.astype(np.float32)
        sdf = (np.linalg.norm(q, axis=1) - 0.6).astype(np.float32)
        query_kind = np.zeros(4096, np.int8)

    torch.set_num_threads(2)
    cfg = PretrainConfig(steps=300, batch=4, queries=512, point_counts=(256,),
                         token_counts=(32,), warmup=10, scale_range=(1.0, 1.0), seed=0,
                         contrastive_weight=0.0)   # one shape: no negatives for InfoNCE
    _, hist = pretrain([Sphere()], preset("tiny", layers=1, decoder_layers=1), cfg)
    first, last = np.mean(hist.sdf[:10]), np.mean(hist.sdf[-10:])
    assert last < first / 2, (first, last)   # measured 0.52 → 0.23
