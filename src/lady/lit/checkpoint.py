"""Rebuild a trained planner from one checkpoint file (for evaluation, simulation, benchmarks)."""

from __future__ import annotations

import os
from pathlib import Path

import hydra
import torch
from torch import nn


def load_planner(ckpt_path: str | os.PathLike, map_location: str | torch.device = "cpu") -> nn.Module:
    """The ``net`` of a ``lady.train`` checkpoint, built from its stored config, weights loaded, eval mode.

    Loads with ``weights_only=True``. The anchors come from the checkpoint's weights, so the anchor
    file the run was trained with need not exist any more.
    """
    path = Path(ckpt_path)
    if not path.is_file():
        raise FileNotFoundError(
            f"checkpoint {str(path)!r} does not exist; pass a <run>/checkpoints/*.ckpt file"
        )
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    conf = ckpt.get("lady_model_config")
    if conf is None:
        raise KeyError(
            f"{path} holds no 'lady_model_config' (not written by lady.train); build the model yourself "
            "and load its state_dict"
        )
    weights = {k[len("net.") :]: v for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
    conf = dict(conf)
    if "decoder.anchors" in weights:
        # Any (K, 8, 2) tensor of the right K builds the same module; the weights overwrite it.
        conf["anchors"] = weights["decoder.anchors"].clone()
    net = hydra.utils.instantiate(conf)
    net.load_state_dict(weights)
    return net.eval()
