"""Bad input: a clear error naming file, column and first bad row — or, with on_bad="drop", counted rows."""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lagat.readers import NGSIM_NUMERIC, read_trajectories
from lagat.report import DataError

from fixtures_data import NGSIM_SAMPLE, ute_frame, write_csv

BASE = pd.read_csv(NGSIM_SAMPLE, nrows=60)


def ngsim(edit):
    def make(path):
        df = BASE.copy()
        df = edit(df) if edit is not None else df
        return write_csv(df, path)
    return make


def ute(edit=None, **track):
    def make(path):
        t = {"id": 1, "x0": 0.0, "v": 20.0, "lane": 1, "n": 48, **track}
        df = ute_frame([t, {**t, "id": 2, "x0": t["x0"] + 30.0}])
        df = edit(df) if edit is not None else df
        return write_csv(df, path)
    return make


def text(s):
    def make(path):
        path.write_text(s)
        return path
    return make


def binary(source=Path(__file__).parents[1] / "results" / "reference" / "lagat_finetuned.pt"):
    def make(path):      # a real binary file given as data: a checkpoint renamed .csv
        path.write_bytes(source.read_bytes())
        return path
    return make


def utf16(path):         # a spreadsheet's "Unicode text" export
    ute()(path)
    path.write_text(path.read_text(), encoding="utf-16")
    return path


def setval(col, row, value):
    def edit(df):
        df = df.astype({col: object})
        df.loc[row, col] = value
        return df
    return edit


CASES = [
    # id, file maker, format, options, regex the message must match
    ("missing column", ngsim(lambda d: d.drop(columns=["Local_Y"])), None, {}, r"'Local_Y'.*missing"),
    ("renamed column", ngsim(lambda d: d.rename(columns={"v_Vel": "speed"})), None, {}, r"v_Vel"),
    ("non-numeric", ngsim(setval("Local_X", 6, "12,5ft")), None, {},
     r"column 'Local_X', row 7 \(line 8\): non-numeric value '12,5ft'"),
    ("NaN position", ngsim(setval("Local_Y", 11, np.nan)), None, {},
     r"column 'Local_Y', row 12 \(line 13\): missing/NaN"),
    ("negative frame", ngsim(setval("Frame_ID", 2, -5)), None, {}, r"'Frame_ID', line 4: frame must be"),
    ("zero vehicle id", ngsim(setval("Vehicle_ID", 9, 0)), None, {}, r"'Vehicle_ID', line 11"),
    ("lane 0", ngsim(setval("Lane_ID", 4, 0)), None, {}, r"'Lane_ID', line 6: lane id must be >= 1"),
    ("metres in NGSIM", ngsim(lambda d: d.assign(v_length=d.v_length * 0.3048)), None, {},
     r"'v_length'.*looks like metres"),
    ("empty file", text(""), None, {}, r"empty file"),
    ("empty file, explicit format", text(""), "ngsim_txt", {}, r"empty file"),
    ("header only", text(",".join(BASE.columns) + "\n"), None, {}, r"no data rows"),
    ("UTE read as NGSIM CSV", ute(), "ngsim_csv", {}, r"looks like a UTE file: use format='ute' \(--format ute\)"),
    ("UTE read as NGSIM txt", ute(), "ngsim_txt", {}, r"not an NGSIM \.txt file"),
    ("NGSIM read as UTE", ngsim(None), "ute", {}, r"use format='ngsim_csv' \(--format ngsim_csv\)"),
    ("txt with 17 columns", text("1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17\n"), "ngsim_txt", {},
     r"needs 18 whitespace columns, found 17"),
    ("undetectable", text("hello world\n"), None, {}, r"cannot detect the format"),
    ("undetectable header", text("a,b,c\n1,2,3\n"), None, {}, r"cannot detect.*pass format= \(--format\) one of"),
    # a garbage header; with ngsim_txt "looks like a UTE or NGSIM CSV file"; with ute a codec message
    *((f"binary file, format {f}", binary(), f, {}, r"not a text file \(a NUL byte at offset 4: binary")
      for f in (None, "ngsim_txt", "ute")),
    ("UTF-16 text", utf16, None, {}, r"not a text file \(a NUL byte at offset 3: binary, or UTF-16 text\)"),
    ("UTE renamed x", ute(lambda d: d.rename(columns={"x-axis position(m)": "xpos"})), None, {},
     r"missing for \['x'\].*aliases"),
    ("UTE NaN y", ute(setval("y-axis position(m)", 20, np.nan)), None, {},
     r"'y-axis position\(m\)', row 21 \(line 22\): missing/NaN"),
    ("UTE negative time", ute(setval("Time(s)", 3, -1.0)), None, {}, r"'Time\(s\)', line 5: negative time"),
    ("UTE negative time step", ute(setval("Time(s)", 10, 0.1)), None, {},
     r"line 12: non-positive time step within vehicle 1"),
    ("UTE feet declared as metres", ute(lambda d: d.assign(**{
        "VehicleLength(meter)": 15.0, "VehicleWidth(meter)": 6.0})), None, {},
     r"look like feet; pass units='ft' \(--units ft\)"),
    ("UTE feet positions, m/s speeds", ute(lambda d: d.assign(**{
        "x-axis position(m)": d["x-axis position(m)"] / 0.3048})), None, {}, r"mixed units"),
]


