"""Row stores of a packed log (``lady.data.packed``): one key's rows, one per frame, in time order.

- :class:`NpyRows`: ``<name>.npy``, (N, ...), memory-mapped; any key with codec none.
- :class:`BlockRows`: ``<name>.npy.zst``, the whole (N, ...) array of a small key (rows under 1 KiB)
  as one zstd frame of its ``.npy`` bytes, decompressed into memory when the log is opened (a log's
  small keys are a few KiB; one frame compresses what repeats from frame to frame).
- :class:`ZstdRows`: ``<name>.zst`` (the rows compressed one by one, zstd frames concatenated) and
  ``<name>.offsets.npy`` ((N + 1,) int64 byte offsets). With ``keyframe_every = G > 1`` every G-th row
  (a keyframe) is compressed on its own and each row after it with the keyframe's bytes as a zstd
  raw-content dictionary, so the redundancy between consecutive frames is used while any row still
  decodes from two frames at most (its own and its keyframe's; a window shares its keyframes).

Nothing read here can execute code: ``.npy`` files are loaded with ``allow_pickle=False`` and ``.zst``
rows are raw bytes of a plain number dtype.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from lady.data.errors import CorruptFileError

__all__ = [
    "FEATURE_KEYFRAME_EVERY",
    "FEATURE_ZSTD_LEVEL",
    "MIN_COMPRESSED_ROW_BYTES",
    "ZSTD_LEVEL",
    "BlockRows",
    "NpyRows",
    "ZstdRows",
    "open_rows",
    "plain_name",
    "zstandard_module",
]

# rows smaller than this stay in a plain .npy (memory-mapped): compressing them saves nothing
MIN_COMPRESSED_ROW_BYTES = 1024
# zstd level of the targets' and metric records' rows: at NAVSIM resolution level 15 makes the BEV maps
# ~35 % and the drivable area ~45 % smaller than level 6 for ~14 ms a frame; level 19 saves ~1 % more for
# ~100 ms a frame
ZSTD_LEVEL = 15
# Camera / LiDAR rows: level 6 with a keyframe dictionary every 4 frames. On the synthetic world at
# NAVSIM resolution that is 24 % smaller than independent level-6 rows (keyframes every 8 / 12 frames:
# 19 / 15 %), at ~14 ms a frame to compress and ~0.7 ms to decompress either way; level 19 would cost
# ~230 ms a frame to compress (docs/data.md, "Packed figures").
FEATURE_ZSTD_LEVEL = 6
FEATURE_KEYFRAME_EVERY = 4
_PLAIN_KINDS = "biuf"  # bool, int, uint, float: what a .zst row may hold


def zstandard_module():
    """The ``zstandard`` package, or an error naming the extra that installs it."""
    try:
        import zstandard
    except ImportError:
        raise ImportError(
            "packed stores compress rows with zstd: install the `zstandard` package "
            "(pip install 'lady[packed]'), or pack with --codec none (uncompressed, larger); docs/data.md"
        ) from None
    return zstandard


def _check_plain_dtype(dtype: np.dtype, path: Path) -> None:
    if dtype.kind not in _PLAIN_KINDS:
        raise CorruptFileError(f"dtype {dtype} is not a plain number type", path=path)


def plain_name(root: Path, name: Any, manifest: str = "manifest.json") -> str:
    """A file name from a manifest must name a file inside the log's directory."""
    if not isinstance(name, str) or not name or "/" in name or "\\" in name or name.startswith("."):
        raise CorruptFileError(f"array file {name!r} is not a plain file name", path=root / manifest)
    return name


