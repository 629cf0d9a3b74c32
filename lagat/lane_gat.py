"""Lane-aware GATv2 layer (paper §3.3.2, eq. 14–16).

Before the attention, the lane-code component of every edge feature is shifted by a learnable bias:
``e'[:, 4] = r + λ[r]`` with λ ∈ R⁴ initialised [0, 0, 0, 1] (only "merging" is favoured at the start).
Self-loops are added by the model (not by GATv2Conv) with an explicit "self" edge feature, so the layer is
built with ``add_self_loops=False``; the parameter count equals PyG's default ``GATv2Conv(128, 32, heads=4,
edge_dim=5)`` because self-loop handling adds no parameters.
"""
from __future__ import annotations

import atexit
import contextlib
import os
import sys
import tempfile

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.nn import GATv2Conv

LAMBDA_INIT = (0.0, 0.0, 0.0, 1.0)
_PID = os.getpid()       # the process whose exit removes its template sources (not a child forked from it)


def remove_template_sources() -> None:
    """Delete the source files PyG wrote for this process's template modules (GATv2Conv's ``propagate`` and
    ``edge_updater``). ``torch_geometric.template.module_from_template`` writes each into the temp dir with
    ``delete=False``: every process that built or unpickled a GATv2Conv (each run, each pipeline worker, each test)
    left two files (~14 KB) there for good (2,376 in this machine's /tmp). Called at exit, when nothing reads them
    any more; the worker process, which exits without interpreter teardown, calls it itself."""
    if os.getpid() != _PID:
        return
    tmp = os.path.realpath(tempfile.gettempdir())
    for name, module in list(sys.modules.items()):
        path = getattr(module, "__file__", None)
        if (name.startswith("torch_geometric.") and path and os.path.basename(path).startswith(f"{name}_")
                and os.path.dirname(os.path.realpath(path)) == tmp):
            with contextlib.suppress(OSError):
                os.remove(path)


atexit.register(remove_template_sources)


class LaneAwareGATv2(nn.Module):
    """GATv2Conv(128, 32, heads=4, edge_dim=5) → LayerNorm(128) → ELU, with the λ lane bias."""

    def __init__(self, dim: int = 128, heads: int = 4, edge_dim: int = 5, lane_bias: bool = True) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} not divisible by heads {heads}")
        self.conv = GATv2Conv(dim, dim // heads, heads=heads, edge_dim=edge_dim, add_self_loops=False)
        self.norm = nn.LayerNorm(dim)
        lam = torch.tensor(LAMBDA_INIT) if lane_bias else torch.zeros(4)
        if lane_bias:
            self.lam = nn.Parameter(lam)
        else:
            # The no-lane-bias ablation: λ fixed at 0, a buffer so it is saved but never trained.
            self.register_buffer("lam", lam)

    def forward(self, x: Tensor, edge_index: Tensor, edge_attr: Tensor,
                return_attention: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Node embeddings; with ``return_attention`` also the attention weights [E, heads] in edge order."""
        r = edge_attr[:, 4]
        idx = r.round().long().clamp(0, 3)
        e = torch.cat([edge_attr[:, :4], (r + self.lam[idx]).unsqueeze(1)], dim=1)
        if not return_attention:
            return F.elu(self.norm(self.conv(x, edge_index, e)))
        out, (_, alpha) = self.conv(x, edge_index, e, return_attention_weights=True)
        return F.elu(self.norm(out)), alpha
