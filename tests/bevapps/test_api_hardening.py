"""The Python API refuses meaningless values (NaN thresholds, float frame numbers, overflowing
grids …) with messages that name them, and refuses pickled code in checkpoint files.

The command-line side of the same rules is in ``test_hardening.py``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

# -- the Python API: meaningless values are refused -----------------------------------------------------


def _tracker_out_of_order():
    from layout.grid import BevGrid
    from tracking.tracker import BlobTracker
    from tracking.types import Detections

    tracker = BlobTracker()
    tracker.update(Detections.empty(BevGrid(), 5))
    tracker.update(Detections.empty(BevGrid(), 4))


def _tracker_reset_starts_over():
    from layout.grid import BevGrid
    from tracking.tracker import BlobTracker
    from tracking.types import Detections

    tracker = BlobTracker()
    tracker.update(Detections.empty(BevGrid(), 5))
    tracker.reset()
    tracker.update(Detections.empty(BevGrid(), 0))  # fine: a new sequence
    tracker.update(Detections.empty(BevGrid(), 1))


def _detections_float_frame():
    from layout.grid import BevGrid
    from tracking.types import Detections

    Detections.empty(BevGrid(), 1.5)


def _layout_float_frame():
    from layout.types import Layout

    Layout.empty(frame=2.0)


def _raster_overflow():
    from layout.grid import BevGrid
    from layout.raster import rasterise_boxes

    rasterise_boxes(np.array([[1e300, 10.0]]), np.array([[4.0, 2.0]]), np.zeros(1), BevGrid())


def _cells_overflow():
    from layout.grid import BevGrid

    BevGrid().metres_to_cells(np.array([[0.0, 1e200]]))


def _raster_class_case():
    from bevapps.sources import RasterConfig

    RasterConfig(classes=("car",))


def _raster_nan_threshold():
    from bevapps.sources import RasterConfig

    RasterConfig(min_score=float("nan"))


def _gate_nan():
    from bevapps.evaluation import accumulate_sequence
    from bevapps.kitti import KittiObjects

    accumulate_sequence(KittiObjects.empty(), KittiObjects.empty(), 10, gate_m=float("nan"))


def _numpy_number_in_message():
    from layout.grid import BevGrid

    BevGrid(128, np.float64(-1.5))


def _control_character(tmp_path):
    from bevapps.kitti import read_calibration

    p = tmp_path / "calib.txt"
    p.write_text("P0: 1 2 3\x0c4\n")
    read_calibration(p)


def _big_frame_text(tmp_path):
    from bevapps.kitti import read_detections_ab3dmot

    p = tmp_path / "det.txt"
    p.write_text("1e9,2,0,0,1,1,5,1.5,1.8,4,0,1.6,10,0,0\n")
    read_detections_ab3dmot(p)


@pytest.mark.parametrize(
    "call, message",
    [
        (_tracker_out_of_order, "frame 4 after frame 5: frames must be given in increasing order"),
        (_detections_float_frame, "Detections.frame must be a non-negative integer, got 1.5"),
        (_layout_float_frame, "Layout.frame must be a non-negative integer, got 2.0"),
        (_raster_overflow, "centre_xz_m must lie within 1e+06 m"),
        (_cells_overflow, "xz_m must be finite and within 1e+06 m"),
        (_raster_class_case, "unknown class 'car' (did you mean 'Car'?"),
        (_raster_nan_threshold, "min_score must be a number or -inf"),
        (_gate_nan, "gate_m must be a positive finite distance"),
        (_numpy_number_in_message, "got -1.5"),
        (_control_character, "calib.txt:1: form feed (U+000C)"),
        (_big_frame_text, "det.txt:1: frame '1e9' is too large"),
    ],
    ids=["tracker-frames-out-of-order", "detections-float-frame", "layout-float-frame", "raster-overflow",
         "cells-overflow", "class-case", "nan-threshold", "gate-nan", "numbers-as-numbers", "control-character",
         "frame-1e9-named"],
)
def test_api_refuses_meaningless_values(tmp_path, call, message):
    from bevcore.errors import BevappsError

    with pytest.raises(BevappsError) as info:
        call(tmp_path) if call.__code__.co_argcount else call()
    assert message in str(info.value)
    assert "np.float64" not in str(info.value)


def test_tracker_reset_starts_a_new_sequence():
    _tracker_reset_starts_over()


def test_sixteen_bit_images_are_scaled_not_clipped(tmp_path):
    from layout.images import load_image

    grey = np.full((8, 8), 32768, np.uint16)  # half of the 16-bit range
    Image.fromarray(grey).save(tmp_path / "g16.png")
    x = load_image(tmp_path / "g16.png", 8, 8)
    np.testing.assert_allclose(x, 128 / 255, atol=1e-6)  # not 1.0, as a plain convert("RGB") clips it


@pytest.mark.parametrize("fault", [KeyboardInterrupt, RuntimeError], ids=["interrupt", "error"])
def test_atomic_write_keeps_the_old_file_on_a_fault(tmp_path, fault):
    from bevcore.files import atomic_write

    path = tmp_path / "results.txt"
    path.write_text("old\n")
    with pytest.raises(fault):
        with atomic_write(path) as f:
            f.write("half of the new")
            raise fault()
    assert path.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["results.txt"]  # no temporary file left


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("echo this must never run",))


def _write_plain_pickle(path: Path) -> None:
    import pickle

    path.write_bytes(pickle.dumps({"state_dict": _RunsCode()}, protocol=2))


def _write_legacy_torch(path: Path) -> None:
    import torch

    torch.save({"state_dict": _RunsCode()}, path, _use_new_zipfile_serialization=False)


def _write_inst_opcode(path: Path) -> None:
    path.write_bytes(b"(ios\nsystem\nS'echo hi'\np0\n.")  # protocol 0, INST: builds an object


def _write_garbage(path: Path) -> None:
    path.write_bytes(b"\x00not a pickle" * 8)


@pytest.mark.parametrize(
    "write, message",
    [
        (_write_plain_pickle, "refused: the file holds pickled objects"),
        (_write_legacy_torch, "refused: the file holds pickled objects"),
        (_write_inst_opcode, "refused: the file holds pickled objects"),
        (_write_garbage, "not a PyTorch file, or corrupt"),
    ],
    ids=["plain-pickle", "legacy-torch-format", "inst-opcode", "garbage"],
)
def test_pickled_checkpoints_are_called_refused(tmp_path, write, message):
    from bevcore.errors import InputFormatError
    from bevcore.checkpoints import load_weights_file

    path = tmp_path / "w.pt"
    write(path)
    with pytest.raises(InputFormatError) as info:
        load_weights_file(path)
    text = str(info.value)
    assert message in text and "\n" not in text
    assert "False" not in text  # never PyTorch's advice to load with weights_only=False
