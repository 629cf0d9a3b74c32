"""README's "Python API" example, run exactly as written, so that the documented way in cannot rot.

It is run from a folder laid out as the checkout is (``../shared/data`` beside it, a link to the real one), so
its relative paths resolve as from the checkout's root and its run folder lands in the test's own folder."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = (REPO / ".." / "shared").resolve()


def readme_example() -> str:
    """The one ```python block of README.md's "Python API" section."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("\n## Python API\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, "the Python API section holds one python block"
    return blocks[0]


def test_the_readme_python_api_example_runs_as_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "shared").symlink_to(SHARED, target_is_directory=True)
    checkout = tmp_path / "checkout"
    checkout.mkdir()
    monkeypatch.chdir(checkout)
    ns: dict = {"__name__": "readme_python_api"}
    exec(compile(readme_example(), "README.md: Python API", "exec"), ns)
    assert ns["report"].tracks == 165 and len(ns["scenes"]) == 254          # "Data layer": 165 tracks
    assert set(ns["ade_5s"]) == {"lagat", "cv", "ca"} and all(v > 0 for v in ns["ade_5s"].values())
    assert {k: v.shape[1:] for k, v in ns["out"]["lagat"].items()} == {10: (10, 5), 30: (30, 5), 50: (50, 5)}
    assert ns["true_ssm"].min_ttc.shape == ns["pred_ssm"].min_ttc.shape == (ns["scene"].num_nodes,) * 2
    m = ns["metrics"]
    assert not m["partial"] and m["prediction"]["lagat"]["5s"]["n"] > 0 and m["prediction"]["cv"]["5s"]["n"] > 0
    assert (checkout / "results" / "api_example" / "summary.md").is_file() and len(ns["trajectories"]) > 0
    assert {"ego_id", "foe_id", "min_ttc", "max_drac"} <= set(ns["conflicts"].columns)      # the device's, parsed
