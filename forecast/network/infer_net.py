"""INFER's ``SkipLSTMEnDe`` network (Srikanth et al., IROS 2019), checkpoint-compatible.

The architecture of the official ``talsperre/INFER`` ``Model.py`` with the settings of its
KITTI main model (``activation = relu``, ``batchnorm = False``, ``softmax = False``, five
input channels, 256² input):

* encoder: three ``conv3×3 (bias) → ReLU → max-pool 2`` stages with 16, 32, 64 channels;
* ConvLSTM cells (3×3, gates ``i, f, o, g`` from one convolution of ``[x, h]``) at the
  bottleneck (``convlstm``, 64 → 64 at 32²) and on both skip connections (``skip1``,
  16 → 16 at 128²; ``skip2``, 32 → 32 at 64²);
* decoder: ``relu(deconv3(h)) + relu(h2)``, ``relu(deconv2(·)) + relu(h1)``,
  ``relu(deconv1(·))`` (transposed 3×3 convolutions, stride 2), then a 1×1 ``classifier``
  to one raw score map.

State-dict keys are the official ones: ``conv1.*``, ``conv2.*``, ``conv3.*``,
``deconv3.*``, ``deconv2.*``, ``deconv1.*``, ``convlstm.conv.*``, ``skip1.conv.*``,
``skip2.conv.*``, ``classifier.*`` (weights and biases).

State behaviour. The official decoder applies its ``ReLU(inplace=True)`` to the skip
hidden states ``h2`` and ``h1`` themselves, so the ``h1``, ``h2`` it carries to the next
frame are rectified (``h``, ``c``, ``c1``, ``c2`` are not). :class:`InferNet` reproduces this
by default (``rectify_skip_state=True``, needed to give the official outputs with the
official weights); switch it off for models trained here if wanted.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevcore.checkpoints import check_state_dict
from bevcore.errors import BevappsError, InputFormatError
from bevcore.files import atomic_write, check_input_file

__all__ = ["InferNet", "InferState", "load_official_checkpoint", "save_official_checkpoint"]

#: (h, c, h1, c1, h2, c2), the official order of ``SkipLSTMEnDe``'s state tuple.
InferState = tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]

# numpy globals an official checkpoint's pickle references (numpy float64 losses), in the
# spellings numpy 1.x (which wrote them) and numpy 2 use. Nothing broader is allowed.
_NUMPY_SAFE_GLOBALS: list = [
    np.dtype,
    (np._core.multiarray.scalar, "numpy.core.multiarray.scalar"),
    np._core.multiarray.scalar,
    np.dtypes.Float64DType,
    np.dtypes.Float32DType,
]


class _ConvLSTMCell(nn.Module):
    """INFER's ConvLSTM cell: one ``conv`` (``in + hidden → 4·hidden``, 3×3, bias); gate order i, f, o, g."""

    def __init__(self, in_channels: int, hidden: int):
        super().__init__()
        self.hidden = hidden
        self.conv = nn.Conv2d(in_channels + hidden, 4 * hidden, 3, padding=1, bias=True)

    def forward(self, x: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        i, f, o, g = torch.split(self.conv(torch.cat([x, h], dim=1)), self.hidden, dim=1)
        c_next = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        return torch.sigmoid(o) * torch.tanh(c_next), c_next


class InferNet(nn.Module):
    """INFER's ``SkipLSTMEnDe`` (KITTI main-model settings).

    ``out, state = net.step(x, state)``: x (B, 5, S, S) float32 in [0, 1] (S divisible by
    8; 256 for official weights), ``state = None`` at a sequence start → out (B, 1, S, S)
    the raw score map and the new state ``(h, c, h1, c1, h2, c2)``.
    """

    in_channels = 5

    def __init__(self, rectify_skip_state: bool = True, in_channels: int = 5):
        super().__init__()
        self.rectify_skip_state = rectify_skip_state
        self.in_channels = in_channels
        self.conv1 = nn.Conv2d(in_channels, 16, 3, 1, 1)
        self.conv2 = nn.Conv2d(16, 32, 3, 1, 1)
        self.conv3 = nn.Conv2d(32, 64, 3, 1, 1)
        self.deconv3 = nn.ConvTranspose2d(64, 32, 3, 2, 1, 1)
        self.deconv2 = nn.ConvTranspose2d(32, 16, 3, 2, 1, 1)
        self.deconv1 = nn.ConvTranspose2d(16, 8, 3, 2, 1, 1)
        self.convlstm = _ConvLSTMCell(64, 64)
        self.skip1 = _ConvLSTMCell(16, 16)
        self.skip2 = _ConvLSTMCell(32, 32)
        self.classifier = nn.Conv2d(8, 1, 1)
        self._init_weights()

    def _init_weights(self) -> None:
        """The official ``initType = "default"``: N(0, √(2 / (k² · out))) weights, zero biases."""
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                n = m.kernel_size[0] * m.kernel_size[1] * m.out_channels
                nn.init.normal_(m.weight, 0.0, float(np.sqrt(2.0 / n)))
                nn.init.zeros_(m.bias)

    def zero_state(self, x: Tensor) -> InferState:
        """The all-zero state that starts a sequence, on ``x``'s device and dtype.

        Args:
            x: (B, in_channels, S, S) an input of the sequence (only its batch size, side and dtype
                are used).

        Returns:
            ``(h, c, h1, c1, h2, c2)``: zeros of (B, 64, S/8, S/8) twice, (B, 16, S/2, S/2) twice,
            (B, 32, S/4, S/4) twice.
        """
        b, _, s, _ = x.shape
        z = lambda ch, k: x.new_zeros((b, ch, s // k, s // k))  # noqa: E731
        return (z(64, 8), z(64, 8), z(16, 2), z(16, 2), z(32, 4), z(32, 4))

    def step(self, x: Tensor, state: InferState | None = None) -> tuple[Tensor, InferState]:
        """One frame.

        Args:
            x: (B, in_channels, S, S) float32 input channels in [0, 1], S divisible by 8 (256 for
                official weights).
            state: ``(h, c, h1, c1, h2, c2)`` of the previous frame (see :meth:`zero_state` for the
                shapes), or ``None`` at a sequence start (zeros).

        Returns:
            ``(out, state)``: the raw score map (B, 1, S, S) and the new state (``h1``, ``h2``
            rectified when ``rectify_skip_state``).

        Raises:
            BevappsError: ``x`` not (B, in_channels, S, S) with S divisible by 8, a state of other
                than six tensors, or one that does not fit ``x``.
        """
        if x.ndim != 4 or x.shape[1] != self.in_channels or x.shape[2] != x.shape[3] or x.shape[2] % 8:
            raise BevappsError(
                f"InferNet.step expects x of shape (B, {self.in_channels}, S, S) with S divisible "
                f"by 8 (256 for official weights), got {tuple(x.shape)}"
            )
        if state is None:
            state = self.zero_state(x)
        if len(state) != 6:
            raise BevappsError(f"InferNet state must be (h, c, h1, c1, h2, c2), got {len(state)} tensors")
        h, c, h1, c1, h2, c2 = state
        if h.shape[0] != x.shape[0] or h.shape[-1] * 8 != x.shape[-1]:
            raise BevappsError(
                f"InferNet state of shape {tuple(h.shape)} does not fit input {tuple(x.shape)}"
            )
        conv1 = F.max_pool2d(F.relu(self.conv1(x)), 2)
        conv2 = F.max_pool2d(F.relu(self.conv2(conv1)), 2)
        conv3 = F.max_pool2d(F.relu(self.conv3(conv2)), 2)
        h, c = self.convlstm(conv3, h, c)
        h2, c2 = self.skip2(conv2, h2, c2)
        h1, c1 = self.skip1(conv1, h1, c1)
        r2, r1 = F.relu(h2), F.relu(h1)
        d3 = F.relu(self.deconv3(h)) + r2
        d2 = F.relu(self.deconv2(d3)) + r1
        d1 = F.relu(self.deconv1(d2))
        out = self.classifier(d1)
        if self.rectify_skip_state:  # the official in-place ReLU rectifies the carried h1, h2
            h1, h2 = r1, r2
        return out, (h, c, h1, c1, h2, c2)

    def forward(self, x: Tensor, state: InferState | None = None) -> tuple[Tensor, InferState]:
        """Same as :meth:`step`.

        Args:
            x: (B, in_channels, S, S) float32 input channels in [0, 1], S divisible by 8.
            state: ``(h, c, h1, c1, h2, c2)`` or ``None`` (zeros).

        Returns:
            ``(out (B, 1, S, S) raw scores, new state)``.

        Raises:
            BevappsError: see :meth:`step`.
        """
        return self.step(x, state)

    @classmethod
    def from_official(cls, path: str | os.PathLike, rectify_skip_state: bool = True) -> "InferNet":
        """Load an official INFER checkpoint (``checkpoint.tar`` / ``checkpoint_future.tar``).

        Args:
            path: the checkpoint file.
            rectify_skip_state: reproduce the official rectified skip states (needed for the
                official outputs).

        Returns:
            An eval-mode CPU :class:`InferNet` with the checkpoint's float32 weights.

        Raises:
            InputFormatError: the file is unreadable or not INFER's format (see
                :func:`load_official_checkpoint`), or its state dict has missing, unknown,
                mis-shaped or non-tensor keys, or non-finite weights (the message lists them;
                :func:`bevcore.checkpoints.check_state_dict`).
        """
        net = cls(rectify_skip_state=rectify_skip_state)
        ckpt = load_official_checkpoint(path)
        net.load_state_dict(_checked_state(net, ckpt["model_state_dict"], path))
        return net.eval()


def load_official_checkpoint(path: str | os.PathLike) -> dict:
    """Read an official INFER checkpoint safely.

    The files were written by PyTorch 0.4 on GPUs (pre-zip container, ``cuda:0``
    storages, numpy float64 losses): loaded with ``map_location="cpu"`` and
    ``weights_only=True`` plus an allowlist of exactly the numpy scalar/dtype globals.

    Args:
        path: the checkpoint file.

    Returns:
        The dict (``epoch``, ``model_state_dict``, ``optimizer_state_dict``, ``train_loss``,
        ``valid_loss``).

    Raises:
        InputFormatError: naming the file, if it is missing or not a regular file, not a
            torch file (truncated, corrupt), holds pickled objects outside the allowlist, or is
            not a dict with ``model_state_dict``.
    """
    path = Path(path)
    check_input_file(path, "INFER checkpoint", max_bytes=None)
    try:
        with torch.serialization.safe_globals(_NUMPY_SAFE_GLOBALS):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        from bevcore.checkpoints import refused_pickle, unpickler_reason  # without torch's weights_only=False hint

        if not refused_pickle(exc, path):  # not a pickle at all
            raise InputFormatError(f"cannot read the INFER checkpoint: {unpickler_reason(exc)}", path) from None
        raise InputFormatError(
            f"refused: the checkpoint holds pickled objects outside the weights-only allowlist (possibly code; "
            f"{unpickler_reason(exc)})", path
        ) from None
    except Exception as exc:  # truncated, corrupt, not a torch file
        raise InputFormatError(
            f"cannot read the INFER checkpoint: {type(exc).__name__}: {exc}", path
        ) from None
    if not isinstance(obj, Mapping) or "model_state_dict" not in obj:
        got = sorted(obj) if isinstance(obj, Mapping) else type(obj).__name__
        raise InputFormatError(
            f"expected a dict with 'model_state_dict' (INFER's checkpoint format), got {got}", path
        )
    return dict(obj)


def _checked_state(net: nn.Module, state: Mapping, path) -> dict[str, Tensor]:
    state = dict(state)
    if any(k.startswith("module.") for k in state):  # saved from nn.DataParallel
        state = {k.removeprefix("module."): v for k, v in state.items()}
    what = "INFER checkpoint (SkipLSTMEnDe: 5 channels, no batch-norm)"
    filtered, _ = check_state_dict(net, state, path, what=what, refuse_unused=True)
    return {k: v.to(torch.float32) for k, v in filtered.items()}


def save_official_checkpoint(
    path: str | os.PathLike,
    net: InferNet,
    epoch: int = 0,
    train_loss: float = 0.0,
    valid_loss: float = 0.0,
    optimizer: torch.optim.Optimizer | None = None,
    legacy_format: bool = False,
) -> Path:
    """Write ``net`` in INFER's checkpoint format (the dict its ``train.py`` saves), atomically.

    Losses are stored as numpy float64, as the official files have them. The parent folder
    is created; the file is written to a temporary name and renamed.

    Args:
        path: the file to write.
        net: the network whose ``state_dict`` is saved.
        epoch: the ``epoch`` entry.
        train_loss: the ``train_loss`` entry.
        valid_loss: the ``valid_loss`` entry.
        optimizer: its ``state_dict`` is saved too; ``None`` = an empty dict.
        legacy_format: the pre-zip container of PyTorch < 1.6, as the official files are.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    ckpt = {
        "epoch": int(epoch),
        "model_state_dict": net.state_dict(),
        "optimizer_state_dict": optimizer.state_dict() if optimizer is not None else {},
        "train_loss": np.float64(train_loss),
        "valid_loss": np.float64(valid_loss),
    }
    with atomic_write(path, "wb") as f:  # a temporary file beside it, renamed when complete
        torch.save(ckpt, f, _use_new_zipfile_serialization=not legacy_format)
    return path
