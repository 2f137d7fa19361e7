"""Hostile inputs for the reliability probes: checkpoints and configs that would run code if loaded
carelessly. Every payload only creates a marker file, so a test sees whether it ran."""

from __future__ import annotations

import pickle
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig

from lady.utils.config import CONF_DIR


class MarkerPayload:
    """Unpickling this object calls ``open(marker, "w")``: the file appears if the pickle ran."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def raw_pickle_payload(path: Path, marker: Path) -> Path:
    """A raw (legacy-format) pickle that creates ``marker`` when unpickled."""
    path.write_bytes(pickle.dumps({"state_dict": {}, "x": MarkerPayload(marker)}))
    return path


def zip_payload(path: Path, marker: Path) -> Path:
    """A torch.save zip checkpoint whose pickle creates ``marker``."""
    torch.save({"state_dict": {"net.w": torch.zeros(1)}, "hyper_parameters": MarkerPayload(marker)}, path)
    return path


def genuine_checkpoint(path: Path, model_config: dict | None = None) -> Path:
    """A weights-only-loadable checkpoint of a tiny LADY net (random weights)."""
    from lady.model import build_lady

    torch.manual_seed(0)
    net = build_lady("tiny")
    conf = model_config or {"_target_": "lady.model.build_lady", "size": "tiny"}
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {f"net.{k}": v for k, v in net.state_dict().items()}
    torch.save({"lady_model_config": conf, "state_dict": state}, path)
    return path


def config_payload_checkpoint(path: Path, marker: Path, state: dict[str, torch.Tensor]) -> Path:
    """A checkpoint that passes a weights-only load but whose stored model config names
    ``torch.load`` of a side pickle that creates ``marker``."""
    side = raw_pickle_payload(path.with_suffix(".side.pkl"), marker)
    conf = {"_target_": "torch.load", "f": str(side), "weights_only": False}
    torch.save({"lady_model_config": conf, "state_dict": state}, path)
    return path


def compose_entry(config_name: str, overrides: list[str]) -> DictConfig:
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
        cfg = compose(config_name=config_name, overrides=overrides)
    GlobalHydra.instance().clear()
    return cfg
