"""Owner grouping shared by the stages after the flood fill (placement, hole filling, flips).

``owner_csr`` sorts the dual-graph nodes by the seed that owns them (a CSR of nodes per vertex),
``owner_samples`` gathers their BDF samples in that order once, and ``owner_inputs`` returns
both, computing what the caller does not already have.
"""
import warp as wp

from .launch import launch
from .primitives import csr_row_kernel
from .sparse_hash import sort_group_keys

# no FMA contraction, so CUDA rounds as the CPU backend does (the same mesh on both), and no
# adjoints (forward-only kernels), which halves compile time
wp.set_module_options({"fuse_fp": False, "enable_backward": False})


@wp.kernel
def owners_keys_kernel(owner: wp.array(dtype=wp.int32), ns: int, keys: wp.array(dtype=wp.int64),
                            vals: wp.array(dtype=wp.int32)):
    """keys[i] = owner << 32 | i (unowned nodes sort last)."""
    i = wp.tid()
    o = owner[i]
    if o < 0:
        o = ns
    keys[i] = (wp.int64(o) << wp.int64(32)) | wp.int64(i)
    vals[i] = i


def owner_csr(owner, nq: int, ns: int):
    """The nodes of each seed: (row (ns+1,), nodes (2 nq,)) int32, node ids sorted by owner.
    The decoder builds it once after the flood and passes it (``owner_rows``) to the placement,
    the hole fills and the flips, which otherwise each sort the nodes again."""
    dev = owner.device
    okeys = wp.empty(2 * nq, dtype=wp.int64, device=dev)
    onode = wp.empty(2 * nq, dtype=wp.int32, device=dev)
    launch(owners_keys_kernel, nq, [owner, ns, okeys, onode], device=dev)
    sort_group_keys(okeys, onode, nq, ns)     # owner <= ns
    orow = wp.empty(ns + 1, dtype=wp.int32, device=dev)
    launch(csr_row_kernel, ns + 1, [okeys, nq, orow], device=dev)
    return orow, onode


@wp.kernel
def owners_gather_samples_kernel(onode: wp.array(dtype=wp.int32), crossing: wp.array(dtype=wp.vec3),
                                f: wp.array(dtype=wp.float32), ocross: wp.array(dtype=wp.vec3),
                                of: wp.array(dtype=wp.float32)):
    j = wp.tid()
    ocross[j] = crossing[onode[j]]
    of[j] = f[onode[j]]


def owner_samples(onode, crossing, f, nq: int):
    """Sample positions and BDF in owner order, (nq,) vec3 and (nq,) float32: the quad fits read
    each seed's samples as one contiguous run instead of gathering them from all over the node
    arrays (same values; with the hoisted normals of ``flips_quad_fit`` and its early reject, the
    gain kernel on bunny10k at 512^3, CPU: 1.13 -> 0.90 s)."""
    dev = crossing.device
    ocross = wp.empty(max(nq, 1), dtype=wp.vec3, device=dev)
    of = wp.empty(max(nq, 1), dtype=wp.float32, device=dev)
    if nq:
        launch(owners_gather_samples_kernel, nq, [onode, crossing, f, ocross, of], device=dev)
    return ocross, of


def owner_inputs(owner_rows, samples, owner, crossing, f, nq: int, ns: int) -> tuple:
    """(row (ns+1,), sample positions, sample BDF) in owner order for the quad and hole fits:
    ``owner_rows`` (``owner_csr``) and ``samples`` (``owner_samples``) when the caller has them
    (the decoder builds both once for the hole fills and the flips), else built here."""
    orow, onode = owner_rows if owner_rows is not None else owner_csr(owner, nq, ns)
    ocross, of = samples if samples is not None else owner_samples(onode, crossing, f, nq)
    return orow, ocross, of
