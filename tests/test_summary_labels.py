"""summary.md labels what it counts: the SSM device logs each encounter from both sides (two rows, one pair)."""
from sim_bridge.run_folder import summary_markdown
from sim_bridge.ssm_device import read_ssm, ssm_summary

# one encounter as SUMO 1.28's SSM device writes it: a <conflict> from each vehicle's side
_CONFLICT = """    <conflict begin="145.70" end="158.00" ego="{ego}" foe="{foe}">
        <minTTC time="147.50" position="251.45,-8.75" type="{t}" value="1.68" speed="0.51"/>
        <maxDRAC time="146.10" position="251.40,-10.18" type="{t}" value="4.14" speed="0.00"/>
        <PET time="NA" position="NA" type="NA" value="NA" speed="NA"/>
    </conflict>
"""


def test_summary_names_rows_and_pairs_of_device_conflicts(tmp_path):
    xml = tmp_path / "ssm.xml"
    xml.write_text('<?xml version="1.0" encoding="UTF-8"?>\n<SSMLog>\n'
                   + _CONFLICT.format(ego="a", foe="b", t=3) + _CONFLICT.format(ego="b", foe="a", t=2)
                   + "</SSMLog>\n", encoding="utf-8")
    conflicts = read_ssm(xml, {"a": 1, "b": 2}, window_start=60.0, clock_offset=0.1).conflicts
    ssm = ssm_summary(conflicts, 1.5, 3.4)
    assert (ssm["conflicts"], ssm["pairs"]) == (2, 1)
    text = summary_markdown({"scenario": "sqm_w2", "seed": 1, "sim": {}, "sumo_ssm": ssm})
    assert "| SSM device conflicts: logged rows (TTC < thr / DRAC > thr) | 2 (0 / 2) |" in text
    assert "| SSM device conflict pairs (of them TTC < thr) | 1 (0) |" in text
