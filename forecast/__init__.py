"""Trajectory forecasting on BEV layouts: the INFER-style adapter, INFER's network, the forecaster.

Names are exported lazily (``from forecast import InferNet``) so that ``import forecast``
stays cheap; each lives in the module named in ``_LAZY``.
"""

_LAZY = {
    # INFER-style adapter (docs/forecasting.md)
    "AdapterConfig": "forecast.infer_adapter",
    "CHANNELS": "forecast.infer_adapter",
    "InferAdapter": "forecast.infer_adapter",
    "render_channels": "forecast.infer_adapter",
    "rollout_input": "forecast.infer_adapter",
    "InferGrid": "forecast.grids",
    "ForecastSample": "forecast.dataset",
    "ForecastWindows": "forecast.dataset",
    "SceneSequence": "forecast.dataset",
    "WindowConfig": "forecast.dataset",
    "build_sample": "forecast.dataset",
    "collate_samples": "forecast.dataset",
    "find_windows": "forecast.dataset",
    "InferNet": "forecast.infer_net",
    # ConvLSTM-ENet forecaster and baselines (docs/forecasting.md)
    "ConvLSTMENet": "forecast.model",
    "ForecastModelConfig": "forecast.model",
    "Forecast": "forecast.model",
    "constant_velocity": "forecast.baselines",
    "kalman_constant_velocity": "forecast.baselines",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'forecast' has no attribute {name!r}")
