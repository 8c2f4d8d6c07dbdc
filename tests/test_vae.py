"""The BDF VAE and the shared training loop: tiny configs on the CPU (CUDA too when present)."""
import copy
import json
import os

import pytest
import torch

from bdf_warp import encode
from bdf_warp.data import MeshDataset, VoxelBudgetBatches, collate
from bdf_warp.meshpack import MeshPack, pack_meshes
from bdf_warp.models.checkpoint import CheckpointError, load_checkpoint
from bdf_warp.models.data_sources import build_batches, training_source
from bdf_warp.models.losses import LossConfig, field_loss, kl_divergence, vae_loss
from bdf_warp.models.sparse import SparseTensor
from bdf_warp.models.train_vae import vae_loss_fn
from bdf_warp.models.training import Trainer, TrainingDiverged, load_config
from bdf_warp.models.vae import BDFVAE, VAEConfig, reconstruct
from bdf_warp.testing import load_bundled

ASSETS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bdf_warp", "assets")
TINY = VAEConfig(enc_channels=(8, 16, 16), enc_blocks=(1, 1, 1), dec_channels=(8, 16, 16), dec_blocks=(1, 1, 1),
                 latent_channels=4, mlp_ratio=2)


def tiny_config(tmp_path=None, **train):
    cfg = load_config("vae_tiny")
    cfg["data"]["train"] = {"paths": [os.path.join(ASSETS, "fox.ply"), os.path.join(ASSETS, "block_coin.ply")]}
    cfg["data"]["val"] = {"paths": [os.path.join(ASSETS, "flag.ply")]}
    cfg["train"].update(train)
    return cfg


def grids(device, res=32):
    out = []
    for name in ("fox", "block_coin"):
        v, f = load_bundled(name)
        from bdf_warp import normalize
        out.append(encode(torch.from_numpy(normalize(v)).to(device), torch.from_numpy(f).to(device),
                          resolution=res, aabb=[[-0.5] * 3, [0.5] * 3]))
    return out


def test_vae_shapes_and_latent_resolution(device):
    gs = grids(device)
    vae = BDFVAE(TINY).to(device)
    x = SparseTensor.from_batch(collate(gs))
    out = vae(x)
    assert out.logits.shape == (x.feats.shape[0], 3) and out.logits.dtype == torch.float32
    assert out.latent.structure.resolution == 8                 # 32 / 2^2
    assert out.mean.shape == (len(out.latent.structure), 4)
    assert out.latent.structure.batch_size == 2


def test_field_loss_reference():
    torch.manual_seed(0)
    logits = torch.randn(50, 3)
    target = torch.rand(50, 3) * (2 / 3) + 1 / 3
    target[0, 0] = 1.0
    inter = torch.rand(50, 3) > 0.3
    inter[0, 0] = True
    got = field_loss(logits, target, inter, "bce", 7.0)
    p = torch.sigmoid(logits.double())
    t = target.double()
    bce = -(t * torch.log(p) + (1 - t) * torch.log(1 - p))
    w = torch.where(t > 0.999, 7.0, 1.0) * inter.double()
    assert torch.allclose(got.double(), (bce * w).sum() / w.sum(), atol=1e-6)
    mse = field_loss(logits, target, inter, "mse", 7.0)
    assert torch.allclose(mse.double(), (((p - t) ** 2) * w).sum() / w.sum(), atol=1e-6)
    # edges that are not intersected do not count, whatever their logits
    logits2 = logits.clone()
    logits2[~inter] = 100.0
    assert torch.equal(field_loss(logits2, target, inter), field_loss(logits, target, inter))
    assert float(kl_divergence(torch.zeros(4, 2), torch.zeros(4, 2))) == 0.0
    with pytest.raises(ValueError):
        LossConfig(kind="l1")


