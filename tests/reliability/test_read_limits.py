"""Probe 5: reading a cache file is bounded in memory, and an over-limit file is a skippable cache error."""

from __future__ import annotations

import gzip
import os
import pickle
import resource
import subprocess
import sys
import zlib
from pathlib import Path

import pytest

from lady.data.cache import read_builder
from lady.data.datamodule import DrivingDataModule
from lady.data.errors import CacheError, CacheTooLargeError, CorruptFileError
from lady.data.random_cache import write_random_cache
from lady.data.unpickle import ReadLimits, default_limits, gunzip_limited

MB = 1 << 20


def gzip_bomb(path: Path, inflated_bytes: int) -> Path:
    """A gzip file of zeros that inflates to ``inflated_bytes``, written in chunks (little memory)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    chunk = bytes(MB)
    with gzip.open(path, "wb", compresslevel=9) as f:
        for _ in range(inflated_bytes // MB):
            f.write(chunk)
    return path


def test_gzip_bomb_stops_at_the_cap(tmp_path):
    bomb = gzip_bomb(tmp_path / "log" / "tok" / "transfuser_feature.gz", 64 * MB)
    assert bomb.stat().st_size < MB // 8
    with pytest.raises(CacheTooLargeError, match="inflates to more than") as info:
        read_builder(bomb, token="tok", limits=ReadLimits(max_decompressed_bytes=4 * MB))
    assert str(bomb) in str(info.value) and "tok" in str(info.value)
    assert isinstance(info.value, CacheError)


def test_inflation_is_bounded_by_the_cap_not_by_the_file():
    raw = gzip.compress(bytes(32 * MB))
    with pytest.raises(CacheTooLargeError):
        gunzip_limited(raw, ReadLimits(max_decompressed_bytes=MB))
    # Under the cap the bytes are those of gzip.decompress, multi-member streams included.
    data = os.urandom(3000) + bytes(5000)
    two = gzip.compress(data[:4000]) + gzip.compress(data[4000:])
    assert bytes(gunzip_limited(two, ReadLimits(max_decompressed_bytes=8000))) == data
    with pytest.raises(CacheTooLargeError):
        gunzip_limited(two, ReadLimits(max_decompressed_bytes=7999))
    with pytest.raises(EOFError):
        gunzip_limited(gzip.compress(data)[:-20])
    with pytest.raises(CorruptFileError):
        gunzip_limited(gzip.compress(data) + b"garbage!")


def test_an_oversized_file_or_symlink_is_not_read(tmp_path):
    big = tmp_path / "big.bin"
    with open(big, "wb") as f:  # sparse: no disk space used
        f.truncate(64 * MB)
    link = tmp_path / "log" / "tok" / "transfuser_feature.gz"
    link.parent.mkdir(parents=True)
    link.symlink_to(big)
    with pytest.raises(CacheTooLargeError, match="over the read limit") as info:
        read_builder(link, token="tok", limits=ReadLimits(max_file_bytes=MB))
    assert str(link) in str(info.value)


def test_allocation_bomb_pickle_is_refused(tmp_path):
    # 50-odd bytes that would allocate 1.5 GiB through the admitted bytearray global.
    payload = _bytearray_bomb(3 << 29)
    path = tmp_path / "log" / "tok" / "transfuser_feature.gz"
    path.parent.mkdir(parents=True)
    path.write_bytes(gzip.compress(payload))
    assert path.stat().st_size < 100
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(CacheTooLargeError, match=r"bytearray\(1610612736\)"):
        read_builder(path, token="tok")
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 512 * 1024  # KiB: < 512 MB


def _bytearray_bomb(n: int) -> bytes:
    """``pickle`` bytes of ``bytearray(n)`` built by calling the global (what a crafted file does)."""

    class Bomb:
        def __reduce__(self):
            return (bytearray, (n,))

    return pickle.dumps(Bomb(), protocol=4)


def test_skip_mode_skips_an_over_limit_token(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    logs = write_random_cache(cache, "tiny", n_logs=1, frames_per_log=4)
    token = logs["log_000"]["tokens"][2]
    gzip_bomb(cache / "log_000" / token / "transfuser_feature.gz", 8 * MB)
    monkeypatch.setenv("LADY_CACHE_MAX_MB", "2")
    assert default_limits() == ReadLimits(2 * MB, 2 * MB)
    dm = DrivingDataModule(cache, history_frames=1, batch_size=1, split=(1, 0, 0), skip_bad_samples=True)
    dm.setup()
    ds = dm.datasets["train"]
    got = [ds[i] for i in range(len(ds))]
    assert ds.skipped.count >= 1 and any("inflates to more than" in r for r in ds.skipped.reasons)
    assert len(got) == len(ds)  # every index served, the bad token replaced by a good one
    strict = DrivingDataModule(cache, history_frames=1, batch_size=1, split=(1, 0, 0))
    strict.setup()
    with pytest.raises(CacheTooLargeError):
        [strict.datasets["train"][i] for i in range(len(strict.datasets["train"]))]


def test_limits_reject_bad_settings(monkeypatch):
    with pytest.raises(ValueError, match="max_file_bytes"):
        ReadLimits(max_file_bytes=0)
    monkeypatch.setenv("LADY_CACHE_MAX_MB", "lots")
    with pytest.raises(ValueError, match="LADY_CACHE_MAX_MB"):
        default_limits()


@pytest.mark.slow
def test_a_2_gib_bomb_keeps_peak_memory_low(tmp_path):
    # The probe of the issue: 2 GiB of zeros in a ~2 MB file; peak RSS of a fresh process reading it.
    bomb = tmp_path / "log" / "tok" / "transfuser_feature.gz"
    bomb.parent.mkdir(parents=True)
    z = zlib.compressobj(9, zlib.DEFLATED, 31)
    with open(bomb, "wb") as f:
        chunk = bytes(16 * MB)
        for _ in range(128):
            f.write(z.compress(chunk))
        f.write(z.flush())
    script = (
        "import resource, sys\nfrom lady.data.cache import read_builder\n"
        "from lady.data.errors import CacheError\n"
        "try:\n    read_builder(sys.argv[1])\nexcept CacheError as e:\n    print(type(e).__name__)\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n"
    )
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root / "src"), str(root)])}
    out = subprocess.run([sys.executable, "-c", script, str(bomb)], env=env, capture_output=True, text=True,
                         timeout=600).stdout.split()  # fmt: skip
    assert out[0] == "CacheTooLargeError"
    assert int(out[1]) < 1_500_000  # KiB: under 1.5 GB (torch import ~0.4 GB + the 256 MiB cap)
