"""Warp kernels, one module per codec stage. Imports warp and numpy only, never torch."""
