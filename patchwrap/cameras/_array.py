"""One array namespace for numpy and torch, the conversion of camera inputs and the per-point chunking.

The camera maths is written once against ``array_ops(x)``: the same few functions for numpy arrays and
torch tensors, so a model projects numpy, CPU and CUDA tensors (with gradients) by one code path.
"""

from __future__ import annotations

from collections.abc import Callable
from types import SimpleNamespace
from typing import Any, Union

import numpy as np
import torch

Array = Union[np.ndarray, torch.Tensor]

#: Points per chunk of ``chunked``: cache-sized on the CPU, large on a GPU.
CPU_CHUNK = 1 << 13
GPU_CHUNK = 1 << 22


def _np_put(a: np.ndarray, i: np.ndarray, b: np.ndarray) -> np.ndarray:
    a[i] = b
    return a


NUMPY = SimpleNamespace(
    stack=lambda arrays, axis=-1: np.stack(arrays, axis=axis),
    where=np.where,
    atan2=np.arctan2,
    sqrt=np.sqrt,
    sin=np.sin,
    cos=np.cos,
    remainder=np.remainder,
    isfinite=np.isfinite,
    clip=lambda x, lo=None, hi=None: np.clip(x, lo, hi),
    nan0=lambda x: np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0),
    flatnonzero=np.flatnonzero,
    copy=np.copy,
    falses=lambda x: np.zeros(x.shape, dtype=bool),
    trues=lambda x: np.ones(x.shape, dtype=bool),
    empty=lambda like, n: np.empty((n,) + like.shape[1:], dtype=like.dtype),
    is_double=lambda x: x.dtype == np.float64,
    floor=np.floor,
    to_index=lambda x: x.astype(np.intp),
    take=lambda table, i: np.take(table, i),
    put=_np_put,
    table=lambda values, like: np.asarray(values, dtype=like.dtype),
    stack_out=lambda arrays: np.stack(arrays, axis=-1),
)

TORCH = SimpleNamespace(
    stack=lambda arrays, axis=-1: torch.stack(arrays, dim=axis),
    where=torch.where,
    atan2=torch.atan2,
    sqrt=torch.sqrt,
    sin=torch.sin,
    cos=torch.cos,
    remainder=torch.remainder,
    isfinite=torch.isfinite,
    clip=lambda x, lo=None, hi=None: torch.clamp(x, min=lo, max=hi),
    nan0=lambda x: torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0),
    flatnonzero=lambda x: torch.nonzero(x).flatten(),
    copy=torch.clone,
    falses=lambda x: torch.zeros(x.shape, dtype=torch.bool, device=x.device),
    trues=lambda x: torch.ones(x.shape, dtype=torch.bool, device=x.device),
    empty=lambda like, n: torch.empty((n,) + tuple(like.shape[1:]), dtype=like.dtype, device=like.device),
    is_double=lambda x: x.dtype == torch.float64,
    floor=torch.floor,
    to_index=lambda x: x.long(),
    take=lambda table, i: table[i],
    put=lambda a, i, b: a.index_put((i,), b),
    table=lambda values, like: torch.as_tensor(values, dtype=like.dtype, device=like.device),
    stack_out=lambda arrays: torch.stack(arrays, dim=-1),
)


def array_ops(x: Array) -> SimpleNamespace:
    """The array namespace of x: the same few functions for numpy arrays and torch tensors."""
    return TORCH if isinstance(x, torch.Tensor) else NUMPY


def _tensor_input(x: torch.Tensor) -> tuple[Array, Callable[[Array], Any]]:
    dtype = x.dtype if x.dtype in (torch.float32, torch.float64) else torch.float32
    out_dtype = x.dtype if x.is_floating_point() else dtype
    if x.device.type == "cpu" and not x.requires_grad:

        def back_from_numpy(r: Array) -> Any:
            t = torch.from_numpy(np.ascontiguousarray(r))
            return t.to(out_dtype) if t.is_floating_point() else t

        return x.detach().to(dtype).numpy(), back_from_numpy

    def back(r: Array) -> Any:
        return r.to(out_dtype) if r.is_floating_point() else r

    return x.to(dtype), back


