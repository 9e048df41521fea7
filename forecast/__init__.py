"""Trajectory forecasting on BEV layouts: the INFER-style adapter, INFER's network, the forecaster.

The public API is the names below (``from forecast import ConvLSTMENet``); they are
exported lazily so that ``import forecast`` stays cheap, each from the module named in
``_LAZY``. Modules, by responsibility:

* inputs — :mod:`forecast.infer_adapter` (channels, roll-out inputs), :mod:`forecast.grids`
  (INFER's grid, resampling), :mod:`forecast.windows` (which frames make a window),
  :mod:`forecast.dataset` (rendering windows into tensors, batching);
* the network — :mod:`forecast.enet`, :mod:`forecast.convlstm`, :mod:`forecast.model`
  (:class:`ConvLSTMENet`), :mod:`forecast.model_config` (its ``[model]`` config),
  :mod:`forecast.offset_head` (the residual read-out), :mod:`forecast.moving_frame` (the
  constant-turn-rate frames, position read-outs), :mod:`forecast.rollout` (the roll-out
  loop and its state), :mod:`forecast.model_io` (checkpoints, the fused inference copy);
  INFER's own network: :mod:`forecast.infer_net`;
* baselines and metrics — :mod:`forecast.baselines`, :mod:`forecast.metrics`,
  :mod:`forecast.evaluation` (roll-outs against every baseline, the selection criterion);
* training — :mod:`forecast.train_config`, :mod:`forecast.losses`, :mod:`forecast.train`
  (the heatmap trainer), :mod:`forecast.train_cached` (cached windows, position loss).
"""

from bevcore.lazy import lazy_getattr

_LAZY = {
    # INFER-style adapter and windows (docs/forecasting.md)
    "AdapterConfig": "forecast.infer_adapter",
    "CHANNELS": "forecast.infer_adapter",
    "InferAdapter": "forecast.infer_adapter",
    "render_channels": "forecast.infer_adapter",
    "rollout_input": "forecast.infer_adapter",
    "InferGrid": "forecast.grids",
    "SceneSequence": "forecast.windows",
    "WindowConfig": "forecast.windows",
    "WindowSpec": "forecast.windows",
    "find_windows": "forecast.windows",
    "window_for": "forecast.windows",
    "ForecastSample": "forecast.dataset",
    "ForecastWindows": "forecast.dataset",
    "build_sample": "forecast.dataset",
    "collate_samples": "forecast.dataset",
    "InferNet": "forecast.infer_net",
    # ConvLSTM-ENet forecaster
    "ConvLSTMENet": "forecast.model",
    "DEFAULT_WEIGHTS": "forecast.model_io",
    "ForecastModelConfig": "forecast.model_config",
    "Forecast": "forecast.rollout",
    "RolloutState": "forecast.rollout",
    "heatmap_positions": "forecast.moving_frame",
    # baselines, metrics, evaluation
    "BASELINES": "forecast.baselines",
    "constant_turn_rate": "forecast.baselines",
    "constant_velocity": "forecast.baselines",
    "kalman_constant_velocity": "forecast.baselines",
    "least_squares_velocity": "forecast.baselines",
    "turning_windows": "forecast.metrics",
    "evaluate_methods": "forecast.evaluation",
    "predict_windows": "forecast.evaluation",
    # training
    "ForecastTrainConfig": "forecast.train_config",
    "train_forecaster": "forecast.train",
    "CachedTrainConfig": "forecast.train_cached",
    "train_cached": "forecast.train_cached",
}

__all__ = sorted(_LAZY)


__getattr__ = lazy_getattr(__name__, _LAZY, globals())
