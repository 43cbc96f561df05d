"""Scan loading, validation and normalisation (numpy + trimesh + stdlib; never torch).

The web API imports this module to validate uploads at submit time, so it must stay light: it imports
nothing from ``model/`` except :mod:`model.errors` and :mod:`model.options` (the caps), and nothing that
pulls in torch.

Safety rules every loader here follows:

* Parse from ``bytes`` with an explicit file type. No loader is handed a path or a resolver that can
  open files, so an upload's ``mtllib``/``TextureFile`` references are never followed.
* Check cheap headers (PLY, OFF, NPY, NPZ members) against the caps *before* parsing, so a header
  claiming billions of vertices is refused without allocating.
* Every exception raised while parsing becomes a :class:`~model.errors.ScanError` with a stable code.
* Keep the file's vertex order exactly: the correspondence outputs are indexed by input vertex.
"""

from __future__ import annotations

import io
import mmap
import os
import re
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import trimesh
from trimesh.exchange import off as _tm_off

from model.errors import ScanError
from model.options import MAX_POINTS, MAX_UPLOAD_BYTES, MIN_POINTS, canonical, canonical_up, units_for_extent

__all__ = [
    "SUPPORTED_TYPES",
    "DEFAULT_MAX_BYTES",
    "DEFAULT_MAX_POINTS",
    "DEFAULT_MIN_POINTS",
    "UP_AXES",
    "UNITS",
    "Scan",
    "Normalization",
    "file_type_from_name",
    "load_scan_bytes",
    "load_scan",
    "check_scan_file",
    "ScanInfo",
    "sniff_scan_bytes",
    "parse_up_axis",
    "parse_units",
    "resolve_units",
    "normalize",
    "ply_bytes",
    "save_ply",
]

#: File types we accept (lower-case extension without the dot). ``txt`` is read as XYZ text.
SUPPORTED_TYPES: tuple[str, ...] = ("ply", "obj", "stl", "off", "xyz", "pts", "txt", "npy", "npz")

# The caps are model.options' (one definition for the loader, the API and the CLI), in bytes.
DEFAULT_MAX_BYTES = MAX_UPLOAD_BYTES
DEFAULT_MAX_POINTS = MAX_POINTS
DEFAULT_MIN_POINTS = MIN_POINTS

#: A triangle mesh has about two faces per vertex; four leaves room for odd meshes while still
#: refusing a header that claims an absurd face count.
FACES_PER_POINT_CAP = 4
#: Widest NPY/NPZ point array we read (x, y, z plus attributes such as normals, colours, intensity).
MAX_ARRAY_COLUMNS = 16
#: How far into a PLY file we look for ``end_header`` (real headers are a few hundred bytes).
_PLY_MAX_HEADER = 64 * 1024

#: Read plain binary little-endian PLY files (vertices, optionally triangles) with numpy alone, straight
#: from the bytes or a memory map, instead of through trimesh: same points, faces, normals and errors,
#: without copying the data. ``NFICP_SCAN_FAST_PATH=0`` (or setting this to False) parses every PLY with
#: trimesh as before, e.g. to compare the two.
def _env_flag(value: str | None) -> bool:
    return (value or "1").strip().lower() not in ("0", "false", "no", "off")


FAST_PLY = _env_flag(os.environ.get("NFICP_SCAN_FAST_PATH"))

_TEXT_TYPES = ("xyz", "pts", "txt")


# --------------------------------------------------------------------------------------------------
# file types


def _check_type(file_type: str) -> str:
    """Normalise an explicit file type (``"PLY"``, ``".ply"`` -> ``"ply"``) or raise 415."""
    if not isinstance(file_type, str):
        raise ScanError("unsupported_type", f"file type must be a string, got {type(file_type).__name__}", 415)
    ft = file_type.strip().lower().lstrip(".")
    if ft not in SUPPORTED_TYPES:
        raise ScanError(
            "unsupported_type",
            f"unsupported file type {file_type!r}; supported: {', '.join(SUPPORTED_TYPES)}",
            415,
        )
    return ft


def file_type_from_name(filename: str | os.PathLike) -> str:
    """File type from a file name's extension (case-insensitive), e.g. ``"Scan.PLY"`` -> ``"ply"``.

    Raises ``ScanError("unsupported_type", ..., 415)`` when the name has no extension or an unknown one.
    Upload names may carry Windows paths, so both separators are stripped before looking at the suffix.
    """
    name = str(filename).replace("\\", "/").rsplit("/", 1)[-1]
    if "." not in name.strip(".") or name.endswith("."):
        raise ScanError(
            "unsupported_type",
            f"cannot tell the file type of {name!r}: no extension; supported: {', '.join(SUPPORTED_TYPES)}",
            415,
        )
    return _check_type(name.rsplit(".", 1)[-1])


# --------------------------------------------------------------------------------------------------
# the loaded scan


@dataclass(eq=False)
class Scan:
    """A loaded scan.

    ``points`` (N, 3) float64 are the file's vertices in the file's order (STL: triangle corners in
    order, since STL shares no vertices); ``faces`` (F, 3) int64 triangle indices into ``points`` or
    ``None`` for a point cloud; ``normals`` (N, 3) float64 per-point normals when the file had them.
    """

    points: np.ndarray
    faces: np.ndarray | None
    normals: np.ndarray | None
    file_type: str

    @property
    def is_mesh(self) -> bool:
        """True when the scan has at least one face."""
        return self.faces is not None and len(self.faces) > 0

    @property
    def num_points(self) -> int:
        return int(len(self.points))

    @property
    def num_faces(self) -> int:
        return 0 if self.faces is None else int(len(self.faces))


@dataclass(frozen=True)
class _Caps:
    max_bytes: int
    max_points: int
    min_points: int

    @property
    def max_faces(self) -> int:
        return FACES_PER_POINT_CAP * self.max_points


# --------------------------------------------------------------------------------------------------
# shared helpers


def _unparsable(file_type: str, why: str) -> ScanError:
    return ScanError("unparsable", f"cannot parse the {file_type.upper()} file: {why}", 422)


def _too_many_points(n: int, cap: int, what: str = "points") -> ScanError:
    return ScanError("too_many_points", f"the scan has {n} {what}; the limit is {cap}", 413)


def _guarded(file_type: str, fn: Callable[[], Any]) -> Any:
    """Run a parser, converting any exception it raises into a ScanError.

    Third-party parsers raise anything (ValueError, IndexError, KeyError, UnicodeDecodeError, struct
    errors, NameError...). Callers must only ever see ScanError with a stable code.
    """
    try:
        return fn()
    except ScanError:
        raise
    except MemoryError as exc:  # a hostile file that got past the header checks
        raise ScanError("too_large", f"the {file_type.upper()} file needs too much memory to parse", 413) from exc
    except Exception as exc:  # noqa: BLE001 - deliberately total: see docstring
        why = f"{type(exc).__name__}: {exc}"
        raise _unparsable(file_type, why[:300]) from exc


def _decode_text(data: bytes, file_type: str) -> str:
    """Bytes -> text for the text formats; NUL bytes mean binary data, not text."""
    if b"\x00" in data:
        raise _unparsable(file_type, "binary data where text was expected")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        # some exporters write Latin-1 comments or group names; the numbers are ASCII either way
        return data.decode("latin-1")


#: Text is read in windows of this many bytes, each ending at a line end, so that no upload is ever split
#: into one Python string per line at once (a line costs ~50 bytes of overhead: ten times a short row).
#: It is also the longest line accepted: no row of a point cloud or mesh comes near it.
MAX_LINE_BYTES = 64 * 1024


def _text_windows(data: bytes, file_type: str, start: int = 0, stop: int | None = None):
    """The lines of ``data[start:stop]``, one window (a list of str, at most ~64 kB of text) at a time.

    NUL bytes mean binary data: refused. A UTF-8 byte-order mark is skipped; the rest is read as Latin-1,
    which never fails (the numbers are ASCII either way; only comments and names could be anything).
    A line longer than :data:`MAX_LINE_BYTES` is refused: a hostile single line would otherwise be split
    into millions of tokens at once."""
    stop = len(data) if stop is None else stop
    if data.find(b"\x00", start, stop) >= 0:
        raise _unparsable(file_type, "binary data where text was expected")
    pos = start + 3 if data.startswith(b"\xef\xbb\xbf", start) else start
    while pos < stop:
        end = min(stop, pos + MAX_LINE_BYTES)
        if end < stop:
            nl = data.rfind(b"\n", pos, end)
            if nl < 0:
                raise _unparsable(file_type, f"a line longer than {MAX_LINE_BYTES} bytes: not a scan")
            end = nl + 1
        yield data[pos:end].decode("latin-1").splitlines()
        pos = end


