"""The tables of ``eval-forecast --online`` and of the demo (:mod:`bevapps.forecasting.online_eval`'s results).

:func:`format_online_report` prints the counts and one table per window subset (all,
stationary, straight, turning): every method's ADE, FDE and miss rate per horizon, the model's
ratios to the best and the named baselines (:func:`model_ratios`) and its K-mode figures
(:meth:`bevapps.forecasting.online_eval.OnlineEvalResult.mode_metrics`); :func:`online_json` the
same as JSON.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from bevapps.forecasting.online_eval import KINDS, OnlineEvalResult
from forecast.evaluation.metrics import HorizonMetrics, format_metric_table

__all__ = ["format_online_report", "model_ratios", "online_json"]


def model_ratios(table: dict[str, list[HorizonMetrics]], model: str = "model",
                 baselines: tuple[str, ...] = ("ctrv", "cv-least-squares")) -> dict[str, Any]:
    """The model's ADE and FDE per horizon divided by baselines'.

    Args:
        table: ``{method: [HorizonMetrics per horizon]}`` (:meth:`OnlineEvalResult.metrics`).
        model: the model's method name; every other method is a baseline.
        baselines: baselines always reported (where in ``table``), beside the best one.

    Returns:
        ``{"best": name or None, "vs": {baseline: [{"horizon_s", "ade", "fde"} per horizon]}}``:
        ``best`` is the baseline with the lowest finite ADE at the last horizon; ratios are
        None where undefined. Empty ``vs`` without the model or baselines.
    """
    base = [k for k in table if k != model]
    if model not in table or not base:
        return {"best": None, "vs": {}}
    last = {k: table[k][-1].ade_m for k in base if np.isfinite(table[k][-1].ade_m)}
    best = min(last, key=last.get) if last else None

    def ratio(a: float, b: float) -> float | None:
        return float(a / b) if np.isfinite(a) and np.isfinite(b) and b > 0 else None

    names = ([best] if best else []) + [b for b in baselines if b in table and b != best]
    return {"best": best, "vs": {b: [{"horizon_s": m.horizon_s, "ade": ratio(m.ade_m, r.ade_m),
                                      "fde": ratio(m.fde_m, r.fde_m)} for m, r in zip(table[model], table[b])]
                                 for b in names}}


def _ratio_lines(ratios: dict[str, Any], model: str) -> list[str]:
    def num(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.3f}x"

    lines = []
    for b, rows in ratios["vs"].items():
        what = f"best baseline ({b})" if b == ratios["best"] else b
        lines.append(f"{model} / {what}: " + ", ".join(f"{r['horizon_s']:g}s ADE {num(r['ade'])} FDE "
                                                       f"{num(r['fde'])}" for r in rows))
    return lines


def format_online_report(result: OnlineEvalResult, miss_threshold_m: float = 2.0, model: str = "model") -> str:
    """The printout of ``eval-forecast --online``: counts, then one table per subset.

    Args:
        result: what :func:`evaluate_online` gave.
        miss_threshold_m: the miss threshold, metres.
        model: the model's method name (its ratios to the baselines end each table).

    Returns:
        The text, lines joined by newlines.
    """
    cfg = result.config
    no_pose = [s for s, e in result.ego_compensated.items() if not e]
    kinds = ", ".join(f"{k} {int((result.kind == k).sum())}" for k in KINDS)
    lines = [
        f"online forecasts ({result.source}, {'every frame' if cfg.every == 1 else f'every {cfg.every} frames'}) "
        f"of sequences {', '.join(result.sequences)} by "
        f"{', '.join(result.methods)} on the same tracker output; truth: labelled {'/'.join(cfg.vehicle_types)} "
        f"centres tied at frame t (optimal assignment, gate {cfg.gate_m:g} m)",
        "forecasts (untied): " + ", ".join(f"{m} {result.forecasts[m]} ({result.unmatched[m]})"
                                           for m in result.methods),
        f"windows: {result.num_windows} scored ({kinds}); dropped {result.dropped_missing} (vehicle unlabelled in "
        f"t-{cfg.history_frames - 1}..t+{cfg.future_frames}), {result.dropped_off_grid} (vehicle left the grid), "
        f"{result.dropped_not_common} (not forecast by every method)",
        "ego compensation: " + ("on (ego poses)" if not no_pose else
                                f"none for {', '.join(no_pose)} (no ego poses: every position in its own "
                                "camera frame)"),
        "run time: " + ", ".join(f"{m} {s:.1f} s" for m, s in result.seconds.items()),
    ]
    for name, idx in result.subsets().items():
        lines.append(f"\n[{name}: {len(idx)} windows]")
        if not len(idx):
            continue
        table = result.metrics(idx, miss_threshold_m)
        lines.append(format_metric_table(table, miss_threshold_m))
        lines.extend(_ratio_lines(model_ratios(table, model), model))
        lines.extend(_mode_lines(result.mode_metrics(idx, miss_threshold_m), result.config.horizons_s[-1],
                                 miss_threshold_m))
    return "\n".join(lines)


def _mode_lines(rows: dict[str, dict[str, float]], horizon_s: float, miss_threshold_m: float) -> list[str]:
    return [f"{m} K={r['k']} at {horizon_s:g}s: minADE {r['min_ade_m']:.3f} m, minFDE {r['min_fde_m']:.3f} m "
            f"({r['min_fde_m'] / r['fde_m']:.3f}x the most likely's FDE {r['fde_m']:.3f} m), miss rate "
            f"@{miss_threshold_m:g}m {r['min_miss_rate']:.3f} (most likely {r['miss_rate']:.3f}), "
            f"brier-minFDE {r['brier_min_fde_m']:.3f} m" for m, r in rows.items() if r["fde_m"] > 0]


def online_json(result: OnlineEvalResult, miss_threshold_m: float = 2.0, model: str = "model",
                **meta: Any) -> str:
    """The tables as JSON: ``{subset: {"meta": {...}, "methods": {name: [row, …]}, "ratios": {...},
    "modes": {name: {...}}}}`` (``modes``: :meth:`OnlineEvalResult.mode_metrics`).

    Args:
        result: what :func:`evaluate_online` gave.
        miss_threshold_m: the miss threshold, metres.
        model: the model's method name.
        meta: more JSON-serialisable facts for every subset's ``"meta"`` (root, preset, …).

    Returns:
        The JSON text, indented, ending in a newline (an empty subset has no rows).
    """
    common = {**meta, "source": result.source, "sequences": list(result.sequences), "methods": list(result.methods),
              "gate_m": result.config.gate_m, "miss_threshold_m": miss_threshold_m,
              "scored_windows": result.num_windows, "forecasts": result.forecasts, "unmatched": result.unmatched,
              "dropped_missing": result.dropped_missing, "dropped_off_grid": result.dropped_off_grid,
              "dropped_not_common": result.dropped_not_common, "ego_compensated": result.ego_compensated}
    out = {}
    for name, idx in result.subsets().items():
        table = result.metrics(idx, miss_threshold_m) if len(idx) else {}
        out[name] = {"meta": {**common, "windows": int(len(idx))},
                     "methods": {k: [r.to_dict() for r in v] for k, v in table.items()},
                     "ratios": model_ratios(table, model),
                     "modes": result.mode_metrics(idx, miss_threshold_m) if len(idx) else {}}
    return json.dumps(out, indent=2) + "\n"
