"""The flow model, its sampler and remesh: tiny configs on the CPU (CUDA too when present)."""
import json
import os
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bdf_warp import BDFMesh, encode, normalize
from bdf_warp.data import collate
from bdf_warp.models import train_flow, train_vae
from bdf_warp.models.checkpoint import load_checkpoint, save_checkpoint
from bdf_warp.models.flow import (BDFFlow, FlowConfig, apply_rope, flow_loss, rope_tables, sample,
                                  varlen_attention)
from bdf_warp.models.remesh import (BUNDLED_VAE, RemeshPipeline, attach_vae, bundled_vae, load_flow, load_vae,
                                   refine_output, remesh, remesh_units, trained_on_another_vae)
from bdf_warp.models.sparse import SparseTensor
from bdf_warp.testing import load_bundled

TINY = FlowConfig(latent_channels=4, shape_channels_per_level=(4, 8, 8), shape_blocks=(0, 1, 1), width=24, depth=2,
                  heads=2, mlp_ratio=2)


def batch(device, res=32):
    grids = []
    for name in ("fox", "block_coin"):
        v, f = load_bundled(name)
        grids.append(encode(torch.from_numpy(normalize(v)).to(device), torch.from_numpy(f).to(device),
                            resolution=res, aabb=[[-0.5] * 3, [0.5] * 3]))
    return collate(grids)


def test_rope_is_a_rotation_that_sees_only_relative_positions():
    torch.manual_seed(0)
    q, k = torch.randn(1, 2, 24), torch.randn(1, 2, 24)
    p = torch.tensor([[3.0, 5.0, 7.0]])
    d = torch.tensor([[2.0, -1.0, 4.0]])
    rq = apply_rope(q, *rope_tables(p, 24, 100.0))
    assert torch.allclose(rq.norm(dim=-1), q.norm(dim=-1), atol=1e-5)
    a = (apply_rope(q, *rope_tables(p, 24, 100.0)) * apply_rope(k, *rope_tables(p + d, 24, 100.0))).sum(-1)
    b = (apply_rope(q, *rope_tables(p + 10, 24, 100.0)) * apply_rope(k, *rope_tables(p + 10 + d, 24, 100.0))).sum(-1)
    assert torch.allclose(a, b, atol=1e-4)


def test_varlen_attention_matches_a_block_diagonal_mask():
    torch.manual_seed(0)
    counts = (5, 0, 7, 3)
    M = sum(counts)
    q, k, v = (torch.randn(M, 2, 8, dtype=torch.float64) for _ in range(3))
    got = varlen_attention(q, k, v, counts)
    seg = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))
    mask = seg[:, None] == seg[None, :]
    ref = F.scaled_dot_product_attention(q.transpose(0, 1)[None], k.transpose(0, 1)[None], v.transpose(0, 1)[None],
                                         attn_mask=mask)[0].transpose(0, 1)
    torch.testing.assert_close(got, ref)


def test_flow_forward_conditions_and_shapes(device):
    torch.manual_seed(0)
    b = batch(device)
    x = SparseTensor.from_batch(b)
    model = BDFFlow(FlowConfig(**{**TINY.to_dict(), "context_dim": 8})).to(device)
    for p in model.parameters():                    # zero-initialised heads would hide the conditions
        torch.nn.init.normal_(p, std=0.2)
    cond = model.encode_shape(x.feats[:, :6], x.structure)
    lat = cond.structure
    assert lat.resolution == 8 and lat.batch_size == 2
    xt = SparseTensor(torch.randn(len(lat), 4, device=device), lat)
    t = torch.tensor([0.3, 0.8], device=device)
    dens = torch.tensor([7.0, 5.0], device=device)
    v = model(xt, t, cond, dens)
    assert v.shape == (len(lat), 4) and v.dtype == torch.float32
    v_null = model(xt, t, cond, None)
    v_drop = model(xt, t, cond, dens, torch.tensor([True, True], device=device))
    torch.testing.assert_close(v_null, v_drop)
    assert not torch.allclose(v, v_null)
    ctx = torch.randn(6, 8, device=device)
    v_ctx = model(xt, t, cond, dens, None, ctx, (2, 4))
    assert v_ctx.shape == v.shape and not torch.allclose(v_ctx, v)
    # a sample's tokens never see another sample: changing sample 1 leaves sample 0 alone
    counts = lat.counts()
    xt2 = xt.feats.clone()
    xt2[counts[0]:] += 1.0
    v2 = model(SparseTensor(xt2, lat), t, cond, dens)
    torch.testing.assert_close(v2[:counts[0]], v[:counts[0]])


