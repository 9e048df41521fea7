"""Scoring forecasts: displacement metrics, the K modes, roll-outs against every baseline.

* :mod:`forecast.evaluation.metrics` — ADE/FDE per horizon, window kinds;
* :mod:`forecast.evaluation.modes` — K trajectories with probabilities around the top forecast;
* :mod:`forecast.evaluation.evaluate` — the model and every baseline on the same windows, and the
  selection criterion.

The kinematic baselines themselves are :mod:`forecast.baselines` (the network's moving frame uses
their fits too). The public names are exported from :mod:`forecast`.
"""

__all__: list[str] = []
