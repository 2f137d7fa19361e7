"""Probe 4: two runs started in the same second never share a run dir."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import hydra
import pytest
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig

import lady.utils.config as config
from lady.utils.config import CONF_DIR, reserve_run_dir, run_stamp

SECOND = "2030-01-01_00-00-00"


def test_reserve_run_dir_numbers_a_taken_name(tmp_path):
    first = reserve_run_dir(tmp_path, SECOND)
    second = reserve_run_dir(tmp_path, SECOND)
    assert first.name == SECOND and second.name == f"{SECOND}_1"
    assert first.is_dir() and second.is_dir()


def test_a_shared_stamp_is_not_numbered(tmp_path, monkeypatch):
    # Every rank of one distributed job must land in the same directory.
    monkeypatch.setenv("LADY_RUN_STAMP", "job42")
    assert run_stamp(str(tmp_path)) == run_stamp(str(tmp_path)) == "job42"


def _run_dir_of_one_hydra_run(tmp_path: Path, monkeypatch) -> str:
    seen: list[str] = []

    @hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="eval")
    def task(cfg) -> None:
        seen.append(HydraConfig.get().runtime.output_dir)

    GlobalHydra.instance().clear()
    monkeypatch.setattr(sys, "argv", ["lady.evaluate", f"paths.log_dir={tmp_path}"])
    task()
    GlobalHydra.instance().clear()
    return seen[0]


@pytest.mark.parametrize("mode", ["run", "multirun"])
def test_two_starts_in_the_same_second_get_two_run_dirs(mode, tmp_path, monkeypatch):
    monkeypatch.setattr(config, "_now_stamp", lambda: SECOND)  # both starts see the same clock second
    for v in ("LADY_RUN_STAMP", "SLURM_JOB_ID", "TORCHELASTIC_RUN_ID"):
        monkeypatch.delenv(v, raising=False)
    if mode == "run":
        a = _run_dir_of_one_hydra_run(tmp_path, monkeypatch)
        b = _run_dir_of_one_hydra_run(tmp_path, monkeypatch)
        assert Path(a).name == SECOND and Path(b).name == f"{SECOND}_1"
        assert Path(a).parent == Path(b).parent == tmp_path / "evaluate" / "runs"
    else:
        a, b = (run_stamp(str(tmp_path / "multiruns")) for _ in range(2))
        assert (a, b) == (SECOND, f"{SECOND}_1")


@pytest.mark.slow
def test_two_processes_started_together_get_two_run_dirs(tmp_path):
    # Two real processes composing the run dir at once, with the clock second frozen in both.
    script = (
        "import sys; from hydra import compose, initialize_config_dir; from omegaconf import OmegaConf\n"
        "import lady.utils.config as c; c._now_stamp = lambda: " + repr(SECOND) + "\n"
        "with initialize_config_dir(version_base='1.3', config_dir=c.CONF_DIR):\n"
        "    cfg = compose('eval', overrides=[f'paths.log_dir={sys.argv[1]}'], return_hydra_config=True)\n"
        "print(OmegaConf.select(cfg, 'hydra.run.dir'))\n"
    )
    root = Path(__file__).resolve().parents[2]
    env = {k: v for k, v in os.environ.items() if k not in ("LADY_RUN_STAMP", "SLURM_JOB_ID")}
    env["PYTHONPATH"] = os.pathsep.join([str(root / "src"), str(root)])
    cmd = [sys.executable, "-c", script, str(tmp_path)]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True) for _ in range(2)]
    dirs = sorted(Path(p.communicate(timeout=300)[0].strip()).name for p in procs)
    assert dirs == [SECOND, f"{SECOND}_1"]
