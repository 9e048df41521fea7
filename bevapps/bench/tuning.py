"""Leave-one-sequence-out cross-validation of the tracker's main constants (``bevapps bench tuning``).

The protocol of docs/tracking.md (*Tuning protocol*): a grid of settings of the constants of
:data:`CV_CONSTANTS`, each at 0.75, 1 and 1.25 times the base preset's value (see
:func:`setting_grid`), is run on every sequence of one source; for each held-out sequence, the setting
with the best MOTA (then IDF1, then the base setting) on the other sequences, pooled, is
chosen and scored on the held-out one. Every sequence is rasterised once and the tracker runs
in this process; the scores come from :func:`bevapps.evaluation.accumulate_sequence` (the
``eval-track`` path, HOTA included) for the ``Car`` class **the devkit's way**: only
predictions typed ``Car`` are scored (a car typed ``Van`` is a miss). The sensitivity table is
the same grid read one constant at a time (the others at the base value), over all sequences.

A second grid, :data:`RULE_CONSTANTS` (:func:`rules_grid`), runs the same protocol over the
detections rules of the last tuning round — birth (``sigma_high``), confirmation (``min_hits``)
and the final confirmation of offline tracks — each at its values before that round
(:data:`BEFORE_LAST_ROUND`) as well as at the base value (±25 % where it is a number).
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import motmetrics as mm
import numpy as np

from bevapps.evaluation import accumulate_sequence
from bevapps.kitti import KittiObjects
from bevapps.sequence_source import SequenceSource
from bevapps.sources import rasterise_sequence, score_to_occupancy
from bevapps.tracking_run import RUN_PRESETS, TrackRunConfig, track_raster, tracks_to_kitti
from bevcore.errors import BevappsError
from layout.grid import BevGrid
from tracking.hota import HotaCounts, combine_counts

__all__ = [
    "BEFORE_LAST_ROUND",
    "CV_CONSTANTS",
    "GRIDS",
    "RULE_CONSTANTS",
    "SCALES",
    "FoldRow",
    "SeqScore",
    "apply_setting",
    "format_folds",
    "format_sensitivity",
    "format_summary",
    "leave_one_out",
    "pooled",
    "rules_grid",
    "score_results",
    "score_settings",
    "sensitivity",
    "setting_grid",
]

#: The constants cross-validated (fields of :class:`tracking.TrackerConfig`); ``sigma_h``
#: also sets ``sigma_high`` (the default preset ties them: a blob that can confirm a track can
#: start one).
CV_CONSTANTS: tuple[str, ...] = ("sigma_h", "min_hits", "max_age")
#: Each constant's values, as multiples of the base preset's value (±25 %).
SCALES: tuple[float, ...] = (0.75, 1.0, 1.25)
#: The detections rules of the last tuning round (commit "default preset: low-score blobs only
#: extend tracks …"): ``sigma_high`` (birth: only blobs scoring this start tracks, the others
#: only extend them in a second pass; 0 = one pass, every blob may start a track), ``min_hits``
#: (confirmation) and ``final_confirmation`` (a :class:`~bevapps.tracking_run.TrackRunConfig`
#: field: a written track's mean score over its whole life must still reach ``sigma_h``).
RULE_CONSTANTS: tuple[str, ...] = ("sigma_high", "min_hits", "final_confirmation")
#: Their values before that round.
BEFORE_LAST_ROUND: dict[str, object] = {"sigma_high": 0.0, "min_hits": 2, "final_confirmation": False}
_MM_METRICS = ["num_false_positives", "num_misses", "num_switches", "num_objects", "idtp", "idfp", "idfn"]


@dataclass(frozen=True)
class SeqScore:
    """One sequence's counts: MOTA's (fp, fn, idsw, gt), IDF1's (idtp, idfp, idfn) and HOTA's
    (:class:`~tracking.hota.HotaCounts`, or None where not computed); they add up over sequences."""

    fp: int
    fn: int
    idsw: int
    gt: int
    idtp: int
    idfp: int
    idfn: int
    hota: HotaCounts | None = None


def pooled(scores: list[SeqScore]) -> dict[str, float]:
    """MOTA, IDF1 and HOTA of sequences together (their counts summed, as the devkit and TrackEval do).

    Args:
        scores: the sequences' :class:`SeqScore` (at least one).

    Returns:
        ``{"MOTA", "IDF1", "HOTA", "FP", "FN", "IDSW"}``; HOTA is NaN when a score lacks HOTA counts.
    """
    s = {f: sum(getattr(x, f) for x in scores) for f in ("fp", "fn", "idsw", "gt", "idtp", "idfp", "idfn")}
    mota = 1.0 - (s["fp"] + s["fn"] + s["idsw"]) / s["gt"] if s["gt"] else float("nan")
    den = 2 * s["idtp"] + s["idfp"] + s["idfn"]
    hota = (combine_counts([x.hota for x in scores]).result().as_row()["HOTA"]
            if all(x.hota is not None for x in scores) else float("nan"))
    return {"MOTA": mota, "IDF1": 2 * s["idtp"] / den if den else float("nan"), "HOTA": float(hota),
            "FP": s["fp"], "FN": s["fn"], "IDSW": s["idsw"]}


def _scaled(name: str, value, scale: float, base: TrackRunConfig):
    """``value`` × ``scale``; ``sigma_h`` is scaled as the raw detector score it stands for."""
    if scale == 1.0:
        return value
    if isinstance(value, int):
        return max(int(round(value * scale)), 1 if name == "min_hits" else 0)
    if name == "sigma_h" and 0.5 < value < 1.0:  # occupancy 0.5 + 0.5 sigmoid((s - centre) / scale)
        raw = base.raster.score_centre + base.raster.score_scale * np.log((2 * value - 1) / (2 - 2 * value))
        return round(float(score_to_occupancy(np.array([raw * scale]), base.raster)[0]), 4)
    return round(value * scale, 4)


def setting_grid(base: TrackRunConfig, constants: tuple[str, ...] = CV_CONSTANTS,
                 scales: tuple[float, ...] = SCALES) -> tuple[list[tuple], tuple]:
    """Every combination of the constants at ``scales`` times their base value.

    ``int`` constants are rounded (``min_hits`` at least 1); ``sigma_h``, an occupancy that
    stands for a raw detector score (0.797: PointRCNN's 4), is scaled as that score
    (:func:`bevapps.sources.score_to_occupancy` of 3 and 5 at ±25 %).

    Args:
        base: the run configuration whose tracker holds the base values.
        constants: tracker fields.
        scales: multiples of the base value.

    Returns:
        ``(settings, base_setting)``: tuples of values in ``constants``' order, and the base's.
    """
    values = []
    for name in constants:
        v = getattr(base.tracker, name)
        values.append(list(dict.fromkeys(_scaled(name, v, s, base) for s in scales)))
    return list(itertools.product(*values)), tuple(getattr(base.tracker, n) for n in constants)


def rules_grid(base: TrackRunConfig) -> tuple[list[tuple], tuple]:
    """The grid of :data:`RULE_CONSTANTS`: each at its :data:`BEFORE_LAST_ROUND` value and at its
    base value, a number also at ±25 % (``sigma_high`` as the raw detector score, like
    ``sigma_h`` in :func:`setting_grid`), a flag at both values.

    Args:
        base: the run configuration whose tracker (and ``final_confirmation``) hold the base values.

    Returns:
        ``(settings, base_setting)`` in :data:`RULE_CONSTANTS`' order (values ascending).
    """
    values = []
    for name in RULE_CONSTANTS:
        v = getattr(base, name) if name == "final_confirmation" else getattr(base.tracker, name)
        if isinstance(v, bool):
            vals = [False, True]
        else:
            vals = [_scaled("sigma_h" if name == "sigma_high" else name, v, s, base) for s in SCALES]
        values.append(sorted(set(vals) | {BEFORE_LAST_ROUND[name]}))
    base_setting = tuple(getattr(base, n) if n == "final_confirmation" else getattr(base.tracker, n)
                         for n in RULE_CONSTANTS)
    return list(itertools.product(*values)), base_setting


#: The grids ``bench tuning --constants`` runs: name → (constants, grid function).
GRIDS = {"main": (CV_CONSTANTS, setting_grid), "rules": (RULE_CONSTANTS, rules_grid)}


def apply_setting(base: TrackRunConfig, setting: tuple, constants: tuple[str, ...] = CV_CONSTANTS) -> TrackRunConfig:
    """``base`` with ``constants`` set to ``setting``: fields of :class:`TrackRunConfig` (such as
    ``final_confirmation``) on the run, the others on its tracker; ``sigma_h`` sets ``sigma_high``
    too where the base ties them and ``sigma_high`` is not one of the constants.

    Args:
        base: the run configuration.
        setting: one value per constant.
        constants: the fields.

    Returns:
        The new (validated) :class:`TrackRunConfig`.
    """
    run_fields = {f.name for f in dataclasses.fields(TrackRunConfig)}
    changes = {k: v for k, v in zip(constants, setting) if k not in run_fields}
    run_changes = {k: v for k, v in zip(constants, setting) if k in run_fields}
    if "sigma_h" in changes and "sigma_high" not in changes and base.tracker.sigma_high > 0:
        changes["sigma_high"] = changes["sigma_h"]
    return dataclasses.replace(base, tracker=dataclasses.replace(base.tracker, **changes), **run_changes)


def score_results(labels: KittiObjects, results: KittiObjects, num_frames: int, calib, typed: bool = True,
                  gate_m: float = 2.0) -> SeqScore:
    """One sequence's :class:`SeqScore` for class ``Car`` (the ``eval-track`` protocol).

    Args:
        labels: the sequence's ground truth.
        results: its predictions (KITTI tracking objects).
        num_frames: the sequence's length.
        calib: its :class:`~bevapps.kitti.Calibration` (``DontCare`` regions), or None.
        typed: True: only predictions typed ``Car`` are scored (the devkit); False: every
            prediction is scored as a ``Car`` (all types).
        gate_m: the match gate, metres.

    Returns:
        The sequence's counts.
    """
    if typed:
        results = results[results.type == "Car"]
    else:
        results = dataclasses.replace(results, type=np.full(len(results), "Car", dtype="<U14"))
    acc = accumulate_sequence(labels, results, num_frames, calib, gate_m, "Car")
    row = mm.metrics.create().compute(acc.acc, metrics=_MM_METRICS, name="s").iloc[0]
    return SeqScore(*(int(row[m]) for m in _MM_METRICS), hota=acc.hota.counts())


def score_settings(dataset: SequenceSource, seqs: list[str], source: str, settings: list[tuple],
                   base: TrackRunConfig | None = None, constants: tuple[str, ...] = CV_CONSTANTS,
                   typed: bool = True) -> dict[tuple, dict[str, SeqScore]]:
    """Track every sequence with every setting (each sequence rasterised once) and score it.

    Args:
        dataset: the KITTI tracking dataset.
        seqs: sequence ids.
        source: ``"labels"`` or ``"detections"``.
        settings: value tuples for ``constants`` (see :func:`setting_grid`).
        base: the run configuration the settings change; default the ``default`` run preset.
        constants: the tracker fields the settings set.
        typed: see :func:`score_results`.

    Returns:
        ``{setting: {seq: SeqScore}}``.
    """
    base = base or RUN_PRESETS["default"]
    grid = BevGrid()
    seq_data = []
    for seq in seqs:
        raster = rasterise_sequence(dataset, seq, source, grid, base.raster)
        seq_data.append((seq, raster.vehicle, dataset.poses(seq), dataset.labels(seq), dataset.calibration(seq)))
    table: dict[tuple, dict[str, SeqScore]] = {}
    for setting in settings:
        config = apply_setting(base, setting, constants)
        table[setting] = {}
        for seq, vehicle, poses, labels, calib in seq_data:
            tracker, _, _ = track_raster(vehicle, grid, config, poses)
            table[setting][seq] = score_results(labels, tracks_to_kitti(tracker, config, poses), len(vehicle), calib,
                                                typed)
    return table


@dataclass(frozen=True)
class FoldRow:
    """One fold of :func:`leave_one_out`: the held-out sequence, the setting chosen on the others,
    its pooled MOTA there (``train_mota``), and the held-out sequence's scores with it (``held``)
    and with the base setting (``held_base``)."""

    seq: str
    setting: tuple
    train_mota: float
    held: SeqScore
    held_base: SeqScore


def leave_one_out(table: dict[tuple, dict[str, SeqScore]], base_setting: tuple) -> list[FoldRow]:
    """Leave-one-sequence-out: per held-out sequence, the setting best on all the others.

    Best = the highest pooled MOTA, then IDF1, then the base setting (so that a constant the
    scores cannot tell apart stays at its base value), then the first in ``table``'s order.

    Args:
        table: ``{setting: {seq: SeqScore}}`` with the same sequences (at least two) for every
            setting; must hold ``base_setting``.
        base_setting: the base preset's setting.

    Returns:
        One :class:`FoldRow` per sequence, in ``table``'s order.

    Raises:
        BevappsError: fewer than two sequences, settings over different sequences, or no base.
    """
    seqs = list(next(iter(table.values())))
    if len(seqs) < 2 or any(list(v) != seqs for v in table.values()) or base_setting not in table:
        raise BevappsError("leave_one_out needs every setting, the base one included, on the same >= 2 sequences")
    rows = []
    for held in seqs:
        def rank(setting, held=held):
            p = pooled([s for q, s in table[setting].items() if q != held])
            return p["MOTA"], p["IDF1"], setting == base_setting

        best = max(table, key=rank)  # max keeps the first of equals
        rows.append(FoldRow(held, best, rank(best)[0], table[best][held], table[base_setting][held]))
    return rows


def sensitivity(table: dict[tuple, dict[str, SeqScore]], base_setting: tuple,
                constants: tuple[str, ...] = CV_CONSTANTS) -> list[tuple[str, object, dict[str, float]]]:
    """Each constant alone at each of its values (the others at the base), all sequences pooled.

    Args:
        table: as for :func:`leave_one_out`.
        base_setting: the base values, in ``constants``' order.
        constants: the constants' names.

    Returns:
        ``(constant, value, pooled metrics)`` rows, the constants in order, values ascending.
    """
    rows = []
    for i, name in enumerate(constants):
        keys = sorted((k for k in table if all(k[j] == base_setting[j] for j in range(len(k)) if j != i)),
                      key=lambda k: k[i])
        rows.extend((name, k[i], pooled(list(table[k].values()))) for k in keys)
    return rows


def _fmt_setting(setting: tuple) -> str:
    return "/".join(f"{v:g}" for v in setting)


def format_folds(rows: list[FoldRow], constants: tuple[str, ...] = CV_CONSTANTS) -> str:
    """The folds as a table, with the mean over folds and the pooled held-out sequences.

    Args:
        rows: the :func:`leave_one_out` folds (at least one).
        constants: the constants' names (the setting column's header).

    Returns:
        The table, no trailing newline.
    """
    head = "/".join(constants)
    w = max(22, len(head))
    lines = [f"{'held out':>9s} {head:>{w}s} {'train MOTA':>10s} {'MOTA':>7s} {'IDF1':>7s} {'HOTA':>7s} "
             f"{'base MOTA':>9s} {'base IDF1':>9s}"]
    for r in rows:
        h, b = pooled([r.held]), pooled([r.held_base])
        lines.append(f"{r.seq:>9s} {_fmt_setting(r.setting):>{w}s} {r.train_mota:10.4f} {h['MOTA']:7.4f} "
                     f"{h['IDF1']:7.4f} {h['HOTA']:7.4f} {b['MOTA']:9.4f} {b['IDF1']:9.4f}")
    per = [pooled([r.held]) for r in rows]
    per_base = [pooled([r.held_base]) for r in rows]
    mean = {k: float(np.mean([p[k] for p in per])) for k in ("MOTA", "IDF1", "HOTA")}
    mean_b = {k: float(np.mean([p[k] for p in per_base])) for k in ("MOTA", "IDF1")}
    lines.append(f"{'mean':>9s} {'':>{w}s} {'':>10s} {mean['MOTA']:7.4f} {mean['IDF1']:7.4f} "
                 f"{mean['HOTA']:7.4f} {mean_b['MOTA']:9.4f} {mean_b['IDF1']:9.4f}")
    p, pb = pooled([r.held for r in rows]), pooled([r.held_base for r in rows])
    lines.append(f"{'pooled':>9s} {'':>{w}s} {'':>10s} {p['MOTA']:7.4f} {p['IDF1']:7.4f} {p['HOTA']:7.4f} "
                 f"{pb['MOTA']:9.4f} {pb['IDF1']:9.4f}")
    return "\n".join(lines)


def format_summary(rows: list[FoldRow]) -> str:
    """The held-out sequences' MOTA, IDF1, HOTA, FP and FN with the settings the folds chose
    (``chosen``) and with the base setting (``base``): mean over folds and pooled.

    Args:
        rows: the :func:`leave_one_out` folds (at least one).

    Returns:
        The table, no trailing newline.
    """
    lines = [f"{'held out':>14s} {'MOTA':>7s} {'IDF1':>7s} {'HOTA':>7s} {'FP':>6s} {'FN':>6s} {'IDSW':>5s}"]
    for label, pick in (("chosen", lambda r: r.held), ("base", lambda r: r.held_base)):
        per = [pooled([pick(r)]) for r in rows]
        mean = {k: float(np.mean([p[k] for p in per])) for k in ("MOTA", "IDF1", "HOTA", "FP", "FN", "IDSW")}
        p = pooled([pick(r) for r in rows])
        lines.append(f"{label + ' mean':>14s} {mean['MOTA']:7.4f} {mean['IDF1']:7.4f} {mean['HOTA']:7.4f} "
                     f"{mean['FP']:6.1f} {mean['FN']:6.1f} {mean['IDSW']:5.1f}")
        lines.append(f"{label + ' pooled':>14s} {p['MOTA']:7.4f} {p['IDF1']:7.4f} {p['HOTA']:7.4f} "
                     f"{p['FP']:6d} {p['FN']:6d} {p['IDSW']:5d}")
    return "\n".join(lines)


def format_sensitivity(rows: list[tuple[str, object, dict[str, float]]], base_setting: tuple,
                       constants: tuple[str, ...] = CV_CONSTANTS) -> str:
    """The :func:`sensitivity` rows as a table (``*`` marks the base value).

    Args:
        rows: the rows.
        base_setting: the base values, in ``constants``' order.
        constants: the constants' names.

    Returns:
        The table, no trailing newline.
    """
    base = dict(zip(constants, base_setting))
    n = max(10, *(len(c) for c in constants))
    lines = [f"{'constant':>{n}s} {'value':>8s} {'MOTA':>7s} {'IDF1':>7s} {'HOTA':>7s} {'FP':>6s} {'FN':>6s} "
             f"{'IDSW':>5s}"]
    for name, value, p in rows:
        mark = "*" if value == base[name] else " "
        lines.append(f"{name:>{n}s} {value:>7g}{mark} {p['MOTA']:7.4f} {p['IDF1']:7.4f} {p['HOTA']:7.4f} "
                     f"{p['FP']:6d} {p['FN']:6d} {p['IDSW']:5d}")
    return "\n".join(lines)
