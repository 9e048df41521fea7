"""MonoLayout (Mani et al., WACV 2020) in plain PyTorch: network, official weights, our checkpoints.

Architecture (the official ``manila95/monolayout`` code's; usage in docs/layout.md):

* **Encoder** — input ``(B, 3, H, W)`` in [0, 1] is normalised ``(x − 0.45) / 0.225``;
  ResNet-18 up to ``layer4`` (``(B, 512, H/32, W/32)``); 3×3 conv 512→128 with reflection
  padding; 2× max-pool; 3×3 conv 128→128 (reflection); 2× max-pool; no activation →
  ``(B, 128, H/128, W/128)``.
* **Decoder** (one per kind of layout: ``road`` = the official "static", ``vehicle`` =
  "dynamic") — five stages of [3×3 conv (zero pad), BN, ReLU, nearest 2× up-sample, 3×3
  conv, BN] with 256, 128, 64, 32, 16 channels, then a 3×3 conv (reflection) to 2 channels
  → ``(B, 2, H/4, W/4)`` logits; softmax channel 1 is the occupancy probability.
* **Patch discriminator** (training only) — on the 2-channel layout, ``(B, 2, S, S)`` →
  ``(B, 1, S/16, S/16)`` *logits*. The official module ends in a sigmoid and is then fed to
  ``BCEWithLogitsLoss`` (a double sigmoid); here it ends without one. The key names are
  unchanged (the sigmoid has no parameters), so official ``discriminator.pth`` files load.

H and W must be multiples of 128 (ResNet stride 32 × two 2× max-pools) for the layout side
to be exactly a quarter of the input side: 512 → 128, 1024 → 256.

Our module names are our own; :data:`OFFICIAL_FILES` and the ``_to_official_*`` functions
map them to the official file layout (``encoder.pth`` with ``resnet_encoder.encoder.*``,
``conv1.conv.*``, ``conv2.conv.*`` and integer ``height``/``width`` entries; ``decoder.pth``
— or ``static_decoder.pth`` / ``dynamic_decoder.pth`` — with ``decoder.0.*`` …
``decoder.25.conv.*``; ``discriminator.pth`` with ``main.*``).

Every weight file is read with ``torch.load(..., map_location="cpu", weights_only=True)``:
a file that holds pickled code is refused.
"""

from __future__ import annotations

import logging
import math
import pickle
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from os import PathLike
from pathlib import Path
from typing import Any, Union

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, UnidentifiedImageError
from torch import Tensor, nn

from layout.checkpoint import (
    INT8_STORAGE,
    checkpoint_payload,
    dequantise_state_dict,
    quantise_state_dict,
    save_torch_atomic,
)
from layout.errors import BevappsError, InputFormatError
from layout.fsutil import check_input_file
from layout.grid import BevGrid
from layout.resnet import ResNet, check_state_dict, load_resnet_state_dict, resnet18
from layout.types import Layout

__all__ = [
    "KINDS",
    "DecoderStage",
    "LayoutDecoder",
    "MonoLayout",
    "MonoLayoutConfig",
    "MonoLayoutEncoder",
    "PatchDiscriminator",
    "ReflectConv3x3",
    "load_image",
    "load_official_discriminator",
    "load_weights_file",
    "monolayout_road",
    "monolayout_road_vehicle",
    "monolayout_vehicle",
]

log = logging.getLogger(__name__)

KINDS = ("road", "vehicle")
OFFICIAL_KIND_NAMES = {"road": "static", "vehicle": "dynamic"}
INPUT_MEAN = 0.45
INPUT_STD = 0.225
INPUT_MULTIPLE_PX = 128
CHECKPOINT_FORMAT = "bevapps.monolayout"
CHECKPOINT_VERSION = 1

ImageSource = Union[str, PathLike, np.ndarray]


# -- building blocks ---------------------------------------------------------------------------


