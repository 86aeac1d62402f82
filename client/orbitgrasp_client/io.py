"""Point clouds from files and depth images (numpy only).

- :func:`read_cloud` dispatches on the suffix to :func:`read_ply` (ascii,
  binary_little_endian, binary_big_endian; vertex ``x y z``, optional ``nx ny nz``),
  :func:`read_pcd` (``DATA ascii`` or ``binary``; fields ``x y z``, optional
  ``normal_x normal_y normal_z``; ``binary_compressed`` is refused), :func:`read_npz`
  (arrays ``points`` and optional ``normals``) and :func:`read_npy` (``(N, 3)`` or
  ``(N, 6)``: points, then normals). Nothing is unpickled (``allow_pickle=False``).
- :func:`depth_to_cloud`: a depth image and pinhole intrinsics to points.

Every reader returns a :class:`PointCloud` of float64 arrays in the file's frame and units
(metres expected by the service), and raises ``ValueError`` naming the file and what is
wrong with it. Rows with a non-finite coordinate or normal (organised PCD clouds and
depth-derived clouds mark missing returns with NaN) are dropped unless
``drop_nonfinite=False``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "PointCloud",
    "depth_to_cloud",
    "read_cloud",
    "read_npy",
    "read_npz",
    "read_pcd",
    "read_ply",
]

PathLike = str | os.PathLike[str]


class PointCloud(NamedTuple):
    """Points ``(N, 3)`` float64 and, when the source has them, normals ``(N, 3)`` float64."""

    points: np.ndarray
    normals: np.ndarray | None = None


def _fail(path: PathLike, what: str) -> ValueError:
    return ValueError(f"{os.fspath(path)}: {what}")


def _finish(path: PathLike, points: np.ndarray, normals: np.ndarray | None, drop: bool) -> PointCloud:
    pts = np.ascontiguousarray(points, dtype=np.float64)
    nrm = None if normals is None else np.ascontiguousarray(normals, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise _fail(path, f"points must have shape (N, 3), got {pts.shape}")
    if nrm is not None and nrm.shape != pts.shape:
        raise _fail(path, f"normals {nrm.shape} do not match points {pts.shape}")
    if drop:
        keep = np.isfinite(pts).all(axis=1)
        if nrm is not None:
            keep &= np.isfinite(nrm).all(axis=1)
        if not keep.all():
            pts = pts[keep]
            nrm = None if nrm is None else nrm[keep]
    return PointCloud(pts, nrm)


def read_cloud(path: PathLike, *, drop_nonfinite: bool = True) -> PointCloud:
    """The cloud in ``path``, by suffix: ``.ply``, ``.pcd``, ``.npz`` or ``.npy``."""
    readers = {".ply": read_ply, ".pcd": read_pcd, ".npz": read_npz, ".npy": read_npy}
    suffix = Path(path).suffix.lower()
    if suffix not in readers:
        raise _fail(path, f"unknown cloud format {suffix!r} (expected one of {', '.join(readers)})")
    return readers[suffix](path, drop_nonfinite=drop_nonfinite)


def _read_bytes(path: PathLike) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise _fail(path, f"cannot read the file: {e.strerror or e}") from e


def _columns(path: PathLike, names: list[str], data: dict[str, np.ndarray], xyz: tuple[str, str, str],
             normal: tuple[str, str, str], drop: bool) -> PointCloud:
    """Points (and normals when all three fields exist) from named columns."""
    missing = [n for n in xyz if n not in data]
    if missing:
        raise _fail(path, f"no {'/'.join(missing)} field (fields: {' '.join(names)})")
    points = np.column_stack([data[n] for n in xyz])
    present = [n for n in normal if n in data]
    if present and len(present) != 3:
        raise _fail(path, f"normals need all of {' '.join(normal)}, found only {' '.join(present)}")
    normals = np.column_stack([data[n] for n in normal]) if present else None
    return _finish(path, points, normals, drop)


# --------------------------------------------------------------------------- PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


def _split_header(path: PathLike, raw: bytes, end: bytes, what: str) -> tuple[list[str], int]:
    """Header lines (text) and the offset of the body, for a header ending with line ``end``."""
    match = re.search(rb"^" + re.escape(end) + rb"[^\n]*\n", raw, flags=re.MULTILINE)
    if match is None:
        raise _fail(path, f"not a {what} file: no '{end.decode()}' line")
    try:
        text = raw[: match.end()].decode("ascii")
    except UnicodeDecodeError:
        raise _fail(path, f"the {what} header is not ASCII text") from None
    return [line.strip() for line in text.splitlines()], match.end()


def read_ply(path: PathLike, *, drop_nonfinite: bool = True) -> PointCloud:
    """A PLY file's vertices (``x y z``, and ``nx ny nz`` when present).

    Elements before ``vertex`` are skipped (in a binary file only when they have no list
    properties); those after it (faces) are ignored.
    """
    raw = _read_bytes(path)
    if not raw.startswith(b"ply"):
        raise _fail(path, "not a PLY file (it does not start with 'ply')")
    lines, body = _split_header(path, raw, b"end_header", "PLY")
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str | None]]]] = []  # (name, count, [(prop, type | None if list)])
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info", "end_header"):
            continue
        if words[0] == "format":
            if len(words) < 2 or words[1] not in _PLY_FORMATS:
                raise _fail(path, f"unsupported PLY format line {line!r}")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise _fail(path, f"malformed PLY element line {line!r}")
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise _fail(path, f"PLY property before any element: {line!r}")
            if len(words) == 5 and words[1] == "list":
                elements[-1][2].append((words[4], None))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise _fail(path, f"unsupported PLY property {line!r}")
        else:
            raise _fail(path, f"unexpected PLY header line {line!r}")
    if fmt is None:
        raise _fail(path, "the PLY header has no format line")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise _fail(path, f"no vertex element (elements: {' '.join(names) or 'none'})")
    index = names.index("vertex")
    _, count, props = elements[index]
    prop_names = [p[0] for p in props]
    if any(t is None for _, t in props):
        raise _fail(path, "the vertex element has a list property; only scalar properties are read")
    if fmt == "ascii":
        rows = raw[body:].splitlines()
        skip = sum(e[1] for e in elements[:index])
        block = rows[skip: skip + count]
        if len(block) < count:
            raise _fail(path, f"the header declares {count} vertices, the body holds {len(block)}")
        try:
            values = np.array(b" ".join(block).split(), dtype=np.float64)
        except ValueError:
            raise _fail(path, "a vertex line holds something that is not a number") from None
        if values.size != count * len(props):
            raise _fail(path, f"vertex lines must hold {len(props)} numbers each")
        table = values.reshape(count, len(props))
        data = {n: table[:, i] for i, n in enumerate(prop_names)}
    else:
        order = _PLY_FORMATS[fmt]
        offset = body
        for name, n, eprops in elements[:index]:
            if any(t is None for _, t in eprops):
                raise _fail(path, f"element {name!r} before the vertices has list properties (not supported)")
            offset += n * np.dtype([(p, order + t) for p, t in eprops]).itemsize
        dtype = np.dtype([(p, order + t) for p, t in props])  # type: ignore[operator]
        if len(raw) < offset + count * dtype.itemsize:
            raise _fail(path, f"truncated: {count} vertices of {dtype.itemsize} bytes need "
                              f"{count * dtype.itemsize} bytes, {max(len(raw) - offset, 0)} remain")
        vertices = np.frombuffer(raw, dtype=dtype, count=count, offset=offset)
        data = {n: vertices[n] for n in prop_names}
    return _columns(path, prop_names, data, ("x", "y", "z"), ("nx", "ny", "nz"), drop_nonfinite)


# --------------------------------------------------------------------------- PCD

_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def read_pcd(path: PathLike, *, drop_nonfinite: bool = True) -> PointCloud:
    """A PCD file (PCL's format, v0.7): ``x y z`` and ``normal_x normal_y normal_z`` when present.

    ``DATA ascii`` and ``DATA binary`` (little-endian, as PCL writes on x86 and ARM) are read;
    ``binary_compressed`` is refused (convert it with ``pcl_convert_pcd_ascii_binary``).
    """
    raw = _read_bytes(path)
    lines, body = _split_header(path, raw, b"DATA", "PCD")
    header: dict[str, list[str]] = {}
    for line in lines:
        words = line.split()
        if not words or line.startswith("#"):
            continue
        if words[0] not in _PCD_KEYS:
            raise _fail(path, f"unexpected PCD header line {line!r}")
        header[words[0]] = words[1:]
    if not header.get("FIELDS"):
        raise _fail(path, "the PCD header has no FIELDS line")
    # PCL pads with fields named "_": give each its own name.
    fields = [f"_{i}" if name == "_" else name for i, name in enumerate(header["FIELDS"])]
    n_fields = len(fields)
    sizes = header.get("SIZE", [])
    types = header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * n_fields)
    if not (len(sizes) == len(types) == len(counts) == n_fields):
        raise _fail(path, f"FIELDS, SIZE, TYPE and COUNT must list {n_fields} entries each")
    try:
        counts_i = [int(c) for c in counts]
        if "POINTS" in header:
            n_points = int(header["POINTS"][0])
        else:
            n_points = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    except (ValueError, KeyError, IndexError):
        raise _fail(path, "malformed COUNT, POINTS, WIDTH or HEIGHT in the PCD header") from None
    data_kind = header["DATA"][0] if header.get("DATA") else ""
    columns: list[tuple[str, str]] = []
    for name, size, kind, count in zip(fields, sizes, types, counts_i):
        code = {"F": "f", "I": "i", "U": "u"}.get(kind)
        if code is None or size not in ("1", "2", "4", "8") or (code == "f" and size not in ("4", "8")):
            raise _fail(path, f"field {name!r}: unsupported TYPE {kind} SIZE {size}")
        columns.append((name, f"<{code}{size}") if count == 1 else (name, f"({count},)<{code}{size}"))
    if data_kind == "ascii":
        width = sum(counts_i)
        try:
            values = np.array(raw[body:].split(), dtype=np.float64)
        except ValueError:
            raise _fail(path, "a data line holds something that is not a number") from None
        if values.size != n_points * width:
            raise _fail(path, f"the header declares {n_points} points of {width} values, "
                              f"the body holds {values.size} values")
        table = values.reshape(n_points, width)
        starts = np.cumsum([0, *counts_i])
        data = {name: table[:, starts[i]] for i, name in enumerate(fields)}
    elif data_kind == "binary":
        dtype = np.dtype([(name, code) for name, code in columns])
        if len(raw) < body + n_points * dtype.itemsize:
            raise _fail(path, f"truncated: {n_points} points of {dtype.itemsize} bytes need "
                              f"{n_points * dtype.itemsize} bytes, {len(raw) - body} remain")
        rows = np.frombuffer(raw, dtype=dtype, count=n_points, offset=body)
        data = {name: rows[name].reshape(n_points, -1)[:, 0] for name in fields}
    elif data_kind == "binary_compressed":
        raise _fail(path, "DATA binary_compressed (LZF) is not supported; re-save it as binary or "
                          "ascii (e.g. pcl_convert_pcd_ascii_binary in.pcd out.pcd 1)")
    else:
        raise _fail(path, f"unsupported PCD DATA {data_kind!r} (ascii or binary)")
    return _columns(path, fields, data, ("x", "y", "z"), ("normal_x", "normal_y", "normal_z"),
                    drop_nonfinite)


# --------------------------------------------------------------------------- numpy


def _load_numpy(path: PathLike) -> Any:
    try:
        return np.load(path, allow_pickle=False)
    except OSError as e:
        raise _fail(path, f"cannot read the file: {e.strerror or e}") from e
    except ValueError as e:  # object arrays (pickles) and malformed files
        raise _fail(path, f"not a numeric numpy file: {e}") from e


def _numeric(path: PathLike, arr: np.ndarray, name: str) -> np.ndarray:
    if arr.dtype.kind not in "fiu":
        raise _fail(path, f"{name} must be numbers, got dtype {arr.dtype}")
    return arr


def read_npz(path: PathLike, *, drop_nonfinite: bool = True) -> PointCloud:
    """An ``.npz`` (``np.savez``) holding ``points`` ``(N, 3)`` and optional ``normals`` ``(N, 3)``."""
    archive = _load_numpy(path)
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise _fail(path, "not an .npz archive")
    with archive:
        keys = list(archive.keys())
        if "points" not in keys:
            raise _fail(path, f"no 'points' array (arrays: {', '.join(keys) or 'none'})")
        try:
            points = archive["points"]
            normals = archive["normals"] if "normals" in keys else None
        except ValueError as e:  # an object array inside
            raise _fail(path, f"not a numeric array: {e}") from e
    points = _numeric(path, points, "points")
    normals = None if normals is None else _numeric(path, normals, "normals")
    return _finish(path, points, normals, drop_nonfinite)


def read_npy(path: PathLike, *, drop_nonfinite: bool = True) -> PointCloud:
    """An ``.npy`` (``np.save``) of shape ``(N, 3)`` (points) or ``(N, 6)`` (points, normals)."""
    arr = _load_numpy(path)
    if not isinstance(arr, np.ndarray):
        raise _fail(path, "not an .npy array (an .npz archive? use read_npz)")
    arr = _numeric(path, arr, "the array")
    if arr.ndim != 2 or arr.shape[1] not in (3, 6):
        raise _fail(path, f"the array must have shape (N, 3) or (N, 6), got {arr.shape}")
    return _finish(path, arr[:, :3], arr[:, 3:] if arr.shape[1] == 6 else None, drop_nonfinite)


# --------------------------------------------------------------------------- depth


def depth_to_cloud(
    depth: Any,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    *,
    depth_scale: float | None = None,
    t_base_camera: Any = None,
    min_depth: float = 0.0,
    max_depth: float = float("inf"),
) -> np.ndarray:
    """Back-project a depth image with pinhole intrinsics (OpenCV convention).

    Camera frame: x right, y down, z forward (the optical axis), origin at the optical
    centre; pixel ``(u, v)`` (column, row) has its centre at integer coordinates and is
    the ray ``((u - cx) / fx, (v - cy) / fy, 1)``. Depth is along z (not along the ray).

    Args:
        depth: ``(H, W)`` image: float (metres unless ``depth_scale``) or integer (e.g.
            uint16 millimetres; then ``depth_scale`` is required).
        fx, fy, cx, cy: focal lengths and principal point, pixels.
        depth_scale: metres per depth unit (0.001 for millimetres); default 1 for a float
            image.
        t_base_camera: ``(4, 4)`` ``T_B_camera``; the points are returned in ``B``
            (e.g. a z-up robot base frame, as the service wants); ``None``: camera frame.
        min_depth, max_depth: keep pixels whose depth (metres) lies in this range; 0,
            negative and non-finite depths (no return) are always dropped.

    Returns:
        ``(N, 3)`` float64 metres, the valid pixels in row-major order (``v * W + u``).
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be an (H, W) image, got shape {d.shape}")
    if d.dtype.kind in "iu":
        if depth_scale is None:
            raise ValueError(
                f"depth is {d.dtype}: pass depth_scale (metres per unit, e.g. 0.001 for millimetres)"
            )
    elif d.dtype.kind != "f":
        raise ValueError(f"depth must be a float or integer image, got dtype {d.dtype}")
    if not (fx > 0 and fy > 0):
        raise ValueError(f"fx and fy must be > 0, got {fx}, {fy}")
    scale = 1.0 if depth_scale is None else float(depth_scale)
    if not scale > 0:
        raise ValueError(f"depth_scale must be > 0, got {depth_scale}")
    z_all = d.astype(np.float64).reshape(-1) * scale
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(z_all) & (z_all > 0.0) & (z_all >= min_depth) & (z_all <= max_depth)
    index = np.flatnonzero(valid)
    v, u = np.divmod(index, d.shape[1])
    z = z_all[index]
    points = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1)
    if t_base_camera is None:
        return points
    from .robot import transform_points

    return transform_points(points, t_base_camera)
