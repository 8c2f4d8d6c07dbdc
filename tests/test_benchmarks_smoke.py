"""The benchmark suite's --quick smoke run (issue: CI executes it); timing is not asserted."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_suite_quick(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-m", "benchmarks", "--quick", "--devices", "cpu", "--out", str(tmp_path)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    suite = json.loads((tmp_path / "suite.json").read_text())
    assert suite["sweeps"]["faces"] and suite["sweeps"]["resolution"] and suite["train_view"]
    assert (tmp_path / "suite_encode.json").exists() and (tmp_path / "suite.md").exists()
    # the baselines ran on the same inputs and agree with the Warp kernels
    decode = json.loads((tmp_path / "decode_cpu.json").read_text())
    assert all(r["nms_seeds_equal"] for r in decode["rows"])
    sssp = json.loads((tmp_path / "sssp_cpu.json").read_text())
    for r in sssp["rows"]:
        assert r["devices"]["cpu"]["max_rel_dist_err"] < 1e-5
        if r["mode"] == "uniform":       # random weights: no exact ties
            assert r["devices"]["cpu"]["owners_equal_frac"] == 1.0


def test_recall_bound_counts_vertices_that_share_a_peak():
    import numpy as np
    from benchmarks.representable import representable_faces
    # two triangles far apart: every vertex has its own peak
    a = np.array([[0.1, 0.1, 0.13], [0.4, 0.12, 0.11], [0.2, 0.45, 0.17]], np.float32)
    b = a + np.float32(0.4)
    f = np.array([[0, 1, 2], [3, 4, 5]], np.int64)
    r = representable_faces(np.concatenate([a, b]), f, 64)
    assert r["shared"] == 0 and r["bound"] == 1.0
    # b a copy of a shifted by ~0.002 voxel (overlapping parts): each pair of copies marks one edge
    b = a + np.float32(1e-5)
    r = representable_faces(np.concatenate([a, b]), f, 64)
    assert r["shared"] >= 4 and r["faces_shared"] == 2 and r["bound"] == 0.0   # a near tie may split one pair


def test_why_missed_gives_every_missed_face_one_cause():
    import numpy as np
    import bdf_warp
    from bdf_warp import testing as T
    from bdf_warp._naive_decode import weld
    from benchmarks.why_missed import CAUSES, classify_missed
    v, f = T.load_bundled("spaceship_bob")
    v, f = weld(bdf_warp.normalize(v), f)
    v, f = v.astype(np.float32), f.astype(np.int64)
    r = classify_missed(v, f, 128)
    missed = sum(r[c] for c in CAUSES)
    n_unique = len({tuple(sorted(t)) for t in f.tolist()})
    assert missed == n_unique - round(r["recall"] * n_unique)
    assert missed > 0 and all(r[c] >= 0 for c in CAUSES)
    # on a noisy field the causes still add up, and the noise costs faces
    rn = classify_missed(v, f, 128, noise=0.05)
    missed_noisy = sum(rn[c] for c in CAUSES)
    assert missed_noisy == n_unique - round(rn["recall"] * n_unique) and missed_noisy > missed
    # the thin split partitions the same faces: resolved misses are the misses that are not thin
    resolved = n_unique - r["thin"]
    assert 0 <= r["thin_missed"] <= min(missed, r["thin"])
    assert missed - r["thin_missed"] == resolved - round(r["recall_resolved"] * resolved)
    # Bob's parts touch: some faces lie on another part, and they are counted within the faces
    assert 0 < r["coincident"] < n_unique and 0 <= r["coincident_missed"] <= min(missed, r["coincident"])
    assert 0.0 <= r["recall_neither"] <= 1.0


def test_oracle_partition_replaces_the_flood_owners():
    import numpy as np
    import bdf_warp
    from bdf_warp import testing as T
    from bdf_warp._naive_decode import weld
    from benchmarks.oracle_partition import oracle_decode
    v, f = T.load_bundled("spaceship_bob")
    v, f = weld(bdf_warp.normalize(v), f)
    r = oracle_decode(v.astype(np.float32), f.astype(np.int64), 128)
    # at 128^3 Bob's parts and thin faces make the flood differ from the exact partition
    assert 0.0 < r["relabelled"] < 0.5 and r["nodes"] > 0
    assert all(0.0 <= r[k] <= 1.0 for k in ("recall", "precision", "oracle_recall", "oracle_precision"))
    assert r["oracle_recall"] != r["recall"]


def test_ab_decode_times_both_option_sets(tmp_path):
    import json
    from benchmarks.ab_decode import main
    out = tmp_path / "ab.json"
    main(["--mesh", "fox", "--res", "32", "--repeats", "2", "--device", "cpu", "--b", '{"refit_min_samples": 0}',
          "--out", str(out)])
    row = json.loads(out.read_text())["rows"][0]
    assert row["b"] == {"refit_min_samples": 0} and row["a_median_s"] > 0 and row["b_median_s"] > 0
    assert row["ratio_median"] > 0


def test_min_altitudes_of_known_triangles():
    import numpy as np
    from bdf_warp.metrics import min_altitudes
    v = np.array([[0, 0, 0], [4, 0, 0], [0, 3, 0], [1, 0, 0], [2, 0, 0]], np.float32)
    alt = min_altitudes(v, np.array([[0, 1, 2], [0, 3, 4]]))
    assert np.allclose(alt, [12 / 5, 0.0])          # 3-4-5 triangle: altitude onto the hypotenuse; collinear


def test_encode_batch_benchmark_runs_and_checks_identity(tmp_path):
    """benchmarks.bench_encode_batch at a tiny size: it exits 0 only when the batch equals the loop."""
    from benchmarks import bench_encode_batch
    assert bench_encode_batch.main(["--device", "cpu", "--res", "32", "--batches", "2,3", "--meshes", "3",
                                    "--repeats", "1", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "encode_batch_cpu_32.json").read_text())["rows"]
    assert [r["batch"] for r in rows] == [2, 3] and all(r["identical"] for r in rows)
    assert all(r["batch_launches"] < r["loop_launches"] for r in rows)


def test_vae_decode_sweep_predicts_and_scores(tmp_path):
    """benchmarks.vae_decode_sweep on one bundled mesh at a small size with the shipped VAE."""
    from bdf_warp import assets
    from bdf_warp.meshpack import pack_meshes
    from benchmarks import vae_decode_sweep
    pack = tmp_path / "p.npz"
    pack_meshes([assets.path("fox")], pack)
    pred = tmp_path / "pred"
    assert vae_decode_sweep.main(["predict", "--pack", f"tune={pack}", "--res", "64", "--device", "cpu",
                                  "--out", str(pred)]) == 0
    assert vae_decode_sweep.main(["sweep", "--pred", str(pred), "--set", "tune", "--options",
                                  '{"persistence": 0.125}', "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "vae_decode_sweep_tune.json").read_text())["rows"]
    assert [r["options"] for r in rows] == [{}, {"persistence": 0.125}] and rows[0]["meshes"] == 1
    assert all(0.0 <= r["f@1v"] <= 1.0 for r in rows)


def test_model_eval_stops_at_a_mesh_boundary_on_its_time_limit(tmp_path, capsys):
    """model_eval's mesh loop under --time-limit (a fake clock: 1 s a mesh), then `model_eval vae` with
    the shipped VAE at 32^3 end to end: a limit already passed saves an empty bundle and says so; no
    limit generates every mesh."""
    import argparse
    from bdf_warp import assets
    from bdf_warp.meshpack import pack_meshes
    from benchmarks import model_eval
    from benchmarks.mesh_bundle import read_bundle
    pack = tmp_path / "p.npz"
    pack_meshes([assets.path(n) for n in ("flag", "fox", "block_coin")], pack)
    ticks = iter(range(100))
    args = argparse.Namespace(pack=[f"s={pack}"], time_limit=2.5)
    names = [name for _, _, _, name in model_eval._meshes(args, clock=lambda: next(ticks))]
    assert names == ["flag.ply", "fox.ply"]                  # from t0 = 0: 1 and 2 pass, 3 > 2.5 stops
    assert "1 of 3 meshes left out" in capsys.readouterr().err
    common = ["vae", "--checkpoint", "v=" + str(ROOT / "checkpoints" / "vae_512.safetensors"), "--pack", f"s={pack}",
              "--res", "32", "--device", "cpu"]
    assert model_eval.main(common + ["--time-limit", "1e-9", "--out", str(tmp_path / "cut.npz")]) == 0
    assert len(read_bundle(str(tmp_path / "cut.npz"))) == 0
    assert model_eval.main(common + ["--out", str(tmp_path / "all.npz")]) == 0
    assert sorted(read_bundle(str(tmp_path / "all.npz"))) == sorted(
        f"{v}/s/{n}.ply" for v in ("exact", "v") for n in ("flag", "fox", "block_coin"))
    # an extra decoding of the same round trips: rows v.p2, decoded with persistence 0.2 over the model options
    assert model_eval.main(common + ["--decode-options", 'p2={"persistence": 0.2}',
                                     "--out", str(tmp_path / "opts.npz")]) == 0
    got = read_bundle(str(tmp_path / "opts.npz"))
    assert sorted(got) == sorted(f"{v}/s/{n}.ply" for v in ("exact", "v", "v.p2") for n in ("flag", "fox", "block_coin"))
    for bad in ("p2", "a.b={}", 'p2=[1]', "p2={"):
        with pytest.raises(ValueError, match="--decode-options"):
            model_eval._decode_option_sets([bad])
    # remesh takes one JSON object (over REMESH_DECODE_OPTIONS)
    assert model_eval.build_parser().parse_args(["remesh", "--flow", "F", "--pack", "s=p", "--out", "o",
                                                 "--decode-options", '{"persistence": 0.2}']).decode_options == {"persistence": 0.2}
    got = model_eval.build_parser().parse_args(["remesh", "--flow", "F", "--pack", "s=p", "--out", "o", "--density-only",
                                                "--guidance", "4", "--shift", "3", "--raw"])
    assert got.density_only and got.guidance == 4.0 and got.shift == 3.0 and got.raw
    for bad in ("[1]", "{"):
        with pytest.raises(ValueError, match="--decode-options"):
            model_eval._json_object(bad)


def test_model_eval_refine_gives_what_remesh_gives(tmp_path):
    """`model_eval remesh --raw` keeps each output before and after remesh's refinement; `model_eval
    refine` of the unrefined outputs alone gives the same refined meshes (shipped models, 32^3, CPU)."""
    from bdf_warp import assets
    from bdf_warp.meshpack import pack_meshes
    from benchmarks import model_eval
    from benchmarks.mesh_bundle import MeshBundleWriter, read_bundle
    pack = tmp_path / "p.npz"
    pack_meshes([assets.path(n) for n in ("flag", "fox")], pack)
    common = ["--pack", f"s={pack}", "--res", "32", "--device", "cpu"]
    assert model_eval.main(["remesh", "--flow", str(ROOT / "checkpoints" / "flow_512.safetensors"), "--raw",
                            "--density-meshes", "0", "--steps", "2", "--out", str(tmp_path / "r.npz")] + common) == 0
    got = read_bundle(str(tmp_path / "r.npz"))
    assert sorted(got) == sorted(f"{v}/s/{n}.ply" for v in ("remesh", "remesh_raw") for n in ("flag", "fox"))
    w = MeshBundleWriter()
    for key, e in got.items():
        if key.startswith("remesh_raw/"):
            w.add(key.replace("remesh_raw/", "remesh/"), e["vertices"], e["triangles"], e["quads"], **e["info"])
    w.save(str(tmp_path / "raw.npz"))
    assert model_eval.main(["refine", "--bundle", str(tmp_path / "raw.npz"), "--out", str(tmp_path / "x.npz")]
                           + common) == 0
    def assert_same_meshes(bundle):
        assert sorted(bundle) == sorted(got)
        for key, e in got.items():
            for part in ("vertices", "triangles", "quads"):
                assert np.array_equal(bundle[key][part], e[part]), (key, part)
    again = read_bundle(str(tmp_path / "x.npz"))
    assert_same_meshes(again)
    assert again["remesh/s/fox.ply"]["info"]["refine"]["moved_vertices"] >= 0
    # --again refines the --raw run's refined entries anew from its _raw ones: the same meshes again
    assert model_eval.main(["refine", "--again", "--bundle", str(tmp_path / "r.npz"), "--out", str(tmp_path / "y.npz")]
                           + common) == 0
    assert_same_meshes(read_bundle(str(tmp_path / "y.npz")))


def test_conv_kernel_bench_table_matches_the_kernel_maps():
    """bench_conv_kernels builds its neighbour table in torch (no Warp on the GPU image); it must
    be the kernel maps' table, tap order included (the input gradient relies on o <-> 26 - o)."""
    import torch
    from benchmarks.bench_conv_kernels import neighbor_table
    from bdf_warp.models.sparse import SparseStructure
    g = torch.Generator().manual_seed(0)
    rows = []
    for b in range(2):
        ijk = torch.nonzero(torch.rand((10, 10, 10), generator=g) < 0.3)
        rows.append(torch.cat([torch.full((len(ijk), 1), b), ijk], 1))
    coords = torch.cat(rows).int()
    s = SparseStructure(coords, 10, 2)
    assert torch.equal(neighbor_table(coords, 10), s.neighbors(3))


def test_profile_train_loop_runs_a_tiny_config(tmp_path):
    from benchmarks.profile_train_loop import main
    from bdf_warp.meshpack import pack_meshes
    assets = ROOT / "bdf_warp" / "assets"
    pack = tmp_path / "p.npz"
    pack_meshes([str(assets / n) for n in ("fox.ply", "block_coin.ply", "flag.ply")], pack)
    out = tmp_path / "loop.json"
    assert main(["--config", "vae_tiny", "--train-pack", str(pack), "--max-voxels", "20000", "--set",
                 "data.resolution=32", "--warmup", "1", "--steps", "2", "--profile-steps", "1", "--device", "cpu",
                 "--out-json", str(out), "--out-md", str(tmp_path / "loop.md")]) == 0
    r = json.loads(out.read_text())["rows"][0]
    assert r["steps"] == 2 and r["voxels_per_step"] > 0 and r["host"]


def test_vae_ablation_table_reads_run_logs(tmp_path):
    from benchmarks.vae_ablation_table import main
    from bdf_warp.models.training import load_config
    cfg = load_config("vae_512")
    for name, lp, f1 in (("a", 10.0, 0.30), ("b", 30.0, 0.35)):
        c = json.loads(json.dumps(cfg))
        c["loss"]["lambda_point"] = lp
        d = tmp_path / name
        d.mkdir()
        lines = [{"kind": "start", "step": 100, "config": c, "parameters": 5},
                 {"kind": "train", "step": 120, "time": 30.0, "voxels_per_s": 2e6},
                 {"kind": "val", "step": 120, "val_field": 0.6, "val_f@0.5v": f1 - 0.05, "val_f@1v": f1}]
        (d / "log.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    out = tmp_path / "t.md"
    assert main([str(tmp_path / "a"), str(tmp_path / "b"), "--card", "test", "--out", str(out)]) == 0
    text = out.read_text()
    assert "| a | (base) |" in text and "`loss.lambda_point=30.0`" in text and "| 0.350 |" in text
    assert "100–120 | 0.5 | 2.0M" in text


def test_host_read_sites_account_for_every_host_read():
    """host_read_sites puts each of a decode's host reads on a decoder call site: its total is counted()'s,
    and no read is left unplaced or on the read helper itself."""
    import torch
    import bdf_warp
    from bdf_warp.testing import load_bundled
    from benchmarks.common import counted, host_read_sites
    v, f = load_bundled("fox")
    grid = bdf_warp.encode(torch.from_numpy(bdf_warp.normalize(v)), torch.from_numpy(f), resolution=48,
                           aabb=[[-0.5] * 3, [0.5] * 3])
    sites = host_read_sites(lambda: bdf_warp.decode(grid))
    assert sum(sites.values()) == counted(lambda: bdf_warp.decode(grid))["host_reads"] > 0
    assert "elsewhere" not in sites and not any(k.startswith(("primitives.py", "sparse_hash.py")) for k in sites)
    assert list(sites.values()) == sorted(sites.values(), reverse=True)


def test_decode_stage_profile_reads_meshes_from_a_pack(tmp_path):
    """decode_stage_profile --pack takes the named meshes from a pack and the bundled assets, skips the rest,
    and refuses --kernels off CUDA."""
    from bdf_warp import assets
    from bdf_warp.meshpack import pack_meshes
    from benchmarks import decode_stage_profile
    pack = tmp_path / "p.npz"
    pack_meshes([assets.path("flag")], pack, names=["flag.glb"])
    assert decode_stage_profile.main(["--pack", str(pack), "--meshes", "flag.glb", "assets/fox", "absent.glb",
                                      "--res", "32", "--device", "cpu", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "decode_stage_profile_cpu.json").read_text())["rows"]
    assert [r["mesh"] for r in rows] == ["flag.glb", "assets/fox"]
    assert all(r["host_reads"] == sum(r["host_read_sites"].values()) > 0 for r in rows)
    with pytest.raises(ValueError, match="--kernels"):
        decode_stage_profile.main(["--kernels", "5", "--device", "cpu", "--out", str(tmp_path)])


def test_remesh_candidates_keeps_what_remesh_would(tmp_path):
    """benchmarks.remesh_candidates on two seeds' runs (shipped models, 32^3, CPU): for each mesh it keeps
    the seed remesh(candidates=2) keeps, and its means are the kept rows' means."""
    from bdf_warp import assets
    from bdf_warp.meshpack import pack_meshes
    from benchmarks import model_eval, remesh_candidates
    pack = tmp_path / "p.npz"
    pack_meshes([assets.path(n) for n in ("flag", "fox")], pack)
    common = ["--pack", f"s={pack}", "--res", "32"]
    flow = str(ROOT / "checkpoints" / "flow_512.safetensors")
    for seed in (0, 1):
        assert model_eval.main(["remesh", "--flow", flow, "--density-meshes", "0", "--steps", "2", "--seed", str(seed),
                                "--device", "cpu", "--out", str(tmp_path / f"r{seed}.npz")] + common) == 0
        assert model_eval.main(["score", "--bundle", str(tmp_path / f"r{seed}.npz"), "--out", str(tmp_path / f"s{seed}.md")]
                               + common) == 0
    assert model_eval.main(["remesh", "--flow", flow, "--density-meshes", "0", "--steps", "2", "--candidates", "2",
                            "--device", "cpu", "--out", str(tmp_path / "both.npz")] + common) == 0
    assert remesh_candidates.main(["--pack", f"s={pack}", "--bundle", str(tmp_path / "r0.npz"), str(tmp_path / "r1.npz"),
                                   "--score", str(tmp_path / "s0.json"), str(tmp_path / "s1.json"), "--res", "32",
                                   "--out", str(tmp_path / "c.json")]) == 0
    from benchmarks.mesh_bundle import read_bundle
    got = json.load(open(tmp_path / "c.json"))
    both = read_bundle(str(tmp_path / "both.npz"))
    assert got["meshes"] == 2
    for r in got["rows"]:
        assert both[f"remesh/s/{r['mesh']}"]["info"]["seed"] == r["kept"]
    assert got["means"]["hd"]["kept"] == pytest.approx(np.mean([r["hd"][r["kept"]] for r in got["rows"]]))
