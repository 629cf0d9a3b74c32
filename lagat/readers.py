"""Readers: NGSIM (.txt and combined CSV) and UTE-style CSV -> the canonical table (DESIGN §3) + DataReport.

SUMO recordings in the NGSIM/UTE layouts (``sim_bridge.record``) go through exactly this code.
Every reader checks its columns against the file (naming file, column, first bad row and value), converts to
SI centre positions, then runs the shared harmonisation (``lagat.harmonise``).
"""
from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from . import harmonise
from .formats import FEET, NGSIM_CSV_COLUMNS, NGSIM_TXT_COLUMNS, UTE_ALIASES, UTE_FPS, ute_field_problem
from .quality import QualityConfig, clear_absent_leaders, quality_filter
from .report import DataError, DataReport, require_file
from .schema import CANONICAL_COLUMNS, FRAME_RATE_HZ, to_canonical
from .textfile import (csv_dialect, delimiter, first_line, inner_name, line_count, nonblank_line_numbers,
                       open_binary, require_text, tail_line)

FORMATS = ("ngsim_txt", "ngsim_csv", "ute")
MIN_SOURCE_HZ, MAX_SOURCE_HZ = 1.0, 100.0    # a source rate outside this is a unit error (ms taken as s)


@dataclass(frozen=True)
class LaneRoles:
    """Dataset knowledge about a site's lanes (lane numbers 1 = leftmost); merge_lanes None: not by lane number."""

    merge_lanes: tuple[int, ...] | None
    lane_count: int


# Sites by a normalised key (lower case, letters and digits only). US-101: 1-5 mainline, 6 auxiliary,
# 7 on-ramp, 8 off-ramp (merge/acceleration/ramp lanes 6, 7, 8 — DESIGN §4 counts ramp lanes, and the
# simulator's LaneMap marks the off-ramp as a ramp lane too); I-80: 1-6 mainline (1 = HOV), 7 on-ramp.
# SQM-W-1 / SQM-W-2 (UTE): 5 lanes per carriageway, as the networks' LaneMap counts them (the closed loop's
# lane_count); without them a recording that leaves lane 5 empty got lane_count 4 (lane/lane_count shifted).
# Their merge flags come per row with the UTE files (IsMergeLane, from the network): none here.
LANE_ROLES: dict[str, LaneRoles] = {
    "us101": LaneRoles(merge_lanes=(6, 7, 8), lane_count=8),
    "i80": LaneRoles(merge_lanes=(7,), lane_count=7),
    "sqmw1": LaneRoles(merge_lanes=None, lane_count=5),
    "sqmw2": LaneRoles(merge_lanes=None, lane_count=5),
}


@dataclass
class ReaderOptions:
    """Options of `read_trajectories` (all optional).

    location / recording: override the tags (default: from the data or the file name).
    merge_lanes: lane numbers that are merge/acceleration/ramp lanes (overrides the site table).
    aliases: UTE column aliases, canonical name -> spellings, merged in front of ``formats.UTE_ALIASES`` (--ute-alias).
    units: UTE only, "m" (default) or "ft" (feet data are converted; feet declared as metres is detected).
    fps: UTE source frame rate when the file has no time column.
    on_bad: "error" (default) stops at the first bad value; "drop" rejects bad rows, counted by reason.
    resample: "linear" (default, exact grid times) or "nearest" (paper eq. 5 literally) for 24 fps data.
    max_gap: gaps of at most this many 10 Hz frames are interpolated; longer gaps split the track.
    x_offset: shift x per location so that x >= 0 (paper eq. 6).
    quality: a `QualityConfig` to run the optional quality filter (off by default: raw data, as the paper).
    """

    location: str | None = None
    recording: str | None = None
    merge_lanes: list[int] | None = None
    aliases: dict[str, list[str]] | None = None
    units: str = "m"
    fps: float = UTE_FPS
    on_bad: str = "error"
    resample: str = "linear"
    max_gap: int = 3
    x_offset: bool = True
    quality: QualityConfig | None = None
    default_length_m: float = 4.5
    default_width_m: float = 1.8
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.on_bad not in ("error", "drop"):
            raise ValueError(f"on_bad must be 'error' or 'drop', not {self.on_bad!r}")
        if self.units not in ("m", "ft"):
            raise ValueError(f"units must be 'm' or 'ft', not {self.units!r}")
        if isinstance(self.quality, dict):
            self.quality = QualityConfig(**self.quality)
        for name, spellings in (self.aliases or {}).items():
            problem = ute_field_problem(name)
            if problem is not None:
                raise ValueError(f"aliases (--ute-alias): {problem}")
            if not isinstance(spellings, (list, tuple)) or not all(isinstance(c, str) for c in spellings):
                raise ValueError(f"aliases[{name!r}]: expected a list of column names, got {spellings!r}")


def site_key(location: str) -> str:
    return re.sub(r"[^a-z0-9]", "", str(location).lower())


def default_location(path: Path) -> str:
    """Location from the path: a known NGSIM site named in it, else the file stem without ``_seed<N>``."""
    for part in reversed(path.parts):
        key = site_key(part)
        for site in ("us101", "i80"):
            if site in key:
                return {"us101": "us-101", "i80": "i-80"}[site]
    return re.sub(r"_seed\d+(_.*)?$", "", inner_name(path).stem)


