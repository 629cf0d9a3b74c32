"""LA-GAT (DESIGN §5): BiLSTM → Linear → 2 × lane-aware GATv2 → three bivariate-Gaussian heads.

The same class gives the two trainable ablations through ``ModelConfig.kind``:
``"lagat"`` (paper), ``"nolane"`` (λ fixed at 0) and ``"lstm"`` (encoder + heads, no graph).
Input is a raw-unit scene batch (docs/ARCHITECTURE.md); normalisation lives inside the model as buffers so a
checkpoint predicts from raw scenes. Output per horizon T_H: ``[N, T_H, 5]`` = (μx, μy, log σx, log σy,
ρ_raw) of displacement from ``last_pos``, in metres.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn
from torch_geometric.utils import add_self_loops, remove_self_loops

from lagat.encoder import HistoryEncoder
from lagat.heads import GaussianHeads
from lagat.lane_gat import LaneAwareGATv2
from lagat.normalisation import TTC_SENTINEL, Normaliser, cv_displacement, ttc_transform
from lagat.schema import DT, HORIZON_STEPS, MODEL_KINDS
# log σ (metres) is clamped for numerical stability: σ ∈ [1 cm, ~150 m] covers every plausible 5 s error
# while keeping exp() and 1/σ² finite; the clamp is part of the model output, so loss and metrics agree.
LOG_SIGMA_MIN = math.log(0.01)
LOG_SIGMA_MAX = math.log(150.0)


@dataclass(frozen=True)
class ModelConfig:
    kind: str = "lagat"
    cv_residual: bool = False   # optional: μ = constant-velocity displacement + learned correction (off = paper)
    in_dim: int = 6
    hidden: int = 64
    dim: int = 128
    heads: int = 4
    edge_dim: int = 5
    head_hidden: int = 256
    horizons: tuple[int, ...] = HORIZON_STEPS

    def __post_init__(self) -> None:
        """Refuse what the layers would refuse with a traceback (a checkpoint's config is read from its file), and a
        ``cv_residual`` that is no bool (the text "no" would be true: another model, silently)."""
        if self.kind not in MODEL_KINDS:
            raise ValueError(f"model kind {self.kind!r} not in {MODEL_KINDS}")
        if not isinstance(self.cv_residual, bool):
            raise ValueError(f"cv_residual {self.cv_residual!r} is not true or false")
        for name in ("in_dim", "hidden", "dim", "heads", "edge_dim", "head_hidden"):
            _require_positive_int(name, getattr(self, name))
        for t in self.horizons:
            _require_positive_int("horizons", t)
        if self.kind != "lstm" and self.dim % self.heads:
            raise ValueError(f"dim {self.dim} is not divisible by heads {self.heads}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["horizons"] = list(self.horizons)
        return d

    @staticmethod
    def from_dict(d: dict) -> "ModelConfig":
        d = dict(d)
        d["horizons"] = tuple(d.get("horizons", HORIZON_STEPS))
        return ModelConfig(**d)


def _require_positive_int(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} {value!r} is not a whole number >= 1")


class LAGAT(nn.Module):
    """The predictor network; ``forward(batch) -> {T_H: [N, T_H, 5]}`` in metres."""

    def __init__(self, config: ModelConfig | None = None, normaliser: Normaliser | None = None) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        c = self.config
        self.normaliser = normaliser if normaliser is not None else Normaliser()
        self.encoder = HistoryEncoder(c.in_dim, c.hidden, c.dim)
        self.gat = nn.ModuleList()
        if c.kind != "lstm":
            self.gat = nn.ModuleList(
                LaneAwareGATv2(c.dim, c.heads, c.edge_dim, lane_bias=(c.kind == "lagat")) for _ in range(2))
        self.heads = GaussianHeads(c.dim, c.head_hidden, c.horizons)
        self_feat = torch.tensor([0.0, 0.0, 0.0, float(ttc_transform(torch.tensor(TTC_SENTINEL))), 0.0])
        # Self-loop edge feature: no offset, no relative speed, no conflict, lane code 0 ("same lane").
        self.register_buffer("self_loop_attr", self_feat, persistent=False)

    def embed(self, batch) -> Tensor:
        """Node embeddings after the encoder and (unless LSTM-only) the two lane-aware GAT layers."""
        h = self.encoder(self.normaliser.node_input(batch.hist))
        if not len(self.gat):
            return h
        ei, ea = self.graph_edges(batch, h.shape[0])
        for layer in self.gat:
            h = layer(h, ei, ea)
        return h

    def graph_edges(self, batch, num_nodes: int) -> tuple[Tensor, Tensor]:
        """The edges as the GAT layers see them: normalised features and the model's explicit self-loops."""
        ei, ea = remove_self_loops(batch.edge_index, batch.edge_attr)
        ea = self.normaliser.edge_input(ea)
        return add_self_loops(ei, ea, fill_value=self.self_loop_attr.to(ea.dtype), num_nodes=num_nodes)

    def forward(self, batch) -> dict[int, Tensor]:
        raw = self.heads(self.embed(batch))
        out: dict[int, Tensor] = {}
        for t, r in raw.items():
            scale = self.normaliser.target_scale[:t]
            mu = r[..., 0:2] * scale
            if self.config.cv_residual:
                mu = mu + cv_displacement(batch.last_vel, t, DT)
            log_sigma = (r[..., 2:4] + scale.log()).clamp(LOG_SIGMA_MIN, LOG_SIGMA_MAX)
            out[t] = torch.cat([mu, log_sigma, r[..., 4:5]], dim=-1)
        return out


def count_trainable(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
