"""The table of a study: one row per point, inputs then results, as Parquet or CSV.

Columns: ``point`` (index in the study), ``name`` (case name, or empty), ``key`` (the store
key), the varied parameters (``mesh`` as ``"crank x coupler x follower"``), ``seed`` (the
noise seed the point used), then :data:`flexmpc_ros.studies.evaluate.RESULT_COLUMNS`.
Missing values (a settling time never reached, QP figures of a PID) are null in Parquet and
empty in CSV.
"""
from __future__ import annotations

import csv
from pathlib import Path

from flexmpc_ros.studies.evaluate import RESULT_COLUMNS
from flexmpc_ros.studies.points import Point

FORMATS = ("parquet", "csv")


def cell(v):
    """A parameter's value as the table holds it: a mesh ``(4, 4, 8)`` as ``"4x4x8"``."""
    if isinstance(v, (tuple, list)):
        return "x".join(str(n) for n in v)
    return v


def rows(points: list[Point], results: dict[str, dict]) -> tuple[list[str], list[dict]]:
    """(column names, rows) of the points that have a result, in the study's order."""
    inputs: list[str] = []
    for p in points:
        inputs += [k for k, _ in p.inputs if k not in inputs and k != "seed"]
    cols = ["point", "name", "key"] + inputs + ["seed"] + list(RESULT_COLUMNS)
    out = []
    for p in points:
        res = results.get(p.key)
        if res is None:
            continue
        r = {"point": p.index, "name": p.name, "key": p.key}
        given = dict(p.inputs)
        for k in inputs:
            r[k] = cell(given.get(k))
        r["seed"] = p.scenario.seed
        r.update({k: res.get(k) for k in RESULT_COLUMNS})
        out.append(r)
    return cols, out


def write_table(points: list[Point], results: dict[str, dict], path, fmt: str = "parquet"):
    """Write the table of ``points`` to ``path`` (``parquet`` or ``csv``); return the path."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    cols, data = rows(points, results)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if fmt == "csv":
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            for r in data:
                w.writerow({k: ("" if r[k] is None else r[k]) for k in cols})
    else:
        import pyarrow as pa
        import pyarrow.parquet as pq

        schema = _schema(cols, data)
        text = [f.name for f in schema if f.type == pa.string()]
        data = [{**r, **{c: None if r[c] is None else str(r[c]) for c in text}} for r in data]
        table = pa.Table.from_pylist(data, schema=schema)
        pq.write_table(table, tmp)
    tmp.replace(path)
    return path


def _schema(cols, data):
    """Column types from the values (a column with no value at all is a null-typed column)."""
    import pyarrow as pa

    fields = []
    for c in cols:
        vals = [r[c] for r in data if r[c] is not None]
        if not vals:
            t = pa.null()
        elif all(isinstance(v, bool) for v in vals):
            t = pa.bool_()
        elif all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            t = pa.int64()
        elif all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            t = pa.float64()
        else:
            t = pa.string()
        fields.append(pa.field(c, t))
    return pa.schema(fields)


def read_table(path) -> list[dict]:
    """The rows of a table written by :func:`write_table` (Parquet or CSV, by suffix)."""
    path = Path(path)
    if path.suffix == ".csv":
        with open(path, newline="", encoding="utf-8") as fh:
            return list(csv.DictReader(fh))
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()
