"""The .vtp writer produces well-formed VTK XML PolyData (parsed with xml.etree)."""

from __future__ import annotations

import base64
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from porenet.errors import InputError
from porenet.vtk import write_network_vtp

D = 30e-6
LX = 10 * D

_NP = {"Float64": "<f8", "Float32": "<f4", "Int64": "<i8", "Int32": "<i4", "UInt8": "u1"}


def read_vtp(path):
    """Minimal reader: {section: {name: array}}, plus the Piece attributes."""
    root = ET.parse(path).getroot()
    assert root.tag == "VTKFile" and root.get("type") == "PolyData"
    assert root.get("header_type") == "UInt64"
    piece = root.find("PolyData/Piece")
    out = {"piece": {k: int(v) for k, v in piece.attrib.items()}}
    for section in ("PointData", "CellData", "Points", "Lines", "Verts"):
        el = piece.find(section)
        if el is None:
            continue
        arrays = {}
        for da in el.findall("DataArray"):
            dtype = np.dtype(_NP[da.get("type")])
            ncomp = int(da.get("NumberOfComponents"))
            if da.get("format") == "ascii":
                a = np.array(da.text.split(), dtype=dtype)
            else:
                raw = base64.b64decode(da.text.strip())
                nbytes = int(np.frombuffer(raw[:8], "<u8")[0])
                assert nbytes == len(raw) - 8
                a = np.frombuffer(raw[8:], dtype=dtype)
            arrays[da.get("Name")] = a.reshape(-1, ncomp) if ncomp > 1 else a
        out[section] = arrays
    return out


def small_network():
    pos = np.array([[0.5 * D, 1 * D], [2.0 * D, 1 * D], [9.5 * D, 1.5 * D], [5 * D, 3 * D]])
    conns = np.array([[0, 1], [0, 2], [1, 3]])  # 0–2 crosses the periodic x boundary
    q = np.array([1e-12, -2e-12, 3e-13])
    return pos, conns, q


@pytest.mark.parametrize("encoding", ["ascii", "binary"])
def test_index_throats_with_periodic_ghost(tmp_path, encoding):
    pos, conns, q = small_network()
    out = write_network_vtp(
        tmp_path / "net.vtp",
        pos,
        D,
        conns,
        lx=LX,
        throat_data={"Q": q, "width": np.array([1.5, 2.0, 3.5]) * D},
        point_data={"speed": np.arange(4.0), "mobile": np.array([True, False, True, True])},
        encoding=encoding,
    )
    assert [p.name for p in tmp_path.iterdir()] == ["net.vtp"]
    v = read_vtp(out)
    assert v["piece"]["NumberOfPoints"] == 5  # 4 grains + 1 ghost image
    assert v["piece"]["NumberOfLines"] == 3 and v["piece"]["NumberOfVerts"] == 0
    pts = v["Points"]["Points"]
    assert pts.shape == (5, 3) and np.all(pts[:, 2] == 0)
    np.testing.assert_allclose(pts[:4, :2], pos)
    np.testing.assert_allclose(pts[4, :2], [-0.5 * D, 1.5 * D])  # grain 2 shifted by −lx
    conn = v["Lines"]["connectivity"].reshape(-1, 2)
    np.testing.assert_array_equal(conn, [[0, 1], [0, 4], [1, 3]])
    np.testing.assert_array_equal(v["Lines"]["offsets"], [2, 4, 6])
    pd = v["PointData"]
    np.testing.assert_allclose(pd["radius"], D / 2)
    np.testing.assert_array_equal(pd["grain_index"], [0, 1, 2, 3, 2])
    np.testing.assert_allclose(pd["speed"], [0, 1, 2, 3, 2])
    np.testing.assert_array_equal(pd["mobile"], [1, 0, 1, 1, 1])
    cd = v["CellData"]
    assert set(cd) == {"throat_id", "Q", "width"}
    np.testing.assert_array_equal(cd["Q"], q)  # exact round trip (17 significant digits)
    np.testing.assert_array_equal(cd["throat_id"], [0, 1, 2])