def option_hint(name: str, value: str | None = None) -> str:
    """A reader option as both kinds of caller write it, ``format='ute' (--format ute)``: the messages reach
    users of the Python API and of the CLIs (``lagat.data``, ``lagat.train``, ``lagat.evaluate``) alike."""
    flag = f"--{name.replace('_', '-')}"
    return f"{name}= ({flag})" if value is None else f"{name}={value!r} ({flag} {value})"


def detect_format(path: str | Path) -> str:
    """Format from the content: 18 numeric whitespace fields (NGSIM .txt) or header names (CSV, delimited by
    ``,`` ``;`` or tab)."""
    path = Path(path)
    first = first_line(path)
    if not first.strip():
        raise DataError(f"{path}: empty file")
    tokens = first.split()
    if len(tokens) == len(NGSIM_TXT_COLUMNS) and all(_is_number(t) for t in tokens):
        return "ngsim_txt"
    sep = delimiter(first)
    if sep in first:
        cols = {c.strip().strip('"').lower() for c in first.split(sep)}
        # by majority, so that a file missing a column still reaches the reader that names the column
        ngsim = {c.lower() for c in NGSIM_CSV_COLUMNS}
        if len(cols & ngsim) >= 0.6 * len(ngsim):
            return "ngsim_csv"
        ute_hits = sum(_ute_field_of(cols, name) for name in UTE_ALIASES)
        if _ute_field_of(cols, "vehicle_id") and ute_hits >= 4:
            return "ute"
        raise DataError(f"{path}: cannot detect the format from the header {sorted(cols)[:8]}...; "
                        f"pass {option_hint('format')} one of {FORMATS}")
    raise DataError(f"{path}: cannot detect the format: line 1 has {len(tokens)} whitespace fields "
                    f"(NGSIM .txt has {len(NGSIM_TXT_COLUMNS)} numbers) and no comma, semicolon or tab header")


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _ute_field_of(cols_lower: set[str], name: str, aliases: dict[str, list[str]] | None = None) -> bool:
    names = (aliases or UTE_ALIASES)[name]
    return any(a.lower() in cols_lower for a in names)


def read_trajectories(path: str | Path, format: str | None = None, **opts) -> tuple[pd.DataFrame, DataReport]:
    """Read one file into the harmonised canonical table (+ a ``segment`` column) and its DataReport."""
    path = Path(path)
    options = opts.pop("options", None) or ReaderOptions(**opts)
    require_file(path)
    require_text(path)
    fmt = format or detect_format(path)
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, not {fmt!r}")
    report = DataReport(files=[str(path)], formats=[fmt])
    reader = {"ngsim_txt": _read_ngsim_txt, "ngsim_csv": _read_ngsim_csv, "ute": _read_ute}[fmt]
    raw, derive = reader(path, options, report)
    return harmonise_table(raw, options, report, str(path), derive_neighbours=derive,
                           resample=fmt == "ute")


def harmonise_table(raw: pd.DataFrame, options: ReaderOptions, report: DataReport, source: str,
                    derive_neighbours: bool = False, resample: bool = False) -> tuple[pd.DataFrame, DataReport]:
    """Shared steps after a format reader: dedupe, resample, neighbours, quality, gaps, lanes, x offset.

    NGSIM layouts are 10 Hz by definition (frame = Frame_ID); UTE-style files are always resampled from
    their timestamps to the 10 Hz grid (exact, i.e. a no-op, for a 10 Hz file on the grid).
    """
    report.frame_rate_hz = _measured_rate(raw)
    df = harmonise.drop_duplicates(raw, report)
    rate = report.frame_rate_hz
    if resample and math.isfinite(rate) and not MIN_SOURCE_HZ <= rate <= MAX_SOURCE_HZ:
        raise DataError(f"{source}: column time: the median time step inside tracks is "
                        f"{1.0 / report.frame_rate_hz:g} s ({report.frame_rate_hz:g} Hz), outside "
                        f"{MIN_SOURCE_HZ:g}-{MAX_SOURCE_HZ:g} Hz: times must be seconds (milliseconds? divide by 1000)")
    if resample:
        harmonise.check_time_steps(df, source)
        df = harmonise.resample_to_grid(df, report, options.resample, report.frame_rate_hz)
        df = harmonise.drop_duplicates(df, report)
    if derive_neighbours:
        df = harmonise.derive_neighbours(df)
    if options.quality is not None:
        df = quality_filter(df, options.quality, report)
    df = harmonise.fill_gaps(df, report, options.max_gap)
    if options.quality is not None:
        df = clear_absent_leaders(df, report)
    df = _lane_info(df, options, report)
    if options.x_offset:
        df = harmonise.apply_x_offset(df, report)
    df = df.drop(columns=[c for c in ("_line",) if c in df])
    canon = to_canonical(df, source)
    canon["segment"] = df["segment"].to_numpy(dtype=np.int64)
    report.summarise(canon)
    return canon, report


