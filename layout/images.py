"""Camera images in, exactly as the official MonoLayout test script pre-processes them."""

from __future__ import annotations

from os import PathLike
from pathlib import Path
from typing import Union

import numpy as np
from PIL import Image, UnidentifiedImageError

from bevcore.errors import BevappsError, InputFormatError
from bevcore.files import check_input_file

__all__ = ["ImageSource", "load_image", "to_8bit"]

ImageSource = Union[str, PathLike, np.ndarray]


def to_8bit(img: Image.Image, path: str | PathLike | None = None) -> Image.Image:
    """An image of more than 8 bits per channel as 8-bit grey, scaled, not clipped.

    Pillow's ``convert`` would clip (a 16-bit PNG would come out nearly white); here values are
    divided by 257 and rounded (65535 → 255). Other images are returned as they are.

    Args:
        img: an opened Pillow image.
        path: the file it came from, for messages (None: none).

    Returns:
        A new mode ``"L"`` image for 16-bit (``I;16*``) and 32-bit integer (``I``) images, else
        ``img`` itself.

    Raises:
        InputFormatError: naming ``path`` for 32-bit float (``F``) images and for 32-bit integer
            images with values outside 0 … 65535.
    """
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

    Pillow, converted to RGB (16-bit files scaled to 8 bits first, see :func:`to_8bit`), resized
    with LANCZOS to ``width_px × height_px`` (aspect not kept), divided by 255.

    Args:
        source: an image file path, or an ``(H, W, 3)`` RGB / ``(H, W)`` or ``(H, W, 1)`` grey /
            ``(H, W, 4)`` RGBA uint8 array.
        width_px: output width, px.
        height_px: output height, px.

    Returns:
        (3, height_px, width_px) float32 RGB in [0, 1].

    Raises:
        BevappsError: if ``source`` is neither a path nor a numpy array, or an array is not uint8,
            has another shape, or is empty.
        InputFormatError: naming the file if it does not exist or cannot be decoded.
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
        check_input_file(path, "image file", max_bytes=None)  # missing, a folder, FIFO or device: named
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
