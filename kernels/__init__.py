"""Warp kernels, one module per codec stage. Imports warp and numpy only, never torch."""

#: Every kernel module (one per codec stage), for tools that compile them all ahead of time.
MODULES = ["primitives", "device_loop", "sparse_hash", "intersect", "intersect_bvh", "hermite", "peaks", "qef", "split",
           "repair", "dc_quads", "dual_graph", "seeds", "placement", "sssp", "faces", "owners", "flips", "holes", "orient", "offsurface",
           "proximity", "kernel_maps", "materials"]
#: Modules of host helpers that define no kernels (nothing to compile).
HELPERS = ["launch"]
#: Modules whose kernels are built per shape by a factory (``module="unique"``); the tools that
#: compile every module skip them (``benchmarks/precompile_cuda.py --conv-tiles`` builds the
#: shapes the benchmark uses).
FACTORIES = ["conv_tiles"]
