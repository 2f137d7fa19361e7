"""Packed sequence shards: one directory of ``.npy`` arrays per log, frames stacked in time order.

A history window at NAVSIM resolution reads T camera tensors; from the gzip cache that is T gzip
decompressions of 3 MB float32 each. Here a log's frames are rows of one memory-mapped array, so a
window is a slice, and the camera and LiDAR are stored as 8-bit codes with a 256-entry float32 lookup
table (``lut[code]`` is bit for bit the value the cache holds; the packer checks that for every
tensor, and stores a key as raw float32 when a single frame of the log is not exact).

Layout (``python -m lady.data.pack`` writes it; docs/data.md)::

    <packed>/index.json  meta.json       carried over from the gzip cache
    <packed>/packed.json                 {"format": "lady-packed", "version": 1, "logs": [...]}, written last
    <packed>/<log>/manifest.json         tokens, and per builder and key: file, dtype, frame shape, encoding
    <packed>/<log>/<builder>.<key>.npy   (N, ...) one row per token, in the index's order
    <packed>/<log>/<builder>.<key>.lut.npy   (256,) float32 for a key stored as 8-bit codes

Reading uses ``np.load(..., mmap_mode="r", allow_pickle=False)``: an ``.npy`` file is a header and raw
bytes, so nothing read from a packed store can execute code. Rows come out as the same tensors the
gzip cache's :class:`~lady.data.datasets.TokenReader` gives, so batches are identical bit for bit.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lady.data.cache import atomic_write_json, check_builder
from lady.data.collate import collate_windows
from lady.data.datasets import FEATURE_KEYS, TokenReader
from lady.data.errors import CacheError, CorruptFileError, IndexInvalidError, SchemaMismatchError
from lady.data.index import CacheIndex, read_index
from lady.data.schema import FEATURE_BUILDER, METRIC_BUILDER, Profile
from lady.data.windows import HistoryWindowDataset

__all__ = [
    "PACKED_FILE",
    "PACKED_FORMAT",
    "PACKED_VERSION",
    "UINT8_SCALES",
    "Decoder",
    "EncodedFrames",
    "PackedLogWriter",
    "PackedTokenReader",
    "PackedWindowDataset",
    "collate_packed_windows",
    "Uint8Refusal",
    "is_packed",
    "open_packed",
    "read_log_manifest",
    "write_packed_root",
]

PACKED_FILE = "packed.json"
PACKED_FORMAT = "lady-packed"
PACKED_VERSION = 1
LOG_MANIFEST = "manifest.json"
# Feature keys that NAVSIM writes as k / scale for an integer k in [0, 255]: the camera strip is an 8-bit
# image / 255, the LiDAR histogram holds min(count, 5) / 5.
UINT8_SCALES = {"camera_feature": 255, "lidar_feature": 5}


def is_packed(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds a complete packed store (its ``packed.json``)."""
    return (Path(path) / PACKED_FILE).is_file()


def _luts(scale: int) -> list[np.ndarray]:
    """Candidate decode tables, (256,) float32: k / scale divided in float32 (torch's and numpy's
    ``codes.float() / scale``) and in float64 then rounded once to float32 (``(hist / 5).astype(f32)``)."""
    k = np.arange(256)
    f32 = k.astype(np.float32) / np.float32(scale)
    f64 = (k / scale).astype(np.float32)
    return [f32] if np.array_equal(f32.view(np.int32), f64.view(np.int32)) else [f32, f64]


def _encode_uint8(x: np.ndarray, luts: Sequence[np.ndarray], scale: int) -> tuple[np.ndarray, int] | str:
    """8-bit codes of ``x`` and the table that decodes them exactly, or why ``x`` is not 8-bit."""
    y = np.rint(x.astype(np.float64) * scale)
    if not (y.min() >= 0 and y.max() <= 255):
        return f"values outside [0, {255 / scale:g}]"
    codes = y.astype(np.uint8)
    for i, lut in enumerate(luts):
        # compare bit patterns: -0.0 and 0.0 differ, and a NaN never passes
        if np.array_equal(lut.take(codes).view(np.int32), x.view(np.int32)):
            return codes, i
    bad = int(np.count_nonzero(luts[0].take(codes) != x))
    dev = float(np.abs(luts[0].take(codes).astype(np.float64) - x).max()) * scale
    return f"{bad} values off the k/{scale} grid (up to {dev:.3g}/{scale})"


class Uint8Refusal(CacheError):
    """A feature that should be 8-bit is not exactly ``k / scale`` (raised with ``require_uint8``)."""


