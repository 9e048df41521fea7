"""Interrupts, re-runs and two runs at once (issue 27, items 1 and 2; docs/conventions.md,
"Interrupts, re-runs and two runs at once").

Each interrupt row runs a real ``bevapps`` process over the outputs of an earlier run, waits (polling,
with a timeout) until the run is writing its new outputs (a staged file, a ``.partial`` replay or a
synth build folder holds data), stops it there with SIGSTOP, sends SIGINT or SIGTERM, lets it go on,
and asserts the exit status (130 / 143), one line on stderr, and that the output tree is byte for
byte what the earlier run left: no new file, no temporary, no lock. The concurrency rows hold a run
stopped while it writes and start a second one on the same output: it exits 2 with one line naming
the output and its lock, and the first run still completes.
"""

from __future__ import annotations

import glob
import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bevapps.cli import main
from bevcore.files import lock_path, output_lock
from bevapps.kitti import sample_root
from bevcore.errors import BevappsError
from tests.bevapps.test_forecast_residual_cli import tiny_config, tiny_root

POLL_TIMEOUT_S = 120.0
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143}
WORD = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated"}


def tree(root: Path) -> dict[str, str]:
    """Every entry under ``root`` (hidden ones included): file → sha256, folder → "dir"."""
    out = {}
    for folder, dirs, files in os.walk(root):
        for d in dirs:
            out[os.path.relpath(os.path.join(folder, d), root)] = "dir"
        for f in files:
            p = os.path.join(folder, f)
            out[os.path.relpath(p, root)] = hashlib.sha256(Path(p).read_bytes()).hexdigest()
    return out