def test_a_flow_training_step_lowers_the_loss(device):
    torch.manual_seed(0)
    b = batch(device)
    x = SparseTensor.from_batch(b)
    model = BDFFlow(TINY).to(device)
    lat = model.encode_shape(x.feats[:, :6], x.structure).structure
    x0 = SparseTensor(torch.randn(len(lat), 4, device=device), lat)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    dens = torch.tensor([7.0, 5.0], device=device)

    def loss():
        g = torch.Generator(device=device).manual_seed(0)       # the same noise every time
        return flow_loss(model, x0, None, dens, 0.0, generator=g, shape=(x.feats[:, :6], x.structure))["loss"]
    first = float(loss().detach())
    for _ in range(30):
        opt.zero_grad()
        loss().backward()
        opt.step()
    assert float(loss().detach()) < first - 0.1


def test_sampler_is_deterministic_and_checks_its_arguments(device):
    torch.manual_seed(0)
    b = batch(device)
    x = SparseTensor.from_batch(b)
    model = BDFFlow(TINY).to(device)
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.1)
    cond = model.encode_shape(x.feats[:, :6], x.structure)
    a = sample(model, cond.structure, cond, steps=4, seed=3)
    assert torch.equal(a, sample(model, cond.structure, cond, steps=4, seed=3))
    assert not torch.equal(a, sample(model, cond.structure, cond, steps=4, seed=4))
    h = sample(model, cond.structure, cond, steps=4, seed=3, sampler="heun")
    assert not torch.equal(a, h)
    d = torch.tensor([7.0, 5.0], device=device)
    g = sample(model, cond.structure, cond, steps=2, seed=3, density=d, guidance=3.0)
    assert torch.isfinite(g).all()
    with pytest.raises(ValueError, match="sampler"):
        sample(model, cond.structure, cond, sampler="rk4")
    with pytest.raises(ValueError, match="steps"):
        sample(model, cond.structure, cond, steps=0)
    with pytest.raises(ValueError, match="guidance needs"):
        sample(model, cond.structure, cond, guidance=2.0)


@pytest.fixture(scope="module")
def tiny_checkpoints(tmp_path_factory):
    """A tiny VAE and a tiny flow model trained for a few CPU steps through the real scripts."""
    root = tmp_path_factory.mktemp("models")
    assets = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bdf_warp", "assets")
    data = ["--set", "data.train=" + json.dumps({"paths": [os.path.join(assets, "fox.ply"),
                                                             os.path.join(assets, "block_coin.ply")]}),
            "--set", "data.val=" + json.dumps({"paths": [os.path.join(assets, "flag.ply")]})]
    assert train_vae.main(["--config", "vae_tiny", "--out", str(root / "vae"), "--device", "cpu", "--no-progress"]
                          + data) == 0
    vae = str(root / "vae" / "release.safetensors")
    assert train_flow.main(["--config", "flow_tiny", "--out", str(root / "flow"), "--vae", vae, "--device", "cpu",
                            "--no-progress", "--steps", "4"] + data) == 0
    return vae, str(root / "flow" / "release.safetensors"), root, data


