"""Row stores of packed logs: keyframe-dictionary rows decode to the rows written, in any order."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("zstandard", reason="packed stores need the zstandard package (the [packed] extra)")

from lady.data.errors import CorruptFileError  # noqa: E402
from lady.data.rowstore import ZstdRows, open_rows  # noqa: E402


def _frames(n: int, shape=(3, 40, 64), seed: int = 0) -> np.ndarray:
    """Consecutive 'camera' frames: a moving pattern with a little noise, as uint8."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=shape, dtype=np.uint8)
    return np.stack(
        [np.roll(base, i, axis=-1) ^ (rng.random(shape) < 0.01).astype(np.uint8) for i in range(n)]
    )


@pytest.mark.parametrize("every", [1, 3, 4])
def test_keyframe_rows_decode_to_what_was_written_in_any_order(tmp_path, every):
    rows = _frames(11)
    w = ZstdRows(tmp_path / "k.zst", len(rows), np.uint8, rows.shape[1:], write=True, keyframe_every=every)
    for r in rows:
        w.append(r)
    w.close()
    rec = {"encoding": "uint8", "dtype": "<f4", "shape": list(rows.shape[1:]), "file": "k.zst", **w.record()}
    assert rec.get("keyframe_every", 1) == every
    store = open_rows(tmp_path, rec, len(rows))
    order = np.random.default_rng(1).permutation(len(rows))
    for i in [*order, 10, 9, 8, 0, 5]:
        np.testing.assert_array_equal(store.row(int(i)), rows[i])


def test_keyframes_make_consecutive_frames_smaller(tmp_path):
    rows = _frames(12)
    sizes = {}
    for every in (1, 4):
        path = tmp_path / f"{every}.zst"
        w = ZstdRows(path, 12, np.uint8, rows.shape[1:], write=True, keyframe_every=every)
        for r in rows:
            w.append(r)
        w.close()
        sizes[every] = path.stat().st_size
    assert sizes[4] < 0.6 * sizes[1]


def test_a_row_read_without_its_keyframe_dictionary_is_a_corrupt_file(tmp_path):
    """A manifest that lost its keyframe_every (or a reader that ignores it) fails loudly, naming the
    file, instead of returning wrong pixels."""
    rows = _frames(5)
    w = ZstdRows(tmp_path / "k.zst", 5, np.uint8, rows.shape[1:], write=True, keyframe_every=4)
    for r in rows:
        w.append(r)
    w.close()
    rec = {
        "encoding": "uint8",
        "dtype": "<f4",
        "shape": list(rows.shape[1:]),
        "file": "k.zst",
        "storage": "zstd",
    }
    store = open_rows(tmp_path, rec, 5)
    np.testing.assert_array_equal(store.row(0), rows[0])
    with pytest.raises(CorruptFileError, match="k.zst"):
        store.row(1)
    with pytest.raises(CorruptFileError, match="keyframe_every"):
        open_rows(tmp_path, {**rec, "keyframe_every": 0}, 5)


def test_block_rows_hold_a_small_key_as_one_frame_and_refuse_a_truncated_file(tmp_path):
    from lady.data.rowstore import BlockRows

    rows = np.random.default_rng(2).normal(size=(30, 30, 5)).astype(np.float32)
    w = BlockRows(tmp_path / "a.npy.zst", 30, np.float32, (30, 5), write=True)
    for r in rows:
        w.append(r)
    w.close()
    rec = {"encoding": "raw", "dtype": "<f4", "shape": [30, 5], "file": "a.npy.zst", **w.record()}
    assert rec["storage"] == "zstd_block"
    store = open_rows(tmp_path, rec, 30)
    np.testing.assert_array_equal(store.rows(0, 30), rows)
    np.testing.assert_array_equal(store.row(7), rows[7])
    data = (tmp_path / "a.npy.zst").read_bytes()
    (tmp_path / "a.npy.zst").write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptFileError, match="a.npy.zst"):
        open_rows(tmp_path, rec, 30)