def test_a_training_step_lowers_the_loss(device):
    torch.manual_seed(0)
    gs = grids(device)
    batch = collate(gs)
    vae = BDFVAE(TINY).to(device)
    opt = torch.optim.AdamW(vae.parameters(), lr=3e-3)
    cfg = LossConfig()
    x = SparseTensor.from_batch(batch)
    f = batch.features

    def loss():
        out = vae(x, sample=False)
        return vae_loss(out.logits, out.mean, out.logvar, f[:, 6:9], f[:, 3:6] > 0, cfg)["loss"]
    first = float(loss().detach())
    for _ in range(40):
        opt.zero_grad()
        l = loss()
        l.backward()
        opt.step()
    last = float(loss().detach())
    assert last < first - 0.02, (first, last)


def _trainer(cfg, out_dir, device="cpu"):
    torch.manual_seed(0)
    model = BDFVAE(VAEConfig.from_dict(cfg["model"])).to(device)
    batches = build_batches(cfg, torch.device(device), 0, 1)
    return Trainer("vae", cfg, model, batches, vae_loss_fn(LossConfig.from_dict(cfg["loss"])), str(out_dir),
                   torch.device(device), progress=False)


def test_resume_continues_bit_for_bit(tmp_path):
    cfg = tiny_config(steps=6, ckpt_every=0, val_every=0, log_every=1)
    straight = _trainer(cfg, tmp_path / "a")
    straight.run()
    half = _trainer(cfg, tmp_path / "b")
    half.run(steps=3)
    resumed = _trainer(cfg, tmp_path / "c")
    assert resumed.resume(str(tmp_path / "b" / "state.safetensors")) == "exact"
    assert resumed.step == 3
    resumed.run()
    for (k, a), (_, b) in zip(straight.model.state_dict().items(), resumed.model.state_dict().items()):
        assert torch.equal(a, b), k
    for k in straight.ema.shadow:
        assert torch.equal(straight.ema.shadow[k], resumed.ema.shadow[k]), k
    la = [json.loads(l) for l in open(tmp_path / "a" / "log.jsonl")]
    lc = [json.loads(l) for l in open(tmp_path / "c" / "log.jsonl")]
    assert [r["loss"] for r in la if r["kind"] == "train"][3:] == [r["loss"] for r in lc if r["kind"] == "train"]


def test_checkpoint_round_trip_and_errors(tmp_path):
    cfg = tiny_config(steps=2, ckpt_every=0, val_every=0)
    t = _trainer(cfg, tmp_path)
    t.run()
    full = load_checkpoint(tmp_path / "state.safetensors", "vae")
    rel = load_checkpoint(tmp_path / "release.safetensors", "vae")
    assert full.is_training_state and not rel.is_training_state and rel.step == full.step == 2
    for k, v in t.model.state_dict().items():
        assert torch.equal(full.model[k], v)
        if v.is_floating_point():
            assert rel.model[k].dtype == torch.bfloat16
            assert torch.equal(rel.model[k], v.to(torch.bfloat16))
    m = BDFVAE(VAEConfig.from_dict(cfg["model"]))
    rel.load_model(m, use_ema=True)
    # a release resumes warm: weights and EMA kept, a fresh optimiser
    w = _trainer(cfg, tmp_path / "warm")
    assert w.resume(str(tmp_path / "release.safetensors")) == "warm" and w.step == 2
    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        load_checkpoint(tmp_path / "nope.safetensors")
    bad = tmp_path / "corrupt.safetensors"
    bad.write_bytes((tmp_path / "release.safetensors").read_bytes()[:100])
    with pytest.raises(CheckpointError, match="corrupt.safetensors"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="'vae' checkpoint, but a 'flow'"):
        load_checkpoint(tmp_path / "release.safetensors", "flow")
    other = copy.deepcopy(cfg)
    other["model"]["latent_channels"] = 8
    with pytest.raises(CheckpointError, match="latent_channels"):
        _trainer(other, tmp_path / "other").resume(str(tmp_path / "state.safetensors"))


