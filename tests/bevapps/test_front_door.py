"""``bevapps``'s top-level names: each one resolves to its defining module, lazily, so that
``import bevapps`` (and the command line's entry point) imports neither numpy, torch nor rerun."""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys

import bevapps


def test_importing_bevapps_imports_no_numpy_torch_or_rerun():
    code = ("import sys, bevapps, bevapps.cli; "
            "print(sorted(m for m in ('numpy', 'torch', 'rerun') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_every_name_resolves_to_its_module_without_rerun():
    code = ("import sys, bevapps; [getattr(bevapps, n) for n in bevapps.__all__]; "
            "print('rerun' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
    for name, module in bevapps._LAZY.items():
        assert getattr(bevapps, name) is getattr(importlib.import_module(module), name), name


def test_no_name_shadows_a_submodule_and_submodules_still_import():
    submodules = {m.name for m in pkgutil.iter_modules(bevapps.__path__)}
    assert {"evaluation", "kitti", "tracking_run", "viz"} <= submodules
    assert not set(bevapps.__all__) & submodules
    from bevapps import bench, kitti

    assert bench.__name__ == "bevapps.bench" and kitti.KittiTracking is bevapps.KittiTracking


def test_the_sample_and_its_dataset():
    dataset = bevapps.KittiTracking(bevapps.sample_root())
    assert dataset.sequences() == ["0000", "0006"]
    assert isinstance(dataset, bevapps.SequenceSource)
