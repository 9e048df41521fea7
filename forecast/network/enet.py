"""ENet (Paszke et al., "ENet: A Deep Neural Network Architecture for Real-Time Semantic
Segmentation", 2016), with configurable widths so that it stays small.

Structure (resolutions for an ``N × N`` input):

* **initial block** — ``3 × 3`` stride-2 convolution (``w0 − C_in`` filters) concatenated
  with a ``2 × 2`` max-pool of the input → ``w0`` channels at ``N/2``; BN, PReLU.
* **stage 1** — a downsampling bottleneck to ``w1`` channels at ``N/4`` (main branch
  ``2 × 2`` stride-2 projection; shortcut max-pool *with indices* and zero channel
  padding), then ``stage1_blocks`` bottlenecks.
* **stage 2** — the same to ``w2`` channels at ``N/8``, then ``stage2_blocks``
  bottlenecks (ENet's sequence: regular, dilated 2, asymmetric 5, dilated 4, …).
* **decoder** — upsampling bottlenecks that *max-unpool* with the stored indices
  (``N/8 → N/4 → N/2``), regular bottlenecks after each, and a final ``2 × 2``
  transposed convolution to ``out_channels`` at ``N``.

A bottleneck is ENet's: ``1 × 1`` projection (÷ ``projection_ratio``) → main convolution
(regular ``3 × 3``, dilated ``3 × 3`` or asymmetric ``k × 1`` then ``1 × k``) →
``1 × 1`` expansion → spatial dropout, added to the shortcut, PReLU; BN after every
convolution. Block names in configs: ``"regular"``, ``"dilatedD"`` (e.g. ``"dilated4"``),
``"asymmetricK"`` (e.g. ``"asymmetric5"``).

:class:`ENetEncoder` returns the bottleneck features plus the two skip features
(``N/2``, ``N/4``) and the pooling indices, so that :mod:`forecast.network.model` can put a
ConvLSTM on the bottleneck and on each skip; :class:`ENetDecoder` adds the (recurrent)
skip features after each unpooling stage. :class:`ENet` chains the two for plain
single-frame use.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevcore.errors import BevappsError

__all__ = [
    "BLOCK_KINDS",
    "Bottleneck",
    "DownsamplingBottleneck",
    "ENet",
    "ENetConfig",
    "ENetDecoder",
    "ENetEncoder",
    "EncoderOutput",
    "InitialBlock",
    "UpsamplingBottleneck",
    "parse_block",
]

BLOCK_KINDS = ("regular", "dilated", "asymmetric")
_BLOCK_RE = re.compile(r"(regular)|(dilated)(\d+)|(asymmetric)(\d+)")


def parse_block(name: str) -> tuple[str, int]:
    """Parse a block name of a config.

    ``"regular"`` → ``("regular", 1)``; ``"dilated4"`` → ``("dilated", 4)``; ``"asymmetric5"`` →
    ``("asymmetric", 5)``.

    Args:
        name: ``"regular"``, ``"dilatedD"`` (dilation D ≥ 1) or ``"asymmetricK"`` (odd kernel K ≥ 3).

    Returns:
        ``(kind, parameter)``: the kind of :data:`BLOCK_KINDS` and its dilation or kernel size
        (1 for ``"regular"``).

    Raises:
        BevappsError: an unknown name, a dilation below 1, or an even or too small kernel.
    """
    m = _BLOCK_RE.fullmatch(name) if isinstance(name, str) else None
    if m is None:
        raise BevappsError(f"unknown ENet block {name!r}; valid: 'regular', 'dilatedD' (D >= 1, e.g. "
                           "'dilated4'), 'asymmetricK' (odd K >= 3, e.g. 'asymmetric5')")
    if m[1]:
        return "regular", 1
    if m[2]:
        d = int(m[3])
        if d < 1:
            raise BevappsError(f"ENet block {name!r}: dilation must be >= 1")
        return "dilated", d
    k = int(m[5])
    if k < 3 or k % 2 == 0:
        raise BevappsError(f"ENet block {name!r}: asymmetric kernel must be odd and >= 3")
    return "asymmetric", k


@dataclass(frozen=True)
class ENetConfig:
    """Widths and blocks of an ENet; the defaults are a small variant (ENet's own widths
    are ``(16, 64, 128)`` with 4 stage-1 blocks and 8 (twice) at stage 2/3)."""

    in_channels: int = 5
    out_channels: int = 1
    widths: tuple[int, int, int] = (8, 16, 32)
    stage1_blocks: tuple[str, ...] = ("regular",)
    stage2_blocks: tuple[str, ...] = ("regular", "dilated2", "asymmetric5", "dilated4")
    decoder_blocks: tuple[int, int] = (1, 1)  # regular bottlenecks after the N/4 and N/2 unpooling
    projection_ratio: int = 4
    dropout: float = 0.0

    def __post_init__(self) -> None:
        for name in ("in_channels", "out_channels", "projection_ratio"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise BevappsError(f"ENetConfig.{name} must be a positive integer, got {v!r}")
        w = tuple(self.widths)
        if len(w) != 3 or any(not isinstance(x, int) or x < 1 for x in w):
            raise BevappsError(f"ENetConfig.widths must be 3 positive integers (N/2, N/4, N/8), got {self.widths!r}")
        if not w[0] > self.in_channels:
            raise BevappsError(f"ENetConfig.widths[0] ({w[0]}) must exceed in_channels ({self.in_channels}): "
                               "the initial block concatenates conv filters with the pooled input")
        if not (w[0] <= w[1] <= w[2]):
            raise BevappsError(f"ENetConfig.widths must be non-decreasing (downsampling pads channels), got {w}")
        if len(self.decoder_blocks) != 2 or any(not isinstance(x, int) or x < 0 for x in self.decoder_blocks):
            raise BevappsError(f"ENetConfig.decoder_blocks must be 2 non-negative integers, got {self.decoder_blocks!r}")
        for b in (*self.stage1_blocks, *self.stage2_blocks):
            parse_block(b)
        if not 0.0 <= self.dropout < 1.0:
            raise BevappsError(f"ENetConfig.dropout must lie in [0, 1), got {self.dropout!r}")


def _internal(channels: int, ratio: int) -> int:
    return max(1, channels // ratio)


def _dropout(layer: nn.Dropout2d, x: Tensor) -> Tensor:
    """``layer(x)``, skipped where it is the identity (inference, or p = 0)."""
    return layer(x) if layer.training and layer.p > 0 else x


class InitialBlock(nn.Module):
    """(B, C_in, H, W) → (B, out, H/2, W/2): ``[conv3×3/2 (out − C_in filters), maxpool2×2(x)]``, BN, PReLU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels - in_channels, 3, stride=2, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)
        self.act = nn.PReLU(out_channels)

    def forward(self, x: Tensor) -> Tensor:
        """``[conv3×3/2(x), maxpool2×2(x)]``, BN, PReLU.

        Args:
            x: (B, C_in, H, W) float input, H and W even.

        Returns:
            (B, out_channels, H/2, W/2) float features.
        """
        return self.act(self.bn(torch.cat([self.conv(x), F.max_pool2d(x, 2)], dim=1)))


