"""A restricted unpickler for cache files: torch tensors, numpy arrays and builtin containers only.

``pickle.load`` calls whatever global a file names, so a crafted ``.gz`` in a downloaded cache could
run code. :class:`RestrictedUnpickler` resolves only the globals a pickled dict of tensors needs and
refuses anything else *before* it is called.

A CPU tensor pickled with plain ``pickle`` (NAVSIM's cache) reduces to
``torch._utils._rebuild_tensor_v2(torch.storage._load_from_bytes(b), offset, size, stride, ...)``,
where ``b`` is a ``torch.save`` of the storage. The stock ``_load_from_bytes`` runs
``torch.load(weights_only=False)`` on ``b``, a second unrestricted unpickling; it is replaced here by
the same call with ``weights_only=True``.

Reading is bounded (:class:`ReadLimits`): a file over ``max_file_bytes`` is not read, a gzip stream
is inflated to at most ``max_decompressed_bytes`` (a 2 MB file that inflates to 2 GiB stops at the
cap), and no admitted global allocates a buffer from a size alone
(``bytearray(1 << 31)`` is refused). Each limit raises :class:`CacheTooLargeError`, a
:class:`CacheError` that ``skip_bad_samples`` skips. The defaults hold NAVSIM's largest builder
files (about 4 MB inflated) many times over; ``LADY_CACHE_MAX_MB`` sets both.
"""

from __future__ import annotations

import _compat_pickle
import collections
import importlib
import io
import os
import pickle
import zlib
from dataclasses import dataclass
from typing import IO, Any

import torch

from lady.data.errors import CacheTooLargeError, CorruptFileError, UnsafePickleError

__all__ = [
    "ADMITTED_GLOBALS",
    "ReadLimits",
    "RestrictedUnpickler",
    "check_file_size",
    "default_limits",
    "gunzip_limited",
    "restricted_load",
    "restricted_loads",
]

_MB = 1 << 20


