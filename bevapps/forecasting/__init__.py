"""Forecasting as the command line runs it: online (track, then forecast every frame) and its evaluation.

* :mod:`bevapps.forecasting.run` — ``bevapps forecast``: a sequence tracked and forecast online;
* :mod:`bevapps.forecasting.online` — the online forecaster (the targets' histories, the model's
  inputs each frame);
* :mod:`bevapps.forecasting.forecasters` — the model and the baselines behind one interface;
* :mod:`bevapps.forecasting.online_eval`, :mod:`bevapps.forecasting.online_report` —
  ``eval-forecast --online``: the forecasts tied to the labelled vehicles, scored and printed;
* :mod:`bevapps.forecasting.windows` — training windows made by the online path;
* :mod:`bevapps.forecasting.data` — windows from a KITTI-format root and the INFER export.

The names a script needs are exported from :mod:`bevapps`.
"""

__all__: list[str] = []
