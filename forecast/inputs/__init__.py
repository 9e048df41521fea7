"""The forecaster's inputs: INFER-style channels, grids, windows and their tensors.

* :mod:`forecast.inputs.adapter` — the adapter's channels;
* :mod:`forecast.inputs.feedback` — the roll-out's inputs (the fed-back heatmap and the context);
* :mod:`forecast.inputs.grids` — INFER's grid and resampling into it;
* :mod:`forecast.inputs.windows` — which frames make a window;
* :mod:`forecast.inputs.dataset` — windows rendered into tensors, batching;
* :mod:`forecast.inputs.road_view` — the road crop that the residual head sees.

The public names are exported from :mod:`forecast`.
"""

__all__: list[str] = []
