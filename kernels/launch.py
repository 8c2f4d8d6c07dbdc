"""Kernel launches with less host time: ``launch(kernel, dim, inputs, device=dev)`` does what
``wp.launch`` does, replaying one recorded ``wp.Launch`` per (kernel, device) with new arguments.

Why: a CUDA decode of a mid-size mesh is bound by the host, not the GPU (igl_camelhead at 512^3 on
an H200: 46 ms wall, 8 ms of kernels), and ``wp.launch`` was about 40 % of that host time, most of
it checking and packing every argument anew (``pack_arg``). Here an argument is checked against its
parameter's kind (a plain wp.array of the parameter's dtype and ndim, an int for an int32, a number
for a float32) and only its descriptor or value is swapped into the recorded launch (33 -> 16 us a
launch of 11 arguments on the CPU backend). Anything else (generic kernels, other argument kinds)
goes through ``wp.launch``, with its checks and errors. The kernels see the same arguments.
"""
from __future__ import annotations

import threading

import warp as wp

# per thread (a recorded launch is filled, then launched: two threads must not share one):
# (id(kernel), device alias) -> [wp.Launch, _signature(kernel), its dim]
_LOCAL = threading.local()


_INT_TYPES = (wp.int32, int)
_FLOAT_TYPES = (wp.float32, float)


def _signature(kernel) -> list:
    """Per argument: ("array", dtype, ndim), ("int",) / ("float",) for a 32-bit scalar, or
    ("other",) (vectors, structs, ...: packed by Warp)."""
    sig = []
    for a in kernel.adj.args:
        if wp.types.is_array(a.type):
            sig.append(("array", a.type.dtype, a.type.ndim))
        elif a.type in _INT_TYPES:
            sig.append(("int",))
        elif a.type in _FLOAT_TYPES:
            sig.append(("float",))
        else:
            sig.append(("other",))
    return sig


def _set_params(cmd, sig: list, inputs) -> bool:
    """Put ``inputs`` into the recorded launch; False (nothing to launch) when an argument is not
    of the kind its parameter takes: a plain wp.array of its dtype and ndim, a Python int for an
    int32, an int or float for a float32."""
    if len(sig) != len(inputs):
        return False
    for i, (s, a) in enumerate(zip(sig, inputs)):
        kind = s[0]
        t = type(a)
        if kind == "array":
            if t is not wp.array or a.dtype is not s[1] or a.ndim != s[2]:
                return False
            # the descriptor only: no reference to the array stays behind in the recorded launch
            cmd.set_param_at_index_from_ctype(i, a.__ctype__())
        elif kind == "int" and t is int:
            cmd.set_param_at_index_from_ctype(i, a)
        elif kind == "float" and (t is float or t is int):
            cmd.set_param_at_index_from_ctype(i, float(a))
        elif kind == "other" and t is not wp.array:
            cmd.set_param_at_index(i, a)
        else:
            return False
    return True


def launch(kernel, dim, inputs, device=None) -> None:
    """``wp.launch(kernel, dim, inputs, device=device)`` (see the module docstring)."""
    dev = device if isinstance(device, wp.Device) else wp.get_device(device)
    if isinstance(dim, int):
        if dim <= 0:
            return
    elif any(int(d) <= 0 for d in dim):
        return
    if kernel.is_generic:
        wp.launch(kernel, dim, inputs, device=dev)
        return
    recorded = getattr(_LOCAL, "recorded", None)
    if recorded is None:
        recorded = _LOCAL.recorded = {}
    key = (id(kernel), dev.alias)      # a Device is not hashable; kernels live for the process
    entry = recorded.get(key)
    if entry is None:
        # recorded from a first wp.launch of these very arguments (its checks, its packing), then
        # its array arguments swapped for descriptors so that it holds no array alive
        cmd = wp.launch(kernel, dim, inputs, device=dev, record_cmd=True)
        entry = recorded[key] = [cmd, _signature(kernel), dim if isinstance(dim, int) else tuple(dim)]
    cmd, sig, last_dim = entry
    if not _set_params(cmd, sig, inputs):
        recorded.pop(key, None)       # may still hold some of these arrays: record anew next time
        wp.launch(kernel, dim, inputs, device=dev)      # its checks and errors
        return
    shape = dim if isinstance(dim, int) else tuple(dim)
    if shape != last_dim:   # set_dim validates the shape anew: a fifth of a replay's time
        cmd.set_dim(dim)
        entry[2] = shape
    cmd.launch()
