"""BiLSTM temporal encoder (paper §3.3.1, eq. 13): 30-frame history → 128-d node embedding."""
from __future__ import annotations

import torch
from torch import Tensor, nn


class HistoryEncoder(nn.Module):
    """Single-layer BiLSTM(6→64 per direction); the two final hidden states are concatenated and projected."""

    def __init__(self, in_dim: int = 6, hidden: int = 64, out_dim: int = 128) -> None:
        super().__init__()
        self.lstm = nn.LSTM(in_dim, hidden, num_layers=1, batch_first=True, bidirectional=True)
        self.proj = nn.Linear(2 * hidden, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        """``x [N, T, 6]`` normalised history → ``[N, 128]``."""
        _, (h_n, _) = self.lstm(x)          # h_n [2, N, hidden]: forward, backward final states
        return self.proj(torch.cat([h_n[0], h_n[1]], dim=-1))
