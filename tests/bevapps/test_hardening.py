"""Every command over a table of bad inputs, bad paths and faults.

Each case builds its own sandbox (a copy of the bundled KITTI sample, a tiny MonoLayout
checkpoint, a "victim" file that symbolic links point at) and runs the command in-process. It
asserts the exit status, that stderr is exactly one line ``bevapps CMD: error: …`` naming what
is wrong (no traceback), and that nothing in the sandbox outside the case's output changed: no
file modified, created or removed, no temporary file left behind.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from bevapps.cli import main

SAMPLE = Path(__file__).resolve().parents[2] / "bevapps" / "data" / "kitti_sample"
LINUX = os.path.isdir("/proc/self")


# -- the sandbox ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> dict[str, Path]:
    """Made once: a 128 px MonoLayout checkpoint, a pickled-code checkpoint, images."""
    import torch

    from layout.network.monolayout import monolayout_road_vehicle, monolayout_vehicle

    d = tmp_path_factory.mktemp("assets")
    torch.manual_seed(0)
    monolayout_vehicle(128).save(d / "model.pt")
    monolayout_road_vehicle(512).save(d / "rv.pt")  # 128² layouts, the forecaster's grid

    class Code:  # what a hostile checkpoint carries
        def __reduce__(self):
            return (print, ("this must never run",))

    torch.save({"format": "x", "payload": Code()}, d / "pickled.pt")
    rgb = np.random.default_rng(0).integers(0, 256, (40, 120, 3), dtype=np.uint8)
    (d / "one").mkdir()
    Image.fromarray(rgb).save(d / "one" / "a.png")
    (d / "stems").mkdir()
    Image.fromarray(rgb).save(d / "stems" / "a.png")
    Image.fromarray(rgb).save(d / "stems" / "a.jpg")
    return d


@pytest.fixture
def sb(tmp_path, assets) -> Path:
    """A fresh sandbox per case."""
    shutil.copytree(SAMPLE, tmp_path / "root")
    for name in ("model.pt", "pickled.pt", "rv.pt"):  # hard links: 109 MB of weights per case, ~90 cases
        try:
            os.link(assets / name, tmp_path / name)
        except OSError:  # another file system
            shutil.copy(assets / name, tmp_path / name)
    for name in ("one", "stems"):
        shutil.copytree(assets / name, tmp_path / name)
    (tmp_path / "victim.txt").write_text("precious\n")
    (tmp_path / "a_file").write_text("not a folder\n")
    (tmp_path / "a_folder").mkdir()
    return tmp_path


def _snapshot(root: Path, skip: Path | None) -> dict[str, tuple]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            if skip is not None and (p == skip or skip in p.parents):
                continue
            st = os.lstat(p)
            if stat.S_ISLNK(st.st_mode):
                sig = ("link", os.readlink(p))
            elif stat.S_ISREG(st.st_mode):
                digest = hashlib.sha1(p.read_bytes()).hexdigest() if st.st_size < 1 << 24 else None  # not 1 GiB
                sig = ("file", st.st_size, st.st_mtime_ns, digest)
            else:
                sig = (stat.S_IFMT(st.st_mode),)
            out[str(p.relative_to(root))] = sig
    return out


def _run(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's refusals
        return exc.code


def _results_from_labels(labels: Path, out: Path, *, extra: str = "") -> None:
    """KITTI tracking results (18 fields) made from the Car lines of a label file."""
    lines = [ln + " 1.0" for ln in labels.read_text().splitlines() if " Car " in ln]
    out.write_text("\n".join(lines) + "\n" + extra)


def _car_line(sb: Path, frame: str, track_id: int | None = None) -> str:
    line = next(ln for ln in (sb / "root/label_02/0000.txt").read_text().splitlines() if " Car " in ln)
    fields = line.split()
    fields[0] = frame
    if track_id is not None:
        fields[1] = str(track_id)
    return " ".join(fields)


def _append(path: Path, text: str) -> None:
    with open(path, "a") as f:
        f.write(text + "\n")


def _fifo(path: Path) -> None:
    path.unlink(missing_ok=True)
    os.mkfifo(path)


def _loop(path: Path) -> None:
    path.unlink(missing_ok=True)
    os.symlink(path.name, path)


def _link_to_victim(path: Path) -> None:
    """``path`` (created with its folder) as a symbolic link to the sandbox's victim file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    victim = next(p / "victim.txt" for p in path.parents if (p / "victim.txt").exists())
    os.symlink(victim, path)


