"""Vehicle classes from the footprint: hand-worked blobs, the truck-safe split, the fit."""

from __future__ import annotations

import numpy as np
import pytest

from bevcore.errors import BevappsError
from layout.grid import BevGrid
from layout.raster import rasterise_boxes
from tracking.blobs import BlobConfig, extract_blobs
from tracking.classes import (VEHICLE_CLASSES, FootprintClasses, class_ids, classify_footprints,
                              fit_footprint_classes, thresholds_from_labels, truck_shaped)
from tracking.types import Detections

GRID = BevGrid()
CLASSIFY = BlobConfig(vehicle_class="footprint", footprint="moments")


def _boxes(*boxes):
    b = np.asarray(boxes, float)
    return rasterise_boxes(b[:, :2], b[:, 2:4], b[:, 4], GRID, values=np.ones(len(b))).occupancy


@pytest.mark.parametrize("length, width, expected", [
    (4.2, 1.7, "Car"),      # a typical car
    (4.62, 2.04, "Car"),    # a van-sized car (issue 25: KITTI cars of 2.04 m x 4.62 m were typed Van)
    (5.2, 1.9, "Car"),      # about KITTI's longest cars (5.24 m): a Car typed Van would be a miss
    (5.9, 1.9, "Van"),      # longer than nearly every car
    (4.8, 2.5, "Van"),      # wider than nearly every car
    (11.0, 2.6, "Truck"),   # longer than nearly every van, truck-wide
    (9.0, 1.7, "Van"),      # long but car-narrow: not a truck (two cars in a row would be split)
], ids=["car", "van-sized-car", "long-car", "long-van", "wide-van", "truck", "long-narrow"])
def test_a_blob_gets_the_class_of_its_footprint(length, width, expected):
    # along z (rotation_y = −π/2) and rotated by 30°: the class does not depend on heading
    for yaw in (-np.pi / 2, np.pi / 6):
        dets = extract_blobs(_boxes((0.0, 20.0, length, width, yaw)), GRID, CLASSIFY)
        assert len(dets) == 1
        assert dets.class_name.tolist() == [expected], (length, width, yaw, dets.size_lw_m)


def test_moment_footprint_of_a_rectangle_of_cells_is_exact():
    # 12 × 6 cells: the moments give exactly 12 and 6 cells (variance (n² − 1) / 12)
    dets = extract_blobs(_boxes((0.0, 10.0, 4.0, 2.0, -np.pi / 2)), GRID, BlobConfig(footprint="moments"))
    np.testing.assert_allclose(dets.size_lw_m[0], [3.75, 1.875], atol=1e-9)
    assert abs(abs(dets.yaw_rad[0]) - np.pi / 2) < 1e-9


def test_the_split_cuts_cars_in_a_row_but_never_a_truck():
    split = BlobConfig(split="size-prior", vehicle_class="footprint", footprint="moments")
    # two 4.2 m cars nose to tail (touching): one 8.4 m × 1.8 m blob, cut into two cars
    cars = extract_blobs(_boxes((0.0, 20.0, 4.2, 1.8, -np.pi / 2), (0.0, 24.2, 4.2, 1.8, -np.pi / 2)), GRID, split)
    assert len(cars) == 2 and cars.class_name.tolist() == ["Car", "Car"]
    # a truck 11.8 m × 2.6 m (KITTI's longest, 0002) is one vehicle, at any heading
    for yaw in (-np.pi / 2, 1.79):
        truck = extract_blobs(_boxes((-9.7, 14.4, 11.8, 2.6, yaw)), GRID, split)
        assert len(truck) == 1 and truck.class_name.tolist() == ["Truck"]
        np.testing.assert_allclose(truck.centre_xz_m[0], [-9.7, 14.4], atol=0.2)
    # with trucks no wider than 2.2 m, a 2.4 m wide, 26 m long blob is no truck: it is cut
    long = extract_blobs(_boxes((0.0, 20.0, 14.0, 2.4, -np.pi / 2), (0.0, 34.0, 12.0, 2.4, -np.pi / 2)), GRID,
                         BlobConfig(split="size-prior", footprint="moments", class_thresholds=FootprintClasses(
                             truck_max_width_m=2.2)))
    assert len(long) > 2


