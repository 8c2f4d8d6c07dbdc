"""Every kernel module compiles for CUDA (sm_90, NVRTC), also on machines without a GPU.

CI has no GPU, so this is how CUDA-only code-generation errors show up there.
"""
import importlib
import re

import pytest
import warp as wp

from bdf_warp.kernels import HELPERS, MODULES


@pytest.mark.parametrize("name", MODULES)
def test_kernel_module_compiles_for_cuda(name, tmp_path):
    wp.init()
    mod = importlib.import_module(f"bdf_warp.kernels.{name}")
    try:
        out = wp.compile_aot_module(mod, device=None, arch=90, module_dir=str(tmp_path), use_ptx=True)
    except RuntimeError as e:
        if "NVRTC" in str(e) or "nvrtc" in str(e):
            pytest.skip(f"no NVRTC in this Warp build: {e}")
        raise
    assert out and all(p.stat().st_size > 0 for p in out)
    # Warp >= 1.20 types a bare Python int constant as int32: 2**63 - 1 silently became -1
    # (kernels/peaks.py's NO_PEAK). Large constants must be typed: wp.constant(wp.int64(...)).
    sources = list(tmp_path.rglob("*.cu"))
    assert sources
    for src in sources:
        for value in re.findall(r"wp::int32 var_\w+ = (-?\d+);", src.read_text()):
            assert -2**31 <= int(value) < 2**31, f"{src.name}: int32 constant {value}"


def test_module_list_covers_every_kernel_file():
    """A new stage must not be left out of the CUDA checks or the precompiled cache (helpers
    without kernels are listed apart, and must really hold none)."""
    from pathlib import Path
    import bdf_warp.kernels as K
    files = {p.stem for p in Path(K.__file__).parent.glob("*.py") if p.stem != "__init__"}
    from bdf_warp.kernels import FACTORIES
    assert files == set(MODULES) | set(HELPERS) | set(FACTORIES)
    for name in HELPERS:
        assert "@wp.kernel" not in (Path(K.__file__).parent / f"{name}.py").read_text()