@pytest.mark.parametrize("make, fmt, opts, pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_names_file_column_row(tmp_path, make, fmt, opts, pattern):
    path = make(tmp_path / "bad_input.csv")
    with pytest.raises(DataError) as exc:
        read_trajectories(path, format=fmt, **opts)
    msg = str(exc.value)
    assert str(path) in msg
    assert re.search(pattern, msg), msg


def test_drop_mode_counts_every_rejected_row(tmp_path):
    df = BASE.astype({"Local_X": object, "Local_Y": float})
    df.loc[[3, 8], "Local_X"] = "abc"
    df.loc[[8, 20], "Local_Y"] = np.nan
    df.loc[30, "Lane_ID"] = 0
    path = write_csv(df, tmp_path / "drop.csv")
    out, rep = read_trajectories(path, on_bad="drop")
    assert rep.rows_rejected == {"non-numeric Local_X": 2, "missing/NaN Local_Y": 1,
                                 "Lane_ID: lane id must be >= 1": 1}
    assert rep.rows == rep.rows_read - 4 + rep.rows_interpolated
    _, clean = read_trajectories(write_csv(BASE.drop(index=[3, 8, 20, 30]), tmp_path / "c.csv"))
    assert rep.rows == clean.rows and rep.gaps_filled == clean.gaps_filled


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(row=st.integers(0, len(BASE) - 1), col=st.sampled_from(NGSIM_NUMERIC),
       bad=st.sampled_from(["abc", "", "1.2.3", "nan"]))
def test_any_corrupted_cell_is_reported_exactly(tmp_path, row, col, bad):
    lines = NGSIM_SAMPLE.read_text().splitlines()[: len(BASE) + 1]
    header = lines[0].split(",")
    cells = lines[row + 1].split(",")
    cells[header.index(col)] = bad
    lines[row + 1] = ",".join(cells)
    path = tmp_path / "corrupt.csv"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as exc:
        read_trajectories(path)
    msg = str(exc.value)
    assert f"column {col!r}, row {row + 1} (line {row + 2})" in msg, msg


def test_line_numbers_count_the_blank_lines_pandas_skips(tmp_path):
    lines = NGSIM_SAMPLE.read_text().splitlines()[:61]
    cells = lines[40].split(",")
    cells[list(BASE.columns).index("Local_Y")] = "NaN"      # data row 40 = file line 41 without blank lines
    lines[40] = ",".join(cells)
    path = tmp_path / "blank.csv"
    path.write_text("\n".join(lines[:10] + ["", "   "] + lines[10:]) + "\n")
    with pytest.raises(DataError, match=r"column 'Local_Y', row 40 \(line 43\): missing/NaN value nan$"):
        read_trajectories(path)


def _cut_last_line(path: Path, keep: int, newline: str) -> Path:
    """The file as a copy stopped mid-row leaves it: its last line holds only its first ``keep`` fields."""
    lines = path.read_text().splitlines()
    sep = "," if "," in lines[0] else " "
    lines[-1] = sep.join(lines[-1].split(sep if sep == "," else None)[:keep])
    path.write_bytes(newline.join(lines).encode())
    return path


def _ngsim_txt(path: Path) -> Path:
    from lagat.bench import synthetic_traffic, write_ngsim_txt
    write_ngsim_txt(synthetic_traffic(3, frames=60, seed=3), path)
    return path


@pytest.mark.parametrize("make, keep, newline, pattern", [
    (ngsim(None), 7, "\n", r"column 'v_length', row 60 \(line 61\): missing/NaN value nan; the file's last line "
                           r"has 7 fields, its header 25: it looks cut short \(a truncated file\)$"),
    (ngsim(None), 7, "\r\n", r"row 60 \(line 61\): missing/NaN value nan; the file's last line has 7 fields, its "
                              r"header 25"),
    (ute(), 5, "\n", r"column 'Speed\(m/s\)', row 96 \(line 97\): missing/NaN value nan; the file's last line has "
                     r"5 fields, its header 12: it looks cut short"),
    (_ngsim_txt, 9, "\n", r"column 'v_Width', row \d+ \(line \d+\): missing/NaN value nan; the file's last line "
                          r"has 9 fields, its first line 18: it looks cut short"),
], ids=["NGSIM CSV", "NGSIM CSV, CRLF", "UTE", "NGSIM txt"])
def test_a_file_cut_short_in_its_last_row_says_so(tmp_path, make, keep, newline, pattern):
    """Its missing cells read as NaN: the message was a missing/NaN value alone, with no hint at the cause."""
    path = _cut_last_line(make(tmp_path / "cut.txt"), keep, newline)
    with pytest.raises(DataError, match=pattern):
        read_trajectories(path)


def test_a_nan_in_a_whole_last_row_is_no_cut(tmp_path):
    path = ngsim(setval("Local_Y", len(BASE) - 1, np.nan))(tmp_path / "nan.csv")
    with pytest.raises(DataError, match=r"column 'Local_Y', row 60 \(line 61\): missing/NaN value nan$"):
        read_trajectories(path)


def test_a_byte_order_mark_does_not_hide_the_format(tmp_path):
    from lagat.readers import detect_format
    path = ute()(tmp_path / "excel.csv")
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())   # UTF-8 BOM, as spreadsheet exports write
    assert detect_format(path) == "ute"