def _default_signals() -> None:
    """In the child before it starts: SIGINT as a terminal gives it. A shell that runs the suite in
    the background (``pytest &`` in a script, as CI may) hands its children SIGINT ignored, and
    Python then keeps it ignored: the runs would never see the interrupt under test."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def bevapps(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "bevapps", *args], env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_signals)


def run_ok(*args: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "bevapps", *args], env=ENV, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def wait_for(proc: subprocess.Popen, pattern: str, min_bytes: int = 1) -> str:
    """Poll until a file matching the glob ``pattern`` holds ``min_bytes``; then stop ``proc`` there."""
    deadline = time.monotonic() + POLL_TIMEOUT_S
    while time.monotonic() < deadline:
        for hit in glob.glob(pattern, recursive=True):
            try:
                if os.path.isfile(hit) and os.path.getsize(hit) >= min_bytes:
                    proc.send_signal(signal.SIGSTOP)  # frozen while it writes: no race with its end
                    return hit
            except OSError:
                continue
        if proc.poll() is not None:
            pytest.fail(f"the run ended (status {proc.returncode}) before {pattern} appeared: {proc.stderr.read()}")
        time.sleep(0.005)
    proc.kill()
    pytest.fail(f"{pattern} did not appear within {POLL_TIMEOUT_S} s")


def stopped_while_writing(proc: subprocess.Popen, pattern: str) -> bool:
    """:func:`wait_for` the file, then make sure the run was stopped before it published it.

    True: ``proc`` is stopped and the file is still where the run is writing. False: the run got past
    that point between the poll and the stop (a fast run on a busy machine); it is then let finish,
    and the caller tries again on fresh outputs, so that no row hinges on the machine's timing.
    """
    hit = wait_for(proc, pattern)
    if os.path.exists(hit):
        return True
    proc.send_signal(signal.SIGCONT)
    proc.communicate(timeout=POLL_TIMEOUT_S)
    return False


ATTEMPTS = 5  # fresh tries of a row whose run got past the point to stop at (stopped_while_writing)


def interrupt(proc: subprocess.Popen, sig: signal.Signals) -> tuple[int, str]:
    proc.send_signal(sig)
    proc.send_signal(signal.SIGCONT)
    _, err = proc.communicate(timeout=POLL_TIMEOUT_S)
    return proc.returncode, err


# (id, earlier run's arguments, new run's arguments, what shows the new run is writing) — OUT is the
# output root of the case, every output lies in it
CASES = [
    ("track-out", ["track", "--quiet", "--out", "OUT/t"], ["track", "--quiet", "--out", "OUT/t", "--preset", "paper"],
     "OUT/t/.bevapps-staging-*/0000.txt"),
    ("track-rrd", ["track", "--quiet", "--out", "OUT/t", "--rrd", "OUT/r.rrd"],
     ["track", "--quiet", "--out", "OUT/t", "--rrd", "OUT/r.rrd", "--preset", "paper"], "OUT/.r.rrd.*.partial"),
    ("forecast-rrd", ["forecast", "--quiet", "--source", "labels", "--method", "constant-velocity", "--out", "OUT/f",
                      "--rrd", "OUT/f.rrd"],
     ["forecast", "--quiet", "--source", "labels", "--method", "cv-least-squares", "--out", "OUT/f",
      "--rrd", "OUT/f.rrd"], "OUT/f/.bevapps-staging-*/0000.jsonl"),
    ("rasterise-per-frame", ["rasterise", "--per-frame", "--out", "OUT/g"],
     ["rasterise", "--per-frame", "--grid-size", "256", "--out", "OUT/g"], "OUT/g/.bevapps-staging-*/0000/*.npz"),
    ("synth", ["synth", "--out", "OUT/ds", "--scenes", "2", "--frames", "4", "--no-progress"],
     ["synth", "--out", "OUT/ds", "--scenes", "2", "--frames", "4", "--seed", "1", "--no-progress"],
     "OUT/.ds.synth-*/image_02/0000/000001.png"),
]


def _sub(args: list[str], out: Path) -> list[str]:
    return [a.replace("OUT", str(out)) for a in args]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("earlier, new, writing", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_an_interrupted_rerun_keeps_the_earlier_outputs_whole(tmp_path, earlier, new, writing, sig):
    for attempt in range(ATTEMPTS):
        out = tmp_path / f"out{attempt}"
        out.mkdir()
        run_ok(*_sub(earlier, out))
        before = tree(out)
        proc = bevapps(*_sub(new, out))
        if stopped_while_writing(proc, _sub([writing], out)[0]):
            break
    else:
        pytest.fail(f"the run got past {writing} before it could be stopped, {ATTEMPTS} times")
    status, err = interrupt(proc, sig)
    assert status == EXIT[sig], err
    lines = err.strip().splitlines()
    assert lines and lines[-1].endswith(WORD[sig] + (" (SIGTERM)" if sig == signal.SIGTERM else "")), err
    assert "Traceback" not in err
    assert tree(out) == before  # byte-identical, no temporary, no lock left


def test_an_interrupted_cache_forecast_keeps_the_earlier_cache_and_its_manifest(tmp_path):
    kitti = tiny_root(tmp_path / "kitti", ["0000", "0001", "0002", "0003"])
    config = str(tiny_config(tmp_path / "tiny.toml"))
    cache = tmp_path / "cache"
    args = ["cache-forecast", "--kitti-root", str(kitti), "--config", config, "--test-seq", "0003",
            "--out", str(cache)]
    run_ok(*args)
    before = tree(cache)
    assert "manifest.json" in before
    # The same arguments, so a run that got past the point before it stopped (stopped_while_writing)
    # leaves the same cache, and tries again. The SIGINT reaches a run that is reading the next
    # split's label files: it was lost now and then while numpy cast their text to numbers (numpy
    # drops an exception raised by a signal handler during that cast; bevapps.kitti.parsing now
    # holds signals back over it), so every try that is stopped must end interrupted.
    for _ in range(ATTEMPTS):
        proc = bevapps(*args)
        if stopped_while_writing(proc, str(cache / ".bevapps-staging-*" / "real_train.pt")):
            break
        assert tree(cache) == before
    else:
        pytest.fail(f"cache-forecast got past real_train.pt before it could be stopped, {ATTEMPTS} times")
    status, err = interrupt(proc, signal.SIGINT)
    assert status == 130, err
    assert err.strip().splitlines()[-1] == "bevapps cache-forecast: interrupted", err
    assert tree(cache) == before


# -- demo: its whole output folder is staged ----------------------------------------------------------


def demo_root(root: Path, frames: int) -> Path:
    """A KITTI root whose one sequence 0000 is the bundled one's first ``frames`` frames, with its
    detections (a demo run of a few seconds)."""
    sample = sample_root()
    for sub, sep in (("label_02", None), ("detections/pointrcnn_Car", ",")):
        lines = (sample / sub / "0000.txt").read_text().splitlines()
        (root / sub).mkdir(parents=True)
        (root / sub / "0000.txt").write_text("".join(f"{ln}\n" for ln in lines if int(ln.split(sep)[0]) < frames))
    (root / "ego_pose_orbslam3").mkdir()
    poses = (sample / "ego_pose_orbslam3" / "0000.txt").read_text().splitlines()[:frames]
    (root / "ego_pose_orbslam3" / "0000.txt").write_text("".join(f"{ln}\n" for ln in poses))
    (root / "calib").mkdir()
    shutil.copy(sample / "calib" / "0000.txt", root / "calib" / "0000.txt")
    return root


@pytest.fixture(scope="module")
def earlier_demo(tmp_path_factory) -> Path:
    """``base/d``: a complete demo run (replay included) on 60 frames; ``base/k45``: the root of
    the runs over it, 45 frames (other outputs)."""
    base = tmp_path_factory.mktemp("demo")
    run_ok("demo", "--no-camera", "--kitti-root", str(demo_root(base / "k60", 60)), "--out", str(base / "d"))
    demo_root(base / "k45", 45)
    return base


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("writing", ["tracks/labels/0000.txt", "forecasts/0000.jsonl"], ids=["tracking", "forecasting"])
def test_an_interrupted_demo_keeps_the_earlier_folder_whole(earlier_demo, tmp_path, writing, sig):
    for attempt in range(ATTEMPTS):
        out = tmp_path / f"d{attempt}"
        shutil.copytree(earlier_demo / "d", out)
        before = tree(out)
        proc = bevapps("demo", "--no-camera", "--kitti-root", str(earlier_demo / "k45"), "--out", str(out))
        if stopped_while_writing(proc, str(out / ".bevapps-staging-*" / writing)):
            break
    else:
        pytest.fail(f"the demo got past {writing} before it could be stopped, {ATTEMPTS} times")
    status, err = interrupt(proc, sig)
    assert status == EXIT[sig], err
    lines = err.strip().splitlines()
    assert lines and lines[-1] == "bevapps demo: " + WORD[sig] + (" (SIGTERM)" if sig == signal.SIGTERM else ""), err
    assert "Traceback" not in err
    assert tree(out) == before and not lock_path(out).exists()  # byte-identical, no temporary, no lock


def test_a_demo_rerun_replaces_its_folders_whole_and_keeps_other_files(earlier_demo, tmp_path, capsys):
    out, root = tmp_path / "d", str(earlier_demo / "k45")
    shutil.copytree(earlier_demo / "d", out)
    (out / "tracks" / "labels" / "notes.txt").write_text("mine\n")  # inside a folder the demo replaces
    (out / "notes.txt").write_text("mine too\n")  # beside its outputs
    before = tree(out)
    capsys.readouterr()
    assert main(["demo", "--no-camera", "--kitti-root", root, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{out}/tracks/labels/notes.txt: not a file this command writes" in err[0], err
    assert tree(out) == before
    (out / "tracks" / "labels" / "notes.txt").unlink()
    before = tree(out)
    short = str(demo_root(tmp_path / "k30", 30))  # fails after tracking: too short for a forecasting window
    assert main(["demo", "--no-camera", "--kitti-root", short, "--out", str(out)]) == 2
    assert "no forecasting windows" in capsys.readouterr().err and tree(out) == before
    (out / "tracks" / "labels" / "0006.txt").write_text("")  # an earlier run's sequence: replaced with the folder
    assert main(["demo", "--no-camera", "--kitti-root", root, "--out", str(out)]) == 0
    after = tree(out)
    assert after["notes.txt"] == before["notes.txt"] and "tracks/labels/0006.txt" not in after
    assert sorted(os.listdir(out)) == ["demo.rrd", "forecast_metrics.json", "forecasts", "notes.txt", "raster",
                                       "tracks"]
    assert all(after[k] != before[k] for k in ("demo.rrd", "raster/labels/0000.npz", "forecasts/0000.jsonl"))


# -- two runs at once --------------------------------------------------------------------------------


@pytest.mark.parametrize("first, second, writing, lock", [
    (["track", "--quiet", "--out", "OUT/t"], ["track", "--quiet", "--out", "OUT/t"],
     "OUT/t/.bevapps-staging-*/0000.txt", "OUT/.t.lock"),
    (["track", "--quiet", "--out", "OUT/t", "--rrd", "OUT/r.rrd"], ["track", "--quiet", "--out", "OUT/u", "--rrd",
                                                                    "OUT/r.rrd"],
     "OUT/.r.rrd.*.partial", "OUT/.r.rrd.lock"),
    (["rasterise", "--out", "OUT/g"], ["rasterise", "--out", "OUT/g/"], "OUT/g/.bevapps-staging-*/0000.npz",
     "OUT/.g.lock"),
    (["synth", "--out", "OUT/ds", "--scenes", "2", "--frames", "4", "--no-progress"],
     ["synth", "--out", "OUT/ds", "--scenes", "1", "--frames", "2", "--no-progress"],
     "OUT/.ds.synth-*/image_02/0000/000001.png", "OUT/.ds.lock"),
], ids=["track-out", "rrd", "rasterise", "synth"])
def test_a_second_run_on_the_same_output_is_refused(tmp_path, first, second, writing, lock):
    for attempt in range(ATTEMPTS):
        out = tmp_path / f"out{attempt}"
        out.mkdir()
        proc = bevapps(*_sub(first, out))
        if stopped_while_writing(proc, _sub([writing], out)[0]):
            break
    else:
        pytest.fail(f"the first run got past {writing} before it could be stopped, {ATTEMPTS} times")
    try:
        lock_file = Path(_sub([lock], out)[0])
        assert lock_file.read_text().strip() == str(proc.pid)
        again = subprocess.run([sys.executable, "-m", "bevapps", *_sub(second, out)], env=ENV, capture_output=True,
                               text=True, timeout=POLL_TIMEOUT_S)
        assert again.returncode == 2, again.stderr
        lines = again.stderr.strip().splitlines()
        assert len(lines) == 1 and ": error: " in lines[0], again.stderr
        assert f"pid {proc.pid}" in lines[0] and str(lock_file) in lines[0], lines[0]
    finally:
        proc.send_signal(signal.SIGCONT)
    _, err = proc.communicate(timeout=POLL_TIMEOUT_S)
    assert proc.returncode == 0, err  # the first run is unharmed and completes
    assert not lock_file.exists()


def test_a_stale_lock_is_taken_over_and_a_live_one_refused(tmp_path):
    out = tmp_path / "t"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock_path(out).write_text(f"{dead.pid}\n")  # a run killed outright left it
    assert main(["track", "--quiet", "--seq", "0000", "--out", str(out)]) == 0
    assert (out / "0000.txt").is_file() and not lock_path(out).exists()
    with output_lock(out, "--out"):  # this process holds it
        with pytest.raises(BevappsError, match=rf"--out {re.escape(str(out / '..' / 't'))}: another bevapps run "
                                               rf"\(pid {os.getpid()}\) is writing it \(lock {re.escape(str(lock_path(out)))}"):
            with output_lock(out / ".." / "t", "--out"):
                pass
    assert not lock_path(out).exists()


def test_a_rerun_never_deletes_a_file_it_did_not_write(tmp_path, capsys):
    ds, grids = tmp_path / "ds", tmp_path / "g"
    assert main(["synth", "--out", str(ds), "--scenes", "1", "--frames", "2", "--no-progress"]) == 0
    (ds / "label_02" / "notes.txt").write_text("mine\n")
    assert main(["rasterise", "--per-frame", "--seq", "0000", "--out", str(grids)]) == 0
    (grids / "0000" / "notes.txt").write_text("mine\n")
    before = tree(tmp_path)
    capsys.readouterr()
    assert main(["synth", "--out", str(ds), "--scenes", "1", "--frames", "2", "--no-progress"]) == 2
    assert main(["rasterise", "--per-frame", "--seq", "0000", "--out", str(grids)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "label_02/notes.txt" in err[0] and "0000/notes.txt" in err[1], err
    assert tree(tmp_path) == before


def test_a_rerun_replaces_the_earlier_outputs_as_a_whole(tmp_path):
    grids = tmp_path / "g"
    assert main(["rasterise", "--per-frame", "--seq", "0000", "--out", str(grids), "--grid-size", "64"]) == 0
    (grids / "0000" / "999999.npz").write_bytes((grids / "0000" / "000000.npz").read_bytes())  # an earlier frame
    assert main(["rasterise", "--per-frame", "--seq", "0000", "--out", str(grids)]) == 0
    import numpy as np

    names = sorted(os.listdir(grids / "0000"))
    assert "999999.npz" not in names and len(names) == 154
    assert {np.load(grids / "0000" / n)["vehicle"].shape[-1] for n in names[:: 30]} == {128}
    assert sorted(os.listdir(grids)) == ["0000"]
