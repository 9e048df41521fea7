"""Fit the forecaster's error head (:class:`forecast.evaluation.modes.ModeSpread`) on validation windows.

Runs the online path (``bevapps eval-forecast --online labels``: the default tracker on
rasterised labels, the packaged model at every frame) on validation roots only, pools the
scored windows, fits the head's along- and cross-track spreads on the most likely future's
errors at 3 s (:func:`forecast.evaluation.modes.fit_mode_spread`) and prints them with the K-mode figures
of the fitted head on the same windows (an in-sample check; the test figures come from
``eval-forecast --online`` on roots never used here).

    python benchmarks/fit_forecast_modes.py \\
        --root ../shared/data/kitti_tracking:0001,0010 --root val_default --root val_turn

(``val_default``: ``bevapps synth --scenes 3 --frames 300 --seed 4100 --no-images``;
``val_turn``: the same with ``--seed 4200 --config configs/synth_forecast.toml``.)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from bevapps.forecasting.online_eval import evaluate_online
from bevapps.forecasting.forecasters import make_forecaster
from bevapps.kitti import KittiTracking
from forecast.evaluation.modes import ModeSpread, fit_mode_spread, mode_errors, trajectory_modes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", action="append", required=True,
                    help="validation KITTI tracking root, optionally ROOT:SEQ,SEQ (default: every sequence)")
    ap.add_argument("--json", help="write the fitted head here")
    ap.add_argument("--windows", help="an .npz of the pooled windows: read if it exists (no runs), else written")
    args = ap.parse_args()
    if args.windows and Path(args.windows).exists():
        with np.load(args.windows) as z:
            fit_and_report(z["top"], z["centre"], z["truth"], args.json)
        return
    model = make_forecaster("model")
    tops, centres, truths = [], [], []
    for spec in args.root:
        root, _, seqs = spec.partition(":")
        ds = KittiTracking(root)
        r = evaluate_online(ds, seqs.split(",") if seqs else ds.sequences(), "labels", {"model": model},
                            progress=True)
        print(f"{spec}: {r.num_windows} windows")
        tops.append(r.predictions_xz_m["model"])
        centres.append(r.centres_xz_m["model"])
        truths.append(r.gt_future_xz_m)
    top, centre, truth = (np.concatenate(a) for a in (tops, centres, truths))
    if args.windows:
        np.savez_compressed(args.windows, top=top, centre=centre, truth=truth)
    fit_and_report(top, centre, truth, args.json)


def fit_and_report(top: np.ndarray, centre: np.ndarray, truth: np.ndarray, json_path: str | None) -> None:
    spread = fit_mode_spread(top, centre, truth)
    print(f"fitted on {len(top)} windows: {spread}")
    for name, head in (("packaged default", ModeSpread()), ("fitted", spread)):
        m = trajectory_modes(top, centre, head)
        e = mode_errors(m.trajectories_xz_m, m.probabilities, truth)
        fde = np.linalg.norm(top[:, -1] - truth[:, -1], axis=-1)
        print(f"{name}: FDE {fde.mean():.3f} m, minFDE{head.k} {e['min_fde_m'].mean():.3f} m "
              f"({e['min_fde_m'].mean() / fde.mean():.3f}x), miss rate {(fde > 2).mean():.3f} -> "
              f"{(e['min_fde_m'] > 2).mean():.3f}, brier-minFDE "
              f"{(e['min_fde_m'] + (1 - e['p_best']) ** 2).mean():.3f} m")
    if json_path:
        with open(json_path, "w") as f:
            json.dump({"along_m": spread.along_m, "across_m": spread.across_m, "windows": len(top)}, f, indent=2)


if __name__ == "__main__":
    main()