def test_a_truck_cut_by_the_border_is_not_split():
    # 6.5 m of a 2.6 m wide truck visible at the left border: as wide as a truck, cut by the grid
    occ = _boxes((-20.0 + 3.25 - 3.0, 20.0, 12.5, 2.6, 0.0))
    dets = extract_blobs(occ, GRID, BlobConfig(split="size-prior", vehicle_class="footprint", footprint="moments"))
    assert len(dets) == 1


def test_classify_and_truck_shape_by_hand():
    t = FootprintClasses(van_min_length_m=5.0, van_min_width_m=2.0, truck_min_length_m=7.0, truck_min_width_m=2.0,
                         truck_max_width_m=3.4)
    sizes = np.array([[4.0, 1.7], [5.0, 1.7], [4.0, 2.0], [7.0, 2.0], [7.0, 3.4], [7.0, 3.5], [6.9, 2.5]])
    assert [VEHICLE_CLASSES[c] for c in classify_footprints(sizes, t)] == [
        "Car", "Van", "Van", "Truck", "Truck", "Van", "Van"]
    assert truck_shaped(sizes, t).tolist() == [False, False, False, True, True, False, False]


def test_fit_puts_thresholds_just_above_the_smaller_class():
    rng = np.random.default_rng(7)
    cars = np.stack([rng.uniform(3.2, 4.9, 200), rng.uniform(1.4, 1.9, 200)], axis=1)
    vans = np.stack([rng.uniform(5.2, 6.5, 40), rng.uniform(1.8, 2.2, 40)], axis=1)
    trucks = np.stack([rng.uniform(8.0, 12.0, 20), rng.uniform(2.3, 2.9, 20)], axis=1)
    sizes = np.concatenate([cars, vans, trucks])
    truth = np.repeat([0, 1, 2], [200, 40, 20])
    fit = fit_footprint_classes(sizes, truth)
    assert cars[:, 0].max() < fit.van_min_length_m <= cars[:, 0].max() + 0.05 + 1e-9
    assert vans[:, 0].max() < fit.truck_min_length_m <= vans[:, 0].max() + 0.05 + 1e-9
    assert fit.truck_max_width_m == pytest.approx(trucks[:, 1].max() + 0.3, abs=1e-4)
    assert (classify_footprints(sizes, fit) == truth).mean() > 0.97
    with pytest.raises(BevappsError, match="cars and trucks"):
        fit_footprint_classes(cars, np.zeros(len(cars), np.int64))


def test_thresholds_from_labels_are_a_quantile_plus_a_cell():
    # hand-made labels: cars 3.0 ... 5.0 m long (201 boxes), so the 99.5th percentile is 4.99 m
    cars = np.stack([np.linspace(3.0, 5.0, 201), np.linspace(1.5, 1.9, 201)], axis=1)
    vans = np.stack([np.linspace(4.0, 6.0, 201), np.linspace(1.7, 2.3, 201)], axis=1)
    trucks = np.stack([np.linspace(6.0, 12.0, 201), np.linspace(2.2, 3.0, 201)], axis=1)
    t = thresholds_from_labels(cars, vans, trucks, quantile=99.5, margin_m=0.3)
    assert t.van_min_length_m == pytest.approx(4.99 + 0.3)
    assert t.van_min_width_m == pytest.approx(1.898 + 0.3)
    assert t.truck_min_length_m == pytest.approx(5.99 + 0.3)
    assert t.truck_min_width_m == pytest.approx(min(1.898 + 0.3, 2.204))  # the narrowest trucks: 0.5th percentile
    assert t.truck_max_width_m == pytest.approx(2.996 + 0.3)
    # the longest and widest labelled car stays a Car once measured within the margin
    assert VEHICLE_CLASSES[classify_footprints(np.array([[4.99 + 0.29, 1.898 + 0.29]]), t)[0]] == "Car"
    with pytest.raises(BevappsError, match="every class"):
        thresholds_from_labels(cars, vans[:0], trucks)
    with pytest.raises(BevappsError, match="quantile"):
        thresholds_from_labels(cars, vans, trucks, quantile=40)


