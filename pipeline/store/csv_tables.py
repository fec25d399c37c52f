"""Small schema-checked tables as CSV (what a person opens in a spreadsheet and ``dvc plots``
reads): validated against their ``pyarrow`` schema before the atomic write and on read."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.csv as pacsv

from pipeline.core.atomic import atomic_path
from pipeline.core.errors import SchemaError
from schemas.core import validate_table


def write_csv_table(table: pa.Table, schema: pa.Schema, path: Path) -> None:
    """Validate ``table`` against ``schema`` and write it as CSV (header line, atomic)."""
    validate_table(table, schema, path=path)
    with atomic_path(path) as tmp:
        pacsv.write_csv(table.select(schema.names), tmp)


def read_csv_table(path: Path, schema: pa.Schema) -> pa.Table:
    """A CSV written by :func:`write_csv_table`, typed by and checked against ``schema``."""
    path = Path(path)
    if not path.is_file():
        raise SchemaError("table does not exist", path=path, fix="run the stage that writes it")
    try:
        table = pacsv.read_csv(path, convert_options=pacsv.ConvertOptions(
            column_types={f.name: f.type for f in schema}))
    except (pa.ArrowInvalid, pa.ArrowTypeError) as e:
        raise SchemaError(f"not a table of this schema ({str(e)[:120]})", path=path,
                          fix="rewrite it with this version of somo-data") from None
    validate_table(table, schema, path=path)
    return table