class _StreamCheck:
    """The refusals of :func:`_check_points` and :func:`_check_faces`, made on chunks of points as a loader
    yields them: same codes and counts, without ever holding the scan's points. What
    :func:`check_scan_file` uses for formats it can read in pieces."""

    def __init__(self, file_type: str, caps: _Caps):
        self.file_type, self.caps = file_type, caps
        self.n = self.bad = self.faces = 0
        self.distinct: set[bytes] = set()

    def add(self, pts: np.ndarray) -> None:
        pts = np.asarray(pts)
        self.n += len(pts)
        if self.n > self.caps.max_points:
            raise _too_many_points(self.n, self.caps.max_points, "points (or more)")
        if pts.dtype.kind == "f":
            finite = np.isfinite(pts).all(axis=1)
            self.bad += int(len(pts) - finite.sum())
            if not finite.all():
                pts = pts[finite]
        if len(self.distinct) < self.caps.min_points and len(pts) and (pts == pts[0]).all():
            self.distinct.add((np.asarray(pts[0], dtype=np.float64) + 0.0).tobytes())  # one row, many copies
        elif len(self.distinct) < self.caps.min_points and len(pts):
            # by value, as np.unique compares rows (-0.0 == 0.0): float64 with negative zeros folded
            rows = np.unique(np.asarray(pts, dtype=np.float64) + 0.0, axis=0)
            for row in rows[: self.caps.min_points]:
                self.distinct.add(row.tobytes())

    def add_faces(self, count: int) -> None:
        self.faces += count
        if self.faces > self.caps.max_faces:
            raise _too_many_points(self.faces, self.caps.max_faces, "faces (or more)")

    def finish(self) -> int:
        n, ft = self.n, self.file_type
        if n == 0:
            raise ScanError("empty", f"the {ft.upper()} file holds no points", 422)
        if self.bad:
            raise ScanError("non_finite", f"{self.bad} of {n} points have NaN or infinite coordinates", 422)
        if len(self.distinct) < self.caps.min_points:
            raise ScanError("too_few_points",
                            f"the scan has fewer than {self.caps.min_points} distinct points ({n} in all)", 422)
        return n


def _parse_xyz_rows(rows: list[str]) -> np.ndarray:
    """(N, 3) float64 from whitespace-separated text rows: the first three numbers of each row.

    numpy's C text parser is ~10x faster than splitting in Python; it raises ValueError on a
    non-numeric field or a row with fewer than three columns (extra columns are ignored).
    """
    return np.loadtxt(rows, usecols=(0, 1, 2), dtype=np.float64, comments=None, ndmin=2).reshape(len(rows), 3)


def _is_int_token(tok: str) -> bool:
    return re.fullmatch(r"[+]?\d+", tok) is not None


# --------------------------------------------------------------------------------------------------
# PLY


_PLY_TYPE_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1,
    "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
    "int": 4, "uint": 4, "int32": 4, "uint32": 4,
    "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}


_PLY_NUMPY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}


@dataclass
class _PlyElement:
    name: str
    count: int
    # (name, size in bytes or None for a list, count size, item size) per property
    props: list[tuple[str, int | None, int, int]] = field(default_factory=list)
    # (type, None) or, for a list, (count type, item type) per property, as written in the header
    types: list[tuple[str, str | None]] = field(default_factory=list)


