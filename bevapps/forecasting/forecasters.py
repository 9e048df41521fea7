"""The forecasters ``bevapps forecast`` can run (strategies of :mod:`bevapps.forecasting.run`).

:func:`make_forecaster` gives one by name (:data:`FORECAST_METHODS`): ``"model"``, the
ConvLSTM-ENet (a checkpoint, default the packaged weights, with the adapter config it was
trained with; its batch norms folded for inference) on the adapter's channels of every
target of a frame in one batched call, or a baseline of :mod:`forecast.baselines` on the
same ego-compensated 10 past centres. Both return a :class:`ForecastBatch`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bevcore.errors import BevappsError, InputFormatError
from forecast.baselines import BASELINES
from layout.grid import BevGrid

__all__ = ["FORECAST_METHODS", "BaselineForecaster", "ForecastBatch", "ModelForecaster", "checkpoint_tables",
           "make_forecaster"]

#: Every forecaster by its ``--method`` name, in this order: ``"model"`` (the ConvLSTM-ENet),
#: then the baselines of :data:`forecast.baselines.BASELINES` in that table's order.
FORECAST_METHODS = ("model", *BASELINES)


@dataclass(frozen=True, eq=False)
class ForecastBatch:
    """trajectory_xz_m: (B, steps, 2) the top forecast, metres in the reference camera frame;
    modes: optional :class:`forecast.evaluation.modes.Modes`, (B, K, steps, 2) trajectories (mode 0 the
    top one) and (B, K) probabilities."""

    trajectory_xz_m: np.ndarray
    modes: Any = None


class BaselineForecaster:
    """A trajectory baseline of :mod:`forecast.baselines` by name; needs no channels."""

    needs_channels = False

    def __init__(self, name: str) -> None:
        if name not in BASELINES:
            raise BevappsError(f"unknown baseline {name!r}; valid: {', '.join(BASELINES)}")
        self.name = name
        self._fn = BASELINES[name]
        from forecast.inputs.adapter import AdapterConfig

        self.adapter = AdapterConfig()
        self.history_frames = 10

    def predict(self, channels: np.ndarray | None, past_xz_m: np.ndarray, steps: int) -> ForecastBatch:
        """The baseline's forecast of every target's future centre.

        Args:
            channels: ignored (a baseline needs no channels); None is fine.
            past_xz_m: (B, H, 2) float64, each target's H past centres (x, z), metres, in the
                reference camera frame, oldest first.
            steps: the number of future steps (10 Hz).

        Returns:
            A :class:`ForecastBatch` of (B, steps, 2) float64 metres; no modes (one future).
        """
        return ForecastBatch(np.asarray(self._fn(past_xz_m, steps), np.float64))


class ModelForecaster:
    """The ConvLSTM-ENet on the adapter's channels: (B, H, 5, N, N) → (B, steps, 2), one call."""

    needs_channels = True
    name = "model"

    def __init__(self, model: Any, adapter: Any, history_frames: int = 10, conditioning: Any = None,
                 modes: Any = None) -> None:
        from forecast.network.conditioning import HistoryConditioning
        from forecast.evaluation.modes import ModeSpread

        self.model = model.eval()
        self.adapter = adapter
        self.history_frames = history_frames
        #: what is done with a tracker's history around the network (forecast.network.conditioning)
        self.conditioning = HistoryConditioning() if conditioning is None else conditioning
        #: the error head that gives the K modes around the top forecast (forecast.evaluation.modes)
        self.modes = ModeSpread() if modes is None else modes
        if adapter.grid != "native":
            raise BevappsError(f"the forecaster runs on the adapter's native grid; adapter grid = {adapter.grid!r}")

    @property
    def grid(self) -> BevGrid:
        return self.model.grid

    def predict(self, channels: np.ndarray | None, past_xz_m: np.ndarray, steps: int) -> ForecastBatch:
        """The model's forecast of every target of a frame, in one batched call, with the history
        conditioning of :attr:`conditioning` (:func:`forecast.network.conditioning.conditioned_forecast`)
        and the K modes of :attr:`modes` (:func:`forecast.evaluation.modes.trajectory_modes`).

        Args:
            channels: (B, H, 5, N, N) float32, the adapter's channels of each target's H frames.
            past_xz_m: (B, H, 2) float64, each target's H past centres (x, z), metres, in the
                reference camera frame, oldest first.
            steps: the number of future steps (10 Hz).

        Returns:
            A :class:`ForecastBatch`: (B, steps, 2) float64 metres and the modes.

        Raises:
            BevappsError: ``channels`` is None.
        """
        import torch

        from forecast.network.conditioning import conditioned_forecast
        from forecast.evaluation.modes import trajectory_modes

        if channels is None:
            raise BevappsError("the model forecaster needs the adapter's channels")

        def network(history: np.ndarray, rows: np.ndarray) -> np.ndarray:  # the targets above the gate only
            frames = channels if len(rows) == len(channels) else channels[rows]
            out = self.model.forecast(torch.from_numpy(np.ascontiguousarray(frames)), steps, adapter=self.adapter,
                                      history_xz_m=torch.from_numpy(np.ascontiguousarray(history)))
            return out.trajectory_xz_m.cpu().numpy().astype(np.float64)

        rate = self.model.config.frame_rate_hz
        with torch.inference_mode():
            traj = conditioned_forecast(past_xz_m, steps, network, self.conditioning, rate, skip_standing=True)
        return ForecastBatch(traj, trajectory_modes(traj, np.asarray(past_xz_m, np.float64)[:, -1], self.modes, rate))


