"""Every ``bdf-warp`` command in the README's code blocks, run through the entry point as written.

The commands are read from README.md itself, so the two cannot drift apart: a command added to
the README runs here; a subcommand that no test knows fails ``test_every_documented_command_is_known``.
Each command runs as the README writes it, in a scratch folder that holds the files it names
(small meshes, packs and a corpus index made from the bundled meshes), with the substitutions of
:data:`TINY` that keep CI small: tiny configs, small grids, a few steps, the CPU. Those are the
only changes; each is listed below.
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "bdf_warp" / "assets"

#: The subcommands the README must document (the issue's list, plus preprocess).
DOCUMENTED = ["demo", "encode", "decode", "roundtrip", "eval", "render", "preprocess", "pack", "train-vae",
              "train-flow", "vae-roundtrip", "remesh", "plot-log"]

#: Per subcommand: options replaced (or added) for CI, and flags appended.
TINY = {
    "demo": ({"--res": "32"}, []),
    "encode": ({"--res": "32"}, []),
    "roundtrip": ({"--res": "32", "--texture": "64"}, []),
    "render": ({"--res": "32", "--texture": "64"}, []),
    "eval": ({"--res": "24"}, []),
    "preprocess": ({"--res": "24"}, ["--no-progress"]),
    "train-vae": ({"--config": "vae_tiny", "--steps": "2"}, ["--no-progress"]),
    "train-flow": ({"--config": "flow_tiny", "--steps": "2"}, ["--no-progress"]),
    "vae-roundtrip": ({"--res": "32"}, []),
    "remesh": ({"--res": "32", "--steps": "2"}, []),
}
#: Subcommands that take --device (all run on the CPU here).
DEVICE = {"demo", "encode", "decode", "roundtrip", "render", "eval", "preprocess", "train-vae", "train-flow",
          "vae-roundtrip", "remesh"}


def readme_commands() -> list[list[str]]:
    """The ``bdf-warp`` lines of the README's bash blocks, shell variables expanded, comments dropped."""
    text = (ROOT / "README.md").read_text()
    out = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        env = {}
        for line in block.splitlines():
            line = line.split("#", 1)[0].strip()
            m = re.fullmatch(r"(\w+)=(\S+)", line)
            if m:
                env[m.group(1)] = m.group(2)
                continue
            if line.startswith("bdf-warp "):
                for k, v in env.items():
                    line = line.replace(f"${k}", v)
                out.append(shlex.split(line)[1:])
    return out


def tiny(argv: list[str], flow_shipped: bool) -> list[str]:
    """The README command with :data:`TINY`'s substitutions (and --device cpu)."""
    sub = argv[0]
    repl, extra = TINY.get(sub, ({}, []))
    argv = list(argv)
    for opt, val in repl.items():
        if opt in argv:
            argv[argv.index(opt) + 1] = val
        elif opt in ("--config", "--steps") or (opt == "--res" and sub not in ("roundtrip", "render")) \
                or (opt == "--texture" and "--materials" in argv):
            argv += [opt, val]
    if sub in DEVICE and "--device" not in argv:
        argv += ["--device", "cpu"]
    if sub == "remesh" and not flow_shipped:
        # until checkpoints/flow_512.safetensors ships: the tiny run's checkpoints (train-flow above)
        argv += ["--vae", "runs/vae/release.safetensors", "--flow", "runs/flow/release.safetensors"]
    return argv + extra


def _textured_glb(path: Path) -> None:
    import numpy as np
    import trimesh
    from PIL import Image
    box = trimesh.creation.box(extents=(1.0, 0.8, 0.6))
    box.apply_transform(trimesh.transformations.euler_matrix(0.3, 0.5, 0.7))
    v = box.vertices[box.faces].reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    uv = np.random.default_rng(0).random((len(v), 2))
    tm = trimesh.Trimesh(v, f, process=False)
    tex = (np.random.default_rng(1).random((16, 16, 4)) * 255).astype(np.uint8)
    tm.visual = trimesh.visual.TextureVisuals(uv=uv, material=trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(tex, "RGBA"), metallicFactor=0.2))
    tm.export(path)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A scratch folder holding every file the README's commands name."""
    from bdf_warp.meshpack import pack_meshes
    w = tmp_path_factory.mktemp("readme") / "work"
    (w / "bdf_warp").mkdir(parents=True)
    shutil.copytree(ASSETS, w / "bdf_warp" / "assets")
    shutil.copy(ASSETS / "fox.ply", w / "scan.ply")
    (w / "meshes").mkdir()
    shutil.copy(ASSETS / "block_coin.ply", w / "meshes" / "block_coin.ply")
    _textured_glb(w / "asset.glb")
    corpus = w.parent / "shared" / "corpus" / "quaternius"
    corpus.mkdir(parents=True)
    rows = ["file\tfaces\tsplit"]
    for name, split in (("fox", "train"), ("block_coin", "train"), ("flag", "val")):
        shutil.copy(ASSETS / f"{name}.ply", corpus / f"{name}.ply")
        rows.append(f"{name}.ply\t100\t{split}")
    (corpus / "INDEX.tsv").write_text("\n".join(rows) + "\n")
    pack_meshes([str(ASSETS / "fox.ply"), str(ASSETS / "block_coin.ply")], str(w / "train.npz"))
    pack_meshes([str(ASSETS / "flag.ply")], str(w / "val.npz"))
    return w


def _outputs(argv: list[str]) -> list[str]:
    """The files a command says it writes (-o/--output/--png/--out)."""
    out = []
    for opt in ("-o", "--output", "--png", "--out"):
        if opt in argv:
            out.append(argv[argv.index(opt) + 1])
    return out


def test_every_documented_command_is_known():
    subs = [c[0] for c in readme_commands()]
    missing = [s for s in DOCUMENTED if s not in subs]
    assert not missing, f"the README's code blocks do not show {missing}"
    unknown = sorted(set(subs) - set(DOCUMENTED))
    assert not unknown, f"README commands {unknown} are not in DOCUMENTED (add them, and to TINY if heavy)"


def entry_point() -> list[str]:
    """The installed ``bdf-warp`` console script (else the module it runs)."""
    exe = Path(sys.executable).parent / "bdf-warp"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "bdf_warp.models.cli"]


def test_readme_commands_run_as_written(workdir):
    """Each README command, in README order, as its own ``bdf-warp`` process: exits 0 and writes
    the files it names."""
    flow_shipped = (ROOT / "checkpoints" / "flow_512.safetensors").exists()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    ran = []
    for argv in readme_commands():
        a = tiny(argv, flow_shipped)
        p = subprocess.run(entry_point() + a, cwd=workdir, env=env, capture_output=True, text=True, timeout=900)
        assert p.returncode == 0, (f"bdf-warp {shlex.join(argv)} (run as {shlex.join(a)}) exited {p.returncode}:\n"
                                   f"{p.stdout[-2000:]}\n{p.stderr[-3000:]}")
        for path in _outputs(a):
            p = workdir / path
            assert p.exists() and (p.is_dir() or p.stat().st_size > 0), f"bdf-warp {shlex.join(a)} did not write {path}"
        ran.append(a[0])
    assert set(DOCUMENTED) <= set(ran)


@pytest.mark.parametrize("sub", DOCUMENTED)
def test_help_exits_0(sub, capsys):
    from bdf_warp.models.cli import main
    with pytest.raises(SystemExit) as e:
        main([sub, "--help"])
    assert e.value.code == 0
    assert "usage: bdf-warp" in capsys.readouterr().out