def _deeper(cfg, dec_blocks, **train):
    deep = copy.deepcopy(cfg)
    deep["model"]["dec_blocks"] = list(dec_blocks)
    deep["train"].update(train)
    return deep


def test_grow_starts_a_deeper_decoder_as_the_smaller_model(tmp_path):
    """--grow: a model with more decoder blocks, started from a smaller one's release, computes exactly
    what the release's EMA weights compute (the added blocks start as the identity), and the release's
    tensors are all loaded; a width change or a model lacking a tensor of the file is refused."""
    cfg = tiny_config(steps=3, ckpt_every=0, val_every=0)
    small = _trainer(cfg, tmp_path / "small")
    small.run()
    release = str(tmp_path / "small" / "release.safetensors")
    ref = BDFVAE(VAEConfig.from_dict(cfg["model"]))
    load_checkpoint(release, "vae").load_model(ref, use_ema=True)
    deep_cfg = _deeper(cfg, [2, 2, 3], steps=5)
    deep = _trainer(deep_cfg, tmp_path / "deep")
    assert deep.resume(release, grow=True) == "grown" and deep.step == 3 and deep.warm_from == 3
    own = deep.model.state_dict()
    for k, v in ref.state_dict().items():
        assert torch.equal(own[k], v), k
        assert torch.equal(deep.ema.shadow[k], v.float()), k
    x = SparseTensor.from_batch(collate(grids("cpu")))
    ref.eval(), deep.model.eval()
    with torch.no_grad():
        a, b = ref(x, sample=False).logits, deep.model(x, sample=False).logits
    assert torch.equal(a, b)
    assert any(r["kind"] == "grown" and r["added"] > 0 for r in map(json.loads, open(tmp_path / "deep" / "log.jsonl")))
    deep.run()                                  # and it trains on
    assert deep.step == 5
    wide = copy.deepcopy(cfg)
    wide["model"]["dec_channels"] = [8, 16, 24]
    with pytest.raises(CheckpointError, match="only depth grows"):
        _trainer(wide, tmp_path / "wide").resume(release, grow=True)
    shallow = _deeper(cfg, [1, 1, 1])
    deep_release = str(tmp_path / "deep" / "release.safetensors")
    with pytest.raises(CheckpointError, match="cannot grow from it: the model has no"):
        _trainer(shallow, tmp_path / "shallow").resume(deep_release, grow=True)


def test_frozen_encoder_stays_bit_for_bit_and_resumes_exactly(tmp_path):
    """train.freeze: the frozen encoder's weights, its EMA and the released encoder stay exactly the
    loaded ones (so the latents do not move), the decoder trains, and an exact resume of a frozen run
    matches the straight run; a name that matches nothing is refused."""
    cfg = tiny_config(steps=2, ckpt_every=0, val_every=0)
    base = _trainer(cfg, tmp_path / "base")
    base.run()
    release = str(tmp_path / "base" / "release.safetensors")
    rel = load_checkpoint(release, "vae")
    frozen_cfg = _deeper(cfg, [1, 2, 2], steps=6, freeze=["encoder"], log_every=1)
    straight = _trainer(frozen_cfg, tmp_path / "straight")
    straight.resume(release, grow=True)
    start = {k: v.clone() for k, v in straight.model.state_dict().items()}
    straight.run()
    out = load_checkpoint(tmp_path / "straight" / "release.safetensors", "vae")
    moved = 0
    for k, v in straight.model.state_dict().items():
        if k.startswith("encoder."):
            assert torch.equal(v, start[k]) and torch.equal(straight.ema.shadow[k], start[k].float()), k
            assert torch.equal(out.ema[k], rel.ema[k]), k       # the release's encoder: the loaded one
        else:
            moved += not torch.equal(v, start[k])
    assert moved > 0
    half = _trainer(frozen_cfg, tmp_path / "half")
    half.resume(release, grow=True)
    half.run(steps=4)
    again = _trainer(frozen_cfg, tmp_path / "again")
    assert again.resume(str(tmp_path / "half" / "state.safetensors")) == "exact"
    again.run()
    for k, v in straight.model.state_dict().items():
        assert torch.equal(v, again.model.state_dict()[k]), k
    # a plain warm start keeps the frozen part at the release's EMA weights too
    warm = _trainer(_deeper(cfg, [1, 1, 1], freeze=["encoder"]), tmp_path / "warm")
    assert warm.resume(release) == "warm"
    for k, v in warm.model.state_dict().items():
        if k.startswith("encoder."):
            assert torch.equal(v, rel.ema[k].float()), k
    with pytest.raises(ValueError, match="no parameters under 'encodr'"):
        _trainer(_deeper(cfg, [1, 1, 1], freeze=["encodr"]), tmp_path / "typo")
    with pytest.raises(ValueError, match="list of module names"):
        _trainer(_deeper(cfg, [1, 1, 1], freeze="encoder"), tmp_path / "str")


