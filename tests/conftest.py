"""Test setup: a stable Warp kernel cache and a device fixture (CPU always, CUDA when present)."""
import os
from pathlib import Path

import pytest

os.environ.setdefault("WARP_CACHE_PATH", str(Path(__file__).resolve().parents[1] / ".warp_cache"))

from bdf_warp.testing import devices  # noqa: E402


@pytest.fixture(params=devices())
def device(request):
    import torch
    return torch.device(request.param)
