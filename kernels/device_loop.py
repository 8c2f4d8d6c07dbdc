"""Device-side while loops: ``run_while`` runs a loop body until a device flag clears, as one CUDA
graph with a conditional while node on CUDA (no host sync per iteration), else as a host loop.

Why: the flood fill and the orientation repair's patch labelling are loops of a few small
launches per round whose count is only known on the device. With a host read per round, each
round costs a GPU drain and a relaunch (the patch labelling of Nefertiti at 256^3 took 141 rounds,
16 ms on an H200); captured once, the rounds run back to back on the GPU.

The body must leave its buffers where it found them (swap inside, an even number of times), since
a graph replays the captured launches with the same arrays every iteration.
"""
from __future__ import annotations

import sys
import warnings

import warp as wp

@wp.kernel
def loop_round_kernel(changed: wp.array(dtype=wp.int32), rounds: wp.array(dtype=wp.int32), max_rounds: int,
                      cond: wp.array(dtype=wp.int32)):
    """One thread, at the end of a loop body: count the round; go on (cond[0] = 1) while the round
    changed something and fewer than max_rounds ran; clear ``changed`` for the next round."""
    rounds[0] = rounds[0] + 1
    cond[0] = 0
    if changed[0] != 0 and rounds[0] < max_rounds:
        cond[0] = 1
    changed[0] = 0


# rounds run as a host loop (one read of cond each) before the rest is captured: a capture costs
# its instantiation and teardown, which a loop of one to three rounds (most loops of a low-poly
# decode) may not repay. 0: always capture. A benchmark knob (decode_host_profile --host-rounds);
# the rounds run are the same either way, in the same order.
HOST_ROUNDS = 0

_CAPTURE_STREAMS = {}
_WARNED = set()


def _capture_stream(dev) -> wp.Stream:
    """The Warp stream for graph captures, one per CUDA device, created once. (Warp's current
    stream is a per-device setting, not per thread: run one decode per device at a time.)"""
    if dev.ordinal not in _CAPTURE_STREAMS:
        _CAPTURE_STREAMS[dev.ordinal] = wp.Stream(dev)
    return _CAPTURE_STREAMS[dev.ordinal]


def _warn_no_graph(what: str, exc: Exception) -> None:
    """Say once per process and loop that it runs as a host loop (one sync per iteration)."""
    if what not in _WARNED:
        _WARNED.add(what)
        warnings.warn(f"bdf_warp {what}: CUDA graph capture failed ({type(exc).__name__}: {exc}); "
                      "running the loop with a host sync per iteration instead", RuntimeWarning, stacklevel=3)


def run_while(cond, body, dev, modules, what: str, use_graph: bool = True, reset=None) -> bool:
    """Run ``body()`` while ``cond[0] != 0`` (cond: a one-element int32 device array that the body
    updates). On CUDA, when ``use_graph`` and the driver supports conditional graph nodes, the loop
    is captured and launched as one graph; ``modules`` (the Python modules whose kernels the body
    launches) are loaded first, since nothing may load while capturing. If the capture fails,
    ``reset()`` (optional) restores the loop's start state, a warning names ``what``, and the
    host loop runs instead. The first ``HOST_ROUNDS`` rounds run as a host loop before any
    capture (none when the loop ends within them). Returns whether a graph ran."""
    graph = dev.is_cuda and use_graph and wp.is_conditional_graph_supported()
    if graph and HOST_ROUNDS > 0:
        for _ in range(int(HOST_ROUNDS)):
            if int(cond.numpy()[0]) == 0:
                return False
            body()
    if graph:
        try:
            for m in [*modules, sys.modules[__name__]]:     # loop_round_kernel's too
                wp.load_module(module=m, device=dev)
            # capture on a stream of our own: torch's default (legacy NULL) stream, which the
            # caller's stream usually is, cannot be captured; it waits for ours on exit
            with wp.ScopedStream(_capture_stream(dev), sync_enter=True, sync_exit=True):
                with wp.ScopedCapture(device=dev, stream=dev.stream, force_module_load=False) as cap:
                    wp.capture_while(cond, body)
                wp.capture_launch(cap.graph)
            return True
        except Exception as exc:   # older drivers: fall back to the host loop below
            _warn_no_graph(what, exc)
            if reset is not None:
                reset()
    wp.capture_while(cond, body)   # not capturing: a plain host loop reading cond[0]
    return False
