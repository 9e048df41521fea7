"""ResNet-18 written here (torchvision cannot be imported), state-dict compatible with torchvision.

The module tree, and therefore every state-dict key and shape, equals torchvision's
``resnet18``: ``conv1``, ``bn1``, ``layer1.0.conv1`` … ``layer4.1.bn2``,
``layerK.0.downsample.{0,1}`` for K = 2, 3, 4, and ``fc``. A torchvision (or model-zoo)
``resnet18`` state dict therefore loads unchanged; see :func:`load_resnet_state_dict`,
which also accepts the old model-zoo files that carry no ``num_batches_tracked`` buffers.

``ResNet(num_classes=None)`` builds the bare trunk (no ``avgpool``/``fc``), which is what
MonoLayout's encoder uses; its keys are torchvision's minus ``fc.*``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from os import PathLike

import torch
from torch import Tensor, nn

from bevcore.checkpoints import check_state_dict

__all__ = ["BasicBlock", "ResNet", "check_state_dict", "load_resnet_state_dict", "resnet18"]

NormLayer = Callable[[int], nn.Module]


def conv3x3(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    """3×3 convolution, zero padding 1, no bias (followed by a norm layer).

    Args:
        in_channels: input channels.
        out_channels: output channels.
        stride: the stride, in px; 2 halves H and W.

    Returns:
        A new ``nn.Conv2d``: (B, in_channels, H, W) → (B, out_channels, H / stride, W / stride).
    """
    return nn.Conv2d(in_channels, out_channels, kernel_size=3, stride=stride, padding=1, bias=False)


def conv1x1(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    """1×1 convolution, no bias: the projection of a down-sampling shortcut.

    Args:
        in_channels: input channels.
        out_channels: output channels.
        stride: the stride, in px; 2 halves H and W.

    Returns:
        A new ``nn.Conv2d``: (B, in_channels, H, W) → (B, out_channels, H / stride, W / stride).
    """
    return nn.Conv2d(in_channels, out_channels, kernel_size=1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3×3 convolutions with a residual shortcut.

    x: (B, in_channels, H, W) → (B, channels, H / stride, W / stride).

    Args:
        in_channels: input channels.
        channels: output channels (``expansion`` is 1).
        stride: the first convolution's stride, px.
        downsample: the shortcut's projection (None: identity; needed when the stride or the
            channels change).
        norm_layer: a callable ``channels → module``.
    """

    expansion = 1

    def __init__(
        self,
        in_channels: int,
        channels: int,
        stride: int = 1,
        downsample: nn.Module | None = None,
        norm_layer: NormLayer = nn.BatchNorm2d,
    ) -> None:
        super().__init__()
        self.conv1 = conv3x3(in_channels, channels, stride)
        self.bn1 = norm_layer(channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(channels, channels)
        self.bn2 = norm_layer(channels)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: Tensor) -> Tensor:
        """conv3×3 + BN + ReLU, conv3×3 + BN, add the (projected) shortcut, ReLU.

        Args:
            x: (B, in_channels, H, W) float features.

        Returns:
            (B, channels, H / stride, W / stride) float features.
        """
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """ResNet with torchvision's module names.

    x: (B, 3, H, W) float32, already normalised → ``forward``: (B, num_classes) logits;
    ``forward_features``: (B, 512, H / 32, W / 32) ``layer4`` features (BasicBlock).

    Args:
        layers: blocks per stage, ``(2, 2, 2, 2)`` for ResNet-18.
        num_classes: size of ``fc``; ``None`` builds the trunk only (no ``avgpool``/``fc``).
        norm_layer: a callable ``channels → module`` (torchvision's ``norm_layer`` hook).
    """

    def __init__(
        self,
        layers: tuple[int, int, int, int] = (2, 2, 2, 2),
        num_classes: int | None = 1000,
        norm_layer: NormLayer = nn.BatchNorm2d,
        block: type[BasicBlock] = BasicBlock,
    ) -> None:
        super().__init__()
        self._norm_layer = norm_layer
        self._in_channels = 64
        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = norm_layer(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_stage(block, 64, layers[0], stride=1)
        self.layer2 = self._make_stage(block, 128, layers[1], stride=2)
        self.layer3 = self._make_stage(block, 256, layers[2], stride=2)
        self.layer4 = self._make_stage(block, 512, layers[3], stride=2)
        self.out_channels = 512 * block.expansion
        if num_classes is not None:
            self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
            self.fc = nn.Linear(self.out_channels, num_classes)
        self._init_weights()

    def _make_stage(self, block: type[BasicBlock], channels: int, blocks: int, stride: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self._in_channels != channels * block.expansion:
            downsample = nn.Sequential(
                conv1x1(self._in_channels, channels * block.expansion, stride),
                self._norm_layer(channels * block.expansion),
            )
        stage = [block(self._in_channels, channels, stride, downsample, self._norm_layer)]
        self._in_channels = channels * block.expansion
        stage += [block(self._in_channels, channels, norm_layer=self._norm_layer) for _ in range(1, blocks)]
        return nn.Sequential(*stage)

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward_features(self, x: Tensor) -> Tensor:
        """The trunk up to ``layer4``.

        Args:
            x: (B, 3, H, W) float32 images, already normalised.

        Returns:
            (B, 512, H / 32, W / 32) float ``layer4`` features.
        """
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    def forward(self, x: Tensor) -> Tensor:
        """The classifier: trunk, global average pool, ``fc``.

        Args:
            x: (B, 3, H, W) float32 images, already normalised.

        Returns:
            (B, num_classes) float logits.

        Raises:
            RuntimeError: if this ResNet was built with ``num_classes=None`` (no ``fc``).
        """
        if not hasattr(self, "fc"):
            raise RuntimeError("this ResNet was built without a classifier (num_classes=None); "
                               "use forward_features")
        return self.fc(torch.flatten(self.avgpool(self.forward_features(x)), 1))


def _resnet(layers: tuple[int, int, int, int], **kwargs) -> ResNet:
    return ResNet(layers, block=BasicBlock, **kwargs)


def resnet18(*, num_classes: int | None = 1000, norm_layer: NormLayer = nn.BatchNorm2d) -> ResNet:
    """ResNet-18 (randomly initialised), torchvision's state-dict layout.

    Args:
        num_classes: size of ``fc``; ``None`` gives the trunk without ``avgpool``/``fc``.
        norm_layer: a callable ``channels → module`` (torchvision's ``norm_layer`` hook).

    Returns:
        A new :class:`ResNet` with ``(2, 2, 2, 2)`` :class:`BasicBlock` stages.
    """
    return _resnet((2, 2, 2, 2), num_classes=num_classes, norm_layer=norm_layer)


def load_resnet_state_dict(
    model: ResNet, state: Mapping[str, object], path: str | PathLike | None = None
) -> list[str]:
    """Load a torchvision ``resnet18`` state dict into ``model``; returns the unused keys.

    For a trunk (``num_classes=None``) the ``fc.*`` entries are unused and dropped; old model-zoo
    files without ``num_batches_tracked`` buffers load with those set to zero.

    Args:
        model: the network to load into (in place).
        state: the state dict (name → tensor).
        path: the file it came from, for messages (None: none).

    Returns:
        The sorted names of the keys in ``state`` that ``model`` has no place for.

    Raises:
        InputFormatError: naming ``path`` and listing every missing, mis-shaped or non-tensor key.
    """
    filtered, unused = check_state_dict(model, state, path, what="ResNet state dict")
    model.load_state_dict(filtered, strict=True)
    return unused
