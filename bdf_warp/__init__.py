"""bdf_warp: Barycentric Dominance Field codec for native triangle meshes, on NVIDIA Warp.

    grid = bdf_warp.encode(vertices, faces, resolution=512)   # mesh -> sparse BDF grid
    mesh = bdf_warp.decode(grid)                              # grid -> native mesh
"""
from .decode_options import DecodeOptions
from .decoder import BDFMesh, DecodeStages, decode, decode_dc, decode_stages, estimate_decode_bytes
from .encoder import InsufficientMemoryError, crossings, encode, estimate_encode_bytes, normalize
from .grid import BDFGrid
from .materials import encode_materials, material_at

__version__ = "0.1.0"

__all__ = ["BDFGrid", "BDFMesh", "DecodeOptions", "DecodeStages", "decode_stages", "InsufficientMemoryError", "crossings", "decode", "decode_dc", "encode", "encode_materials",
           "estimate_decode_bytes", "estimate_encode_bytes", "material_at", "normalize"]