def _ply_header(data: Any) -> tuple[str, list[_PlyElement], int]:
    """Parse a PLY header without touching the body: (format, elements, body offset).

    Done by hand so that counts can be checked against the caps before trimesh allocates anything.
    ``data`` is the whole file as ``bytes`` or a read-only ``mmap`` (only ``find``, slicing and ``len``
    are used).
    """
    if not (data[:4] == b"ply\n" or data[:5] == b"ply\r\n"):
        raise _unparsable("ply", "missing 'ply' magic line")
    end = data.find(b"end_header", 0, _PLY_MAX_HEADER)
    if end < 0:
        raise _unparsable("ply", "header not terminated by 'end_header' (truncated or not a PLY file)")
    nl = data.find(b"\n", end)
    body_start = len(data) if nl < 0 else nl + 1
    try:
        header = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise _unparsable("ply", "header is not ASCII") from None
    fmt = None
    elements: list[_PlyElement] = []
    for raw in header.splitlines()[1:]:
        tok = raw.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3:
            if not _is_int_token(tok[2]):
                raise _unparsable("ply", f"bad element count {tok[2]!r}")
            if any(e.name == tok[1] for e in elements):
                raise _unparsable("ply", f"element {tok[1][:40]!r} declared twice")
            elements.append(_PlyElement(tok[1], int(tok[2])))
        elif tok[0] == "property" and elements:
            if len(tok) == 5 and tok[1] == "list":
                if tok[2] not in _PLY_TYPE_SIZES or tok[3] not in _PLY_TYPE_SIZES:
                    raise _unparsable("ply", f"unknown property type in {raw.strip()!r}")
                elements[-1].props.append((tok[4], None, _PLY_TYPE_SIZES[tok[2]], _PLY_TYPE_SIZES[tok[3]]))
                elements[-1].types.append((tok[2], tok[3]))
            elif len(tok) == 3 and tok[1] in _PLY_TYPE_SIZES:
                elements[-1].props.append((tok[2], _PLY_TYPE_SIZES[tok[1]], 0, 0))
                elements[-1].types.append((tok[1], None))
            else:
                raise _unparsable("ply", f"bad property line {raw.strip()!r}")
        else:
            raise _unparsable("ply", f"unexpected header line {raw.strip()!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise _unparsable("ply", f"unknown format {fmt!r}")
    return fmt, elements, body_start


def _check_ply_header(data: Any, caps: _Caps, parsed: tuple | None = None) -> tuple[int, int]:
    """Validate a PLY header against the caps and the body size: (declared vertices, declared faces).

    ``data`` may be a memory map for a binary file (an ASCII body is counted with ``bytes`` methods).
    ``parsed`` is ``_ply_header(data)`` when the caller already has it.
    """
    fmt, elements, body_start = parsed if parsed is not None else _ply_header(data)
    by_name = {e.name: e for e in elements}
    vertex = by_name.get("vertex")
    if vertex is None:
        raise _unparsable("ply", "no 'vertex' element")
    names = {p[0] for p in vertex.props}
    if not {"x", "y", "z"} <= names:
        raise _unparsable("ply", "vertex element lacks x, y, z properties")
    if any(p[0] in ("x", "y", "z") and p[1] is None for p in vertex.props):
        raise _unparsable("ply", "vertex x, y, z must be numbers, not lists")
    n_faces = by_name["face"].count if "face" in by_name else 0
    if vertex.count > caps.max_points:
        raise _too_many_points(vertex.count, caps.max_points, "vertices (declared in the PLY header)")
    if n_faces > caps.max_faces:
        raise _too_many_points(n_faces, caps.max_faces, "faces (declared in the PLY header)")
    body = len(data) - body_start
    if fmt == "ascii":
        # one line per element at least: catches a truncated ASCII body, which trimesh would
        # otherwise load silently short
        lines = data.count(b"\n", body_start) + (0 if data.endswith(b"\n") else 1)
        need = sum(e.count for e in elements)
        if lines < need:
            raise _unparsable("ply", f"truncated: header declares {need} rows, body has {lines} lines")
    else:
        # smallest possible body: fixed properties plus, for lists, the count and (for faces) 3 items
        need = 0
        for e in elements:
            row = 0
            for _, size, csize, isize in e.props:
                row += size if size is not None else csize + (3 * isize if e.name == "face" else 0)
            need += e.count * row
        if body < need:
            raise _unparsable("ply", f"truncated: header needs at least {need} body bytes, file has {body}")
    return vertex.count, n_faces


@dataclass(frozen=True)
class _PlyLayout:
    """Where the arrays of a plain binary little-endian PLY lie: read with ``np.frombuffer``, no parser."""

    n_vertices: int
    vertex_dtype: np.dtype
    vertex_offset: int
    n_faces: int
    face_dtype: np.dtype | None
    face_offset: int


# Bytes a header may hold for the fast path: printable ASCII, tabs and line ends.
_FAST_HEADER_CHARS = re.compile(rb"[\x20-\x7e\t\r\n]*")


def _fast_ply_layout(data: Any, parsed: tuple) -> _PlyLayout | None:
    """The layout of ``data`` when the numpy fast path reads it exactly as trimesh's loader would, else None.

    Taken only for files whose every detail both readers agree on: binary little-endian; a plain header
    (format on the second line, no blank or odd lines, ``end_header`` alone on its line); a ``vertex``
    element of scalar properties with distinct names, and at most a ``face`` element holding one
    ``vertex_indices``/``vertex_index`` list of integers whose first row has 3 items (and then no
    texture-coordinate vertex properties, which trimesh would index with the faces); and a body of
    exactly the size that layout needs. trimesh reads a list's length from its first row and the rest
    at that stride, which is what this does. Anything else (ASCII, big-endian, quads, extra elements,
    trailing or missing bytes...) goes through trimesh, so its errors stay as they were.
    """
    fmt, elements, body_start = parsed
    if fmt != "binary_little_endian" or not 0 < body_start <= len(data):
        return None
    header = data[:body_start]
    if not header.endswith(b"\n") or not _FAST_HEADER_CHARS.fullmatch(header):
        return None
    lines = header[:-1].split(b"\n")
    if any(b"\r" in (line[:-1] if line.endswith(b"\r") else line) for line in lines):
        return None  # a CR that does not end a line: the two readers would split lines differently
    toks = [line.split() for line in lines]
    if (
        len(toks) < 3
        or toks[0] != [b"ply"]
        or toks[1] != [b"format", b"binary_little_endian", b"1.0"]
        or toks[-1] != [b"end_header"]
        or any(not t for t in toks)
    ):
        return None
    if [e.name for e in elements] not in (["vertex"], ["vertex", "face"]):
        return None
    vertex = elements[0]
    names = [p[0] for p in vertex.props]
    if len(set(names)) != len(names) or any(t[1] is not None for t in vertex.types):
        return None
    vdt = np.dtype([(n, "<" + _PLY_NUMPY_TYPES[t[0]]) for n, t in zip(names, vertex.types)])
    v_bytes = vertex.count * vdt.itemsize
    body = len(data) - body_start
    n_faces, fdt = 0, None
    if len(elements) == 2:
        face = elements[1]
        if len(face.props) != 1 or face.types[0][1] is None or face.props[0][0] not in ("vertex_indices",
                                                                                          "vertex_index"):
            return None
        ctype, itype = (_PLY_NUMPY_TYPES[t] for t in face.types[0])
        if itype[0] == "f":
            return None
        if face.count:
            at = body_start + v_bytes
            if body < v_bytes + int(ctype[1]):
                return None
            if int(np.frombuffer(data, dtype="<" + ctype, count=1, offset=at)[0]) != 3:
                return None
            if any({u, v} <= set(names) for u, v in (("texture_u", "texture_v"), ("u", "v"), ("s", "t"))):
                return None
            n_faces = face.count
            fdt = np.dtype([("n", "<" + ctype), ("v", "<" + itype, (3,))])
    if body != v_bytes + (n_faces * fdt.itemsize if fdt is not None else 0):
        return None
    return _PlyLayout(vertex.count, vdt, body_start, n_faces, fdt, body_start + v_bytes)


def _fast_ply_views(data: Any, layout: _PlyLayout) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(N, 3) positions, (F, 3) faces or None, and the vertex records: views of ``data``, not copies
    (positions are a copy only when x, y, z are not three adjacent fields of one type)."""
    v = np.frombuffer(data, dtype=layout.vertex_dtype, count=layout.n_vertices, offset=layout.vertex_offset)
    fx, fy, fz = (layout.vertex_dtype.fields[c] for c in "xyz")
    t = fx[0]
    if fy[0] == t and fz[0] == t and fy[1] == fx[1] + t.itemsize and fz[1] == fy[1] + t.itemsize:
        xyz = np.ndarray((layout.n_vertices, 3), dtype=t, buffer=data, offset=layout.vertex_offset + fx[1],
                         strides=(layout.vertex_dtype.itemsize, t.itemsize))
    else:
        xyz = np.column_stack([v["x"], v["y"], v["z"]])
    faces = None
    if layout.face_dtype is not None:
        rows = np.frombuffer(data, dtype=layout.face_dtype, count=layout.n_faces, offset=layout.face_offset)
        if not (rows["n"] == 3).all():
            raise _list_lengths_differ("face")
        faces = rows["v"]
    return xyz, faces, v


def _fast_ply_arrays(data: Any, layout: _PlyLayout) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """What ``_load_ply`` returns, read by the fast path; every array is a copy (``data`` may be closed)."""
    xyz, faces, v = _fast_ply_views(data, layout)
    pts = np.array(xyz, dtype=np.float64)
    f = None if faces is None else np.array(faces, dtype=np.int64)
    normals = None
    if {"nx", "ny", "nz"} <= set(layout.vertex_dtype.names):
        normals = np.column_stack([v["nx"], v["ny"], v["nz"]]).astype(np.float64)
    return pts, f, normals


_NON_BLANK = re.compile(rb"\S")


def _ascii_ply_declared(data: bytes, parsed: tuple) -> int:
    """Where an ASCII PLY's body ends: after the rows its header declares; anything but blanks after them
    is refused. 120 declared vertices followed by millions of junk lines are refused by counting line
    ends, before a line is split (trimesh's reader made an array of every line: ~60x the upload)."""
    _, elements, body_start = parsed
    need, pos = sum(e.count for e in elements), body_start
    window = 1 << 20
    while need > 0 and pos < len(data):
        end = min(len(data), pos + window)
        in_window = data.count(b"\n", pos, end)
        if in_window < need:
            need -= in_window
            pos = end
            continue
        for _ in range(need):
            pos = data.index(b"\n", pos) + 1
        need = 0
    if need == 0 and _NON_BLANK.search(data, pos):
        raise _unparsable("ply", "data after the rows the header declares")
    return pos if need == 0 else len(data)


def _list_lengths_differ(element: str) -> ScanError:
    return _unparsable("ply", f"the lists of element {element[:40]!r} differ in length: a binary PLY is read "
                       "with the length of its first row")


def _binary_ply_rows(data: Any, parsed: tuple) -> dict[str, np.ndarray | None]:
    """Every element of a binary PLY (either byte order) as a structured numpy view of ``data`` (``bytes``
    or a memory map): no parser, no copy. A list property has the length of its first row in every row
    (trimesh's rule too), checked on all rows; the elements must fill the body exactly. Each count is
    checked against the bytes left before anything is made, so no header can make this allocate more than
    a view. An element whose rows hold no bytes maps to None."""
    fmt, elements, at = parsed
    order = "<" if fmt == "binary_little_endian" else ">"
    out: dict[str, np.ndarray | None] = {}
    for e in elements:
        fields: list[tuple] = []
        lists, prefix = [], 0
        for (name, size, csize, isize), (t, item) in zip(e.props, e.types):
            if item is None:
                fields.append((name, order + _PLY_NUMPY_TYPES[t]))
                prefix += size
                continue
            ctype, k = order + _PLY_NUMPY_TYPES[t], 0
            if e.count:
                if at + prefix + csize > len(data):
                    raise _unparsable("ply", f"truncated in element {e.name[:40]!r}")
                k = int(np.frombuffer(data, dtype=ctype, count=1, offset=at + prefix)[0])
                if k < 0 or k * isize > len(data):
                    raise _unparsable("ply", f"a list of element {e.name[:40]!r} declares {k} items")
            fields += [(name + " count", ctype), (name, order + _PLY_NUMPY_TYPES[item], (k,))]
            lists.append(name)
            prefix += csize + k * isize
        dtype = _guarded("ply", lambda: np.dtype(fields))  # a property named twice: unparsable
        need = e.count * dtype.itemsize
        if len(data) - at < need:
            raise _unparsable("ply", f"truncated: element {e.name[:40]!r} needs {need} bytes, "
                              f"{len(data) - at} are left")
        rows = None
        if e.count and dtype.itemsize:
            rows = np.frombuffer(data, dtype=dtype, count=e.count, offset=at)
            for name in lists:
                if not (rows[name + " count"] == rows[name + " count"][0]).all():
                    raise _list_lengths_differ(e.name)
        out[e.name] = rows
        at += need
    if at != len(data):
        raise _unparsable("ply", f"{len(data) - at} bytes after the elements the header declares")
    return out


def _face_index_property(face: _PlyElement) -> str:
    """The list property of a ``face`` element that holds its vertex indices."""
    lists = [p[0] for p in face.props if p[1] is None]
    for name in ("vertex_indices", "vertex_index"):
        if name in lists:
            return name
    if len(lists) == 1:
        return lists[0]
    raise _unparsable("ply", "the face element has no vertex_indices list")


def _polygon_shape(file_type: str, poly: np.ndarray) -> None:
    """(F, k) polygon corners must be integers, at least 3 a polygon (before they become triangles)."""
    if poly.dtype.kind not in ("i", "u"):
        raise _unparsable(file_type, f"faces have shape {poly.shape} / dtype {poly.dtype}")
    if len(poly) and poly.shape[1] < 3:
        raise _unparsable(file_type, f"faces with {poly.shape[1]} corners")


def _polygon_check(file_type: str, poly: np.ndarray, n: int, caps: _Caps) -> int:
    """What :func:`_check_faces` would say of ``_triangles(poly)``, without making them: (F, k) integer
    polygon corners indexing ``n`` points. Returns the triangle count."""
    _polygon_shape(file_type, poly)
    n_tri = len(poly) * max(0, poly.shape[1] - 2)
    if n_tri > caps.max_faces:
        raise _too_many_points(n_tri, caps.max_faces, "faces")
    if len(poly) and (poly.min() < 0 or poly.max() >= n):
        raise _unparsable(file_type, f"faces reference vertices outside 0..{n - 1}")
    return n_tri


def _fan(flat: np.ndarray, starts: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Triangles (m, 3) of polygons whose ``corners[r]`` indices start at ``flat[starts[r]]``, fanned from
    each polygon's first corner (a quad a b c d gives a b c and a c d), polygon by polygon in order."""
    per = corners - 2
    row = np.repeat(np.arange(len(corners)), per)
    t = np.arange(len(row)) - np.repeat(np.cumsum(per) - per, per) + 1
    base = starts[row]
    return np.stack([flat[base], flat[base + t], flat[base + t + 1]], axis=1)


def _triangles(poly: np.ndarray) -> np.ndarray:
    """(F, k) polygon corners -> (F * (k - 2), 3) int64 triangles (k = 3: the same rows)."""
    f, k = poly.shape
    if k == 3:
        return np.array(poly, dtype=np.int64)
    return _fan(np.asarray(poly, dtype=np.int64).reshape(-1), np.arange(f) * k, np.full(f, k))


def _binary_ply_views(data: Any, parsed: tuple) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(N, 3) positions, (F, k) polygon corners or None, and the vertex records of a binary PLY: views of
    ``data`` where the layout allows (see :func:`_binary_ply_rows`)."""
    from numpy.lib.recfunctions import structured_to_unstructured

    rows = _binary_ply_rows(data, parsed)
    v = rows["vertex"]
    xyz = structured_to_unstructured(v[["x", "y", "z"]], copy=False)  # a view for three like fields
    poly = None
    elements = {e.name: e for e in parsed[1]}
    if rows.get("face") is not None:
        poly = rows["face"][_face_index_property(elements["face"])]
    return xyz, poly, v


def _binary_ply_arrays(data: Any, parsed: tuple) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """What ``_load_ply`` returns for any binary PLY; every array is a copy (``data`` may be closed)."""
    xyz, poly, v = _binary_ply_views(data, parsed)
    pts = np.array(xyz, dtype=np.float64)
    faces = None
    if poly is not None and len(poly):
        _polygon_shape("ply", poly)
        faces = _triangles(poly)
    normals = None
    if {"nx", "ny", "nz"} <= set(v.dtype.names) and all(v.dtype[c].shape == () for c in ("nx", "ny", "nz")):
        normals = np.column_stack([v["nx"], v["ny"], v["nz"]]).astype(np.float64)
    return pts, faces, normals


def _ascii_rows(lines: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows of numbers as (all numbers in order, index of each row's first number, numbers per row).
    numpy's C parser when every row has as many numbers; row by row otherwise (mixed polygons)."""
    try:
        arr = np.loadtxt(lines, dtype=np.float64, comments=None, ndmin=2)
        if len(arr) == len(lines):  # loadtxt skips blank lines: then go row by row
            m, c = arr.shape
            return arr.reshape(-1), np.arange(m) * c, np.full(m, c)
    except ValueError:
        pass
    toks = [line.split() for line in lines]
    lengths = np.fromiter(map(len, toks), dtype=np.int64, count=len(toks))
    flat = np.array([t for row in toks for t in row], dtype=np.float64)
    return flat, np.cumsum(lengths) - lengths, lengths


def _ascii_element(e: _PlyElement, lines: list[str]) -> dict[str, Any]:
    """The properties of ``lines`` (rows of element ``e``): a scalar property's values, a list property's
    (index of its first item in the numbers, item counts) with the numbers under ``""``."""
    flat, pos, lengths = _guarded("ply", lambda: _ascii_rows(lines))
    end = pos + lengths
    out: dict[str, Any] = {"": flat}
    for (name, *_), (_, item) in zip(e.props, e.types):
        if (pos >= end).any():
            raise _unparsable("ply", f"a row of element {e.name[:40]!r} has too few numbers")
        if item is None:
            out[name] = flat[pos]
            pos = pos + 1
        else:
            k = flat[pos]
            if (k < 0).any() or (k != np.floor(k)).any():
                raise _unparsable("ply", f"a list of element {e.name[:40]!r} has a bad item count")
            k = k.astype(np.int64)
            out[name] = (pos + 1, k)
            pos = pos + 1 + k
    if (pos != end).any():
        raise _unparsable("ply", f"a row of element {e.name[:40]!r} does not match its properties")
    return out


def _ascii_ply_chunks(data: bytes, parsed: tuple, caps: _Caps):
    """An ASCII PLY whose header was checked, read in windows of text: yields ("vertex", (k, 3) float64
    points, (k, 3) normals or None) and ("face", (m, 3) int64 triangles) as rows come. Each element takes the
    rows its header declares, in order; elements other than vertex and face are skipped unread. Numbers are
    cast to their declared type (float32 for ``float``), as trimesh does; polygons are fanned; face indices
    are checked against the declared vertex count, and the triangle cap as they come. Never more than a
    window's worth of text is split."""
    _, elements, body_start = parsed
    stop = _ascii_ply_declared(data, parsed)
    by_name = {e.name: e for e in elements}
    vertex, face = by_name["vertex"], by_name.get("face")
    index = _face_index_property(face) if face is not None and face.count else None
    vtypes = {p[0]: np.dtype(_PLY_NUMPY_TYPES[t]) for p, (t, item) in zip(vertex.props, vertex.types)
              if item is None}  # the scalar properties (x, y, z are: see _check_ply_header)
    with_normals = {"nx", "ny", "nz"} <= set(vtypes)
    plan = [e for e in elements if e.count]
    at, left, n_tri = 0, (plan[0].count if plan else 0), 0

    def col(fields: dict, name: str) -> np.ndarray:
        return fields[name].astype(vtypes[name]).astype(np.float64)

    for window in _text_windows(data, "ply", body_start, stop):
        i = 0
        while i < len(window):
            if at == len(plan):
                if any(line.strip() for line in window[i:]):
                    raise _unparsable("ply", "data after the rows the header declares")
                break
            e = plan[at]
            take = window[i:i + left]
            i, left = i + len(take), left - len(take)
            if e is vertex:
                f = _ascii_element(e, take)
                pts = np.column_stack([col(f, c) for c in "xyz"])
                yield "vertex", pts, (np.column_stack([col(f, c) for c in ("nx", "ny", "nz")])
                                      if with_normals else None)
            elif e is face:
                f = _ascii_element(e, take)
                starts, corners = f[index]
                if (corners < 3).any():
                    raise _unparsable("ply", f"a face with {int(corners.min())} corners")
                n_tri += int((corners - 2).sum())
                if n_tri > caps.max_faces:
                    raise _too_many_points(n_tri, caps.max_faces, "faces (or more)")
                tris = _fan(f[""], starts, corners)
                if len(tris) and (tris.min() < 0 or tris.max() >= vertex.count):
                    raise _unparsable("ply", f"faces reference vertices outside 0..{vertex.count - 1}")
                if (tris != np.floor(tris)).any():
                    raise _unparsable("ply", "a face index is not an integer")
                yield "face", tris.astype(np.int64), None
            if left == 0:
                at += 1
                left = plan[at].count if at < len(plan) else 0
    if at < len(plan):
        raise _unparsable("ply", f"truncated: element {plan[at].name[:40]!r} lacks {left} rows")


def _load_ascii_ply(data: bytes, parsed: tuple, caps: _Caps):
    pts, normals, faces = [], [], []
    for what, a, b in _ascii_ply_chunks(data, parsed, caps):
        if what == "vertex":
            pts.append(a)
            normals.append(b)
        else:
            faces.append(a)
    n = None if any(x is None for x in normals) or not normals else np.concatenate(normals)
    return np.concatenate(pts), (np.concatenate(faces) if faces else None), n


def _checked_ply_header(data: Any, caps: _Caps) -> tuple:
    """``_ply_header(data)``, checked against the caps and the body's size; a PLY of no vertices is empty."""
    parsed = _ply_header(data)
    n_vertices, _ = _check_ply_header(data, caps, parsed)
    if n_vertices == 0:
        raise ScanError("empty", "the PLY file holds no vertices", 422)
    return parsed


def _check_ascii_ply(data: bytes, caps: _Caps) -> "ScanInfo":
    parsed = _checked_ply_header(data, caps)
    check = _StreamCheck("ply", caps)
    for what, a, _ in _ascii_ply_chunks(data, parsed, caps):
        if what == "vertex":
            check.add(a)
        else:
            check.faces += len(a)
    return ScanInfo("ply", check.finish(), check.faces)


def _load_ply(data: bytes, caps: _Caps) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Any PLY, by our own readers (never trimesh's, whose ASCII reader builds an array per line): the plain
    binary little-endian layout by the fast path, any other binary one by :func:`_binary_ply_arrays`,
    ASCII by :func:`_ascii_ply_chunks`. Counts are checked against the caps and the bytes first."""
    parsed = _checked_ply_header(data, caps)
    if parsed[0] == "ascii":
        return _load_ascii_ply(data, parsed, caps)
    if FAST_PLY:
        layout = _guarded("ply", lambda: _fast_ply_layout(data, parsed))
        if layout is not None:
            return _guarded("ply", lambda: _fast_ply_arrays(data, layout))
    return _guarded("ply", lambda: _binary_ply_arrays(data, parsed))


# --------------------------------------------------------------------------------------------------
# OBJ

# Every OBJ statement we know and ignore (free-form geometry, grouping, display attributes).
_OBJ_IGNORED = frozenset(
    "vt vn vp mtllib usemtl o g s l p cstype deg bmat step curv curv2 surf parm trim hole scrv sp end "
    "con mg bevel c_interp d_interp lod usemap maplib shadow_obj trace_obj ctech stech call csh".split()
)


def _obj_chunks(data: bytes, caps: _Caps):
    """Minimal, strict OBJ reader: ``v`` lines in order, ``f`` lines fan-triangulated; yields
    ((k, 3) float64 positions, (m, 3) int64 triangles or None) per window of text.

    Not trimesh's OBJ loader: with texture or normal indices it duplicates vertices (``unmerge_faces``),
    which would break the one-entry-per-input-vertex contract, and it looks up ``mtllib`` files.
    Here only positions matter, ``mtllib`` is ignored, and a file with no vertex statements is refused.
    The caps are checked as the statements come, so a hostile file fails at the first row past them.
    """
    n_v = unknown = content = lineno = 0
    pending = ""
    for window in _text_windows(data, "obj"):
        v_rows: list[str] = []
        faces: list[tuple[int, int, int]] = []
        for raw in window:
            lineno += 1
            if raw.endswith("\\"):  # a continuation: the statement goes on on the next line
                pending += raw[:-1] + " "
                if len(pending) > MAX_LINE_BYTES:
                    raise _unparsable("obj", f"line {lineno}: a statement longer than {MAX_LINE_BYTES} bytes")
                continue
            line, pending = (pending + raw).strip(), ""
            if not line or line[0] == "#":
                continue
            content += 1
            parts = line.split(None, 1)
            key, rest = parts[0], (parts[1] if len(parts) > 1 else "")
            if key == "v":
                v_rows.append(rest)
                n_v += 1
                if n_v > caps.max_points:
                    raise _too_many_points(n_v, caps.max_points, "vertices (or more)")
            elif key == "f":
                idx = []
                for tok in rest.split():
                    head = tok.split("/", 1)[0]
                    try:
                        i = int(head)
                    except ValueError:
                        raise _unparsable("obj", f"line {lineno}: bad face index {tok[:40]!r}") from None
                    # OBJ is 1-based; negative indices count back from the vertices read so far
                    j = i - 1 if i > 0 else n_v + i
                    if i == 0 or not 0 <= j < n_v:
                        raise _unparsable("obj", f"line {lineno}: face index {i} out of range")
                    idx.append(j)
                if len(idx) < 3:
                    raise _unparsable("obj", f"line {lineno}: a face needs at least 3 vertices")
                faces.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
                if len(faces) > caps.max_faces:
                    raise _too_many_points(len(faces), caps.max_faces, "faces (or more)")
            elif key in _OBJ_IGNORED:
                continue
            else:
                unknown += 1
        # x y z [w] or x y z r g b: the first three numbers are the position
        pts = _guarded("obj", lambda: _parse_xyz_rows(v_rows)) if v_rows else np.empty((0, 3))
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3) if faces else None
        yield pts, f
    if not n_v:
        if content == 0:
            raise ScanError("empty", "the OBJ file holds no vertices", 422)
        raise _unparsable("obj", "no vertex ('v') statements: not an OBJ file")
    if unknown > content // 2:
        # mostly unknown statements: this is some other text that happens to have a 'v ' line
        raise _unparsable("obj", f"{unknown} of {content} statements are not OBJ")


def _load_obj(data: bytes, caps: _Caps) -> tuple[np.ndarray, np.ndarray | None, None]:
    pts, faces, n_faces = [], [], 0
    for p, f in _obj_chunks(data, caps):
        pts.append(p)
        if f is not None:
            faces.append(f)
            n_faces += len(f)
            if n_faces > caps.max_faces:
                raise _too_many_points(n_faces, caps.max_faces, "faces (or more)")
    return np.concatenate(pts), (np.concatenate(faces) if faces else None), None


def _check_obj(data: bytes, caps: _Caps) -> ScanInfo:
    check = _StreamCheck("obj", caps)
    for p, f in _obj_chunks(data, caps):  # face indices are checked against the vertices as they come
        check.add(p)
        if f is not None:
            check.add_faces(len(f))
    return ScanInfo("obj", check.finish(), check.faces)


# --------------------------------------------------------------------------------------------------
# STL, OFF


#: A binary STL's triangle record: normal, three corners (float32), attribute bytes.
_STL_DTYPE = np.dtype([("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])
_STL_KEYS = frozenset(("facet", "outer", "endloop", "endfacet"))


def _stl_binary_rows(data: Any, caps: _Caps) -> np.ndarray | None:
    """The triangle records of a binary STL (a view of ``data``), None when it is not one: binary exactly
    when the length is 84 bytes plus 50 per triangle its count declares (trimesh's rule). The points (three
    per triangle) are checked against the cap before anything is made."""
    if len(data) < 84:
        return None
    n = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
    if len(data) - 84 != 50 * n:
        return None
    if n == 0:
        raise ScanError("empty", "the STL file holds no facets", 422)
    if 3 * n > caps.max_points:
        raise _too_many_points(3 * n, caps.max_points)
    return np.frombuffer(data, dtype=_STL_DTYPE, count=n, offset=84)


def _stl_ascii_chunks(data: bytes, caps: _Caps):
    """ASCII STL (``solid``, ``facet normal``, ``outer loop``, ``vertex x y z``, ``endloop``, ``endfacet``,
    ``endsolid``; one solid or several in a row) read in windows of text: yields (k, 3) float64 corners in
    order, three a triangle. Anything else is refused, with the line, and the point cap is checked as rows
    come: a file of millions of junk lines is never split at once."""
    if not data.lstrip()[:5].lower() == b"solid" or data.find(b"\x00") >= 0:
        raise _unparsable("stl", "neither binary STL (length mismatch) nor ASCII STL")
    inside, n, lineno = False, 0, 0
    for window in _text_windows(data, "stl"):
        rows = []
        for raw in window:
            lineno += 1
            parts = raw.split(None, 1)
            if not parts:
                continue
            key = parts[0].lower()
            if key == "vertex" and inside:
                rows.append(parts[1] if len(parts) > 1 else "")
            elif key in _STL_KEYS and inside:
                continue
            elif key == "solid" and not inside:
                inside = True
            elif key == "endsolid" and inside:
                inside = False
            else:
                raise _unparsable("stl", f"line {lineno}: unexpected {key[:20]!r}")
        n += len(rows)
        if n > caps.max_points:
            raise _too_many_points(n, caps.max_points, "points (or more)")
        if rows:
            yield _guarded("stl", lambda: _parse_xyz_rows(rows))
    if inside:
        raise _unparsable("stl", "no 'endsolid' after the last solid")
    if n == 0:
        raise ScanError("empty", "the STL file holds no facets", 422)
    if n % 3:
        raise _unparsable("stl", f"{n} vertices: not three a facet")


def _load_stl(data: bytes, caps: _Caps) -> tuple[np.ndarray, np.ndarray | None, None]:
    """STL by our own readers (never trimesh's, whose ASCII reader splits the whole text at once): the
    corners in order, triangle i = points 3i, 3i+1, 3i+2 (STL shares no vertices)."""
    rows = _stl_binary_rows(data, caps)
    if rows is not None:
        pts = np.asarray(rows["v"], dtype=np.float64).reshape(-1, 3)
    else:
        pts = np.concatenate(list(_stl_ascii_chunks(data, caps)))
    return pts, np.arange(len(pts), dtype=np.int64).reshape(-1, 3), None


def _check_stl(data: bytes, caps: _Caps) -> "ScanInfo":
    rows = _stl_binary_rows(data, caps)
    if rows is not None:
        _check_points("stl", rows["v"].reshape(-1, 3), caps)  # float32, never float64
        return ScanInfo("stl", 3 * len(rows), len(rows))
    check = _StreamCheck("stl", caps)
    for chunk in _stl_ascii_chunks(data, caps):
        check.add(chunk)
    n = check.finish()
    return ScanInfo("stl", n, n // 3)


_OFF_HEAD = re.compile(r"\A\s*(?:ST)?C?N?4?n?OFF[ \t]*\r?\n?\s*(\d+)\s+(\d+)", re.IGNORECASE)


_OFF_KEYWORD = re.compile(r"\A(?:ST)?C?N?4?n?OFF", re.IGNORECASE)


def _load_off(data: bytes, caps: _Caps) -> tuple[np.ndarray, np.ndarray | None, None]:
    """OFF: keyword, vertex and face counts, then exactly that many vertex and face rows (``#`` comments
    and blank lines ignored). Read in windows, as trimesh's reader would read it (first three numbers of a
    vertex row; a face row's count, then its indices, quads split in two), but refusing anything after
    the declared rows, which trimesh ignores after splitting it all into strings."""
    text = _decode_text(data[:4096], "off")
    stripped = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    m = _OFF_HEAD.match(stripped)
    if m is None:
        raise _unparsable("off", "missing 'OFF' header with vertex and face counts")
    nv, nf = int(m.group(1)), int(m.group(2))
    if nv > caps.max_points:
        raise _too_many_points(nv, caps.max_points, "vertices (declared in the OFF header)")
    if nf > caps.max_faces:
        raise _too_many_points(nf, caps.max_faces, "faces (declared in the OFF header)")
    if nv == 0:
        raise ScanError("empty", "the OFF file holds no vertices", 422)
    head_tokens = 3  # the keyword, then the two counts (the edge count on their line is ignored)
    pts, faces = [], []
    seen_v = seen_f = 0
    for window in _text_windows(data, "off"):
        v_rows, f_rows = [], []
        for raw in window:
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            if head_tokens:
                if head_tokens == 3:
                    line = _OFF_KEYWORD.sub("", line).strip()
                    head_tokens = 2
                    if not line:
                        continue
                head_tokens = 0  # the counts line (already read by the header match)
                continue
            if seen_v < nv:
                v_rows.append(line)
                seen_v += 1
            elif seen_f < nf:
                tok = line.split()
                k = int(tok[0]) if _is_int_token(tok[0]) else -1
                if k < 3 or len(tok) < k + 1:
                    raise _unparsable("off", f"bad face row {line[:60]!r}")
                f_rows.append(tok[1:k + 1])
                seen_f += 1
            else:
                raise _unparsable("off", f"data after the {nv} vertex and {nf} face rows the header declares")
        if v_rows:
            pts.append(_guarded("off", lambda: _parse_xyz_rows(v_rows)))
        if f_rows:
            faces.append(_guarded("off", lambda: np.asarray(_tm_off.triangulate_quads(f_rows), dtype=np.int64)))
    if seen_v < nv or seen_f < nf:
        raise _unparsable("off", f"truncated: {seen_v} of {nv} vertex rows, {seen_f} of {nf} face rows")
    pts_all = np.concatenate(pts).reshape(-1, 3)
    f = np.concatenate([x.reshape(-1, x.shape[-1] if x.ndim == 2 else 3) for x in faces]) if faces else None
    if f is not None and f.size and (f.ndim != 2 or f.shape[1] != 3):
        raise _unparsable("off", "faces are not triangles or quads")
    if f is not None and f.size and (f.min() < 0 or f.max() >= nv):
        raise _unparsable("off", "ValueError: OFF file has a face index outside the range of its vertices")
    return pts_all, (f if f is not None and f.size else None), None


# --------------------------------------------------------------------------------------------------
# XYZ / PTS / TXT


def _text_chunks(data: bytes, file_type: str, caps: _Caps):
    """Whitespace- (or comma-) separated rows, first three columns x y z; ``#``/``//`` comments; yields
    (k, 3) float64 per window of text, the point cap checked as rows come.

    An optional first line holding a single integer is a point count (PTS convention); when present,
    the number of rows must match it, which catches truncated files.
    """
    declared = None
    first = True
    n = 0
    for window in _text_windows(data, file_type):
        rows = []
        for raw in window:
            line = raw.strip()
            if line and not line.startswith(("#", "//")):
                rows.append(line.replace(",", " "))
        if first and rows:
            first = False
            head = rows[0].split()
            if len(head) == 1 and _is_int_token(head[0]):
                declared = int(head[0])
                rows = rows[1:]
                if declared > caps.max_points:
                    raise _too_many_points(declared, caps.max_points, "points (declared in the header)")
        n += len(rows)
        if n > caps.max_points:
            raise _too_many_points(n, caps.max_points, "points (or more)")
        if rows:
            yield _guarded(file_type, lambda: _parse_xyz_rows(rows))
    if n == 0:
        raise ScanError("empty", f"the {file_type.upper()} file holds no points", 422)
    if declared is not None and declared != n:
        raise _unparsable(file_type, f"header declares {declared} points, file has {n} rows")


def _load_text(data: bytes, file_type: str, caps: _Caps) -> tuple[np.ndarray, None, None]:
    return np.concatenate(list(_text_chunks(data, file_type, caps))), None, None


def _check_text(data: bytes, file_type: str, caps: _Caps) -> ScanInfo:
    check = _StreamCheck(file_type, caps)
    for chunk in _text_chunks(data, file_type, caps):
        check.add(chunk)
    return ScanInfo(file_type, check.finish(), 0)


# --------------------------------------------------------------------------------------------------
# NPY / NPZ


#: Most members an NPZ upload may hold (points, faces, normals and a few more), counted from the zip's
#: end record before anything else is read: a million empty members would cost ~1 kB each to list.
MAX_NPZ_MEMBERS = 64
#: Widest number read from NPY/NPZ: 8 bytes (float64, int64). float128 rows are 4x float32's for nothing.
MAX_ITEMSIZE = 8
#: A compressed NPZ member may inflate to at most this many times its compressed size (plus 1 MB): real
#: points and faces compress 1-6x; a member of zeros compresses ~1000x and would cost that in time.
MAX_NPZ_INFLATION = 32
_NPY_CHUNK_BYTES = 1 << 20


def _read_npy(fp: Any, size: int | None, what: str, caps: _Caps, file_type: str, *, faces: bool = False) -> np.ndarray:
    """Read one .npy stream after checking its header (:func:`_npy_meta`)."""
    _npy_meta(fp, size, what, caps, file_type, faces=faces)
    return _guarded(file_type, lambda: np.lib.format.read_array(fp, allow_pickle=False))


def _npy_chunks(fp: Any, meta: tuple, file_type: str):
    """The rows of a checked .npy stream, ~1 MB at a time (C order), as arrays of its own dtype."""
    (n, cols), dtype, fortran, offset = meta
    if fortran:  # rare: read whole, as np.load would
        yield _guarded(file_type, lambda: np.lib.format.read_array(fp, allow_pickle=False))
        return
    fp.read(offset)
    row = cols * dtype.itemsize
    step = max(1, _NPY_CHUNK_BYTES // max(1, row))
    for at in range(0, n, step):
        k = min(step, n - at)
        buf = fp.read(k * row)
        if len(buf) != k * row:
            raise _unparsable(file_type, "truncated array data")
        yield np.frombuffer(buf, dtype=dtype).reshape(k, cols)


def _npy_meta(fp: Any, size: int | None, what: str, caps: _Caps, file_type: str, *,
              faces: bool = False) -> tuple:
    """Check one .npy stream's header: plain numeric dtype of at most 8 bytes, 2-D, row count within caps,
    and (``size`` known) not truncated. Returns (shape, dtype, fortran, data offset), ``fp`` back at start.
    """
    start = fp.tell()

    def header() -> tuple[tuple[int, ...], np.dtype, int]:
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp)
        else:
            raise ValueError(f"unsupported .npy version {version}")
        offset = fp.tell() - start
        fp.seek(start)  # read_array reads the magic and header again
        return shape, dtype, fortran, offset

    shape, dtype, fortran, offset = _guarded(file_type, header)
    if dtype.hasobject or dtype.names is not None or dtype.kind not in ("f", "i", "u"):
        # object arrays would need pickle, which is never allowed for uploads
        raise _unparsable(file_type, f"{what}: dtype {dtype} is not a plain numeric array")
    if dtype.itemsize > MAX_ITEMSIZE:
        raise _unparsable(file_type, f"{what}: dtype {dtype} has {dtype.itemsize}-byte numbers; at most "
                          f"{MAX_ITEMSIZE} (float64, int64) are read")
    if len(shape) != 2:
        raise _unparsable(file_type, f"{what}: expected a 2-D array, got shape {shape}")
    n, cols = shape
    if faces:
        if cols != 3:
            raise _unparsable(file_type, f"{what}: expected (F, 3) triangles, got shape {shape}")
        if dtype.kind == "f":
            raise _unparsable(file_type, f"{what}: face indices must be integers, got {dtype}")
        if n > caps.max_faces:
            raise _too_many_points(n, caps.max_faces, "faces")
    else:
        if cols < 3:
            raise _unparsable(file_type, f"{what}: expected (N, 3) or (N, >=3), got shape {shape}")
        if cols > MAX_ARRAY_COLUMNS:
            raise _unparsable(file_type, f"{what}: {cols} columns; at most {MAX_ARRAY_COLUMNS} are read")
        if n > caps.max_points:
            raise _too_many_points(n, caps.max_points)
    nbytes = n * cols * dtype.itemsize
    if size is not None and size - offset < nbytes:
        raise _unparsable(file_type, f"{what}: truncated ({size - offset} of {nbytes} data bytes)")
    return shape, dtype, fortran, offset


def _load_npy(data: bytes, caps: _Caps) -> tuple[np.ndarray, None, None]:
    arr = _read_npy(io.BytesIO(data), len(data), "array", caps, "npy")
    return np.asarray(arr[:, :3], dtype=np.float64), None, None


def _open_npz(data: bytes) -> tuple[zipfile.ZipFile, set[str], str]:
    """(archive, member names, 'points' or 'vertices'), the member count checked from the end record
    before zipfile lists them; a missing points array is refused naming a few of the members found."""
    end = data.rfind(b"PK\x05\x06", max(0, len(data) - 65_557))
    if end >= 0 and len(data) >= end + 22:
        members = int.from_bytes(data[end + 10:end + 12], "little")
        if members > MAX_NPZ_MEMBERS:  # 0xFFFF (a zip64 count) included
            raise _unparsable("npz", f"the archive lists {members} members; a scan has at most {MAX_NPZ_MEMBERS}")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        names = set(zf.namelist())
    except Exception as exc:  # noqa: BLE001 - BadZipFile, struct errors, ...
        raise _unparsable("npz", f"not a zip archive ({type(exc).__name__})") from exc
    if len(names) > MAX_NPZ_MEMBERS:
        zf.close()
        raise _unparsable("npz", f"the archive holds {len(names)} members; a scan has at most {MAX_NPZ_MEMBERS}")
    key = next((k for k in ("points", "vertices") if f"{k}.npy" in names), None)
    if key is None:
        zf.close()
        shown = sorted(n.removesuffix(".npy") for n in names)
        found = ", ".join(repr(n[:40]) for n in shown[:8]) + (f" and {len(shown) - 8} more" if len(shown) > 8
                                                              else "")
        raise _unparsable("npz", f"no 'points' or 'vertices' array (found: {found or 'none'})")
    return zf, names, key


def _npz_member(zf: zipfile.ZipFile, name: str) -> zipfile.ZipInfo:
    info = zf.getinfo(f"{name}.npy")
    if info.compress_type != zipfile.ZIP_STORED and info.file_size > MAX_NPZ_INFLATION * info.compress_size + 2**20:
        raise _unparsable("npz", f"{name}: inflates {info.file_size // max(1, info.compress_size)}x; at most "
                          f"{MAX_NPZ_INFLATION}x is read (a zip bomb?)")
    return info


def _check_arrays(file_type: str, caps: _Caps, points: tuple, faces: tuple | None) -> ScanInfo:
    """Stream-check (fp, meta) of the points and, optionally, the faces of an NPY/NPZ: the points are
    never held, whatever their width, dtype or compression ratio."""
    check = _StreamCheck(file_type, caps)
    for chunk in _npy_chunks(*points, file_type):
        check.add(chunk[:, :3])
    n = check.finish()
    n_faces = 0
    if faces is not None:
        lo, hi = 0, -1
        for chunk in _npy_chunks(*faces, file_type):
            if len(chunk):
                lo, hi = min(lo, int(chunk.min())), max(hi, int(chunk.max()))
            n_faces += len(chunk)
        if lo < 0 or hi >= n:
            raise _unparsable(file_type, f"faces reference vertices outside 0..{n - 1}")
    return ScanInfo(file_type, n, n_faces)


def _check_npy(data: bytes, caps: _Caps) -> ScanInfo:
    fp = io.BytesIO(data)
    return _check_arrays("npy", caps, (fp, _npy_meta(fp, len(data), "array", caps, "npy")), None)


def _check_npz(data: bytes, caps: _Caps) -> ScanInfo:
    zf, names, key = _open_npz(data)
    with zf:
        def member(name: str, faces: bool = False) -> tuple:
            info = _npz_member(zf, name)
            fp = _guarded("npz", lambda: zf.open(info))
            return fp, _npy_meta(fp, info.file_size, name, caps, "npz", faces=faces)

        faces = member("faces", faces=True) if "faces.npy" in names else None
        return _guarded("npz", lambda: _check_arrays("npz", caps, member(key), faces))


def _load_npz(data: bytes, caps: _Caps) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """NPZ with ``points`` (or ``vertices``), optional ``faces`` and ``normals``.

    Read through ``zipfile`` rather than ``np.load`` so each member's header is checked before its
    (possibly compressed) data is inflated: a zip bomb is refused by its declared shape.
    """
    zf, names, key = _open_npz(data)
    with zf:

        def member(name: str, faces: bool = False) -> np.ndarray:
            info = _npz_member(zf, name)
            with _guarded("npz", lambda: zf.open(info)) as fp:
                return _read_npy(fp, info.file_size, name, caps, "npz", faces=faces)

        pts = np.asarray(member(key)[:, :3], dtype=np.float64)
        faces = member("faces", faces=True).astype(np.int64) if "faces.npy" in names else None
        normals = None
        if "normals.npy" in names:
            normals = np.asarray(member("normals")[:, :3], dtype=np.float64)
    if faces is not None and len(faces) == 0:
        faces = None
    return pts, faces, normals


# --------------------------------------------------------------------------------------------------
# validation common to every format


def _enough_distinct(points: np.ndarray, k: int) -> bool:
    """Whether ``points`` (N, 3) of any numeric dtype (finite) holds at least ``k`` distinct rows. Exact.

    Rows compare by value (``-0.0 == 0.0``), as ``np.unique(axis=0)`` does, so float32 data and its
    float64 copy get the same answer. Cheapest evidence first: a prefix (one of its columns, then its
    rows), then an even sample of 4k rows
    (a real scan is decided there, in well under a millisecond); then the distinct values of each
    coordinate (k of them in one column mean k distinct rows); only when every column has fewer than k
    values do rows get exact integer codes (< k**3, no overflow) that are counted in one 1-D pass.
    No sort of whole rows: a hostile file of many copies of a few points costs 1-D sorts, not the
    (N, 3) row sort that took seconds on two million points.
    """
    n = len(points)
    if n < k:
        return False
    if k <= 1:
        return True
    head = points[: 4 * k]
    if any(len(np.unique(head[:, c])) >= k for c in range(head.shape[1])):  # k values in one column
        return True
    if len(np.unique(head, axis=0)) >= k:
        return True
    step = max(1, n // (4 * k))
    if len(np.unique(points[::step][: 4 * k], axis=0)) >= k:
        return True
    values = []
    for c in range(points.shape[1]):
        u = np.unique(points[:, c])
        if len(u) >= k:
            return True
        values.append(u)
    code = np.zeros(n, dtype=np.int64)
    for c, u in enumerate(values):
        code *= len(u)
        code += np.searchsorted(u, points[:, c])
    return len(np.unique(code)) >= k


def _check_points(file_type: str, pts: np.ndarray, caps: _Caps) -> None:
    """The refusals every scan's (N, 3) points get, on any numeric dtype (no float64 copy needed)."""
    n = len(pts)
    if n == 0:
        raise ScanError("empty", f"the {file_type.upper()} file holds no points", 422)
    if n > caps.max_points:
        raise _too_many_points(n, caps.max_points)
    # min and max propagate NaN and show an infinity: two reductions, no (N, 3) mask on the good path
    if pts.dtype.kind == "f" and not (np.isfinite(pts.min()) and np.isfinite(pts.max())):
        bad = int((~np.isfinite(pts)).any(axis=1).sum())
        raise ScanError("non_finite", f"{bad} of {n} points have NaN or infinite coordinates", 422)
    if not _enough_distinct(pts, caps.min_points):
        raise ScanError(
            "too_few_points", f"the scan has fewer than {caps.min_points} distinct points ({n} in all)", 422
        )


def _check_faces(file_type: str, faces: np.ndarray | None, n: int, caps: _Caps) -> np.ndarray | None:
    """Checked (F, 3) integer faces indexing ``n`` points, as given (not converted), or None for none."""
    if faces is None:
        return None
    faces = np.asarray(faces)
    if faces.size == 0:
        return None
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in ("i", "u"):
        raise _unparsable(file_type, f"faces have shape {faces.shape} / dtype {faces.dtype}")
    if len(faces) > caps.max_faces:
        raise _too_many_points(len(faces), caps.max_faces, "faces")
    if faces.min() < 0 or faces.max() >= n:
        raise _unparsable(file_type, f"faces reference vertices outside 0..{n - 1}")
    return faces


def _validate(
    file_type: str,
    pts: np.ndarray,
    faces: np.ndarray | None,
    normals: np.ndarray | None,
    caps: _Caps,
) -> Scan:
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise _unparsable(file_type, f"vertices have shape {pts.shape}, expected (N, 3)")
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    n = len(pts)
    _check_points(file_type, pts, caps)
    faces = _check_faces(file_type, faces, n, caps)
    if faces is not None:
        faces = np.ascontiguousarray(faces, dtype=np.int64)
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        # normals are a convenience, never a reason to refuse a scan: drop unusable ones
        if normals.shape != pts.shape or not np.isfinite(normals).all():
            normals = None
    return Scan(points=pts, faces=faces, normals=normals, file_type=file_type)


_LOADERS: dict[str, Callable[[bytes, _Caps], tuple]] = {
    "ply": _load_ply,
    "obj": _load_obj,
    "stl": _load_stl,
    "off": _load_off,
    "npy": _load_npy,
    "npz": _load_npz,
}


def load_scan_bytes(
    data: bytes,
    file_type: str,
    *,
    max_bytes: int = DEFAULT_MAX_BYTES,
    max_points: int = DEFAULT_MAX_POINTS,
    min_points: int = DEFAULT_MIN_POINTS,
) -> Scan:
    """Parse and validate a scan held in memory.

    ``file_type`` is one of :data:`SUPPORTED_TYPES` (it is never guessed from content). Returns a
    :class:`Scan` whose ``points`` (N, 3) keep the file's vertex order. Raises only
    :class:`~model.errors.ScanError`: ``unsupported_type`` (415), ``too_large`` (413),
    ``too_many_points`` (413), ``empty``, ``unparsable``, ``non_finite``, ``too_few_points`` (422).
    """
    ft = _check_type(file_type)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ScanError("unparsable", f"scan data must be bytes, got {type(data).__name__}", 422)
    data = bytes(data)
    caps = _Caps(int(max_bytes), int(max_points), int(min_points))
    if len(data) > caps.max_bytes:
        raise ScanError("too_large", f"the upload is {len(data)} bytes; the limit is {caps.max_bytes}", 413)
    if not data or data.isspace():  # == ``not data.strip()``, without copying the upload
        raise ScanError("empty", "the upload is empty", 422)
    if ft in _TEXT_TYPES:
        pts, faces, normals = _load_text(data, ft, caps)
    else:
        pts, faces, normals = _LOADERS[ft](data, caps)
    return _guarded(ft, lambda: _validate(ft, pts, faces, normals, caps))


def _caps_of(caps: dict) -> _Caps:
    return _Caps(int(caps.get("max_bytes", DEFAULT_MAX_BYTES)), int(caps.get("max_points", DEFAULT_MAX_POINTS)),
                 int(caps.get("min_points", DEFAULT_MIN_POINTS)))


def _open_checked(path: str | os.PathLike, file_type: str | None, caps: dict) -> tuple[Path, str, int]:
    p = Path(path)
    ft = _check_type(file_type) if file_type is not None else file_type_from_name(p.name)
    max_bytes = _caps_of(caps).max_bytes
    size = p.stat().st_size
    if size > max_bytes:
        raise ScanError("too_large", f"the file is {size} bytes; the limit is {max_bytes}", 413)
    return p, ft, size


def _with_binary_ply(p: Path, size: int, caps: _Caps, use: Callable[[mmap.mmap, tuple], Any]) -> Any:
    """``use(memory map, parsed header)`` when ``p`` is a binary PLY file; None otherwise (not a PLY, or
    ASCII: the plain path reads the bytes).

    The header is checked against the caps first, with the same errors as :func:`load_scan_bytes`.
    The map is closed when ``use`` returns, or, while an exception's traceback still holds a view of
    it, when the last view goes.
    """
    if size == 0:
        return None
    with open(p, "rb") as fh:
        # populated up front: one call maps the file's cached pages instead of a fault per page
        mm = mmap.mmap(fh.fileno(), 0, flags=mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0),
                       prot=mmap.PROT_READ)
    try:
        if len(mm) != size or not (mm[:4] == b"ply\n" or mm[:5] == b"ply\r\n"):
            return None  # not a PLY (or changed under us): the plain path says what is wrong
        if _ply_header(mm)[0] == "ascii":
            return None
        return use(mm, _checked_ply_header(mm, caps))
    finally:
        try:
            mm.close()
        except BufferError:  # a traceback still holds a view: the map goes with it
            pass


def _check_binary_ply(mm: mmap.mmap, parsed: tuple, caps: _Caps) -> "ScanInfo":
    """A binary PLY checked on views of its memory map: the fast path's layout, else the general one's
    (either byte order, any elements); polygons are checked without making their triangles."""
    def run() -> ScanInfo:
        layout = _fast_ply_layout(mm, parsed) if FAST_PLY else None
        if layout is not None:
            xyz, poly, _ = _fast_ply_views(mm, layout)
        else:
            xyz, poly, _ = _binary_ply_views(mm, parsed)
        try:
            _check_points("ply", xyz, caps)
            n_tri = 0 if poly is None or not len(poly) else _polygon_check("ply", poly, len(xyz), caps)
            return ScanInfo("ply", len(xyz), n_tri)
        finally:
            del xyz, poly  # no view of the map may outlive it

    return _guarded("ply", run)


def load_scan(path: str | os.PathLike, file_type: str | None = None, **caps: int) -> Scan:
    """Load a scan file: the type comes from ``file_type`` or else the file's suffix.

    The file is read into memory and parsed by :func:`load_scan_bytes` (same caps, same errors), so a
    local file is treated exactly like an upload: references inside it are never followed. A file larger
    than ``max_bytes`` is refused from its size, before reading. A missing or unreadable path raises the
    usual ``OSError``: that is the caller's mistake, not the scan's.
    """
    p, ft, _ = _open_checked(path, file_type, caps)
    return load_scan_bytes(p.read_bytes(), ft, **caps)


@dataclass(frozen=True)
class ScanInfo:
    """What :func:`check_scan_file` found: a scan that :func:`load_scan` would load."""

    file_type: str
    num_points: int
    num_faces: int


_STREAM_CHECKS: dict[str, Callable[[bytes, _Caps], "ScanInfo"]] = {"obj": _check_obj, "npy": _check_npy,
                                                                    "npz": _check_npz, "stl": _check_stl,
                                                                    "ply": _check_ascii_ply}


def check_scan_file(path: str | os.PathLike, file_type: str | None = None, **caps: int) -> ScanInfo:
    """Validate a scan file exactly as :func:`load_scan` would (same caps, same refusals, same codes)
    and count its points and faces, as cheaply as possible: the submit-time check of the web API.

    A binary PLY is checked in place, on a memory map of the file: its header against the caps and the
    body's size, then finiteness, distinct points and face indices on views of the file's own numbers
    (float32 stays float32: no copy of the data at all). Text (XYZ, OBJ, ASCII PLY and STL), NPY/NPZ
    and binary STL are read in pieces or as views and checked as they come; only OFF is loaded by
    :func:`load_scan`. The file must not be truncated while it is checked (a memory map would fault):
    the API checks its own private copy of an upload.
    """
    p, ft, size = _open_checked(path, file_type, caps)
    if ft == "ply":
        c = _caps_of(caps)
        info = _with_binary_ply(p, size, c, lambda mm, parsed: _check_binary_ply(mm, parsed, c))
        if info is not None:
            return info
    if ft in _TEXT_TYPES or ft in _STREAM_CHECKS:
        # read in pieces and checked as it goes: the points are never all held
        data = p.read_bytes()
        if not data or data.isspace():
            raise ScanError("empty", "the upload is empty", 422)
        c = _caps_of(caps)
        return _check_text(data, ft, c) if ft in _TEXT_TYPES else _STREAM_CHECKS[ft](data, c)
    scan = load_scan(p, ft, **caps)
    return ScanInfo(scan.file_type, scan.num_points, scan.num_faces)


def sniff_scan_bytes(data: bytes, file_type: str, **caps: int) -> dict:
    """Validate an upload and summarise it for the API at submit time.

    Returns ``{"file_type", "num_points", "num_faces", "bbox_min", "bbox_max"}`` (bbox as lists of 3
    floats). Raises the same :class:`~model.errors.ScanError` as :func:`load_scan_bytes`, which it calls:
    a full parse is the only way to know the upload will load in the worker.
    """
    scan = load_scan_bytes(data, file_type, **caps)
    return {
        "file_type": scan.file_type,
        "num_points": scan.num_points,
        "num_faces": scan.num_faces,
        "bbox_min": [float(x) for x in scan.points.min(axis=0)],
        "bbox_max": [float(x) for x in scan.points.max(axis=0)],
    }


# --------------------------------------------------------------------------------------------------
# normalisation

#: Rotations taking each accepted up axis onto +Y, all proper (det +1). The other two axes follow
#: from a single 90/180 degree turn so that, e.g., +Z-up scans keep +X as +X.
UP_AXES: dict[str, np.ndarray] = {
    "+y": np.eye(3),
    "-y": np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]]),  # 180 deg about X
    "+z": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),  # -90 deg about X
    "-z": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),  # +90 deg about X
    "+x": np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]),  # +90 deg about Z
    "-x": np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]]),  # -90 deg about Z
}

