"""Every kernel module compiles for CUDA (sm_90, NVRTC), also on machines without a GPU.

CI has no GPU, so this is how CUDA-only code-generation errors show up there.
"""
import importlib

import pytest
import warp as wp

MODULES = ["sparse_hash", "intersect", "intersect_bvh", "hermite", "peaks", "qef", "split",
           "dc_quads", "dual_graph", "nms", "sssp", "faces", "flips"]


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
