"""Trajectory forecasting on BEV layouts: the INFER-style adapter, INFER's network, the forecaster.

The public API is the names below (``from forecast import ConvLSTMENet``); they are
exported lazily so that ``import forecast`` stays cheap, each from the module named in
``_LAZY``. Modules, by responsibility:

* inputs — :mod:`forecast.inputs.adapter` (channels, roll-out inputs), :mod:`forecast.inputs.grids`
  (INFER's grid, resampling), :mod:`forecast.inputs.windows` (which frames make a window),
  :mod:`forecast.inputs.dataset` (rendering windows into tensors, batching);
* the network — :mod:`forecast.network.enet`, :mod:`forecast.network.convlstm`, :mod:`forecast.network.model`
  (:class:`ConvLSTMENet`), :mod:`forecast.network.config` (its ``[model]`` config),
  :mod:`forecast.network.offset_head` (the residual read-out), :mod:`forecast.network.moving_frame` (the
  constant-turn-rate frames, position read-outs), :mod:`forecast.network.rollout` (the roll-out
  loop and its state), :mod:`forecast.network.checkpoint` (checkpoints, the fused inference copy);
  INFER's own network: :mod:`forecast.network.infer_net`;
* baselines and metrics — :mod:`forecast.baselines`, :mod:`forecast.evaluation.metrics`,
  :mod:`forecast.evaluation.evaluate` (roll-outs against every baseline, the selection criterion);
* training — :mod:`forecast.train.config`, :mod:`forecast.network.losses`, :mod:`forecast.train.heatmap`
  (the heatmap trainer), :mod:`forecast.train.cached` (cached windows, position loss).
"""

from bevcore.lazy import lazy_getattr

_LAZY = {
    # INFER-style adapter and windows (docs/forecasting.md)
    "AdapterConfig": "forecast.inputs.adapter",
    "CHANNELS": "forecast.inputs.adapter",
    "InferAdapter": "forecast.inputs.adapter",
    "render_channels": "forecast.inputs.adapter",
    "rollout_input": "forecast.inputs.feedback",
    "InferGrid": "forecast.inputs.grids",
    "SceneSequence": "forecast.inputs.windows",
    "WindowConfig": "forecast.inputs.windows",
    "WindowSpec": "forecast.inputs.windows",
    "find_windows": "forecast.inputs.windows",
    "window_for": "forecast.inputs.windows",
    "ForecastSample": "forecast.inputs.dataset",
    "ForecastWindows": "forecast.inputs.dataset",
    "build_sample": "forecast.inputs.dataset",
    "collate_samples": "forecast.inputs.dataset",
    "InferNet": "forecast.network.infer_net",
    # ConvLSTM-ENet forecaster
    "ConvLSTMENet": "forecast.network.model",
    "DEFAULT_WEIGHTS": "forecast.network.checkpoint",
    "ForecastModelConfig": "forecast.network.config",
    "Forecast": "forecast.network.rollout",
    "RolloutState": "forecast.network.rollout",
    "heatmap_positions": "forecast.network.moving_frame",
    # baselines, metrics, evaluation
    "BASELINES": "forecast.baselines",
    "constant_turn_rate": "forecast.baselines",
    "constant_velocity": "forecast.baselines",
    "kalman_constant_velocity": "forecast.baselines",
    "least_squares_velocity": "forecast.baselines",
    "turning_windows": "forecast.evaluation.metrics",
    "evaluate_methods": "forecast.evaluation.evaluate",
    "predict_windows": "forecast.evaluation.evaluate",
    # training
    "ForecastTrainConfig": "forecast.train.config",
    "train_forecaster": "forecast.train.heatmap",
    "CachedTrainConfig": "forecast.train.cached",
    "train_cached": "forecast.train.cached",
}

__all__ = sorted(_LAZY)


__getattr__ = lazy_getattr(__name__, _LAZY, globals())
