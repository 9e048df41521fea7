"""``bevapps export-infer``: INFER's folder tree and CSV, checked against the adapter's tensors."""

from dataclasses import replace

import numpy as np
from PIL import Image

from bevapps.cli import main
from bevapps.forecasting.data import INFER_FOLDERS, scene_from_kitti
from bevapps.kitti import KittiTracking
from forecast.inputs.dataset import WindowConfig, find_windows
from forecast.inputs.adapter import AdapterConfig, render_channels



def _read(path):
    return np.asarray(Image.open(path), dtype=np.float32) / 255.0


def _check_tree(root, out, seq, windows):
    rows = (out / "windows.csv").read_text().splitlines()
    assert len(rows) == len(windows) > 0
    for row, w in zip(rows, windows):
        s, vid, start, end, n = map(int, row.split())
        assert (s, vid, start, end, n) == (int(seq), w.track_id, w.start_frame, int(w.frames[-1]), 40)
    for name in INFER_FOLDERS["frame"] + INFER_FOLDERS["vehicle"]:
        assert (out / name / seq).is_dir(), name
    # re-read a few files of two windows and compare with the adapter's tensors
    scene = scene_from_kitti(KittiTracking(root), seq, poses=False)
    cfg = AdapterConfig(grid="infer", ego_compensation=False)
    for w in (windows[0], windows[-1]):
        for j in (0, 9, 39):
            f = int(w.frames[j])
            args = (
                scene.road[[f]],
                scene.vehicle[[f]],
                scene.label_image[[f]],
                w.label[None, [j]],
                w.centre_xz_m[None, [j]],
                scene.grid,
            )
            heat = render_channels(*args, cfg)[0, 0]
            mask = render_channels(*args, replace(cfg, target="mask"))[0, 0, 0]
            v = f"{seq}/{f:06d}/{w.track_id:06d}.png"
            img = _read(out / "targetGT" / v)
            assert img.shape == (256, 256)
            np.testing.assert_allclose(img, heat[0], atol=0.5 / 255 + 1e-6)
            np.testing.assert_allclose(_read(out / "target" / v), heat[0], atol=0.5 / 255 + 1e-6)
            np.testing.assert_allclose(_read(out / "vehicles" / v), heat[4], atol=0.5 / 255 + 1e-6)
            np.testing.assert_allclose(_read(out / "non-gaussian" / v), mask, atol=0.5 / 255 + 1e-6)
            np.testing.assert_array_equal(_read(out / "road" / f"{seq}/{f:06d}.png"), 0)  # no road source
            assert np.unravel_index(img.argmax(), img.shape) == tuple(
                cfg.output_grid(scene.grid).metres_to_cells(w.centre_xz_m[j])
            )


def test_export_infer_sample(sample_root, tmp_path, capsys):
    out = tmp_path / "infer"
    assert main(["export-infer", "--kitti-root", str(sample_root), "--seq", "0006", "--out", str(out)]) == 0
    assert "exported 1 windows" in capsys.readouterr().out
    scene = scene_from_kitti(KittiTracking(sample_root), "0006", poses=False)
    _check_tree(sample_root, out, "0006", find_windows(scene, WindowConfig()))
    # only the window's 40 frames are written
    assert len(list((out / "lane" / "0006").glob("*.png"))) == 40


def test_export_infer_shared_0004(shared_root, tmp_path):
    out = tmp_path / "infer"
    assert main(["export-infer", "--kitti-root", str(shared_root), "--seq", "0004", "--out", str(out)]) == 0
    scene = scene_from_kitti(KittiTracking(shared_root), "0004", poses=False)
    windows = find_windows(scene, WindowConfig())
    _check_tree(shared_root, out, "0004", windows)
    frames = {int(f) for w in windows for f in w.frames}
    assert {int(p.stem) for p in (out / "road" / "0004").glob("*.png")} == frames