def test_flow_checkpoint_holds_latent_statistics_and_resumes(tiny_checkpoints):
    vae, flow, root, data = tiny_checkpoints
    ck = load_checkpoint(flow, "flow")
    assert ck.step == 4 and ck.extra["latent_std"].shape == (4,) and bool((ck.extra["latent_std"] > 0).all())
    model, mu, sd, cfg = load_flow(flow, "cpu")
    assert cfg["vae"]["checkpoint"] == vae
    log = [json.loads(l) for l in open(root / "flow" / "log.jsonl")]
    assert any(r["kind"] == "val" and "val_flow_loss" in r for r in log)
    # 4 steps, then a resume to 6, gives the weights of 6 straight steps, bit for bit
    common = ["--config", "flow_tiny", "--vae", vae, "--device", "cpu", "--no-progress"] + data
    assert train_flow.main(common + ["--out", str(root / "flow"), "--steps", "6",
                                     "--resume", str(root / "flow" / "state.safetensors")]) == 0
    assert train_flow.main(common + ["--out", str(root / "straight"), "--steps", "6"]) == 0
    a = load_checkpoint(root / "flow" / "state.safetensors", "flow")
    b = load_checkpoint(root / "straight" / "state.safetensors", "flow")
    assert a.step == b.step == 6
    for k in b.model:
        assert torch.equal(a.model[k], b.model[k]), k


