"""Re-identification of lost tracks (tracking.reid, BlobTracker with ``reidentify``):
hand-worked scenes where a car is hidden for longer than ``max_age`` and comes back."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevcore.errors import BevappsError
from layout.grid import BevGrid
from layout.raster import rasterise_boxes
from tracking.blobs import BlobConfig, extract_blobs
from tracking.reid import CHI2_2DOF_99, LostTracks
from tracking.tracker import BlobTracker, TrackerConfig, preset
from tracking.types import Detections

GRID = BevGrid()
BLOBS = BlobConfig(vehicle_class="footprint", footprint="moments")
CAR, VAN = (4.2, 1.8), (5.6, 2.1)  # length, width (m): a Car and a Van by the footprint rules
EGO_FORWARD_1M = np.eye(4)
EGO_FORWARD_1M[2, 3] = -1.0  # the ego drives 1 m forward: a point 1 m ahead last frame is here now


def config(reidentify=True):
    return TrackerConfig(min_hits=3, max_age=3, motion="kalman", ego_motion=True, reidentify=reidentify, blobs=BLOBS)


def frame(boxes, t):
    """boxes: list of (x, z, (length, width)), length along z → the frame's Detections."""
    if not boxes:
        return Detections.empty(GRID, t)
    b = np.array([(x, z, lw[0], lw[1], -np.pi / 2) for x, z, lw in boxes])
    occ = rasterise_boxes(b[:, :2], b[:, 2:4], b[:, 4], GRID, values=np.ones(len(b))).occupancy
    return extract_blobs(occ, GRID, BLOBS, frame=t)


def run(tracker, scene, ego=None):
    """scene(t) → boxes; returns {t: {rounded x: id}} of the reported tracks."""
    out = {}
    for t in range(len(scene)):
        tracked = tracker.update(frame(scene[t], t), ego if t else None)
        out[t] = dict(zip(np.round(tracked.centre_xz_m[:, 0]).astype(int).tolist(), tracked.track_id.tolist()))
    return out


def test_a_parked_car_hidden_for_a_second_keeps_its_id_while_the_ego_drives_on():
    # the ego drives 1 m a frame towards a car parked at x = 5 m; the car is hidden in
    # frames 6–15 (10 frames, far more than max_age 3) and seen again at z = 14 … 10 m
    scene = [[] if 6 <= t <= 15 else [(5.0, 30.0 - t, CAR)] for t in range(21)]
    seen = run(BlobTracker(config()), scene, EGO_FORWARD_1M)
    assert {i for t in seen for i in seen[t].values()} == {1}
    assert seen[18] == {5: 1}  # confirmed again after min_hits frames, with its old id
    seen = run(BlobTracker(config(reidentify=False)), scene, EGO_FORWARD_1M)
    assert {i for t in seen for i in seen[t].values()} == {1, 2}


def test_a_moving_car_hidden_for_a_second_keeps_its_id():
    # ego at rest; a car drives away at 5 m/s (0.5 m a frame), hidden in frames 6–15
    scene = [[] if 6 <= t <= 15 else [(-3.0, 8.0 + 0.5 * t, CAR)] for t in range(22)]
    tracker = BlobTracker(config())
    seen = run(tracker, scene)
    assert {i for t in seen for i in seen[t].values()} == {1}
    h = tracker.history()
    assert set(h.track_id.tolist()) == {1} and h.frame.tolist() == [t for t in range(22) if not 6 <= t <= 15]
    views = tracker.confirmed_tracks()  # one view per piece, both with the vehicle's id
    assert [v.track_id for v in views] == [1, 1] and views[0].frames[-1] == 5 and views[1].frames[0] == 16


def test_two_hidden_cars_each_get_their_own_id_back():
    # two parked cars side by side, hidden together; each comes back where it was
    scene = [[] if 4 <= t <= 12 else [(-5.0, 20.0, CAR), (5.0, 20.0, CAR)] for t in range(18)]
    seen = run(BlobTracker(config()), scene)
    assert seen[3] == {-5: 1, 5: 2}
    assert seen[17] == {-5: 1, 5: 2}


