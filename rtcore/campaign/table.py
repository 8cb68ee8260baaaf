"""The campaign's table: one Parquet row per run, written as each run finishes.

A row is the run's parameters (``run.*``: id, status, attempts, error, seed, robot, the
re-run command; ``param.*``: the factors) and every field of its ``rtcore sim --json``
report, flattened (``flatten``): nested objects as ``a.b`` columns, lists of numbers (the
per-joint pairs) as ``name.0``, ``name.1``, other lists (events, remedies) as JSON text. A
new report field is a new column; nothing here names one.

Each finished run is one file ``parts/run-ID.parquet``, written to a temporary name and
renamed, so a campaign killed at any moment leaves only whole rows; ``runs.parquet`` is
all of them in one table, rebuilt from the parts at the end (and by ``--resume``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from rtcore import jsonout

TABLE_NAME = "runs.parquet"
PARTS = "parts"


def flatten(obj, prefix: str = "", out: dict | None = None) -> dict:
    """``obj`` (a report: dicts, lists, scalars) as one flat mapping of column -> scalar."""
    out = {} if out is None else out
    if isinstance(obj, dict):
        for k, v in obj.items():
            flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(obj, (list, tuple)) and obj and all(
            v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) for v in obj):
        for i, v in enumerate(obj):
            out[f"{prefix}.{i}"] = v
    elif isinstance(obj, (list, tuple)):
        out[prefix] = jsonout.dumps(obj)
    else:
        out[prefix] = jsonout.json_safe(obj)
    return out


# Columns that are wall-clock measurements of the run, not results of the simulation: a
# re-run (another worker, another load) gives other values. Everything else is a function
# of the run's parameters.
_MEASURED_NAMES = {"wall_time_s", "realtime_factor", "overrun_cycles", "replanning",
                   "run.worker", "run.wall_s", "run.finished_at"}


def measured(column: str) -> bool:
    """Whether a column is a wall-clock measurement (task times, overruns, wall time, where
    and when the run ran) rather than a result of the simulation."""
    return (column in _MEASURED_NAMES or column.endswith(("_us", ".overruns"))
            or "_us." in column)


def _kind(v) -> type:
    return bool if isinstance(v, bool) else float if isinstance(v, (int, float)) else type(v)


def _column(values: list) -> pa.Array:
    """One column: numbers, booleans or text, as arrow types them; values of mixed kinds
    across runs (which arrow would coerce: True as 1.0) as JSON text."""
    if len({_kind(v) for v in values if v is not None}) > 1:
        return pa.array([None if v is None else jsonout.dumps(v) for v in values], pa.string())
    return pa.array(values)


def to_table(rows: list[dict]) -> pa.Table:
    """Rows (flat mappings) as one table: the union of their columns, in first-seen order."""
    names: dict[str, None] = {}
    for r in rows:
        names.update(dict.fromkeys(r))
    return pa.table({n: _column([r.get(n) for r in rows]) for n in names})


class TableRefused(Exception):
    """The output folder holds another campaign's runs, or runs not to be overwritten."""


class Table:
    """The table of one campaign in ``out_dir``: its parts, and the combined file."""

    def __init__(self, out_dir: str | Path):
        self.dir = Path(out_dir)
        self.parts = self.dir / PARTS
        self.path = self.dir / TABLE_NAME

    def write_row(self, row: dict) -> Path:
        """One finished run's row, durably (the file appears whole or not at all)."""
        self.parts.mkdir(parents=True, exist_ok=True)
        final = self.parts / f"run-{row['run.id']:06d}.parquet"
        tmp = final.with_suffix(".tmp")
        pq.write_table(to_table([row]), tmp)
        os.replace(tmp, final)
        return final

    def rows(self) -> dict[int, dict]:
        """Every run written so far, by id."""
        out = {}
        for p in sorted(self.parts.glob("run-*.parquet")) if self.parts.is_dir() else ():
            (row,) = pq.read_table(p).to_pylist()
            out[row["run.id"]] = row
        return out

    def combine(self) -> Path:
        """``runs.parquet``: every run's row, by id, in one table."""
        rows = self.rows()
        table = to_table([rows[k] for k in sorted(rows)])
        tmp = self.path.with_suffix(".tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, self.path)
        return self.path


class MemoryTable:
    """A campaign's rows kept in memory, by id, for a command whose own output is not the
    table (``rtcore calibrate``: its thresholds file); ``write_row`` as ``Table``'s."""

    def __init__(self):
        self.by_id: dict[int, dict] = {}

    def write_row(self, row: dict) -> None:
        self.by_id[row["run.id"]] = row


def read_table(path: str | Path) -> list[dict]:
    """A campaign table's rows (``runs.parquet``, or a folder holding one)."""
    p = Path(path)
    return pq.read_table(p / TABLE_NAME if p.is_dir() else p).to_pylist()


def loads_column(value):
    """A list column that ``flatten`` kept as JSON text, back as a list."""
    return json.loads(value) if isinstance(value, str) else value