def _same_weights(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return set(sa) == set(sb) and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_a_flow_checkpoint_carries_the_vae_it_was_trained_on(tiny_checkpoints, tmp_path):
    vae_path, flow, root, data = tiny_checkpoints
    vae = load_vae(vae_path, "cpu")
    ck = load_checkpoint(flow, "flow")
    carried = bundled_vae(ck, "cpu")
    assert carried is not None and carried.config == vae.config and _same_weights(carried, vae)
    # the bf16 release's weights are carried as bf16, exactly
    assert all(t.dtype == torch.bfloat16 for k, t in ck.extra.items() if k.startswith(BUNDLED_VAE)
               and t.is_floating_point())
    # no VAE named: the carried one, not the shipped vae_512 (another config altogether)
    pipe = RemeshPipeline.from_checkpoints(flow=flow, device="cpu")
    assert _same_weights(pipe.vae, vae)
    # a flow saved without its VAE (written before flows carried one) gets it back from attach_vae
    model, _, _, cfg = load_flow(flow, "cpu")
    cfg = dict(cfg, vae={"checkpoint": vae_path})
    plain = tmp_path / "plain.safetensors"
    save_checkpoint(plain, kind="flow", config=cfg, model=model, step=ck.step, precision="bf16",
                    extra_tensors={k: v for k, v in ck.extra.items() if not k.startswith(BUNDLED_VAE)})
    assert bundled_vae(load_checkpoint(plain, "flow")) is None
    out = tmp_path / "with_vae.safetensors"
    attach_vae(str(plain), vae_path, str(out))
    again = bundled_vae(load_checkpoint(out, "flow"), "cpu")
    assert again is not None and _same_weights(again, vae)
    # a resume without --vae keeps the carried VAE even when the config names another file
    common = ["--config", "flow_tiny", "--device", "cpu", "--no-progress", "--set", "vae.checkpoint=\"missing\""]
    assert train_flow.main(common + data + ["--out", str(tmp_path / "resumed"), "--steps", str(ck.step + 1),
                                            "--resume", flow]) == 0
    resumed = bundled_vae(load_checkpoint(tmp_path / "resumed" / "release.safetensors", "flow"), "cpu")
    assert _same_weights(resumed, vae)


def test_a_flow_warm_started_onto_another_vae_renormalises_its_latents(tiny_checkpoints, tmp_path):
    vae_path, flow, root, data = tiny_checkpoints
    # another VAE: the tiny one, one step further
    vck = load_checkpoint(vae_path, "vae")
    assert train_vae.main(["--config", "vae_tiny", "--out", str(tmp_path / "vae2"), "--device", "cpu", "--no-progress",
                           "--resume", vae_path, "--steps", str(vck.step + 1)] + data) == 0
    vae2 = str(tmp_path / "vae2" / "release.safetensors")
    assert not _same_weights(load_vae(vae2, "cpu"), load_vae(vae_path, "cpu"))
    ck = load_checkpoint(flow, "flow")
    assert train_flow.main(["--config", "flow_tiny", "--vae", vae2, "--device", "cpu", "--no-progress",
                            "--out", str(tmp_path / "moved"), "--steps", str(ck.step + 1), "--resume", flow] + data) == 0
    moved = load_checkpoint(tmp_path / "moved" / "release.safetensors", "flow")
    assert _same_weights(bundled_vae(moved, "cpu"), load_vae(vae2, "cpu"))
    # the old VAE's statistics would normalise the new latents wrongly: they are recomputed
    assert not torch.equal(moved.extra["latent_mean"], ck.extra["latent_mean"])
    # the same VAE named again keeps the statistics the flow was trained with
    assert train_flow.main(["--config", "flow_tiny", "--vae", vae_path, "--device", "cpu", "--no-progress",
                            "--out", str(tmp_path / "kept"), "--steps", str(ck.step + 1), "--resume", flow] + data) == 0
    kept = load_checkpoint(tmp_path / "kept" / "release.safetensors", "flow")
    assert torch.equal(kept.extra["latent_mean"], ck.extra["latent_mean"])
    # a flow written before flows carried their VAE: told apart by its VAE's step, as remesh does
    model, _, _, cfg = load_flow(flow, "cpu")
    plain = tmp_path / "plain.safetensors"
    save_checkpoint(plain, kind="flow", config=dict(cfg, vae={"checkpoint": vae_path, "step": vck.step}), model=model,
                    step=ck.step, precision="bf16",
                    extra_tensors={k: v for k, v in ck.extra.items() if not k.startswith(BUNDLED_VAE)})
    assert train_flow.main(["--config", "flow_tiny", "--vae", vae2, "--device", "cpu", "--no-progress",
                            "--out", str(tmp_path / "plain_moved"), "--steps", str(ck.step + 1), "--resume", str(plain)]
                           + data) == 0
    plain_moved = load_checkpoint(tmp_path / "plain_moved" / "release.safetensors", "flow")
    assert not torch.equal(plain_moved.extra["latent_mean"], ck.extra["latent_mean"])
    # a VAE grown deeper with its encoder frozen makes the same latents: the flow still fits it, so its
    # statistics are kept and remesh pairs the two without a warning once attach_vae bundles it
    assert train_vae.main(["--config", "vae_tiny", "--out", str(tmp_path / "deep"), "--device", "cpu", "--no-progress",
                           "--grow", vae_path, "--steps", str(vck.step + 2), "--set", "model.dec_blocks=[2,2,2]",
                           "--set", 'train.freeze=["encoder"]'] + data) == 0
    deep = str(tmp_path / "deep" / "release.safetensors")
    assert not trained_on_another_vae(ck, load_vae(deep, "cpu"))
    assert _same_weights(load_vae(deep, "cpu").encoder, load_vae(vae_path, "cpu").encoder)
    assert trained_on_another_vae(ck, load_vae(vae2, "cpu"))
    paired = tmp_path / "paired.safetensors"
    attach_vae(str(flow), deep, str(paired))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pipe = RemeshPipeline.from_checkpoints(deep, str(paired), "cpu")
    assert pipe.vae.config.dec_blocks == (2, 2, 2)
    with pytest.raises(ValueError, match="another encoder"):
        attach_vae(str(flow), vae2, str(tmp_path / "mismatched.safetensors"))


def test_remesh_end_to_end_on_the_cpu(tiny_checkpoints):
    vae, flow = tiny_checkpoints[:2]
    v, f = load_bundled("fox")
    pipe = RemeshPipeline(load_vae(vae, "cpu"), *load_flow(flow, "cpu")[:3])
    mesh = remesh(v * 3.0 + 1.0, f, resolution=32, steps=3, seed=1, pipeline=pipe, device="cpu")
    assert isinstance(mesh, BDFMesh)
    rep = mesh.report["remesh"]
    assert set(rep["times"]) >= {"encode", "shape_encoder", "sample", "vae_decoder", "decode"}
    assert rep["faces_in"] == len(f) and rep["latent_tokens"] > 0
    if len(mesh.vertices):                          # back in the input's frame
        lo, hi = (v * 3.0 + 1.0).min(0), (v * 3.0 + 1.0).max(0)
        assert bool((mesh.vertices.numpy() >= lo - 0.2).all() and (mesh.vertices.numpy() <= hi + 0.2).all())
    again = remesh(v * 3.0 + 1.0, f, resolution=32, steps=3, seed=1, pipeline=pipe, device="cpu")
    assert torch.equal(again.vertices, mesh.vertices) and torch.equal(again.triangles, mesh.triangles)
    # refined by default; the raw output, refined afterwards the same way, is the same mesh
    assert "refine" in rep["times"] and set(rep["refine"]) >= {"moved_vertices", "removed_fins", "filled_holes"}
    assert rep["refine"]["face_budget"] is None                  # no faces_target: the flow's count as it comes
    if rep["faces_out"]:                # with one, the refined output is brought within 15 % of it (face_budget)
        target = 3 * rep["faces_out"]
        asked = remesh(v * 3.0 + 1.0, f, resolution=32, steps=3, seed=1, pipeline=pipe, device="cpu",
                       faces_target=target).report["remesh"]
        b = asked["refine"]["face_budget"]
        assert b["target"] == target and b["faces_after"] == asked["faces_out"]
        assert abs(asked["faces_out"] / target - 1) <= 0.15 or b["note"], b
    class Bar:                                      # what remesh reports to a progress bar
        notes = []

        def update(self, n, note=""):
            self.notes += [note] * n
    bar = Bar()
    raw = remesh(v * 3.0 + 1.0, f, resolution=32, steps=3, seed=1, pipeline=pipe, device="cpu", refine=False,
                 progress=bar)
    assert len(bar.notes) == remesh_units(3, refine=False) and bar.notes[1] == "sampled 1/3"
    assert raw.report["remesh"]["refine"] is None and "refine" not in raw.report["remesh"]["times"]
    if len(raw.vertices):
        refine_output(raw, torch.from_numpy(v * 3.0 + 1.0), torch.from_numpy(f), 32)
        assert torch.equal(raw.vertices, mesh.vertices) and torch.equal(raw.triangles, mesh.triangles)


def test_pairing_the_flow_with_another_vae_warns(tiny_checkpoints, tmp_path):
    import warnings
    vae, flow, root, data = tiny_checkpoints
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        RemeshPipeline.from_checkpoints(None, flow, "cpu")          # the carried VAE: silent
        RemeshPipeline.from_checkpoints(vae, flow, "cpu")           # the VAE it was trained on: silent
    assert train_vae.main(["--config", "vae_tiny", "--out", str(tmp_path / "other"), "--device", "cpu",
                           "--no-progress", "--steps", "2"] + data) == 0
    with pytest.warns(UserWarning, match="trained on the latents of a step-6 VAE"):
        RemeshPipeline.from_checkpoints(str(tmp_path / "other" / "release.safetensors"), flow, "cpu")
    # the same step count, other weights (another seed): told apart by the carried weights, not the step
    assert train_vae.main(["--config", "vae_tiny", "--out", str(tmp_path / "twin"), "--device", "cpu",
                           "--no-progress", "--set", "train.seed=7"] + data) == 0
    assert load_checkpoint(tmp_path / "twin" / "release.safetensors", "vae").step == 6
    with pytest.warns(UserWarning, match="is another one"):
        RemeshPipeline.from_checkpoints(str(tmp_path / "twin" / "release.safetensors"), flow, "cpu")


def test_remesh_refuses_bad_input(tiny_checkpoints):
    vae, flow = tiny_checkpoints[:2]
    pipe = RemeshPipeline(load_vae(vae, "cpu"), *load_flow(flow, "cpu")[:3])
    v, f = load_bundled("fox")
    with pytest.raises(ValueError, match="empty"):
        remesh(v, f[:0], resolution=32, pipeline=pipe, device="cpu")
    bad = v.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match=r"vertices\[5\]"):
        remesh(bad, f, resolution=32, pipeline=pipe, device="cpu")
    with pytest.raises(ValueError, match="references vertex"):
        remesh(v, f + len(v), resolution=32, pipeline=pipe, device="cpu")
    with pytest.raises(FileNotFoundError, match="missing.safetensors"):
        remesh(v, f, resolution=32, vae_checkpoint="missing.safetensors", flow_checkpoint=flow, device="cpu")
    with pytest.raises(ValueError, match="faces_target"):
        remesh(v, f, resolution=32, pipeline=pipe, device="cpu", faces_target=-3)
    with pytest.raises(ValueError, match="shift"):
        remesh(v, f, resolution=32, pipeline=pipe, device="cpu", shift=0.0)
