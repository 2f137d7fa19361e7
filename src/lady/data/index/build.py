"""Build ``index.json`` for an existing NAVSIM / DiffusionDrive cache from the OpenScene log pickles.

NAVSIM's training cache has no frame order (``<cache>/<log>/<token>/``); the log pickles
(``navsim_logs/<split>/<log>.pkl``, each a list of frame dicts with ``token``, ``timestamp``,
``log_name``) give it. Tokens in the cache that no log pickle names are reported and left out.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from lady.data.errors import CacheError, CorruptFileError
from lady.data.schema import REQUIRED_BUILDERS
from lady.data.unpickle import check_file_size, restricted_load
from lady.utils.progress import progress_bar


def scan_cache_tokens(
    cache_dir: str | os.PathLike, builders: Sequence[str] = REQUIRED_BUILDERS, *, progress: bool = True
) -> dict[str, list[str]]:
    """``{log: [token]}`` of tokens holding every builder file (NAVSIM ``CacheOnlyDataset``'s rule)."""
    cache_dir = Path(cache_dir)
    log_dirs = sorted(e.name for e in os.scandir(cache_dir) if e.is_dir() and not e.name.startswith("."))
    out: dict[str, list[str]] = {}
    for log in progress_bar(log_dirs, desc="scan cache", unit="log", enabled=progress):
        toks = []
        for e in os.scandir(cache_dir / log):
            if e.is_dir() and all(os.path.isfile(os.path.join(e.path, f"{b}.gz")) for b in builders):
                toks.append(e.name)
        if toks:
            out[log] = sorted(toks)
    return out


@dataclass
class IndexReport:
    """What :func:`build_index` placed and what it could not."""

    placed: int = 0
    unplaced: list[tuple[str, str]] = field(default_factory=list)  # (log, token) no log pickle names
    log_mismatch: list[tuple[str, str, str]] = field(default_factory=list)  # (cache log, token, pickle log)
    duplicate_timestamps: list[tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [f"placed {self.placed} tokens in {self.seconds:.2f} s"]
        if self.unplaced:
            lines.append(
                f"{len(self.unplaced)} cached tokens are in no log pickle (left out), e.g. "
                + ", ".join(f"{log}/{tok}" for log, tok in self.unplaced[:5])
            )
        if self.log_mismatch:
            lines.append(f"{len(self.log_mismatch)} tokens sit under another log dir than their log_name")
        if self.duplicate_timestamps:
            lines.append(f"{len(self.duplicate_timestamps)} tokens share a timestamp with another (left out)")
        return "\n".join(lines)


def _iter_log_pickles(paths: Iterable[str | os.PathLike]) -> list[Path]:
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(p.glob("*.pkl")))
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(
                f"log pickle path {p} does not exist; expected navsim_logs/<split>[/<log>.pkl]"
            )
    return out


def build_index(
    cache_dir: str | os.PathLike,
    log_pickles: Iterable[str | os.PathLike],
    *,
    builders: Sequence[str] = REQUIRED_BUILDERS,
    progress: bool = True,
) -> tuple[dict[str, dict[str, list]], IndexReport]:
    """Order a cache's tokens by the timestamps in OpenScene log pickles.

    Returns ``({log: {"tokens": [...], "timestamps_us": [...]}}, report)`` for :func:`write_index`.
    """
    t0 = time.perf_counter()
    cached = scan_cache_tokens(cache_dir, builders, progress=progress)
    frames: dict[str, tuple[int, str]] = {}  # token -> (timestamp_us, log_name)
    for pkl in progress_bar(_iter_log_pickles(log_pickles), desc="read logs", unit="log", enabled=progress):
        check_file_size(pkl)
        with open(pkl, "rb") as f:
            try:
                log_frames = restricted_load(f, source=str(pkl))
            except EOFError:
                raise CorruptFileError("truncated log pickle", path=pkl) from None
            except CacheError:
                raise
            except Exception as e:  # a damaged or foreign file can raise almost anything
                raise CorruptFileError(
                    f"not a readable log pickle ({type(e).__name__}: {e}); expected an OpenScene "
                    "navsim_logs/<split>/<log>.pkl",
                    path=pkl,
                ) from None
        if not isinstance(log_frames, list):
            raise CorruptFileError(
                f"expected a list of frame dicts, got {type(log_frames).__name__}", path=pkl
            )
        for fr in log_frames:
            try:
                frames[str(fr["token"])] = (int(fr["timestamp"]), str(fr["log_name"]))
            except (KeyError, TypeError):
                raise CorruptFileError(
                    "a frame lacks token / timestamp / log_name; expected OpenScene frame dicts", path=pkl
                ) from None
    report = IndexReport()
    logs: dict[str, dict[str, list]] = {}
    for log, toks in cached.items():
        placed = []
        for tok in toks:
            if tok not in frames:
                report.unplaced.append((log, tok))
                continue
            ts, log_name = frames[tok]
            if log_name != log:
                report.log_mismatch.append((log, tok, log_name))
            placed.append((ts, tok))
        placed.sort()
        entry: dict[str, list] = {"tokens": [], "timestamps_us": []}
        for ts, tok in placed:
            if entry["timestamps_us"] and entry["timestamps_us"][-1] == ts:
                report.duplicate_timestamps.append((log, tok))
                continue
            entry["tokens"].append(tok)
            entry["timestamps_us"].append(ts)
        if entry["tokens"]:
            logs[log] = entry
            report.placed += len(entry["tokens"])
    report.seconds = time.perf_counter() - t0
    return logs, report
