"""Config helpers: OmegaConf resolvers, value checks with clear messages, atomic JSON, config printing.

Importing this module registers the resolvers the configs in ``lady/conf/`` use:

- ``${lady.run_stamp:PARENT}``: the run directory's name. A timestamp normally, reserved under
  PARENT with an exclusive ``mkdir`` (``<stamp>_1`` when a run of the same second has it); under
  ``torchrun`` or SLURM every rank composes its own config, so the stamp comes from a value all ranks
  share (``LADY_RUN_STAMP``, ``SLURM_JOB_ID``, ``TORCHELASTIC_RUN_ID``) and every rank writes into one
  run dir.
- ``${lady.rank_suffix:}``: ``""`` on rank 0, ``"_rank<R>"`` elsewhere (per-rank job log files).
- ``${lady.project_root:}``: the checkout this package is installed from (editable install).
- ``${lady.basename:PATH}``: the last component of PATH (names anchor files after their cache).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping
from datetime import datetime
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from lady.utils.progress import on_terminal
from lady.utils.pylogger import process_rank


def _now_stamp() -> str:
    return datetime.now().strftime("%Y-%m-%d_%H-%M-%S")


def _shared_stamp() -> str | None:
    """The run name every rank of one distributed job agrees on, from its launcher's environment."""
    if os.environ.get("LADY_RUN_STAMP"):
        return os.environ["LADY_RUN_STAMP"]
    if os.environ.get("SLURM_JOB_ID"):
        job = os.environ["SLURM_JOB_ID"]
        task = os.environ.get("SLURM_ARRAY_TASK_ID")
        return f"slurm_{job}" + (f"_{task}" if task else "")
    rdzv = os.environ.get("TORCHELASTIC_RUN_ID")
    if rdzv and rdzv != "none":
        return f"torchrun_{rdzv}"
    return None


def reserve_run_dir(parent: str | os.PathLike, name: str) -> Path:
    """Create ``parent/name`` (else ``name_1``, ``name_2``, ...) with an exclusive ``mkdir`` and return it.

    ``mkdir`` fails if the directory exists, so two processes never reserve the same one, even on a
    shared file system: runs started in the same second get ``<stamp>`` and ``<stamp>_1``.
    """
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    for i in range(10_000):
        path = parent / (name if i == 0 else f"{name}_{i}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"{parent} already holds {name} and 9999 numbered siblings; clean it up")


def run_stamp(parent: str | None = None) -> str:
    """A run-directory name: unique under ``parent``, and one name for every rank of a distributed job.

    With ``parent`` (``${lady.run_stamp:${paths.log_dir}/${task_name}/runs}``) the directory is
    reserved on the spot (:func:`reserve_run_dir`), so two runs started in the same second never share
    one. Ranks > 0 of a job that shares no stamp through the environment do not reserve: they take
    the plain timestamp as before (Lightning's own DDP launcher passes ``hydra.run.dir`` to them).
    """
    shared = _shared_stamp()
    if shared is not None:
        return shared
    stamp = _now_stamp()
    if not parent or process_rank() > 0:
        return stamp
    return reserve_run_dir(parent, stamp).name


def rank_suffix() -> str:
    rank = process_rank()
    return "" if rank == 0 else f"_rank{rank}"


# The Hydra config tree ships inside the package (package data), so an installed wheel finds it too.
CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")


def project_root() -> str:
    """The checkout this package runs from (``src/lady`` -> repo root), else the working directory.

    An editable install writes data and outputs into its checkout; an installed wheel into the
    directory the command runs in.
    """
    here = Path(__file__).resolve().parents[3]
    if (here / "pyproject.toml").is_file() and (here / "src" / "lady").is_dir():
        return str(here)
    return os.getcwd()


def basename(path: str) -> str:
    """Last component of a path (``/data/navsim_cache/`` -> ``navsim_cache``)."""
    return Path(str(path).rstrip("/")).name


def synth_world_version() -> int:
    """``lady.synth.generate.WORLD_VERSION``: part of the default synthetic cache's name."""
    from lady.synth.generate import WORLD_VERSION

    return WORLD_VERSION


def source_commit() -> str | None:
    """The git commit of the checkout the ``lady`` package runs from (``<sha>-dirty`` with local changes),
    or None when it is not a git checkout (an installed wheel) or git is missing."""
    import subprocess

    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        )
        if sha.returncode != 0:
            return None
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no", "--", str(here.parent)],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return sha.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def recovery_suffix(share: float | str, tag: str = "rec") -> str:
    """Part of the synthetic cache's name: ``""`` without recovery samples, else ``_rec<share>``
    (``tag="mis"``: the mistake logs' part, ``_mis<share>``)."""
    value = float(share)
    return "" if value == 0 else f"_{tag}{value:g}"