def _measured_rate(df: pd.DataFrame) -> float:
    """Median time step inside tracks, as a rate (the source rate before resampling)."""
    if len(df) < 2:
        return float("nan")
    s = df.sort_values(["location", "recording", "vehicle_id", "t"], kind="stable")
    same = (s["vehicle_id"].to_numpy()[1:] == s["vehicle_id"].to_numpy()[:-1]) & \
           (s["recording"].to_numpy()[1:] == s["recording"].to_numpy()[:-1])
    dt = np.diff(s["t"].to_numpy(dtype=float))[same]
    dt = dt[dt > 0]
    return round(float(1.0 / np.median(dt)), 6) if len(dt) else float("nan")


def _lane_info(df: pd.DataFrame, options: ReaderOptions, report: DataReport) -> pd.DataFrame:
    """lane_count (the paper's l_max) and is_merge_lane from the options, the site table, or the data."""
    df = df.copy(deep=False)          # the two columns added here only (copy-on-write: the caller's stays as is)
    obs_max = df.groupby(["location", "recording"], observed=True)["lane"].transform("max").to_numpy()
    codes, uniques = pd.factorize(df["location"])
    site = np.array([site_key(u) for u in uniques], dtype=object)[codes]
    counts = {key: role.lane_count for key, role in LANE_ROLES.items()}
    table_count = np.array([counts.get(site_key(u), 0) for u in uniques], dtype=np.int64)[codes]
    if ((table_count > 0) & (obs_max > table_count)).any():
        report.notes.append("lanes above the site table's lane count found; lane_count raised to them")
    inferred = sorted(str(u) for u in uniques if site_key(u) not in LANE_ROLES)
    if inferred:      # a short or quiet recording that leaves the top lane empty shifts every lane feature
        report.notes.append(f"lane_count of {', '.join(inferred)} (a site the readers do not know) is the highest "
                            "lane number each recording uses: below the road's where a recording leaves its top "
                            "lane empty")
    df["lane_count"] = np.maximum(table_count, obs_max).astype(np.int64)
    if options.merge_lanes is not None:
        df["is_merge_lane"] = df["lane"].isin(list(options.merge_lanes)).to_numpy()
    elif "is_merge_lane" not in df or df["is_merge_lane"].isna().all():
        merge = np.zeros(len(df), dtype=bool)
        for key, role in LANE_ROLES.items():
            merge |= (site == key) & df["lane"].isin(role.merge_lanes or ()).to_numpy()
        df["is_merge_lane"] = merge
        known = {key for key, role in LANE_ROLES.items() if role.merge_lanes is not None}
        unknown = sorted(str(u) for u in uniques if site_key(u) not in known)
        if unknown:   # e.g. an NGSIM-layout file (no merge column) of a site the table does not know
            report.notes.append(f"no merge-lane information for {', '.join(unknown)}: every lane taken as a normal "
                                "lane (pass merge_lanes= / --merge-lanes)")
    return df


# ------------------------------------------------------------------------------------------- checks
def _shown(value) -> str:
    """A cell as the message shows it: text quoted, numbers plain (not ``np.float64(nan)``)."""
    return repr(value) if isinstance(value, str) else str(value.item() if isinstance(value, np.generic) else value)


def _numeric(raw: pd.DataFrame, columns: list[str], path: Path, options: ReaderOptions,
             report: DataReport) -> pd.DataFrame:
    """Coerce ``columns`` to numbers; a non-numeric or NaN value is an error naming file, column and row.

    With ``on_bad="drop"`` the bad rows are removed instead, each counted under its reason.
    """
    bad_rows = np.zeros(len(raw), dtype=bool)
    for col in columns:
        s = raw[col]
        num = s if pd.api.types.is_numeric_dtype(s) else pd.to_numeric(s, errors="coerce")
        num = num.astype(float)
        non_numeric = (num.isna() & s.notna()).to_numpy()
        missing = ~np.isfinite(num.to_numpy()) & ~non_numeric
        for kind, mask in (("non-numeric", non_numeric), ("missing/NaN", missing)):
            if mask.any():
                if options.on_bad == "error":
                    r = int(np.flatnonzero(mask)[0])
                    cut = _cut_short(path) if kind == "missing/NaN" and r == len(raw) - 1 else ""
                    raise DataError(f"{path}: column {col!r}, row {r + 1} (line {int(raw['_line'].iloc[r])}): "
                                    f"{kind} value {_shown(s.iloc[r])}{cut}")
                report.reject(f"{kind} {col}", int((mask & ~bad_rows).sum()))
                bad_rows |= mask
        raw[col] = num
    if bad_rows.any():
        raw = raw.loc[~bad_rows].reset_index(drop=True)
    return raw


def _check_values(raw: pd.DataFrame, rules: list[tuple[str, np.ndarray, str]], path: Path,
                  options: ReaderOptions, report: DataReport) -> pd.DataFrame:
    """Apply (column, bad-mask, why) rules: error on the first bad row, or drop and count."""
    bad_rows = np.zeros(len(raw), dtype=bool)
    for col, mask, why in rules:
        if mask.any():
            if options.on_bad == "error":
                r = int(np.flatnonzero(mask)[0])
                raise DataError(f"{path}: column {col!r}, line {int(raw['_line'].iloc[r])}: {why} "
                                f"(value {_shown(raw[col].iloc[r])})")
            report.reject(f"{col}: {why}", int((mask & ~bad_rows).sum()))
            bad_rows |= mask
    return raw.loc[~bad_rows].reset_index(drop=True) if bad_rows.any() else raw


