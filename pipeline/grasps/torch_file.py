"""Read ``torch.save`` files of plain containers fast and safely (CMap-era grasp datasets).

As safe as ``torch.load(weights_only=True)`` and much faster for 10⁵ small tensors (torch's
weights-only unpickler is pure Python: 17–27 s for 200k 3-tuples, 61 s for 200k 4-tuples,
measured): a restricted C unpickler accepts only plain containers, strings, numbers and CPU
float tensors (no code runs), the zip's central directory is indexed vectorised, and tensor
bytes are read straight from their records in column-wise gathers (``preadv`` spans for wide
rows, a memory map for narrow ones, pages released as it goes). Any file it does not take is
handed to ``torch.load(weights_only=True)`` unchanged, so the outcome (loaded, or refused as
needing code) is exactly torch's.
"""

from __future__ import annotations

import contextlib
import gc
import io
import math
import mmap
import os
import pickle
import re
import struct
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from operator import attrgetter, itemgetter
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.core.errors import InputError
from schemas.grasps import REJECT_REASONS

GATHER_VALUES = 1 << 22  # values per vectorised gather (bounds the index array: 32 MB)
GATHER_ROWS = 1 << 14    # rows per gather chunk (bounds the file pages touched: ≤ 64 MB)


# =========================================================================== torch file reading


