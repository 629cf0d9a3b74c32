"""Recordings as providers and colleagues ship them: compressed (the NGSIM download is a .zip), European
spreadsheet exports (``;`` or tab, decimal commas), concatenated exports — read as the plain file, or refused
in one line naming the file."""
from __future__ import annotations

import bz2
import gzip
import io
import lzma
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lagat.bench import synthetic_traffic, write_ngsim_txt
from lagat.readers import (ReaderOptions, _check_direction_of_travel, _check_speed_units, _mirror_backward,
                           _read_ngsim_csv, harmonise_table, read_trajectories)
from lagat.report import DataError, DataReport

from fixtures_data import NGSIM_SAMPLE, ute_frame, write_csv

COMPRESS = {"gz": gzip.compress, "bz2": bz2.compress, "xz": lzma.compress}


@pytest.fixture(scope="module")
def sample():
    return read_trajectories(NGSIM_SAMPLE)


def _zip_bytes(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _zip(path: Path, members: dict[str, bytes]) -> Path:
    path.write_bytes(_zip_bytes(members))
    return path


def _same(got: tuple[pd.DataFrame, object], want: tuple[pd.DataFrame, object]) -> None:
    pd.testing.assert_frame_equal(got[0], want[0])
    assert got[1].notes == want[1].notes


@pytest.mark.parametrize("ext", ["gz", "bz2", "xz", "zip"])
def test_a_compressed_file_reads_as_its_extracted_copy(tmp_path, sample, ext):
    """It was refused as "not a text file (a NUL byte ...)": the readers sniffed the raw bytes."""
    data = NGSIM_SAMPLE.read_bytes()
    if ext == "zip":
        path = _zip(tmp_path / "NGSIM.zip", {"NGSIM.csv": data})
    else:
        path = tmp_path / f"NGSIM.csv.{ext}"
        path.write_bytes(COMPRESS[ext](data))
    _same(read_trajectories(path), sample)


def test_an_ngsim_download_zip_tags_the_recording_as_its_extracted_file(tmp_path):
    """A zip's member (in a folder, as the NGSIM site download has it) and a .txt.gz name the recording as
    their extracted file does (``trajectories-0750am-0805am``), not ``...txt`` or the archive's name."""
    site = tmp_path / "us-101"
    site.mkdir()
    plain = site / "trajectories-0750am-0805am.txt"
    write_ngsim_txt(synthetic_traffic(5, frames=300, seed=1), plain)
    want = read_trajectories(plain)
    gz = site / "trajectories-0750am-0805am.txt.gz"
    gz.write_bytes(gzip.compress(plain.read_bytes()))
    archive = _zip(site / "us101-download.zip",
                   {"vehicle-trajectory-data/0750am-0805am/trajectories-0750am-0805am.txt": plain.read_bytes()})
    for path in (gz, archive):
        got = read_trajectories(path)
        _same(got, want)
        assert set(got[0]["recording"]) == {"trajectories-0750am-0805am"}


def test_a_bad_cell_in_a_compressed_file_names_its_line(tmp_path):
    """Line numbers are counted in the decompressed text, blank lines included (the file read once more)."""
    lines = NGSIM_SAMPLE.read_text().splitlines()[:61]
    cells = lines[40].split(",")
    cells[5] = "NaN"                                     # Local_Y of data row 40, file line 41 before the blanks
    lines[40] = ",".join(cells)
    path = tmp_path / "blank.csv.gz"
    path.write_bytes(gzip.compress(("\n".join(lines[:10] + ["", "  "] + lines[10:]) + "\n").encode()))
    with pytest.raises(DataError, match=r"blank\.csv\.gz: column 'Local_Y', row 40 \(line 43\): missing/NaN"):
        read_trajectories(path)


def test_a_zip_of_several_files_is_refused_naming_them(tmp_path):
    data = NGSIM_SAMPLE.read_bytes()
    path = _zip(tmp_path / "us-101.zip", {"a/trajectories-0750am-0805am.txt": data, "a/README.txt": b"x"})
    with pytest.raises(DataError, match=r"us-101\.zip: a zip archive of 2 files \(a/trajectories-0750am-0805am\.txt, "
                                        r"a/README\.txt\); a recording is one file: extract"):
        read_trajectories(path)


@pytest.mark.parametrize("name, content", [
    ("truncated.csv.gz", lambda d: gzip.compress(d)[: len(gzip.compress(d)) // 2]),
    ("corrupt.csv.gz", lambda d: gzip.compress(d)[:30] + b"garbage" * 100),
    ("plain.csv.gz", lambda d: d),
    ("truncated.zip", lambda d: _zip_bytes({"NGSIM.csv": d})[:5000]),
], ids=["truncated gz", "corrupt gz", "plain text named .gz", "truncated zip"])
def test_a_damaged_archive_is_one_line_naming_the_file(tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content(NGSIM_SAMPLE.read_bytes()))
    with pytest.raises(DataError, match=rf"{name.replace('.', '[.]')}: cannot decompress: .*damaged or truncated"):
        read_trajectories(path)


def _ngsim_export(sep: str, decimal: str, bom: bool = False, newline: str = "\n"):
    def make(path: Path) -> Path:
        text = pd.read_csv(NGSIM_SAMPLE).to_csv(sep=sep, decimal=decimal, index=False, lineterminator=newline)
        path.write_bytes(b"\xef\xbb\xbf" * bom + text.encode())
        return path
    return make


def _ute_plain(path: Path) -> Path:
    return write_csv(ute_frame([{"id": 1, "x0": 0.0, "v": 20.0, "lane": 1, "n": 48}]), path)


def _ute_export(path: Path) -> Path:
    path.write_text(pd.read_csv(_ute_plain(path)).to_csv(sep=";", decimal=",", index=False))
    return path


@pytest.mark.parametrize("make, plain", [
    (_ngsim_export(";", ","), None),
    (_ngsim_export(";", "."), None),
    (_ngsim_export("\t", ".", bom=True, newline="\r\n"), None),
    (_ute_export, _ute_plain),
], ids=["semicolon, decimal comma", "semicolon", "tab, BOM, CRLF", "UTE semicolon, decimal comma"])
def test_european_exports_read_as_the_comma_file(tmp_path, sample, make, plain):
    """They were refused: "cannot detect the format: line 1 has 1 whitespace fields ... no comma header"."""
    (tmp_path / "export").mkdir()
    (tmp_path / "plain").mkdir()
    got = read_trajectories(make(tmp_path / "export" / "NGSIM.csv"))
    _same(got, sample if plain is None else read_trajectories(plain(tmp_path / "plain" / "NGSIM.csv")))


def test_a_thousands_separator_in_a_tab_export_is_refused_not_read_as_decimals(tmp_path):
    """``1,001`` in a tab file was taken for a decimal comma: vehicle 1001 read as 1.001, i.e. vehicle 1."""
    df = pd.read_csv(_ute_plain(tmp_path / "plain.csv"))
    df["VehicleID"] = (df["VehicleID"] + 1000).map("{:,}".format)
    path = tmp_path / "export.tsv"
    path.write_text(df.to_csv(sep="\t", index=False))
    with pytest.raises(DataError, match=r"export\.tsv: column 'VehicleID', row 1 \(line 2\): non-numeric value "
                                        r"'1,001'$"):
        read_trajectories(path)


def test_a_repeated_header_and_rows_of_empty_cells_are_dropped_with_a_note(tmp_path, sample):
    """Concatenated exports repeat the header; a spreadsheet's empty rows are delimiters only. Both were
    refused ("non-numeric value 'Vehicle_ID'"; "missing/NaN ... looks cut short")."""
    lines = NGSIM_SAMPLE.read_text().splitlines()
    path = tmp_path / "NGSIM.csv"
    path.write_text("\n".join(lines[:2001] + [lines[0]] + lines[2001:] + ["," * 24, ",,,"]) + "\n")
    df, rep = read_trajectories(path)
    pd.testing.assert_frame_equal(df, sample[0])
    assert rep.notes[:2] == ["NGSIM.csv: 1 repeated header line(s) dropped (concatenated exports?), first at line 2002",
                             "NGSIM.csv: 2 row(s) of empty cells only dropped, first at line 5003"]
    assert rep.notes[2:] == sample[1].notes
    assert rep.rows_read == sample[1].rows_read



@pytest.fixture(scope="module")
def large() -> pd.DataFrame:
    """The NGSIM reader's SI table of the sample, 20 times over with shifted vehicle ids (100 k rows)."""
    one, _ = _read_ngsim_csv(NGSIM_SAMPLE, ReaderOptions(), DataReport())
    return pd.concat([one.assign(vehicle_id=one["vehicle_id"] + 10_000 * k) for k in range(20)], ignore_index=True)


def _peak_ratio(table: pd.DataFrame, step) -> tuple[object, float]:
    """``step()``'s result and its peak of traced (numpy and Python) allocations over the table's size."""
    tracemalloc.start()
    try:
        out = step()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return out, peak / table.memory_usage(deep=True).sum()


def test_mirroring_a_large_recording_holds_one_copy_of_the_table(large):
    """A full NGSIM file has ~11 M rows. The direction check sorted a copy of the whole table and built two
    Python strings per row (1 M rows: 12 s of a 39 s read); it now sorts row numbers and names each recording
    once. Every track turned to move backwards, so that every row is mirrored (back to the table): 2.74x before."""
    backwards = large.assign(x=-large["x"] - large["length"], y=-large["y"])
    out, ratio = _peak_ratio(large, lambda: _mirror_backward(backwards, DataReport()))
    np.testing.assert_allclose(out["x"], large["x"], atol=1e-9)
    np.testing.assert_allclose(out["y"], large["y"], atol=1e-9)
    assert ratio < 2.3


def test_harmonising_a_large_recording_copies_the_table_less(large):
    """Gap filling concatenated the new rows and sorted the whole table again (two more copies); the lane
    columns, the x offset and the canonical cast each copied every column to add or replace one: 2.65x before."""
    (df, rep), ratio = _peak_ratio(large, lambda: harmonise_table(large, ReaderOptions(), DataReport(), "large"))
    assert (rep.gaps_filled, rep.rows_interpolated, len(df)) == (20 * 45, 20 * 85, 20 * 5_085)   # the sample's x 20
    assert ratio < 2.4


@pytest.mark.parametrize("check", ["speed units", "direction of travel"])
def test_the_ute_checks_of_a_large_recording_copy_no_table(large, check):
    """The UTE reader's speed-unit and direction checks each sorted a copy of the table (and made a Python str
    per row of recording): 0.93x and 1.72x the table at peak, the direction check the peak of a 1 M-row read."""
    step = {"speed units": lambda: _check_speed_units(large, Path("large.csv"), "v"),
            "direction of travel": lambda: _check_direction_of_travel(large, Path("large.csv"))}[check]
    _, ratio = _peak_ratio(large, step)
    assert ratio < 0.8