def test_nan_stops_training_without_overwriting_the_checkpoint(tmp_path):
    cfg = tiny_config(steps=2, ckpt_every=0, val_every=0)
    t = _trainer(cfg, tmp_path)
    t.run()
    before = (tmp_path / "state.safetensors").read_bytes()
    with torch.no_grad():
        next(iter(t.model.parameters())).fill_(float("nan"))
    with pytest.raises(TrainingDiverged, match=r"step 2: .*fox.ply"):
        t.run(steps=4)
    assert (tmp_path / "state.safetensors").read_bytes() == before


def test_non_finite_inputs_stop_training_before_the_weights_move(tmp_path):
    """The loss function's ``finite`` check is tested with the loss in the step's one sync, and
    named in the error; the weights are left as they were."""
    cfg = tiny_config(steps=2, ckpt_every=0, val_every=0)
    t = _trainer(cfg, tmp_path)
    real = t.loss_fn

    def poisoned(model, batch):
        batch.sparse.features[0, 0] = float("inf")
        return real(model, batch)

    t.loss_fn = poisoned
    before = [p.detach().clone() for p in t.model.parameters()]
    with pytest.raises(TrainingDiverged, match=r"step 0: non-finite input features in the batch of"):
        t.run()
    assert all(torch.equal(a, p) for a, p in zip(before, t.model.parameters()))


def test_ema_warms_up_instead_of_keeping_the_initial_weights():
    from bdf_warp.models.training import EMA
    m = torch.nn.Linear(4, 4)
    ema = EMA(m, 0.999)
    with torch.no_grad():
        m.weight.fill_(1.0)
    for _ in range(100):
        ema.update(m)
    # a plain 0.999 average would still hold 0.999^100 = 90 % of the initial weights
    assert torch.allclose(ema.shadow["weight"], m.weight, atol=1e-6)
    assert ema.updates == 100 and ema.current_decay() == pytest.approx(101 / 110)
    for _ in range(20000):
        ema.update(m)
    assert ema.current_decay() == 0.999


def test_lr_schedule_matches_naive_cosine_and_decay_start():
    import math
    from bdf_warp.models.training import OptimConfig
    const = OptimConfig(lr=1e-3, warmup_steps=10)
    assert const.lr_at(4, 1000) == pytest.approx(1e-3 * 5 / 10) and const.lr_at(500, 1000) == 1e-3
    cos = OptimConfig(lr=1e-3, warmup_steps=0, min_lr_ratio=0.1)
    for step in (0, 250, 500, 1000, 2000):
        t = min(1.0, step / 1000)
        assert cos.lr_at(step, 1000) == pytest.approx(1e-4 + 9e-4 * 0.5 * (1 + math.cos(math.pi * t)))
    # a warm start at step 600 that decays over its own steps 600..1000, after its own warm-up
    warm = OptimConfig(lr=1e-3, warmup_steps=50, min_lr_ratio=0.1, decay_start=600)
    assert warm.lr_at(600, 1000, warm_from=600) == pytest.approx(1e-3 / 50)
    assert warm.lr_at(700, 1000, warm_from=600) == pytest.approx(1e-4 + 9e-4 * 0.5 * (1 + math.cos(math.pi * 0.25)))
    assert warm.lr_at(1000, 1000, warm_from=600) == pytest.approx(1e-4)
    assert warm.lr_at(100, 1000) == pytest.approx(1e-3)         # before decay_start: the peak
    with pytest.raises(ValueError, match="decay_start"):
        OptimConfig(decay_start=-1)


