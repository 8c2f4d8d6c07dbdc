"""Torch models on top of the codec (sparse tensors, BDF VAE, flow model); torch only.

Models reach the codec through ``bdf_warp``'s public API only.
"""