# ---------------------------------------------------------------------------------------------- writing


class PackedLogWriter:
    """Collects one log's tokens, in time order, and writes its packed directory atomically.

    ``add`` takes each token's builder dicts (``{builder: {key: tensor}}``, as ``cache.write_token``);
    every builder is checked against ``profile`` first. ``commit`` renames the finished directory into
    place; until then nothing under ``<out>/<log>`` changes.

    require_uint8: raise :class:`Uint8Refusal` (naming the token and key) instead of falling back to a
        raw float32 store when a camera / LiDAR tensor is not exact in 8 bits.
    """

    def __init__(
        self,
        out: str | os.PathLike,
        log: str,
        n_frames: int,
        profile: Profile,
        *,
        require_uint8: bool = False,
    ):
        if not log or "/" in log or "\\" in log or log.startswith(".") or log in (PACKED_FILE,):
            raise ValueError(f"log name {log!r} cannot be a directory name of a packed store")
        self.out, self.log, self.n, self.profile = Path(out), log, n_frames, profile
        self.require_uint8 = require_uint8
        self.out.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{log}.", suffix=".tmp", dir=self.out))
        self.tokens: list[str] = []
        self.arrays: dict[tuple[str, str], np.ndarray] = {}  # (builder, key) -> (N, ...) memmap
        self.specs: dict[tuple[str, str], dict[str, Any]] = {}
        self.luts: dict[tuple[str, str], list[np.ndarray]] = {}
        self.refusals: list[str] = []

    def _file(self, builder: str, key: str, suffix: str = ".npy") -> Path:
        return self.tmp / f"{builder}.{key}{suffix}"

    def _open(self, builder: str, key: str, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
        return np.lib.format.open_memmap(
            self._file(builder, key), mode="w+", dtype=dtype, shape=(self.n, *shape)
        )

    def _start_key(self, builder: str, key: str, a: np.ndarray) -> None:
        spec: dict[str, Any] = {"dtype": a.dtype.str, "shape": list(a.shape), "encoding": "raw"}
        if builder == FEATURE_BUILDER and key in UINT8_SCALES and a.dtype == np.float32:
            spec.update(encoding="uint8", scale=UINT8_SCALES[key], lut=None)
            self.luts[builder, key] = _luts(UINT8_SCALES[key])
            self.arrays[builder, key] = self._open(builder, key, np.dtype(np.uint8), a.shape)
        else:
            self.arrays[builder, key] = self._open(builder, key, a.dtype, a.shape)
        self.specs[builder, key] = spec

    def _to_raw(self, builder: str, key: str, row: int) -> None:
        """Re-store an 8-bit key as float32: decode the rows written so far with their table."""
        spec, codes = self.specs[builder, key], self.arrays[builder, key]
        lut = self.luts[builder, key][spec["lut"] or 0]
        path = self._file(builder, key)
        raw = self._open(builder, key + ".f32", np.dtype(np.float32), tuple(spec["shape"]))
        for r in range(row):
            raw[r] = lut.take(codes[r])
        del codes
        os.replace(self._file(builder, key + ".f32"), path)
        self.arrays[builder, key] = raw
        spec.update(encoding="raw", lut=None)
        spec.pop("scale")

    def add(self, token: str, builders: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
        row = len(self.tokens)
        if row >= self.n:
            raise ValueError(f"log {self.log}: more than the {self.n} frames announced")
        for builder, data in builders.items():
            check_builder(data, builder, self.profile, token=token)
        keys = {(b, k) for b, d in builders.items() for k in d}
        if row == 0:
            for b, d in builders.items():
                for k, t in d.items():
                    if t.dtype == torch.bfloat16:
                        raise SchemaMismatchError(
                            f"{b}[{k!r}] is bfloat16, which .npy cannot hold; cast it before packing",
                            token=token,
                        )
                    self._start_key(b, k, t.detach().cpu().numpy())
        elif keys != set(self.specs):
            diff = sorted(keys ^ set(self.specs))
            raise SchemaMismatchError(
                f"log {self.log}: keys {diff} are not in every token's builder files; a packed log stores "
                "the same keys for every frame",
                token=token,
            )
        for (b, k), spec in self.specs.items():
            a = builders[b][k].detach().cpu().numpy()
            if a.dtype.str != spec["dtype"] or list(a.shape) != spec["shape"]:
                raise SchemaMismatchError(
                    f"{b}[{k!r}] is {a.dtype} {a.shape}, but earlier frames of log {self.log} are "
                    f"{np.dtype(spec['dtype'])} {tuple(spec['shape'])}",
                    token=token,
                )
            if spec["encoding"] == "uint8":
                got = _encode_uint8(a, self.luts[b, k], spec["scale"])
                if isinstance(got, tuple) and spec["lut"] not in (None, got[1]):
                    got = "decoded by another table than earlier frames"
                if isinstance(got, str):
                    msg = f"{b}[{k!r}] is not an exact 8-bit image ({got})"
                    if self.require_uint8:
                        raise Uint8Refusal(msg + "; pass it through without --require-uint8", token=token)
                    self.refusals.append(
                        f"token {token} key {k}: {msg}; log {self.log} stores {k} as float32"
                    )
                    self._to_raw(b, k, row)
                else:
                    self.arrays[b, k][row] = got[0]
                    spec["lut"] = got[1]
                    continue
            self.arrays[b, k][row] = a
        self.tokens.append(token)

    def commit(self, **extra: Any) -> dict[str, Any]:
        """Flush, write the manifest, rename into ``<out>/<log>`` (replacing an older one); the manifest."""
        if len(self.tokens) != self.n:
            raise ValueError(f"log {self.log}: {len(self.tokens)} frames added, {self.n} announced")
        arrays: dict[str, dict[str, Any]] = {}
        for (b, k), spec in self.specs.items():
            a = self.arrays[b, k]
            a.flush()
            rec = {"file": f"{b}.{k}.npy", **spec}
            if spec["encoding"] == "uint8":
                np.save(self._file(b, k, ".lut.npy"), self.luts[b, k][spec["lut"] or 0], allow_pickle=False)
                rec["lut"] = f"{b}.{k}.lut.npy"
            arrays.setdefault(b, {})[k] = rec
        self.arrays.clear()
        for p in self.tmp.iterdir():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
        man = {
            "format": PACKED_FORMAT,
            "version": PACKED_VERSION,
            "log": self.log,
            "tokens": self.tokens,
            "builders": arrays,
            "refusals": self.refusals,
            **extra,
        }
        atomic_write_json(self.tmp / LOG_MANIFEST, man)
        dst = self.out / self.log
        if dst.exists():  # an older packing of this log (the cache changed): replace it
            old = Path(tempfile.mkdtemp(prefix=f".{self.log}.", suffix=".old", dir=self.out))
            os.replace(dst, old / "x")
            os.replace(self.tmp, dst)
            shutil.rmtree(old)
        else:
            os.replace(self.tmp, dst)
        return man

    def abort(self) -> None:
        self.arrays.clear()
        shutil.rmtree(self.tmp, ignore_errors=True)


def read_log_manifest(packed: str | os.PathLike, log: str) -> dict[str, Any] | None:
    """The manifest of a completely written packed log, else None."""
    path = Path(packed) / log / LOG_MANIFEST
    try:
        man = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    ok = isinstance(man, dict) and man.get("format") == PACKED_FORMAT and man.get("version") == PACKED_VERSION
    return man if ok else None


def write_packed_root(packed: str | os.PathLike, logs: Sequence[str], **extra: Any) -> Path:
    """Write ``packed.json`` (last: it declares the store complete)."""
    path = Path(packed) / PACKED_FILE
    atomic_write_json(
        path, {"format": PACKED_FORMAT, "version": PACKED_VERSION, "logs": sorted(logs), **extra}
    )
    return path


# ---------------------------------------------------------------------------------------------- reading


class Decoder:
    """Decodes 8-bit codes with a (256,) float32 table, bit for bit.

    ``codes / scale`` in float32 is the fast path (vectorised division); it is used only when it
    reproduces the table for all 256 codes, else the table is gathered (``lut.take``).
    """

    def __init__(self, lut: np.ndarray, scale: int | None):
        self.lut = lut
        self.scale = None
        if scale:
            k = np.arange(256, dtype=np.uint8)
            if np.array_equal(
                np.divide(k, np.float32(scale), dtype=np.float32).view(np.int32), lut.view(np.int32)
            ):
                self.scale = np.float32(scale)

    def __call__(self, codes: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """codes (...) uint8 -> (...) float32, written into ``out`` when given."""
        if out is None:
            out = np.empty(codes.shape, np.float32)
        if self.scale is not None:
            return np.divide(codes, self.scale, out=out, dtype=np.float32)
        return np.take(self.lut, codes, out=out)


class _PackedLog:
    """One log's arrays, memory-mapped on first use (per process)."""

    def __init__(self, root: Path, log: str, profile: Profile):
        self.dir = root / log
        man = read_log_manifest(root, log)
        if man is None:
            raise CorruptFileError(
                f"packed log {log} has no valid {LOG_MANIFEST} (format {PACKED_FORMAT} v{PACKED_VERSION}); "
                "re-run `python -m lady.data.pack`, which rewrites unfinished logs",
                path=self.dir / LOG_MANIFEST,
            )
        self.row = {t: i for i, t in enumerate(man["tokens"])}
        self.arrays: dict[str, dict[str, tuple[np.ndarray, Decoder | None]]] = {}
        for builder, keys in man["builders"].items():
            out = {}
            for key, rec in keys.items():
                out[key] = (self._load(rec["file"], len(self.row)), None)
                if rec["encoding"] == "uint8":
                    lut = self._load(rec["lut"], None)
                    if lut.dtype != np.float32 or lut.shape != (256,):
                        raise CorruptFileError(f"{rec['lut']} is not a (256,) float32 table", path=self.dir)
                    out[key] = (out[key][0], Decoder(np.ascontiguousarray(lut), rec.get("scale")))
            self.arrays[builder] = out
            # shapes and dtypes against the profile, from one decoded row (every row has them)
            if out:
                check_builder(self._row(builder, 0), builder, profile, path=self.dir, check_finite=False)

    def _load(self, name: str, rows: int | None) -> np.ndarray:
        path = self.dir / name
        try:
            a = np.load(path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as e:
            raise CorruptFileError(f"unreadable .npy ({type(e).__name__}: {e})", path=path) from None
        if rows is not None and (a.ndim == 0 or a.shape[0] != rows):
            raise CorruptFileError(f"holds {a.shape[:1]} rows, the manifest lists {rows} tokens", path=path)
        return a

    def _row(self, builder: str, i: int) -> dict[str, torch.Tensor]:
        out = {}
        for key, (a, lut) in self.arrays[builder].items():
            v = lut(a[i]) if lut is not None else np.array(a[i])  # a copy: never a view of the map
            out[key] = torch.from_numpy(v)
        return out

    def read(self, builder: str, token: str) -> dict[str, torch.Tensor]:
        i = self.row.get(token)
        if i is None or builder not in self.arrays:
            what = f"token {token}" if i is None else f"builder {builder}"
            raise IndexInvalidError(
                f"packed log has no {what}; re-pack the cache", path=self.dir, token=token
            )
        return self._row(builder, i)


class PackedTokenReader(TokenReader):
    """:class:`TokenReader` over a packed store: the same tensors, read from memory-mapped rows.

    Builder files were checked when they were packed; here each log's shapes and dtypes are checked
    once, when the log is first opened. Pickling (DataLoader workers under spawn) drops the maps.
    """

    def __init__(
        self, packed_dir: str | os.PathLike, profile: Profile, *, has_metric: bool, frame_cache: int = 0
    ):
        super().__init__(packed_dir, profile, has_metric=has_metric, check=False, frame_cache=frame_cache)
        self._logs: dict[str, _PackedLog] = {}

    def log(self, log: str) -> _PackedLog:
        if log not in self._logs:
            self._logs[log] = _PackedLog(self.cache_dir, log, self.profile)
        return self._logs[log]

    def _read(self, log: str, token: str, builder: str) -> dict[str, torch.Tensor]:
        return self.log(log).read(builder, token)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_logs"] = {}
        return state


def open_packed(
    packed_dir: str | os.PathLike, profile: Profile, *, load_metric: bool, frame_cache: int = 0
) -> tuple[CacheIndex, PackedTokenReader]:
    """The index and a reader of a packed store; raises naming the directory when it is not one."""
    packed_dir = Path(packed_dir)
    if not is_packed(packed_dir):
        raise IndexInvalidError(
            f"{packed_dir} is not a packed store (no {PACKED_FILE}); write one with "
            f"`python -m lady.data.pack --cache <gzip cache> --out {packed_dir}` or set data.format=gzip",
            path=packed_dir / PACKED_FILE,
        )
    index = read_index(packed_dir, check_tokens=False)
    first = read_log_manifest(packed_dir, next(iter(index.logs)))
    has_metric = load_metric and first is not None and METRIC_BUILDER in first.get("builders", {})
    reader = PackedTokenReader(packed_dir, profile, has_metric=has_metric, frame_cache=frame_cache)
    for log, entry in index.logs.items():
        man = read_log_manifest(packed_dir, log)
        if man is None:
            raise CorruptFileError(
                f"packed log {log} has no valid {LOG_MANIFEST}; re-run `python -m lady.data.pack`",
                path=packed_dir / log / LOG_MANIFEST,
            )
        rows = set(man["tokens"])
        missing = [t for t in entry.tokens if t not in rows]
        if missing:
            raise IndexInvalidError(
                f"index.json names {len(missing)} token(s) of log {log} that its packed directory lacks, "
                f"first {missing[0]}; re-pack the cache",
                path=packed_dir / log,
                token=missing[0],
            )
    return index, reader


# ---------------------------------------------------------------------------------------------- windows


class EncodedFrames:
    """The last ``len(rows)`` of a window's ``frames`` frames of one feature key, not yet decoded.

    rows: (n, ...) stored rows (8-bit codes, or float32 for a raw key), a view of the memory map.
    :func:`collate_packed_windows` decodes them straight into the batch tensor (zero-filled at the front
    like the gzip path's missing history), so a window is written once instead of stacked twice.
    """

    __slots__ = ("rows", "decoder", "frames")

    def __init__(self, rows: np.ndarray, decoder: Decoder | None, frames: int):
        self.rows, self.decoder, self.frames = rows, decoder, frames

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return tuple(self.rows.shape[1:])

    def decode_into(self, out: np.ndarray) -> None:
        """Write the window, (frames, ...) float32, into ``out``."""
        n = len(self.rows)
        out[: self.frames - n] = 0
        if self.decoder is not None:
            self.decoder(self.rows, out[self.frames - n :])
        else:
            out[self.frames - n :] = self.rows

    def decode(self) -> torch.Tensor:
        """(frames, ...) float32."""
        out = torch.empty((self.frames, *self.frame_shape), dtype=torch.float32)
        self.decode_into(out.numpy())
        return out


class PackedWindowDataset(HistoryWindowDataset):
    """:class:`HistoryWindowDataset` over a packed store: each feature key of a window is one slice of
    the log's array. Samples hold :class:`EncodedFrames`; use ``collate_fn`` (the DataModule does),
    which gives the gzip path's batch bit for bit. Every packed frame was checked when it was packed,
    so no history frame is ever unreadable here.
    """

    reader: PackedTokenReader

    def _load(self, idx: int) -> dict[str, Any]:
        lg, i, hist = self.samples[idx]
        entry = self.index.logs[lg]
        T = self.history_frames
        n = min(hist, T - 1) + 1  # frames read: the current one and its reachable history
        token = entry.tokens[i]
        sample: dict[str, Any] = dict(self.reader.targets(lg, token))
        if self.reader.has_metric:
            sample["metric"] = self.reader.metric(lg, token)
        plog = self.reader.log(lg)
        rows = [plog.row[t] for t in entry.tokens[i - n + 1 : i + 1]]
        consecutive = rows[-1] - rows[0] == n - 1
        for old, new in FEATURE_KEYS.items():
            a, decoder = plog.arrays[FEATURE_BUILDER][old]
            part = a[rows[0] : rows[-1] + 1] if consecutive else a[rows]  # (n, ...)
            sample[new] = EncodedFrames(part, decoder, T)
        valid = torch.zeros(T, dtype=torch.bool)
        valid[T - n :] = True
        sample["valid"] = valid  # (T,)
        sample["token"] = token
        sample["log"] = lg
        sample["scenario"] = entry.scenario_of(i)
        return sample

    @staticmethod
    def collate_fn(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
        return collate_packed_windows(samples)


def collate_packed_windows(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """:func:`~lady.data.collate.collate_windows` for samples holding :class:`EncodedFrames`: those keys
    are decoded into one (B, T, ...) float32 tensor each; the batch is the gzip path's, key order too."""
    if not samples:
        raise ValueError("collate_packed_windows got an empty list of samples")
    encoded = [k for k, v in samples[0].items() if isinstance(v, EncodedFrames)]
    rest = collate_windows([{k: v for k, v in s.items() if k not in encoded} for s in samples])
    out: dict[str, Any] = {}
    for key in samples[0]:
        if key not in encoded:
            out[key] = rest[key]
            continue
        first: EncodedFrames = samples[0][key]
        batch = torch.empty((len(samples), first.frames, *first.frame_shape), dtype=torch.float32)
        view = batch.numpy()
        for b, s in enumerate(samples):
            s[key].decode_into(view[b])
        out[key] = batch  # (B, T, ...)
    return out