def test_out_of_memory_batch_is_skipped_counted_and_logged(tmp_path):
    cfg = tiny_config(steps=3, ckpt_every=0, val_every=0, log_every=1)
    t = _trainer(cfg, tmp_path)
    real, calls = t.loss_fn, []

    def flaky(model, batch):                # the second batch does not fit the card
        calls.append(1)
        if len(calls) == 2:
            raise torch.OutOfMemoryError("CUDA out of memory (test)")
        return real(model, batch)

    t.loss_fn = flaky
    rec = t.run()
    assert t.step == 3 and len(calls) == 4 and rec["oom_skipped"] == 1 == t.oom_skipped
    lines = [json.loads(l) for l in open(tmp_path / "log.jsonl")]
    oom = [r for r in lines if r["kind"] == "oom"]
    assert len(oom) == 1 and oom[0]["step"] == 1 and oom[0]["meshes"]
    t.loss_fn = lambda model, batch: (_ for _ in ()).throw(torch.OutOfMemoryError("always"))
    with pytest.raises(torch.OutOfMemoryError):    # a card that never fits stops the run
        t.run(steps=10)


def test_reconstruct_keeps_structure_and_ranges(device):
    gs = grids(device)
    vae = BDFVAE(TINY).to(device)
    out = reconstruct(vae, gs)
    for g, r in zip(gs, out):
        assert torch.equal(r.coords, g.coords) and torch.equal(r.intersected, g.intersected)
        assert bool(((r.bdf > 0) == g.intersected).all())
        assert float(r.bdf.max()) <= 1.0


def test_training_never_reads_the_validation_split(tmp_path):
    idx = tmp_path / "INDEX.tsv"
    idx.write_text("file\tfaces\tsplit\nfox.ply\t10\ttrain\nflag.ply\t10\tval\n")
    with pytest.raises(ValueError, match="never trained on"):
        training_source({"index": str(idx), "split": "val"}, None)
    with pytest.raises(ValueError, match="both data.train and data.val"):
        training_source({"paths": [os.path.join(ASSETS, "fox.ply")]}, {"paths": [os.path.join(ASSETS, "fox.ply")]})


def test_voxel_budget_batches_are_deterministic_and_resumable(tmp_path):
    pack = tmp_path / "p.npz"
    rep = pack_meshes([os.path.join(ASSETS, n) for n in ("fox.ply", "block_coin.ply", "flag.ply")], pack)
    assert rep["meshes"] == 3 and not rep["failed"]
    ds = MeshDataset(MeshPack(pack), 24, augment=True, device="cpu", seed=3)
    b = VoxelBudgetBatches(ds, batch_size=2, max_voxels=4000, seed=1)
    it = iter(b)
    seq = []
    states = []
    for _ in range(5):
        states.append(b.state_dict())
        grids_, idx = next(it)
        seq.append((idx, [len(g) for g in grids_]))
        assert len(grids_) == 1 or sum(len(g) for g in grids_) <= 4000
    b2 = VoxelBudgetBatches(ds, batch_size=2, max_voxels=4000, seed=1)
    b2.load_state_dict(states[2])
    it2 = iter(b2)
    for k in range(2, 5):
        grids_, idx = next(it2)
        assert (idx, [len(g) for g in grids_]) == seq[k]
    seen = [i for idx, _ in seq for i in idx]
    assert sorted(seen[:3]) == [0, 1, 2]                # an epoch visits every mesh once


