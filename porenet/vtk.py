"""VTK XML PolyData (.vtp) of a pore network, for ParaView; no vtk dependency (SI units).

File layout (one ``<Piece>``):

* **Points**: the N grain centres first (z = 0, metres), then any extra points the throats
  need (see below). Point data: ``radius`` (m, d/2 for grains, 0 for extra points; the active
  scalars, so that ParaView's Glyph / Point Gaussian can scale by it), ``grain_index`` (Int64:
  the grain a point belongs to, −1 for throat end points that are not grains), and the user's
  ``point_data`` arrays (one value per grain; copied to a grain's ghost image, NaN/0 elsewhere).
* **Lines**: one VTK_LINE cell per throat, in the order given, so every cell-data array
  (``throat_data``, plus ``throat_id``) maps one-to-one to the throats.
* **Verts** (optional, ``grain_vertices=True``): one vertex cell per grain so that grains show
  up in the plain Surface representation. VTK orders the cell data of PolyData as verts first,
  then lines, so then every cell array gets N leading padding values (NaN for floats, −1 for
  integers) and ``throat_id`` is −1 on the vertex cells.

Throats are given either as grain-index pairs (E, 2) — each line joins the two grain points —
or as (E, 2, 2) end-point coordinates (e.g. the barycentre-to-barycentre channels). Periodic x
boundary: with ``lx`` given, a throat whose x extent exceeds lx/2 is taken to cross the
boundary and is drawn from its first end to the **periodic image** of the second (minimum
image), i.e. it sticks out of [0, lx) by at most one throat length instead of spanning the
whole box. For index pairs the image of the second grain is added as a ghost point (same
``grain_index``, radius and point data as the grain it copies). The throat is never split, so
no cell data is duplicated.

Encodings: ``"ascii"`` (default, human readable) or ``"binary"`` (inline base64 of a UInt64
byte-count header followed by the raw little-endian data, encoded together, uncompressed).
Files are written to a temporary file in the target directory and renamed into place.
"""

from __future__ import annotations

import base64
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Literal
from xml.sax.saxutils import quoteattr

import numpy as np
from numpy.typing import ArrayLike

from porenet.errors import InputError, require
from porenet.io import write_text_atomic

__all__ = ["write_network_vtp"]

_VTK_TYPES = {
    np.dtype(np.float64): "Float64",
    np.dtype(np.float32): "Float32",
    np.dtype(np.int64): "Int64",
    np.dtype(np.int32): "Int32",
    np.dtype(np.int16): "Int16",
    np.dtype(np.int8): "Int8",
    np.dtype(np.uint64): "UInt64",
    np.dtype(np.uint32): "UInt32",
    np.dtype(np.uint16): "UInt16",
    np.dtype(np.uint8): "UInt8",
}


def _normalise(name: str, values: ArrayLike, n: int) -> np.ndarray:
    a = np.asarray(values)
    if a.dtype == np.bool_:
        a = a.astype(np.uint8)
    elif np.issubdtype(a.dtype, np.integer):
        a = a.astype(a.dtype.newbyteorder("="))
        if a.dtype not in _VTK_TYPES:
            a = a.astype(np.int64)
    elif np.issubdtype(a.dtype, np.floating):
        a = a.astype(a.dtype.newbyteorder("="))
        if a.dtype not in _VTK_TYPES:
            a = a.astype(np.float64)
    else:
        raise InputError(f"array {name!r} has unsupported dtype {a.dtype}")
    if a.ndim == 0 or a.shape[0] != n or a.ndim > 2:
        raise InputError(f"array {name!r} must have shape ({n},) or ({n}, k); got {a.shape}")
    if a.ndim == 2 and a.shape[1] == 2:
        # 2-D vectors → 3-D (ParaView treats 3-component arrays as vectors)
        a = np.column_stack([a, np.zeros(n, dtype=a.dtype)])
    return a


def _pad(a: np.ndarray, n_before: int) -> np.ndarray:
    if n_before == 0:
        return a
    fill = np.nan if np.issubdtype(a.dtype, np.floating) else -1
    if np.issubdtype(a.dtype, np.unsignedinteger):
        fill = 0
    pad = np.full((n_before,) + a.shape[1:], fill, dtype=a.dtype)
    return np.concatenate([pad, a])


def _data_array(name: str, a: np.ndarray, encoding: str, indent: str) -> str:
    a = np.ascontiguousarray(a)
    ncomp = 1 if a.ndim == 1 else a.shape[1]
    vtype = _VTK_TYPES[a.dtype]
    head = (
        f"{indent}<DataArray type={quoteattr(vtype)} Name={quoteattr(name)} "
        f'NumberOfComponents="{ncomp}" format="{encoding}"'
    )
    if encoding == "ascii":
        flat = a.ravel()
        if np.issubdtype(a.dtype, np.floating):
            body = " ".join(f"{v:.17g}" for v in flat.tolist())
        else:
            body = " ".join(str(v) for v in flat.tolist())
    else:
        raw = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
        header = np.uint64(len(raw)).astype("<u8").tobytes()
        body = base64.b64encode(header + raw).decode("ascii")
    return f"{head}>\n{indent}  {body}\n{indent}</DataArray>\n"


