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
import json
import os
import pickle
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lady.data.errors import (
    CacheError,
    CacheTooLargeError,
    CorruptFileError,
    MissingBuilderError,
    NonFiniteError,
    OutOfRangeError,
    SchemaMismatchError,
    UnsafePickleError,
)
from lady.data.schema import (
    ACCEPTED_DTYPES,
    CLASS_IDS,
    FEATURE_BUILDER,
    FRAME_INTERVAL_S,
    INDEX_FILE,
    MAX_ABS_HEADING,
    MAX_ABS_M,
    MAX_STEP_M,
    META_FILE,
    METRIC_BUILDER,
    METRIC_V1_NUM_STATES,
    REQUIRED_BUILDERS,
    SCHEMA_VERSION,
    TARGET_BUILDER,
    VALUE_RANGES,
    Profile,
    get_profile,
)
from lady.data.unpickle import ReadLimits, check_file_size, default_limits, gunzip_limited, restricted_loads

__all__ = [
    "builder_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "dump_builder",
    "read_builder",
    "load_token",
    "check_builder",
    "expected_shapes",
    "write_token",
    "write_index",
    "write_meta",
]


def builder_path(cache_dir: str | os.PathLike, log: str, token: str, builder: str) -> Path:
    return Path(cache_dir) / log / token / f"{builder}.gz"


# ----------------------------------------------------------------------------- writing


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename.

    ``fsync=False`` skips flushing the file to disk before the rename: the rename stays atomic, but after
    a power loss the file may be empty. Writers of many files use it and flush once before writing the
    manifest that declares them complete (``os.sync()``; the synthetic world does).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as JSON, atomically."""
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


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


def expected_shapes(profile: Profile, builder: str) -> dict[str, tuple[int, ...]]:
    """Key -> shape a builder file holds at ``profile``."""
    if builder == FEATURE_BUILDER:
        return profile.feature_shapes()
    if builder == TARGET_BUILDER:
        return profile.target_shapes()
    if builder == METRIC_BUILDER:
        return profile.metric_shapes()
    raise ValueError(f"unknown builder {builder!r}; expected one of {REQUIRED_BUILDERS + (METRIC_BUILDER,)}")


_F32_MAX = float(np.finfo(np.float32).max)


def _numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().float().numpy() if t.dtype == torch.bfloat16 else t.detach().numpy()


def _count_non_finite(t: torch.Tensor) -> int:
    """Elements that are NaN/inf once cast to float32, the batch dtype (a float64 1e39 counts)."""
    # numpy, not torch: torch.isfinite on a small CPU tensor can cost ~1000x more under thread contention.
    # min / max are fast tests (NaN propagates); only a failed test pays for the exact count.
    a = _numpy(t)
    if a.size == 0:
        return 0
    with np.errstate(over="ignore", invalid="ignore"):
        lo, hi = a.min(), a.max()
        if lo >= -_F32_MAX and hi <= _F32_MAX:
            return 0
        return int((~np.isfinite(a.astype(np.float32))).sum())


def _range_problem(key: str, t: torch.Tensor) -> str | None:
    """What is wrong with the (finite) values of ``key``, or None (ranges of ``schema``)."""
    if key in CLASS_IDS:
        n = CLASS_IDS[key]
        a = _numpy(t)
        if a.size and (a.min() < 0 or a.max() >= n):
            return f"holds class ids in [{a.min():g}, {a.max():g}], expected 0 ... {n - 1}"
        if t.is_floating_point() and a.size and not np.array_equal(a, np.floor(a)):
            return "holds class ids that are not whole numbers"
        return None
    if key == "trajectory":
        a = _numpy(t).astype(np.float64)  # (8, 3) x, y, heading
        if np.abs(a[:, :2]).max(initial=0) > MAX_ABS_M:
            return f"has positions beyond {MAX_ABS_M:g} m"
        if np.abs(a[:, 2]).max(initial=0) > MAX_ABS_HEADING:
            return f"has headings beyond {MAX_ABS_HEADING:g} rad"
        xy = np.concatenate([np.zeros((1, 2)), a[:, :2]])  # from the ego (origin) on
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1).max(initial=0)
        if step > MAX_STEP_M:
            return f"has a step of {step:.1f} m between poses (0.5 s), expected <= {MAX_STEP_M:g} m"
        return None
    if key in VALUE_RANGES:
        lo, hi = VALUE_RANGES[key]
        a = _numpy(t)
        if a.size and (a.min() < lo or a.max() > hi):
            return f"has values in [{a.min():g}, {a.max():g}], expected within [{lo:g}, {hi:g}]"
        if key == "drivable_origin_res" and not a[2] > 0:
            return f"has resolution {a[2]:g}, expected > 0 m"
    return None


def _is_v1_metric_shape(builder: str, key: str, got: tuple[int, ...], want: tuple[int, ...]) -> bool:
    """A version-1 metric record's objects (41 states instead of 50): accepted, padded on reading."""
    if builder != METRIC_BUILDER or key not in ("objects", "objects_valid") or len(got) != len(want):
        return False
    time_axis = 1
    return got[time_axis] == METRIC_V1_NUM_STATES and got[:1] + got[2:] == want[:1] + want[2:]


