"""MonoLayout (Mani et al., WACV 2020) in plain PyTorch: the network, its checkpoints, named factories.

Architecture and usage: docs/layout.md. The building blocks are in :mod:`layout.network.blocks`, the
config in :mod:`layout.model_config`, image pre-processing in :mod:`layout.images` and the
official weight files in :mod:`layout.network.official`; this module re-exports their public names.
H and W must be multiples of 128 (ResNet stride 32 × two 2× max-pools) for the layout side to
be exactly a quarter of the input side: 512 → 128, 1024 → 256. Every weight file is read with
``torch.load(..., map_location="cpu", weights_only=True)`` (:mod:`bevcore.checkpoints`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from bevcore.checkpoints import (
    INT8_STORAGE,
    checkpoint_payload,
    dequantise_state_dict,
    load_checked,
    load_weights_file,
    quantise_state_dict,
    save_torch_atomic,
)
from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.errors import BevappsError, InputFormatError
from layout.network.flip_average import occupancy_probabilities
from layout.network.fused import FusedDecoder
from layout.network.blocks import LayoutDecoder, MonoLayoutEncoder
from layout.grid import BevGrid
from layout.images import ImageSource, load_image
from layout.model_config import MonoLayoutConfig, check_input_size, parse_kinds
from layout.network.official import load_official_folder, official_state_dicts, save_official
from layout.types import Layout

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "DEFAULT_WEIGHTS_NAME",
    "MonoLayout",
    "default_weights_path",
    "monolayout_road",
    "monolayout_road_vehicle",
    "monolayout_vehicle",
]

CHECKPOINT_FORMAT = "bevapps.monolayout"
CHECKPOINT_VERSION = 1


class MonoLayout(nn.Module):
    """MonoLayout: one shared encoder, one decoder per layout kind.

    ``model(x)`` / ``model.logits(x)``: x (B, 3, H, W) float32 in [0, 1], H and W multiples of 128 →
    ``{kind: (B, 2, H/4, W/4)}`` raw decoder logits. ``model.predict(images)`` → :class:`Layout` (s)
    whose occupancies are the softmax's channel 1; kinds the model does not predict are all-zero grids.

    Build with the factories (:func:`monolayout_vehicle` …), :meth:`from_official` or :meth:`load`.

    Args:
        config: the network's kinds, input size and BEV extent (None: the default, vehicle at 512 px).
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
        self.flip_average = False  #: predict() averages with the mirror image's layout (not saved)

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
        """Encoder, then each kind's decoder (unchecked; :meth:`logits` checks the input).

        Args:
            x: (B, 3, H, W) float RGB in [0, 1]; H and W multiples of 128 px.

        Returns:
            {kind: (B, 2, H/4, W/4) float raw decoder logits} (channel 1: occupied).
        """
        features = self.encoder(x)
        return {kind: decoder(features) for kind, decoder in self.decoders.items()}

    def logits(self, x: Tensor) -> dict[str, Tensor]:
        """Checked forward pass, through the fused decoders after :meth:`optimise_for_inference`.

        Args:
            x: (B, 3, H, W) float RGB in [0, 1], at the model's input size, on its device and in its dtype.

        Returns:
            {kind: (B, 2, H/4, W/4) float raw decoder logits} (channel 1: occupied).

        Raises:
            BevappsError: unless ``x`` is a (B, 3, H, W) tensor whose sides are positive multiples of 128 px.
        """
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

        Args:
            device: where to move the model (None: where it is).
            dtype: ``torch.float32``, ``float16`` (CUDA only) or ``bfloat16`` (None: keep the current one).
            compile: run :meth:`logits` through ``torch.compile``.
            fuse: run the decoders as :class:`layout.network.fused.FusedDecoder` (batch norm folded, sub-pixel
                up-sampling) and the whole network in channels-last memory format: the same layouts,
                to float rounding, faster. It snapshots the weights: call this again after changing
                them; :meth:`train` drops it.

        Raises:
            BevappsError: for another ``dtype``, or ``float16`` on a device that is not CUDA.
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
        self._fused = {kind: FusedDecoder(decoder) for kind, decoder in self.decoders.items()} if fuse else None
        forward = self._forward_fused if fuse else self.forward
        self._logits_fn = torch.compile(forward) if compile else forward
        return self

    def _forward_fused(self, x: Tensor) -> dict[str, Tensor]:
        """forward() with the decoders of :meth:`optimise_for_inference` (channels-last tensors)."""
        features = self.encoder(x.contiguous(memory_format=torch.channels_last))
        return {kind: decoder(features).contiguous() for kind, decoder in self._fused.items()}

    def train(self, mode: bool = True) -> "MonoLayout":
        """As :meth:`nn.Module.train` (returns self); training mode drops the fused inference decoders.

        Args:
            mode: True: training mode (drops the fused decoders and compiled forward); False: eval mode.
        """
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
        frame_rate_hz: float = KITTI_FRAME_RATE_HZ,
    ) -> Layout | list[Layout]:
        """Image path(s) or (H, W, 3) uint8 RGB array(s) → Layout(s).

        A single image gives one :class:`Layout`, a list gives a list. Frame ``i`` of the
        list gets ``frame = frames[i]`` (default ``i``) and ``time_s = frame / frame_rate_hz``.
        Eval mode, on the model's device and dtype; softmax in float32 (``flip_average``: layout.network.flip_average).

        Args:
            images: one image or a sequence: paths or uint8 arrays (see :func:`~layout.images.load_image`).
            batch_size: images per forward pass, ≥ 1.
            frames: the non-negative frame index of each image (None: 0, 1, 2 …).
            frame_rate_hz: frames per second, for ``time_s`` (KITTI: 10 Hz).

        Returns:
            :class:`Layout` (s) of (N, N) float32 occupancy probabilities on :attr:`grid`, N = input side / 4.

        Raises:
            BevappsError: for a bad frame index, frame rate or ``batch_size``, ``frames`` and ``images`` of
                different lengths, a non-square model, or an image array that ``load_image`` refuses.
            InputFormatError: naming the file, for an image file that is missing or unreadable.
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
                probs = occupancy_probabilities(self, x_t, self.flip_average)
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

        ``folder`` holds ``encoder.pth`` (with integer ``height``/``width``) and either ``decoder.pth`` (one
        kind: pass ``kind="road"`` or ``"vehicle"``, the file does not say which) or ``static_decoder.pth`` /
        ``dynamic_decoder.pth`` (road+vehicle; ``kind`` None loads both, or pick one). Unused keys of old
        checkpoints are dropped (logged, and listed per file in ``model.ignored_keys``).

        Args:
            folder: the official weights folder.
            kind: ``"road"``, ``"vehicle"``, ``"road+vehicle"`` or a sequence (None: all the folder holds).
            device: where to put the model.
            range_m: side of the square the layouts cover, metres (40 in the official data).

        Raises:
            BevappsError: for an unknown ``kind``.
            InputFormatError: naming the file and the official key names, for a missing folder or file, a
                missing ``height`` / ``width``, or bad keys (see :func:`~layout.network.official.load_official_folder`).
        """
        return load_official_folder(cls, folder, kind, range_m=range_m).to(device).eval()

    def official_state_dicts(self) -> dict[str, dict[str, Any]]:
        """{file name: state dict} in the official layout (``encoder.pth`` with height/width …)."""
        return official_state_dicts(self)

    def save_official(self, folder: str | PathLike) -> list[Path]:
        """Write the official folder layout (readable by the official test.py); returns the files.

        Args:
            folder: the output folder (created if missing); files of the same names are overwritten.
        """
        return save_official(self, folder)

    # -- our checkpoints ------------------------------------------------------------------------

    def checkpoint(self) -> dict[str, Any]:
        """The one-file checkpoint payload: format tag, config and CPU state dict."""
        return checkpoint_payload(CHECKPOINT_FORMAT, CHECKPOINT_VERSION, self.config.to_dict(), self)

    def save(self, path: str | PathLike, extra: Mapping[str, Any] | None = None) -> Path:
        """Write config + state dict (+ ``extra`` plain data or tensors) to one file atomically; returns its path.

        Args:
            path: the checkpoint file to write.
            extra: further top-level entries of the payload (plain data or tensors; None: none).

        Raises:
            BevappsError: if ``path`` is a folder, a link or a special file, or cannot be written.
        """
        return save_torch_atomic(self.checkpoint(), path, extra)

    def save_compact(self, path: str | PathLike, extra: Mapping[str, Any] | None = None) -> Path:
        """Like :meth:`save`, with the weights stored as int8 and a per-output-channel scale
        (:func:`bevcore.checkpoints.quantise_state_dict`): a quarter of the size, for shipping.
        :meth:`load` reads both kinds of file and returns a float32 model.

        Args:
            path: the checkpoint file to write.
            extra: as :meth:`save`.

        Raises:
            BevappsError: as :meth:`save`.
        """
        payload = self.checkpoint()
        payload["state_dict"] = quantise_state_dict(payload["state_dict"])
        return save_torch_atomic(payload, path, extra)

    @classmethod
    def from_checkpoint(cls, payload: Mapping[str, Any], path: str | PathLike) -> "MonoLayout":
        """A new model (training mode, CPU, float32) from a loaded checkpoint payload (plain or compact int8).

        Args:
            payload: what :meth:`checkpoint` produced, as read back from a file.
            path: the file it came from, for messages.

        Raises:
            InputFormatError: naming ``path`` for another format tag or ``format_version``, no ``config`` /
                ``state_dict``, a bad config, a corrupt compact state dict, or missing or mis-shaped keys.
        """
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
        load_checked(model, state, path, "MonoLayout checkpoint")
        return model

    @classmethod
    def pretrained(cls, *, device: str | torch.device = "cpu") -> "MonoLayout":
        """The road+vehicle model shipped with the package (512 px input, 128 × 128 layouts), trained
        on ``bevapps synth`` renders, not on KITTI photographs: see ``layout/weights/MODEL_CARD.md``
        for its data, recipe and scores. Eval mode.

        Args:
            device: where to put the model.

        Raises:
            BevappsError: if the packaged weights file is missing; InputFormatError as :meth:`load`.
        """
        path = default_weights_path()
        if not path.is_file():
            raise BevappsError(f"the packaged layout weights are missing ({path}); reinstall bevapps")
        return cls.load(path, device=device)

    @classmethod
    def load(cls, path: str | PathLike, *, device: str | torch.device = "cpu") -> "MonoLayout":
        """Load one of our checkpoints (see :meth:`save`); returns the model in eval mode.

        Args:
            path: a file written by :meth:`save` or :meth:`save_compact`.
            device: where to put the model.

        Raises:
            InputFormatError: naming the file if it is missing, unreadable, holds pickled code or is not ours.
        """
        return cls.from_checkpoint(load_weights_file(path), path).to(device).eval()

    @classmethod
    def from_weights(
        cls, weights: str | PathLike, kind: str | Sequence[str] | None = None, *, device: str | torch.device = "cpu"
    ) -> "MonoLayout":
        """An official folder (→ :meth:`from_official`) or one of our checkpoint files (→ :meth:`load`).

        Args:
            weights: an official weights folder or a checkpoint file.
            kind: the kinds wanted (None: all the weights hold); a checkpoint must predict at least these.
            device: where to put the model.

        Raises:
            BevappsError: for an unknown ``kind``.
            InputFormatError: as :meth:`from_official` / :meth:`load`, or if a checkpoint lacks a wanted kind.
        """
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
    return Path(__file__).resolve().parent.parent / "weights" / DEFAULT_WEIGHTS_NAME


