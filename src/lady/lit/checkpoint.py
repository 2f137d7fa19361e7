"""The one checkpoint loader: every command that takes ``ckpt_path`` reads the file through here.

    from lady.lit.checkpoint import load_checkpoint, load_planner
    ckpt = load_checkpoint("outputs/train/runs/<stamp>/checkpoints/last.ckpt")   # dict, tensors on CPU
    net = load_planner("outputs/train/runs/<stamp>/checkpoints/last.ckpt")       # LADY net, eval mode

Nothing in a checkpoint runs code:

- The file is unpickled with ``torch.load(weights_only=True)``: tensors, containers and builtins only,
  plus :data:`SAFE_GLOBALS`. A pickle that names any other global is refused with
  :class:`CheckpointError` naming the file and the global; nothing in it was called.
- The model config stored in the file (``lady_model_config``) is data: it is instantiated only
  through the allow-list of :mod:`lady.utils.allowlist`.

``lady.train ckpt_path=...`` (resume) and the test stage read through :class:`SafeCheckpointIO`,
the Trainer plugin that routes Lightning's loads here (``lady.lit.checkpoint_io``: it is the one
part that needs Lightning, so evaluating or simulating a checkpoint does not import it).
"""

from __future__ import annotations

import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = [
    "CheckpointError",
    "SAFE_GLOBALS",
    "check_checkpoint",
    "checkpoint_file",
    "load_checkpoint",
    "load_planner",
    "planner_config",
]

# Globals beyond torch's weights-only defaults that a lady.train checkpoint may hold. Empty today:
# the module's hyper-parameters are plain values and the RNG states are tensors and builtins
# (lady.lit.callbacks); add a class here only with a test that a real checkpoint needs it.
SAFE_GLOBALS: tuple[Any, ...] = ()

# ckpt_path values Lightning resolves itself (from the run's checkpoint callback), not file names.
LIGHTNING_CKPT_KEYWORDS = ("last", "best", "hpc", "registry")


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable, not a LADY checkpoint, or asks to run code."""

    def __init__(self, message: str, *, path: str | os.PathLike):
        self.path = str(path)
        super().__init__(f"[checkpoint {self.path}] {message}")
        self.reason = message


def checkpoint_file(path: str | os.PathLike, option: str = "ckpt_path") -> Path:
    """``path`` as a :class:`Path` if it is a non-empty file; else :class:`CheckpointError` naming
    ``option`` (the config key or argument that gave it)."""
    p = Path(path)
    hint = f"pass {option}=<run dir>/checkpoints/last.ckpt of a `python -m lady.train` run"
    if not p.exists():
        raise CheckpointError(f"{option} does not exist; {hint}", path=p)
    if p.is_dir():
        raise CheckpointError(f"{option} is a directory, not a checkpoint file; {hint}", path=p)
    if not p.is_file():
        raise CheckpointError(f"{option} is not a regular file; {hint}", path=p)
    if p.stat().st_size == 0:
        raise CheckpointError(f"{option} is an empty file (an interrupted copy?); {hint}", path=p)
    return p


_GLOBAL = re.compile(r"Unsupported global: GLOBAL ([\w.]+)|global '([\w.]+)'|GLOBAL ([\w.]+)")


def _refusal(e: Exception) -> str:
    """The global a weights-only load refused, as torch's message names it."""
    m = _GLOBAL.search(str(e))
    name = next((g for g in m.groups() if g), None) if m else None
    return f"global {name}" if name else "a non-tensor object"