def check_builder(
    data: Mapping[str, torch.Tensor],
    builder: str,
    profile: Profile,
    *,
    path: str | os.PathLike | None = None,
    token: str | None = None,
    check_finite: bool = True,
) -> None:
    """Raise unless ``data`` holds every key of ``builder`` with the profile's shape and an accepted dtype.

    Extra keys are allowed (other agents' builders add their own). ``check_finite`` also checks the
    values as the batch will hold them (after the cast to float32 / long): finite, class ids in range,
    magnitudes and trajectory steps within ``schema``'s bounds (:class:`OutOfRangeError`).
    """
    for key, shape in expected_shapes(profile, builder).items():
        if key not in data:
            raise SchemaMismatchError(
                f"{builder} lacks key {key!r}; expected keys {sorted(expected_shapes(profile, builder))}",
                path=path,
                token=token,
            )
        t = data[key]
        if tuple(t.shape) != tuple(shape) and not _is_v1_metric_shape(builder, key, tuple(t.shape), shape):
            raise SchemaMismatchError(
                f"{builder}[{key!r}] has shape {tuple(t.shape)}, expected {tuple(shape)} "
                f"(profile {profile.name!r}); is the cache at another resolution?",
                path=path,
                token=token,
            )
        dtype = str(t.dtype).removeprefix("torch.")
        if dtype not in ACCEPTED_DTYPES[key]:
            raise SchemaMismatchError(
                f"{builder}[{key!r}] has dtype {dtype}, expected one of {ACCEPTED_DTYPES[key]}",
                path=path,
                token=token,
            )
        if not check_finite:
            continue
        if t.is_floating_point() and (n_bad := _count_non_finite(t)):
            raise NonFiniteError(
                f"{builder}[{key!r}] holds {n_bad} NaN/inf values (as float32, the batch dtype); "
                "expected finite numbers",
                path=path,
                token=token,
            )
        if problem := _range_problem(key, t):
            raise OutOfRangeError(f"{builder}[{key!r}] {problem}", path=path, token=token)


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


# ----------------------------------------------------------------- random caches (tests, benchmarks)


def random_token(
    profile: Profile, g: torch.Generator, *, metric: bool = False
) -> dict[str, dict[str, torch.Tensor]]:
    """Random builder dicts with the exact keys, shapes and NAVSIM dtypes of ``profile``.

    Camera values are multiples of 1/255 like a converted image, so gzip sizes are realistic-ish.
    """
    fs, ts = profile.feature_shapes(), profile.target_shapes()
    out = {
        FEATURE_BUILDER: {
            "camera_feature": torch.randint(0, 256, fs["camera_feature"], generator=g).float() / 255.0,
            "lidar_feature": torch.randint(0, 6, fs["lidar_feature"], generator=g).float() / 5.0,
            "status_feature": torch.rand(fs["status_feature"], generator=g),
        },
        TARGET_BUILDER: {
            "trajectory": torch.randn(ts["trajectory"], generator=g, dtype=torch.float64),
            "agent_states": torch.randn(ts["agent_states"], generator=g),
            "agent_labels": torch.rand(ts["agent_labels"], generator=g) > 0.5,
            "bev_semantic_map": torch.randint(0, 7, ts["bev_semantic_map"], generator=g).float(),
        },
    }
    if metric:
        ms = profile.metric_shapes()
        out[METRIC_BUILDER] = {
            "drivable_area": torch.rand(ms["drivable_area"], generator=g) > 0.3,
            "drivable_origin_res": torch.tensor(
                [*profile.drivable_origin_m, profile.drivable_resolution_m], dtype=torch.float32
            ),
            "centerline": torch.randn(ms["centerline"], generator=g),
            "objects": torch.randn(ms["objects"], generator=g),
            "objects_valid": torch.rand(ms["objects_valid"], generator=g) > 0.5,
            "objects_type": torch.randint(0, 4, ms["objects_type"], generator=g),
            "expert_progress": torch.rand((), generator=g) * 30,
            "ego_dynamics": torch.randn(ms["ego_dynamics"], generator=g),
        }
    return out


def write_random_cache(
    cache_dir: str | os.PathLike,
    profile: Profile | str = "tiny",
    n_logs: int = 2,
    frames_per_log: int | Sequence[int] = 8,
    *,
    metric: bool = False,
    seed: int = 0,
    gaps: Mapping[str, Sequence[int]] | None = None,
    scenarios: Sequence[str] | None = ("car_following", "merging"),
) -> dict[str, dict[str, list]]:
    """Write a random cache (tokens, index.json, meta.json); returns the index's ``logs`` dict.

    Logs are ``log_000``, ``log_001``, ...; tokens are 16 hex digits. gaps: ``{log: [i, ...]}`` puts a
    two-interval jump in the timestamps before frame i. scenarios: tags cycled over frames (None: no tags).
    """
    prof = get_profile(profile) if isinstance(profile, str) else profile
    g = torch.Generator().manual_seed(seed)
    lengths = [frames_per_log] * n_logs if isinstance(frames_per_log, int) else list(frames_per_log)
    step_us = int(FRAME_INTERVAL_S * 1e6)
    logs: dict[str, dict[str, list]] = {}
    for li, n in enumerate(lengths):
        log = f"log_{li:03d}"
        t, entry = 1_600_000_000_000_000 + li * 10**9, {"tokens": [], "timestamps_us": [], "scenario": []}
        for i in range(n):
            if gaps is not None and i in set(gaps.get(log, ())):
                t += step_us  # one extra interval: a gap
            token = f"{torch.randint(0, 2**62, (), generator=g).item():016x}"[-16:]
            write_token(cache_dir, log, token, random_token(prof, g, metric=metric))
            entry["tokens"].append(token)
            entry["timestamps_us"].append(t)
            entry["scenario"].append(scenarios[(li + i) % len(scenarios)] if scenarios else "unknown")
            t += step_us
        if scenarios is None:
            del entry["scenario"]
        logs[log] = entry
    write_index(cache_dir, logs)
    write_meta(cache_dir, prof)
    return logs