@pytest.mark.parametrize("comeback, why", [
    ((-5.0, 20.0, VAN), "another footprint class"),
    ((5.0, 30.0, CAR), "10 m from where the parked car stood"),
])
def test_a_car_that_is_not_the_lost_one_gets_a_new_id(comeback, why):
    scene = [[] if 4 <= t <= 12 else [(-5.0, 20.0, CAR)] if t < 4 else [comeback] for t in range(18)]
    seen = run(BlobTracker(config()), scene)
    assert seen[3] == {-5: 1}
    assert set(seen[17].values()) == {2}, why


def test_an_oncoming_car_at_the_predicted_place_gets_a_new_id():
    # a car drives away at 5 m/s and is lost; where it is predicted a car appears that
    # drives towards the ego at 5 m/s: its velocity is outside the lost one's gate
    scene = [[(0.0, 8.0 + 0.5 * t, CAR)] if t < 6 else [] if t <= 15 else [(0.0, 22.0 - 0.5 * (t - 16), CAR)]
             for t in range(22)]
    seen = run(BlobTracker(config()), scene)
    assert seen[5] == {0: 1} and seen[21] == {0: 2}


def _lost_row(x, z, vx=0.0, vz=0.0, a=0.01, b=0.0, c=0.5):
    return np.array([[x, z, vx, vz, a, b, c]]), np.array([[7, 3, 0]], np.int64), np.array([0])


def test_lost_tracks_follow_the_ego_motion_and_are_claimed_only_on_the_grid():
    lost = LostTracks(0.1, GRID)
    lost.advance(None)
    lost.add(*_lost_row(5.0, 20.0))  # parked: its speed 0 is within the gate
    lost.add(*_lost_row(0.0, 2.0))
    theta = 0.05  # then the ego turns by 0.05 rad and drives 1 m, five times
    warp = np.eye(4)
    warp[0, 0] = warp[2, 2] = math.cos(theta)
    warp[0, 2], warp[2, 0] = math.sin(theta), -math.sin(theta)
    warp[2, 3] = -1.0
    R, o = warp[np.ix_([0, 2], [0, 2])], warp[[0, 2], 3]
    expected = [np.array([5.0, 20.0]), np.array([0.0, 2.0])]
    for _ in range(5):
        lost.advance((*R.ravel().tolist(), *o.tolist()))
        expected = [R @ p + o for p in expected]
    assert expected[0][1] > 0 and expected[1][1] < 0  # the second is now behind the camera, off the grid
    state = np.array([[*expected[0], 0.0, 0.0]])
    cov = np.array([[0.01, 0.0, 0.5]])
    # 0.2 m off: claimed; 1 m off: outside the gate of variance 0.01 + 0.01 m²
    assert math.hypot(0.2, 0) ** 2 <= CHI2_2DOF_99 * 0.02 < 1.0
    assert len(lost.claim(state + [[1.0, 0.0, 0.0, 0.0]], cov, np.array([0]))[0]) == 0
    new, rows, ints = lost.claim(state + [[0.2, 0.0, 0.0, 0.0]], cov, np.array([0]))
    assert new.tolist() == [0] and ints.tolist() == [[7, 3, 0]] and len(lost) == 1
    np.testing.assert_allclose(rows[0, :2], [5.0, 20.0])
    # the one behind the camera: even with a gate covering the whole grid, not claimed
    huge = np.array([[1e6, 0.0, 1e6]])
    assert len(lost.claim(np.array([[*expected[1] + [0, 5.0], 0.0, 0.0]]), huge, np.array([0]))[0]) == 0
    assert len(lost) == 1


def test_competing_claims_take_the_nearest():
    lost = LostTracks(0.1, GRID)
    lost.add(np.array([[0.0, 20.0, 0, 0, 0.05, 0, 0.5], [1.0, 20.0, 0, 0, 0.05, 0, 0.5]]),
             np.array([[1, 1, 0], [2, 2, 0]], np.int64), np.array([0, 0]))
    state = np.array([[0.9, 20.0, 0, 0], [0.1, 20.0, 0, 0]])
    new, _, ints = lost.claim(state, np.array([[0.05, 0, 0.5]] * 2), np.array([0, 0]))
    assert dict(zip(new.tolist(), ints[:, 1].tolist())) == {0: 2, 1: 1}


def test_reidentify_needs_the_kalman_filter_and_is_in_the_default_preset_only():
    with pytest.raises(BevappsError, match="reidentify"):
        TrackerConfig(reidentify=True)
    assert preset("default").reidentify and not preset("paper").reidentify
