"""Fit the footprint class thresholds (Car / Van / Truck) on the blobs of rasterised labels.

Rasterises the KITTI labels of the fitting sequences (Car, Van, Truck), extracts blobs
with the default preset's blob settings (without the split), keeps the blobs that hold
exactly one labelled vehicle and do not touch the grid's border (whole footprints), and
fits :func:`tracking.classes.fit_footprint_classes` with every vehicle weighted once
(weight = 1 / its blobs). Then prints the thresholds and the confusion of the fitted rule
on the other sequences (blobs, and vehicles by the majority of their blobs).

    python benchmarks/fit_footprint_classes.py --kitti-root ../shared/data/kitti_tracking \\
        --fit 0 2 3 4 5 7 9

This accuracy fit gave the thresholds of earlier releases (fitting sequences 0000, 0002,
0003, 0004, 0005, 0007 and 0009). Since issue 25 the defaults are label statistics instead
(:func:`tracking.classes.thresholds_from_labels` over every label file of ``--kitti-root``,
printed first as ``from labels``), so that a car is almost never typed Van; the confusions
below are printed for both rules.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections import Counter

import numpy as np

from bevapps.kitti import KittiTracking, normalise_sequence
from bevapps.sources import RasterConfig, rasterise_sequence
from layout.grid import BevGrid
from tracking.blobs import extract_blobs
from tracking.classes import (VEHICLE_CLASSES, class_ids, classify_footprints, fit_footprint_classes,
                              thresholds_from_labels)
from tracking.tracker import PRESETS


def single_vehicle_blobs(dataset: KittiTracking, seqs: list[str]):
    """(size_lw_m (B, 2), class_id (B,), vehicle key per blob) of whole single-vehicle blobs."""
    grid = BevGrid()
    blob_cfg = dataclasses.replace(PRESETS["default"].blobs, split="none", edge_completion=False)
    sizes, classes, keys = [], [], []
    for seq in seqs:
        raster = rasterise_sequence(dataset, seq, "labels", grid, RasterConfig())
        objects = raster.objects
        for t in range(raster.num_frames):
            dets = extract_blobs(raster.vehicle[t], grid, blob_cfg, frame=t)
            if len(dets) == 0:
                continue
            cells, starts = dets.instance_cells()
            counts = dets.instance_counts()
            owner = raster.label_image[t][cells[:, 0], cells[:, 1]]  # the labelled object of each cell
            for k in range(len(dets)):
                c = cells[starts[k]:starts[k] + counts[k]]
                objs = np.unique(owner[starts[k]:starts[k] + counts[k]])
                objs = objs[objs > 0] - 1
                if len(objs) != 1 or c.min() == 0 or c.max() == grid.size - 1:
                    continue
                sizes.append(dets.size_lw_m[k])
                classes.append(objects.type[objs[0]])
                keys.append((seq, int(objects.track_id[objs[0]])))
    return np.asarray(sizes).reshape(-1, 2), class_ids(np.asarray(classes)), keys


def confusion(truth: np.ndarray, pred: np.ndarray) -> str:
    n = len(VEHICLE_CLASSES)
    m = np.zeros((n, n), np.int64)
    np.add.at(m, (truth, pred), 1)
    lines = ["truth \\ footprint " + " ".join(f"{c:>7s}" for c in VEHICLE_CLASSES)]
    for i, c in enumerate(VEHICLE_CLASSES):
        lines.append(f"{c:>18s} " + " ".join(f"{v:7d}" for v in m[i]))
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kitti-root", required=True)
    p.add_argument("--fit", nargs="+", required=True, metavar="SEQ", help="sequences to fit on")
    args = p.parse_args()
    dataset = KittiTracking(args.kitti_root)
    fit = [normalise_sequence(s) for s in args.fit]
    held = [s for s in dataset.sequences() if s not in fit]
    size, cls, keys = single_vehicle_blobs(dataset, fit)
    per_vehicle = Counter(keys)
    fitted = fit_footprint_classes(size, cls, np.array([1.0 / per_vehicle[k] for k in keys]))
    labels = [dataset.labels(s) for s in dataset.sequences()]
    from_labels = thresholds_from_labels(*(np.concatenate([o.size_lw_m[o.type == c] for o in labels])
                                           for c in VEHICLE_CLASSES))
    print(f"from labels: {from_labels}\nfitted: {fitted}")
    for name, seqs, thresholds in (("fitting", fit, fitted), ("held-out", held, fitted), ("fitting", fit, from_labels),
                                   ("held-out", held, from_labels)):
        if not seqs:
            continue
        size, cls, keys = single_vehicle_blobs(dataset, seqs)
        pred = classify_footprints(size, thresholds)
        rule = "fitted" if thresholds is fitted else "from labels"
        print(f"\n{name} sequences {', '.join(seqs)}, {rule}: blobs")
        print(confusion(cls, pred))
        votes: dict = {}
        for k, t, q in zip(keys, cls, pred):
            votes.setdefault(k, [t, Counter()])[1][q] += 1
        truth = np.array([v[0] for v in votes.values()])
        major = np.array([max(sorted(v[1]), key=lambda c: v[1][c]) for v in votes.values()])
        print(f"{name}: vehicles (majority of their blobs)")
        print(confusion(truth, major))


if __name__ == "__main__":
    main()