def test_two_files_with_the_same_recording_tag_are_refused(tmp_path):
    from lagat.readers import read_tables
    a = write_csv(BASE, tmp_path / "a.csv")
    with pytest.raises(DataError, match="also comes from"):
        read_tables([a, a], None, {})


def test_clis_report_bad_data_in_one_line(tmp_path, capsys):
    """The CLIs print the data layer's message (file, column, row) and exit 2 instead of a traceback."""
    from lagat.attention import main as attention
    from lagat.evaluate import main as evaluate
    from lagat.train import main as train
    bad = ngsim(setval("Local_X", 6, "12,5ft"))(tmp_path / "bad.csv")
    ckpt = "results/reference/lagat_finetuned.pt"
    for cli, args in ((train, ["pretrain", "--out", str(tmp_path / "t")]), (evaluate, ["--checkpoint", ckpt]),
                      (attention, ["--checkpoint", ckpt])):
        for data, pattern in ((tmp_path / "missing.txt", "missing.txt: no such file"),
                              (tmp_path, f"{re.escape(str(tmp_path))}: is a folder, not a data file"),
                              (bad, r"bad\.csv.*'Local_X', row 7 \(line 8\): non-numeric value '12,5ft'")):
            assert cli([*args, "--data", str(data), "--cache-dir", str(tmp_path / "cache")]) == 2
            err = capsys.readouterr().err
            assert re.search(pattern, err) and "Traceback" not in err, err
    assert not (tmp_path / "t").exists()                 # nothing written for a refused run


def test_a_format_hint_names_the_cli_flag(tmp_path, capsys):
    """The readers' hint read format='ute', the Python API's spelling; a CLI user needs the flag too."""
    from lagat.data import main as data
    path = ute()(tmp_path / "ute.csv")
    assert data(["inspect", str(path), "--format", "ngsim_csv"]) == 2
    err = capsys.readouterr().err
    assert "use format='ute' (--format ute)" in err and err.count("\n") == 1, err


