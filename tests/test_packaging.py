"""A non-editable install (a built wheel, outside the checkout) runs the entry points: the Hydra config
tree ships as package data and nothing is found through the checkout's layout."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed_wheel(tmp_path_factory) -> Path:
    """The project built as a wheel from a copy of its sources and installed into a bare target dir."""
    pytest.importorskip("setuptools", minversion="77")
    build = tmp_path_factory.mktemp("build")
    shutil.copytree(REPO / "src", build / "src", ignore=shutil.ignore_patterns("*.egg-info", "__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, build / name)
    dist, site = build / "dist", tmp_path_factory.mktemp("site")
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", dist, build], check=True)
    (wheel,) = dist.glob("lady-*.whl")
    subprocess.run([*pip, "install", "--no-deps", "--no-index", "--target", site, wheel], check=True)
    return site


def _run(site: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    # The installed copy comes first on the path, ahead of the editable checkout this suite runs from.
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    env.pop("LADY_ROOT", None)
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120, check=False
    )


def test_wheel_ships_the_configs_and_train_composes_outside_the_checkout(installed_wheel, tmp_path):
    where = _run(installed_wheel, tmp_path, "-c", "import lady; print(lady.__file__)")
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(installed_wheel)
    assert (installed_wheel / "lady" / "conf" / "train.yaml").is_file()
    assert sorted(p.stem for p in (installed_wheel / "lady" / "conf" / "sweep").glob("*.yaml"))

    # --cfg job composes the whole train config (every default group) and exits without training.
    out = _run(installed_wheel, tmp_path, "-m", "lady.train", "--cfg", "job", "--resolve")
    assert out.returncode == 0, out.stderr[-2000:]
    cfg = yaml.safe_load(out.stdout)
    # Outside a checkout, data and outputs go under the working directory.
    assert Path(cfg["paths"]["data_dir"]) == tmp_path / "data"
    assert cfg["model"]["net"]["backbone"] == "rwkv7"
