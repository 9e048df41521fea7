"""What ``test_hardening.py``'s table of one-line refusals cannot stage: faults while a command runs
(the earlier output is kept whole; a closed stdout ends quietly), commands that succeed on an
image sequence with a gap (frames keep their file names' numbers), and the length of messages."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from bevapps import cli
from bevapps.cli import main

SAMPLE = Path(__file__).resolve().parents[2] / "bevapps" / "data" / "kitti_sample"


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    import torch

    from layout.network.monolayout import monolayout_vehicle

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "model.pt"
    monolayout_vehicle(128).save(path)
    return path


@pytest.fixture
def sb(tmp_path, model_file) -> Path:
    shutil.copytree(SAMPLE, tmp_path / "root")
    shutil.copy(model_file, tmp_path / "model.pt")
    (tmp_path / "one").mkdir()
    rgb = np.random.default_rng(0).integers(0, 256, (40, 120, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "one" / "a.png")
    return tmp_path


def _images(sb: Path, *names: str, seq: str = "0000") -> None:
    d = sb / "root/image_02" / seq
    d.mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copy(sb / "one/a.png", d / name)


def _snapshot(root: Path) -> dict[str, tuple]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = os.lstat(p)
            if stat.S_ISLNK(st.st_mode):
                sig = ("link", os.readlink(p))
            elif stat.S_ISREG(st.st_mode):
                sig = ("file", st.st_size, st.st_mtime_ns, hashlib.sha1(p.read_bytes()).hexdigest())
            else:
                sig = (stat.S_IFMT(st.st_mode),)
            out[str(p.relative_to(root))] = sig
    return out


def _synth_dataset(sb: Path, name: str = "ds") -> Path:
    assert main(["synth", "--scenes", "1", "--frames", "2", "--out", str(sb / name), "--no-images",
                 "--no-progress"]) == 0
    return sb / name


def _run(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code



# -- image sequences: frames keyed by their file names ----------------------------------------------


class _StemModel:
    """A stand-in layout network: each image's layout is filled with its file's number / 1000."""

    def __init__(self):
        from layout.grid import BevGrid

        self.grid = BevGrid(8)

    def predict(self, paths, batch_size=8, frames=None):
        from types import SimpleNamespace

        paths = paths if isinstance(paths, list) else [paths]
        out = [SimpleNamespace(road=np.full(self.grid.shape, int(Path(p).stem) / 1000, np.float32),
                               vehicle=np.full(self.grid.shape, int(Path(p).stem) / 1000, np.float32)) for p in paths]
        return out if frames is not None else out[0]


def test_a_missing_image_is_an_unobserved_frame_and_later_frames_keep_their_numbers(sb):
    from bevapps.kitti import KittiTracking
    from bevapps.tracking_run import layouts_from_images

    _images(sb, *(f"{f:06d}.png" for f in (0, 1, 2, 4, 5, 9)))
    dataset = KittiTracking(sb / "root")
    assert list(dataset.image_frames("0")) == [0, 1, 2, 4, 5, 9]
    assert dataset.length("0")[0] == 10  # the last image's number + 1, not the 6 images
    with pytest.warns(UserWarning, match=r"no image for frame\(s\) 3, 6–8 \(FFFFFF.png\); skipped"):
        road, vehicle = layouts_from_images(dataset, "0", _StemModel(), batch_size=4)
    assert vehicle.shape == (10, 8, 8) and road.shape == vehicle.shape
    np.testing.assert_allclose(vehicle[:, 0, 0], [0, 0.001, 0.002, 0, 0.004, 0.005, 0, 0, 0, 0.009])


def test_track_on_a_gappy_sequence_keeps_every_frame_and_pose(sb, capsys):
    _images(sb, "000000.png", "000001.png", "000003.png")
    with pytest.warns(UserWarning, match=r"no image for frame\(s\) 2 \(FFFFFF.png\)"):
        assert main(["track", "--kitti-root", str(sb / "root"), "--seq", "0", "--source", "monolayout",
                     "--weights", str(sb / "model.pt"), "--out", str(sb / "out"), "--quiet"]) == 0
    captured = capsys.readouterr()
    assert "0000: 4 frames" in captured.out  # frames 0-3, the missing 2 unobserved, 3 still frame 3


def test_layout_images_writes_the_frame_numbers_of_the_file_names(sb):
    (sb / "seq").mkdir()
    for name in ("000003.png", "000007.png"):
        shutil.copy(sb / "one/a.png", sb / "seq" / name)
    with pytest.warns(UserWarning, match=r"no image for frame\(s\) 4–6; skipped"):
        assert main(["layout", "--images", str(sb / "seq"), "--weights", str(sb / "model.pt"),
                     "--out", str(sb / "out"), "--frame-rate-hz", "10"]) == 0
    for stem, frame in (("000003", 3), ("000007", 7)):
        with np.load(sb / "out" / f"{stem}.npz") as z:
            assert int(z["frame"]) == frame and float(z["time_s"]) == pytest.approx(frame / 10)


# -- messages ---------------------------------------------------------------------------------------


def test_junk_calibration_gives_a_short_line(sb, capsys):
    (sb / "res").mkdir()
    shutil.copy(sb / "root/label_02/0000.txt", sb / "res/0000.txt")
    rng = np.random.default_rng(1)
    keys = [f"K{i}: 1" for i in range(40)]  # 40 key-like names, then 300 lines of junk
    junk = ["".join(rng.choice(list("abcdefghijk:;!@#$%^ 0123"), 30)) for _ in range(300)]
    (sb / "root/calib/0000.txt").write_text("\n".join(keys + junk) + "\n")
    assert _run(["eval-track", "--kitti-root", str(sb / "root"), "--seq", "0", "--results", str(sb / "res")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and len(err) < 500, err
    assert "keys found: K0, K1, K2, K3, K4, K5, K6, K7 … (" in err and "do not start with a KEY: name" in err


def test_synth_out_through_a_new_folder_and_dotdot_replaces_the_existing_dataset(sb, capsys):
    ds = sb / "ds"
    assert main(["synth", "--scenes", "1", "--frames", "2", "--out", str(ds), "--no-images", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["synth", "--scenes", "2", "--frames", "2", "--out", str(sb / "NEW/../ds"), "--no-images",
                 "--no-progress"]) == 0
    assert not (sb / "NEW").exists()
    assert json.loads((ds / "synth.json").read_text())["scenes"] == 2
    assert not [p for p in sb.iterdir() if p.name.startswith(".ds.")]
    assert f"→ {ds}" in capsys.readouterr().out


def test_a_closed_stdout_ends_the_command_quietly(sb, monkeypatch, capsys):
    import sys

    class ClosedPipe:  # what `bevapps synth … | head -1` writes to once head has exited
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

        def flush(self):
            raise BrokenPipeError(32, "Broken pipe")

    capsys.readouterr()
    monkeypatch.setattr(sys, "stdout", ClosedPipe())
    rc = main(["synth", "--scenes", "1", "--frames", "2", "--out", str(sb / "ds"), "--no-images", "--no-progress"])
    monkeypatch.undo()
    assert rc == 1
    assert capsys.readouterr().err == ""  # quiet: no "Broken pipe" line
    assert (sb / "ds/synth.json").is_file()  # the dataset was written whole before the report


# -- faults while running: the earlier output is kept whole -----------------------------------------


@pytest.mark.parametrize("fault, status", [(KeyboardInterrupt, 130), (OSError(errno.ENOSPC, "No space left on device",
                                                                              "x.png"), 2)],
                         ids=["interrupt", "disk-full"])
def test_synth_fault_keeps_the_earlier_dataset(sb, capsys, monkeypatch, fault, status):
    from bevapps.synth import writer

    ds = _synth_dataset(sb)
    before = _snapshot(sb)
    real = writer._write_tree

    def failing(out, *args, **kwargs):
        real(out, *args, **kwargs)  # the whole new tree is written, then the fault hits before the swap
        raise fault

    monkeypatch.setattr(writer, "_write_tree", failing)
    capsys.readouterr()
    rc = _run(["synth", "--scenes", "2", "--frames", "3", "--out", str(ds), "--no-images", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == status and len(err) == 1 and "Traceback" not in err[0]
    assert _snapshot(sb) == before  # the earlier dataset whole, no hidden build folder left


def test_synth_replaces_its_dataset_without_following_links(sb):
    ds = _synth_dataset(sb)
    shutil.rmtree(ds / "calib")
    (sb / "a_folder").mkdir()
    (sb / "a_folder" / "keep.txt").write_text("keep")
    os.symlink(sb / "a_folder", ds / "calib")  # a linked sub-folder: removed as a link, never entered
    assert main(["synth", "--scenes", "2", "--frames", "2", "--out", str(ds), "--no-images", "--no-progress"]) == 0
    assert (sb / "a_folder" / "keep.txt").read_text() == "keep"
    assert sorted(p.name for p in (ds / "calib").iterdir()) == ["0000.txt", "0001.txt"]
    assert json.loads((ds / "synth.json").read_text())["scenes"] == 2
    assert not [p for p in sb.iterdir() if p.name.startswith(".ds.")]


@pytest.mark.parametrize(
    "fault, status, message",
    [
        (KeyboardInterrupt(), 130, "bevapps: interrupted"),
        (MemoryError("Unable to allocate 560. TiB for an array"), 2, "bevapps: error: out of memory (Unable"),
        (OSError(errno.EACCES, "Permission denied", "/x/y.txt"), 2, "bevapps: error: /x/y.txt: Permission denied"),
        (UnicodeDecodeError("utf-8", b"\xff", 0, 1, "invalid start byte"), 2, "bevapps: error: input is not utf-8 text"),
    ],
    ids=["interrupt-at-start-up", "memory-error", "os-error", "unicode-error"],
)
def test_cli_translates_faults_at_start_up(monkeypatch, capsys, fault, status, message):
    def broken():
        raise fault

    monkeypatch.setattr(cli, "build_parser", broken)
    assert main(["track"]) == status
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(message), err


def test_a_bug_still_shows_its_traceback(monkeypatch):
    monkeypatch.setattr(cli, "build_parser", lambda: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        main(["track"])