def checkpoint_tables(payload: dict, path: Path) -> tuple[Any, int]:
    """The adapter config and history length a checkpoint was trained with.

    Args:
        payload: the checkpoint's mapping (tables ``adapter`` and ``windows``).
        path: the checkpoint file, for messages.

    Returns:
        ``(adapter, history_frames)``: an :class:`~forecast.inputs.adapter.AdapterConfig` and the
        observed frames per window (default 10 when the checkpoint does not say).

    Raises:
        InputFormatError: a table is not a mapping, or an adapter key is unknown or mistyped.
    """
    from bevcore.tomlconfig import dataclass_from_dict
    from forecast.inputs.adapter import AdapterConfig

    def table(name: str) -> dict[str, Any]:
        raw = payload.get(name, {})
        if not isinstance(raw, dict):
            raise InputFormatError(f"checkpoint entry {name!r} is not a table", path)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in raw.items()}

    adapter = dataclass_from_dict(AdapterConfig, table("adapter"), path, prefix="adapter.")
    history = int(table("windows").get("history_frames", 10))
    return adapter, history


def make_forecaster(method: str = "model", checkpoint: str | os.PathLike | None = None,
                    device: str = "cpu") -> ModelForecaster | BaselineForecaster:
    """A forecaster by name (:data:`FORECAST_METHODS`).

    Args:
        method: ``"model"`` or a baseline's name.
        checkpoint: the ``"model"``'s weights file (default: the packaged weights), loaded with
            the adapter config it was trained with, its batch norms folded; only for ``"model"``.
        device: the torch device the model runs on (``"cpu"``, ``"cuda"``).

    Returns:
        A :class:`ModelForecaster` or a :class:`BaselineForecaster`.

    Raises:
        BevappsError: an unknown ``method``, a ``checkpoint`` for a baseline, or an adapter
            that is not on the native grid.
        InputFormatError: the checkpoint is missing, unreadable, refused or does not match.
    """
    if method not in FORECAST_METHODS:
        raise BevappsError(f"unknown forecast method {method!r}; valid: {', '.join(FORECAST_METHODS)}")
    if method != "model":
        if checkpoint is not None:
            raise BevappsError(f"--checkpoint is only used with --method model, not {method!r}")
        return BaselineForecaster(method)
    from forecast.network.checkpoint import DEFAULT_WEIGHTS
    from forecast.network.model import ConvLSTMENet
    from bevcore.checkpoints import load_weights_file

    path = Path(checkpoint) if checkpoint is not None else DEFAULT_WEIGHTS
    payload = load_weights_file(path)
    model = ConvLSTMENet.from_checkpoint(payload, path).to(device).eval().fused()  # batch norms folded
    adapter, history = checkpoint_tables(payload, path)
    return ModelForecaster(model, adapter, history)
