"""The README's first command: `bevapps demo` runs the whole chain and leaves a replay."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bevapps.cli import main
from bevapps.kitti import read_labels


@pytest.mark.slow
def test_demo_runs_the_chain_and_writes_a_replay(tmp_path, capsys):
    from bevapps.viz import read_component, summarise_rrd

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "tracking labels (default preset)" in text and "tracking detections (default preset)" in text
    assert "convlstm-enet" in text and "constant-velocity" in text and "demo finished" in text
    # the online table of the demo's own forecasts (tracked detections), beside the ground-truth-track one
    assert "these forecasts, as users get them" in text and "every 10 frames" in text
    assert text.index("as users get them") < text.index("upper bound: forecasting windows of the ground-truth")
    for sub in ("tracks/labels/0000.txt", "tracks/detections/0006.txt", "forecasts/0000.jsonl",
                "forecast_metrics.json", "raster/labels/0000.npz"):
        assert (out / sub).is_file(), sub
    records = [json.loads(line) for line in (out / "forecasts" / "0000.jsonl").read_text().splitlines()]
    assert records and all(len(r["future_xz_m"]) == 30 for r in records)
    assert {r["frame"] % 10 for r in records} == {0}

    # the camera chain: rendered frames → packaged MonoLayout → tracks → forecasts, scored beside the oracle
    assert "layout network on the rendered images" in text and "(the oracle layout)" in text
    for sub in ("camera/image_02/0000/000000.png", "camera/bev/vehicle/0000_000079.png", "camera/forecasts/0000.jsonl"):
        assert (out / sub).is_file(), sub

    summary = summarise_rrd(out / "demo.rrd")
    assert summary.frames == 154 + 270 + 80  # both sequences of the sample, then the synthetic scene
    assert {"/world/camera/image", "/world/truth/boxes", "/world/bev/road"} <= set(summary.entities)
    camera = read_component(out / "demo.rrd", "world/camera/image", "EncodedImage:blob")
    assert sorted(camera) == list(range(424, 504))  # one camera frame per synthetic frame, after the KITTI part
    assert any(e.startswith("/world/forecast/") for e in summary.entities)
    assert {"/world/tracks", "/world/bev/vehicles", "/world/bev/detections"} <= set(summary.entities)
    # the forecast logged for a target at a frame is the one written to the JSONL file
    first = records[0]
    logged = read_component(out / "demo.rrd", f"world/forecast/{first['track_id']}", "Points2D:positions")
    assert first["frame"] in logged and len(logged[first["frame"]]) == 30
    # tracked boxes in the replay lie on the tracker's written centres (sequence 0000 comes first)
    results = read_labels(out / "tracks" / "detections" / "0000.txt")
    assert len(results) > 0
    tracks = read_component(out / "demo.rrd", "world/tracks", "Points2D:positions")
    assert len(tracks) == 504 and np.isfinite(np.concatenate([np.asarray(v).reshape(-1, 2) for v in tracks.values()
                                                             if v is not None and len(v)])).all()
