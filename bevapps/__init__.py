"""bevapps: tracking and forecasting of vehicles on bird's-eye-view layouts.

``bevapps`` holds the command line, the pipeline glue, KITTI I/O and Rerun logging; the
algorithms live in the sibling packages ``layout``, ``tracking`` and ``forecast``.

The names below are what a script needs (``from bevapps import KittiTracking, track_sequence``):

* data — :class:`SequenceSource` (what the pipeline reads of a dataset; docs/datasets.md),
  :class:`KittiTracking` (a KITTI-format root, real or synthetic), :func:`sample_root` (the
  bundled KITTI sample), :class:`KittiObjects` and :class:`Calibration`;
* tracking — :func:`track_sequence`, its :class:`TrackRunConfig` and presets
  :data:`RUN_PRESETS` (:func:`load_track_config` lays a TOML file over one), :class:`TrackRunResult`;
* evaluation — :func:`evaluate_sequences`, :func:`format_table`, :func:`read_results_dir`;
* forecasting — :func:`forecast_sequence`, :class:`ForecastRunConfig`, :class:`ForecastRunResult`,
  :func:`make_forecaster`; training windows: :func:`make_windows`;
* Rerun replays — :class:`Recorder` and its no-op twin :class:`NullRecorder`;
* errors — :class:`BevappsError`, :class:`InputFormatError`.

They are exported lazily, each from the module or package named in ``_LAZY`` (KITTI I/O and
Rerun logging by their packages' public names): ``import bevapps`` (and so ``import bevapps.cli``)
imports neither numpy, torch nor rerun.
"""

from bevcore.lazy import lazy_getattr

_LAZY = {
    # data
    "SequenceSource": "bevapps.sequence_source",
    "KittiTracking": "bevapps.kitti",
    "sample_root": "bevapps.kitti",
    "KittiObjects": "bevapps.kitti",
    "Calibration": "bevapps.kitti",
    # tracking
    "RUN_PRESETS": "bevapps.tracking_run",
    "TrackRunConfig": "bevapps.tracking_run",
    "TrackRunResult": "bevapps.tracking_run",
    "load_track_config": "bevapps.tracking_run",
    "track_sequence": "bevapps.tracking_run",
    # evaluation
    "evaluate_sequences": "bevapps.evaluation",
    "format_table": "bevapps.evaluation",
    "read_results_dir": "bevapps.evaluation",
    # forecasting
    "ForecastRunConfig": "bevapps.forecasting.online",
    "ForecastRunResult": "bevapps.forecasting.run",
    "forecast_sequence": "bevapps.forecasting.run",
    "make_forecaster": "bevapps.forecasting.forecasters",
    "make_windows": "bevapps.forecasting.data",
    # Rerun replays
    "NullRecorder": "bevapps.viz",
    "Recorder": "bevapps.viz",
    # errors
    "BevappsError": "bevcore.errors",
    "InputFormatError": "bevcore.errors",
}

__all__ = sorted(_LAZY)

# lazy, so that importing the command line's entry point is instant and a Ctrl-C while the
# rest (numpy …) loads is caught by `bevapps.cli.main` (one line, exit 130)
__getattr__ = lazy_getattr(__name__, _LAZY, globals())