class NpyRows:
    """Rows of one key in ``<name>.npy``, (N, ...), memory-mapped. Writing: ``append`` in row order."""

    storage = "npy"

    def __init__(self, path: Path, n: int, dtype: np.dtype, shape: tuple[int, ...], *, write: bool = False):
        self.path, self.dtype, self.shape = path, np.dtype(dtype), tuple(shape)
        if write:
            self.a = np.lib.format.open_memmap(path, mode="w+", dtype=self.dtype, shape=(n, *self.shape))
            self.n = 0
            return
        try:
            self.a = np.load(path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as e:
            raise CorruptFileError(f"unreadable .npy ({type(e).__name__}: {e})", path=path) from None
        if self.a.shape != (n, *self.shape) or self.a.dtype != self.dtype:
            raise CorruptFileError(
                f"holds {self.a.dtype} {self.a.shape}, the manifest says {self.dtype} {(n, *self.shape)}",
                path=path,
            )
        self.n = n

    def files(self) -> dict[str, str]:
        return {"file": self.path.name}

    def record(self) -> dict[str, Any]:
        """What the manifest stores about this store besides its files."""
        return {"storage": self.storage}

    def append(self, row: np.ndarray) -> None:
        self.a[self.n] = row
        self.n += 1

    def row(self, i: int) -> np.ndarray:
        """Row i, (...): a read-only view of the map."""
        return self.a[i]

    def rows(self, i0: int, i1: int) -> np.ndarray:
        """Rows i0 .. i1 - 1, (n, ...): a view."""
        return self.a[i0:i1]

    def close(self) -> None:
        self.a.flush()
        del self.a


class BlockRows(NpyRows):
    """A small key's (N, ...) rows as one zstd frame (``<name>.npy.zst``), held in memory once read."""

    storage = "zstd_block"

    def __init__(
        self,
        path: Path,
        n: int,
        dtype: np.dtype,
        shape: tuple[int, ...],
        *,
        write: bool = False,
        level: int = 19,
    ):
        self._zstd = zstandard_module()
        self.path, self.dtype, self.shape, self.level = path, np.dtype(dtype), tuple(shape), level
        _check_plain_dtype(self.dtype, path)
        if write:
            self.a, self.n = np.zeros((n, *self.shape), self.dtype), 0
            return
        nbytes = n * self.dtype.itemsize * int(np.prod(self.shape, dtype=np.int64))
        try:
            raw = self._zstd.ZstdDecompressor().decompress(path.read_bytes(), max_output_size=nbytes)
        except (OSError, self._zstd.ZstdError) as e:
            raise CorruptFileError(f"unreadable block ({type(e).__name__}: {e})", path=path) from None
        if len(raw) != nbytes:
            raise CorruptFileError(f"holds {len(raw)} bytes, expected {nbytes}", path=path)
        self.a = np.frombuffer(raw, self.dtype).reshape(n, *self.shape)  # read-only
        self.n = n

    def close(self) -> None:
        data = self._zstd.ZstdCompressor(level=self.level).compress(np.ascontiguousarray(self.a).tobytes())
        with open(self.path, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        del self.a


class ZstdRows:
    """Rows of one key compressed one by one (see the module docstring); ``keyframe_every`` 1 makes
    every row independent. Writing: ``append`` in row order, then ``close``."""

    storage = "zstd"

    def __init__(
        self,
        path: Path,
        n: int,
        dtype: np.dtype,
        shape: tuple[int, ...],
        *,
        write: bool = False,
        level: int = ZSTD_LEVEL,
        keyframe_every: int = 1,
    ):
        zstd = self._zstd = zstandard_module()
        self.path, self.dtype, self.shape = path, np.dtype(dtype), tuple(shape)
        self.offsets_path = path.with_suffix(".offsets.npy")
        self.nbytes = self.dtype.itemsize * int(np.prod(self.shape, dtype=np.int64))
        _check_plain_dtype(self.dtype, path)
        if not isinstance(keyframe_every, int) or isinstance(keyframe_every, bool) or keyframe_every < 1:
            raise CorruptFileError(f"keyframe_every {keyframe_every!r} is not a positive integer", path=path)
        self.keyframe_every, self.level = keyframe_every, level
        self._d = zstd.ZstdDecompressor()
        # (keyframe row, its dictionary's compressor or None when reading, decompressor), the last one used
        self._key: tuple[int, Any, Any] | None = None
        if write:
            self._c = zstd.ZstdCompressor(level=level)
            self._f = open(path, "w+b")  # noqa: SIM115 (closed in close())
            self.offsets = [0]
            return
        try:
            off = np.load(self.offsets_path, allow_pickle=False)
            self.blob = (
                np.memmap(path, dtype=np.uint8, mode="r") if path.stat().st_size else np.zeros(0, np.uint8)
            )
        except (OSError, ValueError) as e:
            raise CorruptFileError(f"unreadable row store ({type(e).__name__}: {e})", path=path) from None
        ok = off.dtype == np.int64 and off.shape == (n + 1,) and off[0] == 0 and off[-1] == len(self.blob)
        if not ok or np.any(np.diff(off) <= 0):
            raise CorruptFileError(
                f"offsets {off.dtype} {off.shape} do not describe {n} rows of a {len(self.blob)}-byte file",
                path=self.offsets_path,
            )
        self.offsets = off

    def files(self) -> dict[str, str]:
        return {"file": self.path.name, "offsets": self.offsets_path.name}

    def record(self) -> dict[str, Any]:
        """What the manifest stores about this store besides its files."""
        rec: dict[str, Any] = {"storage": self.storage}
        if self.keyframe_every > 1:
            rec["keyframe_every"] = self.keyframe_every
        return rec

    def _dictionary(self, k: int, raw: bytes | None = None) -> tuple[int, Any, Any]:
        """Keyframe row ``k``'s raw-content dictionary as (k, compressor when writing, decompressor);
        ``raw``: the row's bytes, when known."""
        if self._key is None or self._key[0] != k:
            raw = raw if raw is not None else self._decompress(k, None)
            d = self._zstd.ZstdCompressionDict(raw, dict_type=self._zstd.DICT_TYPE_RAWCONTENT)
            c = self._zstd.ZstdCompressor(level=self.level, dict_data=d) if hasattr(self, "_f") else None
            self._key = (k, c, self._zstd.ZstdDecompressor(dict_data=d))
        return self._key

    def _keyframe(self, i: int) -> int | None:
        """The keyframe row that row ``i`` is compressed against, or None for a keyframe."""
        k = i - i % self.keyframe_every
        return None if k == i else k

    def append(self, row: np.ndarray) -> None:
        raw = np.ascontiguousarray(row, dtype=self.dtype).tobytes()
        i = len(self.offsets) - 1
        k = self._keyframe(i)
        if k is None:
            data = self._c.compress(raw)
            if self.keyframe_every > 1:
                self._dictionary(i, raw)
        else:
            data = self._dictionary(k)[1].compress(raw)
        self._f.write(data)
        self.offsets.append(self.offsets[-1] + len(data))

    def _frame(self, i: int) -> bytes:
        if hasattr(self, "_f"):  # still writing: read back what was written
            self._f.flush()
            return os.pread(self._f.fileno(), self.offsets[i + 1] - self.offsets[i], self.offsets[i])
        return self.blob[self.offsets[i] : self.offsets[i + 1]]

    def _decompress(self, i: int, d) -> bytes:
        """Row i's bytes, with decompressor ``d`` (None: a row compressed on its own)."""
        d = d if d is not None else self._d
        try:
            raw = d.decompress(self._frame(i), max_output_size=self.nbytes)
        except self._zstd.ZstdError as e:
            raise CorruptFileError(f"row {i} is not a valid zstd frame ({e})", path=self.path) from None
        if len(raw) != self.nbytes:
            raise CorruptFileError(f"row {i} holds {len(raw)} bytes, expected {self.nbytes}", path=self.path)
        return raw

    def row(self, i: int) -> np.ndarray:
        """Row i, (...): a read-only array over the decompressed bytes."""
        k = self._keyframe(i)
        raw = self._decompress(i, None if k is None else self._dictionary(k)[2])
        if k is None and self.keyframe_every > 1:
            self._dictionary(i, raw)  # the rows after it in a window need it next
        return np.frombuffer(raw, self.dtype).reshape(self.shape)

    def close(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        del self._f
        self._key = None
        np.save(self.offsets_path, np.asarray(self.offsets, np.int64), allow_pickle=False)


def open_rows(root: Path, rec: dict[str, Any], n: int) -> NpyRows | BlockRows | ZstdRows:
    """The row store a manifest record describes (reading)."""
    try:
        dtype = np.dtype("uint8" if rec["encoding"] == "uint8" else rec["dtype"])
        shape, name, storage = tuple(int(s) for s in rec["shape"]), rec["file"], rec["storage"]
        keyframe_every = rec.get("keyframe_every", 1)
    except (KeyError, TypeError, ValueError) as e:
        raise CorruptFileError(f"bad array record {rec!r} ({e})", path=root / "manifest.json") from None
    plain_name(root, name)
    if storage == "npy":
        return NpyRows(root / name, n, dtype, shape)
    if storage == "zstd":
        return ZstdRows(root / name, n, dtype, shape, keyframe_every=keyframe_every)
    if storage == "zstd_block":
        return BlockRows(root / name, n, dtype, shape)
    raise CorruptFileError(
        f"unknown storage {storage!r}; expected npy, zstd_block or zstd", path=root / "manifest.json"
    )
