"""One packed log written token by token (``lady.data.pack`` packs a cache with it; the synthetic
world writes its packed form through it directly): 8-bit features checked exactly, atomic commit."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lady.data.checks import check_builder
from lady.data.errors import CacheError, SchemaMismatchError
from lady.data.packed import (
    CODECS,
    LOG_MANIFEST,
    PACKED_FORMAT,
    PACKED_VERSION,
    check_log_name,
)
from lady.data.rowstore import (
    FEATURE_KEYFRAME_EVERY,
    FEATURE_ZSTD_LEVEL,
    MIN_COMPRESSED_ROW_BYTES,
    ZSTD_LEVEL,
    BlockRows,
    NpyRows,
    ZstdRows,
    zstandard_module,
)
from lady.data.schema import (
    FEATURE_BUILDER,
    Profile,
)
from lady.utils.io import atomic_write_json

__all__ = ["PackedLogWriter", "Uint8Refusal", "UINT8_SCALES", "encode_uint8"]


# Feature keys that NAVSIM writes as k / scale for an integer k in [0, 255]: the camera strip is an 8-bit
# image / 255, the LiDAR histogram holds min(count, 5) / 5.
UINT8_SCALES = {"camera_feature": 255, "lidar_feature": 5}


def _luts(scale: int) -> list[np.ndarray]:
    """Candidate decode tables, (256,) float32: k / scale divided in float32 (torch's and numpy's
    ``codes.float() / scale``) and in float64 then rounded once (numpy's ``(hist / 5).astype(f32)``)."""
    k = np.arange(256)
    f32 = k.astype(np.float32) / np.float32(scale)
    f64 = (k / scale).astype(np.float32)
    return [f32] if np.array_equal(f32.view(np.int32), f64.view(np.int32)) else [f32, f64]


def encode_uint8(x: np.ndarray, luts: Sequence[np.ndarray], scale: int) -> tuple[np.ndarray, int] | str:
    """8-bit codes of ``x`` and the index of the table that decodes them bit for bit, or why none does."""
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


class PackedLogWriter:
    """Collects one log's tokens, in time order, and writes its packed directory atomically.

    ``add`` takes each token's builder dicts (``{builder: {key: tensor}}``, as ``cache.write_token``);
    every builder is checked against ``profile`` first. ``commit`` renames the finished directory into
    place; until then nothing under ``<out>/<log>`` changes.

    codec: ``"zstd"`` compresses each row of a key larger than 1 KiB; ``"none"`` keeps every key in a
        plain memory-mapped ``.npy`` (no dependency, several times larger).
    require_uint8: raise :class:`Uint8Refusal` (naming the token and key) instead of falling back to a
        float32 store when a camera / LiDAR tensor is not exact in 8 bits.
    """

    def __init__(
        self,
        out: str | os.PathLike,
        log: str,
        n_frames: int,
        profile: Profile,
        *,
        codec: str = "zstd",
        require_uint8: bool = False,
    ):
        if codec not in CODECS:
            raise ValueError(f"codec must be one of {CODECS}, got {codec!r}")
        if codec == "zstd":
            zstandard_module()  # fail before any work when the package is missing
        self.out, self.log, self.n, self.profile = Path(out), check_log_name(log), n_frames, profile
        self.codec, self.require_uint8 = codec, require_uint8
        self.out.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{log}.", suffix=".tmp", dir=self.out))
        self.tokens: list[str] = []
        self.stores: dict[tuple[str, str], NpyRows | ZstdRows] = {}
        self.specs: dict[tuple[str, str], dict[str, Any]] = {}
        self.luts: dict[tuple[str, str], list[np.ndarray]] = {}
        self.refusals: list[str] = []

    def _store(self, name: str, dtype: np.dtype, shape: tuple[int, ...], feature: bool) -> NpyRows | ZstdRows:
        big = np.dtype(dtype).itemsize * int(np.prod(shape, dtype=np.int64)) >= MIN_COMPRESSED_ROW_BYTES
        if self.codec == "zstd" and big:
            # features are read as windows of consecutive frames: compressed against a keyframe
            level, every = (FEATURE_ZSTD_LEVEL, FEATURE_KEYFRAME_EVERY) if feature else (ZSTD_LEVEL, 1)
            path = self.tmp / f"{name}.zst"
            return ZstdRows(path, self.n, dtype, shape, write=True, level=level, keyframe_every=every)
        if self.codec == "zstd":  # a small key: the whole log's rows as one zstd frame
            return BlockRows(self.tmp / f"{name}.npy.zst", self.n, dtype, shape, write=True)
        return NpyRows(self.tmp / f"{name}.npy", self.n, dtype, shape, write=True)

    def _start_key(self, builder: str, key: str, a: np.ndarray) -> None:
        spec: dict[str, Any] = {"dtype": a.dtype.str, "shape": list(a.shape), "encoding": "raw"}
        stored = a.dtype
        if builder == FEATURE_BUILDER and key in UINT8_SCALES and a.dtype == np.float32:
            spec.update(encoding="uint8", scale=UINT8_SCALES[key], lut=None)
            self.luts[builder, key] = _luts(UINT8_SCALES[key])
            stored = np.dtype(np.uint8)
        self.stores[builder, key] = self._store(
            f"{builder}.{key}", stored, a.shape, feature=builder == FEATURE_BUILDER
        )
        self.specs[builder, key] = spec

    def _to_raw(self, builder: str, key: str) -> None:
        """Re-store an 8-bit key as float32: decode the rows written so far with their table."""
        spec, codes = self.specs[builder, key], self.stores[builder, key]
        lut = self.luts[builder, key][spec["lut"] or 0]
        raw = self._store(f"{builder}.{key}.f32", np.dtype(np.float32), tuple(spec["shape"]), feature=True)
        for r in range(len(self.tokens)):
            raw.append(lut.take(codes.row(r)))
        codes.close()
        for f in codes.files().values():
            (self.tmp / f).unlink()
        self.stores[builder, key] = raw
        spec.update(encoding="raw", lut=None)
        spec.pop("scale")

    def add(self, token: str, builders: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
        """Append one token (the next in time order)."""
        if len(self.tokens) >= self.n:
            raise ValueError(f"log {self.log}: more than the {self.n} frames announced")
        for builder, data in builders.items():
            check_builder(data, builder, self.profile, token=token)
        keys = {(b, k) for b, d in builders.items() for k in d}
        if not self.tokens:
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
                got = encode_uint8(a, self.luts[b, k], spec["scale"])
                if isinstance(got, tuple) and spec["lut"] not in (None, got[1]):
                    got = "decoded by another table than the earlier frames"
                if isinstance(got, tuple):
                    self.stores[b, k].append(got[0])
                    spec["lut"] = got[1]
                    continue
                msg = f"{b}[{k!r}] is not an exact 8-bit image ({got})"
                if self.require_uint8:
                    raise Uint8Refusal(
                        msg + "; pack without --require-uint8 to store it as float32", token=token
                    )
                self.refusals.append(f"token {token} key {k}: {msg}; log {self.log} stores {k} as float32")
                self._to_raw(b, k)
            self.stores[b, k].append(a)
        self.tokens.append(token)

    def commit(self, **extra: Any) -> dict[str, Any]:
        """Flush, write the manifest, rename into ``<out>/<log>`` (replacing an older one); the manifest."""
        if len(self.tokens) != self.n:
            raise ValueError(f"log {self.log}: {len(self.tokens)} frames added, {self.n} announced")
        arrays: dict[str, dict[str, Any]] = {}
        for (b, k), spec in self.specs.items():
            store = self.stores[b, k]
            store.close()
            files = store.files()
            final = {kind: name.replace(".f32.", ".") for kind, name in files.items()}  # a re-stored key
            for kind, name in files.items():
                if name != final[kind]:
                    os.replace(self.tmp / name, self.tmp / final[kind])
            rec = {**final, **store.record(), **spec}
            if spec["encoding"] == "uint8":
                rec["lut"] = f"{b}.{k}.lut.npy"
                np.save(self.tmp / rec["lut"], self.luts[b, k][spec["lut"] or 0], allow_pickle=False)
            arrays.setdefault(b, {})[k] = rec
        self.stores.clear()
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
        """Drop an unfinished log (a no-op after ``commit``)."""
        for store in self.stores.values():
            with contextlib.suppress(OSError, ValueError, AttributeError):  # closed already
                store.close()
        self.stores.clear()
        shutil.rmtree(self.tmp, ignore_errors=True)
