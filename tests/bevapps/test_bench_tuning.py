"""The tuning protocol (bevapps.bench.tuning): pooled counts, the grids (main constants and the last
round's detections rules), leave-one-out on a made-up table with a known answer, the summary and the
sensitivity rows; and the footprint thresholds' label statistics."""

from __future__ import annotations

import numpy as np
import pytest

from bevapps.bench.tuning import (BEFORE_LAST_ROUND, RULE_CONSTANTS, SeqScore, apply_setting, format_folds,
                                  format_sensitivity, format_summary, leave_one_out, pooled, rules_grid,
                                  score_settings, sensitivity, setting_grid)
from bevapps.kitti import KittiTracking, sample_root
from bevapps.tracking_run import RUN_PRESETS
from bevcore.errors import BevappsError
from tracking.classes import VEHICLE_CLASSES, FootprintClasses, thresholds_from_labels


def _score(errors: int, gt: int = 100) -> SeqScore:
    """A sequence with ``errors`` false positives out of ``gt`` objects (MOTA 1 − errors / gt)."""
    return SeqScore(fp=errors, fn=0, idsw=0, gt=gt, idtp=gt - errors, idfp=errors, idfn=errors)


def test_pooled_sums_counts_before_dividing():
    p = pooled([SeqScore(10, 5, 1, 100, 90, 10, 10), SeqScore(0, 0, 0, 300, 300, 0, 0)])
    assert p["MOTA"] == pytest.approx(1 - 16 / 400)  # not the mean of 0.84 and 1.0
    assert p["IDF1"] == pytest.approx(2 * 390 / (2 * 390 + 20))
    assert np.isnan(p["HOTA"]) and (p["FP"], p["FN"], p["IDSW"]) == (10, 5, 1)


BASE, A, B = (1.0,), (0.5,), (2.0,)  # one-constant settings


def test_leave_one_out_picks_on_the_other_sequences():
    # setting A is best on s1 and s2 and worst on s3; B is best on s3 only
    table = {
        BASE: {"s1": _score(5), "s2": _score(5), "s3": _score(5)},
        A: {"s1": _score(0), "s2": _score(1), "s3": _score(20)},
        B: {"s1": _score(9), "s2": _score(9), "s3": _score(0)},
    }
    folds = leave_one_out(table, BASE)
    assert [f.seq for f in folds] == ["s1", "s2", "s3"]
    # held out s1: on s2 + s3, a = 21 errors, b = 9, base = 10 -> b; s2: a 20, b 9, base 10 -> b;
    # s3: a 1, b 18, base 10 -> a
    assert [f.setting for f in folds] == [B, B, A]
    assert [pooled([f.held])["MOTA"] for f in folds] == pytest.approx([0.91, 0.91, 0.80])
    assert folds[0].train_mota == pytest.approx(1 - 9 / 200)
    assert [f.held_base for f in folds] == [_score(5)] * 3
    text = format_folds(folds, ("x",))
    assert "pooled" in text and "0.8733" in text  # the held-out sequences pooled: 1 - 38 / 300
    summary = format_summary(folds).splitlines()
    # chosen: 9 + 9 + 20 false positives (mean 12.7), pooled MOTA 0.8733; base: 5 each, 0.95
    assert summary[1].split() == ["chosen", "mean", "0.8733", "0.8733", "nan", "12.7", "0.0", "0.0"]
    assert summary[2].split()[:2] + summary[2].split()[-3:] == ["chosen", "pooled", "38", "0", "0"]
    assert summary[4].split()[:3] == ["base", "pooled", "0.9500"]


def test_ties_keep_the_base_setting():
    same = {"s1": _score(2), "s2": _score(2)}
    folds = leave_one_out({A: dict(same), BASE: dict(same)}, BASE)
    assert [f.setting for f in folds] == [BASE, BASE]
    with pytest.raises(BevappsError, match="same"):
        leave_one_out({BASE: {"s1": _score(0)}}, BASE)