#: Metres per unit.
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}


def _canonical_up(s: Any) -> str:
    if not isinstance(s, str):
        raise ScanError("bad_option", f"up axis must be a string such as '+y', got {s!r}", 422)
    key = canonical_up(s)  # "y" means "+y"
    if key not in UP_AXES:
        raise ScanError("bad_option", f"unknown up axis {s!r}; use one of {', '.join(UP_AXES)}", 422)
    return key


def parse_up_axis(s: str) -> np.ndarray:
    """(3, 3) proper rotation R with ``R @ up == (0, 1, 0)`` for ``s`` in ``+y -y +z -z +x -x``.

    Case-insensitive; a bare axis (``"z"``) means ``"+z"``. Anything else: ``ScanError("bad_option")``.
    """
    return UP_AXES[_canonical_up(s)].copy()


def parse_units(s: str) -> float:
    """Metres per unit for ``"m"``, ``"cm"`` or ``"mm"``; anything else: ``ScanError("bad_option")``
    (``"auto"`` is resolved first, by :func:`resolve_units`)."""
    key = s.strip().lower() if isinstance(s, str) else None
    if key not in UNITS:
        raise ScanError("bad_option", f"unknown units {s!r}; use one of auto, {', '.join(UNITS)}", 422)
    return UNITS[key]


