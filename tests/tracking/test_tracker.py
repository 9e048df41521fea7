"""BlobTracker: the per-frame contract, confirmation and coasting, motion and ego motion,
and a seeded property test over thousands of random frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bevcore.errors import BevappsError
from layout.grid import BevGrid
from layout.raster import rasterise_boxes
from tracking.blobs import BlobConfig, extract_blobs
from tracking.tracker import PRESETS, BlobTracker, TrackerConfig, TrackState, preset
from tracking.types import Detections

GRID = BevGrid()


def frame_of(boxes, t=0, value=1.0):
    """boxes: list of (x, z, l, w, yaw) → Detections of frame t."""
    if not boxes:
        return Detections.empty(GRID, t)
    b = np.asarray(boxes, float)
    r = rasterise_boxes(b[:, :2], b[:, 2:4], b[:, 4], GRID, values=np.full(len(b), value))
    return extract_blobs(r.occupancy, GRID, BlobConfig(), frame=t)


def test_two_parallel_cars_keep_their_ids():
    tracker = BlobTracker(preset("paper"))
    ids = []
    for t in range(10):
        out = tracker.update(frame_of([(-4.0, 10 + 0.5 * t, 4.0, 1.8, -np.pi / 2), (4.0, 20 - 0.5 * t, 4.0, 1.8, -np.pi / 2)], t))
        ids.append(dict(zip(np.round(out.centre_xz_m[:, 0]).tolist(), out.track_id.tolist())))
    assert sorted(ids[0].values()) == [1, 2]
    assert all(d == ids[0] for d in ids)


def _crossing(t):
    # car A drives right and car B left along the same lane at 1.2 m per frame; from frame
    # 4 to 6 they overlap into one blob; afterwards they separate again
    return [(-6.0 + 1.2 * t, 15.0, 4.0, 1.8, 0.0), (6.0 - 1.2 * t, 15.0, 4.0, 1.8, 0.0)]


def _track_crossing(config):
    tracker = BlobTracker(config)
    first, last = {}, {}
    for t in range(11):
        out = tracker.update(frame_of(_crossing(t), t))
        for x, i in zip(out.centre_xz_m[:, 0], out.track_id):
            (first if t == 0 else last)[int(i)] = float(x)
    return first, last


def test_crossing_cars_switch_ids_without_motion_and_keep_them_with_kalman():
    # without motion prediction the merged blob keeps one id and the cars that come out of
    # it get one old id and one new one (an identity switch / fragmentation);
    first, last = _track_crossing(TrackerConfig(association="hungarian-iou", max_age=3))
    assert set(first) == {1, 2}
    assert not (first[1] < 0 and last.get(1, 0) > 0 and first[2] > 0 and last.get(2, 0) < 0)
    # with the constant-velocity Kalman filter each track coasts through the merge on its
    # own prediction: A (id 1, left) ends on the right, B (id 2) on the left
    first, last = _track_crossing(TrackerConfig(association="hungarian-iou", max_age=3, motion="kalman"))
    assert first[1] < 0 < first[2]
    assert last[1] > 0 > last[2]


def test_min_hits_sigma_h_and_max_age():
    cfg = TrackerConfig(min_hits=3, max_age=2)
    tracker = BlobTracker(cfg)
    car = [(0.0, 10.0, 4.0, 1.8, 0.0)]
    assert len(tracker.update(frame_of(car, 0))) == 0  # tentative
    assert len(tracker.update(frame_of(car, 1))) == 0
    out = tracker.update(frame_of(car, 2))
    assert out.track_id.tolist() == [1]
    for t in (3, 4):  # coasting: not reported, not deleted
        assert len(tracker.update(frame_of([], t))) == 0
    assert tracker.update(frame_of(car, 5)).track_id.tolist() == [1]
    for t in (6, 7, 8):  # three misses > max_age 2: deleted
        tracker.update(frame_of([], t))
    assert tracker.tracks == []
    out = [tracker.update(frame_of(car, t)) for t in (9, 10, 11)][-1]
    assert out.track_id.tolist() == [2]  # a new track
    assert [t.track_id for t in tracker.confirmed_tracks()] == [1, 2]
    # track-level confidence: blobs of occupancy 0.6 never confirm with sigma_h 0.7
    tracker = BlobTracker(TrackerConfig(sigma_h=0.7))
    assert all(len(tracker.update(frame_of(car, t, value=0.6))) == 0 for t in range(5))
    tracker.reset()
    assert tracker.update(frame_of(car, 0, value=0.9)).track_id.tolist() == [1]


def test_ego_motion_keeps_a_parked_car_on_its_track():
    # the ego drives 2 m forward per frame; a parked car 1.8 m wide at x = 3 m comes 2 m
    # closer each frame; its mask moves 6.4 cells a frame, more than its own width along
    # z is not the issue: an IoU gate of 0.5 fails without compensation, passes with it
    cfg = TrackerConfig(sigma_iou=0.5, ego_motion=True)
    no_ego = TrackerConfig(sigma_iou=0.5)
    cur_T_prev = np.eye(4)
    cur_T_prev[2, 3] = -2.0  # a point 2 m ahead last frame is 2 m closer now
    for config, expected_ids in ((cfg, {1}), (no_ego, {1, 2, 3, 4, 5})):
        tracker = BlobTracker(config)
        seen = set()
        for t in range(5):
            out = tracker.update(frame_of([(3.0, 30.0 - 2.0 * t, 1.8, 1.8, 0.0)], t), cur_T_prev if t else None)
            seen |= set(out.track_id.tolist())
        assert seen == expected_ids


def test_update_checks_its_input():
    tracker = BlobTracker()
    with pytest.raises(BevappsError, match="expects Detections"):
        tracker.update(np.zeros((128, 128), np.float32))
    with pytest.raises(BevappsError, match="tracker on"):
        tracker.update(Detections.empty(BevGrid(64)))
    with pytest.raises(BevappsError, match="cur_T_prev"):
        BlobTracker(TrackerConfig(ego_motion=True)).update(frame_of([(0.0, 10.0, 4.0, 1.8, 0.0)]), np.eye(3))
    with pytest.raises(BevappsError, match="unknown tracker preset"):
        preset("sort")
    for kwargs in ({"association": "x"}, {"motion": "ukf"}, {"sigma_iou": 2.0}, {"min_hits": 0}, {"max_age": -1}):
        with pytest.raises(BevappsError):
            TrackerConfig(**kwargs)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_property_random_frames_never_crash_ids_unique_tracks_bounded(name):
    """3000 seeded random frames: random cars, noise speckle, empty, all-occupied and
    checkerboard frames, random ego motion; ids unique per frame, live tracks bounded."""
    rng = np.random.default_rng(2026)
    config = PRESETS[name]
    tracker = BlobTracker(config)
    checker = ((np.add.outer(np.arange(128), np.arange(128)) % 2) == 0).astype(np.float32)
    max_blobs = 0
    for t in range(3000):
        kind = rng.random()
        if kind < 0.02:
            occ = np.ones(GRID.shape, np.float32)
        elif kind < 0.04:
            occ = checker
        elif kind < 0.08:
            occ = np.zeros(GRID.shape, np.float32)
        else:
            k = rng.integers(0, 15)
            centre = np.stack([rng.uniform(-22, 22, k), rng.uniform(-2, 42, k)], axis=1)
            size = np.stack([rng.uniform(0.5, 8, k), rng.uniform(0.5, 3, k)], axis=1)
            occ = rasterise_boxes(centre, size, rng.uniform(-np.pi, np.pi, k), GRID,
                                  values=rng.uniform(0.5, 1, k)).occupancy
            speckle = rng.random(GRID.shape) < 0.01
            occ = np.where(speckle, rng.random(GRID.shape).astype(np.float32), occ).astype(np.float32)
        dets = extract_blobs(occ, GRID, config.blobs, frame=t)
        max_blobs = max(max_blobs, len(dets))
        pose = np.eye(4)
        pose[:3, 3] = rng.normal(0, 0.5, 3)
        out = tracker.update(dets, pose)
        assert len(np.unique(out.track_id)) == len(out)
        assert (out.track_id > 0).all()
        assert len(tracker.tracks) <= max_blobs * (config.max_age + 1) + len(dets)
    assert len(tracker.tracks) <= 16 * (config.max_age + 1) * 50


def test_second_stage_distance_matching_bridges_non_overlapping_jumps():
    # a 1.8 m x 1.8 m blob that jumps 2 m sideways every frame: its masks never overlap
    boxes = [[(-6.0 + 2.0 * t, 20.0, 1.8, 1.8, 0.0)] for t in range(6)]
    for gate, expected in ((0.0, [1, 2, 3, 4, 5, 6]), (2.5, [1, 1, 1, 1, 1, 1])):
        tracker = BlobTracker(TrackerConfig(distance_gate_m=gate))
        ids = [int(tracker.update(frame_of(b, t)).track_id[0]) for t, b in enumerate(boxes)]
        assert ids == expected
    with pytest.raises(BevappsError, match="distance_gate_m"):
        TrackerConfig(distance_gate_m=-1.0)


def test_low_score_blobs_keep_a_track_alive_but_never_start_one():
    """ByteTrack's second pass on occupancy: a car scoring 0.9, then 0.6 for five frames
    (below sigma_high), then 0.9 again keeps one id; without the second pass the low-score
    frames start no track, the first one dies after max_age and the car comes back with a
    new id. A car that only ever scores 0.6 gets no track."""
    car = [(0.0, 15.0, 4.2, 1.8, -np.pi / 2)]
    values = [0.9] * 3 + [0.6] * 5 + [0.9] * 3
    two_pass = TrackerConfig(sigma_high=0.8, min_hits=2, max_age=1, motion="kalman")
    high_only = TrackerConfig(sigma_l=0.8, min_hits=2, max_age=1, motion="kalman")
    for config, expected in ((two_pass, {1}), (high_only, {1, 2})):
        tracker = BlobTracker(config)
        seen = set()
        for t, v in enumerate(values):
            out = tracker.update(frame_of(car, t, value=v))
            seen |= set(out.track_id.tolist())
            if config is two_pass and v < 0.8 and t > 2:
                assert out.track_id.tolist() == [1]  # reported through the low-score frames
        assert seen == expected
    tracker = BlobTracker(two_pass)
    assert all(len(tracker.update(frame_of(car, t, value=0.6))) == 0 for t in range(6))
    assert tracker.tracks == []


def test_a_track_takes_the_majority_class_of_its_blobs():
    """A truck whose blob is cut to a van's size for two frames stays a Truck; the online
    output and the history carry the track's class, not the frame's."""
    config = TrackerConfig(min_hits=1, max_age=2, motion="kalman",
                           blobs=BlobConfig(vehicle_class="footprint", footprint="moments"))
    tracker = BlobTracker(config)
    lengths = [11.0, 11.0, 11.0, 5.5, 5.5, 11.0]
    blob_classes = []
    for t, length in enumerate(lengths):
        b = np.array([[0.0, 20.0, length, 2.6, -np.pi / 2]])
        occ = rasterise_boxes(b[:, :2], b[:, 2:4], b[:, 4], GRID, values=np.ones(1)).occupancy
        dets = extract_blobs(occ, GRID, config.blobs, frame=t)
        blob_classes.append(dets.class_name[0])
        out = tracker.update(dets)
        assert out.class_name.tolist() == ["Truck"]
    assert blob_classes == ["Truck", "Truck", "Truck", "Van", "Van", "Truck"]
    (track,) = tracker.confirmed_tracks()
    assert track.class_name == "Truck" and track.hits == 6
    assert set(tracker.history().class_id.tolist()) == {2}


def test_track_views_are_stable_objects_with_their_history():
    tracker = BlobTracker(preset("default"))
    car = [(0.0, 15.0, 4.2, 1.8, -np.pi / 2)]
    tracker.update(frame_of(car, 0))
    (first,) = tracker.tracks
    for t in (1, 2, 3):
        tracker.update(frame_of(car, t))
    (again,) = tracker.tracks
    assert again is first  # the same object: callers may key dictionaries by track
    assert again.frames == [0, 1, 2, 3] and again.track_id == 1 and again.state is TrackState.CONFIRMED
    np.testing.assert_allclose(again.centres_xz_m[-1], tracker.history().centre_xz_m[-1])
    for t in range(4, 9):
        tracker.update(frame_of([], t))
    assert tracker.tracks == [] and [t.track_id for t in tracker.confirmed_tracks()] == [1]
    assert tracker.confirmed_tracks()[0] is first and first.state is TrackState.LOST


def test_package_exports_its_public_api():
    """``tracking`` names its public API; each name resolves to the object of its module,
    and the modules import no private names from each other."""
    import importlib
    import re

    import tracking

    for name in tracking.__all__:
        obj = getattr(tracking, name)
        assert obj is getattr(importlib.import_module(tracking._LAZY[name]), name)
    assert tracking.BlobTracker is BlobTracker and tracking.preset is preset
    with pytest.raises(AttributeError, match="no attribute 'Tracker'"):
        tracking.Tracker  # noqa: B018
    package = Path(tracking.__file__).parent
    for path in [*package.glob("*.py"), *(package.parent / "bevapps").rglob("*.py")]:
        assert not re.search(r"from tracking[.\w]* import [^\n]*\b_[a-z]", path.read_text()), path
