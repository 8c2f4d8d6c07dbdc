"""The bdf-warp command line: demo, encode/decode, eval, render, and its error exits."""
import json
import os
import shutil

import numpy as np
import pytest

from bdf_warp import assets, cli


def png_is_not_blank(path):
    from PIL import Image   # pillow comes with pyvista
    img = np.asarray(Image.open(path).convert("RGB")).astype(np.float32)
    return img.std() > 5.0 and (img.reshape(-1, 3) != img.reshape(-1, 3)[0]).any(axis=1).mean() > 0.05


def test_demo_writes_mesh_and_picture(tmp_path, capsys):
    assert cli.main(["demo", "--mesh", "flag", "--res", "48", "--device", "cpu", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "face_recall" in out and "f@1v" in out
    assert (tmp_path / "flag_decoded.glb").stat().st_size > 0
    assert png_is_not_blank(tmp_path / "flag_roundtrip.png")


def test_encode_decode_roundtrip_files(tmp_path):
    grid = tmp_path / "g.npz"
    assert cli.main(["encode", assets.path("block_coin"), "-o", str(grid), "--res", "48", "--device", "cpu"]) == 0
    assert cli.main(["decode", str(grid), "-o", str(tmp_path / "m.obj"), "--device", "cpu"]) == 0
    assert cli.main(["decode", str(grid), "-o", str(tmp_path / "dc.ply"), "--dc", "--device", "cpu"]) == 0
    assert (tmp_path / "m.obj").stat().st_size > 0 and (tmp_path / "dc.ply").stat().st_size > 0
    assert cli.main(["render", str(grid), "-o", str(tmp_path / "g.png"), "--device", "cpu"]) == 0
    assert png_is_not_blank(tmp_path / "g.png")


def test_eval_folder_with_a_broken_file(tmp_path, capsys):
    src = tmp_path / "meshes"
    src.mkdir()
    shutil.copy(assets.path("flag"), src / "flag.ply")
    (src / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\nthis is not obj\n")
    out = tmp_path / "report.md"
    code = cli.main(["eval", str(src), "--res", "40", "--noise", "0", "0.05", "--baseline", "decimate",
                     "--points", "2000", "--device", "cpu", "--out", str(out)])
    assert code == 0
    data = json.loads(out.with_suffix(".json").read_text())
    rows = data["rows"]
    assert len(rows) == 4
    broken = [r for r in rows if os.path.basename(r["mesh"]) == "broken.obj"]
    assert len(broken) == 2 and all("error" in r for r in broken)
    good = [r for r in rows if os.path.basename(r["mesh"]) == "flag.ply"]
    assert all("face_recall" in r and "dec_cd" in r for r in good)
    assert out.with_suffix(".csv").exists() and "Summary" in out.read_text()
    printed = capsys.readouterr().out        # one line per row on stdout too, errors named
    assert printed.count("flag.ply resolution=40") == 2 and printed.count("broken.obj res=40") == 2


@pytest.mark.parametrize("argv", [
    ["encode", "/no/such/mesh.obj", "-o", "x.npz"],
    ["encode", __file__, "-o", "x.npz"],                   # unsupported input format
    ["decode", "/no/such/grid.npz", "-o", "x.obj"],
    ["roundtrip", "/no/such/mesh.obj"],
])
def test_usage_errors_exit_2(argv, capsys):
    assert cli.main(argv) == 2
    assert "error" in capsys.readouterr().err


def test_unsupported_output_and_unwritable(tmp_path, capsys):
    assert cli.main(["encode", assets.path("flag"), "-o", str(tmp_path / "g.txt")]) == 2
    locked = tmp_path / "locked"
    locked.mkdir()
    os.chmod(locked, 0o500)
    try:
        if os.access(locked, os.W_OK):     # root ignores permissions: nothing to check
            pytest.skip("running as root: directories are always writable")
        assert cli.main(["encode", assets.path("flag"), "-o", str(locked / "g.npz")]) == 2
    finally:
        os.chmod(locked, 0o700)


def test_bad_mesh_exits_1(tmp_path, capsys):
    bad = tmp_path / "empty.obj"
    bad.write_text("# nothing\n")
    assert cli.main(["encode", str(bad), "-o", str(tmp_path / "g.npz")]) == 1
    assert "failed" in capsys.readouterr().err


def test_help_on_every_command(capsys):
    for cmd in ("demo", "encode", "decode", "roundtrip", "eval", "render"):
        with pytest.raises(SystemExit) as e:
            cli.main([cmd, "--help"])
        assert e.value.code == 0


def test_bench_forwards_to_the_suite(tmp_path):
    assert cli.main(["bench", "--quick", "--sections", "train", "--devices", "cpu", "--out", str(tmp_path)]) == 0
    suite = json.loads((tmp_path / "suite.json").read_text())
    assert suite["quick"] and suite["train_view"][0]["meshes_per_s"] > 0


def test_pack_selects_by_split_category_and_every(tmp_path):
    """bdf-warp pack over an INDEX.tsv: --split, --category and --every pick the rows in order."""
    from bdf_warp.meshpack import MeshPack
    names = ["fox", "block_coin", "flag", "spaceship_bob"]
    for n in names:
        shutil.copy(assets.path(n), tmp_path / os.path.basename(assets.path(n)))
    rows = ["file\tfaces\tcategory\tsplit"]
    for i, n in enumerate(names):
        rows.append(f"{os.path.basename(assets.path(n))}\t100\t{'low' if i % 2 == 0 else 'high'}\t"
                    f"{'val' if i < 3 else 'train'}")
    (tmp_path / "INDEX.tsv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "p.npz"
    assert cli.main(["pack", str(tmp_path / "INDEX.tsv"), "--split", "val", "--every", "2", "-o", str(out)]) == 0
    assert MeshPack(out).names == [os.path.basename(assets.path(n)) for n in ("fox", "flag")]
    assert cli.main(["pack", str(tmp_path / "INDEX.tsv"), "--category", "high", "-o", str(out)]) == 0
    assert MeshPack(out).names == [os.path.basename(assets.path(n)) for n in ("block_coin", "spaceship_bob")]
    assert cli.main(["pack", str(tmp_path / "INDEX.tsv"), "--every", "2", "--limit", "1", "-o", str(out)]) == 0
    assert MeshPack(out).names == [os.path.basename(assets.path("fox"))]
    assert cli.main(["pack", str(tmp_path / "INDEX.tsv"), "--every", "0", "-o", str(out)]) == 2
