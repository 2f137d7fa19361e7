"""The frame order of a cache: the ``index.json`` / ``meta.json`` readers.

NAVSIM's training cache has no frame order (``<cache>/<log>/<token>/``), so LADY keeps one at the
cache root, ``index.json`` (written by the synthetic world, ``lady.data.cache.write_index``, or, for an
existing NAVSIM / DiffusionDrive cache, ``python -m lady.data.index``: :mod:`lady.data.index.cli`, from
the OpenScene log pickles by :func:`lady.data.index.build.build_index`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from lady.data.cache import builder_path
from lady.data.errors import (
    CorruptFileError,
    IndexInvalidError,
    IndexMissingError,
    ProfileMismatchError,
    UnsafePathError,
)
from lady.data.schema import (
    FRAME_INTERVAL_S,
    INDEX_FILE,
    META_FILE,
    PROFILES,
    REQUIRED_BUILDERS,
    Profile,
    get_profile,
)

__all__ = [
    "LogEntry",
    "CacheIndex",
    "read_index",
    "read_meta",
    "profile_from_meta",
    "GAP_FACTOR",
]

# A step between consecutive indexed tokens longer than GAP_FACTOR intervals is a gap (missing history).
GAP_FACTOR = 1.5


@dataclass(frozen=True)
class LogEntry:
    """One log of the index: tokens in time order."""

    tokens: tuple[str, ...]
    timestamps_us: tuple[int, ...]
    scenario: tuple[str, ...] | None = None

    def __len__(self) -> int:
        return len(self.tokens)

    def follows_previous(self, frame_interval_s: float) -> list[bool]:
        """``out[i]`` is True when token i is one frame interval after token i-1 (no gap); out[0] is False."""
        step = frame_interval_s * 1e6
        out = [False]
        for a, b in zip(self.timestamps_us, self.timestamps_us[1:]):
            dt = b - a
            # anything other than ~one interval breaks the chain: a gap is missing history, never a jump
            out.append((1.0 - (GAP_FACTOR - 1.0)) * step < dt <= GAP_FACTOR * step)
        return out

    def scenario_of(self, i: int) -> str:
        return self.scenario[i] if self.scenario is not None else "unknown"


@dataclass(frozen=True)
class CacheIndex:
    """The parsed ``index.json`` of ``cache_dir``."""

    cache_dir: Path
    frame_interval_s: float
    logs: dict[str, LogEntry]
    dropped_tokens: tuple[tuple[str, str], ...] = field(default=())  # (log, token) left out by read_index

    @property
    def num_tokens(self) -> int:
        return sum(len(e) for e in self.logs.values())


def _invalid(msg: str, path: Path) -> IndexInvalidError:
    return IndexInvalidError(msg + "; rebuild it with `python -m lady.data.index`", path=path)


def _check_name(name: Any, what: str, path: Path) -> str:
    """A log or token name must be one plain path component: it names a directory under the cache root."""
    if not isinstance(name, str) or not name:
        raise _invalid(f"{what} {name!r} is not a non-empty string", path)
    if name in (".", "..") or "/" in name or "\\" in name or "\0" in name or os.path.isabs(name):
        raise UnsafePathError(
            f"{what} {name!r} is not a plain directory name (no '/', '..' or absolute paths): it would "
            "read files outside its log directory",
            path=path,
        )
    return name


def _check_inside(target: Path, root: Path, what: str, path: Path) -> None:
    """``target`` (symlinks followed) must lie under ``root`` (already resolved)."""
    real = Path(os.path.realpath(target))
    if real != root and root not in real.parents:
        raise UnsafePathError(
            f"{what} resolves to {real}, outside the cache root {root} (a symlink leaving the cache); "
            "copy the data into the cache or point data.cache_dir at where it lives",
            path=path,
        )


def _int_list(values: Any, what: str, path: Path) -> list[int]:
    if not isinstance(values, list) or not all(
        isinstance(v, int) and not isinstance(v, bool) for v in values
    ):
        kinds = (
            sorted({type(v).__name__ for v in values}) if isinstance(values, list) else type(values).__name__
        )
        raise _invalid(f"{what} must be a list of integers (microseconds), got {kinds}", path)
    return values


def _str_list(values: Any, what: str, path: Path) -> list[str]:
    if not isinstance(values, list) or not all(isinstance(v, str) for v in values):
        kinds = (
            sorted({type(v).__name__ for v in values}) if isinstance(values, list) else type(values).__name__
        )
        raise _invalid(f"{what} must be a list of strings, got {kinds}", path)
    return values


def _read_json(path: Path) -> Any:
    """The JSON document in ``path``; a file that is not JSON is a :class:`CorruptFileError` naming it."""
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        what = f"{path.name} is not valid JSON ({type(e).__name__}: {e})"
        raise CorruptFileError(what, path=path) from None


def read_index(
    cache_dir: str | os.PathLike,
    *,
    check_tokens: bool = True,
    skip_missing: bool = False,
    builders: Sequence[str] = REQUIRED_BUILDERS,
) -> CacheIndex:
    """Read and validate ``<cache>/index.json``.

    Field types are checked (log and token names strings, timestamps integers), names must be plain
    directory names (no ``..``, ``/`` or absolute paths: :class:`UnsafePathError`) and a token may
    appear once in the whole index (a log cannot pull another log's frames).

    check_tokens: every indexed token must have all ``builders`` files, inside the cache root once
    symlinks are followed; a missing one raises :class:`IndexInvalidError` naming the first ones, or,
    with ``skip_missing``, is dropped and listed in ``CacheIndex.dropped_tokens``.
    """
    cache_dir = Path(cache_dir)
    path = cache_dir / INDEX_FILE
    if not cache_dir.is_dir():
        raise IndexMissingError(f"cache directory {cache_dir} does not exist; expected a NAVSIM-format cache")
    if not path.is_file():
        raise IndexMissingError(
            "cache has no index.json (the frame order of each log); build it with "
            f"`python -m lady.data.index --cache {cache_dir} --logs <navsim_logs/split>` "
            "or write the cache with lady.synth",
            path=path,
        )
    raw = _read_json(path)
    if not isinstance(raw, dict) or not isinstance(raw.get("logs"), dict):
        raise _invalid('expected {"version": 1, "frame_interval_s": float, "logs": {log: {...}}}', path)
    interval = raw.get("frame_interval_s", FRAME_INTERVAL_S)
    if isinstance(interval, bool) or not isinstance(interval, int | float) or not 0 < interval < 3600:
        raise _invalid(f"frame_interval_s={interval!r}: expected a number of seconds > 0", path)
    interval = float(interval)
    root = Path(os.path.realpath(cache_dir))
    logs: dict[str, LogEntry] = {}
    dropped: list[tuple[str, str]] = []
    missing: list[tuple[str, str, str]] = []
    owner: dict[str, str] = {}  # token -> log
    for log, rec in raw["logs"].items():
        _check_name(log, "log name", path)
        if not isinstance(rec, dict) or "tokens" not in rec or "timestamps_us" not in rec:
            raise _invalid(f"log {log!r} needs 'tokens' and 'timestamps_us' lists", path)
        tokens = _str_list(rec["tokens"], f"log {log!r}: tokens", path)
        stamps = _int_list(rec["timestamps_us"], f"log {log!r}: timestamps_us", path)
        scenario = rec.get("scenario")
        if scenario is not None:
            _str_list(scenario, f"log {log!r}: scenario", path)
        if len(tokens) != len(stamps) or (scenario is not None and len(scenario) != len(tokens)):
            raise _invalid(f"log {log!r}: tokens, timestamps_us and scenario differ in length", path)
        if any(b <= a for a, b in zip(stamps, stamps[1:])):
            raise _invalid(f"log {log!r}: timestamps_us are not strictly increasing", path)
        for tok in tokens:
            _check_name(tok, f"log {log!r}: token", path)
            if tok in owner:
                where = "twice in" if owner[tok] == log else f"in log {owner[tok]!r} and in"
                raise _invalid(
                    f"token {tok!r} is listed {where} log {log!r}; a token is one frame of one log", path
                )
            owner[tok] = log
        keep = list(range(len(tokens)))
        if check_tokens:
            log_dir = cache_dir / log
            if log_dir.exists():
                _check_inside(log_dir, root, f"log directory {log!r}", path)
            keep = []
            for i, tok in enumerate(tokens):
                absent = [b for b in builders if not builder_path(cache_dir, log, tok, b).is_file()]
                if absent:
                    missing.append((log, tok, absent[0]))
                    dropped.append((log, tok))
                    continue
                _check_inside(cache_dir / log / tok, root, f"token directory {log}/{tok}", path)
                for b in builders:
                    _check_inside(
                        builder_path(cache_dir, log, tok, b), root, f"builder file {log}/{tok}/{b}.gz", path
                    )
                keep.append(i)
        if keep:
            logs[log] = LogEntry(
                tokens=tuple(tokens[i] for i in keep),
                timestamps_us=tuple(int(stamps[i]) for i in keep),
                scenario=None if scenario is None else tuple(scenario[i] for i in keep),
            )
    if missing and not skip_missing:
        log, tok, b = missing[0]
        raise IndexInvalidError(
            f"index.json names {len(missing)} token(s) without their builder files, first {log}/{tok} "
            f"(missing {b}.gz); expected every indexed token to hold {', '.join(builders)}. "
            "Rebuild the index or pass skip_bad_samples=True to skip them",
            path=builder_path(cache_dir, log, tok, b),
            token=tok,
        )
    if not logs:
        raise IndexInvalidError("index.json lists no readable token; expected at least one log", path=path)
    return CacheIndex(
        cache_dir=cache_dir, frame_interval_s=interval, logs=logs, dropped_tokens=tuple(dropped)
    )


def read_meta(cache_dir: str | os.PathLike) -> dict[str, Any]:
    """Read ``<cache>/meta.json``; raises :class:`IndexMissingError` if absent."""
    path = Path(cache_dir) / META_FILE
    if not Path(cache_dir).is_dir():
        raise IndexMissingError(
            f"cache directory {cache_dir} does not exist; point data.cache_dir (or --cache) at a "
            "NAVSIM-format cache, or use data=synthetic to write one"
        )
    if not path.is_file():
        raise IndexMissingError(
            "cache has no meta.json (resolution profile); write it with lady.data.cache.write_meta or "
            "`python -m lady.data.index --profile ...`",
            path=path,
        )
    meta = _read_json(path)
    if not isinstance(meta, dict) or not isinstance(meta.get("profile"), str):
        raise IndexInvalidError('meta.json needs at least {"profile": name, ...}', path=path)
    return meta


_RESOLUTION_FIELDS = ("camera_hw", "lidar_hw", "bev_hw", "drivable_hw")


def profile_from_meta(
    meta: dict[str, Any], expected_profile: str | None = None, *, path: Path | None = None
) -> Profile:
    """The :class:`Profile` a cache was written at, checked against ``expected_profile``.

    A registered profile name must also match its registered resolutions; an unregistered one is
    rebuilt from the meta fields. Raises :class:`ProfileMismatchError` on any disagreement.
    """
    name = meta["profile"]
    if name in PROFILES:
        prof = PROFILES[name]
        for f in _RESOLUTION_FIELDS:
            if f in meta and tuple(meta[f]) != tuple(getattr(prof, f)):
                raise ProfileMismatchError(
                    f"meta.json says profile {name!r} with {f}={tuple(meta[f])}, but {name!r} is "
                    f"{tuple(getattr(prof, f))}; fix meta.json or register a new profile",
                    path=path,
                )
    else:
        try:
            kw = {f.name: meta[f.name] for f in fields(Profile)}
        except KeyError as e:
            raise IndexInvalidError(
                f"meta.json names unregistered profile {name!r} and lacks field {e}", path=path
            ) from None
        kw["name"] = name  # the profile the file declares, not a stray "name" field
        try:
            prof = Profile(**{k: tuple(v) if isinstance(v, list) else v for k, v in kw.items()})
        except TypeError as e:
            raise IndexInvalidError(
                f"meta.json fields of profile {name!r} are malformed ({e})", path=path
            ) from None
    if expected_profile is not None:
        want = get_profile(expected_profile)
        got = {f: tuple(getattr(prof, f)) for f in _RESOLUTION_FIELDS}
        exp = {f: tuple(getattr(want, f)) for f in _RESOLUTION_FIELDS}
        if got != exp:
            diff = ", ".join(
                f"{f} {got[f]} (expected {exp[f]})" for f in _RESOLUTION_FIELDS if got[f] != exp[f]
            )
            registered = "" if prof.name in PROFILES else " (unregistered, read from meta.json)"
            raise ProfileMismatchError(
                f"cache is profile {prof.name!r}{registered} at other resolutions than the model's "
                f"{expected_profile!r}: {diff}; "
                "point data.cache_dir at a cache of that profile or change the model/data profile",
                path=path,
            )
    return prof
