"""MonoLayout's building blocks: the encoder (ResNet-18 trunk + two reflection-padded convolutions),
the decoder stages and head, and the patch discriminator. Architecture: docs/layout.md; the
module names keep the official checkpoints' parameter names (see :mod:`layout.network.official`)."""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike

import torch.nn.functional as F
from torch import Tensor, nn

from layout.network.resnet import ResNet, load_resnet_state_dict, resnet18


__all__ = ["INPUT_MEAN", "INPUT_STD", "DecoderStage", "LayoutDecoder", "MonoLayoutEncoder", "PatchDiscriminator",
           "ReflectConv3x3"]

INPUT_MEAN = 0.45
INPUT_STD = 0.225


class ReflectConv3x3(nn.Module):
    """Reflection-padded 3×3 convolution with bias: (B, C_in, H, W) → (B, C_out, H, W).

    Parameter names ``conv.weight`` / ``conv.bias`` as in the official ``Conv3x3``.

    Args:
        in_channels: C_in.
        out_channels: C_out.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size=3)

    def forward(self, x: Tensor) -> Tensor:
        """Reflection-pad by one pixel, then convolve.

        Args:
            x: (B, C_in, H, W) float features.

        Returns:
            (B, C_out, H, W) float features.
        """
        return self.conv(self.pad(x))


class MonoLayoutEncoder(nn.Module):
    """x: (B, 3, H, W) in [0, 1] → (B, 128, H/128, W/128) features (normalises internally)."""

    out_channels = 128

    def __init__(self) -> None:
        super().__init__()
        self.trunk: ResNet = resnet18(num_classes=None)
        self.conv1 = ReflectConv3x3(self.trunk.out_channels, self.out_channels)
        self.conv2 = ReflectConv3x3(self.out_channels, self.out_channels)
        self.pool = nn.MaxPool2d(2)

    def forward(self, x: Tensor) -> Tensor:
        """Normalise, run the ResNet-18 trunk, then two convolution + 2× max-pool steps.

        Args:
            x: (B, 3, H, W) float RGB images in [0, 1] (normalised here with ``INPUT_MEAN`` /
                ``INPUT_STD``); H and W multiples of 128.

        Returns:
            (B, 128, H / 128, W / 128) float features.
        """
        x = (x - INPUT_MEAN) / INPUT_STD
        x = self.trunk.forward_features(x)
        x = self.pool(self.conv1(x))
        return self.pool(self.conv2(x))

    def load_trunk(self, state: Mapping[str, object], path: str | PathLike | None = None) -> list[str]:
        """Initialise the ResNet-18 trunk from a torchvision ``resnet18`` state dict (e.g. ImageNet).

        Args:
            state: a torchvision ``resnet18`` state dict (name → tensor); its ``fc.*`` entries are unused.
            path: the file it came from, for messages (None: none).

        Returns:
            The sorted names of the keys that were not used.

        Raises:
            InputFormatError: naming ``path`` if a trunk key is missing, mis-shaped or not a tensor.
        """
        return load_resnet_state_dict(self.trunk, state, path)


class DecoderStage(nn.Module):
    """conv3×3+BN+ReLU, nearest 2× up-sample, conv3×3+BN: (B, C_in, h, w) → (B, C_out, 2h, 2w).

    No activation after the second BN (as in the official decoder).

    Args:
        in_channels: C_in.
        out_channels: C_out.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_channels, out_channels, kernel_size=3, padding=1)
        self.bn2 = nn.BatchNorm2d(out_channels)

    def forward(self, x: Tensor) -> Tensor:
        """conv3×3 + BN + ReLU, nearest 2× up-sample, conv3×3 + BN.

        Args:
            x: (B, C_in, h, w) float features.

        Returns:
            (B, C_out, 2h, 2w) float features (no activation after the last BN).
        """
        x = self.relu(self.bn1(self.conv1(x)))
        x = F.interpolate(x, scale_factor=2, mode="nearest")
        return self.bn2(self.conv2(x))


class LayoutDecoder(nn.Module):
    """Features (B, 128, h, w) → layout logits (B, 2, 32h, 32w).

    Five :class:`DecoderStage` of :attr:`channels` widths, then a :class:`ReflectConv3x3` head.

    Args:
        in_channels: channels of the features (the encoder's 128).
        num_classes: output channels (2: free, occupied).
    """

    channels = (256, 128, 64, 32, 16)

    def __init__(self, in_channels: int = MonoLayoutEncoder.out_channels, num_classes: int = 2) -> None:
        super().__init__()
        widths = (in_channels, *self.channels)
        self.stages = nn.ModuleList(DecoderStage(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.head = ReflectConv3x3(self.channels[-1], num_classes)

    def forward(self, x: Tensor) -> Tensor:
        """Five :class:`DecoderStage` (each 2× up-sampling), then the 3×3 head.

        Args:
            x: (B, in_channels, h, w) float features (the encoder's output).

        Returns:
            (B, num_classes, 32h, 32w) float layout logits (class 1: occupied).
        """
        for stage in self.stages:
            x = stage(x)
        return self.head(x)


class PatchDiscriminator(nn.Module):
    """Layout (B, 2, S, S) probabilities → (B, 1, S/16, S/16) real-vs-fake *logits*.

    ``main`` keeps the official indices (0 conv, 2/5/8 conv, 3/6/9 BN, 11 conv) without
    the official trailing sigmoid; use it with ``BCEWithLogitsLoss``.

    Args:
        in_channels: channels of the layouts (2: free, occupied).
    """

    def __init__(self, in_channels: int = 2) -> None:
        super().__init__()

        def down(c_in: int, c_out: int) -> nn.Conv2d:
            return nn.Conv2d(c_in, c_out, kernel_size=3, stride=2, padding=1, bias=False)

        self.main = nn.Sequential(
            down(in_channels, 8), nn.LeakyReLU(0.2, inplace=True),
            down(8, 16), nn.BatchNorm2d(16), nn.LeakyReLU(0.2, inplace=True),
            down(16, 32), nn.BatchNorm2d(32), nn.LeakyReLU(0.2, inplace=True),
            down(32, 8), nn.BatchNorm2d(8), nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(8, 1, kernel_size=3, stride=1, padding=1, bias=False),
        )  # fmt: skip

    def forward(self, x: Tensor) -> Tensor:
        """Score each patch of a layout as real or fake.

        Args:
            x: (B, in_channels, S, S) float layout probabilities (channels: free, occupied); S a
                multiple of 16.

        Returns:
            (B, 1, S / 16, S / 16) float real-vs-fake *logits* (no sigmoid).
        """
        return self.main(x)
