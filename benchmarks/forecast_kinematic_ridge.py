"""How far can a kinematic forecaster fitted on the training split beat constant velocity?

A yardstick for the forecaster's accuracy targets (3 s ADE and FDE ≤ 0.9 × constant
velocity on validation): a ridge regression from the 10 observed centres (relative to the
last one, in the heading frame of the 3-frame velocity) to the 30 future deviations from
constant velocity, fitted on the training sequences' windows (stride 2, as
``bevapps train-forecast``), then evaluated on the training windows (in-sample) and on the
validation sequences (stride 10). Uses only positions: no layout, no other vehicles.

    python benchmarks/forecast_kinematic_ridge.py --kitti-root ../shared/data/kitti_tracking

Prints ADE and FDE at 3 s of the ridge fits and of constant velocity (last displacement).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from bevapps.forecasting.data import load_forecast_data_config, make_windows
from bevapps.kitti import KittiTracking
from forecast.baselines import constant_velocity


def _positions(dataset: KittiTracking, seqs: list[str], stride: int,
               config: str | None) -> tuple[np.ndarray, np.ndarray]:
    adapter, windows = load_forecast_data_config(config)
    ws = make_windows(dataset, seqs, adapter, dataclasses.replace(windows, stride_frames=stride))
    samples = [ws[i] for i in range(len(ws))]
    return np.stack([s.history_xz_m for s in samples]), np.stack([s.future_xz_m for s in samples])


def _heading_frame(past: np.ndarray, k: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocity over the last k frames, unit heading e1 (forward z when nearly still), e2 ⟂ e1."""
    v = (past[:, -1] - past[:, -1 - k]) / k
    speed = np.linalg.norm(v, axis=1, keepdims=True)
    e1 = np.where(speed > 0.05, v / np.maximum(speed, 1e-9), np.array([[0.0, 1.0]]))
    e2 = np.stack([e1[:, 1], -e1[:, 0]], axis=1)
    return v, e1, e2


def _features(past: np.ndarray) -> np.ndarray:
    _, e1, e2 = _heading_frame(past)
    rel = past - past[:, -1:]
    f = np.concatenate([(rel * e1[:, None]).sum(-1), (rel * e2[:, None]).sum(-1)], axis=1)
    return np.c_[f, np.ones(len(f))]


def _cv3(past: np.ndarray, steps: int) -> np.ndarray:
    v, _, _ = _heading_frame(past)
    return past[:, -1, None] + v[:, None] * np.arange(1, steps + 1)[None, :, None]


def fit(past: np.ndarray, future: np.ndarray, ridge: float) -> np.ndarray:
    steps = future.shape[1]
    _, e1, e2 = _heading_frame(past)
    r = future - _cv3(past, steps)
    y = np.concatenate([(r * e1[:, None]).sum(-1), (r * e2[:, None]).sum(-1)], axis=1)
    x = _features(past)
    return np.linalg.solve(x.T @ x + ridge * np.eye(x.shape[1]), x.T @ y)


def predict(w: np.ndarray, past: np.ndarray, steps: int) -> np.ndarray:
    _, e1, e2 = _heading_frame(past)
    out = _features(past) @ w
    return _cv3(past, steps) + out[:, :steps, None] * e1[:, None] + out[:, steps:, None] * e2[:, None]


def _ade_fde(pred: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    e = np.linalg.norm(pred - true, axis=-1)
    return float(e.mean()), float(e[:, -1].mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--kitti-root", required=True)
    p.add_argument("--config", default="configs/forecast.toml")
    p.add_argument("--train", default="0000,0001,0002,0003,0004,0005,0006,0007")
    p.add_argument("--val", default="0008,0009,0010")
    p.add_argument("--ridge", default="1,10,100", help="regularisation strengths to report")
    a = p.parse_args()
    ds = KittiTracking(a.kitti_root)
    train = _positions(ds, a.train.split(","), 2, a.config)
    val = _positions(ds, a.val.split(","), 10, a.config)
    print(f"{len(train[0])} training windows (stride 2), {len(val[0])} validation windows (stride 10); 3 s errors, m")
    print(f"{'method':<22} {'train ADE':>9} {'train FDE':>9} {'val ADE':>8} {'val FDE':>8}")
    rows = [("constant-velocity", lambda h, s: constant_velocity(h, s)), ("cv, 3-frame velocity", _cv3)]
    for lam in (float(x) for x in a.ridge.split(",")):
        w = fit(*train, lam)
        rows.append((f"ridge {lam:g}", lambda h, s, w=w: predict(w, h, s)))
    for name, f in rows:
        tr = _ade_fde(f(train[0], train[1].shape[1]), train[1])
        va = _ade_fde(f(val[0], val[1].shape[1]), val[1])
        print(f"{name:<22} {tr[0]:>9.3f} {tr[1]:>9.3f} {va[0]:>8.3f} {va[1]:>8.3f}")


if __name__ == "__main__":
    main()
