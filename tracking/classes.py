"""Vehicle classes from a blob's footprint: ``Car``, ``Van`` or ``Truck``.

An occupancy grid has no appearance, only shape, so the class is read off the footprint
(length and width of the blob's rectangle). The rules follow the KITTI devkit's costs for
the ``Car`` class: a Car typed ``Van`` is a miss, a Van typed ``Car`` costs nothing (``Van``
is a distractor), so a blob is typed ``Van`` or ``Truck`` only where its footprint cannot be
a car's:

- **Truck**: longer than nearly every van (``truck_min_length_m``), at least as wide as
  ``truck_min_width_m`` and no wider than a truck (``truck_max_width_m``; wider blobs are
  vehicles side by side);
- **Van**: otherwise, longer (``van_min_length_m``) or wider (``van_min_width_m``) than
  nearly every car;
- **Car**: the rest.

The default thresholds are label statistics, not tuned values
(:func:`thresholds_from_labels`): a high quantile of the labelled boxes' length or width
plus one grid cell (a whole blob's moment footprint lies within one cell of its box's
size); see docs/tracking.md. :func:`fit_footprint_classes`, the accuracy fit of earlier
releases, is kept for comparison.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bevcore.errors import BevappsError
from bevcore.ranges import check_ranges

__all__ = [
    "CLASS_METHODS",
    "VEHICLE_CLASSES",
    "FootprintClasses",
    "class_ids",
    "classify_footprints",
    "LABEL_QUANTILE",
    "fit_footprint_classes",
    "thresholds_from_labels",
    "truck_shaped",
]

#: The classes a blob can get, in index order (``Detections.class_id``).
VEHICLE_CLASSES: tuple[str, ...] = ("Car", "Van", "Truck")
CAR, VAN, TRUCK = 0, 1, 2

#: How blobs get their class: ``"none"`` (every blob is a ``Car``, the paper) or
#: ``"footprint"`` (the rules above).
CLASS_METHODS = ("none", "footprint")


#: The quantile (percent, per labelled box) of :func:`thresholds_from_labels`.
LABEL_QUANTILE = 99.5


@dataclass(frozen=True)
class FootprintClasses:
    """Footprint thresholds (metres) between the vehicle classes; see the module docstring."""

    # thresholds_from_labels on the label_02 boxes of the shared sequences 0000-0010 (13728 Car,
    # 1671 Van, 1044 Truck boxes; 99.5th percentiles plus one 0.3125 m cell; docs/tracking.md)
    van_min_length_m: float = 5.408  # Car length 5.0955 m + a cell
    van_min_width_m: float = 2.1917  # Car width 1.8792 m + a cell
    truck_min_length_m: float = 7.1769  # Van length 6.8644 m + a cell
    truck_min_width_m: float = 2.0607  # the narrowest trucks (0.5th percentile; Car width 1.8792 m + a cell: 2.1917)
    truck_max_width_m: float = 3.3273  # Truck width 3.0148 m + a cell

    def __post_init__(self) -> None:
        values = (self.van_min_length_m, self.van_min_width_m, self.truck_min_length_m, self.truck_min_width_m,
                  self.truck_max_width_m)
        if not all(np.isfinite(v) and v > 0 for v in values):
            raise BevappsError(f"footprint class thresholds must be positive and finite, got {values}")
        # no vehicle is 100 m long or wide
        check_ranges("FootprintClasses", self, {name: (0.1, 100.0, "m") for name in (
            "van_min_length_m", "van_min_width_m", "truck_min_length_m", "truck_min_width_m", "truck_max_width_m")})
        if self.truck_min_length_m < self.van_min_length_m:
            raise BevappsError(f"truck_min_length_m ({self.truck_min_length_m}) must be >= van_min_length_m "
                               f"({self.van_min_length_m})")
        if self.truck_max_width_m < self.truck_min_width_m:
            raise BevappsError(f"truck_max_width_m ({self.truck_max_width_m}) must be >= truck_min_width_m "
                               f"({self.truck_min_width_m})")


def thresholds_from_labels(car_lw_m: np.ndarray, van_lw_m: np.ndarray, truck_lw_m: np.ndarray,
                           quantile: float = LABEL_QUANTILE, margin_m: float = 0.3125) -> FootprintClasses:
    """Footprint thresholds from the sizes of labelled boxes, so that a car is almost never a van.

    With ``q(·)`` the ``quantile``-th percentile over the boxes and ``margin_m`` the footprint's
    measurement error (one grid cell: a whole blob's moment footprint lies within it of its
    box's size for more than 99.5 % of KITTI's boxes on the 128² grid):

    - ``van_min_length_m`` = q(car length) + margin, ``van_min_width_m`` = q(car width) + margin;
    - ``truck_min_length_m`` = q(van length) + margin (at least ``van_min_length_m``);
    - ``truck_min_width_m`` = the smaller of q(car width) + margin and the narrowest truck's
      (100 − quantile)-th percentile width: two cars in a row are no truck, every truck is;
    - ``truck_max_width_m`` = q(truck width) + margin (wider: vehicles side by side).

    Args:
        car_lw_m: (C, 2) labelled car sizes, (length, width) in metres, one row per box.
        van_lw_m: (V, 2) labelled van sizes, metres.
        truck_lw_m: (R, 2) labelled truck sizes, metres.
        quantile: the percentile, in (50, 100].
        margin_m: added to each quantile, metres (>= 0).

    Returns:
        The :class:`FootprintClasses` (metres, rounded to 0.1 mm).

    Raises:
        BevappsError: an empty class, a quantile outside (50, 100] or a negative margin.
    """
    sizes = [np.asarray(a, np.float64).reshape(-1, 2) for a in (car_lw_m, van_lw_m, truck_lw_m)]
    if any(len(a) == 0 for a in sizes) or not 50 < quantile <= 100 or not margin_m >= 0:
        raise BevappsError(f"thresholds_from_labels needs boxes of every class, a quantile in (50, 100] and a "
                           f"margin >= 0, got {[len(a) for a in sizes]} boxes, {quantile}, {margin_m}")
    car, van, truck = (np.percentile(a, quantile, axis=0) for a in sizes)
    narrowest_truck = float(np.percentile(sizes[2][:, 1], 100 - quantile))
    van_len, van_wid = car + margin_m
    min_width = min(van_wid, narrowest_truck)
    return FootprintClasses(van_min_length_m=round(float(van_len), 4), van_min_width_m=round(float(van_wid), 4),
                            truck_min_length_m=round(float(max(van[0] + margin_m, van_len)), 4),
                            truck_min_width_m=round(float(min_width), 4),
                            truck_max_width_m=round(float(max(truck[1] + margin_m, min_width)), 4))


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