def test_setting_grid_is_the_default_plus_minus_a_quarter():
    base = RUN_PRESETS["default"]
    settings, base_setting = setting_grid(base)
    assert base_setting == (0.797, 3, 3) and base_setting in settings and len(settings) == 27
    assert sorted({s[1] for s in settings}) == [2, 3, 4]  # 2.25 and 3.75 rounded
    # sigma_h scales the raw PointRCNN score it stands for: 3 and 5 instead of 4
    sig = sorted({s[0] for s in settings})
    assert sig[1] == 0.797 and sig[0] < 0.797 < sig[2] < 1.0
    cfg = apply_setting(base, (sig[0], 2, 4))
    assert (cfg.tracker.sigma_h, cfg.tracker.sigma_high, cfg.tracker.min_hits, cfg.tracker.max_age) == (
        sig[0], sig[0], 2, 4)
    assert cfg.tracker.distance_gate_m == base.tracker.distance_gate_m


def test_rules_grid_holds_the_values_before_the_last_round():
    base = RUN_PRESETS["default"]
    settings, base_setting = rules_grid(base)
    assert base_setting == (0.797, 3, True) and base_setting in settings
    assert tuple(BEFORE_LAST_ROUND[n] for n in RULE_CONSTANTS) == (0.0, 2, False)
    assert tuple(BEFORE_LAST_ROUND[n] for n in RULE_CONSTANTS) in settings
    # sigma_high: one pass (0) and the raw scores 3 / 4 / 5; min_hits 2 / 3 / 4; the flag both ways
    sig = sorted({s[0] for s in settings})
    assert len(sig) == 4 and sig[0] == 0.0 and sig[2] == 0.797 and sig[1] == setting_grid(base)[0][0][0]
    assert sorted({s[1] for s in settings}) == [2, 3, 4] and {s[2] for s in settings} == {False, True}
    assert len(settings) == 4 * 3 * 2
    # final_confirmation is the run's field; sigma_high is set alone (sigma_h stays)
    cfg = apply_setting(base, (0.0, 2, False), RULE_CONSTANTS)
    assert (cfg.final_confirmation, cfg.tracker.sigma_high, cfg.tracker.min_hits) == (False, 0.0, 2)
    assert cfg.tracker.sigma_h == 0.797 and cfg.tracker.max_age == base.tracker.max_age


def test_rule_settings_reach_the_written_tracks():
    # the bundled 0006 detections: without the final confirmation the same tracker writes a superset of
    # boxes, which here recovers misses and adds no false positive
    ds = KittiTracking(sample_root())
    on, off = (0.797, 3, True), (0.797, 3, False)
    table = score_settings(ds, ["0006"], "detections", [on, off], RUN_PRESETS["default"], RULE_CONSTANTS)
    assert table[off]["0006"].fn < table[on]["0006"].fn and table[off]["0006"].fp == table[on]["0006"].fp


def test_sensitivity_moves_one_constant_at_a_time():
    base = (1.0, 3)
    table = {(a, b): {"s": _score(int(10 * a) + b)} for a in (0.5, 1.0, 2.0) for b in (2, 3)}
    rows = sensitivity(table, base, ("c1", "c2"))
    assert [(n, v) for n, v, _ in rows] == [("c1", 0.5), ("c1", 1.0), ("c1", 2.0), ("c2", 2), ("c2", 3)]
    assert [p["FP"] for _, _, p in rows] == [8, 13, 23, 12, 13]
    assert "3*" in format_sensitivity(rows, base, ("c1", "c2"))


def test_default_footprint_thresholds_are_the_shared_labels_statistics(shared_root):
    # tracking.classes' defaults = thresholds_from_labels over every label_02 file of the shared data
    ds = KittiTracking(shared_root)
    labels = [ds.labels(s) for s in ds.sequences()]
    sizes = [np.concatenate([o.size_lw_m[o.type == c] for o in labels]) for c in VEHICLE_CLASSES]
    assert thresholds_from_labels(*sizes) == FootprintClasses()