def test_segment_throats_dedupe_points_and_vectors(tmp_path):
    pos, _, _ = small_network()
    bary = np.array([[1 * D, 2 * D], [5.5 * D, 2 * D], [9.8 * D, 2 * D]])
    seg = np.stack([bary[[0, 1, 0]], bary[[1, 2, 2]]], axis=1)  # 0–2 crosses the boundary
    vel = np.array([[1.0, 0.0], [0.0, -1.0], [0.5, 0.5]])
    out = write_network_vtp(
        tmp_path / "s.vtp", pos, D, seg, lx=LX, throat_data={"v": vel, "Q": [1.0, 2.0, 3.0]}
    )
    v = read_vtp(out)
    # end points are shared where they coincide; the crossing end becomes −0.2 d (a new point)
    assert v["piece"]["NumberOfPoints"] == 4 + 4
    assert v["piece"]["NumberOfLines"] == 3
    pd = v["PointData"]
    np.testing.assert_array_equal(pd["grain_index"][4:], -1)
    np.testing.assert_array_equal(pd["radius"][4:], 0.0)
    assert v["CellData"]["v"].shape == (3, 3)  # 2-D vectors padded to 3 components
    pts = v["Points"]["Points"]
    conn = v["Lines"]["connectivity"].reshape(-1, 2)
    lengths = np.linalg.norm(pts[conn[:, 1]] - pts[conn[:, 0]], axis=1)
    np.testing.assert_allclose(lengths, [4.5 * D, 4.3 * D, 1.2 * D])


def test_grain_vertices_pad_cell_data(tmp_path):
    pos, conns, q = small_network()
    v = read_vtp(
        write_network_vtp(
            tmp_path / "v.vtp",
            pos,
            D,
            conns,
            throat_data={"Q": q, "n": np.array([1, 2, 3], dtype=np.int32)},
            grain_vertices=True,
        )
    )
    assert v["piece"]["NumberOfVerts"] == 4 and v["piece"]["NumberOfPoints"] == 4
    np.testing.assert_array_equal(v["Verts"]["connectivity"], [0, 1, 2, 3])
    np.testing.assert_array_equal(v["Verts"]["offsets"], [1, 2, 3, 4])
    cd = v["CellData"]
    assert cd["Q"].shape == (7,) and np.all(np.isnan(cd["Q"][:4]))
    np.testing.assert_array_equal(cd["Q"][4:], q)
    np.testing.assert_array_equal(cd["n"], [-1, -1, -1, -1, 1, 2, 3])
    np.testing.assert_array_equal(cd["throat_id"], [-1, -1, -1, -1, 0, 1, 2])


def test_errors_and_empty(tmp_path):
    pos, conns, q = small_network()
    with pytest.raises(InputError, match="shape"):
        write_network_vtp(tmp_path / "e.vtp", pos, D, conns, throat_data={"Q": q[:2]})
    with pytest.raises(InputError, match="indices"):
        write_network_vtp(tmp_path / "e.vtp", pos, D, [[0, 7]])
    with pytest.raises(InputError, match="throats must be"):
        write_network_vtp(tmp_path / "e.vtp", pos, D, np.zeros((3, 3)))
    with pytest.raises(InputError, match="reserved"):
        write_network_vtp(tmp_path / "e.vtp", pos, D, conns, point_data={"radius": np.ones(4)})
    assert not list(tmp_path.iterdir())
    v = read_vtp(write_network_vtp(tmp_path / "e.vtp", pos, D, np.empty((0, 2), int)))
    assert v["piece"]["NumberOfLines"] == 0 and v["piece"]["NumberOfPoints"] == 4


@pytest.mark.parametrize("encoding", ["ascii", "binary"])
def test_readable_by_vtk_when_installed(tmp_path, encoding):
    """Cross-check with VTK's own reader (skipped unless the optional `vtk` package is there)."""
    vtk = pytest.importorskip("vtk")
    pos, conns, q = small_network()
    path = write_network_vtp(
        tmp_path / "r.vtp", pos, D, conns, lx=LX, throat_data={"Q": q}, encoding=encoding
    )
    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    out = reader.GetOutput()
    assert reader.GetErrorCode() == 0
    assert out.GetNumberOfPoints() == 5 and out.GetNumberOfLines() == 3
    assert out.GetPointData().GetScalars().GetName() == "radius"
    got = [out.GetCellData().GetArray("Q").GetValue(i) for i in range(3)]
    np.testing.assert_array_equal(got, q)