@dataclass(frozen=True)
class ReadLimits:
    """Upper bounds for reading one cache file, in bytes."""

    max_file_bytes: int = 256 * _MB  # the .gz (or .pkl) on disk
    max_decompressed_bytes: int = 256 * _MB  # what its gzip stream inflates to

    def __post_init__(self) -> None:
        for name in ("max_file_bytes", "max_decompressed_bytes"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ReadLimits.{name}={value!r}: expected an integer number of bytes >= 1")


def default_limits() -> ReadLimits:
    """:class:`ReadLimits` with both bounds set from ``LADY_CACHE_MAX_MB`` when it is set."""
    text = os.environ.get("LADY_CACHE_MAX_MB")
    if not text:
        return ReadLimits()
    try:
        mb = float(text)
    except ValueError:
        raise ValueError(f"LADY_CACHE_MAX_MB={text!r}: expected a number of megabytes") from None
    if not mb > 0:
        raise ValueError(f"LADY_CACHE_MAX_MB={text!r}: expected a number of megabytes > 0")
    n = max(1, int(mb * _MB))
    return ReadLimits(n, n)


def check_file_size(path: str | os.PathLike, limits: ReadLimits | None = None) -> int:
    """The size of ``path`` (symlinks followed); :class:`CacheTooLargeError` above ``max_file_bytes``."""
    cap = (limits or default_limits()).max_file_bytes
    size = os.stat(path).st_size
    if size > cap:
        raise CacheTooLargeError(
            f"is {size} bytes, over the read limit of {cap} (raise LADY_CACHE_MAX_MB if this file is "
            "genuine); not read",
            path=path,
        )
    return size


def gunzip_limited(raw: bytes, limits: ReadLimits | None = None, *, source: str = "<bytes>") -> bytearray:
    """Inflate a (possibly multi-member) gzip stream, refusing output beyond
    ``limits.max_decompressed_bytes`` without inflating past it.

    Raises :class:`CacheTooLargeError` over the cap, :class:`CorruptFileError` on a damaged stream and
    ``EOFError`` on a truncated one.
    """
    cap = (limits or default_limits()).max_decompressed_bytes
    out = bytearray()
    member = raw
    try:
        while member:
            d = zlib.decompressobj(wbits=31)  # one gzip member
            buf = member
            while not d.eof:
                chunk = d.decompress(buf, cap + 1 - len(out))  # never more than one byte past the cap
                out += chunk
                if len(out) > cap:
                    raise CacheTooLargeError(
                        f"inflates to more than {cap} bytes, over the read limit (raise LADY_CACHE_MAX_MB "
                        "if this file is genuine); a gzip bomb or not a cache file",
                        path=source,
                    )
                buf = d.unconsumed_tail
                if not buf and not chunk:
                    break
            if not d.eof:
                raise EOFError("compressed file ended before the end-of-stream marker was reached")
            member = d.unused_data
            if member and not member.strip(b"\0"):  # zero padding after the last member
                break
    except zlib.error as e:
        raise CorruptFileError(f"not a complete gzip file (zlib.error: {e})", path=source) from None
    return out


_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # torch.serialization.MAGIC_NUMBER of the legacy (non-zip) format


def _limited_bytearray(*args: Any) -> bytearray:
    # A real bytearray pickles as bytearray(bytes) (or _codecs.encode); bytearray(int) would allocate
    # that many bytes from a few pickle bytes.
    if args and isinstance(args[0], int):
        raise CacheTooLargeError(
            f"refused bytearray({args[0]}): a pickle may not allocate a buffer from a size "
            "(an allocation bomb, not a pickled bytearray)"
        )
    return bytearray(*args)


class _StorageRef:
    def __init__(self, dtype: torch.dtype, numel: int):
        self.dtype, self.numel = dtype, numel


def _load_storage_from_bytes(b: bytes) -> Any:
    """``torch.storage._load_from_bytes`` without a second unrestricted unpickling.

    ``b`` is a legacy ``torch.save`` of one storage: three header pickles, a pickle naming the storage
    by persistent id ``("storage", <Type>Storage, key, location, numel, None)``, a pickled key list,
    then per key an int64 element count and the raw bytes. This parses that layout directly (about
    10x faster than ``torch.load``); anything else goes to ``torch.load(weights_only=True)``.
    """
    f = io.BytesIO(b)
    try:
        header = [_HeaderUnpickler(f).load() for _ in range(3)]
    except UnsafePickleError:
        raise
    except Exception:
        header = None
    if header is None or header[0] != _LEGACY_MAGIC or not header[2].get("little_endian", False):
        return torch.load(io.BytesIO(b), weights_only=True)
    refs: dict[str, _StorageRef] = {}
    root = _StorageUnpickler(f, refs).load()
    keys = _HeaderUnpickler(f).load()
    storages = {}
    for key in keys:
        ref = refs[key]
        numel = int.from_bytes(f.read(8), "little")
        nbytes = numel * torch._utils._element_size(ref.dtype)
        data = bytearray(f.read(nbytes))
        if numel != ref.numel or len(data) != nbytes:
            raise pickle.UnpicklingError(
                f"storage {key}: expected {ref.numel} elements, file holds {len(data)} bytes"
            )
        untyped = (
            torch.frombuffer(data, dtype=torch.uint8).untyped_storage() if nbytes else torch.UntypedStorage(0)
        )
        storages[key] = torch.TypedStorage(wrap_storage=untyped, dtype=ref.dtype, _internal=True)
    if not isinstance(root, str) or root not in storages:
        raise pickle.UnpicklingError("expected a pickled storage")
    return storages[root]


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

_STORAGE_DTYPES = {
    "FloatStorage": torch.float32,
    "DoubleStorage": torch.float64,
    "HalfStorage": torch.float16,
    "BFloat16Storage": torch.bfloat16,
    "LongStorage": torch.int64,
    "IntStorage": torch.int32,
    "ShortStorage": torch.int16,
    "CharStorage": torch.int8,
    "ByteStorage": torch.uint8,
    "BoolStorage": torch.bool,
}
_TORCH_STORAGE_NAMES = {"UntypedStorage", "TypedStorage", *_STORAGE_DTYPES}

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
    ("builtins", "bytearray"): _limited_bytearray,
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


class _HeaderUnpickler(pickle.Unpickler):
    """The legacy torch.save header and key list: plain ints, strings, dicts and lists only."""

    def find_class(self, module: str, name: str) -> Any:
        raise UnsafePickleError(f"refused to load global {module}.{name} in a storage header")


class _StorageUnpickler(RestrictedUnpickler):
    def __init__(self, file: IO[bytes], refs: dict[str, _StorageRef]):
        super().__init__(file, source="<storage>")
        self.refs = refs

    def persistent_load(self, pid: Any) -> Any:
        ok = isinstance(pid, tuple) and len(pid) == 6 and pid[0] == "storage" and pid[5] is None
        if not ok or getattr(pid[1], "__name__", None) not in _STORAGE_DTYPES or pid[3] != "cpu":
            raise UnsafePickleError(f"unexpected storage reference {pid!r}", path=self.source)
        self.refs[str(pid[2])] = _StorageRef(_STORAGE_DTYPES[pid[1].__name__], int(pid[4]))
        return str(pid[2])


def restricted_load(file: IO[bytes], *, source: str = "<bytes>") -> Any:
    """Unpickle ``file`` admitting only tensors, arrays and builtins; raises :class:`UnsafePickleError`."""
    return RestrictedUnpickler(file, source=source).load()


def restricted_loads(data: bytes, *, source: str = "<bytes>") -> Any:
    """:func:`restricted_load` on a bytes object."""
    return restricted_load(io.BytesIO(data), source=source)
