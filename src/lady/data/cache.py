"""NAVSIM training-cache I/O: ``<cache>/<log>/<token>/<builder>.gz`` (gzip level 1, pickled tensor dict).

Reading goes through :mod:`lady.data.unpickle` (tensors, arrays and builtins only) and never opens a
cache file for writing. Writes are atomic (temporary file in the same directory, then ``os.replace``)
so an interrupted writer never leaves a half-written token behind.

Writers for producers of caches (the synthetic world, converters)::

    write_token(cache_dir, log, token, {"transfuser_feature": {...}, "transfuser_target": {...}})
    write_index(cache_dir, {log: {"tokens": [...], "timestamps_us": [...], "scenario": [...]}})
    write_meta(cache_dir, "tiny")
"""

from __future__ import annotations

import gzip
import os
import pickle
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from lady.data.checks import check_builder
from lady.data.errors import (
    CacheError,
    CacheTooLargeError,
    CorruptFileError,
    MissingBuilderError,
    SchemaMismatchError,
    UnsafePickleError,
)
from lady.data.schema import (
    FRAME_INTERVAL_S,
    INDEX_FILE,
    META_FILE,
    REQUIRED_BUILDERS,
    SCHEMA_VERSION,
    Profile,
    get_profile,
)
from lady.data.unpickle import ReadLimits, check_file_size, default_limits, gunzip_limited, restricted_loads
from lady.utils.io import atomic_write_bytes, atomic_write_json

__all__ = [
    "builder_path",
    "dump_builder",
    "read_builder",
    "load_token",
    "write_token",
    "write_index",
    "write_meta",
]


def builder_path(cache_dir: str | os.PathLike, log: str, token: str, builder: str) -> Path:
    return Path(cache_dir) / log / token / f"{builder}.gz"


# ----------------------------------------------------------------------------- writing


def dump_builder(path: str | os.PathLike, data: dict[str, torch.Tensor], *, fsync: bool = True) -> None:
    """Write one builder file exactly as NAVSIM's dataset caching does (gzip level 1 + pickle).

    ``fsync``: see :func:`atomic_write_bytes`.
    """
    payload = gzip.compress(pickle.dumps(data), compresslevel=1, mtime=0)
    atomic_write_bytes(path, payload, fsync=fsync)


def _compact(t: torch.Tensor) -> torch.Tensor:
    # pickling a view stores its whole base storage; clone so a slice of a big tensor stays small
    t = t.detach().cpu()
    if t.untyped_storage().nbytes() != t.numel() * t.element_size() or not t.is_contiguous():
        t = t.clone(memory_format=torch.contiguous_format)
    return t


def write_token(
    cache_dir: str | os.PathLike,
    log: str,
    token: str,
    builder_dicts: Mapping[str, Mapping[str, torch.Tensor]],
    *,
    fsync: bool = True,
) -> None:
    """Write one token's builder files, ``{builder_name: {key: tensor}}``, each atomically.

    Tensors are written unbatched and as given (NAVSIM dtypes: see ``schema.ACCEPTED_DTYPES``).
    ``fsync=False``: no flush per file (see :func:`atomic_write_bytes`); the caller flushes before it
    declares the token complete.
    """
    for builder, data in builder_dicts.items():
        bad = [k for k, v in data.items() if not isinstance(v, torch.Tensor)]
        if bad:
            raise TypeError(
                f"write_token({log}/{token}): builder {builder!r} keys {bad} are not torch tensors"
            )
        dump_builder(
            builder_path(cache_dir, log, token, builder),
            {k: _compact(v) for k, v in data.items()},
            fsync=fsync,
        )


def write_index(
    cache_dir: str | os.PathLike,
    logs: Mapping[str, Mapping[str, Sequence]],
    frame_interval_s: float = FRAME_INTERVAL_S,
) -> Path:
    """Write ``<cache>/index.json`` atomically; returns its path.

    logs: ``{log: {"tokens": [str], "timestamps_us": [int], "scenario": [str] (optional)}}`` with tokens in
    time order (strictly increasing timestamps, microseconds).
    """
    out: dict[str, dict[str, list]] = {}
    for log, entry in logs.items():
        tokens = [str(t) for t in entry["tokens"]]
        stamps = [int(t) for t in entry["timestamps_us"]]
        if len(tokens) != len(stamps):
            raise ValueError(
                f"write_index: log {log!r} has {len(tokens)} tokens but {len(stamps)} timestamps"
            )
        if any(b <= a for a, b in zip(stamps, stamps[1:])):
            raise ValueError(
                f"write_index: log {log!r} timestamps are not strictly increasing; sort tokens by time"
            )
        if len(set(tokens)) != len(tokens):
            raise ValueError(f"write_index: log {log!r} lists a token twice")
        rec: dict[str, list] = {"tokens": tokens, "timestamps_us": stamps}
        if entry.get("scenario") is not None:
            scenario = [str(s) for s in entry["scenario"]]
            if len(scenario) != len(tokens):
                raise ValueError(
                    f"write_index: log {log!r} has {len(scenario)} scenario tags for {len(tokens)} tokens"
                )
            rec["scenario"] = scenario
        out[str(log)] = rec
    path = Path(cache_dir) / INDEX_FILE
    index = {"version": SCHEMA_VERSION, "frame_interval_s": float(frame_interval_s), "logs": out}
    atomic_write_json(path, index)
    return path


