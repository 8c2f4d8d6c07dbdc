"""Small CC0 meshes bundled with bdf_warp (geometry only), for the demo, the tests and examples."""
from __future__ import annotations

import os

BUNDLED = {
    "spaceship_bob": "spaceship_bob.ply",  # 938 faces, open, self-intersecting game asset
    "fox": "fox.ply",                      # 1848 faces, watertight after welding
    "block_coin": "block_coin.ply",        # 788 faces, boxy, open boundaries
    "flag": "flag.ply",                    # 132 faces, non-manifold edges, duplicate faces
}


def path(name: str) -> str:
    """Absolute path of a bundled mesh, by short name (see ``BUNDLED``)."""
    if name not in BUNDLED:
        raise ValueError(f"unknown bundled mesh {name!r}; choose from {sorted(BUNDLED)}")
    return os.path.join(os.path.dirname(__file__), BUNDLED[name])