def _numpy_input(x: Any, name: str) -> tuple[Array, Callable[[Array], Any]]:
    try:
        arr = np.asarray(x)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(x).__name__}") from exc
    if arr.dtype.kind not in "fiub":
        raise TypeError(f"{name} must be numeric, got dtype {arr.dtype}")
    out = arr.dtype if arr.dtype.kind == "f" else np.dtype(np.float64)

    def back(r: Array) -> Any:
        return r.astype(out, copy=False) if r.dtype.kind == "f" else r

    return arr.astype(out if out in (np.float32, np.float64) else np.float32, copy=False), back


def as_array(x: Any, name: str, last: int) -> tuple[Array, Callable[[Array], Any]]:
    """x as a float array (..., last) to compute with, and the function that turns results back into
    x's kind and float dtype (float16/bfloat16 are computed in float32).

    Convention: numpy arrays and CPU tensors that need no gradient are computed with numpy (zero-copy;
    single-threaded numpy beats torch's thread pool on small per-point kernels); other tensors with torch.
    """
    a, back = _tensor_input(x) if isinstance(x, torch.Tensor) else _numpy_input(x, name)
    if a.ndim == 0 or a.shape[-1] != last:
        raise ValueError(f"{name} must have shape (..., {last}), got {tuple(a.shape)}")
    return a, back


def _numpy_chunks(fn: Callable[[Array], tuple[Any, ...]], flat: np.ndarray, chunk: int) -> list[Any]:
    n = flat.shape[0]
    outs: list[Any] = []
    for i in range(0, n, chunk):
        parts = fn(flat[i : i + chunk])
        if i == 0:
            outs = [
                np.empty((n, len(o)), o[0].dtype) if isinstance(o, tuple) else np.empty((n,) + o.shape[1:], o.dtype)
                for o in parts
            ]
        for o, part in zip(outs, parts):
            if isinstance(part, tuple):
                for c, comp in enumerate(part):
                    o[i : i + chunk, c] = comp
            else:
                o[i : i + chunk] = part
    return outs


def _torch_chunks(fn: Callable[[Array], tuple[Any, ...]], flat: torch.Tensor, chunk: int) -> list[Any]:
    n = flat.shape[0]
    outs: list[Any] = []
    for i in range(0, n, chunk):
        parts = [TORCH.stack_out(o) if isinstance(o, tuple) else o for o in fn(flat[i : i + chunk])]
        if i == 0:
            outs = [TORCH.empty(o, n) for o in parts]
        for o, part in zip(outs, parts):
            o[i : i + chunk] = part
    return outs


def chunked(fn: Callable[[Array], tuple[Any, ...]], a: Array) -> tuple[Array, ...]:
    """fn applied to a (..., C) in chunks of points (all its work is per point): on the CPU, chunks
    that fit the cache are several times faster than whole-image temporaries. Numpy warnings are off.

    Convention: fn takes a flat chunk (n, C) and returns a tuple of outputs, each an array (n,) or a
    tuple of component arrays (n,) that make an (n, len) output (components avoid the slow numpy
    reductions and broadcasts over a short last axis).
    """
    flat = a.reshape(-1, a.shape[-1])
    xp = array_ops(a)
    chunk = GPU_CHUNK if isinstance(a, torch.Tensor) and a.device.type != "cpu" else CPU_CHUNK
    with np.errstate(all="ignore"):
        if flat.shape[0] <= chunk:
            outs = [xp.stack_out(o) if isinstance(o, tuple) else o for o in fn(flat)]
        elif xp is NUMPY:
            outs = _numpy_chunks(fn, flat, chunk)
        else:
            outs = _torch_chunks(fn, flat, chunk)
    return tuple(o.reshape(a.shape[:-1] + o.shape[1:]) for o in outs)
