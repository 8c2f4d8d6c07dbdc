"""bdf_warp: Barycentric Dominance Field codec for native triangle meshes, on NVIDIA Warp.

    grid = bdf_warp.encode(vertices, faces, resolution=512)   # mesh -> sparse BDF grid
    mesh = bdf_warp.decode(grid)                              # grid -> native mesh
    meshes = bdf_warp.decode_batch(grids)                     # many grids, one pass
    batch = bdf_warp.encode_batch([(v0, f0), (v1, f1)], 512)  # many meshes, one set of launches
"""
from .decode_options import DecodeOptions
from .decoder import BDFMesh, DecodeStages, decode, decode_dc, decode_stages, estimate_decode_bytes
from .decode_batch import decode_batch
from .encoder import InsufficientMemoryError, crossings, encode, encode_batch, estimate_encode_bytes, normalize
from .grid import BDFGrid, GridBatch
from .materials import encode_materials, material_at

__version__ = "0.1.0"

__all__ = ["BDFGrid", "BDFMesh", "DecodeOptions", "DecodeStages", "GridBatch", "InsufficientMemoryError",
           "crossings", "decode", "decode_batch", "decode_dc", "decode_stages", "encode", "encode_batch", "encode_materials",
           "estimate_decode_bytes", "estimate_encode_bytes", "material_at", "normalize"]