def write_meta(
    cache_dir: str | os.PathLike,
    profile: Profile | str,
    frame_interval_s: float = FRAME_INTERVAL_S,
    **extra: Any,
) -> Path:
    """Write ``<cache>/meta.json`` (profile name, resolutions, pixel sizes, frame interval) atomically."""
    prof = get_profile(profile) if isinstance(profile, str) else profile
    meta = {
        **extra,
        **prof.to_meta(),
        "version": SCHEMA_VERSION,
        "profile": prof.name,
        "frame_interval_s": float(frame_interval_s),
    }
    path = Path(cache_dir) / META_FILE
    atomic_write_json(path, meta)
    return path


# ----------------------------------------------------------------------------- reading


def read_builder(
    path: str | os.PathLike, *, token: str | None = None, limits: ReadLimits | None = None
) -> dict[str, torch.Tensor]:
    """Read one builder file into a dict of tensors. Raises a :class:`CacheError` naming the file.

    limits: the file-size and inflated-size caps (:class:`lady.data.unpickle.ReadLimits`; default
    :func:`lady.data.unpickle.default_limits`); over them, :class:`CacheTooLargeError`.
    """
    path = Path(path)
    limits = limits or default_limits()
    try:
        check_file_size(path, limits)
        raw = path.read_bytes()
    except FileNotFoundError:
        raise MissingBuilderError(f"builder file {path.name} is missing", path=path, token=token) from None
    except CacheError as e:
        raise type(e)(e.reason, path=path, token=token) from None
    except (IsADirectoryError, PermissionError, OSError) as e:
        raise CorruptFileError(f"cannot be read ({type(e).__name__}: {e})", path=path, token=token) from None
    try:
        payload = gunzip_limited(raw, limits, source=str(path))
    except CacheTooLargeError as e:
        raise CacheTooLargeError(e.reason, path=path, token=token) from None
    except (CorruptFileError, EOFError, OSError) as e:
        reason = e.reason if isinstance(e, CacheError) else f"{type(e).__name__}: {e}"
        raise CorruptFileError(
            f"not a complete gzip file ({reason}); expected gzip(pickle(dict of tensors)): "
            "re-create this token",
            path=path,
            token=token,
        ) from None
    try:
        data = restricted_loads(payload, source=str(path))
    except UnsafePickleError as e:
        raise UnsafePickleError(e.reason, path=path, token=token) from None
    except CacheTooLargeError as e:
        raise CacheTooLargeError(e.reason, path=path, token=token) from None
    except MemoryError:
        raise CacheTooLargeError(
            "its pickle asked for more memory than is free; not a cache file", path=path, token=token
        ) from None
    except Exception as e:  # a damaged pickle can raise almost anything
        raise CorruptFileError(
            f"unreadable pickle ({type(e).__name__}: {e}); expected a pickled dict of tensors",
            path=path,
            token=token,
        ) from None
    if not isinstance(data, dict) or not all(isinstance(v, torch.Tensor) for v in data.values()):
        kinds = sorted({type(v).__name__ for v in data.values()}) if isinstance(data, dict) else None
        raise SchemaMismatchError(
            f"expected a dict of torch tensors, got {type(data).__name__}"
            + (f" of {kinds}" if kinds else ""),
            path=path,
            token=token,
        )
    return data


def load_token(
    cache_dir: str | os.PathLike,
    log: str,
    token: str,
    builders: Iterable[str] = REQUIRED_BUILDERS,
    *,
    profile: Profile | None = None,
) -> dict[str, torch.Tensor]:
    """Read a token's builder files and merge them with ``dict.update`` (as NAVSIM's loader does).

    With ``profile`` each builder is checked (:func:`check_builder`). A missing file raises
    :class:`MissingBuilderError`.
    """
    builders = tuple(builders)
    merged: dict[str, torch.Tensor] = {}
    for builder in builders:
        path = builder_path(cache_dir, log, token, builder)
        if not path.is_file():
            raise MissingBuilderError(
                f"token directory lacks {path.name}; every token needs "
                f"{', '.join(f'{b}.gz' for b in builders)}",
                path=path,
                token=token,
            )
        data = read_builder(path, token=token)
        if profile is not None:
            check_builder(data, builder, profile, path=path, token=token)
        merged.update(data)
    return merged