def test_bad_thresholds_names_and_class_ids():
    with pytest.raises(BevappsError, match="truck_min_length_m"):
        FootprintClasses(van_min_length_m=6.0, truck_min_length_m=5.0)
    with pytest.raises(BevappsError, match="positive"):
        FootprintClasses(van_min_width_m=-1.0)
    assert class_ids(["Car", "Truck", "Van"]).tolist() == [0, 2, 1]
    with pytest.raises(BevappsError, match="unknown vehicle class.*Bus.*valid: Car, Van, Truck"):
        class_ids(["Car", "Bus"])
    with pytest.raises(BevappsError, match="unknown vehicle_class.*valid: none, footprint"):
        BlobConfig(vehicle_class="colour")
    with pytest.raises(BevappsError, match="unknown footprint.*min-area-rect, moments"):
        BlobConfig(footprint="hull")
    empty = Detections.empty(GRID)
    with pytest.raises(BevappsError, match="class_id"):
        Detections(empty.centre_xz_m, empty.size_lw_m, empty.yaw_rad, empty.score, empty.area_m2,
                   empty.label_image, class_id=np.zeros(0))  # float, not integer
    d = extract_blobs(_boxes((0.0, 20.0, 4.2, 1.7, 0.0)), GRID, CLASSIFY)
    with pytest.raises(BevappsError, match="class_id"):
        d.with_track_ids(np.array([1]), np.array([3]))


def test_the_few_blob_paths_in_plain_floats_equal_the_array_paths():
    """Footprints and classes of up to 16 blobs are computed in Python floats; the array
    code does many. The same formulas: equal up to the last bit of libm's ``atan2`` and
    ``hypot`` (numpy's own may round the other way), classes identical (seeded random
    moments and sizes, including sizes on the thresholds)."""
    from tracking.blobs import _FEW_BLOBS, _moment_footprints, _moment_footprints_arrays

    rng = np.random.default_rng(13)
    grid = BevGrid()
    for _ in range(200):
        k = int(rng.integers(1, _FEW_BLOBS + 1))
        cells = rng.integers(1, 400, k)
        r, c = rng.uniform(0, 127, k), rng.uniform(0, 127, k)
        spread = rng.uniform(0, 60, (k, 3))
        sums = np.stack([rng.uniform(0, 1, k) * cells, r * cells, c * cells, (r * r + spread[:, 0]) * cells,
                         (c * c + spread[:, 1]) * cells, (r * c + spread[:, 2] * rng.uniform(-0.5, 0.5, k)) * cells],
                        axis=1)
        few, many = _moment_footprints(sums, cells, grid), _moment_footprints_arrays(sums, cells, grid)
        for a, b in zip(few, many):
            assert a.shape == b.shape
            np.testing.assert_allclose(a, b, rtol=1e-15, atol=1e-15)
    t = FootprintClasses()
    edges = [t.van_min_length_m, t.van_min_width_m, t.truck_min_length_m, t.truck_min_width_m, t.truck_max_width_m]
    sizes = np.concatenate([rng.uniform(1, 12, (300, 2)), np.array([[e, w] for e in edges for w in edges])])
    sizes[:, 1] = np.minimum(sizes[:, 1], 4.0)
    by_array = classify_footprints(sizes, t)  # more than 16: the array path
    by_floats = np.concatenate([classify_footprints(sizes[i:i + 10], t) for i in range(0, len(sizes), 10)])
    assert len(sizes) > 16 and np.array_equal(by_array, by_floats) and by_floats.dtype == np.int64
