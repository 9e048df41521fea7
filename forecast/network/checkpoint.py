"""Checkpoint I/O and inference copies of the ConvLSTM-ENet forecaster.

One file per checkpoint (``torch.save`` of a dict: format tag, version, model config, CPU
state dict, optional extras), written atomically and read with ``weights_only=True``
(:meth:`forecast.network.model.ConvLSTMENet.save` / ``load`` / ``pretrained`` call these).
:func:`fused_copy` folds batch norms into the convolutions for inference.
"""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import Any, TypeVar

from torch import nn

from bevcore.checkpoints import check_state_dict, checkpoint_payload
from bevcore.errors import BevappsError, InputFormatError
from forecast.network.enet import ZeroScoresDecoder
from forecast.network.config import ForecastModelConfig
from layout.grid import BevGrid

#: A :class:`~forecast.network.model.ConvLSTMENet` (typed by its base, so that this module, which
#: the model's checkpoint methods call, does not import the model back).
Model = TypeVar("Model", bound=nn.Module)

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "DEFAULT_WEIGHTS", "fused_copy", "model_checkpoint",
           "model_from_checkpoint"]

DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "convlstm_enet_default.pt"
CHECKPOINT_FORMAT = "bevapps-forecast-convlstm-enet"
CHECKPOINT_VERSION = 1


def fused_copy(model: Model) -> Model:
    """An eval-mode copy of ``model`` for inference, batch norms folded into their convolutions.

    Every batch norm that follows a convolution is folded into it (the same function up to
    float rounding, about 18 fewer kernels per step of the default model), and a decoder whose
    output layer is all zeros (a residual model trained with ``--freeze-scores``) is replaced by
    :class:`~forecast.network.enet.ZeroScoresDecoder`, the exact zeros it computes, without its work. The
    copy has no gradients and cannot be trained or saved (``is_fused`` is True).

    Args:
        model: the forecaster (left unchanged).

    Returns:
        The fused copy, on ``model``'s device.
    """
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    copy = type(model)(model.config).to(model.device)
    copy.load_state_dict(model.state_dict())
    copy.eval()
    for name, module in list(copy.named_modules()):
        if not isinstance(module, nn.Sequential) or not name:
            continue
        layers, out, i = list(module), [], 0
        while i < len(layers):
            a, b = layers[i], layers[i + 1] if i + 1 < len(layers) else None
            if isinstance(a, (nn.Conv2d, nn.ConvTranspose2d)) and isinstance(b, nn.BatchNorm2d):
                out.append(fuse_conv_bn_eval(a, b, transpose=isinstance(a, nn.ConvTranspose2d)))
                i += 2
            else:
                out.append(a)
                i += 1
        if len(out) < len(layers):  # replace the Sequential in its parent by the folded one
            parent_name, _, attr = name.rpartition(".")
            setattr(copy.get_submodule(parent_name), attr, nn.Sequential(*out))
    head = copy.decoder.head
    if not head.weight.any() and (head.bias is None or not head.bias.any()):  # frozen zero scores
        copy.decoder = ZeroScoresDecoder(head.out_channels)
    for p in copy.parameters():
        p.requires_grad_(False)
    copy.is_fused = True
    return copy


def model_checkpoint(model: nn.Module) -> dict[str, Any]:
    """The one-file checkpoint payload of ``model``: format tag, config and CPU state dict.

    Args:
        model: the forecaster.

    Returns:
        The dict to ``torch.save`` (``format``, ``format_version``, ``config``, ``state_dict``).

    Raises:
        BevappsError: ``model`` is a fused inference copy.
    """
    if model.is_fused:
        raise BevappsError("a fused inference copy cannot be saved; save the model it was made from")
    return checkpoint_payload(CHECKPOINT_FORMAT, CHECKPOINT_VERSION, model.config.to_dict(), model)


def model_from_checkpoint(cls: type[Model], payload: Mapping[str, Any], path: str | PathLike | None = None,
                          *, grid: BevGrid | None = None) -> Model:
    """A model of class ``cls`` from a checkpoint payload (what :func:`model_checkpoint` makes).

    Args:
        cls: the model class (:class:`~forecast.network.model.ConvLSTMENet`).
        payload: the checkpoint dict.
        path: the file it came from, for error messages.
        grid: the data's grid; the checkpoint's must equal it (``None``: not checked).

    Returns:
        The model with the checkpoint's weights (training mode, CPU).

    Raises:
        InputFormatError: another format or version, no config or state dict, another grid
            than ``grid``, or missing / extra / mis-shaped keys (naming ``path``).
    """
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise InputFormatError(f"not a ConvLSTM-ENet forecaster checkpoint (format tag {payload.get('format')!r}, "
                               f"expected {CHECKPOINT_FORMAT!r})", path)
    if payload.get("format_version") != CHECKPOINT_VERSION:
        raise InputFormatError(f"unsupported checkpoint format_version {payload.get('format_version')!r} "
                               f"(this code reads {CHECKPOINT_VERSION})", path)
    if not isinstance(payload.get("config"), Mapping) or not isinstance(payload.get("state_dict"), Mapping):
        raise InputFormatError("checkpoint lacks its 'config' or 'state_dict' entry", path)
    config = ForecastModelConfig.from_dict(payload["config"], path)
    if grid is not None and config.grid != grid:
        raise InputFormatError(f"checkpoint model runs on {config.grid}, the data on {grid}", path)
    model = cls(config)
    filtered, unused = check_state_dict(model, payload["state_dict"], path, what="forecaster checkpoint")
    if unused:
        raise InputFormatError(f"checkpoint has {len(unused)} key(s) this architecture lacks: "
                               f"{', '.join(unused[:10])}{' …' if len(unused) > 10 else ''}", path)
    model.load_state_dict(filtered, strict=True)
    return model