def _cut_short(path: Path) -> str:
    """A note for a file whose last line holds fewer fields than its first (the header, or an NGSIM .txt row):
    a copy or download stopped mid-row, whose missing cells read as NaN; else "". Fields are split as the first
    line is (its delimiter for a header, whitespace for a line of numbers); a plain file's two ends are read."""
    head, end = first_line(path).strip(), tail_line(path)
    sep = None if all(_is_number(t) for t in head.split()) else delimiter(head)
    fields, wanted = _field_count(end, sep), _field_count(head, sep)
    if fields >= wanted:
        return ""
    return (f"; the file's last line has {fields} fields, its {'header' if sep else 'first line'} {wanted}: it "
            "looks cut short (a truncated file)")


def _field_count(line: str, sep: str | None) -> int:
    return len(next(csv.reader([line], delimiter=sep))) if sep else len(line.split())


def _line_numbers(path: Path, n_rows: int, header_lines: int) -> np.ndarray:
    """The file line (1-based) of each data row. pandas skips blank and whitespace-only lines, so the row index
    gives the line only without them; with them the lines are counted (the file is read once more). Both passes
    stream the file: a full NGSIM file is ~1.5 GB."""
    simple = np.arange(header_lines + 1, header_lines + 1 + n_rows)
    newlines, ends_with_newline = line_count(path)
    if newlines + (not ends_with_newline) == header_lines + n_rows:    # no line was skipped
        return simple
    numbers = np.fromiter(nonblank_line_numbers(path), dtype=np.int64)[header_lines:]
    return numbers if len(numbers) == n_rows else simple    # e.g. quoted line breaks: keep the row-based count