class Bottleneck(nn.Module):
    """ENet's non-downsampling bottleneck (regular, dilated or asymmetric main convolution)."""

    def __init__(self, channels: int, kind: str = "regular", *, projection_ratio: int = 4, dropout: float = 0.0):
        super().__init__()
        block, param = parse_block(kind)
        mid = _internal(channels, projection_ratio)
        self.kind = kind
        self.project = nn.Sequential(nn.Conv2d(channels, mid, 1, bias=False), nn.BatchNorm2d(mid), nn.PReLU(mid))
        if block == "asymmetric":
            main: list[nn.Module] = [nn.Conv2d(mid, mid, (param, 1), padding=(param // 2, 0), bias=False),
                                     nn.Conv2d(mid, mid, (1, param), padding=(0, param // 2), bias=False)]
        else:
            main = [nn.Conv2d(mid, mid, 3, padding=param, dilation=param, bias=False)]
        self.main = nn.Sequential(*main, nn.BatchNorm2d(mid), nn.PReLU(mid))
        self.expand = nn.Sequential(nn.Conv2d(mid, channels, 1, bias=False), nn.BatchNorm2d(channels))
        self.dropout = nn.Dropout2d(dropout)
        self.act = nn.PReLU(channels)

    def forward(self, x: Tensor) -> Tensor:
        """Projection → main convolution → expansion → dropout, added to ``x``, PReLU.

        Args:
            x: (B, channels, H, W) float features.

        Returns:
            (B, channels, H, W) float features (same shape).
        """
        return self.act(x + _dropout(self.dropout, self.expand(self.main(self.project(x)))))


class DownsamplingBottleneck(nn.Module):
    """(B, in, H, W) → (B, out, H/2, W/2) and the max-pool indices (B, in, H/2, W/2)."""

    def __init__(self, in_channels: int, out_channels: int, *, projection_ratio: int = 4, dropout: float = 0.0):
        super().__init__()
        mid = _internal(in_channels, projection_ratio)
        self.pad_channels = out_channels - in_channels
        self.project = nn.Sequential(nn.Conv2d(in_channels, mid, 2, stride=2, bias=False), nn.BatchNorm2d(mid),
                                     nn.PReLU(mid))
        self.main = nn.Sequential(nn.Conv2d(mid, mid, 3, padding=1, bias=False), nn.BatchNorm2d(mid), nn.PReLU(mid))
        self.expand = nn.Sequential(nn.Conv2d(mid, out_channels, 1, bias=False), nn.BatchNorm2d(out_channels))
        self.dropout = nn.Dropout2d(dropout)
        self.act = nn.PReLU(out_channels)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Halve the resolution; the shortcut is a max-pool, zero-padded to ``out_channels``.

        Args:
            x: (B, in_channels, H, W) float features, H and W even.

        Returns:
            ``(y, indices)``: features (B, out_channels, H/2, W/2) and the max-pool indices
            (B, in_channels, H/2, W/2) for :class:`UpsamplingBottleneck`.
        """
        shortcut, indices = F.max_pool2d(x, 2, return_indices=True)
        if self.pad_channels:
            shortcut = F.pad(shortcut, (0, 0, 0, 0, 0, self.pad_channels))
        return self.act(shortcut + _dropout(self.dropout, self.expand(self.main(self.project(x))))), indices


class UpsamplingBottleneck(nn.Module):
    """(B, in, H, W) + indices (B, out, H, W) → (B, out, 2H, 2W).

    Shortcut: ``1 × 1`` conv + BN, then max-unpooling with the encoder's indices; main
    branch: projection, ``3 × 3`` stride-2 transposed convolution, expansion.
    """

    def __init__(self, in_channels: int, out_channels: int, *, projection_ratio: int = 4, dropout: float = 0.0):
        super().__init__()
        mid = _internal(in_channels, projection_ratio)
        self.shortcut = nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, bias=False), nn.BatchNorm2d(out_channels))
        self.project = nn.Sequential(nn.Conv2d(in_channels, mid, 1, bias=False), nn.BatchNorm2d(mid), nn.PReLU(mid))
        self.main = nn.Sequential(nn.ConvTranspose2d(mid, mid, 3, stride=2, padding=1, output_padding=1, bias=False),
                                  nn.BatchNorm2d(mid), nn.PReLU(mid))
        self.expand = nn.Sequential(nn.Conv2d(mid, out_channels, 1, bias=False), nn.BatchNorm2d(out_channels))
        self.dropout = nn.Dropout2d(dropout)
        self.act = nn.PReLU(out_channels)

    def forward(self, x: Tensor, indices: Tensor) -> Tensor:
        # max_unpool2d's default output size with kernel 2 and stride 2 is (2H, 2W): no
        # output_size argument (its checks cost more than the unpooling on these small maps)
        """Double the resolution, max-unpooling the shortcut with the encoder's indices.

        Args:
            x: (B, in_channels, H, W) float features.
            indices: (B, out_channels, H, W) max-pool indices of the matching
                :class:`DownsamplingBottleneck` (its ``in_channels`` = this ``out_channels``).

        Returns:
            (B, out_channels, 2H, 2W) float features.
        """
        shortcut = F.max_unpool2d(self.shortcut(x), indices, 2)
        return self.act(shortcut + _dropout(self.dropout, self.expand(self.main(self.project(x)))))


@dataclass(frozen=True)
class EncoderOutput:
    """features: (B, w2, N/8, N/8); skips: ((B, w0, N/2, N/2), (B, w1, N/4, N/4));
    indices: pooling indices of stage 1 (B, w0, N/4, N/4) and stage 2 (B, w1, N/8, N/8)."""

    features: Tensor
    skips: tuple[Tensor, Tensor]
    indices: tuple[Tensor, Tensor]


class ENetEncoder(nn.Module):
    """Initial block + stages 1 and 2 of ENet; input sides must be multiples of 8."""

    def __init__(self, config: ENetConfig) -> None:
        super().__init__()
        w0, w1, w2 = config.widths
        kw = {"projection_ratio": config.projection_ratio, "dropout": config.dropout}
        self.config = config
        self.initial = InitialBlock(config.in_channels, w0)
        self.down1 = DownsamplingBottleneck(w0, w1, **kw)
        self.stage1 = nn.Sequential(*[Bottleneck(w1, b, **kw) for b in config.stage1_blocks])
        self.down2 = DownsamplingBottleneck(w1, w2, **kw)
        self.stage2 = nn.Sequential(*[Bottleneck(w2, b, **kw) for b in config.stage2_blocks])

    def forward(self, x: Tensor) -> EncoderOutput:
        """Initial block, stage 1 and stage 2.

        Args:
            x: (B, in_channels, N, N) float input, sides multiples of 8 (need not be square).

        Returns:
            The :class:`EncoderOutput`: features (B, w2, N/8, N/8), skips at N/2 and N/4, and the
            pooling indices of both stages.

        Raises:
            BevappsError: ``x`` not 4-dimensional with ``in_channels`` channels and sides that are
                multiples of 8.
        """
        if x.ndim != 4 or x.shape[1] != self.config.in_channels or x.shape[2] % 8 or x.shape[3] % 8:
            raise BevappsError(f"ENet expects (B, {self.config.in_channels}, H, W) with H, W multiples of 8, "
                               f"got {tuple(x.shape)}")
        s0 = self.initial(x)
        y, i1 = self.down1(s0)
        s1 = self.stage1(y)
        y, i2 = self.down2(s1)
        return EncoderOutput(self.stage2(y), (s0, s1), (i1, i2))


class ENetDecoder(nn.Module):
    """Max-unpooling decoder: N/8 → N/4 (+ skip 1) → N/2 (+ skip 0) → N (transposed conv)."""

    def __init__(self, config: ENetConfig) -> None:
        super().__init__()
        w0, w1, w2 = config.widths
        kw = {"projection_ratio": config.projection_ratio, "dropout": config.dropout}
        self.up1 = UpsamplingBottleneck(w2, w1, **kw)
        self.stage1 = nn.Sequential(*[Bottleneck(w1, "regular", **kw) for _ in range(config.decoder_blocks[0])])
        self.up0 = UpsamplingBottleneck(w1, w0, **kw)
        self.stage0 = nn.Sequential(*[Bottleneck(w0, "regular", **kw) for _ in range(config.decoder_blocks[1])])
        self.head = nn.ConvTranspose2d(w0, config.out_channels, 2, stride=2)

    def forward(self, features: Tensor, skips: tuple[Tensor, Tensor], indices: tuple[Tensor, Tensor]) -> Tensor:
        """Unpool N/8 → N/4 (+ skip 1) → N/2 (+ skip 0), then a transposed convolution to N.

        Args:
            features: (B, w2, N/8, N/8) bottleneck features (``EncoderOutput.features``, or a
                recurrent state of the same shape).
            skips: ``((B, w0, N/2, N/2), (B, w1, N/4, N/4))`` skip features, added after each
                unpooling.
            indices: ``((B, w0, N/4, N/4), (B, w1, N/8, N/8))`` pooling indices of encoder stages 1
                and 2 (``EncoderOutput.indices``).

        Returns:
            (B, out_channels, N, N) float raw scores (logits).
        """
        y = self.stage1(self.up1(features, indices[1]) + skips[1])
        y = self.stage0(self.up0(y, indices[0]) + skips[0])
        return self.head(y)


class ZeroScoresDecoder(nn.Module):
    """What an :class:`ENetDecoder` whose output layer is all zeros computes: zero scores, without the work.

    A residual forecaster trained with ``--freeze-scores`` keeps its decoder's output layer at
    zero (weights and bias), so its scores are exactly zero whatever the features; the inference
    copy (:func:`forecast.network.checkpoint.fused_copy`) swaps such a decoder for this.

    Args:
        out_channels: the replaced decoder's output channels.
    """

    def __init__(self, out_channels: int) -> None:
        super().__init__()
        self.out_channels = out_channels

    def forward(self, features: Tensor, skips: tuple[Tensor, Tensor], indices: tuple[Tensor, Tensor]) -> Tensor:
        """Zero scores at twice the resolution of skip 0, as :meth:`ENetDecoder.forward` returns them.

        Args:
            features: the bottleneck features (unused; fixes dtype and device).
            skips: ``((B, w0, N/2, N/2), (B, w1, N/4, N/4))`` skip features (skip 0 gives the size).
            indices: the pooling indices (unused).

        Returns:
            (B, out_channels, N, N) zeros, in the features' dtype, on their device.
        """
        b, _, h, w = skips[0].shape
        return features.new_zeros(b, self.out_channels, 2 * h, 2 * w)


class ENet(nn.Module):
    """Single-frame ENet with additive skips: (B, C_in, N, N) → (B, C_out, N, N) scores."""

    def __init__(self, config: ENetConfig | None = None) -> None:
        super().__init__()
        self.config = config or ENetConfig()
        self.encoder = ENetEncoder(self.config)
        self.decoder = ENetDecoder(self.config)

    def forward(self, x: Tensor) -> Tensor:
        """Encoder then decoder on one frame.

        Args:
            x: (B, in_channels, N, N) float input, sides multiples of 8.

        Returns:
            (B, out_channels, N, N) float raw scores (logits).

        Raises:
            BevappsError: ``x`` of the wrong channels or sides (see :meth:`ENetEncoder.forward`).
        """
        e = self.encoder(x)
        return self.decoder(e.features, e.skips, e.indices)