def resolve_units(points: np.ndarray, units: str) -> str:
    """``units`` as given (canonical), or for ``"auto"`` the unit the scan's largest bounding-box side (N, 3)
    points says it is in (``model.options.units_for_extent``); non-finite points are left to the checks that
    refuse them."""
    key = canonical(units)
    if key != "auto":
        return key
    p = np.asarray(points, dtype=np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    return units_for_extent(float((p.max(axis=0) - p.min(axis=0)).max())) if len(p) else "m"


@dataclass(frozen=True, eq=False)
class Normalization:
    """The map from a scan's own frame and units to the network's unit box, and back.

    ``apply(x) = (((x @ rotation.T) * unit_scale) - center) * scale`` where ``rotation`` takes the
    scan's up axis onto +Y, ``unit_scale`` is metres per input unit, ``center`` (3,) is the bbox centre
    in metres (after rotation) and ``scale`` is 1 / (largest bbox side in metres).
    """

    up: str
    units: str
    rotation: np.ndarray  # (3, 3)
    unit_scale: float
    center: np.ndarray  # (3,)
    scale: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) input frame and units -> (N, 3) normalised (Y up, centred, largest side 1)."""
        return (self.to_metres_frame(points) - self.center) * self.scale

    def invert(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) normalised -> (N, 3) in the input's own frame and units (exact inverse of apply)."""
        metres = self.normalized_to_metres(points)
        # rotation is orthonormal, so its inverse is its transpose: (R^T p^T)^T = p @ R
        return (metres / self.unit_scale) @ self.rotation

    def to_metres_frame(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) input -> (N, 3) metres, Y up, not centred or scaled (what a metric body model wants)."""
        p = np.asarray(points, dtype=np.float64)
        return (p @ self.rotation.T) * self.unit_scale

    def normalized_to_metres(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) normalised -> (N, 3) metres in the Y-up frame (undo centring and scaling only)."""
        return np.asarray(points, dtype=np.float64) / self.scale + self.center

    def to_dict(self) -> dict:
        """JSON-ready record (lists and floats) of this transform."""
        return {
            "up": self.up,
            "units": self.units,
            "rotation": self.rotation.tolist(),
            "unit_scale": float(self.unit_scale),
            "center": [float(c) for c in self.center],
            "scale": float(self.scale),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Normalization":
        """Inverse of :meth:`to_dict`."""
        return cls(
            up=str(d["up"]),
            units=str(d["units"]),
            rotation=np.asarray(d["rotation"], dtype=np.float64).reshape(3, 3),
            unit_scale=float(d["unit_scale"]),
            center=np.asarray(d["center"], dtype=np.float64).reshape(3),
            scale=float(d["scale"]),
        )


def normalize(points: np.ndarray, up: str = "+y", units: str = "m") -> tuple[np.ndarray, Normalization]:
    """Normalise (N, 3) points: up axis onto +Y, units to metres (``"auto"``: :func:`resolve_units`), bbox
    centred, largest side 1.

    Returns the (N, 3) normalised points and the :class:`Normalization` that produced them (its
    ``invert`` maps results back to the input's frame and units). Raises ``bad_option`` for an unknown
    ``up``/``units``, ``empty``/``non_finite``/``too_few_points`` for points that cannot be normalised.
    """
    key = _canonical_up(up)
    rot = UP_AXES[key].copy()
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ScanError("unparsable", f"points must have shape (N, 3), got {p.shape}", 422)
    if len(p) == 0:
        raise ScanError("empty", "no points to normalise", 422)
    if not np.isfinite(p).all():
        raise ScanError("non_finite", "points have NaN or infinite coordinates", 422)
    unit_key = resolve_units(p, units)  # after the checks: "auto" is read off valid points
    unit_scale = parse_units(unit_key)
    metres = (p @ rot.T) * unit_scale
    lo, hi = metres.min(axis=0), metres.max(axis=0)
    extent = float((hi - lo).max())
    if not extent > 0:
        raise ScanError("too_few_points", "all points coincide: the scan has no extent", 422)
    norm = Normalization(up=key, units=unit_key, rotation=rot, unit_scale=unit_scale,
                         center=(lo + hi) / 2.0, scale=1.0 / extent)
    return (metres - norm.center) * norm.scale, norm


# --------------------------------------------------------------------------------------------------
# writing


def ply_bytes(vertices: np.ndarray, faces: np.ndarray | None = None) -> bytes:
    """Binary PLY of (N, 3) vertices and optional (F, 3) faces, vertex order kept (``process=False``).

    trimesh writes vertices as float32, which is ample for body meshes (sub-micron at metre scale).
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if faces is None or len(faces) == 0:
        geom: Any = trimesh.PointCloud(v)
    else:
        geom = trimesh.Trimesh(vertices=v, faces=np.asarray(faces, dtype=np.int64).reshape(-1, 3), process=False)
    return geom.export(file_type="ply", encoding="binary")


def save_ply(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray | None = None) -> None:
    """Write :func:`ply_bytes` to ``path`` atomically (a reader never sees a half-written file)."""
    p = Path(path)
    blob = ply_bytes(vertices, faces)
    fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(blob)
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
