"""Reading and writing instances: the contest's ``.xlsx`` workbooks, CSV and JSON.

Every error names the file, the row and the column, so a user can fix the data:

    InstanceError: data.csv: row 7, column 'x': 'abc' is not a number
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import fields as dataclass_fields
from pathlib import Path
from typing import Any

import numpy as np

from .instance import MAX_COORD, Instance, InstanceError
from .params import ParameterError, Params, get_preset
from .paths import atomic_write, atomic_write_text

CSV_COLUMNS = ("id", "x", "y", "z", "kind", "problem")
OPTIONAL_COLUMNS = ("p",)  # per-station success probability of the correction (empty: the instance's p)
DATA_ENV = "UAVGBS_DATA"
GENERATED_PREFIX = "generated"


class _Row:
    """One raw input row and where it came from, for error messages."""

    __slots__ = ("where", "cells")

    def __init__(self, where: str, cells: Mapping[str, Any]):
        self.where = where  # "row 7"
        self.cells = cells


def _err(path: str, where: str, column: str | None, msg: str) -> InstanceError:
    col = f", column {column!r}" if column else ""
    return InstanceError(f"{path}: {where}{col}: {msg}")


def _number(path: str, row: _Row, col: str) -> float:
    raw = row.cells.get(col)
    if raw is None or (isinstance(raw, str) and not raw.strip()):
        raise _err(path, row.where, col, "empty cell, expected a number")
    if isinstance(raw, bool):
        raise _err(path, row.where, col, f"{raw!r} is not a number")
    try:
        value = float(raw)
    except (TypeError, ValueError):
        raise _err(path, row.where, col, f"{raw!r} is not a number") from None
    if not math.isfinite(value):
        raise _err(path, row.where, col, f"{raw!r} is not a finite number")
    return value


INT64_MIN, INT64_MAX = -2**63, 2**63 - 1


def _integer(path: str, row: _Row, col: str) -> int:
    raw = row.cells.get(col)
    value: int | None = None
    if isinstance(raw, int) and not isinstance(raw, bool):
        value = raw
    elif isinstance(raw, str):
        try:
            value = int(raw.strip())
        except ValueError:
            value = None
    if value is None:
        number = _number(path, row, col)
        if number != int(number):
            raise _err(path, row.where, col, f"{raw!r} is not an integer")
        value = int(number)
    if not INT64_MIN <= value <= INT64_MAX:
        raise _err(path, row.where, col, f"{raw!r} is out of range (ids must fit a 64-bit signed integer)")
    return value


_KIND_ALIASES = {"A": "A", "B": "B", "V": "V", "H": "H", "1": "V", "0": "H",
                 "A点": "A", "B点": "B", "VCS": "V", "HCS": "H"}


def _kind(path: str, row: _Row, col: str) -> str:
    raw = row.cells.get(col)
    key = str(raw).strip().upper() if raw is not None else ""
    if isinstance(raw, float) and raw.is_integer():
        key = str(int(raw))
    kind = _KIND_ALIASES.get(key) or _KIND_ALIASES.get(str(raw).strip() if raw is not None else "")
    if kind is None:
        raise _err(path, row.where, col, f"unknown kind {raw!r}; expected A, B, V (1) or H (0)")
    return kind


def _flag(path: str, row: _Row, col: str) -> bool:
    raw = row.cells.get(col)
    if raw is None or (isinstance(raw, str) and not raw.strip()):
        raise _err(path, row.where, col, "empty cell, expected a problem flag 0 or 1")
    try:
        value = float(raw)
    except (TypeError, ValueError):
        value = float("nan")
    if value not in (0.0, 1.0):
        raise _err(path, row.where, col, f"problem flag {raw!r} must be 0 or 1")
    return value == 1.0


def _reliability(path: str, row: _Row, flag: bool) -> float:
    """The optional ``p`` cell: NaN when absent or empty (the instance's ``p``), else a number
    in (0, 1], below 1 only on a problem row."""
    raw = row.cells.get("p")
    if raw is None or (isinstance(raw, str) and not raw.strip()):
        return math.nan
    value = _number(path, row, "p")
    if not 0.0 < value <= 1.0:
        raise _err(path, row.where, "p", f"{raw!r} must be in (0, 1] (the probability that the correction succeeds)")
    if value < 1.0 and not flag:
        raise _err(path, row.where, "p", f"{raw!r} < 1 on a row with problem = 0 (only problem stations can fail)")
    return value


def _build(path: str, rows: Sequence[_Row], params: Params, name: str) -> Instance:
    if not rows:
        raise InstanceError(f"{path}: no data rows (the file is empty or holds only a header)")
    ids, xyz, kinds, problem, p_station = [], [], [], [], []
    first_row_of: dict[int, str] = {}
    for row in rows:
        node_id = _integer(path, row, "id")
        if node_id in first_row_of:
            raise _err(path, row.where, "id", f"duplicate id {node_id} (first at {first_row_of[node_id]})")
        first_row_of[node_id] = row.where
        coords = [_number(path, row, c) for c in ("x", "y", "z")]
        for c, value in zip(("x", "y", "z"), coords):
            if abs(value) >= MAX_COORD:
                raise _err(path, row.where, c, f"{row.cells.get(c)!r}: coordinates must be below {MAX_COORD:g} m "
                                               f"in magnitude")
        kind = _kind(path, row, "kind")
        flag = _flag(path, row, "problem")
        if flag and kind in "AB":
            raise _err(path, row.where, "problem", f"{kind} cannot be a problem station (flag must be 0)")
        p_station.append(_reliability(path, row, flag))
        ids.append(node_id)
        xyz.append(coords)
        kinds.append(kind)
        problem.append(flag)
    for k in ("A", "B"):
        where = [r.where for r, kk in zip(rows, kinds) if kk == k]
        if len(where) != 1:
            found = "none" if not where else f"{len(where)}, at " + ", ".join(where)
            raise InstanceError(f"{path}: column 'kind': expected exactly one {k} node, found {found}")
    ps = np.array(p_station, dtype=np.float64)
    return Instance(np.array(ids, dtype=np.int64), np.array(xyz), np.array(kinds), np.array(problem),
                    params, name=name, source=path, p_station=None if np.isnan(ps).all() else ps)


# -- CSV ------------------------------------------------------------------------------
def read_csv(path: str | os.PathLike, params: Params, name: str | None = None) -> Instance:
    """Read the CSV layout ``id,x,y,z,kind,problem[,p]`` (kind in A, B, V, H; the optional
    ``p``: the station's own success probability, empty for the instance's ``p``)."""
    p = str(path)
    try:
        with open(p, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise InstanceError(f"{p}: the file is empty (expected a header {','.join(CSV_COLUMNS)})")
            cols = [c.strip().lower() for c in header]
            missing = [c for c in CSV_COLUMNS if c not in cols]
            extra = [header[i] for i, c in enumerate(cols) if c not in CSV_COLUMNS + OPTIONAL_COLUMNS]
            if missing or extra:
                parts = []
                if missing:
                    parts.append(f"missing column(s) {', '.join(missing)}")
                if extra:
                    parts.append(f"unexpected column(s) {', '.join(map(repr, extra))}")
                raise InstanceError(f"{p}: row 1 (header): {'; '.join(parts)}; expected {','.join(CSV_COLUMNS)} "
                                    f"and optionally {','.join(OPTIONAL_COLUMNS)}")
            dup = sorted({c for c in cols if cols.count(c) > 1})
            if dup:
                raise InstanceError(f"{p}: row 1 (header): duplicate column(s) {', '.join(dup)}")
            rows = []
            for lineno, cells in enumerate(reader, start=2):
                if not any(c.strip() for c in cells):
                    continue
                if len(cells) != len(cols):
                    raise InstanceError(f"{p}: row {lineno}: {len(cells)} cells, the header has {len(cols)}")
                rows.append(_Row(f"row {lineno}", dict(zip(cols, cells))))
    except UnicodeDecodeError as exc:
        raise InstanceError(f"{p}: not a UTF-8 text file ({exc.reason}); is it a workbook? use .xlsx") from None
    except csv.Error as exc:
        raise InstanceError(f"{p}: not a readable CSV file ({exc})") from None
    except OSError as exc:
        raise InstanceError(f"{p}: cannot read the file ({exc.strerror or exc})") from None
    return _build(p, rows, params, name or Path(p).stem)


def _p_cell(instance: Instance, k: int) -> float | None:
    """The station's own ``p`` as written to a file (``None``: it takes the instance's)."""
    ps = instance.p_station
    return None if ps is None or math.isnan(ps[k]) else float(ps[k])


def write_csv(instance: Instance, path: str | os.PathLike) -> None:
    """The CSV layout; the ``p`` column only when some station has its own ``p``."""
    own = instance.p_station is not None
    with atomic_write(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS + (OPTIONAL_COLUMNS if own else ()))
        for k in range(instance.n):
            x, y, z = (repr(float(c)) for c in instance.xyz[k])
            row = [int(instance.ids[k]), x, y, z, instance.kinds[k], int(instance.problem[k])]
            if own:
                q = _p_cell(instance, k)
                row.append("" if q is None else repr(q))
            w.writerow(row)


# -- XLSX (the contest's original workbook) ------------------------------------------------
def read_xlsx(path: str | os.PathLike, params: Params, name: str | None = None,
              sheet: str | None = None) -> Instance:
    """Read the contest workbook: a note row, a header row, then id, X, Y, Z, kind
    (1 = V, 0 = H, ``A点``, ``B点``), problem flag and an optional seventh column ``p`` (the
    station's own success probability; empty: the instance's). The first sheet with data rows is used."""
    import warnings

    import openpyxl
    from openpyxl.utils import get_column_letter

    p = str(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # openpyxl warns about the contest file's extensions
        return _read_xlsx(p, params, name, sheet, openpyxl, get_column_letter)


def _read_xlsx(p, params, name, sheet, openpyxl, get_column_letter) -> Instance:
    try:
        wb = openpyxl.load_workbook(p, read_only=True, data_only=True)
    except Exception as exc:  # openpyxl raises zipfile/KeyError/InvalidFileException
        raise InstanceError(f"{p}: cannot open as an .xlsx workbook ({type(exc).__name__}: {exc})") from None
    try:
        names = [sheet] if sheet else wb.sheetnames
        if sheet and sheet not in wb.sheetnames:
            raise InstanceError(f"{p}: no sheet {sheet!r}; sheets: {', '.join(wb.sheetnames)}")
        for sname in names:
            try:
                grid = list(wb[sname].iter_rows(values_only=True))
            except Exception as exc:  # a cut or corrupt sheet XML: ParseError, zlib/zipfile errors, ...
                raise InstanceError(f"{p}: sheet {sname!r} cannot be read, the workbook is corrupt or truncated "
                                    f"({type(exc).__name__}: {exc})") from None
            first = next((r for r, cells in enumerate(grid) if cells and _is_int_like(cells[0])), None)
            if first is None:
                continue
            cols = CSV_COLUMNS + OPTIONAL_COLUMNS
            rows = []
            for r in range(first, len(grid)):
                cells = list(grid[r] or ())
                if not any(_present(c) for c in cells):
                    continue
                where = f"sheet {sname!r} row {r + 1}"
                extra = [i for i in range(len(cols), len(cells)) if _present(cells[i])]
                if extra:
                    i = extra[0]
                    raise InstanceError(f"{p}: {where}, column {get_column_letter(i + 1)}: unexpected extra "
                                        f"value {cells[i]!r}; expected {len(CSV_COLUMNS)} columns (id, X, Y, Z, "
                                        f"kind, problem) and an optional seventh, p")
                cells += [None] * (len(cols) - len(cells))
                missing = [c for c, v in zip(CSV_COLUMNS, cells) if not _present(v)]
                if missing:
                    letter = get_column_letter(cols.index(missing[0]) + 1)
                    raise InstanceError(f"{p}: {where}, column {letter} ({missing[0]}): missing value")
                rows.append(_Row(where, dict(zip(cols, cells))))
            return _build(p, rows, params, name or Path(p).stem)
        raise InstanceError(f"{p}: no data sheet: no sheet of {', '.join(map(repr, wb.sheetnames))} "
                            f"has rows starting with a numeric id")
    finally:
        wb.close()


def _present(c: Any) -> bool:
    return c is not None and not (isinstance(c, str) and not c.strip())


def _is_int_like(c: Any) -> bool:
    if isinstance(c, bool):
        return False
    if isinstance(c, (int, float)):
        return float(c).is_integer()
    return isinstance(c, str) and c.strip().isdigit()


# -- JSON -------------------------------------------------------------------------
def write_json(instance: Instance, path: str | os.PathLike) -> None:
    nodes = []
    for k in range(instance.n):
        node: dict[str, Any] = {"id": int(instance.ids[k]), "x": float(instance.xyz[k, 0]),
                                "y": float(instance.xyz[k, 1]), "z": float(instance.xyz[k, 2]),
                                "kind": str(instance.kinds[k]), "problem": int(instance.problem[k])}
        q = _p_cell(instance, k)
        if q is not None:
            node["p"] = q
        nodes.append(node)
    doc = {"name": instance.name, "params": instance.params.to_dict(), "nodes": nodes}
    atomic_write_text(path, json.dumps(doc, indent=1, allow_nan=False))


def read_json(path: str | os.PathLike, params: Params | None = None, name: str | None = None) -> Instance:
    """Read the JSON written by :func:`write_json`; ``params`` overrides the file's."""
    p = str(path)
    try:
        doc = json.loads(Path(p).read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InstanceError(f"{p}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except RecursionError:
        raise InstanceError(f"{p}: not an instance file (JSON nested too deeply)") from None
    except UnicodeDecodeError as exc:
        raise InstanceError(f"{p}: not a UTF-8 text file ({exc.reason})") from None
    except OSError as exc:
        raise InstanceError(f"{p}: cannot read the file ({exc.strerror or exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("nodes"), list):
        raise InstanceError(f"{p}: expected an object with a 'nodes' list")
    if params is None:
        if "params" not in doc:
            raise InstanceError(f"{p}: the file has no 'params'; give a preset (e.g. --preset ds1)")
        raw = doc["params"]
        known = [f.name for f in dataclass_fields(Params)]
        if not isinstance(raw, dict):
            raise InstanceError(f"{p}: 'params': expected an object with keys {', '.join(known)}")
        unknown = sorted(set(raw) - set(known))
        missing = [k for k in known[:6] if k not in raw]
        if unknown or missing:
            raise InstanceError(f"{p}: 'params': " + "; ".join(
                ([f"unknown key(s) {', '.join(map(repr, unknown))}"] if unknown else [])
                + ([f"missing key(s) {', '.join(missing)}"] if missing else [])) + f"; known: {', '.join(known)}")
        try:
            params = Params(**raw)
        except TypeError as exc:
            raise InstanceError(f"{p}: 'params': {exc}") from None
        except ParameterError as exc:
            raise InstanceError(f"{p}: 'params': {exc}") from None
    rows = []
    for k, node in enumerate(doc["nodes"]):
        where = f"nodes[{k}]"
        if not isinstance(node, dict):
            raise InstanceError(f"{p}: {where}: expected an object")
        extra = sorted(set(node) - set(CSV_COLUMNS) - set(OPTIONAL_COLUMNS))
        missing = [c for c in CSV_COLUMNS if c not in node]
        if extra or missing:
            raise InstanceError(f"{p}: {where}: " + "; ".join(
                ([f"missing key(s) {', '.join(missing)}"] if missing else [])
                + ([f"unexpected key(s) {', '.join(extra)}"] if extra else [])))
        rows.append(_Row(where, node))
    return _build(p, rows, params, name or str(doc.get("name") or "") or Path(p).stem)


# -- one entry point ------------------------------------------------------------------------
def load_instance(path: str | os.PathLike, params: Params | None = None, preset: str | None = None,
                  overrides: Mapping[str, float] | None = None, name: str | None = None) -> Instance:
    """Load an instance file (``.xlsx``, ``.csv`` or ``.json``) under the given parameters.

    Parameters come from ``params``, else ``preset``, else the file (JSON only); then
    ``overrides`` replace single values.
    """
    p = Path(path)
    if not p.exists():
        raise InstanceError(f"{p}: no such file")
    if p.is_dir():
        raise InstanceError(f"{p}: is a directory, expected an instance file (.xlsx, .csv or .json)")
    if params is None and preset is not None:
        params = get_preset(preset)
    suffix = p.suffix.lower()
    if suffix == ".json":
        inst = read_json(p, params, name)
    elif params is None:
        raise InstanceError(f"{p}: no parameters given; choose a preset (--preset ds1 or ds2) or pass params")
    elif suffix in (".xlsx", ".xlsm"):
        inst = read_xlsx(p, params, name)
    elif suffix in (".csv", ".txt"):
        inst = read_csv(p, params, name)
    else:
        raise InstanceError(f"{p}: unknown file type {suffix!r}; expected .xlsx, .csv or .json")
    if overrides:
        inst = inst.with_params(inst.params.with_overrides(overrides))
    return inst


def save_instance(instance: Instance, path: str | os.PathLike) -> None:
    """Write ``.csv`` or ``.json`` by the file's extension."""
    suffix = Path(path).suffix.lower()
    if suffix == ".json":
        write_json(instance, path)
    elif suffix == ".csv":
        write_csv(instance, path)
    else:
        raise InstanceError(f"{path}: cannot write {suffix!r}; use .csv or .json")


def resolve_instance(spec: str | os.PathLike | Instance | None, preset: str | None = None,
                     overrides: Mapping[str, float] | None = None, params: Params | None = None) -> Instance:
    """An instance from what a user typed: a file path, or ``generated[:N[:SEED[:VARIANT]]]``
    (a seeded generated instance, no data needed; ``VARIANT`` is ``contest``, the contest's
    station density, or ``problem-R``, a share ``R`` of problem stations, e.g. the main job's
    ``generated:200:4:problem-0.5``). ``None`` means ``generated``."""
    if isinstance(spec, Instance):
        inst = spec if params is None else spec.with_params(params)
        return inst.with_params(inst.params.with_overrides(overrides)) if overrides else inst
    text = GENERATED_PREFIX if spec is None else str(spec)
    if text == GENERATED_PREFIX or text.startswith(GENERATED_PREFIX + ":"):
        from .generator import DEFAULT_SEED, DEFAULT_STATIONS, GeneratorConfig, generate

        form = "generated[:N[:SEED[:contest|problem-R]]]"
        parts = text.split(":")[1:]
        if len(parts) > 3:
            raise InstanceError(f"instance {text!r}: expected {form}")
        try:
            n = int(parts[0]) if parts and parts[0] else DEFAULT_STATIONS
        except ValueError:
            raise InstanceError(f"instance {text!r}: the station count N={parts[0]!r} must be an integer "
                                f"(generated:N:SEED)") from None
        try:
            seed = int(parts[1]) if len(parts) > 1 and parts[1] else DEFAULT_SEED
        except ValueError:
            raise InstanceError(f"instance {text!r}: the seed {parts[1]!r} must be an integer (generated:N:SEED)") from None
        if n < 0:
            raise InstanceError(f"instance {text!r}: the station count N={n} must be >= 0")
        if seed < 0:
            raise InstanceError(f"instance {text!r}: the seed {seed} must be a non-negative integer")
        if params is None:
            params = get_preset(preset or "ds1")
        variant = parts[2] if len(parts) > 2 else ""
        if not variant:
            inst = generate(n, seed=seed, params=params)
        elif variant == "contest":
            inst = generate(n, seed=seed, params=params, density="contest")
        elif variant.startswith("problem-"):
            try:
                ratio = float(variant[len("problem-"):])
            except ValueError:
                ratio = math.nan
            if not 0.0 <= ratio <= 1.0:
                raise InstanceError(f"instance {text!r}: the problem share R in problem-R must be a number in "
                                    f"[0, 1]")
            inst = generate(seed=seed, params=params, config=GeneratorConfig(n_stations=n, problem_ratio=ratio))
            inst = Instance(inst.ids, inst.xyz, inst.kinds, inst.problem, inst.params, name=text)
        else:
            raise InstanceError(f"instance {text!r}: unknown variant {variant!r}; expected {form}")
        return inst.with_params(inst.params.with_overrides(overrides)) if overrides else inst
    return load_instance(text, params=params, preset=preset, overrides=overrides)


def data_dir() -> Path:
    """The contest data folder: ``$UAVGBS_DATA``, else ``shared/data`` beside the project
    checkout, else ``../shared/data`` from the working directory."""
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env)
    for cand in (Path(__file__).resolve().parents[2] / "shared" / "data", Path.cwd().parent / "shared" / "data"):
        if cand.is_dir():
            return cand
    return Path.cwd().parent / "shared" / "data"


def contest_instance(dataset: int, folder: str | os.PathLike | None = None, fmt: str = "csv") -> Instance:
    """Dataset 1 or 2 of the 2019 contest under its preset, read from ``folder`` (default :func:`data_dir`)."""
    if dataset not in (1, 2):
        raise InstanceError(f"dataset must be 1 or 2, not {dataset!r}")
    base = Path(folder) if folder is not None else data_dir()
    path = base / f"contest2019_dataset{dataset}.{fmt}"
    if not path.exists():
        raise InstanceError(f"{path}: not found; set {DATA_ENV} to the folder holding the contest data")
    return load_instance(path, preset=f"ds{dataset}", name=f"ds{dataset}")
