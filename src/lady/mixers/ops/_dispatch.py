"""Kernel selection: FLA Triton kernels on CUDA when available, the pure-PyTorch twins otherwise.

``LADY_KERNELS`` chooses: ``auto`` (default; FLA when the inputs are on CUDA and FLA imports),
``torch`` (always the PyTorch forms) or ``fla`` (FLA required; an error if it cannot be used).
"""

from __future__ import annotations

import functools
import importlib
import os

import torch

KERNEL_MODES = ("auto", "torch", "fla")


def kernel_mode() -> str:
    """The kernel mode from ``LADY_KERNELS`` (read on every call so tests can switch it)."""
    mode = os.environ.get("LADY_KERNELS", "auto").strip().lower()
    if mode not in KERNEL_MODES:
        raise ValueError(f"LADY_KERNELS={mode!r} is not a kernel mode; expected one of {KERNEL_MODES}.")
    return mode


@functools.cache
def _fla_op(module: str, name: str):
    try:
        return getattr(importlib.import_module(module), name)
    except Exception:  # an ImportError, or Triton failing to initialise on this platform
        return None


def fla_op(module: str, name: str, *tensors: torch.Tensor):
    """Return the FLA kernel ``module.name`` if this call should use it, else None.

    The kernel is used when the mode is ``fla``, or ``auto`` and every tensor is on CUDA.
    """
    mode = kernel_mode()
    if mode == "torch":
        return None
    on_cuda = all(t.is_cuda for t in tensors)
    if mode == "auto" and not on_cuda:
        return None
    op = _fla_op(module, name)
    if mode == "fla":
        if op is None:
            raise RuntimeError(
                f"LADY_KERNELS=fla but {module}.{name} cannot be imported; install the 'gpu' extra "
                "(flash-linear-attention) or set LADY_KERNELS=auto."
            )
        if not on_cuda:
            raise RuntimeError(
                f"LADY_KERNELS=fla needs CUDA tensors for {name}; got a tensor on "
                f"{next(t.device for t in tensors if not t.is_cuda)}. Move the model to CUDA or set "
                "LADY_KERNELS=auto."
            )
    return op


def kernel_path(device: torch.device | str) -> str:
    """Which path the ops take for tensors on ``device`` ("fla" or "torch"), for logs and benchmarks."""
    mode = kernel_mode()
    if mode == "torch":
        return "torch"
    if torch.device(device).type == "cuda" and _fla_op("fla.ops.gla", "chunk_gla") is not None:
        return "fla"
    return "torch"