def write_network_vtp(
    path: str | os.PathLike[str],
    positions: ArrayLike,
    diameter: float,
    throats: ArrayLike,
    *,
    lx: float | None = None,
    throat_data: Mapping[str, ArrayLike] | None = None,
    point_data: Mapping[str, ArrayLike] | None = None,
    grain_vertices: bool = False,
    encoding: Literal["ascii", "binary"] = "ascii",
) -> Path:
    """Write grains (points with ``radius``) and throats (lines with cell data) as a .vtp file.

    ``positions`` (N, 2) grain centres (m); ``diameter`` (m); ``throats`` either (E, 2) integer
    grain indices or (E, 2, 2) end-point coordinates (m); ``lx`` the x period (m) for periodic
    throats (None: no periodic treatment); ``throat_data`` maps names to (E,) or (E, k) arrays
    (e.g. ``Q`` in m³/s, ``width`` in m); ``point_data`` maps names to (N,) or (N, k) arrays.
    See the module docstring for the layout. Returns the path written.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise InputError(f"positions must have shape (N, 2); got {pos.shape}")
    require(bool(np.all(np.isfinite(pos))), "positions must be finite")
    require(diameter > 0, f"diameter = {diameter!r} m is out of range: allowed (0, inf) m")
    require(lx is None or lx > 0, f"lx = {lx!r} m is out of range: allowed (0, inf) m")
    require(encoding in ("ascii", "binary"), f"encoding = {encoding!r}: allowed ascii, binary")
    n = pos.shape[0]
    th = np.asarray(throats)
    if th.size == 0:
        th = np.empty((0, 2), dtype=np.int64)
    pts = [pos]
    grain_index = [np.arange(n, dtype=np.int64)]
    src = [np.arange(n, dtype=np.int64)]  # grain whose point data a point copies (-1: none)
    if th.ndim == 2 and th.shape[1] == 2 and np.issubdtype(th.dtype, np.integer):
        conn = th.astype(np.int64)
        if conn.size and (conn.min() < 0 or conn.max() >= n):
            raise InputError(f"throat grain indices must lie in [0, {n - 1}]")
        if lx is not None and conn.size:
            dx = pos[conn[:, 1], 0] - pos[conn[:, 0], 0]
            cross = np.abs(dx) > 0.5 * lx
            if np.any(cross):
                j = conn[cross, 1]
                ghost = pos[j].copy()
                ghost[:, 0] -= lx * np.round(dx[cross] / lx)
                conn = conn.copy()
                conn[cross, 1] = n + np.arange(j.size)
                pts.append(ghost)
                grain_index.append(j)
                src.append(j)
    elif th.ndim == 3 and th.shape[1:] == (2, 2):
        seg = np.asarray(th, dtype=np.float64).copy()
        require(bool(np.all(np.isfinite(seg))), "throat end points must be finite")
        if lx is not None:
            dx = seg[:, 1, 0] - seg[:, 0, 0]
            seg[:, 1, 0] -= lx * np.round(dx / lx)
        ends = seg.reshape(-1, 2)
        uniq, inverse = np.unique(ends, axis=0, return_inverse=True)
        conn = n + inverse.reshape(-1, 2).astype(np.int64)
        pts.append(uniq)
        grain_index.append(np.full(uniq.shape[0], -1, dtype=np.int64))
        src.append(np.full(uniq.shape[0], -1, dtype=np.int64))
    else:
        raise InputError(
            f"throats must be (E, 2) integer grain indices or (E, 2, 2) coordinates; got "
            f"shape {th.shape} dtype {th.dtype}"
        )
    e = conn.shape[0]
    points = np.concatenate(pts)
    gidx = np.concatenate(grain_index)
    srcs = np.concatenate(src)
    npts = points.shape[0]
    radius = np.where(srcs >= 0, 0.5 * diameter, 0.0)

    pdata: dict[str, np.ndarray] = {"radius": radius, "grain_index": gidx}
    for name, vals in (point_data or {}).items():
        require(name not in pdata, f"point_data name {name!r} is reserved")
        a = _normalise(name, vals, n)
        fill = np.nan if np.issubdtype(a.dtype, np.floating) else 0
        full = np.full((npts,) + a.shape[1:], fill, dtype=a.dtype)
        has = srcs >= 0
        full[has] = a[srcs[has]]
        pdata[name] = full

    nv = n if grain_vertices else 0
    cdata: dict[str, np.ndarray] = {"throat_id": _pad(np.arange(e, dtype=np.int64), nv)}
    for name, vals in (throat_data or {}).items():
        require(name not in cdata, f"throat_data name {name!r} is reserved")
        cdata[name] = _pad(_normalise(name, vals, e), nv)

    enc = encoding
    ind = "      "
    xyz = np.column_stack([points, np.zeros(npts)])
    out = [
        '<?xml version="1.0"?>\n',
        '<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n',
        "  <PolyData>\n",
        f'    <Piece NumberOfPoints="{npts}" NumberOfVerts="{nv}" NumberOfLines="{e}" '
        'NumberOfStrips="0" NumberOfPolys="0">\n',
        '      <PointData Scalars="radius">\n',
    ]
    out += [_data_array(k, v, enc, ind + "  ") for k, v in pdata.items()]
    out.append("      </PointData>\n")
    out.append("      <CellData>\n")
    out += [_data_array(k, v, enc, ind + "  ") for k, v in cdata.items()]
    out.append("      </CellData>\n")
    out.append("      <Points>\n")
    out.append(_data_array("Points", xyz, enc, ind + "  "))
    out.append("      </Points>\n")
    if nv:
        out.append("      <Verts>\n")
        out.append(_data_array("connectivity", np.arange(n, dtype=np.int64), enc, ind + "  "))
        out.append(_data_array("offsets", np.arange(1, n + 1, dtype=np.int64), enc, ind + "  "))
        out.append("      </Verts>\n")
    out.append("      <Lines>\n")
    out.append(_data_array("connectivity", conn.ravel(), enc, ind + "  "))
    out.append(_data_array("offsets", 2 * np.arange(1, e + 1, dtype=np.int64), enc, ind + "  "))
    out.append("      </Lines>\n")
    out.append("    </Piece>\n  </PolyData>\n</VTKFile>\n")
    return write_text_atomic(Path(path), "".join(out))
