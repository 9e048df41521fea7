"""How much can a kinematics-only correction over CTRV gain? (A yardstick for the forecaster.)

A ridge regression from the 10 observed centres (relative to the last one, in the heading
frame of the CTRV fit) to the 30 future deviations from the ``ctrv`` baseline, fitted on
the training windows of real KITTI (stride 2) and of a ``bevapps synth`` training root
(stride 4), scored on the validation windows (stride 10) of both, all and turning windows.
Positions only: no layout, no other vehicles.

    python benchmarks/forecast_ctrv_ridge.py --kitti-root ../shared/data/kitti_tracking \\
        --synth-train data_i16/synth_train --synth-val data_i16/synth_val
"""

from __future__ import annotations

import argparse

import numpy as np

from bevapps.forecasting.data import make_windows
from bevapps.kitti import KittiTracking
from forecast import AdapterConfig, WindowConfig
from forecast.baselines import constant_turn_rate, constant_velocity, fit_constant_turn_rate
from forecast.evaluation.metrics import turning_windows


def positions(root: str, seqs: list[str] | None, stride: int) -> tuple[np.ndarray, np.ndarray]:
    ds = KittiTracking(root)
    w = make_windows(ds, seqs or ds.sequences(), AdapterConfig(), WindowConfig(stride_frames=stride))
    samples = [w[i] for i in range(len(w))]
    return (np.array([s.history_xz_m for s in samples], float), np.array([s.future_xz_m for s in samples], float))


def heading_frame(past: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    _, v, _ = fit_constant_turn_rate(past)
    speed = np.linalg.norm(v, axis=1, keepdims=True)
    e1 = np.where(speed > 0.05, v / np.maximum(speed, 1e-9), np.array([[0.0, 1.0]]))
    return e1, np.stack([e1[:, 1], -e1[:, 0]], 1)


def features(past: np.ndarray) -> np.ndarray:
    e1, e2 = heading_frame(past)
    rel = past - past[:, -1:]
    f = np.concatenate([(rel * e1[:, None]).sum(-1), (rel * e2[:, None]).sum(-1)], 1)
    return np.c_[f, np.ones(len(f))]


def fit(past: np.ndarray, future: np.ndarray, ridge: float) -> np.ndarray:
    e1, e2 = heading_frame(past)
    r = future - constant_turn_rate(past, future.shape[1])
    y = np.concatenate([(r * e1[:, None]).sum(-1), (r * e2[:, None]).sum(-1)], 1)
    x = features(past)
    return np.linalg.solve(x.T @ x + ridge * np.eye(x.shape[1]), x.T @ y)


def predict(w: np.ndarray, past: np.ndarray, steps: int) -> np.ndarray:
    e1, e2 = heading_frame(past)
    out = features(past) @ w
    return constant_turn_rate(past, steps) + out[:, :steps, None] * e1[:, None] + out[:, steps:, None] * e2[:, None]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--kitti-root", required=True)
    p.add_argument("--synth-train", required=True)
    p.add_argument("--synth-val", required=True)
    p.add_argument("--train", default="0002,0003,0004,0007,0008")
    p.add_argument("--val", default="0001,0010")
    a = p.parse_args()
    real_tr = positions(a.kitti_root, a.train.split(","), 2)
    syn_tr = positions(a.synth_train, None, 4)
    vals = {"real val": positions(a.kitti_root, a.val.split(","), 10), "synth val": positions(a.synth_val, None, 10)}
    h, f = np.concatenate([real_tr[0], syn_tr[0]]), np.concatenate([real_tr[1], syn_tr[1]])
    print(f"training windows: real {len(real_tr[0])}, synthetic {len(syn_tr[0])}; ADE / FDE at 3 s, m")
    for lam in (1.0, 10.0, 100.0, 1000.0):
        w = fit(h, f, lam)
        parts = []
        for name, (hv, fv) in vals.items():
            tw = turning_windows(hv, fv)
            res = {}
            for m, pr in (("ridge", predict(w, hv, 30)), ("ctrv", constant_turn_rate(hv, 30)),
                          ("cv-last", constant_velocity(hv, 30))):
                e = np.linalg.norm(pr - fv, axis=-1)
                res[m] = (e.mean(), e[:, -1].mean(), e[tw].mean() if tw.any() else np.nan)
            parts.append(f"{name}: " + ", ".join(f"{m} {v[0]:.3f}/{v[1]:.3f} (turning {v[2]:.3f})"
                                                 for m, v in res.items()))
        print(f"ridge {lam:g}: " + "; ".join(parts))


if __name__ == "__main__":
    main()
