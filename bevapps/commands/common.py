"""Arguments shared by several sub-commands, and the data bundled with the package."""

from __future__ import annotations

import argparse
from pathlib import Path

from bevapps.kitti import SOURCES, KittiTracking, normalise_sequence
from layout.errors import BevappsError


def bundled_kitti_root() -> Path:
    """The small vendored KITTI sample shipped with the package (sequences 0000, 0006)."""
    return Path(__file__).resolve().parent.parent / "data" / "kitti_sample"


def add_kitti_args(p: argparse.ArgumentParser, source: bool = True) -> None:
    p.add_argument(
        "--kitti-root",
        type=Path,
        default=None,
        help="KITTI tracking root (label_02/, calib/ … or training/…); default: the bundled sample",
    )
    p.add_argument(
        "--seq",
        action="append",
        default=None,
        metavar="NNNN",
        help="sequence to process; repeat for several; default: every sequence of the root",
    )
    if source:
        p.add_argument("--source", choices=SOURCES, default="labels", help="objects to use (default: labels)")


def open_dataset(args: argparse.Namespace) -> tuple[KittiTracking, list[str]]:
    root = args.kitti_root if args.kitti_root is not None else bundled_kitti_root()
    dataset = KittiTracking(root)
    available = dataset.sequences()
    if args.seq:
        seqs = [normalise_sequence(s) for s in args.seq]
        missing = [s for s in seqs if s not in available]
        if missing:
            raise BevappsError(
                f"--seq {', '.join(missing)} not in {dataset.base}; available: {', '.join(available) or 'none'}"
            )
    else:
        seqs = available
    return dataset, seqs


WEIGHTS_HELP = ("official MonoLayout weights folder or bevapps checkpoint (.pt); default: the packaged "
                "road+vehicle model trained on synthetic renders (layout/weights/MODEL_CARD.md)")


def load_layout_model(weights: Path | None, kind: str | None = None, device: str = "cpu"):
    """The MonoLayout of ``--weights``, or the packaged one (:meth:`layout.MonoLayout.pretrained`),
    in eval mode with the fused inference decoders (:meth:`layout.MonoLayout.optimise_for_inference`)."""
    from layout import MonoLayout

    if weights is None:
        model = MonoLayout.pretrained(device=device)
        wanted = [k for k in (kind or "").replace(",", "+").split("+") if k]
        missing = [k for k in wanted if k not in model.kinds]
        if missing:
            raise BevappsError(f"the packaged model predicts {'+'.join(model.kinds)}, not {'+'.join(missing)}")
    else:
        model = MonoLayout.from_weights(weights, kind, device=device)
    return model.optimise_for_inference()
