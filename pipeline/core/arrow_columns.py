"""Arrow columns ⇄ numpy arrays: the list / fixed-size-list / string-code conversions every
Parquet table of the project uses (one place, so their layouts cannot drift apart)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa


def list_column(col: pa.ChunkedArray | pa.Array) -> tuple[np.ndarray, np.ndarray]:
    """A ``list<float>`` column → (flat values, (N + 1,) int64 offsets starting at 0)."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    offsets = arr.offsets.to_numpy().astype(np.int64)
    values = arr.values.to_numpy(zero_copy_only=False)
    return values[offsets[0]:offsets[-1]], offsets - offsets[0]


def fixed_column(col: pa.ChunkedArray | pa.Array, width: int) -> np.ndarray:
    """A ``fixed_size_list<_, width>`` column → (N, width)."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    return arr.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)


def string_codes(col: pa.ChunkedArray) -> tuple[np.ndarray, list[str]]:
    """A string column → ((N,) int64 codes, distinct values) via dictionary encoding."""
    enc = col.combine_chunks().dictionary_encode()
    return (enc.indices.to_numpy(zero_copy_only=False).astype(np.int64),
            enc.dictionary.to_pylist())


def list_array(values: np.ndarray, offsets: np.ndarray, type: pa.DataType = pa.float32()
               ) -> pa.ListArray:
    """Flat ``values`` + (N + 1,) ``offsets`` → a ``list<type>`` array of N rows."""
    return pa.ListArray.from_arrays(pa.array(np.asarray(offsets).astype(np.int32)),
                                    pa.array(values, type))


def fixed_list_array(values: np.ndarray, width: int, type: pa.DataType = pa.float32()
                     ) -> pa.FixedSizeListArray:
    """(N, width) (or flat N·width) ``values`` → a ``fixed_size_list<type, width>`` array."""
    return pa.FixedSizeListArray.from_arrays(pa.array(np.asarray(values).ravel(), type), width)


def take_strings(names: list[str] | tuple[str, ...], codes: np.ndarray) -> pa.Array:
    """(N,) integer ``codes`` into ``names`` → a string array of N rows."""
    return pa.array(list(names), pa.string()).take(pa.array(np.asarray(codes).astype(np.int64)))
