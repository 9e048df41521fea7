"""Training the forecaster.

* :mod:`forecast.train.config` — the ``[train]`` config;
* :mod:`forecast.train.heatmap` — the heatmap trainer (``bevapps train-forecast``);
* :mod:`forecast.train.cached` — cached windows and the position loss
  (``bevapps train-forecast-residual``);
* :mod:`forecast.train.head_fit` — fitting the residual head on recorded roll-outs.

The public names are exported from :mod:`forecast`.
"""

__all__: list[str] = []