def test_config_loading_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="shipped configs"):
        load_config("no_such_config")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_config(str(bad))
    with pytest.raises(ValueError, match="unknown VAE model options"):
        VAEConfig.from_dict({"channels": 3})
    with pytest.raises(ValueError, match="levels"):
        VAEConfig(enc_channels=(8, 16), enc_blocks=(1,))


@pytest.mark.slow
def test_ddp_training_with_gloo_and_two_processes(tmp_path):
    """torchrun, 2 CPU processes (gloo): each rank trains on its own shard, rank 0 alone writes."""
    import subprocess
    import sys
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29533",
           "-m", "bdf_warp.models.train_vae", "--config", "vae_tiny", "--out", str(tmp_path / "run"),
           "--device", "cpu", "--no-progress", "--steps", "3", "--set", "train.val_every=0",
           "--set", "data.train=" + json.dumps({"paths": [os.path.join(ASSETS, "fox.ply"),
                                                         os.path.join(ASSETS, "block_coin.ply")]})]
    p = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    log = [json.loads(l) for l in open(tmp_path / "run" / "log.jsonl")]
    train = [r for r in log if r["kind"] == "train"]
    assert [r["step"] for r in train] == [2, 3]          # one writer: no duplicated lines
    start = [r for r in log if r["kind"] == "start"]
    assert len(start) == 1 and start[0]["world"] == 2
    assert start[0]["meshes_per_rank"] == 1              # 2 meshes, 2 ranks: a shard of one each
    ck = load_checkpoint(tmp_path / "run" / "state.safetensors", "vae")
    assert ck.step == 3


def test_training_curves_png_from_logs(tmp_path):
    pytest.importorskip("matplotlib")
    from bdf_warp.models.plots import plot_training_log, read_log
    cfg = tiny_config(steps=3, ckpt_every=0, val_every=0, log_every=1)
    _trainer(cfg, tmp_path).run()
    log = tmp_path / "log.jsonl"
    with open(log, "a") as f:
        f.write('{"kind": "train", "step": 4, "loss"\n')       # a line cut off mid-write
    recs = read_log(log)
    assert [r["step"] for r in recs["train"]] == [1, 2, 3] and len(recs["bad"]) == 1
    out = plot_training_log({"tiny": str(log)}, str(tmp_path / "curves.png"), train_keys=("loss", "kl"))
    assert open(out, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="none of the keys"):
        plot_training_log({"tiny": str(log)}, str(tmp_path / "x.png"), train_keys=("nope",))


def test_wall_limit_counts_from_the_process_start(monkeypatch):
    """``--wall-limit`` leaves ``--wall-reserve`` seconds for the last validation and the saves,
    counted from the process start; the smaller of it and ``--time-limit`` wins."""
    import argparse
    from bdf_warp.models import training
    monkeypatch.setattr(training, "PROCESS_START", training.time.perf_counter() - 100.0)
    ap = argparse.ArgumentParser()
    training.add_time_arguments(ap)
    assert training.training_seconds(ap.parse_args([])) is None
    assert training.training_seconds(ap.parse_args(["--time-limit", "30"])) == 30.0
    left = training.training_seconds(ap.parse_args(["--wall-limit", "400"]))
    assert 239.0 < left <= 240.0                     # 400 - 60 reserve - 100 already spent
    assert training.training_seconds(ap.parse_args(["--wall-limit", "400", "--time-limit", "30"])) == 30.0
    assert training.training_seconds(ap.parse_args(["--wall-limit", "120"])) == 0.0


