"""Vehicle classes from a blob's footprint: ``Car``, ``Van`` or ``Truck``.

An occupancy grid has no appearance, only shape, so the class is read off the footprint
(length and width of the blob's rectangle) with three geometric rules:

- **Truck**: longer than any van (``truck_min_length_m``), at least as wide as the widest
  car (``truck_min_width_m``) and no wider than a truck (``truck_max_width_m``; wider
  blobs are vehicles side by side);
- **Van**: otherwise, longer than any car (``van_min_length_m``) or wider than any car
  (``van_min_width_m``);
- **Car**: the rest.

The default thresholds were fitted with :func:`fit_footprint_classes` on the blobs of the
rasterised KITTI labels of the tuning sequences (see ``configs/tracking.toml``); the
function is here so that anyone can refit them on their own labels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bevcore.errors import BevappsError

__all__ = [
    "CLASS_METHODS",
    "VEHICLE_CLASSES",
    "FootprintClasses",
    "class_ids",
    "classify_footprints",
    "fit_footprint_classes",
    "truck_shaped",
]

#: The classes a blob can get, in index order (``Detections.class_id``).
VEHICLE_CLASSES: tuple[str, ...] = ("Car", "Van", "Truck")
CAR, VAN, TRUCK = 0, 1, 2

#: How blobs get their class: ``"none"`` (every blob is a ``Car``, the paper) or
#: ``"footprint"`` (the rules above).
CLASS_METHODS = ("none", "footprint")


@dataclass(frozen=True)
class FootprintClasses:
    """Footprint thresholds (metres) between the vehicle classes; see the module docstring."""

    # fitted on the moment footprints of single labelled vehicles on a 128² grid
    # (benchmarks/fit_footprint_classes.py, sequences 0000, 0002–0005, 0007, 0009)
    van_min_length_m: float = 5.0
    van_min_width_m: float = 2.0
    truck_min_length_m: float = 6.95
    truck_min_width_m: float = 2.0
    truck_max_width_m: float = 3.425

    def __post_init__(self) -> None:
        values = (self.van_min_length_m, self.van_min_width_m, self.truck_min_length_m, self.truck_min_width_m,
                  self.truck_max_width_m)
        if not all(np.isfinite(v) and v > 0 for v in values):
            raise BevappsError(f"footprint class thresholds must be positive and finite, got {values}")
        if self.truck_min_length_m < self.van_min_length_m:
            raise BevappsError(f"truck_min_length_m ({self.truck_min_length_m}) must be >= van_min_length_m "
                               f"({self.van_min_length_m})")
        if self.truck_max_width_m < self.truck_min_width_m:
            raise BevappsError(f"truck_max_width_m ({self.truck_max_width_m}) must be >= truck_min_width_m "
                               f"({self.truck_min_width_m})")


_FEW = 16  # up to this many footprints, a loop in plain floats is cheaper than array calls


def truck_shaped(size_lw_m: np.ndarray, config: FootprintClasses) -> np.ndarray:
    """Which footprints are one truck's: long enough, and wide enough but not too wide.

    Args:
        size_lw_m: (K, 2) float footprints, (length, width) in metres.
        config: the thresholds (``truck_min_length_m``, ``truck_min_width_m``, ``truck_max_width_m``).

    Returns:
        (K,) bool, True where the footprint is one truck's.
    """
    length, width = size_lw_m[:, 0], size_lw_m[:, 1]
    return (length >= config.truck_min_length_m) & (width >= config.truck_min_width_m) & (
        width <= config.truck_max_width_m)


def classify_footprints(size_lw_m: np.ndarray, config: FootprintClasses) -> np.ndarray:
    """The class of each footprint by the rules of the module docstring.

    Args:
        size_lw_m: (K, 2) length and width, m.
        config: the thresholds.

    Returns:
        (K,) int64 indices into :data:`VEHICLE_CLASSES` (0 ``Car``, 1 ``Van``, 2 ``Truck``).
    """
    size_lw_m = np.asarray(size_lw_m, dtype=np.float64).reshape(-1, 2)
    if len(size_lw_m) <= _FEW:  # a frame's few blobs: plain floats, the same comparisons
        vl, vw = config.van_min_length_m, config.van_min_width_m
        tl, tw, tx = config.truck_min_length_m, config.truck_min_width_m, config.truck_max_width_m
        return np.array([(ln >= vl or wd >= vw) + (ln >= tl and tw <= wd <= tx) for ln, wd in size_lw_m.tolist()],
                        np.int64)
    length, width = size_lw_m[:, 0], size_lw_m[:, 1]
    out = (length >= config.van_min_length_m) | (width >= config.van_min_width_m)  # a van at least
    truck = (length >= config.truck_min_length_m) & (width >= config.truck_min_width_m)
    truck &= width <= config.truck_max_width_m
    return np.add(out, truck, dtype=np.int64)  # 0 car, 1 van, 2 truck (a truck is a van too)


def class_ids(names) -> np.ndarray:
    """Class names → indices into :data:`VEHICLE_CLASSES`.

    Args:
        names: (K,) class names (``Car``, ``Van``, ``Truck``), any sequence of strings.

    Returns:
        (K,) int64 indices.

    Raises:
        BevappsError: a name is not a vehicle class (naming the unknown ones and the valid ones).
    """
    names = np.asarray(names)
    out = np.full(len(names), -1, np.int64)
    for i, name in enumerate(VEHICLE_CLASSES):
        out[names == name] = i
    if (out < 0).any():
        bad = sorted(set(names[out < 0].tolist()))
        raise BevappsError(f"unknown vehicle class(es) {', '.join(bad)}; valid: {', '.join(VEHICLE_CLASSES)}")
    return out


def _accuracy(pred: np.ndarray, truth: np.ndarray, weight: np.ndarray) -> float:
    return float(weight[pred == truth].sum() / weight.sum())


def fit_footprint_classes(size_lw_m: np.ndarray, class_id: np.ndarray, weight: np.ndarray | None = None,
                          step_m: float = 0.05, width_margin_m: float = 0.3) -> FootprintClasses:
    """Thresholds that classify footprints of known class best (weighted accuracy).

    A grid search with ``step_m``:

    1. the van rule (``van_min_length_m``, ``van_min_width_m``) on cars against vans and
       trucks;
    2. ``truck_min_length_m`` on the non-cars: trucks against vans;
    3. ``truck_min_width_m`` = ``van_min_width_m`` (a truck is wider than any car; labels
       of single vehicles cannot tell, but two cars in a row must not pass for a truck)
       and ``truck_max_width_m`` = the widest truck footprint plus ``width_margin_m`` (about
       one cell: a footprint's width moves by that much with the truck's heading).

    Where several thresholds score the same, the smallest wins: a threshold then sits just
    above the largest footprint of the smaller class ("longer than any van").

    Args:
        size_lw_m: (K, 2) footprints (length, width) in metres (e.g. the blobs of rasterised labels).
        class_id: (K,) int indices into :data:`VEHICLE_CLASSES`.
        weight: (K,) float weights (e.g. 1 / boxes of its track, so that every vehicle counts
            once); None = 1 each.
        step_m: the search grid's step, metres.
        width_margin_m: added to the widest truck for ``truck_max_width_m``, metres.

    Returns:
        The fitted :class:`FootprintClasses` (metres, rounded to 0.1 mm).

    Raises:
        BevappsError: the three arrays differ in length or are empty, ``class_id`` holds other
            indices or lacks cars or trucks, or the fitted thresholds are not positive.
    """
    size_lw_m = np.asarray(size_lw_m, np.float64).reshape(-1, 2)
    class_id = np.asarray(class_id, np.int64)
    weight = np.ones(len(class_id)) if weight is None else np.asarray(weight, np.float64)
    if not (len(size_lw_m) == len(class_id) == len(weight)) or len(class_id) == 0:
        raise BevappsError("fit_footprint_classes needs matching, non-empty size_lw_m, class_id and weight")
    present = set(np.unique(class_id).tolist())
    if not present <= {CAR, VAN, TRUCK} or not {CAR, TRUCK} <= present:
        raise BevappsError(f"class_id must index {VEHICLE_CLASSES} and hold cars and trucks")
    length, width = size_lw_m[:, 0], size_lw_m[:, 1]
    grid_l = np.round(np.arange(np.floor(length.min() / step_m), np.ceil(length.max() / step_m) + 2) * step_m, 6)
    grid_w = np.round(np.arange(np.floor(width.min() / step_m), np.ceil(width.max() / step_m) + 2) * step_m, 6)

    # 1. car against the rest
    big = class_id != CAR
    scores = np.array([[_accuracy((length >= lv) | (width >= wv), big, weight) for wv in grid_w] for lv in grid_l])
    tied_l, tied_w = np.nonzero(scores >= scores.max() - 1e-12)
    van_len = float(grid_l[tied_l].min())
    van_wid = float(grid_w[tied_w[grid_l[tied_l] == van_len]].min())
    # 2. trucks against vans, among the non-cars
    sel = big
    s = np.array([_accuracy(length[sel] >= lt, class_id[sel] == TRUCK, weight[sel]) for lt in grid_l])
    truck_len = max(float(grid_l[s >= s.max() - 1e-12].min()), van_len)
    max_width = float(width[class_id == TRUCK].max() + width_margin_m)
    return FootprintClasses(van_min_length_m=round(van_len, 4), van_min_width_m=round(van_wid, 4),
                            truck_min_length_m=round(truck_len, 4), truck_min_width_m=round(van_wid, 4),
                            truck_max_width_m=round(max(max_width, van_wid), 4))
