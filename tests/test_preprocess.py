"""Preprocessing at scale: outputs, manifest, failures, resume, atomic writes, CLI, torchrun."""
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import bdf_warp
from bdf_warp import preprocess as P
from bdf_warp.assets import BUNDLED
from bdf_warp.assets import path as asset_path

RES = 32
GOOD = sorted(BUNDLED.values())             # the four bundled .ply files
BAD = {"broken.glb": "unreadable", "empty.stl": "empty", "nan.obj": "non-finite"}
FINAL_FILE = re.compile(r"^r\d+/[0-9a-f]{2}/[0-9a-f]{16}\.npz$")


def make_sources(root: Path) -> Path:
    """A folder with the bundled meshes (one in a subfolder), a broken, an empty and a NaN file."""
    src = root / "src"
    (src / "sub").mkdir(parents=True)
    for i, name in enumerate(GOOD):
        shutil.copy(os.path.join(os.path.dirname(asset_path("fox")), name), src / ("sub" if i == 0 else "") / name)
    (src / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00" + bytes(range(256)) * 4)
    (src / "empty.stl").write_bytes(b"")
    (src / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    (src / "README.txt").write_text("not a mesh")
    (src / ".hidden").mkdir()
    shutil.copy(os.path.join(os.path.dirname(asset_path("fox")), GOOD[0]), src / ".hidden" / "skipped.ply")
    return src


def out_files(out: Path) -> list[str]:
    return sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())


def check_clean(out: Path) -> None:
    """Only final files: no temp files, no scratch or per-rank folders."""
    for rel in out_files(out):
        assert rel in (P.MANIFEST, P.FAILURES, P.SUMMARY) or FINAL_FILE.match(rel), f"leftover file {rel}"
    assert not (out / P._TMP_DIR).exists() and not (out / P._RUN_DIR).exists()


def keys() -> list[str]:
    return sorted(["sub/" + GOOD[0]] + GOOD[1:] + list(BAD))


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    return make_sources(tmp_path_factory.mktemp("pp"))


def test_discover(src, tmp_path):
    assets = P.discover(src)
    assert [a.key for a in assets] == keys()            # sorted, recursive, hidden folders skipped
    assert all(os.path.isabs(a.path) for a in assets)
    a = assets[0]
    assert a.item_id(512) == f"{a.asset_id}-r512" and len(a.asset_id) == 16
    assert a.relpath(64) == f"r64/{a.asset_id[:2]}/{a.asset_id}.npz"
    # a file given directly is keyed by its name
    assert [x.key for x in P.discover([src / "sub" / GOOD[0]])] == [GOOD[0]]
    with pytest.raises(ValueError, match="no such file"):
        P.discover(tmp_path / "missing")
    with pytest.raises(ValueError, match="unsupported format"):
        P.discover(src / "README.txt")
    (tmp_path / "none").mkdir()
    with pytest.raises(ValueError, match="no mesh files"):
        P.discover(tmp_path / "none")
    assert len(P.discover([src / "sub", src / "sub" / GOOD[0]])) == 1      # the same file twice
    (tmp_path / "x").mkdir()
    shutil.copy(src / "sub" / GOOD[0], tmp_path / "x" / GOOD[0])
    with pytest.raises(ValueError, match="asset key"):
        P.discover([src / "sub", tmp_path / "x" / GOOD[0]])
    with pytest.raises(TypeError):
        P.discover(3)
    with pytest.raises(ValueError, match="empty"):
        P.discover([])


def test_bad_arguments(src, tmp_path):
    with pytest.raises(TypeError, match="resolutions"):
        P.preprocess(src, tmp_path / "o", "512")
    with pytest.raises(ValueError, match="outside"):
        P.preprocess(src, tmp_path / "o", [1])
    with pytest.raises(ValueError, match="empty"):
        P.preprocess(src, tmp_path / "o", [])
    with pytest.raises(ValueError, match="workers"):
        P.preprocess(src, tmp_path / "o", RES, workers=0)
    with pytest.raises(TypeError, match="workers"):
        P.preprocess(src, tmp_path / "o", RES, workers=1.5)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a folder"):
        P.preprocess(src, tmp_path / "file", RES)
    with pytest.raises(ValueError, match="method"):
        P.preprocess(src, tmp_path / "o", RES, method="magic")
    with pytest.raises(ValueError, match="device"):
        P.preprocess(src, tmp_path / "o", RES, device="mps")
    assert not (tmp_path / "o").exists()                 # nothing written before validation passed


def test_preprocess_folder(src, tmp_path, device, capsys):
    out = tmp_path / "out"
    s = P.preprocess(src, out, [RES], device=device, workers=2, progress=True)
    assert (s["ok"], s["failed"], s["skipped"]) == (len(GOOD), len(BAD), 0)
    assert s["assets"] == len(GOOD) + len(BAD) and s["processed_assets"] == s["assets"]
    assert s["meshes_per_second"] > 0 and torch.device(s["device"]).type == torch.device(device).type
    assert set(s["stage_seconds"]) == {"load", "encode", "write"}
    err = capsys.readouterr().err
    assert f"{s['assets']}/{s['assets']}" in err and "ETA" in err and "mesh/s" in err
    assert json.loads((out / P.SUMMARY).read_text())["ok"] == len(GOOD)
    check_clean(out)

    # manifest: one line per asset and resolution, sorted by asset
    manifest = P.read_manifest(str(out / P.MANIFEST))
    assert [r["asset"] for r in manifest] == keys()
    assets = {a.key: a for a in P.discover(src)}
    for r in manifest:
        a = assets[r["asset"]]
        assert r["id"] == a.item_id(RES) and r["resolution"] == RES and r["source"] == a.path
        if r["asset"] in BAD:
            assert r["status"] == "failed" and r["stage"] == "load"
            assert r["reason"].startswith(BAD[r["asset"]]), r["reason"]
            continue
        assert r["status"] == "ok" and r["file"] == a.relpath(RES)
        assert r["seconds"] > 0 and r["load_seconds"] >= 0
        # the file holds exactly what encode gives for the welded, normalised mesh
        v, f = P.load_mesh(a.path)
        assert r["faces"] == len(f) and r["vertices"] == len(v)
        ref = bdf_warp.encode(torch.from_numpy(bdf_warp.normalize(v)).to(device), torch.from_numpy(f).to(device),
                              resolution=RES, aabb=[[-0.5] * 3, [0.5] * 3])
        g = bdf_warp.BDFGrid.load(out / r["file"])
        assert r["voxels"] == len(g) == len(ref)
        for name in ("coords", "dual", "intersected", "bdf", "split"):
            assert torch.equal(getattr(g, name), getattr(ref, name).cpu()), name
        assert g.report["voxels"] == len(g) and g.report["faces"] == len(f)
        assert torch.equal(g.aabb, torch.tensor([[-0.5] * 3, [0.5] * 3]))
        with np.load(out / r["file"]) as z:
            assert str(z["asset"]) == r["asset"] and int(z["source_faces"]) == len(f)
            centre, scale = z["norm_centre"], float(z["norm_scale"])
        assert centre.dtype == np.float32 and centre.shape == (3,)
        np.testing.assert_allclose((v - centre) * scale, bdf_warp.normalize(v), atol=1e-6)
    failures = P.read_manifest(str(out / P.FAILURES))
    assert sorted(x["asset"] for x in failures) == sorted(BAD)
    assert all(x["reason"] and x["stage"] == "load" for x in failures)
    # a mesh given as a file, with two resolutions: the same grid bytes as from the folder
    single = tmp_path / "single"
    name = GOOD[2]
    P.preprocess(src / name, single, [RES, 40], device=device, progress=False)
    rel = assets[name].relpath(RES)
    assert (single / rel).read_bytes() == (out / rel).read_bytes()
    assert (single / assets[name].relpath(40)).exists()


def test_resume_skip_and_retry(src, tmp_path):
    out = tmp_path / "out"
    first = P.preprocess(src, out, RES, device="cpu", progress=False)
    assert first["ok"] == len(GOOD)
    grids = {rel: (out / rel).stat().st_mtime_ns for rel in out_files(out) if rel.endswith(".npz")}
    manifest = (out / P.MANIFEST).read_text()

    again = P.preprocess(src, out, RES, device="cpu", progress=False)     # finished: skipped, failed: retried
    assert (again["ok"], again["skipped"], again["failed"]) == (0, len(GOOD), len(BAD))
    assert again["processed_assets"] == len(BAD)
    assert {rel: (out / rel).stat().st_mtime_ns for rel in grids} == grids   # not rewritten
    after = P.read_manifest(str(out / P.MANIFEST))
    assert len(after) == len(GOOD) + len(BAD)
    assert [r for r in after if r["status"] == "ok"] == [json.loads(x) for x in manifest.splitlines()
                                                         if json.loads(x)["status"] == "ok"]

    kept = P.preprocess(src, out, RES, device="cpu", progress=False, retry_failed=False)
    assert (kept["ok"], kept["skipped"], kept["failed"]) == (0, len(GOOD) + len(BAD), 0)
    assert kept["processed_assets"] == 0

    # a lost grid file is encoded again; a lost manifest is rebuilt from the files
    victim = sorted(grids)[0]
    (out / victim).unlink()
    (out / P.MANIFEST).unlink()
    third = P.preprocess(src, out, RES, device="cpu", progress=False)
    assert (third["ok"], third["skipped"]) == (1, len(GOOD) - 1)
    rebuilt = {r["file"]: r for r in P.read_manifest(str(out / P.MANIFEST)) if r["status"] == "ok"}
    assert sorted(rebuilt) == sorted(grids)
    assert all(r["voxels"] > 0 and r["faces"] > 0 for r in rebuilt.values())

    # another resolution: only the new grids are encoded, the manifest holds both
    fourth = P.preprocess(src, out, [RES, 40], device="cpu", progress=False)
    # (seen once, under load, not reproduced: ok 3 here; the failures file says which stage)
    assert (fourth["ok"], fourth["skipped"]) == (len(GOOD), len(GOOD)), (out / P.FAILURES).read_text()
    res = [r["resolution"] for r in P.read_manifest(str(out / P.MANIFEST)) if r["status"] == "ok"]
    assert sorted(res) == [RES] * len(GOOD) + [40] * len(GOOD)

    over = P.preprocess(src, out, RES, device="cpu", progress=False, overwrite=True)
    assert (over["ok"], over["skipped"]) == (len(GOOD), 0)
    check_clean(out)


def test_failures_do_not_stop_the_run(src, tmp_path, monkeypatch):
    # too large for memory: InsufficientMemoryError is recorded per mesh
    monkeypatch.setattr(bdf_warp.encoder, "available_bytes", lambda device: 0)
    out = tmp_path / "big"
    s = P.preprocess(src, out, RES, device="cpu", progress=False)
    assert (s["ok"], s["failed"]) == (0, len(GOOD) + len(BAD))
    reasons = {r["asset"]: r for r in P.read_manifest(str(out / P.FAILURES))}
    for name in GOOD[1:]:
        assert reasons[name]["stage"] == "encode" and reasons[name]["reason"].startswith("too large")
        assert "GiB" in reasons[name]["reason"]
    check_clean(out)
    monkeypatch.undo()

    # a write that breaks half way leaves neither a partial file nor a temp file behind
    real = bdf_warp.grid.write_npz_members

    def broken_write(z, arrays, compress_level=1):
        z.fp.write(b"PK\x03\x04 half a file")
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(bdf_warp.grid, "write_npz_members", broken_write)
    out = tmp_path / "diskfull"
    s = P.preprocess(src, out, RES, device="cpu", progress=False)
    assert (s["ok"], s["failed"]) == (0, len(GOOD) + len(BAD))
    writes = [r for r in P.read_manifest(str(out / P.FAILURES)) if r["stage"] == "write"]
    assert len(writes) == len(GOOD) and all("disk full" in r["reason"] for r in writes)
    assert not [f for f in out_files(out) if f.endswith(".npz")]
    check_clean(out)
    monkeypatch.setattr(bdf_warp.grid, "write_npz_members", real)
    s = P.preprocess(src, out, RES, device="cpu", progress=False)      # and a re-run recovers
    assert s["ok"] == len(GOOD)


def test_cli(src, tmp_path, capsys):
    from bdf_warp import cli
    out = tmp_path / "cli"
    assert cli.main(["preprocess", str(src), "-o", str(out), "--res", str(RES), "--device", "cpu",
                     "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert f"{len(GOOD)} ok, {len(BAD)} failed, 0 skipped" in printed and "meshes/s" in printed
    assert cli.main(["preprocess", str(src), "-o", str(out), "--res", str(RES), "--device", "cpu",
                     "--no-progress", "--strict"]) == 1
    assert cli.main(["preprocess", str(tmp_path / "missing"), "-o", str(out), "--no-progress"]) == 2
    with pytest.raises(SystemExit) as e:
        cli.main(["preprocess", "--help"])
    assert e.value.code == 0
    helptext = capsys.readouterr().out
    assert "--res" in helptext and "manifest.jsonl" in helptext and "torchrun" in helptext


def _grid_bytes(out: Path) -> dict:
    return {rel: (out / rel).read_bytes() for rel in out_files(out) if rel.endswith(".npz")}


def _stable(records: list) -> list:
    drop = {"seconds", "load_seconds", "encode_seconds", "write_seconds"}
    return [{k: v for k, v in r.items() if k not in drop} for r in records]


def test_torchrun_two_ranks_match_single_process(src, tmp_path):
    """``torchrun --nproc-per-node 2`` (gloo, CPU): the union of the ranks' outputs equals the
    single-process output byte for byte, and rank 0 merged one manifest."""
    single, multi = tmp_path / "single", tmp_path / "multi"
    P.preprocess(src, single, [RES, 40], device="cpu", progress=False)
    env = dict(os.environ)
    env.pop("RANK", None), env.pop("WORLD_SIZE", None), env.pop("LOCAL_RANK", None)
    env.setdefault("WARP_CACHE_PATH", str(Path(__file__).resolve().parents[1] / ".warp_cache"))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "bdf_warp.cli", "preprocess", str(src), "-o", str(multi), "--res", str(RES), "40",
           "--device", "cpu", "--no-progress"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.count("bdf-warp preprocess:") == 1 and "x 2 rank(s)" in proc.stdout
    a, b = _grid_bytes(single), _grid_bytes(multi)
    assert sorted(a) == sorted(b) and len(a) == 2 * len(GOOD)
    assert all(a[k] == b[k] for k in a), [k for k in a if a[k] != b[k]]
    m1 = P.read_manifest(str(single / P.MANIFEST))
    m2 = P.read_manifest(str(multi / P.MANIFEST))
    assert _stable(m1) == _stable(m2)
    assert _stable(P.read_manifest(str(single / P.FAILURES))) == _stable(P.read_manifest(str(multi / P.FAILURES)))
    s = json.loads((multi / P.SUMMARY).read_text())
    assert s["world_size"] == 2 and (s["ok"], s["failed"]) == (2 * len(GOOD), 2 * len(BAD))
    check_clean(multi)


def test_an_interpreter_fault_while_parsing_is_retried(monkeypatch):
    """A SystemError from trimesh is CPython's (its AST constructor was not thread-safe, and two
    loader threads once failed a good PLY that way): the load is retried, not recorded as an
    unreadable file. A real parse error still is."""
    import trimesh
    from bdf_warp import io
    real = trimesh.load
    calls = []

    def flaky(*a, **k):
        calls.append(1)
        if len(calls) == 1:
            raise SystemError("AST constructor recursion depth mismatch (before=51, after=53)")
        return real(*a, **k)

    monkeypatch.setattr(trimesh, "load", flaky)
    v, f = io.read_welded(str(asset_path("flag")))
    assert len(calls) == 2 and len(f) > 0

    def always(*a, **k):
        raise SystemError("still broken")

    monkeypatch.setattr(trimesh, "load", always)
    with pytest.raises(io.LoadError, match="unreadable.*SystemError"):
        io.read_welded(str(asset_path("flag")))