def _peak_loss_naive(logits, target, inter, table, margin):
    """A loop over (vertex edge, competitor) pairs, as peak_loss's docstring defines them."""
    from bdf_warp.models.losses import PEAK_GAP, POINT_THRESHOLD
    total, count = 0.0, 0
    for r in range(logits.shape[0]):
        for a in range(3):
            if not (inter[r, a] and target[r, a] > POINT_THRESHOLD):
                continue
            for o in range(27):
                n = int(table[r, o])
                if n < 0:
                    continue
                for b in range(3):
                    if inter[n, b] and target[n, b] < target[r, a] - PEAK_GAP:
                        total += max(0.0, margin - float(logits[r, a] - logits[n, b]))
                        count += 1
    return total / max(count, 1)


def test_peak_loss_matches_naive_and_is_off_by_default():
    from bdf_warp import encode
    from bdf_warp.data import collate
    from bdf_warp.models.losses import LossConfig, peak_loss, vae_loss
    from bdf_warp.models.sparse import SparseStructure
    from bdf_warp.testing import load_bundled
    v, f = load_bundled("block_coin")
    b = collate([encode(torch.from_numpy(v), torch.from_numpy(f), resolution=24)])
    s = SparseStructure(b.coords, b.resolution, b.batch_size)
    table = s.neighbors(3)
    target, inter = b.features[:, 6:9], b.features[:, 3:6] > 0
    torch.manual_seed(0)
    logits = torch.randn(len(s), 3, dtype=torch.float64, requires_grad=True)
    got = peak_loss(logits, target, inter, table, margin=1.0)
    want = _peak_loss_naive(logits.detach(), target, inter, table, 1.0)
    assert abs(float(got.detach()) - want) < 1e-6 * want and want > 0        # the loss computes in fp32
    got.backward()                                  # the vertex edges are pushed up, competitors down
    vert = (target > 0.999) & inter
    assert float(logits.grad[vert].sum()) < 0
    mean = torch.zeros(4, 2)
    base = vae_loss(logits.detach(), mean, mean, target, inter, LossConfig())
    assert "peak" not in base                        # off by default: the paper's objective, unchanged
    on = vae_loss(logits.detach(), mean, mean, target, inter, LossConfig(lambda_peak=0.5), table=table)
    assert torch.allclose(on["loss"], base["loss"] + 0.5 * on["peak"])
    with pytest.raises(ValueError, match="neighbour table"):
        vae_loss(logits.detach(), mean, mean, target, inter, LossConfig(lambda_peak=0.5))


def test_decode_option_sets_stay_in_step():
    """The decode-batch tests write the model options out (they avoid importing the models); they must be
    the VAE's, and remesh's may differ from them only in the persistence it was measured with."""
    from bdf_warp.models.vae import MODEL_DECODE_OPTIONS, REMESH_DECODE_OPTIONS
    from tests.test_decode_batch import MODEL_OPTIONS
    assert MODEL_OPTIONS == MODEL_DECODE_OPTIONS
    assert {k: v for k, v in REMESH_DECODE_OPTIONS.items() if k != "persistence"} == \
        {k: v for k, v in MODEL_DECODE_OPTIONS.items() if k != "persistence"}


@pytest.mark.parametrize("name, params", [("vae_512", 2.65e6), ("vae_512_big", 10.56e6), ("vae_512_deepdec", 3.83e6),
                                          ("vae_512_deep3", 5.02e6)])
def test_shipped_512_configs_build_and_run(name, params):
    """The 512³ configs (the recipe and the capacity arm) build the model they describe and run a forward
    pass on a small grid on the CPU; the latent is 2^4 coarser (four stride-2 levels)."""
    from bdf_warp.models.vae import parameter_count
    cfg = load_config(name)
    vae = BDFVAE(VAEConfig.from_dict(cfg["model"]))
    assert abs(parameter_count(vae) - params) < 0.01e6
    x = SparseTensor.from_batch(collate(grids("cpu")))
    with torch.no_grad():
        out = vae(x, sample=False)
    assert out.logits.shape == (x.feats.shape[0], 3) and torch.isfinite(out.logits).all()
    assert out.latent.structure.resolution == 2
