"""Per-horizon MLP decoder heads (paper eq. 17): 128 → 256 → ReLU → T_H·5 bivariate-Gaussian parameters."""
from __future__ import annotations

from torch import Tensor, nn

from lagat.schema import HORIZON_STEPS


class HorizonHead(nn.Module):
    """One head: embedding ``[N, 128]`` → raw ``[N, T_H, 5]`` = (μx, μy, log σx, log σy, ρ_raw), unscaled."""

    def __init__(self, steps: int, dim: int = 128, hidden: int = 256) -> None:
        super().__init__()
        self.steps = steps
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, steps * 5))

    def forward(self, h: Tensor) -> Tensor:
        return self.mlp(h).view(h.shape[0], self.steps, 5)


class GaussianHeads(nn.Module):
    """Three independent heads for T_H ∈ {10, 30, 50}."""

    def __init__(self, dim: int = 128, hidden: int = 256, horizons: tuple[int, ...] = HORIZON_STEPS) -> None:
        super().__init__()
        self.horizons = tuple(horizons)
        self.heads = nn.ModuleDict({str(t): HorizonHead(t, dim, hidden) for t in self.horizons})

    def forward(self, h: Tensor) -> dict[int, Tensor]:
        return {t: self.heads[str(t)](h) for t in self.horizons}
