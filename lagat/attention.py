"""How much of a graph model's attention stays on the vehicle itself (its self-loop's weight, per GAT layer).

``python -m lagat.attention --checkpoint CKPT --data PATH... [--split all|test] [--every K] [--json OUT]``, with
``--format`` and the reader options of ``lagat.evaluate`` (``--ute-alias``, ``--units``, ...).

The paper's GAT layers have no skip connection: a vehicle's own history embedding reaches the heads only
through the attention weight of its self-loop (per layer), the rest is its neighbours'. This measures that
weight on real scenes — per layer, averaged over heads — beside 1/in-degree (what uniform attention would
give), to test the reading in docs/model.md of why the graph models lose to LSTM-only at short horizons.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lagat.cache import add_cache_dir_argument
from lagat.reader_args import add_reader_arguments, reader_options
from lagat.readers import FORMATS


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m lagat.attention", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True, help="an lagat or nolane checkpoint")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--format", choices=FORMATS, default=None, help="of --data (default: detected from the content)")
    ap.add_argument("--split", choices=["test", "all"], default="all")
    ap.add_argument("--stride", type=int, default=5, help="frames between scenes")
    ap.add_argument("--every", type=int, default=25, help="use every K-th scene (they overlap in time)")
    ap.add_argument("--json", default=None, help="also write the statistics here")
    add_cache_dir_argument(ap)
    add_reader_arguments(ap)        # as lagat.evaluate: data a reader needs told about (feet, aliases, merge lanes)
    return ap


if __name__ == "__main__":      # python -m lagat.attention: --help and usage errors before torch loads
    build_parser().parse_args()

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch_geometric.data import Batch  # noqa: E402
from torch_geometric.utils import scatter  # noqa: E402

from lagat.atomic import WriteError, atomic_write_text  # noqa: E402
from lagat.checkpoint import CheckpointError, load_checkpoint  # noqa: E402
from lagat.cli_checks import refuse_below_one, write_failed  # noqa: E402
from lagat.model import LAGAT  # noqa: E402
from lagat.train import set_threads  # noqa: E402


@torch.no_grad()
def self_loop_attention(model: LAGAT, batch) -> list[dict]:
    """Per GAT layer: the self-loop's attention weight per node (mean over heads) and statistics of it."""
    if not len(model.gat):
        raise ValueError(f"a {model.config.kind!r} model has no graph layers")
    model.eval()
    h = model.encoder(model.normaliser.node_input(batch.hist))
    ei, ea = model.graph_edges(batch, h.shape[0])
    is_self = ei[0] == ei[1]
    n = h.shape[0]
    degree = torch.bincount(ei[1], minlength=n).double()
    graph = {"nodes": n, "in_degree_median": float(degree.median()),
             "uniform_weight_median": float((1 / degree).median())}     # the same for every layer
    layers = []
    for layer in model.gat:
        h, alpha = layer(h, ei, ea, return_attention=True)
        a = alpha.mean(1).double()
        own = torch.zeros(n, dtype=torch.float64).index_put_((ei[1][is_self],), a[is_self])
        largest = scatter(a, ei[1], dim=0, dim_size=n, reduce="max")
        q = np.percentile(own.numpy(), [10, 50, 90])
        layers.append({**graph, "self_weight_p10": float(q[0]), "self_weight_median": float(q[1]),
                       "self_weight_p90": float(q[2]),
                       "self_is_largest_share": float((own >= largest - 1e-12).double().mean()),
                       "self_weight": own})
    return layers


def summary_table(layers: list[dict]) -> str:
    lines = ["| layer | nodes | in-degree (median, incl. self) | self-loop weight p10 / median / p90 | "
             "uniform 1/in-degree (median) | self-loop is the largest weight |", "|---|---|---|---|---|---|"]
    for k, d in enumerate(layers, 1):
        lines.append(f"| {k} | {d['nodes']} | {d['in_degree_median']:.0f} | {d['self_weight_p10']:.3f} / "
                     f"{d['self_weight_median']:.3f} / {d['self_weight_p90']:.3f} | "
                     f"{d['uniform_weight_median']:.3f} | {100 * d['self_is_largest_share']:.0f} % |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from lagat.evaluate import load_eval_scenes

    ap = build_parser()
    a = ap.parse_args(argv)
    refuse_below_one(ap, a, "every")        # was max(1, K): --every 0 silently meant every scene
    if a.json and Path(a.json).is_dir():     # refused before the work, not an os.replace traceback after it
        ap.error(f"--json {a.json}: is a directory; give a file name")
    set_threads(1)
    try:
        model, ck = load_checkpoint(a.checkpoint)
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not len(model.gat):
        print(f"error: {a.checkpoint} is a {model.config.kind!r} model without graph layers", file=sys.stderr)
        return 2
    seed = int(ck.get("provenance", {}).get("settings", {}).get("split_seed", 0))
    try:
        scenes, _, _ = load_eval_scenes(a.data, a.format, a.split, a.stride, ck["r_max"], seed, a.cache_dir,
                                        reader_options(a))
    except ValueError as exc:                       # DataError: names the file, column and row
        print(f"error: {exc}", file=sys.stderr)
        return 2
    scenes = scenes[::a.every]
    if not scenes:
        print("error: no scenes", file=sys.stderr)
        return 2
    layers = self_loop_attention(model, Batch.from_data_list(scenes))
    print(f"{a.checkpoint}: {len(scenes)} scenes\n" + summary_table(layers), end="")
    if a.json:
        rows = [{k: v for k, v in d.items() if k != "self_weight"} for d in layers]
        try:
            atomic_write_text(Path(a.json), json.dumps({"checkpoint": a.checkpoint, "data": a.data,
                                                         "scenes": len(scenes), "layers": rows}, indent=1))
        except WriteError as exc:   # a folder that is a file, not writable, a full disk: one line, exit 1
            return write_failed(exc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
