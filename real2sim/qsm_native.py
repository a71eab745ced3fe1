"""The native skeletal-sphere CSV (DESIGN 4.1): one sphere per row, metres, z up."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from real2sim.atomic import atomic_write_bytes
from real2sim.skeleton import QSMFormatError, SkeletalSpheres, SphereTable, table_from_trees, trees_from_table

NATIVE_COLUMNS = ("tree_id", "axis_id", "parent_axis_id", "order", "index", "x", "y", "z", "radius")
_INTEGER_COLUMNS = ("axis_id", "parent_axis_id", "order", "index")
_FLOAT_COLUMNS = ("x", "y", "z", "radius")


def is_native_csv(path: Path) -> bool:
    """True when the file's first line is the native header."""
    with open(path, newline="", encoding="utf-8-sig") as f:
        first = f.readline()
    return tuple(c.strip() for c in first.split(",")) == NATIVE_COLUMNS


def read_native_csv(path: str | Path) -> list[SkeletalSpheres]:
    """Read a native skeletal-sphere CSV into trees (one file may hold several tree_ids)."""
    path = Path(path)
    with open(path, newline="", encoding="utf-8-sig") as f:
        return _read_trees(f, path)


def native_csv_trees(text: str, source: str) -> list[SkeletalSpheres]:
    """The trees of native CSV text (native_csv_text's, as a built tree object keeps it); errors name source."""
    return _read_trees(io.StringIO(text, newline=""), Path(source))


def _read_trees(lines, path: Path) -> list[SkeletalSpheres]:
    reader = csv.reader(lines)
    header = tuple(c.strip() for c in next(reader, ()))
    if header != NATIVE_COLUMNS:
        raise QSMFormatError(f"{path}: row 1: header is {','.join(header)!r}; expected {','.join(NATIVE_COLUMNS)!r}")
    records = [(reader.line_num, row) for row in reader if any(c.strip() for c in row)]
    if not records:
        raise QSMFormatError(f"{path}: the file has a header but no spheres")
    return trees_from_table(_parse_records(records, path), str(path))


def _parse_records(records: list[tuple[int, list[str]]], path: Path) -> SphereTable:
    columns: dict[str, list] = {name: [] for name in NATIVE_COLUMNS}
    for line, row in records:
        if len(row) != len(NATIVE_COLUMNS):
            raise QSMFormatError(f"{path}: row {line}: {len(row)} fields; expected {len(NATIVE_COLUMNS)}")
        for name, text in zip(NATIVE_COLUMNS, row):
            columns[name].append(_parse_field(name, text.strip(), line, path))
    return SphereTable(
        tree_id=np.array(columns["tree_id"], dtype=object),
        axis_id=np.array(columns["axis_id"], dtype=np.int64),
        parent_axis_id=np.array(columns["parent_axis_id"], dtype=np.int64),
        order=np.array(columns["order"], dtype=np.int64),
        index=np.array(columns["index"], dtype=np.int64),
        xyz_m=np.column_stack([columns["x"], columns["y"], columns["z"]]).astype(np.float64),
        radius_m=np.array(columns["radius"], dtype=np.float64),
        row=np.array([line for line, _ in records], dtype=np.int64),
    )


def _parse_field(name: str, text: str, line: int, path: Path):
    try:
        if name in _INTEGER_COLUMNS:
            return int(text)
        if name in _FLOAT_COLUMNS:
            return float(text)
    except ValueError:
        kind = "an integer" if name in _INTEGER_COLUMNS else "a number"
        raise QSMFormatError(f"{path}: row {line}: {name} {text!r} is not {kind}") from None
    if not text:
        raise QSMFormatError(f"{path}: row {line}: tree_id is empty")
    return text


def native_csv_text(trees: list[SkeletalSpheres]) -> str:
    """The native CSV text of trees (full float precision, so a read gives back the same numbers)."""
    table = table_from_trees(trees)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(NATIVE_COLUMNS)
    for i in range(len(table.row)):
        x, y, z = table.xyz_m[i]
        writer.writerow(
            [table.tree_id[i], table.axis_id[i], table.parent_axis_id[i], table.order[i], table.index[i],
             repr(float(x)), repr(float(y)), repr(float(z)), repr(float(table.radius_m[i]))]
        )
    return out.getvalue()


def write_native_csv(path: str | Path, trees: list[SkeletalSpheres]) -> None:
    """Write trees as a native skeletal-sphere CSV, atomically."""
    atomic_write_bytes(Path(path), native_csv_text(trees).encode("utf-8"))
