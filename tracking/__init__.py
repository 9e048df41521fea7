"""Vehicle tracking on BEV occupancy: blobs, association, the blob tracker, its metrics.

The public API, importable from here (``from tracking import BlobTracker, extract_blobs``)
or from the module named in ``_LAZY``; see docs/tracking.md. Names are exported lazily so
that ``import tracking`` stays cheap (motmetrics is imported only for the metrics).
"""

from bevcore.lazy import lazy_getattr

_LAZY = {
    # the per-frame container
    "Detections": "tracking.types",
    # blobs and their classes
    "BlobConfig": "tracking.blobs",
    "extract_blobs": "tracking.blobs",
    "VEHICLE_CLASSES": "tracking.classes",
    "FootprintClasses": "tracking.classes",
    "classify_footprints": "tracking.classes",
    "fit_footprint_classes": "tracking.classes",
    # association strategies
    "ASSOCIATIONS": "tracking.associate",
    "get_association": "tracking.associate",
    "mask_iou": "tracking.associate",
    # the tracker, its settings and what it records
    "TrackerConfig": "tracking.config",
    "PRESETS": "tracking.config",
    "preset": "tracking.config",
    "BlobTracker": "tracking.tracker",
    "Track": "tracking.history",
    "TrackHistory": "tracking.history",
    "TrackState": "tracking.history",
    "refine_edge_centres": "tracking.history",
    "ConstantVelocityModel": "tracking.kalman",
    "ground_to_world": "tracking.kalman",
    "world_to_ground": "tracking.kalman",
    "SmoothingConfig": "tracking.smoothing",
    "smooth_centres": "tracking.smoothing",
    # metrics on the ground plane
    "FrameTruth": "tracking.metrics",
    "MotAccumulator": "tracking.metrics",
    "ignored_predictions": "tracking.metrics",
    "summarise": "tracking.metrics",
    "HotaAccumulator": "tracking.hota",
    "HotaCounts": "tracking.hota",
    "HotaResult": "tracking.hota",
}

__all__ = sorted(_LAZY)


__getattr__ = lazy_getattr(__name__, _LAZY, globals())
