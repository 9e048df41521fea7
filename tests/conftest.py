"""Shared fixtures: the bundled KITTI sample and (when present) the full shared data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
SAMPLE_ROOT = REPO / "bevapps" / "data" / "kitti_sample"
SHARED_ROOT = REPO.parent / "shared" / "data" / "kitti_tracking"

# Per-sequence statistics of ../shared/data/kitti_tracking/README.md:
# frames, label lines, Car boxes, PointRCNN detections.
SHARED_STATS = {
    "0000": (154, 1089, 243, 1054),
    "0001": (447, 4271, 2681, 4418),
    "0002": (233, 2098, 1032, 1255),
    "0003": (144, 861, 363, 715),
    "0004": (314, 2012, 818, 2330),
    "0005": (297, 2148, 1275, 1659),
    "0006": (270, 1446, 550, 918),
    "0007": (800, 3722, 2258, 4219),
    "0008": (390, 2088, 1046, 1809),
    "0009": (803, 5301, 2859, 4782),
    "0010": (294, 1323, 603, 1131),
}


@pytest.fixture(scope="session")
def sample_root() -> Path:
    return SAMPLE_ROOT


@pytest.fixture(scope="session")
def shared_root() -> Path:
    if not (SHARED_ROOT / "label_02").is_dir():
        pytest.skip(f"shared KITTI data not found at {SHARED_ROOT}")
    return SHARED_ROOT


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