def score_metric(version: str) -> str:
    """The aggregate a scorer of NAVSIM ``version`` logs: ``pdms`` (v1) or ``epdms`` (v2), for the
    monitored metric's name (``val/${lady.score_metric:${model.metrics.scorer.version}}``)."""
    names = {"v1": "pdms", "v2": "epdms"}
    if version not in names:
        raise ValueError(f"lady.score_metric: unknown scorer version {version!r}; expected v1 or v2")
    return names[version]


def register_resolvers() -> None:
    """Register the ``lady.*`` resolvers once (idempotent)."""
    resolvers = (
        ("lady.run_stamp", run_stamp),
        ("lady.rank_suffix", rank_suffix),
        ("lady.project_root", project_root),
        ("lady.basename", basename),
        ("lady.synth_world_version", synth_world_version),
        ("lady.recovery_suffix", recovery_suffix),
        ("lady.on_terminal", on_terminal),
        ("lady.score_metric", score_metric),
    )
    for name, fn in resolvers:
        if not OmegaConf.has_resolver(name):
            # use_cache: one stamp per process, however many times the key is read.
            OmegaConf.register_new_resolver(name, fn, use_cache=True)


register_resolvers()


# ----------------------------------------------------------------------------- value checks

_Check = tuple[str, Callable[[Any], bool], str]

_CHECKS: tuple[_Check, ...] = (
    ("data.history_frames", lambda v: isinstance(v, int) and v >= 1, "an integer >= 1"),
    ("data.batch_size", lambda v: isinstance(v, int) and v >= 1, "an integer >= 1"),
    ("data.num_workers", lambda v: isinstance(v, int) and v >= 0, "an integer >= 0"),
    ("model.optimizer.lr", lambda v: isinstance(v, int | float) and 0 < v < 1, "a float in (0, 1)"),
    (
        "model.optimizer.weight_decay",
        lambda v: isinstance(v, int | float) and v >= 0,
        "a float >= 0",
    ),
    (
        "model.image_encoder_lr_mult",
        lambda v: isinstance(v, int | float) and 0 <= v <= 10,
        "a float in [0, 10]",
    ),
    ("model.scheduler_interval", lambda v: v in ("step", "epoch"), "'step' or 'epoch'"),
    ("trainer.max_epochs", lambda v: v is None or (isinstance(v, int) and (v >= 1 or v == -1)), "-1 or >= 1"),
    (
        "trainer.precision",
        lambda v: (
            str(v) in {"32", "32-true", "16-mixed", "bf16-mixed", "64", "64-true", "bf16-true", "16-true"}
        ),
        "one of 32-true, 16-mixed, bf16-mixed, bf16-true, 64-true",
    ),
    ("trainer.gradient_clip_val", lambda v: v is None or v > 0, "null or a float > 0"),
    (
        "callbacks.model_checkpoint.every_n_train_steps",
        lambda v: v is None or (isinstance(v, int) and v >= 0),
        "null or an integer >= 0",
    ),
)


def _get(cfg: DictConfig, key: str) -> tuple[bool, Any]:
    node: Any = cfg
    for part in key.split("."):
        if not isinstance(node, DictConfig) or part not in node:
            return False, None
        node = node[part]
    return True, node


def check_config(cfg: DictConfig) -> None:
    """Raise ``ValueError`` naming every config value that is out of range, with what was expected.

    Runs before anything is built, so a typo costs seconds, not a cache generation.
    """
    problems = []
    for key, ok, expected in _CHECKS:
        present, value = _get(cfg, key)
        if not present:
            continue
        try:
            good = bool(ok(value))
        except TypeError:
            good = False
        if isinstance(value, float) and not math.isfinite(value):
            good = False
        if not good:
            problems.append(f"  {key}={value!r}: expected {expected}")
    if problems:
        raise ValueError(
            "invalid config value(s):\n" + "\n".join(problems) + "\nfix them on the command line, e.g. "
            "`python -m lady.train data.history_frames=4`"
        )


# ----------------------------------------------------------------------------- outputs


def metric_value(metrics: Mapping[str, Any], name: str | None) -> float | None:
    """The objective an Optuna sweep maximises; raises with the available names if ``name`` is unknown."""
    if not name:
        return None
    if name not in metrics:
        raise KeyError(
            f"optimized_metric={name!r} is not among the run's metrics {sorted(metrics)}; "
            "set optimized_metric to one of them"
        )
    return float(metrics[name])


def check_device(device: Any) -> None:
    """Raise a ValueError naming ``device=`` unless it is a torch device string."""
    import torch

    try:
        torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device={device!r} is not a torch device; expected cpu, cuda or cuda:N") from None
