"""The container comparison behind the packed format (docs/data.md, "Why this container").

The same 8-bit camera rows of a NAVSIM-resolution log go into (a) the packed store's zstd row files,
(b) a zarr v3 array chunked one frame per chunk with the same zstd level, and (c) an LMDB database
holding one zstd-compressed value per frame. Each must give back the same rows; the test prints the
disk size and the CPU time of reading shuffled 10-frame windows. Run with
``pytest -m slow tests/data/test_pack_formats.py -s``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from lady.data.rowstore import ZstdRows
from lady.data.schema import get_profile

zstandard = pytest.importorskip("zstandard", reason="needs the [packed] extra")
zarr = pytest.importorskip("zarr", reason="comparison only: pip install zarr")
lmdb = pytest.importorskip("lmdb", reason="comparison only: pip install lmdb")

pytestmark = pytest.mark.slow
T, FRAMES, WINDOWS = 10, 40, 30


def _frames(kind: str) -> np.ndarray:
    """(FRAMES, 3, H, W) uint8: random codes (incompressible) or the synthetic world's camera."""
    h, w = get_profile("navsim").camera_hw
    if kind == "random":
        return np.random.default_rng(0).integers(0, 256, (FRAMES, 3, h, w), dtype=np.uint8)
    from lady.synth.generate import LogJob, build_world, simulate
    from lady.synth.render import Renderer
    from lady.synth.targets import STEPS_PER_FRAME

    job = LogJob("cmp", 7, ("car_following",), FRAMES)
    world = build_world(job)
    snaps = simulate(world, FRAMES)
    r = Renderer.get("navsim")
    return np.stack(
        [
            np.rint(r.camera(snaps[f * STEPS_PER_FRAME], world.ground) * 255).astype(np.uint8)
            for f in range(FRAMES)
        ]
    )


def _disk(path: Path) -> int:
    return (
        sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
        if path.is_dir()
        else path.stat().st_size
    )


def _time_windows(read_window) -> float:
    """CPU ms per shuffled T-frame window, decoded to float32 as a batch needs."""
    starts = np.random.default_rng(1).integers(0, FRAMES - T, WINDOWS)
    read_window(0)
    t = time.process_time()
    for s in starts:
        codes = read_window(int(s))  # (T, 3, H, W) uint8
        np.divide(codes, np.float32(255), dtype=np.float32)
    return 1e3 * (time.process_time() - t) / WINDOWS


@pytest.mark.parametrize("kind", ["random", "synthetic"])
def test_containers_give_the_same_rows(kind: str, tmp_path: Path) -> None:
    rows = _frames(kind)
    shape = rows.shape[1:]
    cctx, dctx = zstandard.ZstdCompressor(level=1), zstandard.ZstdDecompressor()

    # (a) the packed store's row files
    w = ZstdRows(tmp_path / "cam.zst", FRAMES, np.uint8, shape, write=True, level=1)
    for r in rows:
        w.append(r)
    w.close()
    packed = ZstdRows(tmp_path / "cam.zst", FRAMES, np.uint8, shape)

    # (b) zarr v3, one frame per chunk, zstd level 1
    z = zarr.create_array(
        store=str(tmp_path / "cam.zarr"),
        shape=rows.shape,
        chunks=(1, *shape),
        dtype="uint8",
        compressors=zarr.codecs.ZstdCodec(level=1),
    )
    z[:] = rows
    z = zarr.open_array(str(tmp_path / "cam.zarr"), mode="r")

    # (c) LMDB, one zstd-compressed value per frame
    env = lmdb.open(str(tmp_path / "cam.lmdb"), map_size=1 << 32, subdir=True)
    with env.begin(write=True) as txn:
        for i, r in enumerate(rows):
            txn.put(i.to_bytes(4, "big"), cctx.compress(r.tobytes()))
    env.close()
    env = lmdb.open(str(tmp_path / "cam.lmdb"), readonly=True, lock=False, subdir=True)

    def lmdb_window(s: int) -> np.ndarray:
        with env.begin() as txn:
            return np.stack(
                [
                    np.frombuffer(dctx.decompress(txn.get(i.to_bytes(4, "big"))), np.uint8)
                    for i in range(s, s + T)
                ]
            ).reshape(T, *shape)

    readers = {
        "packed (zstd rows)": lambda s: np.stack([packed.row(i) for i in range(s, s + T)]),
        "zarr v3": lambda s: z[s : s + T],
        "lmdb": lmdb_window,
    }
    for name, read in readers.items():
        assert np.array_equal(read(5), rows[5 : 5 + T]), name
    sizes = {
        "packed (zstd rows)": _disk(tmp_path / "cam.zst") + _disk(tmp_path / "cam.offsets.npy"),
        "zarr v3": _disk(tmp_path / "cam.zarr"),
        "lmdb": _disk(tmp_path / "cam.lmdb"),
    }
    print(f"\n{kind} camera, {FRAMES} frames of {shape} uint8 ({rows[0].nbytes / 2**20:.2f} MiB raw each):")
    for name, read in readers.items():
        print(
            f"  {name:20s} {sizes[name] / FRAMES / 1024:8.1f} KiB/frame  {_time_windows(read):6.1f} ms/window"
        )
    env.close()