def test_the_ute_alias_flag_reaches_the_reader_of_every_data_cli(tmp_path, capsys):
    """The missing-column message said ``pass aliases={...}``, a Python argument no CLI could pass. Read with the
    flags, the 2 s file gets past the reader (to "no ... scenes", too short for a window). ``lagat.attention`` and
    ``lagat.bench train`` read --data too but took no reader options (attention no --format either)."""
    from lagat.attention import main as attention
    from lagat.bench import main as bench
    from lagat.data import main as data
    from lagat.evaluate import main as evaluate
    from lagat.train import main as train

    def bench_train(args: list[str]) -> int:
        """``lagat.bench train``, its ``SystemExit`` message (no scenes to time) printed as the other CLIs print."""
        try:
            return bench(["train", *args])
        except SystemExit as stop:
            print(stop.code, file=sys.stderr)
            return 1

    path = ute(lambda d: d.rename(columns={"x-axis position(m)": "PosX", "VehicleID": "Track"}))(tmp_path / "rel2.csv")
    data_args = ["--data", str(path), "--format", "ute", "--cache-dir", str(tmp_path / "cache")]
    common = [*data_args, "--threads", "1"]
    ckpt = "results/reference/lagat_finetuned.pt"
    clis = ((data, ["inspect", str(path), "--format", "ute"], "recordings:"),
            (train, ["pretrain", *common, "--out", str(tmp_path / "t"), "--no-progress"], "no training scenes"),
            (evaluate, ["--checkpoint", ckpt, *common, "--out", str(tmp_path / "e")], "no evaluation scenes"),
            (attention, ["--checkpoint", ckpt, *data_args], "error: no scenes"),
            (bench_train, common, "no scenes to benchmark"))
    for cli, args, read in clis:
        assert cli(args) == 2
        err = capsys.readouterr().err
        assert "aliases={'vehicle_id': ['COLUMN'], 'x': ['COLUMN']} (--ute-alias vehicle_id=COLUMN --ute-alias " \
               "x=COLUMN)" in err and err.count("\n") == 1, err
        cli([*args, "--ute-alias", "x=PosX", "--ute-alias", "vehicle_id=Track"])
        assert read in "".join(capsys.readouterr()), cli
    with pytest.raises(SystemExit) as stop:
        data(["inspect", str(path), "--ute-alias", "xpos=PosX"])
    assert stop.value.code == 2 and "--ute-alias: unknown UTE field 'xpos'" in capsys.readouterr().err


def test_repeated_ute_aliases_of_one_field_are_all_tried_in_order():
    from lagat.reader_args import add_reader_arguments, reader_options
    parser = argparse.ArgumentParser()
    add_reader_arguments(parser)
    args = parser.parse_args(["--ute-alias", "x=PosX", "--ute-alias", "y=PosY", "--ute-alias", "x=Long"])
    assert reader_options(args) == {"aliases": {"x": ["PosX", "Long"], "y": ["PosY"]}}
    assert reader_options(parser.parse_args([])) == {}                   # no flag: the cache key stays as it was


@pytest.mark.parametrize("value", ["0", "-1", "two"])
def test_merge_lanes_must_be_lane_numbers(value, capsys):
    """Lane numbers count from 1 (leftmost): 0 or a negative one names no lane and was accepted without a word."""
    from lagat.data import main as data
    with pytest.raises(SystemExit) as stop:
        data(["inspect", str(NGSIM_SAMPLE), "--merge-lanes", "4", value])
    assert stop.value.code == 2 and "--merge-lanes: expected a lane number (an integer >= 1" in capsys.readouterr().err


