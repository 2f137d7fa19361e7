"""Metric caches out: a synthetic cache's tokens as NAVSIM ``metric_cache.pkl`` files, built with the
devkit's own classes (``lady.navsim.scene``), laid out as NAVSIM's ``run_metric_caching.py`` writes them.

    python -m lady.navsim.metric_cache --cache data/synthetic_cache --out data/metric_cache [--workers 2]

writes ``<out>/<log>/<scenario_type>/<token>/metric_cache.pkl`` (lzma pickles of ``MetricCache``; the
scenario type is the token's scenario family) and ``<out>/metadata/<out name>_metadata_node_0.csv``
(column ``file_name``, as nuPlan's ``save_cache_metadata`` writes it). NAVSIM's ``pdm_score`` and
``run_pdm_score.py`` read the files as they read a real metric cache; ``python -m lady.navsim.records``
reads them back into ``lady_metric.gz`` records. Each log's drive is replayed from its manifest
(``<log>/log.json``: seed, families, frames), so only a cache written by ``lady.synth`` can be
exported; existing files are kept (a rerun resumes).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from lady.data.index import read_index
from lady.navsim.records import METRIC_CACHE_FILE
from lady.utils.io import atomic_write_bytes

MANIFEST = "log.json"


def log_job(cache_dir: str | os.PathLike, log: str):
    """The ``LogJob`` that wrote ``log`` of a synthetic cache, from its manifest."""
    from lady.synth.generate import LogJob

    path = Path(cache_dir) / log / MANIFEST
    try:
        man = json.loads(path.read_text())
        return LogJob(
            name=log, seed=int(man["seed"]), families=tuple(man["families"]), frames=len(man["tokens"])
        )
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path} is missing: only logs written by `python -m lady.synth` can be exported (the drive "
            "is replayed from the manifest's seed and families)"
        ) from None
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a synthetic log manifest ({type(e).__name__}: {e})") from None


def metric_cache_path(out: str | os.PathLike, log: str, scenario_type: str, token: str) -> Path:
    return Path(out) / log / scenario_type / token / METRIC_CACHE_FILE


def export_log(args: tuple[str, str, str, tuple[str, ...] | None]) -> list[str]:
    """Write the metric caches of one log (all its tokens, or ``tokens``); returns the files."""
    cache_dir, out, log, tokens = args
    from lady.navsim.scene import build_scene, record_log

    job = log_job(cache_dir, log)
    recorded = record_log(job)
    files = []
    for frame in range(job.frames):
        token = recorded.token(frame)
        if tokens is not None and token not in tokens:
            continue
        scene = build_scene(recorded, frame)
        path = metric_cache_path(out, log, scene.family, token)
        if not path.is_file():
            path.parent.mkdir(parents=True, exist_ok=True)
            scene.metric_cache(path).dump()
        files.append(str(path))
    return files


def export_metric_caches(
    cache_dir: str | os.PathLike,
    out: str | os.PathLike,
    workers: int = 0,
    logs: Sequence[str] | None = None,
    tokens: Sequence[str] | None = None,
    progress: bool = True,
) -> list[Path]:
    """Export every (or the named) log of the synthetic cache ``cache_dir`` to metric caches in ``out``;
    writes the metadata CSV and returns the files."""
    from tqdm import tqdm

    from lady.navsim import require_devkit

    require_devkit()
    out = Path(out)
    index = read_index(cache_dir)
    chosen = sorted(index.logs) if logs is None else list(logs)
    unknown = [lg for lg in chosen if lg not in index.logs]
    if unknown:
        raise ValueError(f"logs {unknown[:5]} are not in {Path(cache_dir) / 'index.json'}")
    keep = None if tokens is None else tuple(tokens)
    jobs = [(str(cache_dir), str(out), lg, keep) for lg in chosen]
    files: list[str] = []
    bar = tqdm(total=len(jobs), desc="synthetic logs -> metric caches", unit="log", disable=not progress)
    if workers > 0:
        with ProcessPoolExecutor(workers) as pool:
            for done in pool.map(export_log, jobs):
                files += done
                bar.update()
    else:
        for job in jobs:
            files += export_log(job)
            bar.update()
    bar.close()
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["file_name"])
    writer.writerows([str(Path(f).resolve())] for f in sorted(files))
    atomic_write_bytes(
        out / "metadata" / f"{out.resolve().name}_metadata_node_0.csv", buf.getvalue().encode()
    )
    return [Path(f) for f in files]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m lady.navsim.metric_cache", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--cache", required=True, type=Path, help="a synthetic cache (python -m lady.synth)")
    ap.add_argument("--out", required=True, type=Path, help="the metric cache root to write")
    ap.add_argument("--workers", type=int, default=0, help="processes (0: this one)")
    ap.add_argument("--logs", nargs="*", help="only these logs")
    args = ap.parse_args(argv)
    files = export_metric_caches(args.cache, args.out, workers=args.workers, logs=args.logs)
    print(f"wrote {len(files)} metric caches under {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