class ReflectConv3x3(nn.Module):
    """Reflection-padded 3×3 convolution with bias: (B, C_in, H, W) → (B, C_out, H, W).

    Parameter names ``conv.weight`` / ``conv.bias`` as in the official ``Conv3x3``.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size=3)

    def forward(self, x: Tensor) -> Tensor:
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
        x = (x - INPUT_MEAN) / INPUT_STD
        x = self.trunk.forward_features(x)
        x = self.pool(self.conv1(x))
        return self.pool(self.conv2(x))

    def load_trunk(self, state: Mapping[str, object], path: str | PathLike | None = None) -> list[str]:
        """Initialise the ResNet-18 trunk from a torchvision ``resnet18`` state dict (e.g. ImageNet)."""
        return load_resnet_state_dict(self.trunk, state, path)


class DecoderStage(nn.Module):
    """conv3×3+BN+ReLU, nearest 2× up-sample, conv3×3+BN: (B, C_in, h, w) → (B, C_out, 2h, 2w).

    No activation after the second BN (as in the official decoder).
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_channels, out_channels, kernel_size=3, padding=1)
        self.bn2 = nn.BatchNorm2d(out_channels)

    def forward(self, x: Tensor) -> Tensor:
        x = self.relu(self.bn1(self.conv1(x)))
        x = F.interpolate(x, scale_factor=2, mode="nearest")
        return self.bn2(self.conv2(x))