def _synth_dataset(sb: Path, name: str = "ds") -> Path:
    assert main(["synth", "--scenes", "1", "--frames", "2", "--out", str(sb / name), "--no-images",
                 "--no-progress"]) == 0
    return sb / name


def _no_poses_frame_1e9(sb: Path) -> None:
    shutil.rmtree(sb / "root/ego_pose_orbslam3")
    _append(sb / "root/label_02/0000.txt", _car_line(sb, "1e9"))


def _bad_pose(sb: Path) -> None:
    p = sb / "root/ego_pose_orbslam3/0000.txt"
    lines = p.read_text().splitlines()
    lines[5] = " ".join(["2", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"])  # scales x by 2
    p.write_text("\n".join(lines) + "\n")


def _glued(sb: Path) -> None:
    p = sb / "root/label_02/0000.txt"
    lines = p.read_text().split("\n")
    lines[2] = lines[2] + "\x1c" + lines.pop(3)  # two records joined by a separator splitlines breaks at
    p.write_text("\n".join(lines))


def _huge_x(sb: Path) -> None:
    fields = _car_line(sb, "5").split()
    fields[13] = "1e300"
    _append(sb / "root/label_02/0000.txt", " ".join(fields))


def _results(sb: Path, extra: str = "") -> None:
    (sb / "res").mkdir(exist_ok=True)
    _results_from_labels(sb / "root/label_02/0000.txt", sb / "res/0000.txt", extra=extra)


def _images(sb: Path, *names: str, seq: str = "0000") -> None:
    """Camera images ``image_02/SEQ/NAME`` in the sandbox's root (the sample has none)."""
    d = sb / "root/image_02" / seq
    d.mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copy(sb / "one/a.png", d / name)


def _nan_weights(src: Path, dst: Path) -> None:
    """A copy of a checkpoint whose floating-point weights are all NaN (a diverged run)."""
    import torch

    payload = torch.load(src, weights_only=True)
    for v in payload["state_dict"].values():
        if isinstance(v, torch.Tensor) and v.is_floating_point():
            v.fill_(float("nan"))
    torch.save(payload, dst)


def _damaged_rrd(sb: Path) -> None:
    """r.rrd with two bytes flipped at the first offset where the Rerun reader fails on it."""
    from bevapps.viz import summarise_rrd

    assert main(["track", "--kitti-root", str(sb / "root"), "--seq", "6", "--out", str(sb / "t"), "--quiet",
                 "--rrd", str(sb / "good.rrd")]) == 0
    good = (sb / "good.rrd").read_bytes()
    shutil.rmtree(sb / "t")
    (sb / "good.rrd").unlink()
    for i in range(len(good) // 3, len(good) - 2, max(1, len(good) // 97)):
        bad = bytearray(good)
        bad[i] ^= 0x5A
        bad[i + 1] ^= 0xA5
        (sb / "r.rrd").write_bytes(bytes(bad))
        try:
            summarise_rrd(sb / "r.rrd")
        except Exception:  # noqa: BLE001 - any failure of the reader (before the fix: a RuntimeError)
            return
    raise AssertionError("no flipped offset damages the recording")


def _junk_calibration(sb: Path) -> None:
    _results(sb)
    rng = np.random.default_rng(1)
    alphabet = np.array(list("abcdefghijk:;!@#$%^ 0123"))
    (sb / "root/calib/0000.txt").write_text("\n".join("".join(rng.choice(alphabet, 30)) for _ in range(300)))


def _eval_layout_data(sb: Path, prediction: bytes | None) -> None:
    """A one-ID train-layout dataset ``ev`` and a prediction ``pred/0000_000000.npz`` holding
    ``prediction`` (None: a real .npz cut in half)."""
    for kind in ("images", "road", "vehicle"):
        (sb / "ev" / kind).mkdir(parents=True)
        Image.fromarray(np.zeros((128, 128), np.uint8)).save(sb / "ev" / kind / "0000_000000.png")
    (sb / "pred").mkdir()
    path = sb / "pred/0000_000000.npz"
    if prediction is None:
        z = np.zeros((128, 128), np.float32)
        np.savez(path, road=z, vehicle=z)
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    else:
        path.write_bytes(prediction)


CUDA = False
try:  # noqa: SIM105 - torch is installed with the package; only whether it has a GPU matters
    import torch as _torch

    CUDA = _torch.cuda.is_available()
except ImportError:  # pragma: no cover
    pass

R = ["--kitti-root", "{sb}/root"]

# id, argv, setup(sb), expected exit status, fragment of the message, the output the case may touch
CASES = [
    # -- rasterise
    ("rasterise-out-is-a-file", ["rasterise", *R, "--out", "{sb}/a_file"], None, 2, "exists and is not a folder", None),
    ("rasterise-out-under-proc", ["rasterise", *R, "--out", "/proc/bevapps-test/out"], None, 2,
     "cannot create the folder", None),
    ("rasterise-output-name-is-a-folder", ["rasterise", *R, "--seq", "0", "--out", "{sb}/out"],
     lambda sb: (sb / "out/0000.npz").mkdir(parents=True), 2, "is a folder, expected a file name", None),
    ("rasterise-output-name-is-a-link", ["rasterise", *R, "--seq", "0", "--out", "{sb}/out"],
     lambda sb: _link_to_victim(sb / "out/0000.npz"), 2, "is a symbolic link", None),
    ("rasterise-per-frame-folder-is-a-link", ["rasterise", *R, "--seq", "0", "--per-frame", "--out", "{sb}/out"],
     lambda sb: (sb / "out").mkdir() or os.symlink(sb / "a_folder", sb / "out/0000"), 2, "symbolic link inside", None),
    ("rasterise-two-inputs-one-output", ["rasterise", *R, "--seq", "0", "--seq", "0000", "--out", "{sb}/out"],
     None, 2, "--seq 0000 given twice", None),
    ("rasterise-class-case", ["rasterise", *R, "--classes", "car", "--out", "{sb}/out"], None, 2,
     "did you mean 'Car'", None),
    ("rasterise-min-score-nan", ["rasterise", *R, "--min-score", "nan", "--out", "{sb}/out"], None, 2,
     "argument --min-score: expected a finite number", None),
    ("rasterise-grid-size-bound", ["rasterise", *R, "--grid-size", "100000", "--out", "{sb}/out"], None, 2,
     "--grid-size: must be at most 4096", None),
    ("rasterise-label-fifo", ["rasterise", *R, "--seq", "0", "--out", "{sb}/out"],
     lambda sb: _fifo(sb / "root/label_02/0000.txt"), 2, "0000.txt: expected a regular file, found a FIFO", "out"),
    ("rasterise-label-link-loop", ["rasterise", *R, "--seq", "0", "--out", "{sb}/out"],
     lambda sb: _loop(sb / "root/label_02/0000.txt"), 2, "0000.txt: file is a symbolic link loop", "out"),
    ("rasterise-label-too-large", ["rasterise", *R, "--seq", "0", "--out", "{sb}/out"],
     lambda sb: os.truncate(sb / "root/label_02/0000.txt", (1 << 30) + 1), 2, "inputs are limited to 1.0 GiB", "out"),
    ("rasterise-label-control-character", ["rasterise", *R, "--seq", "0", "--out", "{sb}/out"], _glued, 2,
     "0000.txt:3: file separator (U+001C)", "out"),
    ("rasterise-frame-1e9", ["rasterise", *R, "--seq", "0", "--out", "{sb}/out"], _no_poses_frame_1e9, 2,
     "0000.txt:1090: frame '1e9' is too large", "out"),
    ("rasterise-coordinate-overflow", ["rasterise", *R, "--seq", "0", "--out", "{sb}/out"], _huge_x, 2,
     "is more than 100000 m from the camera", "out"),
    # -- track
    ("track-out-is-a-file", ["track", *R, "--out", "{sb}/a_file"], None, 2, "exists and is not a folder", None),
    ("track-result-name-is-a-folder", ["track", *R, "--seq", "0", "--out", "{sb}/out"],
     lambda sb: (sb / "out/0000.txt").mkdir(parents=True), 2, "is a folder, expected a file name", None),
    ("track-rrd-is-a-link", ["track", *R, "--seq", "0", "--out", "{sb}/out", "--rrd", "{sb}/run.rrd"],
     lambda sb: os.symlink(sb / "victim.txt", sb / "run.rrd"), 2, "--rrd", "out"),
    ("track-config-not-utf8", ["track", *R, "--config", "{sb}/c.toml", "--out", "{sb}/out"],
     lambda sb: (sb / "c.toml").write_bytes(b'preset = "\xff"\n'), 2, "c.toml:1: not UTF-8 text", None),
    ("track-config-fifo", ["track", *R, "--config", "{sb}/c.toml", "--out", "{sb}/out"],
     lambda sb: os.mkfifo(sb / "c.toml"), 2, "c.toml: expected a regular configuration file, found a FIFO", None),
    ("track-config-folder", ["track", *R, "--config", "{sb}/a_folder", "--out", "{sb}/out"], None, 2,
     "found a folder", None),
    ("track-config-min-score-nan", ["track", *R, "--config", "{sb}/c.toml", "--out", "{sb}/out"],
     lambda sb: (sb / "c.toml").write_text("[raster]\nmin_score = nan\n"), 2, "raster.min_score must be finite", None),
    ("track-non-rigid-pose", ["track", *R, "--seq", "0", "--out", "{sb}/out", "--quiet"], _bad_pose, 2,
     "0000.txt:6: rotation is not orthonormal", "out"),
    ("track-device-unknown", ["track", *R, "--seq", "0", "--source", "monolayout", "--weights", "{sb}/model.pt",
                              "--device", "gpu9", "--out", "{sb}/out"], None, 2, "--device 'gpu9': not a device", "out"),
    # -- eval-track
    ("eval-track-json-is-a-folder", ["eval-track", *R, "--results", "{sb}/res", "--json", "{sb}/a_folder"], _results, 2,
     "--json", None),
    ("eval-track-gate-nan", ["eval-track", *R, "--results", "{sb}/res", "--gate-m", "nan"], _results, 2,
     "--gate-m: expected a finite number", None),
    ("eval-track-gate-zero", ["eval-track", *R, "--results", "{sb}/res", "--gate-m", "0"], _results, 2,
     "--gate-m: must be > 0", None),
    ("eval-track-bad-calibration", ["eval-track", *R, "--seq", "0", "--results", "{sb}/res"],
     lambda sb: _results(sb) or (sb / "root/calib/0000.txt").write_text("garbage\n"), 2,
     "calib/0000.txt: missing calibration keys", None),
    ("eval-track-duplicate-id-in-results", ["eval-track", *R, "--seq", "0", "--results", "{sb}/res"],
     lambda sb: _results(sb, _car_line(sb, "0", 7) + " 1.0\n" + _car_line(sb, "0", 7) + " 1.0\n"), 2,
     "track id 7 appears twice in frame 0", None),
    ("eval-track-duplicate-id-in-truth", ["eval-track", *R, "--seq", "0", "--results", "{sb}/res"],
     lambda sb: _results(sb) or _append(sb / "root/label_02/0000.txt", _car_line(sb, "3", 1)), 2,
     "label_02/0000.txt:1090: track id 1 appears twice in frame 3", None),
    ("eval-track-results-past-the-length", ["eval-track", *R, "--seq", "0", "--results", "{sb}/res"],
     lambda sb: _results(sb, _car_line(sb, "154", 99) + " 1.0\n"), 2, "frame '154' is beyond the sequence's last frame 153",
     None),
    ("eval-track-truth-past-the-length", ["eval-track", *R, "--seq", "0", "--results", "{sb}/res"],
     lambda sb: _results(sb) or _append(sb / "root/label_02/0000.txt", _car_line(sb, "400", 99)), 2,
     "frame '400' is beyond the sequence's last frame 153", None),
    # -- layout
    ("layout-out-is-a-file", ["layout", "--images", "{sb}/one", "--weights", "{sb}/model.pt", "--out", "{sb}/a_file"],
     None, 2, "exists and is not a folder", None),
    ("layout-two-images-one-output", ["layout", "--images", "{sb}/stems", "--weights", "{sb}/model.pt",
                                      "--out", "{sb}/out"], None, 2, "would both be written to", "out"),
    ("layout-preview-is-a-link", ["layout", "--images", "{sb}/one", "--weights", "{sb}/model.pt", "--out", "{sb}/out"],
     lambda sb: _link_to_victim(sb / "out/a.png"), 2, "a.png: is a symbolic link", None),
    ("layout-pickled-checkpoint", ["layout", "--images", "{sb}/one", "--weights", "{sb}/pickled.pt", "--out", "{sb}/out"],
     None, 2, "refused: the file holds pickled objects", "out"),
    ("layout-weights-fifo", ["layout", "--images", "{sb}/one", "--weights", "{sb}/w.pt", "--out", "{sb}/out"],
     lambda sb: os.mkfifo(sb / "w.pt"), 2, "expected a regular weights file, found a FIFO", "out"),
    ("layout-device-unknown", ["layout", "--images", "{sb}/one", "--weights", "{sb}/model.pt", "--device", "npu",
                               "--out", "{sb}/out"], None, 2, "--device 'npu': not a device", "out"),
    ("layout-zero-rate", ["layout", "--images", "{sb}/one", "--weights", "{sb}/model.pt", "--frame-rate-hz", "0",
                          "--out", "{sb}/out"], None, 2, "--frame-rate-hz: must be > 0", None),
    # -- eval-layout / train-layout
    ("eval-layout-json-is-a-link", ["eval-layout", "--data", "{sb}/a_folder", "--weights", "{sb}/model.pt",
                                    "--json", "{sb}/s.json"], lambda sb: os.symlink(sb / "victim.txt", sb / "s.json"), 2,
     "s.json: is a symbolic link", None),
    ("eval-layout-config-not-utf8", ["eval-layout", "--data", "{sb}/a_folder", "--weights", "{sb}/model.pt",
                                     "--config", "{sb}/c.toml"], lambda sb: (sb / "c.toml").write_bytes(b"\xfe\n"), 2,
     "c.toml:1: not UTF-8 text", None),
    ("train-layout-out-is-a-file", ["train-layout", "--data", "{sb}/a_folder", "--out", "{sb}/a_file"], None, 2,
     "exists and is not a folder", None),
    ("train-layout-config-fifo", ["train-layout", "--config", "{sb}/c.toml", "--out", "{sb}/out"],
     lambda sb: os.mkfifo(sb / "c.toml"), 2, "expected a regular config file, found a FIFO", None),
    ("train-layout-workers-bound", ["train-layout", "--num-workers", "100000", "--out", "{sb}/out"], None, 2,
     "--num-workers: must be at most 64", None),
    # -- synth
    ("synth-out-is-a-file", ["synth", "--scenes", "1", "--frames", "2", "--out", "{sb}/a_file", "--no-images"], None, 2,
     "exists and is not a folder", None),
    ("synth-over-a-user-folder", ["synth", "--scenes", "1", "--frames", "2", "--out", "{sb}/mine", "--no-images"],
     lambda sb: (sb / "mine").mkdir() or (sb / "mine/notes.txt").write_text("mine"), 2, "holds no synth.json", None),
    ("synth-marker-not-ours", ["synth", "--scenes", "1", "--frames", "2", "--out", "{sb}/ds", "--no-images"],
     lambda sb: _synth_dataset(sb) and (sb / "ds/synth.json").write_text('{"generator": "someone"}'), 2,
     "was not written by bevapps synth", None),
    ("synth-dataset-with-user-files", ["synth", "--scenes", "1", "--frames", "2", "--out", "{sb}/ds", "--no-images"],
     lambda sb: _synth_dataset(sb) and (sb / "ds/notes.txt").write_text("mine"), 2,
     "holds entries bevapps synth does not write (notes.txt)", None),
    ("synth-bad-config-keeps-dataset", ["synth", "--scenes", "1", "--frames", "2", "--out", "{sb}/ds",
                                        "--config", "{sb}/c.toml"],
     lambda sb: _synth_dataset(sb) and (sb / "c.toml").write_text("[world]\nno_such_key = 1\n"), 2, "no_such_key",
     None),
    ("synth-frames-zero", ["synth", "--scenes", "1", "--frames", "0", "--out", "{sb}/ds"], None, 2,
     "--frames: must be at least 1", None),
    # -- export-infer
    ("export-infer-out-is-a-file", ["export-infer", *R, "--seq", "0", "--out", "{sb}/a_file"], None, 2,
     "exists and is not a folder", None),
    ("export-infer-two-inputs-one-output", ["export-infer", *R, "--seq", "6", "--seq", "06", "--out", "{sb}/out"],
     None, 2, "--seq 0006 given twice", None),
    ("export-infer-stride-zero", ["export-infer", *R, "--stride", "0", "--out", "{sb}/out"], None, 2,
     "--stride: must be at least 1", None),
    # -- forecast / train-forecast / eval-forecast
    ("forecast-output-is-a-link", ["forecast", *R, "--seq", "0", "--source", "labels", "--method", "kalman-cv",
                                   "--out", "{sb}/out", "--quiet"], lambda sb: _link_to_victim(sb / "out/0000.jsonl"), 2,
     "0000.jsonl: is a symbolic link", None),
    ("forecast-device-unknown", ["forecast", *R, "--seq", "0", "--source", "labels", "--device", "tpu",
                                 "--out", "{sb}/out", "--quiet"], None, 2, "--device 'tpu'", "out"),
    ("forecast-threads-bound", ["forecast", *R, "--source", "labels", "--threads", "100000", "--out", "{sb}/out"],
     None, 2, "--threads: must be at most", None),
    ("forecast-pickled-checkpoint", ["forecast", *R, "--seq", "0", "--source", "labels", "--checkpoint",
                                     "{sb}/pickled.pt", "--out", "{sb}/out", "--quiet"], None, 2,
     "refused: the file holds pickled objects", "out"),
    ("train-forecast-out-is-a-folder", ["train-forecast", *R, "--out", "{sb}/a_folder"], None, 2,
     "is a folder, expected a file name", None),
    ("train-forecast-config-file-is-a-link", ["train-forecast", *R, "--out", "{sb}/m.pt"],
     lambda sb: os.symlink(sb / "victim.txt", sb / "m.toml"), 2, "m.toml: is a symbolic link", None),
    ("train-forecast-time-limit-nan", ["train-forecast", *R, "--out", "{sb}/m.pt", "--time-limit-min", "nan"], None, 2,
     "--time-limit-min: expected a finite number", None),
    ("train-forecast-config-fifo", ["train-forecast", *R, "--out", "{sb}/m.pt", "--config", "{sb}/c.toml"],
     lambda sb: os.mkfifo(sb / "c.toml"), 2, "found a FIFO", None),
    ("eval-forecast-json-is-a-folder", ["eval-forecast", *R, "--json", "{sb}/a_folder"], None, 2, "--json", None),
    ("eval-forecast-pickled-checkpoint", ["eval-forecast", *R, "--checkpoint", "{sb}/pickled.pt"], None, 2,
     "refused: the file holds pickled objects", None),
    ("eval-forecast-miss-threshold-nan", ["eval-forecast", *R, "--miss-threshold-m", "nan"], None, 2,
     "expected a finite number", None),
    # -- image sequences keep their frame numbers (image_02/NNNN/FFFFFF.png, docs/kitti.md)
    ("track-monolayout-misnamed-image", ["track", *R, "--seq", "0", "--source", "monolayout", "--weights",
                                         "{sb}/model.pt", "--out", "{sb}/out", "--quiet"],
     lambda sb: _images(sb, "000000.png", "4.png"), 2, "image_02/0000/4.png: not a camera frame", "out"),

    ("track-monolayout-image-beyond-poses", ["track", *R, "--seq", "0", "--source", "monolayout", "--weights",
                                             "{sb}/model.pt", "--out", "{sb}/out", "--quiet"],
     lambda sb: _images(sb, "000000.png", "000154.png"), 2,
     "000154.png: frame 154 is beyond the sequence's 154 poses", "out"),

    ("track-labels-image-beyond-poses", ["track", *R, "--seq", "0", "--out", "{sb}/out", "--quiet"],
     lambda sb: _images(sb, "000200.png"), 2, "000200.png: frame 200 is beyond the sequence's 154 poses", "out"),

    ("forecast-monolayout-misnamed-image", ["forecast", *R, "--seq", "0", "--source", "monolayout", "--weights",
                                            "{sb}/rv.pt", "--method", "kalman-cv", "--out", "{sb}/out", "--quiet"],
     lambda sb: _images(sb, "000000.png", "000001 (copy).png"), 2, "000001 (copy).png: not a camera frame", "out"),

    ("forecast-monolayout-image-beyond-poses", ["forecast", *R, "--seq", "0", "--source", "monolayout",
                                                "--weights", "{sb}/rv.pt", "--method", "kalman-cv",
                                                "--out", "{sb}/out", "--quiet"],
     lambda sb: _images(sb, "000000.png", "000160.png"), 2, "000160.png: frame 160 is beyond", "out"),

    ("eval-track-image-beyond-poses", ["eval-track", *R, "--seq", "0", "--results", "{sb}/res"],
     lambda sb: _results(sb) or _images(sb, "000154.png"), 2, "000154.png: frame 154 is beyond", None),
    ("layout-numbered-folder-misnamed", ["layout", "--images", "{sb}/seq", "--weights", "{sb}/model.pt",
                                         "--out", "{sb}/out"],
     lambda sb: (sb / "seq").mkdir() or [shutil.copy(sb / "one/a.png", sb / "seq" / n) for n in ("000003.png", "x.png")],
     2, "x.png: not a frame number", None),
    # -- messages: one line naming the file or option and what was expected

    ("layout-images-fifo", ["layout", "--images", "{sb}/f.png", "--weights", "{sb}/model.pt", "--out", "{sb}/out"],
     lambda sb: os.mkfifo(sb / "f.png"), 2, "f.png: expected a regular image file, found a FIFO", "out"),

    ("layout-images-device", ["layout", "--images", "/dev/zero", "--weights", "{sb}/model.pt", "--out", "{sb}/out"],
     None, 2, "/dev/zero: expected a regular image file, found a character device", "out"),

    ("layout-image-fifo-in-folder", ["layout", "--images", "{sb}/seq", "--weights", "{sb}/model.pt", "--out",
                                     "{sb}/out"],
     lambda sb: (sb / "seq").mkdir() or os.mkfifo(sb / "seq/b.png"), 2, "b.png: expected a regular image file", "out"),

    ("layout-weights-nan", ["layout", "--images", "{sb}/one", "--weights", "{sb}/nan.pt", "--out", "{sb}/out"],
     lambda sb: _nan_weights(sb / "model.pt", sb / "nan.pt"), 2, "nan.pt: MonoLayout checkpoint holds non-finite "
     "weights", "out"),

    ("track-monolayout-weights-nan", ["track", *R, "--seq", "0", "--source", "monolayout", "--weights",
                                      "{sb}/nan.pt", "--out", "{sb}/out", "--quiet"],
     lambda sb: _images(sb, "000000.png") or _nan_weights(sb / "model.pt", sb / "nan.pt"), 2,
     "nan.pt: MonoLayout checkpoint holds non-finite weights", "out"),

    ("forecast-checkpoint-nan", ["forecast", *R, "--seq", "0", "--source", "labels", "--checkpoint", "{sb}/nan.pt",
                                 "--out", "{sb}/out", "--quiet"],
     lambda sb: _nan_weights(Path(__file__).resolve().parents[2] / "forecast/weights/convlstm_enet_default.pt",
                             sb / "nan.pt"), 2, "nan.pt: forecaster checkpoint holds non-finite weights", "out"),

    ("eval-layout-corrupt-npz", ["eval-layout", "--data", "{sb}/ev", "--predictions", "{sb}/pred", "--split", "all",
                                 "--kind", "vehicle"], lambda sb: _eval_layout_data(sb, b"\x93NOTNPZ" * 40), 2,
     "0000_000000.npz: not a valid .npz file", None),
    ("eval-layout-truncated-npz", ["eval-layout", "--data", "{sb}/ev", "--predictions", "{sb}/pred", "--split", "all",
                                   "--kind", "vehicle"], lambda sb: _eval_layout_data(sb, None), 2,
     "0000_000000.npz: not a valid .npz file", None),
    ("eval-track-junk-calibration", ["eval-track", *R, "--seq", "0", "--results", "{sb}/res"], _junk_calibration, 2,
     "do not start with a KEY: name", None),
    ("replay-damaged-rrd", ["replay", "{sb}/r.rrd", "--summary"], _damaged_rrd, 2, "Rerun .rrd file", None),
    # -- replay, bench, demo
    ("replay-fifo", ["replay", "{sb}/r.rrd", "--summary"], lambda sb: os.mkfifo(sb / "r.rrd"), 2,
     "r.rrd: expected a regular .rrd file, found a FIFO", None),
    ("replay-link-loop", ["replay", "{sb}/r.rrd", "--summary"], lambda sb: _loop(sb / "r.rrd"), 2,
     "r.rrd: .rrd file is a symbolic link loop", None),
    ("bench-logging-json-is-a-folder", ["bench", "logging", "--frames", "2", "--json", "{sb}/a_folder"], None, 2,
     "--json", None),
    ("bench-forecast-threads-bound", ["bench", "forecast", "--threads", "100000"], None, 2, "--threads: must be at most",
     None),
    ("bench-tracking-json-under-proc", ["bench", "tracking", *R, "--json", "/proc/bevapps-test.json"], None, 2,
     "cannot write in /proc", None),
    ("demo-out-is-a-file", ["demo", "--out", "{sb}/a_file"], None, 2, "exists and is not a folder", None),
    ("demo-threads-bound", ["demo", "--out", "{sb}/out", "--threads", "100000"], None, 2, "--threads: must be at most",
     None),
]


def assert_refuses(sb: Path, capsys, argv, setup, status: int, fragment: str, output: str | None) -> None:
    """One case: one ``bevapps CMD: error:`` line with ``fragment``, ``status``, nothing outside ``output`` changed."""
    if setup is not None:
        setup(sb)
    capsys.readouterr()
    out_path = sb / output if output else None
    before = _snapshot(sb, out_path)
    rc, err = _run([a.format(sb=sb) for a in argv]), capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == status, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"bevapps {argv[0]}") and ": error: " in lines[0], lines[0]
    assert fragment in lines[0], lines[0]
    assert _snapshot(sb, out_path) == before, "a file outside the output changed"
    assert (sb / "victim.txt").read_text() == "precious\n"


@pytest.mark.parametrize("argv, setup, status, fragment, output", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_command_refuses_in_one_line_and_touches_nothing(sb, capsys, argv, setup, status, fragment, output):
    if any("/proc/" in a for a in argv) and not LINUX:
        pytest.skip("needs /proc")
    if "cuda" in argv and CUDA:
        pytest.skip("this machine has CUDA")
    assert_refuses(sb, capsys, argv, setup, status, fragment, output)
