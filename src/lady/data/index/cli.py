"""``python -m lady.data.index``: build or check the ``index.json`` of a NAVSIM-format cache.

Usage::

    python -m lady.data.index --cache $NAVSIM_EXP_ROOT/training_cache \
        --logs $OPENSCENE_DATA_ROOT/navsim_logs/trainval [--profile navsim]
    python -m lady.data.index --cache DIR --check      # read every token, list the bad ones

Only ``index.json`` (and ``meta.json`` when absent) are written; token files are never touched.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from lady.data.cache import write_index, write_meta
from lady.data.datasets import check_cache
from lady.data.index.build import build_index
from lady.data.schema import FRAME_INTERVAL_S, INDEX_FILE, META_FILE, REQUIRED_BUILDERS


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m lady.data.index", description="Build index.json for a NAVSIM-format cache."
    )
    ap.add_argument("--cache", required=True, type=Path, help="cache root: <cache>/<log>/<token>/*.gz")
    ap.add_argument("--logs", nargs="+", help="navsim_logs/<split> dirs or <log>.pkl files")
    ap.add_argument("--check", action="store_true", help="read every indexed token and report bad ones")
    ap.add_argument(
        "--profile", default="navsim", help="profile for meta.json if it is absent (default navsim)"
    )
    ap.add_argument("--frame-interval", type=float, default=FRAME_INTERVAL_S, help="seconds between frames")
    ap.add_argument(
        "--builders", nargs="+", default=list(REQUIRED_BUILDERS), help="builder files a token needs"
    )
    ap.add_argument("--force", action="store_true", help="overwrite an existing index.json")
    ap.add_argument("--report", type=Path, help="write the unplaced tokens (log token per line) to this file")
    ap.add_argument("--debug", action="store_true", help="show the traceback of an error")
    args = ap.parse_args(argv)
    from lady.utils.cli import USER_ERRORS, debug_requested, report_error

    try:
        return _run(args, ap)
    except USER_ERRORS as e:
        if args.debug or debug_requested():
            raise
        report_error(e, ap.prog)
        return 1


def _run(args: argparse.Namespace, ap: argparse.ArgumentParser) -> int:
    if not args.cache.is_dir():
        ap.error(f"--cache {args.cache} is not a directory")
    if args.check:
        n, bad = check_cache(args.cache)
        print(f"checked {n} tokens: {len(bad)} bad")
        for msg in bad:
            print("  " + msg)
        return 1 if bad else 0
    if not args.logs:
        ap.error("--logs is required to build the index (or pass --check)")
    if (args.cache / INDEX_FILE).exists() and not args.force:
        ap.error(f"{args.cache / INDEX_FILE} exists; pass --force to rebuild it")
    logs, report = build_index(args.cache, args.logs, builders=args.builders)
    print(report.summary())
    if args.report:
        args.report.write_text("".join(f"{log} {tok}\n" for log, tok in report.unplaced))
    if not logs:
        print("error: no cached token was found in the given log pickles; nothing written", file=sys.stderr)
        return 1
    write_index(args.cache, logs, frame_interval_s=args.frame_interval)
    if not (args.cache / META_FILE).exists():
        write_meta(args.cache, args.profile, frame_interval_s=args.frame_interval)
    print(f"wrote {args.cache / INDEX_FILE}: {len(logs)} logs, {report.placed} tokens")
    return 0