class LayoutDecoder(nn.Module):
    """Features (B, 128, h, w) → layout logits (B, 2, 32h, 32w)."""

    channels = (256, 128, 64, 32, 16)

    def __init__(self, in_channels: int = MonoLayoutEncoder.out_channels, num_classes: int = 2) -> None:
        super().__init__()
        widths = (in_channels, *self.channels)
        self.stages = nn.ModuleList(DecoderStage(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.head = ReflectConv3x3(self.channels[-1], num_classes)

    def forward(self, x: Tensor) -> Tensor:
        for stage in self.stages:
            x = stage(x)
        return self.head(x)

    def fused(self, dtype: torch.dtype | None = None) -> "FusedDecoder":
        """The inference form of this decoder (eval-mode batch norm): see :class:`layout.fused.FusedDecoder`."""
        from layout.fused import FusedDecoder

        return FusedDecoder(self, dtype)


class PatchDiscriminator(nn.Module):
    """Layout (B, 2, S, S) probabilities → (B, 1, S/16, S/16) real-vs-fake *logits*.

    ``main`` keeps the official indices (0 conv, 2/5/8 conv, 3/6/9 BN, 11 conv) without
    the official trailing sigmoid; use it with ``BCEWithLogitsLoss``.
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
        return self.main(x)


# -- configuration -----------------------------------------------------------------------------


def parse_kinds(kind: str | Sequence[str] | None) -> tuple[str, ...] | None:
    """``"road"`` / ``"vehicle"`` / ``"road+vehicle"`` / a sequence → sorted unique tuple."""
    if kind is None:
        return None
    names = kind.replace(",", "+").split("+") if isinstance(kind, str) else list(kind)
    names = [str(n).strip() for n in names if str(n).strip()]
    bad = [n for n in names if n not in KINDS]
    if bad or not names:
        raise BevappsError(f"unknown layout kind(s) {bad or names!r}; valid: {', '.join(KINDS)} "
                           "(or 'road+vehicle')")
    return tuple(k for k in KINDS if k in names)


def check_input_size(height_px: int, width_px: int, what: str = "input size") -> None:
    """Raise unless both sides are positive multiples of 128 px."""
    for name, v in (("height", height_px), ("width", width_px)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0 or v % INPUT_MULTIPLE_PX:
            raise BevappsError(
                f"{what}: {name} must be a positive multiple of {INPUT_MULTIPLE_PX} px (ResNet stride 32 "
                f"× two 2× max-pools, so that the layout side is a quarter of the input side), got {v!r} "
                f"(input {width_px}×{height_px} px)")


@dataclass(frozen=True)
class MonoLayoutConfig:
    """What a MonoLayout network is: its layout kinds, input size and BEV extent.

    kinds: subset of ``("road", "vehicle")`` sharing one encoder; input_height_px /
    input_width_px: the size images are resized to (multiples of 128); range_m: side of
    the square covered by the layout (40 m in the official data).
    """

    kinds: tuple[str, ...] = ("vehicle",)
    input_height_px: int = 512
    input_width_px: int = 512
    range_m: float = 40.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "kinds", parse_kinds(self.kinds))
        check_input_size(self.input_height_px, self.input_width_px, "MonoLayoutConfig")
        if not np.isfinite(self.range_m) or self.range_m <= 0:
            raise BevappsError(f"MonoLayoutConfig.range_m must be positive, got {self.range_m!r}")

    @property
    def layout_hw(self) -> tuple[int, int]:
        """(rows, cols) of the layout: a quarter of the input."""
        return self.input_height_px // 4, self.input_width_px // 4

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["kinds"] = list(self.kinds)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], path: str | PathLike | None = None) -> "MonoLayoutConfig":
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputFormatError(f"unknown model config key(s) {unknown}; valid: {sorted(names)}", path)
        try:
            return cls(**{k: (tuple(v) if k == "kinds" else v) for k, v in d.items()})
        except (BevappsError, TypeError) as exc:
            raise InputFormatError(f"bad model config: {exc}", path) from None


# -- weight files --------------------------------------------------------------------------------


def load_weights_file(path: str | PathLike) -> dict[str, Any]:
    """``torch.load`` a weights file safely: CPU, ``weights_only=True``, must hold a dict.

    Raises :class:`InputFormatError` naming the file if it is missing, unreadable, holds
    pickled code (refused) or is not a mapping.
    """
    path = Path(path)
    check_input_file(path, "weights file", max_bytes=None)  # a regular file: not a folder, FIFO, device
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if not refused_pickle(exc, path):  # garbage bytes, not a refused object
            raise InputFormatError(f"cannot read PyTorch weights (not a PyTorch file, or corrupt): "
                                   f"{unpickler_reason(exc)}", path) from None
        raise InputFormatError(
            "refused: the file holds pickled objects other than tensors and plain containers "
            f"(possibly code); it is only ever loaded with weights_only=True ({unpickler_reason(exc)})",
            path) from None
    except Exception as exc:  # corrupt zip, truncated file, not a torch file, ...
        detail = f"{type(exc).__name__}: {exc}" if str(exc) else f"{type(exc).__name__} (empty or truncated file)"
        raise InputFormatError(f"cannot read PyTorch weights: {detail}", path) from None
    if not isinstance(obj, Mapping):
        raise InputFormatError(f"expected a state dict (a mapping), found {type(obj).__name__}", path)
    return dict(obj)


def unpickler_reason(exc: Exception) -> str:
    """The informative line of a weights-only unpickling error (it is many lines long), without
    PyTorch's advice to load the file with ``weights_only=False`` (which would run its code)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc))
    m = re.search(r"unsupported global:? (?:GLOBAL )?([\w.]+)(?: whose module (\S+) is blocked)?", text, flags=re.I)
    if m:
        return f"unsupported global {m[1]}" + (f", module {m[2]} is blocked" if m[2] else "")
    m = re.search(r"WeightsUnpickler error:\s*(.+?)\s*(?:\n\s*\n|Check the documentation|$)", text, flags=re.S)
    if m:
        return " ".join(m[1].split())
    boilerplate = ("Weights only load failed", "Please file an issue", "Check the documentation", "In PyTorch 2.6")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith(boilerplate)]
    return lines[0] if lines else type(exc).__name__


def refused_pickle(exc: Exception, path: str | PathLike) -> bool:
    """Whether a weights-only load failed because the file holds pickled objects it refuses
    (code, classes: "unsupported global", or opcodes such as INST that only build objects), as
    opposed to bytes that are no pickle at all (a corrupt or foreign file)."""
    if re.search(r"unsupported global", str(exc), flags=re.I):
        return True
    import pickletools
    import zipfile

    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as z:
                name = next(n for n in z.namelist() if n.endswith("data.pkl"))
                data = z.read(name)
        else:
            data = Path(path).read_bytes()
        for _ in pickletools.genops(data):  # a well-formed pickle stream, up to its STOP
            pass
    except Exception:  # noqa: BLE001 - anything that is not a readable pickle
        return False
    return True


def _load_checked(
    module: nn.Module,
    state: Mapping[str, object],
    path: str | PathLike,
    what: str,
    file_key: Callable[[str], str] | None = None,
) -> list[str]:
    """Strictly load ``state`` (missing / mis-shaped keys raise); returns and logs the unused keys."""
    filtered, unused = check_state_dict(module, state, path, what=what, file_key=file_key)
    module.load_state_dict(filtered, strict=True)
    if unused:
        log.info("%s: ignored %d unused key(s) of %s: %s", path, len(unused), what,
                 ", ".join(unused[:8]) + (" …" if len(unused) > 8 else ""))
    return unused


_DECODER_PARTS = {"conv1": 0, "bn1": 1, "conv2": 3, "bn2": 4}  # official index within a stage of 5
_DECODER_STAGE_RE = re.compile(r"stages\.(\d+)\.(conv1|bn1|conv2|bn2)\.(.+)")
_OFFICIAL_DECODER_RE = re.compile(r"decoder\.(\d+)\.(.+)")
_OFFICIAL_HEAD_INDEX = 25


def _to_official_encoder_key(key: str) -> str:
    return "resnet_encoder.encoder." + key[len("trunk."):] if key.startswith("trunk.") else key


def _from_official_encoder_key(key: str) -> str:
    prefix = "resnet_encoder.encoder."
    return "trunk." + key[len(prefix):] if key.startswith(prefix) else key


def _to_official_decoder_key(key: str) -> str:
    m = _DECODER_STAGE_RE.fullmatch(key)
    if m:
        return f"decoder.{5 * int(m[1]) + _DECODER_PARTS[m[2]]}.{m[3]}"
    if key.startswith("head."):
        return f"decoder.{_OFFICIAL_HEAD_INDEX}.{key[len('head.'):]}"
    return key


def _from_official_decoder_key(key: str) -> str:
    m = _OFFICIAL_DECODER_RE.fullmatch(key)
    if not m:
        return key  # e.g. conv_mu.* of old checkpoints: stays unknown, then filtered
    index, rest = int(m[1]), m[2]
    if index == _OFFICIAL_HEAD_INDEX:
        return f"head.{rest}"
    stage, part = divmod(index, 5)
    names = {v: k for k, v in _DECODER_PARTS.items()}
    if stage < 5 and part in names:
        return f"stages.{stage}.{names[part]}.{rest}"
    return key


def _renamed(state: Mapping[str, Any], rename: Callable[[str], str]) -> dict[str, Any]:
    return {rename(k): v for k, v in state.items()}


def _integer_entry(state: dict[str, Any], key: str, path: Path) -> int:
    if key not in state:
        raise InputFormatError(f"missing the integer '{key}' entry (the input size the model was "
                               "trained at) that official encoder.pth files carry", path)
    v = state.pop(key)
    if isinstance(v, Tensor) and v.numel() == 1 and not v.is_floating_point():
        v = int(v.item())
    if isinstance(v, bool) or not isinstance(v, int):
        raise InputFormatError(f"'{key}' must be an integer, found {type(v).__name__} {v!r}", path)
    return v


def load_official_discriminator(path: str | PathLike) -> PatchDiscriminator:
    """A :class:`PatchDiscriminator` from an official ``discriminator.pth`` (``main.*`` keys)."""
    disc = PatchDiscriminator()
    _load_checked(disc, load_weights_file(path), path, "discriminator")
    return disc


# -- images ----------------------------------------------------------------------------------------


def to_8bit(img: Image.Image, path: str | PathLike | None = None) -> Image.Image:
    """An image of more than 8 bits per channel as 8-bit grey, scaled (65535 → 255), not clipped
    as Pillow's ``convert`` would (a 16-bit PNG would come out nearly white). 32-bit float images
    and integer images outside 0 … 65535 are refused. Other images are returned as they are."""
    if img.mode.startswith("I;16"):
        a = np.asarray(img, dtype=np.uint16)
    elif img.mode == "I":
        a = np.asarray(img)
        if a.size and (a.min() < 0 or a.max() > 65535):
            raise InputFormatError(f"32-bit integer image with values {int(a.min())} … {int(a.max())}: "
                                   "expected 8 or 16 bits per channel", path)
    elif img.mode == "F":
        raise InputFormatError("32-bit floating-point image: expected 8 or 16 bits per channel", path)
    else:
        return img
    return Image.fromarray(np.round(a.astype(np.float64) / 257.0).astype(np.uint8), mode="L")


def load_image(source: ImageSource, width_px: int, height_px: int) -> np.ndarray:
    """Pre-process one image exactly like the official test script.

    source: an image file path, or an ``(H, W, 3)`` RGB / ``(H, W)`` grey / ``(H, W, 4)``
    RGBA uint8 array → ``(3, height_px, width_px)`` float32 in [0, 1]: Pillow, converted to
    RGB (16-bit files scaled to 8 bits first, see :func:`to_8bit`), resized with LANCZOS to ``width_px × height_px`` (aspect not kept), divided by 255.
    """
    if isinstance(source, np.ndarray):
        a = source
        if a.dtype != np.uint8:
            raise BevappsError(f"image arrays must be uint8, got {a.dtype}")
        if a.ndim == 3 and a.shape[2] == 1:
            a = a[:, :, 0]
        if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))) or min(a.shape[:2]) == 0:
            raise BevappsError(f"image arrays must be (H, W, 3) RGB, (H, W) grey or (H, W, 4) RGBA, "
                               f"got shape {a.shape}")
        img = Image.fromarray(np.ascontiguousarray(a)).convert("RGB")
    elif isinstance(source, (str, PathLike)):
        path = Path(source)
        if not path.is_file():
            raise InputFormatError("image file not found", path)
        try:
            with Image.open(path) as opened:
                opened.load()
                img = to_8bit(opened, path).convert("RGB")
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
            raise InputFormatError(f"cannot read image: {exc}", path) from None
    else:
        raise BevappsError(f"an image must be a file path or a uint8 numpy array, got {type(source).__name__}")
    img = img.resize((width_px, height_px), Image.Resampling.LANCZOS)
    return (np.asarray(img, dtype=np.float32) / np.float32(255.0)).transpose(2, 0, 1).copy()