@contextlib.contextmanager
def no_gc() -> Iterator[None]:
    """Pause the cyclic garbage collector: with 10⁵–10⁶ row objects alive, each automatic
    collection walks all of them (measured: building 200k tuples 0.5 s → 0.03 s)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


class _NotFast(Exception):
    """The fast reader does not handle this file; torch.load decides."""


class _Ref:
    """A tensor inside a torch zip file, not read: its storage's persistent id
    ``('storage', dtype, key, location, numel)``, element offset, size and stride."""

    __slots__ = ("storage", "offset", "size", "stride")

    def __init__(self, storage: tuple, offset: int, size: tuple, stride: tuple) -> None:
        self.storage, self.offset, self.size, self.stride = storage, offset, size, stride


def _rebuild(storage: tuple, offset: int, size: tuple, stride: tuple, *rest: Any) -> _Ref:
    return _Ref(storage, offset, size, stride)


def _storage_id(pid: Any) -> Any:
    if pid.__class__ is not tuple or len(pid) != 5 or pid[0] != "storage":
        raise _NotFast("persistent id")
    return pid


_STORAGES = {"FloatStorage": np.dtype("<f4"), "DoubleStorage": np.dtype("<f8"),
             "HalfStorage": np.dtype("<f2")}
_F4 = np.dtype("<f4")


class _FastUnpickler(pickle.Unpickler):
    """The C unpickler restricted to plain containers and CPU float tensors: no code runs, and a
    tensor costs two tiny Python calls (its data is located afterwards, column-wise)."""

    def __init__(self, data: bytes) -> None:
        super().__init__(io.BytesIO(data))
        self.persistent_load = _storage_id

    def find_class(self, module: str, name: str) -> Any:
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild
        if module == "collections" and name == "OrderedDict":
            return dict
        if module == "torch" and name in _STORAGES:
            return _STORAGES[name]
        raise _NotFast(f"{module}.{name}")


@dataclass
class TensorColumn:
    """N elements of one tuple position, described by (N,) arrays.

    ``ok`` marks usable tensors (float, data inside its record, contiguous or 1-D strided);
    ``why`` says why the others are not. ``shape_code`` indexes ``shapes``, ``dtype_code``
    indexes ``dtypes``. Fast path: ``byte`` (file offset of element 0) and ``estride`` (element
    stride of 1-D tensors); fallback: ``items`` (torch tensors)."""

    ok: np.ndarray
    numel: np.ndarray
    shape_code: np.ndarray
    shapes: list[tuple[int, ...]]
    dtype_code: np.ndarray
    dtypes: list[np.dtype]
    why: dict[int, str]
    byte: np.ndarray | None = None
    estride: np.ndarray | None = None
    items: list | None = None


def _codes(values: list, first: tuple = ()) -> tuple[np.ndarray, list]:
    """Hashable values → (codes (N,), distinct values in first-seen order, after ``first``)."""
    uniq = list(dict.fromkeys([*first, *dict.fromkeys(values)]))
    lut = {v: i for i, v in enumerate(uniq)}
    return np.fromiter(map(lut.__getitem__, values), np.int64, len(values)), uniq


class TorchFile:
    """A ``torch.save`` file opened for column-wise access to its tensors.

    ``obj`` is the unpickled top-level object; its tensors are :class:`_Ref` (fast path) or
    ``torch.Tensor`` (``torch.load(weights_only=True)`` fallback). :meth:`column` describes a
    list of tensor elements, :meth:`gather` reads many of them into one (n, width) array.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._mm: mmap.mmap | None = None
        self._reader: Any = None
        self._zip: ZipIndex | None | bool = None
        self._views: dict[np.dtype, np.ndarray] = {}
        self._fd = -1
        self._span: bytearray | None = None
        try:
            self.obj, self.fast = self._load_fast(), True
        except Exception:  # not a zip, or anything the restricted reader does not take
            self.close()
            self.obj, self.fast = self._load_torch(), False

    def _load_fast(self) -> Any:
        self._fd = os.open(self.path, os.O_RDONLY)
        self._mm = mmap.mmap(self._fd, 0, access=mmap.ACCESS_READ)
        try:
            self._zip = zip_index(self._mm) or False
        except Exception:  # an unusual zip: the zip reader looks records up one by one
            self._zip = False
        if self._zip and "data.pkl" in self._zip.named:
            # the index gives every record: no need for torch's zip reader (which would parse
            # the 10⁵–10⁶-entry directory again: 0.7 s for 400k records, measured)
            named = self._zip.named
            if "byteorder" in named and self._record(*named["byteorder"]) != b"little":
                raise _NotFast("big-endian")
            data = self._record(*named["data.pkl"])
        else:
            self._reader = torch._C.PyTorchFileReader(str(self.path))
            if (self._reader.has_record("byteorder")
                    and self._reader.get_record("byteorder") != b"little"):
                raise _NotFast("big-endian")
            data = self._reader.get_record("data.pkl")
        with no_gc():
            return _FastUnpickler(data).load()

    def _record(self, offset: int, size: int) -> bytes:
        assert self._mm is not None
        if offset + size > len(self._mm):
            raise _NotFast("record past the end of the file")
        return self._mm[offset:offset + size]

    def _load_torch(self) -> Any:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return torch.load(self.path, weights_only=True, map_location="cpu")
        except pickle.UnpicklingError as e:
            msg = str(e)
            if "Unsupported global" in msg or "GLOBAL" in msg:
                m = re.search(r"GLOBAL ([\w.]+)", msg)
                what = f" ({m.group(1)})" if m else ""
                raise InputError(f"is not a plain torch file: loading it needs code{what}",
                                 path=self.path,
                                 fix="re-save it with plain containers (dict, list, tuple, str, "
                                     "float tensors), e.g. torch.save({'info': ..., 'metadata': "
                                     "[...]}, path)") from None
            raise InputError("is not a torch file (neither a torch zip archive nor a legacy "
                             "torch pickle)", path=self.path,
                             fix="pass a file written by torch.save") from None
        except Exception:  # torch raises many types for a non-torch file
            raise InputError("is not a torch file (neither a torch zip archive nor a legacy "
                             "torch pickle)", path=self.path,
                             fix="pass a file written by torch.save") from None

    # ---- describing tensors ------------------------------------------------------------------

    def column(self, col: list) -> TensorColumn:
        """Describe N elements (tensors, or anything else → not ok) without reading data."""
        n = len(col)
        ok = np.zeros(n, bool)
        numel = np.full(n, -1, np.int64)
        shape_code = np.full(n, -1, np.int64)
        dtype_code = np.full(n, -1, np.int64)
        why: dict[int, str] = {}
        if not self.fast:
            return self._column_torch(col, ok, numel, shape_code, dtype_code, why)
        types = set(map(type, col))
        if types == {_Ref}:
            idx, refs = np.arange(n), col
        else:
            mask = np.fromiter((type(x) is _Ref for x in col), bool, n)
            idx = np.flatnonzero(mask)
            refs = [col[i] for i in idx.tolist()]
            for i in np.flatnonzero(~mask).tolist():
                why[i] = "not a tensor"
        byte = np.zeros(n, np.int64)
        estride = np.ones(n, np.int64)
        if not len(refs):
            return TensorColumn(ok, numel, shape_code, [], dtype_code, [], why, byte, estride)
        sizes = list(map(attrgetter("size"), refs))
        lay_code, layouts = _codes(list(zip(sizes, map(attrgetter("stride"), refs))))
        shp_code, shapes = _codes(sizes)
        storages = list(map(attrgetter("storage"), refs))
        dt_code, dtypes = _codes(list(map(itemgetter(1), storages)))
        if not all(isinstance(d, np.dtype) for d in dtypes):
            raise InputError("a tensor's storage type is not a float storage", path=self.path,
                             fix="re-save the file with float32 tensors")
        rec_off, rec_size = self._records(list(map(itemgetter(2), storages)))
        st_numel = np.fromiter(map(itemgetter(4), storages), np.int64, len(refs))
        offset = np.fromiter(map(attrgetter("offset"), refs), np.int64, len(refs))
        itemsize = np.array([d.itemsize for d in dtypes], np.int64)[dt_code]
        # per layout: numel, element stride (1-D) or contiguity, extent in elements
        lay = np.array([_layout_info(s, st) for s, st in layouts], np.int64).reshape(-1, 3)
        l_numel, l_estride, l_extent = lay[lay_code].T
        inside = ((offset >= 0) & (offset + l_extent <= st_numel)
                  & (st_numel * itemsize <= rec_size))
        usable = inside & (l_estride > 0)
        ok[idx] = usable
        numel[idx] = l_numel
        shape_code[idx] = shp_code
        dtype_code[idx] = dt_code
        byte[idx] = rec_off + offset * itemsize
        estride[idx] = np.maximum(l_estride, 1)
        for k in np.flatnonzero(~usable).tolist():
            why[int(idx[k])] = ("tensor data lies outside its record" if not inside[k] else
                                "an unsupported strided layout (re-save it contiguous)")
        return TensorColumn(ok, numel, shape_code, shapes, dtype_code, dtypes, why, byte, estride)

    def _records(self, keys: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """(data offsets, sizes) of storage records ``keys``."""
        if self._zip and keys:
            z = self._zip
            try:
                k = np.fromiter(map(int, keys), np.int64, len(keys))
            except ValueError:
                k = None
            if k is not None and k.min() >= 0 and k.max() < len(z.lut) and (z.lut[k] >= 0).all():
                r = z.lut[k]
                return z.data[r], z.size[r]
        try:
            if self._reader is None:
                self._reader = torch._C.PyTorchFileReader(str(self.path))
            got = [(self._reader.get_record_offset(f"data/{k}"),
                    self._reader.get_record_size(f"data/{k}")) for k in keys]
        except RuntimeError:
            raise InputError("a tensor's data record is missing from the zip archive",
                             path=self.path, fix="the file is truncated or corrupt: copy or "
                                                 "re-save it") from None
        a = np.array(got, np.int64).reshape(-1, 2)
        return a[:, 0], a[:, 1]

    @staticmethod
    def _column_torch(col: list, ok: np.ndarray, numel: np.ndarray, shape_code: np.ndarray,
                      dtype_code: np.ndarray, why: dict[int, str]) -> TensorColumn:
        shapes: dict = {}
        dtypes: dict = {}
        for i, x in enumerate(col):
            if not isinstance(x, torch.Tensor):
                why[i] = "not a tensor"
                continue
            if not x.is_floating_point() or x.dtype == torch.bfloat16:
                why[i] = f"a {str(x.dtype).removeprefix('torch.')} tensor, not float"
                continue
            ok[i] = True
            numel[i] = x.numel()
            shape_code[i] = shapes.setdefault(tuple(x.shape), len(shapes))
            dtype_code[i] = dtypes.setdefault(np.dtype(str(x.dtype).removeprefix("torch.")),
                                              len(dtypes))
        return TensorColumn(ok, numel, shape_code, list(shapes), dtype_code, list(dtypes), why,
                            items=col)

    # ---- reading data ------------------------------------------------------------------------

    def _view(self, dtype: np.dtype) -> np.ndarray:
        v = self._views.get(dtype)
        if v is None:
            assert self._mm is not None
            v = self._views[dtype] = np.frombuffer(self._mm, dtype=dtype,
                                                   count=len(self._mm) // dtype.itemsize)
        return v

    def gather(self, col: TensorColumn, idx: np.ndarray, width: int, *,
               out: np.ndarray | None = None) -> np.ndarray:
        """Elements ``idx`` of ``col`` (all ``width`` values, one dtype) → (n, width) array.

        Fast path, per chunk of rows: wide rows (≥ 1 page) are read with ``preadv`` of the
        file span that holds them (no page faults, nothing mapped) and cut out of it — one
        strided copy when they lie at a constant stride; narrow rows by one vectorised fancy
        index on the memory map, whose pages are released after each chunk."""
        n = len(idx)
        if n == 0:
            return np.zeros((0, width), np.float32)
        if not self.fast:
            assert col.items is not None
            return torch.stack([col.items[i].reshape(-1) for i in idx.tolist()]).numpy()
        dtype = col.dtypes[int(col.dtype_code[idx[0]])]
        assert self._mm is not None and col.byte is not None and col.estride is not None
        start, es = col.byte[idx], col.estride[idx]
        if out is None or out.dtype != dtype or out.shape[1] != width or len(out) < n:
            out = np.empty((n, width), dtype=dtype)
        else:  # a reused buffer: its pages are already mapped (no first-touch faults)
            out = out[:n]
        isz = dtype.itemsize
        if (start % isz).any():  # unaligned records (not written by torch.save): bytes
            raw = np.frombuffer(self._mm, np.uint8)
            cols = (np.arange(width)[None, :] * es[:, None] * isz)[..., None] + np.arange(isz)
            step = max(1, min(GATHER_VALUES // (width * isz), GATHER_ROWS))
            for a in range(0, n, step):
                b = min(n, a + step)
                out.view(np.uint8).reshape(n, width * isz)[a:b] = \
                    raw[start[a:b, None, None] + cols[a:b]].reshape(b - a, -1)
                self.release()
            return out
        # rows per chunk: bounded by the index size and by the pages touched between releases
        step = max(1, min(GATHER_VALUES // max(width, 1), GATHER_ROWS))
        nbytes = width * isz
        if bool((es == 1).all()) and nbytes >= mmap.PAGESIZE:
            for a in range(0, n, step):
                b = min(n, a + step)
                self._read_rows(start[a:b], nbytes, out[a:b].view(np.uint8).reshape(b - a, -1))
            return out
        view = self._view(dtype)
        first = start // isz
        for a in range(0, n, step):
            b = min(n, a + step)
            out[a:b] = view[first[a:b, None] + np.arange(width)[None, :] * es[a:b, None]]
            self.release()
        return out

    def _read_rows(self, start: np.ndarray, nbytes: int, out: np.ndarray) -> None:
        """Rows of ``nbytes`` at file offsets ``start`` → ``out`` (n, nbytes) uint8."""
        assert self._mm is not None
        lo, hi = int(start.min()), int(start.max()) + nbytes
        if hi - lo <= 4 * len(start) * nbytes:  # dense enough: one read of the whole span
            if self._span is None or len(self._span) < hi - lo:
                self._span = bytearray(hi - lo)
            got = os.preadv(self._fd, [memoryview(self._span)[:hi - lo]], lo)
            if got != hi - lo:
                raise InputError(f"a tensor record ends past the end of the file ({got} of "
                                 f"{hi - lo} bytes read)", path=self.path,
                                 fix="the file is truncated: copy it again")
            rel = start - lo
            # copy in the widest unit the alignment allows (a byte-wise strided copy is 8× slower)
            unit = next(u for u in (8, 4, 2, 1) if nbytes % u == 0 and not (rel % u).any())
            span = np.frombuffer(self._span, np.dtype(f"u{unit}"), count=(hi - lo) // unit)
            dst = out.view(np.dtype(f"u{unit}"))
            rel //= unit
            w = nbytes // unit
            d = np.diff(rel)
            if not len(d) or ((d == d[0]).all() and d[0] >= w):
                dst[:] = np.lib.stride_tricks.as_strided(
                    span[rel[0]:], shape=dst.shape,
                    strides=(int(d[0]) * unit if len(d) else 0, unit))
            else:
                for k, r in enumerate(rel.tolist()):
                    dst[k] = span[r:r + w]
        else:  # scattered: one read per row
            for k, o in enumerate(start.tolist()):
                if os.preadv(self._fd, [out[k]], o) != nbytes:
                    raise InputError("a tensor record ends past the end of the file",
                                     path=self.path, fix="the file is truncated: copy it again")

    def gather_f32(self, col: TensorColumn, idx: np.ndarray, width: int, *,
                   free: bool = False, out: np.ndarray | None = None
                   ) -> tuple[np.ndarray, int]:
        """:meth:`gather` for mixed dtypes → ((n, width) float32, rows that were cast).

        ``free``: drop the fallback's torch tensors once read (bounds memory); ``out``: a
        float32 buffer to fill when it fits."""
        codes = col.dtype_code[idx]
        if (codes == codes[0]).all() if len(codes) else True:
            out = self.gather(col, idx, width, out=out)
            cast = 0 if out.dtype == _F4 else len(idx)
            out = out.astype(np.float32, copy=False)
        else:
            out = np.empty((len(idx), width), np.float32)
            cast = 0
            for c in np.unique(codes).tolist():
                m = codes == c
                out[m] = self.gather(col, idx[m], width)
                cast += 0 if col.dtypes[c] == _F4 else int(m.sum())
        if free and col.items is not None:
            for i in idx.tolist():
                col.items[i] = None
        return out, cast

    def release(self) -> None:
        """Drop the file pages this process touched (they stay in the page cache)."""
        if self._mm is not None and hasattr(mmap, "MADV_DONTNEED"):
            self._mm.madvise(mmap.MADV_DONTNEED)

    def close(self) -> None:
        self._views.clear()
        self._reader = None
        self._span = None
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        if self._mm is not None:
            try:
                self._mm.close()
            except BufferError:  # a gathered view still refers to it; freed with it
                pass
            self._mm = None


def _u16(b: np.ndarray, pos: np.ndarray) -> np.ndarray:
    return b[pos].astype(np.int64) | (b[pos + 1].astype(np.int64) << 8)


def _u32(b: np.ndarray, pos: np.ndarray) -> np.ndarray:
    return _u16(b, pos) | (_u16(b, pos + 2) << 16)


def _strings(b: np.ndarray, start: np.ndarray, length: np.ndarray) -> list[str]:
    """Byte ranges of ``b`` → strings, gathered in one vectorised copy ("\n"-joined, split)."""
    if not len(start):
        return []
    ends = np.cumsum(length + 1)
    out = np.full(int(ends[-1]), ord("\n"), np.uint8)
    begin = np.repeat(ends - length - 1, length)
    dst = begin + np.arange(int(length.sum())) - np.repeat(
        np.concatenate([[0], np.cumsum(length)[:-1]]), length)
    out[dst] = b[np.repeat(start, length) + (dst - begin)]
    return bytes(out[:-1]).decode("utf-8", "replace").split("\n")


@dataclass(frozen=True)
class ZipIndex:
    """The records of a torch zip file: ``data/<int>`` storage records by integer key, and the
    other records (``data.pkl``, ``byteorder``, …) by name below the archive folder."""

    lut: np.ndarray       # (max key + 1,) record number of storage key k, -1 if none
    data: np.ndarray      # (R,) file offset of each record's data
    size: np.ndarray      # (R,) bytes
    named: dict[str, tuple[int, int]]   # other records: name → (offset, size)


def zip_index(mm: mmap.mmap) -> ZipIndex | None:
    """Parse a zip's central directory vectorised (a torch file holds one record per tensor
    storage: 10⁵–10⁶ of them; asking the zip reader per record costs seconds).

    Returns None for anything but plain stored (uncompressed) entries below 4 GiB, storage
    records not named ``<archive>/data/<int>``, or a directory that does not chain up exactly;
    callers then ask the zip reader per record."""
    buf = np.frombuffer(mm, np.uint8)
    e = mm.rfind(b"PK\x05\x06", max(0, len(mm) - 65536 - 22))
    if e < 0:
        return None
    _, _, _, _, total, cd_size, cd_off, _ = struct.unpack_from("<IHHHHIIH", mm, e)
    if total == 0xFFFF or cd_off == 0xFFFFFFFF or cd_size == 0xFFFFFFFF:  # zip64 end record
        loc = e - 20
        if loc < 0 or mm[loc:loc + 4] != b"PK\x06\x07":
            return None
        (z64,) = struct.unpack_from("<Q", mm, loc + 8)
        if mm[z64:z64 + 4] != b"PK\x06\x06":
            return None
        total, cd_size, cd_off = struct.unpack_from("<QQQ", mm, z64 + 32)
    cd = buf[cd_off:cd_off + cd_size]
    if len(cd) < 46:
        return None
    p = np.flatnonzero((cd[:-3] == 0x50) & (cd[1:-2] == 0x4B) & (cd[2:-1] == 1) & (cd[3:] == 2))
    p = p[p + 46 <= len(cd)]
    name_len = _u16(cd, p + 28)
    nxt = p + 46 + name_len + _u16(cd, p + 30) + _u16(cd, p + 32)
    if (len(p) != total or not len(p) or p[0] != 0 or nxt[-1] != len(cd)
            or not (nxt[:-1] == p[1:]).all()):
        return None  # a signature inside a name or extra field: not the plain layout
    method, size, local = _u16(cd, p + 10), _u32(cd, p + 20), _u32(cd, p + 42)
    if method.any() or (size == 0xFFFFFFFF).any() or (local == 0xFFFFFFFF).any():
        return None
    # data offset = after the local header's name and extra field; reading them touches one
    # page per record, so release the pages every 32k records (RSS would grow by the file)
    data = np.empty_like(local)
    for a in range(0, len(local), 1 << 15):
        h = local[a:a + (1 << 15)]
        data[a:a + len(h)] = h + 30 + _u16(buf, h + 26) + _u16(buf, h + 28)
        if hasattr(mmap, "MADV_DONTNEED"):
            mm.madvise(mmap.MADV_DONTNEED)
    # storage records: "<archive>/data/<int>"; the archive folder is the first name's
    start = p + 46
    first = bytes(cd[start[0]:start[0] + name_len[0]])
    if b"/" not in first:
        return None
    tag = np.frombuffer(first[:first.index(b"/") + 1] + b"data/", np.uint8)
    ok = name_len > len(tag)
    ok[ok] = (cd[start[ok, None] + np.arange(len(tag))] == tag).all(axis=1)
    rec = np.flatnonzero(ok)
    # decimal keys straight from the bytes: (R, width) digit matrix, right-aligned
    n_dig = name_len[rec] - len(tag)
    width = int(n_dig.max(initial=1))
    if width > 15:
        return None
    col = np.arange(width) - (width - n_dig)[:, None]          # digit index, < 0 = padding
    dig = cd[start[rec, None] + len(tag) + np.maximum(col, 0)].astype(np.int64) - ord("0")
    if ((col >= 0) & ((dig < 0) | (dig > 9))).any():
        return None
    keys = (np.where(col >= 0, dig, 0) * 10 ** np.arange(width - 1, -1, -1)).sum(axis=1)
    lut = np.full(int(keys.max(initial=-1)) + 1, -1, np.int64)
    lut[keys] = rec
    other = np.flatnonzero(~ok)
    cut = len(tag) - len("data/")
    names = _strings(cd, start[other] + cut, np.maximum(name_len[other] - cut, 0))
    named = {n: (int(data[i]), int(size[i])) for n, i in zip(names, other.tolist())}
    return ZipIndex(lut, data, size, named)


def _layout_info(size: tuple, stride: tuple) -> tuple[int, int, int]:
    """(numel, element stride if usable else 0, extent in elements) of a tensor layout:
    1-D tensors may be strided; others must be contiguous (stride 1 for size-1 dims aside)."""
    numel = math.prod(size)
    if numel == 0:
        return 0, 1, 0
    if len(size) == 1:
        return numel, stride[0] if stride[0] > 0 else 0, (size[0] - 1) * max(stride[0], 0) + 1
    expect, s = [], 1
    for d in reversed(size):
        expect.append(s)
        s *= d
    contiguous = all(d == 1 or a == b for d, a, b in zip(size, stride, reversed(expect)))
    return numel, 1 if contiguous else 0, numel


def to_plain(x: Any, depth: int = 0) -> Any:
    """A JSON-able copy of a source ``info`` value (tensors summarised)."""
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x if not (isinstance(x, float) and not math.isfinite(x)) else str(x)
    if isinstance(x, dict) and depth < 6:
        return {str(k): to_plain(v, depth + 1) for k, v in x.items()}
    if isinstance(x, (list, tuple)) and depth < 6:
        return [to_plain(v, depth + 1) for v in x]
    if type(x) is _Ref:
        return f"<tensor {list(x.size)}>"
    if isinstance(x, torch.Tensor):
        return f"<tensor {list(x.shape)} {x.dtype}>"
    return repr(x)[:200]


# =========================================================================== unpacking


REASON_MALFORMED, REASON_UNKNOWN, REASON_LENGTH, REASON_NONFINITE, REASON_LIMITS, REASON_ROTATION = (
    REJECT_REASONS.index(r) + 1 for r in ("malformed_row", "unknown_robot", "wrong_length",
                                          "non_finite", "out_of_limits", "bad_rotation"))


@dataclass
class Rows:
    """The ``metadata`` tuples of a file, unpacked into (N,) arrays and tensor columns.

    Malformed rows have ``q_len = -1`` and a ``detail``; ``robot``/``obj`` codes index
    ``robots``/``objects`` (code 0 = ``""``, for rows without a readable name)."""

    n: int
    arity: np.ndarray            # (N,) int64
    robot: np.ndarray            # (N,) int64 codes into robots
    obj: np.ndarray              # (N,) int64 codes into objects
    q_len: np.ndarray            # (N,) int64 q numel, -1 where malformed
    robots: list[str]
    objects: list[str]
    q: TensorColumn
    cmap: TensorColumn | None    # 4-tuple rows' contact maps
    cmap_shape: tuple[int, ...] | None
    detail: dict[int, str]       # malformed rows → why


def _names(col: list, n: int) -> tuple[np.ndarray, list[str], np.ndarray]:
    """A column of names → (codes with 0 = not a str, names with names[0] = "", (N,) is-str)."""
    is_str = np.fromiter((type(x) is str for x in col), bool, n) \
        if set(map(type, col)) != {str} else np.ones(n, bool)
    vals = col if is_str.all() else [x if type(x) is str else "" for x in col]
    codes, names = _codes(vals, first=("",))
    return codes, names, is_str


def unpack_rows(tf: TorchFile, rows: list | tuple) -> Rows:
    """Check and unpack every ``metadata`` tuple.

    A row is ``(q, object, robot)`` or ``(cmap, q, object, robot)`` with q a 1-D float tensor,
    names ``str`` and cmap a float tensor whose shape is the same in every row. A file whose
    rows are all tuples of one arity is split into columns by C-level ``map``; only files that
    mix arities take a per-row loop."""
    n = len(rows)
    detail: dict[int, str] = {}
    kinds = set(map(type, rows))
    arities = set(map(len, rows)) if kinds <= {tuple, list} else set()
    if n and kinds <= {tuple, list} and len(arities) == 1 and arities <= {3, 4}:
        k = arities.pop()
        cols = [list(map(itemgetter(j), rows)) for j in range(k)]
        arity = np.full(n, k, np.int64)
        cm_col = cols[0] if k == 4 else None
        q_col, o_col, r_col = cols[k - 3:]
    else:
        arity = np.zeros(n, np.int64)
        q_col, o_col, r_col = [None] * n, [None] * n, [None] * n
        cm_col = [None] * n
        for i, row in enumerate(rows):
            if type(row) is not tuple and type(row) is not list:
                detail[i] = f"a {type(row).__name__}, not a tuple"
                continue
            arity[i] = len(row)
            if len(row) == 3:
                q_col[i], o_col[i], r_col[i] = row
            elif len(row) == 4:
                cm_col[i], q_col[i], o_col[i], r_col[i] = row
            else:
                detail[i] = (f"a {len(row)}-tuple; rows are (q, object, robot) or "
                             "(cmap, q, object, robot)")
        if not (arity == 4).any():
            cm_col = None
    robot, robots, r_ok = _names(r_col, n)
    obj, objects, o_ok = _names(o_col, n)
    for i in np.flatnonzero(~(r_ok & o_ok)).tolist():
        detail.setdefault(i, "object and robot names must be strings")
    q = tf.column(q_col)
    ndim1 = np.array([len(s) == 1 for s in q.shapes] + [False], bool)[q.shape_code]
    for i in np.flatnonzero(q.ok & ~ndim1).tolist():
        detail.setdefault(i, f"q has shape {list(q.shapes[q.shape_code[i]])}; expected a 1-D "
                             "float tensor")
    for i, w in q.why.items():
        detail.setdefault(i, f"q: {w}")
    cmap, cmap_shape = None, None
    if cm_col is not None:
        cmap = tf.column(cm_col)
        four = arity == 4
        for i, w in cmap.why.items():
            if four[i]:
                detail.setdefault(i, f"contact map: {w}")
        good = four & cmap.ok
        if good.any():
            counts = np.bincount(cmap.shape_code[good])
            modal = int(counts.argmax())
            cmap_shape = cmap.shapes[modal]
            for i in np.flatnonzero(good & (cmap.shape_code != modal)).tolist():
                detail.setdefault(i, f"contact map of shape {list(cmap.shapes[cmap.shape_code[i]])}"
                                     f"; the file's maps are {list(cmap_shape)}")
    q_len = np.where(q.ok & ndim1, q.numel, -1)
    if detail:
        q_len[list(detail)] = -1
    return Rows(n, arity, robot, obj, q_len, robots, objects, q, cmap, cmap_shape, detail)


# =========================================================================== import


