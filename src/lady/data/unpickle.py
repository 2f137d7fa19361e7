"""A restricted unpickler for cache files: torch tensors, numpy arrays and builtin containers only.

``pickle.load`` calls whatever global a file names, so a crafted ``.gz`` in a downloaded cache could
run code. :class:`RestrictedUnpickler` resolves only the globals a pickled dict of tensors needs and
refuses anything else *before* it is called.

A CPU tensor pickled with plain ``pickle`` (NAVSIM's cache) reduces to
``torch._utils._rebuild_tensor_v2(torch.storage._load_from_bytes(b), offset, size, stride, ...)``,
where ``b`` is a ``torch.save`` of the storage. The stock ``_load_from_bytes`` runs
``torch.load(weights_only=False)`` on ``b``, a second unrestricted unpickling; it is replaced here by
the same call with ``weights_only=True``.
"""

from __future__ import annotations

import _compat_pickle
import collections
import importlib
import io
import pickle
from typing import IO, Any

import torch

from lady.data.errors import UnsafePickleError

__all__ = ["RestrictedUnpickler", "restricted_load", "restricted_loads", "ADMITTED_GLOBALS"]


def _load_storage_from_bytes(b: bytes) -> Any:
    """``torch.storage._load_from_bytes`` with the inner load restricted to tensors and storages."""
    return torch.load(io.BytesIO(b), weights_only=True)


def _numpy_attr(module: str, name: str) -> Any:
    # numpy 2 moved numpy.core to numpy._core; pickles written by numpy 1.x still name numpy.core.
    if module.startswith("numpy.core"):
        module = "numpy._core" + module[len("numpy.core") :]
    return getattr(importlib.import_module(module), name)


_NUMPY_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
}

_TORCH_STORAGE_NAMES = {
    "UntypedStorage",
    "TypedStorage",
    "FloatStorage",
    "DoubleStorage",
    "HalfStorage",
    "BFloat16Storage",
    "LongStorage",
    "IntStorage",
    "ShortStorage",
    "CharStorage",
    "ByteStorage",
    "BoolStorage",
}

# (module, name) -> object. Everything a pickled dict of CPU tensors / numpy arrays refers to.
ADMITTED_GLOBALS: dict[tuple[str, str], Any] = {
    ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
    ("torch._utils", "_rebuild_tensor"): torch._utils._rebuild_tensor,
    ("torch.storage", "_load_from_bytes"): _load_storage_from_bytes,
    ("torch", "Size"): torch.Size,
    ("torch", "device"): torch.device,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "slice"): slice,
    ("builtins", "bytearray"): bytearray,
    # protocol-2 pickles spell bytes as _codecs.encode(str, "latin1")
    ("_codecs", "encode"): __import__("codecs").encode,
}


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` whose ``find_class`` admits only :data:`ADMITTED_GLOBALS`.

    ``source`` names the file in the error message.
    """

    def __init__(self, file: IO[bytes], *, source: str = "<bytes>"):
        super().__init__(file)
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        # protocol < 3 pickles name Python 2 modules (__builtin__.set); map them as pickle itself does
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        key = (module, name)
        if key in ADMITTED_GLOBALS:
            return ADMITTED_GLOBALS[key]
        if key in _NUMPY_GLOBALS:
            return _numpy_attr(module, name)
        if module == "torch":
            if name in _TORCH_STORAGE_NAMES:
                return getattr(torch, name)
            obj = getattr(torch, name, None)
            if isinstance(obj, torch.dtype):
                return obj
        raise UnsafePickleError(
            f"refused to load global {module}.{name}: cache pickles may only contain torch tensors, "
            "numpy arrays and builtin containers (nothing was executed). If this file is trusted, "
            "re-save it as a dict of plain tensors.",
            path=self.source,
        )

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(
            f"refused persistent id {pid!r}: expected a plain pickle as NAVSIM writes it, "
            "not a torch.save file",
            path=self.source,
        )


def restricted_load(file: IO[bytes], *, source: str = "<bytes>") -> Any:
    """Unpickle ``file`` admitting only tensors, arrays and builtins; raises :class:`UnsafePickleError`."""
    return RestrictedUnpickler(file, source=source).load()


def restricted_loads(data: bytes, *, source: str = "<bytes>") -> Any:
    """:func:`restricted_load` on a bytes object."""
    return restricted_load(io.BytesIO(data), source=source)