BENCH_CLI_CASES = [
    # module, argv, regex the one-line error must match; every case is refused before any work is done
    ("lagat.bench", ["graphs", "--vehicles", "0"], r"python -m lagat\.bench graphs: error: --vehicles 0: must be >= 1"),
    ("lagat.bench", ["graphs", "--repeats", "0"], r"python -m lagat\.bench graphs: error: --repeats 0: must be >= 1"),
    ("lagat.bench", ["graphs", "--rows", "-5"], r"python -m lagat\.bench graphs: error: --rows -5: must be >= 1"),
    ("lagat.train_bench", ["--rounds", "0"], r"--rounds 0: must be >= 1"),
    ("lagat.train_bench", ["--batch-size", "0"], r"--batch-size 0: must be >= 1"),
    ("lagat.train_bench", ["--vehicles", "0"], r"--vehicles 0: must be >= 1"),
    ("lagat.train_bench", ["--format", "bogus"], r"--format: invalid choice: 'bogus'"),
    ("lagat.train_bench", ["--data", "{tmp}/missing.csv"], r"missing\.csv: no such file"),
    ("lagat.attention", ["--checkpoint", "results/reference/lagat_finetuned.pt", "--data", "x", "--every", "0"],
     r"--every 0: must be >= 1"),
    ("lagat.attention", ["--checkpoint", "results/reference/lagat_finetuned.pt", "--data", "x", "--json", "{tmp}"],
     r"--json .*: is a directory"),
    ("sim_bridge.bench", ["--repeats", "0"], r"--repeats 0: must be >= 1"),
    # duration / warm-up / seed: sim_bridge.run's check and wording (ScenarioConfig.with_overrides)
    ("sim_bridge.bench", ["--duration", "0"], r"duration_s \(--duration\): bad value 0.0 \(must be > 0\)"),
    ("sim_bridge.bench", ["--duration", "nan"], r"duration_s \(--duration\): bad value nan \(must be finite\)"),
    ("sim_bridge.bench", ["--warmup", "-1"], r"warmup_s \(--warmup\): bad value -1.0 \(must be >= 0\)"),
    ("sim_bridge.bench", ["--seed", "-1"], r"seed \(--seed\): bad value -1 \(must be within \[0, 2147483647\]\)"),
    ("sim_bridge.bench", ["--scenario", "nope"], r"unknown scenario 'nope'"),
    ("sim_bridge.bench", ["--loop-predictors", "bogus"], r"unknown predictor 'bogus'"),
    ("sim_bridge.bench", ["--checkpoint", "{tmp}/missing.pt"], r"missing\.pt: checkpoint file not found"),
    ("sim_bridge.env_bench", ["--steps", "0"], r"--steps 0: must be >= 1"),
    ("sim_bridge.env_bench", ["--repeats", "0"], r"--repeats 0: must be >= 1"),
    ("sim_bridge.env_bench", ["--predictors", "bogus"], r"--predictors 'bogus'"),
    ("sim_bridge.env_bench", ["--predictors", "cv,bogus"],      # listed lagat..ca, not the accepted none
     r"--predictors 'cv,bogus': unknown predictor 'bogus'; choose from lagat, nolane, lstm, cv, ca, none or give"),
    ("sim_bridge.env_bench", ["--predictors", "mine={tmp}/missing.pt"], r"--predictors .*missing\.pt not found"),
    ("sim_bridge.env_bench", ["--predictors", "cv=examples.damped_cv:DampedCV"], r"takes a label of its own"),
    ("sim_bridge.env_bench", ["--scenario", "nope"], r"unknown scenario 'nope'"),
    ("sim_bridge.env_bench", ["--warmup", "nan"], r"warmup_s \(--warmup\): bad value nan \(must be finite\)"),
    ("sim_bridge.env_bench", ["--seed", "-1"], r"seed \(--seed\): bad value -1 \(must be within \[0, 2147483647\]\)"),
    ("sim_bridge.env_bench", ["--checkpoint", "{tmp}/missing.pt"], r"missing\.pt: checkpoint file not found"),
    ("sim_bridge.sweep_bench", ["--runs", "0"], r"--runs 0: must be >= 1"),
    ("sim_bridge.sweep_bench", ["--workers", "0"], r"--workers 0: must be >= 1"),
    ("sim_bridge.sweep_bench", ["--duration", "-1"], r"duration_s \(--duration\): bad value -1.0 \(must be > 0\)"),
    ("sim_bridge.sweep_bench", ["--scenario", "nope"], r"unknown scenario 'nope'"),
    ("sim_bridge.sweep_bench", ["--predictor", "bogus", "--runs", "1", "--workers", "1", "--duration", "1"],
     r"--predictor: unknown predictor 'bogus'; choose from lagat"),
]


@pytest.mark.parametrize("module, argv, pattern", BENCH_CLI_CASES,
                         ids=[f"{c[0]} {' '.join(c[1])}" for c in BENCH_CLI_CASES])