def load_checkpoint(
    path: str | os.PathLike,
    map_location: str | torch.device | None = "cpu",
    *,
    mmap: bool = False,
    option: str = "ckpt_path",
) -> dict[str, Any]:
    """The checkpoint dict of ``path``, unpickled weights-only.

    mmap: map tensor data instead of reading it (cheap validation of a large file; zip format only).
    Raises :class:`CheckpointError` naming the file: missing, empty, a directory, not a ``torch.save``
    file, truncated, or naming a global outside torch's weights-only set and :data:`SAFE_GLOBALS`.
    """
    p = checkpoint_file(path, option)
    if not zipfile.is_zipfile(p):
        # Lightning and torch.save write zip archives; the legacy raw-pickle format is not read.
        raise CheckpointError(
            "is not a torch.save zip archive (a raw pickle or another format); expected a checkpoint "
            "written by `python -m lady.train` / Lightning",
            path=p,
        )
    try:
        with torch.serialization.safe_globals(list(SAFE_GLOBALS)):
            ckpt = torch.load(p, map_location=map_location, weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as e:
        raise CheckpointError(
            f"refused: its pickle names {_refusal(e)}, which a weights-only load does not admit "
            "(nothing in the file was executed). Checkpoints from `python -m lady.train` hold only "
            "tensors and plain values; do not load this file",
            path=p,
        ) from None
    except (EOFError, RuntimeError, zipfile.BadZipFile, OSError, ValueError, KeyError) as e:
        raise CheckpointError(
            f"unreadable ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'truncated'}); "
            "the file is damaged or truncated: use another checkpoint of the run",
            path=p,
        ) from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict):
        raise CheckpointError(
            f"holds {type(ckpt).__name__} without a 'state_dict'; expected a Lightning checkpoint dict",
            path=p,
        )
    return ckpt


def check_checkpoint(path: str | os.PathLike, option: str = "ckpt_path", *, planner: bool = False) -> Path:
    """Fail-fast validation before any data or model is built: the file loads weights-only (tensor
    data memory-mapped, not read) and, with ``planner``, holds an allow-listed net config. Returns
    the path."""
    ckpt = load_checkpoint(path, mmap=True, option=option)
    if planner:
        planner_config(ckpt, path)
    return Path(path)


def planner_config(ckpt: dict[str, Any], path: str | os.PathLike) -> dict[str, Any]:
    """The net's build config stored in ``ckpt`` (``lady_model_config``), checked against the allow-list."""
    from lady.utils.allowlist import check_targets

    conf = ckpt.get("lady_model_config")
    if conf is None:
        raise CheckpointError(
            "holds no 'lady_model_config' (the net's build arguments): it was not written by lady.train "
            "/ LadyModule. Build the model yourself and load its state_dict",
            path=path,
        )
    if not isinstance(conf, dict):
        raise CheckpointError(f"'lady_model_config' is a {type(conf).__name__}, expected a dict", path=path)
    check_targets(conf, source=f"checkpoint {path}, lady_model_config")
    if "_target_" not in conf:
        raise CheckpointError(
            "'lady_model_config' has no _target_; expected lady.model.build_lady", path=path
        )
    return dict(conf)


def check_select(select: str | None, key: str) -> None:
    """``select`` is None (keep the checkpoint's) or one of LADY's candidate rankings; ``key`` names the
    option in the error."""
    from lady.model.lady import SELECTIONS  # here, not at import: a command's `--help` stays light

    if select is not None and select not in SELECTIONS:
        raise ValueError(f"{key}={select!r}: expected null (the checkpoint's) or one of {list(SELECTIONS)}")


def load_planner(
    ckpt_path: str | os.PathLike, device: str | torch.device = "cpu", select: str | None = None
) -> nn.Module:
    """The ``net`` of a ``lady.train`` checkpoint, rebuilt from its stored config, weights loaded, in
    eval mode on ``device``. ``select`` (``score`` | ``confidence`` | ``hybrid``) replaces the ranking its
    plans take their candidate by (a choice at inference, no weights involved); None keeps the checkpoint's.

    The anchors come from the checkpoint's weights, so the anchor file the run was trained with need
    not exist any more.
    """
    import hydra

    path = Path(ckpt_path)
    ckpt = load_checkpoint(path)
    conf = planner_config(ckpt, path)
    weights = {k[len("net.") :]: v for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
    if not weights:
        raise CheckpointError(
            "its state_dict holds no 'net.*' weights; expected a LadyModule checkpoint", path=path
        )
    if "decoder.anchors" in weights:
        # Any (K, 8, 2) tensor of the right K builds the same module; the weights overwrite it.
        conf["anchors"] = weights["decoder.anchors"].clone()
    net = hydra.utils.instantiate(conf)
    missing, unexpected = net.load_state_dict(weights, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"does not match the net its config describes: missing {list(missing)[:5]}, unexpected "
            f"{list(unexpected)[:5]}",
            path=path,
        )
    if select is not None:
        check_select(select, "select")
        net.select = str(select)
    return net.to(device).eval()
