"""Pack a NAVSIM-format gzip cache into per-log sequence shards (``lady.data.packed``).

    python -m lady.data.pack --cache $NAVSIM_EXP_ROOT/training_cache --out data/navsim_packed --workers 4
    python -m lady.train ... data.cache_dir=data/navsim_packed data.format=packed

Every token is read through the cache's checked reader (restricted unpickler, schema, finite values).
Camera and LiDAR are stored as 8-bit codes when every frame of the log is exactly ``k / 255`` (``k / 5``);
a log with a frame that is not is stored as float32 for that key, with a warning naming the token and
key (``--require-uint8`` makes that an error). Targets and metric records are stored as they are.

Atomic per log (a log directory appears complete or not at all) and resumable: a rerun skips the logs
whose packed tokens match the index and rewrites the others. ``index.json`` and ``meta.json`` are
copied over, then ``packed.json`` is written last.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing as mp
import os
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lady.data.cache import builder_path, read_builder
from lady.data.errors import CacheError
from lady.data.index import profile_from_meta, read_index, read_meta
from lady.data.pack_writer import UINT8_SCALES, PackedLogWriter, Uint8Refusal, encode_uint8
from lady.data.packed import (
    CODECS,
    PACKED_FILE,
    read_log_manifest,
    write_packed_root,
)
from lady.data.schema import (
    INDEX_FILE,
    META_FILE,
    METRIC_BUILDER,
    REQUIRED_BUILDERS,
    Profile,
)
from lady.utils.io import atomic_write_bytes

__all__ = ["PackedLogWriter", "Uint8Refusal", "UINT8_SCALES", "encode_uint8", "pack_cache", "pack_log"]

log = logging.getLogger(__name__)


def pack_log(
    cache: Path,
    out: Path,
    log_name: str,
    tokens: Sequence[str],
    profile: Profile,
    builders: Sequence[str],
    *,
    codec: str = "zstd",
    require_uint8: bool = False,
) -> dict[str, Any]:
    """Read one log's tokens from the gzip cache and write its packed directory; returns its manifest."""
    writer = PackedLogWriter(out, log_name, len(tokens), profile, codec=codec, require_uint8=require_uint8)
    try:
        for tok in tokens:
            writer.add(
                tok, {b: read_builder(builder_path(cache, log_name, tok, b), token=tok) for b in builders}
            )
        return writer.commit()
    finally:
        writer.abort()  # no-op after a commit (the temporary directory was renamed)


def _pack_job(args: tuple) -> tuple[str, int, list[str], bool]:
    cache, out, log_name, tokens, profile, builders, codec, require_uint8 = args
    man = read_log_manifest(out, log_name)
    if man is not None and man["tokens"] == list(tokens) and sorted(man["builders"]) == sorted(builders):
        return log_name, len(tokens), man.get("refusals", []), False
    man = pack_log(cache, out, log_name, tokens, profile, builders, codec=codec, require_uint8=require_uint8)
    return log_name, len(tokens), man["refusals"], True


def pack_cache(
    cache: str | os.PathLike,
    out: str | os.PathLike,
    *,
    workers: int = 1,
    codec: str = "zstd",
    require_uint8: bool = False,
    expected_profile: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Pack every indexed log of ``cache`` into ``out``; returns counts (logs, frames, packed, seconds,
    refusals). Raises the first :class:`CacheError` of an unreadable token (run
    ``python -m lady.data.index --check`` to list them all)."""
    cache, out = Path(cache), Path(out)
    if cache.resolve() == out.resolve():
        raise ValueError(f"--out {out} is the cache itself; pack into a new directory")
    meta = read_meta(cache)
    profile = profile_from_meta(meta, expected_profile, path=cache / META_FILE)
    index = read_index(cache)
    first_log, first = next(iter(index.logs.items()))
    has_metric = builder_path(cache, first_log, first.tokens[0], METRIC_BUILDER).is_file()
    builders = REQUIRED_BUILDERS + ((METRIC_BUILDER,) if has_metric else ())
    out.mkdir(parents=True, exist_ok=True)
    (out / PACKED_FILE).unlink(missing_ok=True)  # the store is complete again only after this run
    for stale in [*out.glob(".*.tmp"), *out.glob(".*.old")]:  # left by an interrupted run
        shutil.rmtree(stale, ignore_errors=True)
    jobs = [
        (cache, out, lg, list(e.tokens), profile, builders, codec, require_uint8)
        for lg, e in index.logs.items()
    ]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=index.num_tokens, desc="pack", unit="frame")
    t0 = time.perf_counter()
    packed_frames, refusals, n_packed = 0, [], 0
    results = []
    if workers > 1 and len(jobs) > 1:
        with mp.get_context("fork").Pool(workers) as pool:
            for r in pool.imap_unordered(_pack_job, jobs):
                results.append(r)
                if bar is not None:
                    bar.update(r[1])
    else:
        for j in jobs:
            results.append(_pack_job(j))
            if bar is not None:
                bar.update(results[-1][1])
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - t0
    for _, n, refused, did in results:
        refusals += refused
        if did:
            packed_frames += n
            n_packed += 1
    for msg in refusals:
        log.warning("not 8-bit: %s", msg)
    for name in (INDEX_FILE, META_FILE):
        atomic_write_bytes(out / name, (cache / name).read_bytes())
    write_packed_root(out, list(index.logs), frames=index.num_tokens, builders=list(builders), codec=codec)
    return {
        "logs": len(jobs),
        "frames": index.num_tokens,
        "packed_logs": n_packed,
        "packed_frames": packed_frames,
        "seconds": seconds,
        "refusals": refusals,
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lady.data.pack", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, required=True, help="a gzip cache with index.json and meta.json")
    ap.add_argument("--out", type=Path, required=True, help="the packed store to write (or finish)")
    ap.add_argument("--workers", type=int, default=1, help="processes, one log at a time each")
    ap.add_argument(
        "--require-uint8",
        action="store_true",
        help="refuse a camera / LiDAR tensor that is not exact in 8 bits instead of storing float32",
    )
    ap.add_argument(
        "--codec",
        choices=CODECS,
        default="zstd",
        help="zstd: rows compressed one by one (needs the zstandard package); none: plain .npy arrays",
    )
    ap.add_argument("--profile", default=None, help="expected resolution profile (default: the cache's)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    try:
        r = pack_cache(
            args.cache,
            args.out,
            workers=args.workers,
            codec=args.codec,
            require_uint8=args.require_uint8,
            expected_profile=args.profile,
        )
    except (CacheError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    rate = r["packed_frames"] / r["seconds"] if r["packed_frames"] else 0.0
    print(
        f"packed {r['packed_logs']} of {r['logs']} logs ({r['packed_frames']} of {r['frames']} frames, "
        f"{rate:.1f} frames/s; the others were already packed) into {args.out}; "
        f"{len(r['refusals'])} key(s) stored as float32"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
