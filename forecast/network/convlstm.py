"""Convolutional LSTM (Shi et al., NeurIPS 2015), the recurrent unit of the forecaster.

``cell(x, state) -> (h, (h, c))`` runs one time step; :meth:`ConvLSTMCell.unroll` runs a
whole sequence and gives exactly the step-by-step result (the state is carried, never
reset inside a sequence). ``state=None`` starts a sequence with zeros.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from bevcore.errors import BevappsError

__all__ = ["ConvLSTMCell", "LSTMState"]

LSTMState = tuple[Tensor, Tensor]  # (h, c): each (B, hidden, H, W)


class ConvLSTMCell(nn.Module):
    """One ConvLSTM cell: gates from a ``k × k`` convolution of ``[x, h]``.

    Args:
        in_channels: channels of the input ``x (B, in_channels, H, W)``.
        hidden_channels: channels of ``h`` and ``c``.
        kernel_size: odd side of the gate convolution (same padding keeps ``H × W``).
        forget_bias: added to the forget-gate bias at initialisation (1.0 keeps the
            memory open at the start of training, the usual LSTM practice).
    """

    def __init__(self, in_channels: int, hidden_channels: int, kernel_size: int = 3, forget_bias: float = 1.0):
        super().__init__()
        for name, v in (("in_channels", in_channels), ("hidden_channels", hidden_channels)):
            if not isinstance(v, int) or v < 1:
                raise BevappsError(f"ConvLSTMCell.{name} must be a positive integer, got {v!r}")
        if not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
            raise BevappsError(f"ConvLSTMCell.kernel_size must be a positive odd integer, got {kernel_size!r}")
        self.in_channels = in_channels
        self.hidden_channels = hidden_channels
        self.gates = nn.Conv2d(in_channels + hidden_channels, 4 * hidden_channels, kernel_size,
                               padding=kernel_size // 2)
        with torch.no_grad():  # gate order: input, forget, output, candidate
            self.gates.bias[hidden_channels:2 * hidden_channels] += forget_bias

    def zero_state(self, x: Tensor) -> LSTMState:
        """The all-zero state that starts a sequence, on ``x``'s device and dtype.

        Args:
            x: (B, C, H, W) an input of the sequence (only its batch size, grid and dtype are used).

        Returns:
            ``(h, c)``: two zero tensors, each (B, hidden_channels, H, W).
        """
        b, _, h, w = x.shape
        z = x.new_zeros((b, self.hidden_channels, h, w))
        return z, z.clone()

    def forward(self, x: Tensor, state: LSTMState | None = None) -> tuple[Tensor, LSTMState]:
        """One time step.

        Args:
            x: (B, in_channels, H, W) float input.
            state: ``(h, c)``, each (B, hidden_channels, H, W), or ``None`` (zeros: a new sequence).

        Returns:
            ``(h, (h, c))``: the new hidden state (B, hidden_channels, H, W) and the state to carry.

        Raises:
            BevappsError: ``x`` not (B, in_channels, H, W), or a state whose batch size or grid
                does not fit ``x``.
        """
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise BevappsError(f"ConvLSTMCell expects x of shape (B, {self.in_channels}, H, W), "
                               f"got {tuple(x.shape)}")
        if state is None:
            state = self.zero_state(x)
        h, c = state
        if h.shape[0] != x.shape[0] or h.shape[2:] != x.shape[2:]:
            raise BevappsError(f"ConvLSTMCell state of shape {tuple(h.shape)} does not fit input "
                               f"{tuple(x.shape)}")
        gates = self.gates(torch.cat([x, h], dim=1))
        n = self.hidden_channels
        i, f, o = torch.sigmoid(gates[:, : 3 * n]).chunk(3, dim=1)  # one sigmoid for the three gates
        c = f * c + i * torch.tanh(gates[:, 3 * n:])
        h = o * torch.tanh(c)
        return h, (h, c)

    def unroll(self, xs: Tensor, state: LSTMState | None = None) -> tuple[Tensor, LSTMState]:
        """Run a whole sequence; exactly the step-by-step result of :meth:`forward`.

        Args:
            xs: (B, T, in_channels, H, W) float inputs, T time steps.
            state: ``(h, c)``, each (B, hidden_channels, H, W), to continue from, or ``None`` (zeros).

        Returns:
            ``(hs, state)``: hidden states (B, T, hidden_channels, H, W) and the final ``(h, c)``.

        Raises:
            BevappsError: ``xs`` not 5-dimensional, or the errors of :meth:`forward`.
        """
        if xs.ndim != 5:
            raise BevappsError(f"ConvLSTMCell.unroll expects (B, T, C, H, W), got {tuple(xs.shape)}")
        hs = []
        for t in range(xs.shape[1]):
            h, state = self(xs[:, t], state)
            hs.append(h)
        return torch.stack(hs, dim=1), state  # type: ignore[return-value]
