"""The SUMO benchmark runs end to end on a short sqm_w2 run and prints its ratios (figures, not asserted)."""
from __future__ import annotations

from sim_bridge.bench import main


def test_streaming_benchmark_prints_every_ratio(capsys) -> None:
    assert main(["--duration", "10", "--warmup", "5", "--repeats", "1", "--no-closed-loop", "--no-ssm-variant"]) == 0
    out = capsys.readouterr().out
    for variant in ("sumo", "stream", "subscribe"):
        assert f"  {variant} " in out
    assert "streaming / SUMO alone" in out and "of which the subscriptions" in out
    rows = int(out.split("frame rows streamed")[0].rsplit(";", 1)[1])
    assert rows > 0