def _monolayout(kinds: tuple[str, ...], input_size_px: int | tuple[int, int], range_m: float) -> MonoLayout:
    h, w = (input_size_px, input_size_px) if isinstance(input_size_px, int) else input_size_px
    return MonoLayout(MonoLayoutConfig(kinds=kinds, input_height_px=h, input_width_px=w, range_m=range_m))


def monolayout_vehicle(input_size_px: int | tuple[int, int] = 512, range_m: float = 40.0) -> MonoLayout:
    """Vehicle-occupancy MonoLayout ("dynamic"); ``input_size_px`` = side or (height, width).

    Args:
        input_size_px: input side, or ``(height, width)``, px (multiples of 128).
        range_m: side of the square the layouts cover, metres.

    Raises:
        BevappsError: if a side is not a positive multiple of 128 px or ``range_m`` is not positive.
    """
    return _monolayout(("vehicle",), input_size_px, range_m)


def monolayout_road(input_size_px: int | tuple[int, int] = 512, range_m: float = 40.0) -> MonoLayout:
    """Road-layout MonoLayout ("static").

    Args:
        input_size_px: input side, or ``(height, width)``, px (multiples of 128).
        range_m: side of the square the layouts cover, metres.

    Raises:
        BevappsError: if a side is not a positive multiple of 128 px or ``range_m`` is not positive.
    """
    return _monolayout(("road",), input_size_px, range_m)


def monolayout_road_vehicle(input_size_px: int | tuple[int, int] = 512, range_m: float = 40.0) -> MonoLayout:
    """Road and vehicle decoders on one shared encoder.

    Args:
        input_size_px: input side, or ``(height, width)``, px (multiples of 128).
        range_m: side of the square the layouts cover, metres.

    Raises:
        BevappsError: if a side is not a positive multiple of 128 px or ``range_m`` is not positive.
    """
    return _monolayout(("road", "vehicle"), input_size_px, range_m)
