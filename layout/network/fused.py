"""The inference form of MonoLayout's decoder (:class:`FusedDecoder`).

Batch norms are folded into the convolutions (torch's ``fuse_conv_bn_weights``) and each
"nearest 2x up-sample, then 3x3 convolution" pair runs as one sub-pixel convolution at the lower
resolution; see the Python API section of docs/layout.md.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.utils.fusion import fuse_conv_bn_weights

if TYPE_CHECKING:
    from layout.network.blocks import LayoutDecoder

__all__ = ["FusedDecoder"]

# Sub-pixel form of "nearest 2x up-sampling, then a 3x3 convolution with zero padding 1": output
# row 2i + a reads up-sampled rows 2i + a - 1 .. 2i + a + 1, i.e. input rows (i - 1, i, i) for a = 0
# and (i, i, i + 1) for a = 1. So each output phase (a, b) is a 3x3 convolution of the input whose
# taps are sums of the original taps: {input-row offset: original kernel rows} below, likewise for
# columns. The four phases become 4x the output channels, interleaved by pixel_shuffle.
_PHASE_TAPS = {0: ((0, (0,)), (1, (1, 2))), 1: ((1, (0, 1)), (2, (2,)))}


def _subpixel_weight(weight: Tensor) -> Tensor:
    """(O, I, 3, 3) kernel on the 2x nearest-up-sampled input → (4·O, I, 3, 3) kernel on the
    input whose output channel ``4·o + 2·a + b`` is phase (a, b) of channel o (pixel_shuffle's order)."""
    o, i = weight.shape[:2]
    out = weight.new_zeros(o, 2, 2, i, 3, 3)
    for a in (0, 1):
        for b in (0, 1):
            for row, src_rows in _PHASE_TAPS[a]:
                for col, src_cols in _PHASE_TAPS[b]:
                    out[:, a, b, :, row, col] = weight[:, :, list(src_rows)][:, :, :, list(src_cols)].sum(dim=(2, 3))
    return out.reshape(o * 4, i, 3, 3)


def _folded(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[Tensor, Tensor]:
    """Weight and bias of ``bn(conv(x))`` as one convolution (batch norm in eval mode)."""
    w, b = fuse_conv_bn_weights(conv.weight, conv.bias, bn.running_mean, bn.running_var, bn.eps,
                                bn.weight, bn.bias)
    return w.detach(), b.detach()


class FusedDecoder:
    """An eval-mode :class:`LayoutDecoder` for inference.

    Batch norms are folded into the convolutions and each "up-sample, convolve" pair is done as
    one sub-pixel convolution at the lower resolution (the same function, to float rounding;
    fewer and larger kernels), in channels-last memory format. A snapshot of the weights at that moment. Calling it maps
    (B, 128, h, w) features to (B, 2, 32h, 32w) logits, as the decoder does.

    Args:
        decoder: the decoder to fold (its batch-norm running statistics are used).
        dtype: the floating type of the folded weights (None: each keeps the decoder's).
    """

    def __init__(self, decoder: LayoutDecoder, dtype: torch.dtype | None = None) -> None:
        fmt = torch.channels_last
        self.stages: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []
        with torch.no_grad():
            for stage in decoder.stages:
                w1, b1 = _folded(stage.conv1, stage.bn1)
                w2, b2 = _folded(stage.conv2, stage.bn2)
                w2, b2 = _subpixel_weight(w2), b2.repeat_interleave(4)
                self.stages.append(tuple(t.to(dtype or t.dtype).contiguous(memory_format=fmt) if t.ndim == 4
                                         else t.to(dtype or t.dtype) for t in (w1, b1, w2, b2)))
            head = decoder.head.conv
            self.head = (head.weight.detach().to(dtype or head.weight.dtype).contiguous(memory_format=fmt),
                         head.bias.detach().to(dtype or head.bias.dtype))

    def __call__(self, x: Tensor) -> Tensor:
        x = x.contiguous(memory_format=torch.channels_last)
        for w1, b1, w2, b2 in self.stages:
            x = F.relu(F.conv2d(x, w1, b1, padding=1))
            x = F.pixel_shuffle(F.conv2d(x, w2, b2, padding=1), 2)
        return F.conv2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), *self.head)
