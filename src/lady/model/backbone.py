"""Four-stage image backbones for the camera and LiDAR branches.

Both branches expose the same shape: a ``stem`` and four ``stages`` whose output channels are
``channels``. ``paper`` uses torchvision's ResNet-34 (random init unless a local weights file is given,
nothing is downloaded); ``tiny`` is a small CNN with the same four-stage layout for CPU training.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

BACKBONE_NAMES = ("resnet34", "tiny_cnn")


class StagedBackbone(nn.Module):
    """A stem followed by four stages. ``channels[i]`` is stage i's output width."""

    def __init__(self, stem: nn.Module, stages: list[nn.Module], channels: tuple[int, ...]):
        super().__init__()
        self.stem = stem
        self.stages = nn.ModuleList(stages)
        self.channels = tuple(channels)


def _conv_block(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    # GroupNorm rather than BatchNorm: train and eval behave alike at the tiny batch sizes of CPU runs.
    groups = max(1, c_out // 8)
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.GroupNorm(groups, c_out),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
        nn.GroupNorm(groups, c_out),
        nn.ReLU(inplace=True),
    )


def tiny_cnn(in_chans: int, widths: tuple[int, int, int, int] = (16, 32, 64, 128)) -> StagedBackbone:
    """Stem /2, then stages at strides 1, 2, 2, 2: total stride 16 (a 64x256 camera ends at 4x16)."""
    stem = nn.Sequential(
        nn.Conv2d(in_chans, widths[0], 3, stride=2, padding=1, bias=False),
        nn.GroupNorm(max(1, widths[0] // 8), widths[0]),
        nn.ReLU(inplace=True),
    )
    stages, c_in = [], widths[0]
    for i, w in enumerate(widths):
        stages.append(_conv_block(c_in, w, stride=1 if i == 0 else 2))
        c_in = w
    return StagedBackbone(stem, stages, widths)


def resnet34(in_chans: int, weights_path: str | Path | None = None) -> StagedBackbone:
    """torchvision ResNet-34 split into stem + layer1..4 (total stride 32, widths 64..512).

    ``weights_path``: an optional local ``state_dict`` file of torchvision's resnet34. For ``in_chans``
    other than 3 the first convolution's pretrained filters are averaged over the RGB channels.
    """
    from torchvision.models import resnet34 as tv_resnet34

    net = tv_resnet34(weights=None)
    if weights_path is not None:
        path = Path(weights_path)
        if not path.is_file():
            raise FileNotFoundError(
                f"ResNet-34 weights file {str(path)!r} does not exist; pass a local torchvision resnet34 "
                "state_dict path or weights_path=None for random initialisation"
            )
        state = torch.load(path, map_location="cpu", weights_only=True)
        net.load_state_dict(state, strict=False)
    if in_chans != 3:
        w = net.conv1.weight.data.mean(dim=1, keepdim=True).repeat(1, in_chans, 1, 1)  # (64, C, 7, 7)
        net.conv1 = nn.Conv2d(in_chans, 64, 7, stride=2, padding=3, bias=False)
        net.conv1.weight.data.copy_(w)
    stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
    return StagedBackbone(stem, [net.layer1, net.layer2, net.layer3, net.layer4], (64, 128, 256, 512))


def build_backbone(
    name: str, in_chans: int, widths: tuple[int, ...] | None = None, weights_path: str | Path | None = None
) -> StagedBackbone:
    """``resnet34`` (paper) or ``tiny_cnn`` (tiny)."""
    if name == "resnet34":
        return resnet34(in_chans, weights_path)
    if name == "tiny_cnn":
        return tiny_cnn(in_chans, tuple(widths) if widths else (16, 32, 64, 128))
    raise ValueError(f"unknown image backbone {name!r}; expected one of {BACKBONE_NAMES}")