def _read_table(path: Path, **kw) -> pd.DataFrame:
    """``read_csv`` on the file's decompressed bytes (`textfile.open_binary`: what the sniffing saw)."""
    try:
        with open_binary(path) as fh:
            df = pd.read_csv(fh, **kw)
    except pd.errors.EmptyDataError:
        raise DataError(f"{path}: empty file") from None
    except (pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot parse: {exc}") from None
    if df.empty:
        raise DataError(f"{path}: no data rows")
    return df


def _read_csv_rows(path: Path, report: DataReport) -> pd.DataFrame:
    """A CSV file's data rows with their file lines (``_line``), delimiter and decimal mark sniffed. A header
    repeated mid-file (concatenated exports) and rows of empty cells only (a spreadsheet's empty rows) are no
    data: dropped, with a note, as pandas drops blank lines."""
    raw = _read_table(path, low_memory=False, **csv_dialect(path))
    raw["_line"] = _line_numbers(path, len(raw), 1)
    first = raw.iloc[:, 0]
    cells = raw.columns.drop("_line")
    header = np.zeros(len(raw), dtype=bool)
    if not pd.api.types.is_numeric_dtype(first):
        maybe = (first.astype("string").str.strip() == str(cells[0]).strip()).fillna(False).to_numpy(dtype=bool)
        if maybe.any():
            names = pd.Series([str(c).strip() for c in cells], index=cells, dtype="string")
            header[maybe] = raw.loc[maybe, cells].astype("string").apply(lambda c: c.str.strip()).eq(names) \
                .all(axis=1).to_numpy()
    empty = first.isna().to_numpy(copy=True)
    if empty.any():
        empty[empty] = raw.loc[empty, cells].isna().all(axis=1).to_numpy()
    for mask, what in ((header, "repeated header line(s) dropped (concatenated exports?)"),
                       (empty, "row(s) of empty cells only dropped")):
        if mask.any():
            report.notes.append(f"{path.name}: {int(mask.sum())} {what}, first at line "
                                f"{int(raw['_line'].to_numpy()[mask][0])}")
    drop = header | empty
    if drop.all():
        raise DataError(f"{path}: no data rows")
    return raw.loc[~drop].reset_index(drop=True) if drop.any() else raw


# ------------------------------------------------------------------------------------------- NGSIM
NGSIM_NUMERIC = ["Vehicle_ID", "Frame_ID", "Global_Time", "Local_X", "Local_Y", "v_length", "v_Width",
                 "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding", "Following", "Space_Headway"]


def _read_ngsim_txt(path: Path, options: ReaderOptions, report: DataReport) -> tuple[pd.DataFrame, bool]:
    first = first_line(path)
    marks = [name for mark, name in ((",", "commas"), (";", "semicolons")) if mark in first]
    if marks:
        raise DataError(f"{path}: not an NGSIM .txt file: line 1 has {marks[0]} (it has a header: looks like a UTE "
                        f"or NGSIM CSV file)")
    raw = _read_table(path, sep=r"\s+", header=None, engine="c", low_memory=False)
    if raw.shape[1] != len(NGSIM_TXT_COLUMNS):
        raise DataError(f"{path}: NGSIM .txt needs {len(NGSIM_TXT_COLUMNS)} whitespace columns, "
                        f"found {raw.shape[1]} (line 1)")
    raw.columns = NGSIM_TXT_COLUMNS
    raw = raw.rename(columns={"v_Length": "v_length"})
    raw["_line"] = _line_numbers(path, len(raw), 0)
    report.rows_read += len(raw)
    raw = _numeric(raw, NGSIM_NUMERIC, path, options, report)
    location = options.location or default_location(path)
    recording = pd.Series(options.recording or inner_name(path).stem, index=raw.index, dtype="string")
    return _ngsim_to_si(raw, pd.Series(location, index=raw.index, dtype="string"), recording, path,
                        options, report), False


def _recording_tags(offset_ms: np.ndarray) -> np.ndarray:
    """Readable recording tag from Global_Time - 100*Frame_ID (ms): UTC start time when plausible."""
    uniq, inv = np.unique(offset_ms, return_inverse=True)
    tags = []
    for off in uniq:
        if 8.0e11 < off < 1.9e12:  # 1995..2030 in ms since the epoch
            tags.append(pd.Timestamp(int(off), unit="ms", tz="UTC").strftime("%Y%m%dT%H%M%SZ"))
        else:
            tags.append(f"t0_{int(off)}ms")
    return np.asarray(tags, dtype=object)[inv]


def _read_ngsim_csv(path: Path, options: ReaderOptions, report: DataReport) -> tuple[pd.DataFrame, bool]:
    raw = _read_csv_rows(path, report)
    lower = {c.strip().lower(): c for c in raw.columns.drop("_line")}
    need = [c for c in NGSIM_CSV_COLUMNS if c in NGSIM_NUMERIC + ["Location"]]
    missing = [c for c in need if c.lower() not in lower]
    if missing:
        looks_ute = _ute_field_of(set(lower), "vehicle_id") and _ute_field_of(set(lower), "x")
        hint = f"; the header looks like a UTE file: use {option_hint('format', 'ute')}" if looks_ute else ""
        raise DataError(f"{path}: NGSIM CSV column(s) {missing} missing (columns found: "
                        f"{list(raw.columns.drop('_line'))[:10]}...){hint}")
    raw = raw.rename(columns={lower[c.lower()]: c for c in need})
    report.rows_read += len(raw)
    raw = _numeric(raw, NGSIM_NUMERIC, path, options, report)
    loc_col = raw["Location"].astype("string")
    bad_loc = loc_col.isna().to_numpy()
    raw = _check_values(raw, [("Location", bad_loc, "missing location")], path, options, report)
    location = pd.Series(options.location, index=raw.index, dtype="string") if options.location \
        else raw["Location"].astype("string").str.strip()
    offset = raw["Global_Time"].to_numpy(dtype=np.int64) - 100 * raw["Frame_ID"].to_numpy(dtype=np.int64)
    recording = pd.Series(_recording_tags(offset), index=raw.index, dtype="string")
    if options.recording:
        recording = options.recording + "/" + recording
    # a two-way site (an arterial: Direction 2 NB / 4 SB) mixes the directions in one recording: each
    # direction is its own recording, so that scenes never mix them (as the UTE reader splits Direction)
    if "direction" in lower:
        direction = pd.to_numeric(raw[lower["direction"]], errors="coerce")
        multi = direction.groupby(location.to_numpy()).transform("nunique").to_numpy() > 1
        if multi.any():
            tag = "/dir" + direction.astype("Int64").astype("string").fillna("NA")
            recording = recording.where(~multi, recording + tag)
            for loc in sorted(location[multi].unique()):
                dirs = sorted(int(d) for d in direction[multi & (location == loc).to_numpy()].dropna().unique())
                report.notes.append(f"{loc}: recordings split by the Direction column ({', '.join(map(str, dirs))})")
    df = _ngsim_to_si(raw, location, recording, path, options, report)
    del raw, location, recording                # the file's table (~200 MiB a million rows), not needed on
    return _mirror_backward(df, report), False


def _track_order(df: pd.DataFrame, time_col: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, pd.DataFrame]:
    """The rows in track and time order, without sorting a copy of the table (a full NGSIM file has ~11 M rows,
    and its string columns made a Python str per row): the sorting row numbers, whether each sorted row
    continues the track of the one before, each row's (location, recording) code and those pairs by code."""
    by_pair = df.groupby(["location", "recording"], sort=False, observed=True)
    pair = by_pair.ngroup().to_numpy()
    order = np.lexsort((df[time_col].to_numpy(), df["vehicle_id"].to_numpy(), pair))
    vid, pair_sorted = df["vehicle_id"].to_numpy()[order], pair[order]
    same = (vid[1:] == vid[:-1]) & (pair_sorted[1:] == pair_sorted[:-1])
    return order, same, pair, by_pair.size().index.to_frame(index=False)


def _mirror_backward(df: pd.DataFrame, report: DataReport) -> pd.DataFrame:
    """A recording whose vehicles move towards -Local_Y (the opposite direction of a two-way site) is mirrored
    (x = -Local_Y, y = -Local_X) so that x increases along travel; its centre is half a length behind the
    front along travel: x = -(x_front_centre + length/2) - length/2 = -x - length."""
    order, same, pair, pairs = _track_order(df, "frame")
    if not same.any():
        return df
    # decided per location and direction (the recordings of one direction together: a recording may hold a
    # single row of it), per location and recording where the file has one direction; the names are made
    # once per recording, not per row (a million rows took seconds)
    names = pairs["location"].astype(str) + "/" + pairs["recording"].astype(str).str.replace(
        r"^.*/dir([^/]+)$", r"Direction \1", regex=True)
    group_of_pair, groups = pd.factorize(names)
    group = group_of_pair[pair]
    med = pd.Series(np.diff(df["x"].to_numpy()[order])[same]).groupby(group[order][1:][same]).median()
    back_codes = med.index[med < 0].to_numpy()
    if not len(back_codes):
        return df
    back = sorted(groups[back_codes])
    rows = np.isin(group, back_codes)
    df = df.copy()
    df.loc[rows, "x"] = -df.loc[rows, "x"] - df.loc[rows, "length"]
    df.loc[rows, "y"] = -df.loc[rows, "y"]
    report.notes.append(f"{', '.join(back)}: vehicles move towards -Local_Y: mirrored (x = -Local_Y, "
                        "y = -Local_X) so that x increases along travel")
    return df


def _ngsim_to_si(raw: pd.DataFrame, location: pd.Series, recording: pd.Series, path: Path,
                 options: ReaderOptions, report: DataReport) -> pd.DataFrame:
    """NGSIM feet, front centre -> SI, vehicle centre; y = Local_X (lateral), x = Local_Y - length/2."""
    frac_frame = raw["Frame_ID"].to_numpy() % 1 != 0
    rules = [
        ("Frame_ID", (raw["Frame_ID"].to_numpy() < 0) | frac_frame, "frame must be a non-negative integer"),
        ("Vehicle_ID", raw["Vehicle_ID"].to_numpy() <= 0, "vehicle id must be a positive integer"),
        ("Lane_ID", raw["Lane_ID"].to_numpy() < 1, "lane id must be >= 1"),
        ("v_length", raw["v_length"].to_numpy() <= 0, "vehicle length must be > 0"),
        ("v_Width", raw["v_Width"].to_numpy() <= 0, "vehicle width must be > 0"),
        ("v_Vel", raw["v_Vel"].to_numpy() < 0, "negative speed"),
    ]
    raw = _check_values(raw.assign(_loc=location.to_numpy(), _rec=recording.to_numpy()), rules, path,
                        options, report)
    med_len = float(np.median(raw["v_length"].to_numpy()))
    if med_len < 8.0:
        raise DataError(f"{path}: column 'v_length': median vehicle length {med_len:.2f} is not plausible in "
                        f"feet (cars are ~15 ft): the file looks like metres, but NGSIM layouts are feet")
    length = raw["v_length"].to_numpy(dtype=float) * FEET
    front = raw["Local_Y"].to_numpy(dtype=float) * FEET
    lead = raw["Preceding"].to_numpy(dtype=np.int64)
    df = pd.DataFrame({
        "location": raw["_loc"].astype("string").array,        # not .to_numpy(): a Python str per row
        "recording": raw["_rec"].astype("string").array,
        "vehicle_id": raw["Vehicle_ID"].to_numpy(dtype=np.int64),
        "frame": raw["Frame_ID"].to_numpy(dtype=np.int64),
        "t": raw["Frame_ID"].to_numpy(dtype=float) / FRAME_RATE_HZ,
        "x": front - length / 2,
        "y": raw["Local_X"].to_numpy(dtype=float) * FEET,
        "v": raw["v_Vel"].to_numpy(dtype=float) * FEET,
        "a": raw["v_Acc"].to_numpy(dtype=float) * FEET,
        "lane": raw["Lane_ID"].to_numpy(dtype=np.int64),
        "length": length,
        "width": raw["v_Width"].to_numpy(dtype=float) * FEET,
        "leader_id": lead,
        "follower_id": raw["Following"].to_numpy(dtype=np.int64),
        "leader_gap": np.where(lead != 0, raw["Space_Headway"].to_numpy(dtype=float) * FEET, 0.0),
        "vclass": raw["v_Class"].to_numpy(dtype=np.int64),
        "_line": raw["_line"].to_numpy(),
    })
    df["location"] = df["location"].astype("string")
    df["recording"] = df["recording"].astype("string")
    return df


# ------------------------------------------------------------------------------------------- UTE
def _resolve_aliases(columns: list[str], aliases: dict[str, list[str]]) -> dict[str, str]:
    """Canonical field -> the file's column, exact spelling first, then case-insensitive."""
    exact = set(columns)
    lower = {c.strip().lower(): c for c in columns}
    found: dict[str, str] = {}
    for name, spellings in aliases.items():
        for s in spellings:
            if s in exact:
                found[name] = s
                break
        else:
            for s in spellings:
                if s.lower() in lower:
                    found[name] = lower[s.lower()]
                    break
    return found


def _read_ute(path: Path, options: ReaderOptions, report: DataReport) -> tuple[pd.DataFrame, bool]:
    aliases = {k: list(v) for k, v in UTE_ALIASES.items()}
    for k, v in (options.aliases or {}).items():
        aliases[k] = list(v) + [a for a in aliases.get(k, []) if a not in v]
    raw = _read_csv_rows(path, report)
    col = _resolve_aliases(list(raw.columns.drop("_line")), aliases)
    required = ["vehicle_id", "x", "y", "lane"]
    missing = [r for r in required if r not in col]
    if "time" not in col and "frame" not in col:
        missing.append("time|frame")
    if missing:
        lower = {c.lower() for c in raw.columns}
        hint = f"; the header looks like NGSIM: use {option_hint('format', 'ngsim_csv')}" \
            if {"local_x", "local_y"} <= lower else ""
        tried = {m: aliases.get(m, aliases.get("time", [])) for m in missing}
        fields = [m.split("|")[0] for m in missing]       # time|frame: either one names the time
        flags = " ".join(f"--ute-alias {f}=COLUMN" for f in fields)
        given = ", ".join(f"{f!r}: ['COLUMN']" for f in fields)
        found = list(raw.columns.drop("_line"))[:12]
        raise DataError(f"{path}: UTE column(s) missing for {missing} (aliases tried: {tried}; columns found: "
                        f"{found}); name the file's column: aliases={{{given}}} ({flags}){hint}")
    report.rows_read += len(raw)
    numeric = [col[k] for k in ("vehicle_id", "frame", "time", "x", "y", "speed", "accel", "lane", "length",
                                "width", "vclass", "leader_id", "follower_id", "leader_gap", "direction")
               if k in col]
    raw = _numeric(raw, numeric, path, options, report)
    scale = FEET if options.units == "ft" else 1.0
    g = lambda k: raw[col[k]].to_numpy(dtype=float)  # noqa: E731
    if "time" in col:
        t = g("time")
        frame = np.rint(g("frame")) if "frame" in col else np.rint(t * options.fps)
    else:
        frame = np.rint(g("frame"))
        t = frame / options.fps
    rules = [(col.get("time", col.get("frame")), t < 0, "negative time"),
             (col["vehicle_id"], g("vehicle_id") <= 0, "vehicle id must be a positive integer"),
             (col["lane"], g("lane") < 1, "lane id must be >= 1")]
    if "frame" in col:
        rules.append((col["frame"], g("frame") < 0, "negative frame"))
    bad = np.zeros(len(raw), dtype=bool)
    for _, m, _ in rules:
        bad |= m
    raw = _check_values(raw, rules, path, options, report)
    t, frame = t[~bad], frame[~bad]
    n = len(raw)
    notes = report.notes
    length = g("length") * scale if "length" in col else np.full(n, options.default_length_m)
    width = g("width") * scale if "width" in col else np.full(n, options.default_width_m)
    if "length" not in col or "width" not in col:
        notes.append(f"no vehicle length/width column: defaults {options.default_length_m} x "
                     f"{options.default_width_m} m used")
    if "length" in col and options.units == "m" and np.median(length) > 9.0:
        raise DataError(f"{path}: column {col['length']!r}: median vehicle length {np.median(length):.2f} m "
                        f"is not plausible (cars are ~4.5 m): the data look like feet; "
                        f"pass {option_hint('units', 'ft')}")
    location = options.location or default_location(path)
    recording = np.full(n, options.recording or inner_name(path).stem, dtype=object)
    if "direction" in col:
        d = g("direction").astype(np.int64)
        if len(np.unique(d)) > 1:
            recording = (pd.Series(recording) + "/dir" + pd.Series(d).astype(str)).to_numpy(dtype=object)
    df = pd.DataFrame({
        "location": pd.array(np.full(n, location, dtype=object), dtype="string"),
        "recording": pd.array(recording, dtype="string"),
        "vehicle_id": g("vehicle_id").astype(np.int64),
        "frame": frame.astype(np.int64),
        "t": t,
        "x": g("x") * scale,
        "y": g("y") * scale,
        "lane": g("lane").astype(np.int64),
        "length": length,
        "width": width,
        "vclass": g("vclass").astype(np.int64) if "vclass" in col else np.zeros(n, dtype=np.int64),
        "_line": raw["_line"].to_numpy(),
    })
    df["v"] = g("speed") * scale if "speed" in col else np.nan
    df["a"] = g("accel") * scale if "accel" in col else np.nan
    derive = not ("leader_id" in col and "follower_id" in col)
    df["leader_id"] = g("leader_id").astype(np.int64) if not derive else 0
    df["follower_id"] = g("follower_id").astype(np.int64) if not derive else 0
    if derive:
        df["leader_gap"] = 0.0
        notes.append("leader/follower derived from lane + position (no LeaderID/FollowerID columns)")
    elif "leader_gap" in col:
        df["leader_gap"] = np.where(df["leader_id"] != 0, g("leader_gap") * scale, 0.0)
    else:
        df["leader_gap"] = _gap_from_positions(df)
    if "is_merge_lane" in col:
        df["is_merge_lane"] = g("is_merge_lane").astype(bool)
    # every column is in file order up to here; duplicates go before the time check, which they would fail
    df = harmonise.drop_duplicates(df, report)
    harmonise.check_time_steps(df, str(path))
    if "speed" not in col or "accel" not in col:
        df = _derive_kinematics(df)            # re-sorts the rows: only after the columns taken from `raw`
        notes.append("speed/acceleration derived from positions (no column in the file)")
    if "speed" in col and "x" in col:
        _check_speed_units(df, path, col["speed"])
    _check_direction_of_travel(df, path)
    return df, derive


def _derive_kinematics(df: pd.DataFrame) -> pd.DataFrame:
    """Speed and acceleration along x by finite differences inside each track (only when missing)."""
    df = harmonise.sort_tracks(df, "t")
    code = df.groupby(["location", "recording", "vehicle_id"], sort=False, observed=True).ngroup().to_numpy()
    for out, src in (("v", "x"), ("a", "v")):
        if df[out].notna().all():
            continue
        vals = df[src].to_numpy(dtype=float)
        t = df["t"].to_numpy(dtype=float)
        grad = np.full(len(df), np.nan)
        same = code[1:] == code[:-1]
        d = np.where(same, np.diff(vals) / np.maximum(np.diff(t), 1e-9), np.nan)
        fwd = np.r_[d, np.nan]
        bwd = np.r_[np.nan, d]
        grad = np.where(np.isnan(fwd), bwd, np.where(np.isnan(bwd), fwd, (fwd + bwd) / 2))
        df[out] = np.nan_to_num(grad, nan=0.0)
    return df


def _check_speed_units(df: pd.DataFrame, path: Path, speed_col: str) -> None:
    """Feet positions with m/s speeds (or the reverse) show as a ~3.28 ratio of dx/dt to speed."""
    order, same, _, _ = _track_order(df, "t")
    dt = np.diff(df["t"].to_numpy()[order])
    dx = np.abs(np.diff(df["x"].to_numpy()[order]))
    v = df["v"].to_numpy()[order][1:]
    ok = same & (dt > 0) & (v > 2.0)
    if ok.sum() < 20:
        return
    ratio = float(np.median(dx[ok] / dt[ok] / v[ok]))
    if not 0.6 < ratio < 1.6:
        raise DataError(f"{path}: column {speed_col!r}: speeds do not match the position changes "
                        f"(median |dx/dt| / speed = {ratio:.2f}); mixed units (feet vs metres)?")


def _check_direction_of_travel(df: pd.DataFrame, path: Path) -> None:
    """x must increase along travel (DESIGN §3); a recording moving towards -x needs its own transform."""
    order, same, pair, pairs = _track_order(df, "t")
    dx = np.diff(df["x"].to_numpy()[order])[same]
    if len(dx) == 0:
        return
    recording = pairs["recording"].astype(str).to_numpy()[pair[order][1:][same]]
    med = pd.Series(dx).groupby(recording).median()
    back = med[med < 0]
    if len(back):
        raise DataError(f"{path}: column x: vehicles of recording {back.index[0]!r} move towards -x; x must "
                        f"increase along travel (transform each direction of a two-way site first)")


def _gap_from_positions(df: pd.DataFrame) -> np.ndarray:
    """Front-to-front gap to the recorded leader at the same frame (0 when the leader is absent)."""
    key = df[["recording", "frame", "vehicle_id"]]
    front = df["x"].to_numpy() + df["length"].to_numpy() / 2
    idx = pd.MultiIndex.from_frame(key)
    lookup = pd.Series(front, index=idx)
    lookup = lookup[~lookup.index.duplicated()]
    q = pd.MultiIndex.from_arrays([df["recording"], df["frame"], df["leader_id"]])
    lead_front = lookup.reindex(q).to_numpy()
    gap = lead_front - front
    return np.where((df["leader_id"].to_numpy() != 0) & np.isfinite(gap), gap, 0.0)


def read_tables(paths: list[Path], format: str | None, reader_options: dict) -> tuple[pd.DataFrame, DataReport]:
    """Read and harmonise several files into one table; the x offset is applied per location over all."""
    tables, report, seen = [], None, {}
    opts = {**reader_options, "x_offset": False}
    for path in paths:
        df, rep = read_trajectories(path, format, **opts)
        for loc, rec in df[["location", "recording"]].drop_duplicates().itertuples(index=False):
            if (loc, rec) in seen:
                raise DataError(f"{path}: recording {loc}/{rec} also comes from {seen[loc, rec]}; tracks of two "
                                f"files would merge — give the files distinct names or recording tags")
            seen[loc, rec] = path
        tables.append(df)
        report = rep if report is None else report.merge(rep)
    df = pd.concat(tables, ignore_index=True)
    df = harmonise.drop_duplicates(df, report)
    if reader_options.get("x_offset", True):
        df = harmonise.apply_x_offset(df, report)
    df = harmonise.sort_tracks(df)
    report.summarise(df)
    return df, report


__all__ = ["read_tables", "read_trajectories", "detect_format", "ReaderOptions", "LANE_ROLES", "FORMATS",
           "CANONICAL_COLUMNS"]