# -- the network -----------------------------------------------------------------------------------


class MonoLayout(nn.Module):
    """MonoLayout: one shared encoder, one decoder per layout kind.

    ``model(x)`` / ``model.logits(x)``: x (B, 3, H, W) float32 in [0, 1], H and W multiples
    of 128 → ``{kind: (B, 2, H/4, W/4)}`` raw decoder logits. ``model.predict(images)`` →
    :class:`Layout` (s) whose occupancies are the softmax's channel 1; kinds the model does
    not predict are all-zero grids.

    Build with :func:`monolayout_vehicle` / :func:`monolayout_road` /
    :func:`monolayout_road_vehicle`, :meth:`from_official` or :meth:`load`.
    """

    def __init__(self, config: MonoLayoutConfig | None = None) -> None:
        super().__init__()
        self.config = config or MonoLayoutConfig()
        self.encoder = MonoLayoutEncoder()
        self.decoders = nn.ModuleDict({kind: LayoutDecoder() for kind in self.config.kinds})
        self._logits_fn: Callable[[Tensor], dict[str, Tensor]] = self.forward
        self._fused: dict[str, Callable[[Tensor], Tensor]] | None = None
        #: {weight file name: unused keys it held} after :meth:`from_official` (old
        #: checkpoints carry e.g. ``fc_mu.*``, ``conv_mu.*``); empty otherwise.
        self.ignored_keys: dict[str, list[str]] = {}

    # -- properties ---------------------------------------------------------------------------

    @property
    def kinds(self) -> tuple[str, ...]:
        return self.config.kinds

    @property
    def grid(self) -> BevGrid:
        """The BEV grid of the layouts (square inputs only)."""
        rows, cols = self.config.layout_hw
        if rows != cols:
            raise BevappsError(f"layouts of a {self.config.input_width_px}×{self.config.input_height_px} px "
                               f"model are {rows}×{cols}, not square: no BevGrid / Layout for them")
        return BevGrid(size=rows, range_m=self.config.range_m)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.parameters()).dtype

    # -- forward ------------------------------------------------------------------------------

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """x: (B, 3, H, W) in [0, 1] → {kind: (B, 2, H/4, W/4)} logits."""
        features = self.encoder(x)
        return {kind: decoder(features) for kind, decoder in self.decoders.items()}

    def logits(self, x: Tensor) -> dict[str, Tensor]:
        """x: (B, 3, H, W) float in [0, 1] at the model's input size → {kind: (B, 2, H/4, W/4)}."""
        if not isinstance(x, Tensor) or x.ndim != 4 or x.shape[1] != 3:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise BevappsError(f"MonoLayout.logits expects a (B, 3, H, W) tensor, got {shape}")
        check_input_size(int(x.shape[2]), int(x.shape[3]), "MonoLayout.logits input")
        return self._logits_fn(x)

    def optimise_for_inference(
        self, device: str | torch.device | None = None, dtype: torch.dtype | None = None, compile: bool = False,
        fuse: bool = True,
    ) -> "MonoLayout":
        """Eval mode; optionally move, cast (fp16 on CUDA only; bf16) and ``torch.compile``. Returns self.

        fuse: run the decoders as :class:`layout.fused.FusedDecoder` (batch norm folded, sub-pixel
        up-sampling) and the whole network in channels-last memory format: the same layouts,
        to float rounding, faster. It snapshots the weights: call this again after changing
        them; :meth:`train` drops it.
        """
        device = torch.device(device) if device is not None else self.device
        if dtype is not None:
            if dtype not in (torch.float32, torch.float16, torch.bfloat16):
                raise BevappsError(f"dtype must be float32, float16 or bfloat16, got {dtype}")
            if dtype == torch.float16 and device.type != "cuda":
                raise BevappsError(f"float16 inference is for CUDA devices, not {device}")
        self.to(device=device, dtype=dtype).eval()
        if fuse:
            self.to(memory_format=torch.channels_last)
        self._fused = {kind: decoder.fused() for kind, decoder in self.decoders.items()} if fuse else None
        forward = self._forward_fused if fuse else self.forward
        self._logits_fn = torch.compile(forward) if compile else forward
        return self

    def _forward_fused(self, x: Tensor) -> dict[str, Tensor]:
        """forward() with the decoders of :meth:`optimise_for_inference` (channels-last tensors)."""
        features = self.encoder(x.contiguous(memory_format=torch.channels_last))
        return {kind: decoder(features).contiguous() for kind, decoder in self._fused.items()}

    def train(self, mode: bool = True) -> "MonoLayout":
        """As :meth:`nn.Module.train`; training mode drops the fused inference decoders."""
        if mode:
            self._fused = None
            self._logits_fn = self.forward
        return super().train(mode)

    @torch.inference_mode()
    def predict(
        self,
        images: ImageSource | Sequence[ImageSource],
        *,
        batch_size: int = 8,
        frames: Sequence[int] | None = None,
        frame_rate_hz: float = 10.0,
    ) -> Layout | list[Layout]:
        """Image path(s) or (H, W, 3) uint8 RGB array(s) → Layout(s).

        A single image gives one :class:`Layout`, a list gives a list. Frame ``i`` of the
        list gets ``frame = frames[i]`` (default ``i``) and ``time_s = frame / frame_rate_hz``.
        Runs in eval mode on the model's device and dtype; softmax in float32.
        """
        single = isinstance(images, (str, PathLike, np.ndarray))
        items = [images] if single else list(images)
        frames = list(range(len(items))) if frames is None else list(frames)
        bad = [f for f in frames if isinstance(f, bool) or not isinstance(f, (int, np.integer)) or f < 0]
        if bad:
            raise BevappsError(f"frame numbers must be non-negative integers, got {bad[0]!r}")
        if not (isinstance(frame_rate_hz, (int, float)) and math.isfinite(frame_rate_hz) and frame_rate_hz > 0):
            raise BevappsError(f"frame_rate_hz must be a positive number, got {frame_rate_hz!r}")
        if len(frames) != len(items):
            raise BevappsError(f"{len(items)} images but {len(frames)} frame numbers")
        if batch_size < 1:
            raise BevappsError(f"batch_size must be >= 1, got {batch_size}")
        grid = self.grid
        was_training = self.training
        self.eval()
        out: list[Layout] = []
        try:
            for start in range(0, len(items), batch_size):
                chunk = items[start:start + batch_size]
                x = np.stack([load_image(im, self.config.input_width_px, self.config.input_height_px)
                              for im in chunk])
                x_t = torch.from_numpy(x).to(device=self.device, dtype=self.dtype)
                probs = {kind: torch.softmax(v.float(), dim=1)[:, 1].cpu().numpy()
                         for kind, v in self.logits(x_t).items()}
                for j in range(len(chunk)):
                    frame = frames[start + j]
                    grids = {kind: np.ascontiguousarray(p[j], dtype=np.float32) for kind, p in probs.items()}
                    zeros = np.zeros(grid.shape, np.float32)
                    out.append(Layout(road=grids.get("road", zeros), vehicle=grids.get("vehicle", zeros.copy()),
                                      grid=grid, frame=frame, time_s=frame / frame_rate_hz))
        finally:
            self.train(was_training)
        return out[0] if single else out

    # -- official weights ---------------------------------------------------------------------

    @classmethod
    def from_official(
        cls,
        folder: str | PathLike,
        kind: str | Sequence[str] | None = None,
        *,
        device: str | torch.device = "cpu",
        range_m: float = 40.0,
    ) -> "MonoLayout":
        """Load an official MonoLayout weights folder; returns the model in eval mode.

        ``folder`` holds ``encoder.pth`` (with integer ``height``/``width``) and either
        ``decoder.pth`` (one kind: pass ``kind="road"`` or ``"vehicle"``, the file does not
        say which) or ``static_decoder.pth`` / ``dynamic_decoder.pth`` (road+vehicle; ``kind``
        None loads both, or pick one). Unused keys of old checkpoints are dropped (logged, and
        listed per file in ``model.ignored_keys``); missing or mis-shaped keys raise
        :class:`InputFormatError` naming the file and the official key names.
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise InputFormatError("official MonoLayout weights folder not found (expected encoder.pth "
                                   "and decoder.pth, or static_decoder.pth and dynamic_decoder.pth)", folder)
        kinds = parse_kinds(kind)
        pair = {k: folder / f"{OFFICIAL_KIND_NAMES[k]}_decoder.pth" for k in KINDS}
        single = folder / "decoder.pth"
        if kinds is None:
            present = tuple(k for k in KINDS if pair[k].is_file())
            if present:
                kinds = present
            elif single.is_file():
                raise InputFormatError("decoder.pth holds one kind of layout and does not say which: "
                                       "pass kind='road' or kind='vehicle' (--kind on the command line)", single)
            else:
                raise InputFormatError("no decoder file: expected decoder.pth, or static_decoder.pth "
                                       "and/or dynamic_decoder.pth", folder / "decoder.pth")
        decoder_files = {}
        for k in kinds:
            if pair[k].is_file():
                decoder_files[k] = pair[k]
            elif single.is_file() and len(kinds) == 1:
                decoder_files[k] = single
            elif len(kinds) == 1:
                raise InputFormatError(f"no decoder file for kind '{k}': expected decoder.pth or {pair[k].name}",
                                       single)
            else:
                raise InputFormatError(f"no decoder file for kind '{k}' of a road+vehicle model: expected "
                                       f"{pair[k].name}"
                                       + (" (decoder.pth holds only one kind)" if single.is_file() else ""), pair[k])
        encoder_path = folder / "encoder.pth"
        encoder_state = load_weights_file(encoder_path)
        height = _integer_entry(encoder_state, "height", encoder_path)
        width = _integer_entry(encoder_state, "width", encoder_path)
        try:
            config = MonoLayoutConfig(kinds=kinds, input_height_px=height, input_width_px=width, range_m=range_m)
        except BevappsError as exc:
            raise InputFormatError(str(exc), encoder_path) from None
        model = cls(config)
        ignored = {encoder_path.name: _load_checked(
            model.encoder, _renamed(encoder_state, _from_official_encoder_key), encoder_path,
            "official encoder", _to_official_encoder_key)}
        for k, path in decoder_files.items():
            ignored[path.name] = _load_checked(
                model.decoders[k], _renamed(load_weights_file(path), _from_official_decoder_key), path,
                f"official {OFFICIAL_KIND_NAMES[k]} ({k}) decoder", _to_official_decoder_key)
        model.ignored_keys = ignored
        return model.to(device).eval()

    def official_state_dicts(self) -> dict[str, dict[str, Any]]:
        """{file name: state dict} in the official layout (``encoder.pth`` with height/width …)."""
        encoder = _renamed(self.encoder.state_dict(), _to_official_encoder_key)
        encoder["height"] = self.config.input_height_px
        encoder["width"] = self.config.input_width_px
        files = {"encoder.pth": encoder}
        for kind, decoder in self.decoders.items():
            name = "decoder.pth" if len(self.kinds) == 1 else f"{OFFICIAL_KIND_NAMES[kind]}_decoder.pth"
            files[name] = _renamed(decoder.state_dict(), _to_official_decoder_key)
        return files

    def save_official(self, folder: str | PathLike) -> list[Path]:
        """Write the official folder layout (readable by the official test.py); returns the files."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        written = []
        for name, state in self.official_state_dicts().items():
            torch.save({k: (v.detach().cpu() if isinstance(v, Tensor) else v) for k, v in state.items()},
                       folder / name)
            written.append(folder / name)
        return written

    # -- our checkpoints ------------------------------------------------------------------------

    def checkpoint(self) -> dict[str, Any]:
        """The one-file checkpoint payload: format tag, config and CPU state dict."""
        return checkpoint_payload(CHECKPOINT_FORMAT, CHECKPOINT_VERSION, self.config.to_dict(), self)

    def save(self, path: str | PathLike, extra: Mapping[str, Any] | None = None) -> Path:
        """Write config + state dict (+ ``extra`` plain data or tensors) to one file, atomically."""
        return save_torch_atomic(self.checkpoint(), path, extra)

    def save_compact(self, path: str | PathLike, extra: Mapping[str, Any] | None = None) -> Path:
        """Like :meth:`save`, with the weights stored as int8 and a per-output-channel scale
        (:func:`layout.checkpoint.quantise_state_dict`): a quarter of the size, for shipping.
        :meth:`load` reads both kinds of file and returns a float32 model."""
        payload = self.checkpoint()
        payload["state_dict"] = quantise_state_dict(payload["state_dict"])
        return save_torch_atomic(payload, path, extra)

    @classmethod
    def from_checkpoint(cls, payload: Mapping[str, Any], path: str | PathLike) -> "MonoLayout":
        if payload.get("format") != CHECKPOINT_FORMAT:
            raise InputFormatError(f"not a bevapps MonoLayout checkpoint (format tag {payload.get('format')!r}, "
                                   f"expected {CHECKPOINT_FORMAT!r}); official weight folders load with "
                                   "MonoLayout.from_official", path)
        version = payload.get("format_version")
        if version != CHECKPOINT_VERSION:
            raise InputFormatError(f"unsupported checkpoint format_version {version!r} "
                                   f"(this code reads {CHECKPOINT_VERSION})", path)
        if not isinstance(payload.get("config"), Mapping) or not isinstance(payload.get("state_dict"), Mapping):
            raise InputFormatError("checkpoint lacks its 'config' or 'state_dict' entry", path)
        model = cls(MonoLayoutConfig.from_dict(payload["config"], path))
        state = payload["state_dict"]
        if state.get("storage") == INT8_STORAGE:
            try:
                state = dequantise_state_dict(state)
            except ValueError as exc:
                raise InputFormatError(f"corrupt compact checkpoint: {exc}", path) from None
        _load_checked(model, state, path, "MonoLayout checkpoint")
        return model

    @classmethod
    def pretrained(cls, *, device: str | torch.device = "cpu") -> "MonoLayout":
        """The road+vehicle model shipped with the package (512 px input, 128 × 128 layouts),
        trained on ``bevapps synth`` renders, not on KITTI photographs: see
        ``layout/weights/MODEL_CARD.md`` for its data, recipe and scores. Eval mode."""
        path = default_weights_path()
        if not path.is_file():
            raise BevappsError(f"the packaged layout weights are missing ({path}); reinstall bevapps")
        return cls.load(path, device=device)

    @classmethod
    def load(cls, path: str | PathLike, *, device: str | torch.device = "cpu") -> "MonoLayout":
        """Load one of our checkpoints (see :meth:`save`); returns the model in eval mode."""
        return cls.from_checkpoint(load_weights_file(path), path).to(device).eval()

    @classmethod
    def from_weights(
        cls, weights: str | PathLike, kind: str | Sequence[str] | None = None, *, device: str | torch.device = "cpu"
    ) -> "MonoLayout":
        """An official folder (→ :meth:`from_official`) or one of our checkpoint files (→ :meth:`load`)."""
        path = Path(weights)
        if path.is_dir():
            return cls.from_official(path, kind, device=device)
        model = cls.load(path, device=device)
        wanted = parse_kinds(kind)
        if wanted is not None and not set(wanted) <= set(model.kinds):
            raise InputFormatError(f"checkpoint predicts {'+'.join(model.kinds)}, not {'+'.join(wanted)}", path)
        return model


