"""The forecasting networks: ConvLSTM-ENet, its parts and its checkpoints, and INFER's network.

* :mod:`forecast.network.model` — :class:`~forecast.network.model.ConvLSTMENet`;
* :mod:`forecast.network.config` — its ``[model]`` config;
* :mod:`forecast.network.enet`, :mod:`forecast.network.convlstm` — the encoder–decoder and the
  recurrent cells;
* :mod:`forecast.network.offset_head` — the residual read-out;
* :mod:`forecast.network.moving_frame` — the constant-turn-rate frames and position read-outs;
* :mod:`forecast.network.steps` — one step of the network, its frames and read-outs;
* :mod:`forecast.network.rollout` — pre-conditioning, the roll-out loop and its state;
* :mod:`forecast.network.conditioning` — the model on a tracker's fitted history;
* :mod:`forecast.network.losses` — the heatmap and position losses;
* :mod:`forecast.network.checkpoint` — checkpoints and the fused inference copy;
* :mod:`forecast.network.infer_net` — INFER's own network.

The public names are exported from :mod:`forecast`.
"""

__all__: list[str] = []
