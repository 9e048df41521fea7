"""The SequenceSource protocol: KITTI-format roots (bundled, synthetic) implement it, and an
in-memory source (the example of docs/datasets.md) tracks, scores and forecasts exactly like a
KITTI root holding the same frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bevapps import (RUN_PRESETS, BevappsError, KittiObjects, KittiTracking, SequenceSource, evaluate_sequences,
                     forecast_sequence, make_forecaster, sample_root, track_sequence)
from bevapps.synth.config import OutputConfig, RenderConfig, SynthConfig, WorldConfig
from bevapps.synth.writer import write_dataset


class InMemorySource:
    """One sequence held in memory: boxes by source and ego poses; no calibration, no images."""

    def __init__(self, name: str, boxes: dict[str, KittiObjects], poses: np.ndarray | None, frames: int):
        self.name, self.boxes, self.ego, self.frames = name, boxes, poses, frames

    def sequences(self) -> list[str]:
        return [self.name]

    def num_frames(self, seq: str) -> int:
        return self.frames

    def length(self, seq: str) -> tuple[int, str]:
        return self.frames, f"{self.frames} frames in memory"

    def objects(self, seq: str, source: str) -> KittiObjects:
        if source not in self.boxes:
            raise BevappsError(f"no {source!r} boxes in memory; have {', '.join(self.boxes)}")
        return self.boxes[source]

    def labels(self, seq: str) -> KittiObjects:
        return self.objects(seq, "labels")

    def poses(self, seq: str) -> np.ndarray | None:
        return self.ego

    def calibration(self, seq: str) -> None:
        return None

    def image_frames(self, seq: str) -> dict:
        return {}


SEQ = "0006"


def _in_memory(frames: int) -> InMemorySource:
    """The first ``frames`` frames of the bundled sample's 0006, as docs/datasets.md builds them."""
    kitti = KittiTracking(sample_root())
    labels, detections = kitti.labels(SEQ), kitti.objects(SEQ, "detections")
    return InMemorySource(SEQ, {"labels": labels[labels.frame < frames], "detections": detections[detections.frame < frames]},
                          kitti.poses(SEQ)[:frames], frames=frames)


def _kitti_root(tmp_path: Path, frames: int) -> KittiTracking:
    """The same frames as a KITTI-format root: the sample's files cut to ``frames`` frames."""
    src, root = sample_root(), tmp_path / "root"
    for folder in ("label_02", "detections/pointrcnn_Car", "ego_pose_orbslam3", "calib"):
        (root / folder).mkdir(parents=True)
        lines = (src / folder / f"{SEQ}.txt").read_text().splitlines()
        if folder == "ego_pose_orbslam3":
            lines = lines[:frames]
        elif folder != "calib":
            lines = [ln for ln in lines if int(ln.split(",")[0] if "," in ln else ln.split()[0]) < frames]
        (root / folder / f"{SEQ}.txt").write_text("".join(ln + "\n" for ln in lines))
    return KittiTracking(root)


def _tiny_synth_root(tmp_path: Path) -> Path:
    config = SynthConfig(world=WorldConfig(warmup_s=8.0), render=RenderConfig(image_scale=0.3, ground_res_m=0.15),
                         output=OutputConfig(val_scenes=0))
    write_dataset(tmp_path / "synth", 1, 2, seed=7, config=config, progress=False)
    return tmp_path / "synth"


def test_kitti_format_roots_are_sequence_sources(tmp_path):
    assert isinstance(KittiTracking(sample_root()), SequenceSource)
    synth = KittiTracking(_tiny_synth_root(tmp_path))
    assert isinstance(synth, SequenceSource)
    assert synth.num_frames("0000") == 2 and len(synth.image_frames("0000")) == 2


def test_the_in_memory_example_is_a_source_and_a_partial_one_is_not():
    assert isinstance(_in_memory(3), SequenceSource)

    class NoPoses:
        def sequences(self):
            return []

    assert not isinstance(NoPoses(), SequenceSource)


@pytest.mark.parametrize("source", ["labels", "detections"])
def test_in_memory_source_tracks_and_scores_like_the_kitti_root(tmp_path, source):
    memory, kitti = _in_memory(3), _kitti_root(tmp_path, 3)
    assert kitti.num_frames(SEQ) == 3
    config = RUN_PRESETS["default"]
    a, b = track_sequence(memory, SEQ, source, config), track_sequence(kitti, SEQ, source, config)
    assert a.num_frames == b.num_frames == 3 and len(a.results) > 0
    for name in ("frame", "track_id", "type", "location_xyz_m", "size_hwl_m", "rotation_y_rad", "score"):
        np.testing.assert_array_equal(getattr(a.results, name), getattr(b.results, name), err_msg=name)
    row = evaluate_sequences(memory, {SEQ: a.results})["overall"]
    assert row["GT"] == int(np.isin(memory.labels(SEQ).type, ["Car"]).sum())
    assert row["MOTA"] > 0.5


def test_in_memory_source_forecasts_like_the_kitti_root(tmp_path):
    memory, kitti = _in_memory(20), _kitti_root(tmp_path, 20)
    forecaster = make_forecaster("constant-velocity")
    a = forecast_sequence(memory, SEQ, "labels", forecaster)
    b = forecast_sequence(kitti, SEQ, "labels", forecaster)
    assert a.num_frames == b.num_frames == 20 and len(a.forecasts) > 0
    assert a.forecasts == b.forecasts


def test_an_unknown_source_names_what_the_memory_holds():
    with pytest.raises(BevappsError, match="no 'detections' boxes in memory; have labels"):
        track_sequence(InMemorySource(SEQ, {"labels": KittiObjects.empty()}, None, 3), SEQ, "detections")


def test_the_docs_example_is_this_one():
    """docs/datasets.md shows the class above, word for word (test_readme runs the page's block)."""
    import inspect

    page = (Path(__file__).resolve().parents[2] / "docs" / "datasets.md").read_text()
    assert inspect.getsource(InMemorySource) in page