def test_benchmark_clis_refuse_bad_flags_in_one_line(tmp_path, capsys, module, argv, pattern):
    """Zero / negative / NaN counts and durations, unknown names, missing files: one line naming the flag, exit 2
    — they were tracebacks (statistics' empty median, a division by zero, numpy, SUMO's start error), a
    meaningless figure (sweep_bench --runs 0) or a silent substitute (bench --duration 0 = the scenario's,
    --checkpoint MISSING = an untrained model, attention --every 0 = every scene)."""
    import importlib
    main = importlib.import_module(module).main
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    try:
        rc = main(argv + (["--cache-dir", str(tmp_path / "cache")] if module == "lagat.train_bench" else []))
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2 and re.search(pattern, err) and "Traceback" not in err, (rc, err)


TRAIN = ["pretrain", "--data", "{tmp}/missing.csv", "--out", "{tmp}/out"]
EVALUATE = ["--checkpoint", "results/reference/lagat_finetuned.pt", "--data", "{tmp}/missing.csv", "--out", "{tmp}/out"]
RUN = ["--scenario", "sqm_w2", "--warmup", "0", "--duration", "0.1", "--predictors", "cv", "--out", "{tmp}/out"]


@pytest.mark.parametrize("module, argv", [
    ("lagat.train", [*TRAIN, "--epochs", "0"]), ("lagat.train", [*TRAIN, "--batch-size", "0"]),
    ("lagat.train", [*TRAIN, "--stride", "0"]), ("lagat.train", [*TRAIN, "--threads", "0"]),
    ("lagat.evaluate", [*EVALUATE, "--batch-size", "0"]), ("lagat.evaluate", [*EVALUATE, "--stride", "-1"]),
    ("lagat.evaluate", [*EVALUATE, "--threads", "0"]), ("sim_bridge.run", [*RUN, "--threads", "0"]),
    ("sim_bridge.run", [*RUN, "--tick-group", "0"]),
], ids=lambda v: " ".join(v[-2:]) if isinstance(v, list) else v)
def test_training_evaluation_and_runs_refuse_counts_below_one(tmp_path, capsys, module, argv):
    """A count below 1 is a usage error naming the flag and value before any data is read or SUMO starts, as in
    every other CLI (docs/ARCHITECTURE.md, ``refuse_below_one``): ``lagat.train --threads 0`` ran on all cores
    without a word and ``sim_bridge.run --threads 0`` on one, ``--epochs 0`` said "epochs, batch size and lr must
    be positive", ``--stride 0`` was refused only after reading the data."""
    import importlib
    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as stop:
        main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    flag, value = argv[-2:]
    assert stop.value.code == 2 and f"error: {flag} {value}: must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()

CLI_MODULES = ["lagat.attention", "lagat.bench", "lagat.compare", "lagat.data", "lagat.evaluate", "lagat.reproduce",
               "lagat.train", "lagat.train_bench", "sim_bridge.bench", "sim_bridge.env_bench", "sim_bridge.pool",
               "sim_bridge.record", "sim_bridge.run", "sim_bridge.sweep", "sim_bridge.sweep_bench"]


@pytest.mark.parametrize("module", CLI_MODULES)
def test_every_cli_help_describes_itself_in_whole_sentences(capsys, module):
    """The description under the usage is the module docstring's first line: lagat.evaluate's and
    lagat.attention's ended mid-sentence ("… [--split test|all]", "… stays on the vehicle itself:")."""
    import importlib
    with pytest.raises(SystemExit) as stop:
        importlib.import_module(module).main(["--help"])
    description = capsys.readouterr().out.split("\n\n")[1]      # after the usage
    assert stop.value.code == 0 and description.rstrip().endswith("."), description


def test_attention_json_that_cannot_be_written_is_one_line(tmp_path, capsys):
    """--json under a path that is a file: one line naming the file, exit 1, as every CLI's (``write_failed``): not an
    OSError traceback, nor the message twice (``cannot write it (PATH: cannot write (…))``)."""
    from lagat.attention import main
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc = main(["--checkpoint", "results/reference/lagat_finetuned.pt", "--data", str(NGSIM_SAMPLE),
               "--cache-dir", str(tmp_path / "cache"), "--every", "50", "--json", str(blocker / "out.json")])
    assert rc == 1 and capsys.readouterr().err == f"error: {blocker / 'out.json'}: cannot write (File exists)\n"
