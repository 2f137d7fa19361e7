"""Small random caches in NAVSIM layout (tiny profile) for the data tests."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from lady.data.random_cache import write_random_cache

# 5 logs; log_001 has a timestamp gap before its frame 4.
FAKE_LENGTHS = (6, 10, 3, 8, 12)
FAKE_GAPS = {"log_001": [4]}


@pytest.fixture(scope="session")
def fake_cache_ro(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """A read-only shared cache with metric files: (path, index logs dict). Do not modify it."""
    root = tmp_path_factory.mktemp("fake_cache") / "cache"
    logs = write_random_cache(root, "tiny", frames_per_log=FAKE_LENGTHS, metric=True, gaps=FAKE_GAPS, seed=1)
    return root, logs


@pytest.fixture
def fake_cache(fake_cache_ro: tuple[Path, dict], tmp_path: Path) -> tuple[Path, dict]:
    """A private copy of the shared cache that a test may damage."""
    src, logs = fake_cache_ro
    dst = tmp_path / "cache"
    shutil.copytree(src, dst)
    return dst, logs
