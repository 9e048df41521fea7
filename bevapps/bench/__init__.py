"""Throughput benchmarks (figures, not tests), run by ``bevapps bench TARGET``.

One module per target: :mod:`~bevapps.bench.tracking`, :mod:`~bevapps.bench.rerun_logging`,
:mod:`~bevapps.bench.layout` and :mod:`~bevapps.bench.forecast`, and the tuning protocol
(:mod:`~bevapps.bench.tuning`: cross-validated tracker constants, not throughput). Offline studies that are
not throughput (fitting footprint classes, ridge baselines) are scripts in ``benchmarks/``.
Figures, machine and date: docs/benchmarks.md.

Names are exported lazily, so that ``import bevapps.bench`` imports neither torch nor OpenCV.
"""

from bevcore.lazy import lazy_getattr

_LAZY = {
    "BenchRow": "bevapps.bench.tracking",
    "bench_tracking": "bevapps.bench.tracking",
    "format_rows": "bevapps.bench.tracking",
    "pin_to_one_core": "bevapps.bench.tracking",
    "tracking_ratio": "bevapps.bench.tracking",
    "bench_logging": "bevapps.bench.rerun_logging",
    "bench_logging_overhead": "bevapps.bench.rerun_logging",
    "BenchResult": "bevapps.bench.layout",
    "bench_layout": "bevapps.bench.layout",
    "format_bench": "bevapps.bench.layout",
    "ForecastBenchRow": "bevapps.bench.forecast",
    "OnlineForecastRow": "bevapps.bench.forecast",
    "bench_forecast": "bevapps.bench.forecast",
    "bench_forecast_online": "bevapps.bench.forecast",
    "format_forecast_rows": "bevapps.bench.forecast",
    "format_online_row": "bevapps.bench.forecast",
    "CV_CONSTANTS": "bevapps.bench.tuning",
    "FoldRow": "bevapps.bench.tuning",
    "SeqScore": "bevapps.bench.tuning",
    "format_folds": "bevapps.bench.tuning",
    "format_sensitivity": "bevapps.bench.tuning",
    "leave_one_out": "bevapps.bench.tuning",
    "pooled": "bevapps.bench.tuning",
    "score_settings": "bevapps.bench.tuning",
    "sensitivity": "bevapps.bench.tuning",
    "setting_grid": "bevapps.bench.tuning",
}

__all__ = sorted(_LAZY)


__getattr__ = lazy_getattr(__name__, _LAZY, globals())