# -- named factories ---------------------------------------------------------------------------------


DEFAULT_WEIGHTS_NAME = "monolayout_synth_road_vehicle_512.pt"


def default_weights_path() -> Path:
    """Where the packaged layout weights lie (``layout/weights/``)."""
    return Path(__file__).resolve().parent / "weights" / DEFAULT_WEIGHTS_NAME


def _monolayout(kinds: tuple[str, ...], input_size_px: int | tuple[int, int], range_m: float) -> MonoLayout:
    h, w = (input_size_px, input_size_px) if isinstance(input_size_px, int) else input_size_px
    return MonoLayout(MonoLayoutConfig(kinds=kinds, input_height_px=h, input_width_px=w, range_m=range_m))


def monolayout_vehicle(input_size_px: int | tuple[int, int] = 512, range_m: float = 40.0) -> MonoLayout:
    """Vehicle-occupancy MonoLayout ("dynamic"); ``input_size_px`` = side or (height, width)."""
    return _monolayout(("vehicle",), input_size_px, range_m)


def monolayout_road(input_size_px: int | tuple[int, int] = 512, range_m: float = 40.0) -> MonoLayout:
    """Road-layout MonoLayout ("static")."""
    return _monolayout(("road",), input_size_px, range_m)


def monolayout_road_vehicle(input_size_px: int | tuple[int, int] = 512, range_m: float = 40.0) -> MonoLayout:
    """Road and vehicle decoders on one shared encoder."""
    return _monolayout(("road", "vehicle"), input_size_px, range_m)
