"""The named choices that the library and the command line share, each defined here once.

This module imports nothing, so that the sub-commands of :mod:`bevapps.commands` can offer
these names as ``choices=`` without loading the modules that use them (``bevapps --help``
stays fast); those modules import them from here.
"""

from __future__ import annotations

__all__ = ["FORECAST_SOURCES", "TRACK_ORIGINS", "TRACK_SOURCES"]

#: What the tracker runs on (:func:`bevapps.tracking_run.track_sequence`, ``bevapps track``):
#: the KITTI root's objects rasterised (:data:`bevapps.kitti.SOURCES`: ground-truth ``labels``
#: or ``detections``), or ``monolayout``, the layout network's vehicle layouts of the
#: ``image_02`` frames.
TRACK_SOURCES = ("labels", "detections", "monolayout")

#: What online forecasting tracks (:func:`bevapps.forecasting.run.forecast_sequence`,
#: ``bevapps forecast``): every source of the tracker.
FORECAST_SOURCES = TRACK_SOURCES

#: Where the target tracks of a forecasting dataset or an INFER export come from
#: (:func:`bevapps.forecasting.data.scene_from_kitti`, ``bevapps export-infer --tracks``):
#: ``labels``, the root's ground-truth tracks, or ``results``, tracker results files
#: (``NNNN.txt`` in KITTI tracking results format, e.g. written by ``bevapps track``).
TRACK_ORIGINS = ("labels", "results")
