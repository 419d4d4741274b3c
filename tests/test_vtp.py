"""The ``.vtp`` reader (torchmsk.io.vtp) against VTK's and OpenSim's own readers.

Independent sources: Simbody's ``PolygonalMesh::loadFile`` (OpenSim's reader) on the real ASCII
bone meshes (``tests/data/vtp/simtk_meshes.json``, ``scripts/make_vtp_reference.py``); files
written by VTK's ``vtkXMLPolyDataWriter`` in every encoding with what VTK reads back from them
(``tests/data/vtp/vtk_*.vtp``, ``scripts/make_vtp_vtk_files.py``); binary files encoded here, in
the test, from the VTK file format specification (base64 / raw, zlib blocks, UInt32 / UInt64
headers, both byte orders); hand-written polygons for the triangulation.
"""
from __future__ import annotations

import base64
import json
import zlib
from pathlib import Path

import numpy as np
import pytest

from torchmsk.errors import ModelError
from torchmsk.io.vtp import read_vtp, write_vtp

DATA = Path(__file__).parent / "data" / "vtp"


# ---- OpenSim's reader on the real meshes --------------------------------------------------------------
@pytest.mark.data
@pytest.mark.parametrize("name", list(json.loads((DATA / "simtk_meshes.json").read_text())["meshes"]))
def test_opensim_bone_meshes_read_as_simbody_reads_them(data_root, name):
    """Vertex and face counts, polygon sizes, checksums over every vertex and face index, and
    sample faces/vertices equal Simbody's PolygonalMesh (OpenSim 4.6)."""
    ref = json.loads((DATA / "simtk_meshes.json").read_text())["meshes"][name]
    mesh = read_vtp(data_root / "opensim-models" / "Geometry" / name)
    assert mesh.n_points == ref["n_vertices"]
    assert mesh.n_polys == ref["n_faces"]
    sizes = np.diff(np.concatenate([[0], mesh.offsets]))
    assert {str(k): int(v) for k, v in zip(*np.unique(sizes, return_counts=True))} == ref["face_sizes"]
    np.testing.assert_allclose(mesh.points.sum(0), ref["vertex_sum"], rtol=1e-9, atol=1e-9)
    weights = np.arange(1, mesh.n_points + 1)[:, None]
    np.testing.assert_allclose((weights * mesh.points).sum(0), ref["vertex_weighted_sum"], rtol=1e-9)
    polys = mesh.polygons()
    assert sum(int(((np.arange(len(f)) + 1) * f).sum()) for f in polys) == ref["face_checksum"]
    assert [f.tolist() for f in polys[:3]] == ref["first_faces"]
    for i, v in ref["sample_vertices"].items():
        np.testing.assert_allclose(mesh.points[int(i)], v, atol=1e-9)


# ---- VTK's writer, every encoding ------------------------------------------------------------------
VTK_REF = json.loads((DATA / "vtk_reference.json").read_text())["files"]


@pytest.mark.parametrize("name", sorted(VTK_REF))
def test_every_vtk_encoding_reads_as_vtk_reads_it(name):
    """Points, normals and triangles (with VTK's winding, strips included) equal what VTK's
    vtkXMLPolyDataReader + vtkTriangleFilter read from the same file."""
    ref = VTK_REF[name]
    mesh = read_vtp(DATA / name)
    # binary data are VTK's float32 bit for bit; ASCII text is parsed in double precision, VTK
    # rounds it to its declared Float32
    tol = {"rtol": 1e-7, "atol": 1e-8} if name == "vtk_ascii.vtp" else {"rtol": 0, "atol": 0}
    np.testing.assert_allclose(mesh.points, np.array(ref["points"]), **tol)
    np.testing.assert_allclose(mesh.normals, np.array(ref["normals"]), **tol)
    np.testing.assert_array_equal(mesh.triangles(), np.array(ref["triangles"]))


# ---- binary files made here, from the format specification ----------------------------------------
def _piece(points, conn, offs, *, fmt_arrays, header_attr, appended=""):
    return (f'<?xml version="1.0"?>\n<VTKFile type="PolyData" version="1.0" {header_attr}>\n'
            f'<PolyData><Piece NumberOfPoints="{len(points)}" NumberOfPolys="{len(offs)}">\n'
            f'<Points>{fmt_arrays[0]}</Points>\n<Polys>{fmt_arrays[1]}{fmt_arrays[2]}</Polys>\n'
            f'</Piece></PolyData>{appended}</VTKFile>\n')


def _blocks(data: bytes, block: int) -> list[bytes]:
    return [data[i:i + block] for i in range(0, len(data), block)] or [b""]


def _encode(values: np.ndarray, *, order: str, header: str, compress: bool, block: int) -> tuple[bytes, bytes]:
    """(header bytes, data bytes) of one array as the VTK XML format specifies."""
    h = np.dtype(order + ("u4" if header == "UInt32" else "u8"))
    raw = values.astype(values.dtype.newbyteorder(order)).tobytes()
    if not compress:
        return np.array([len(raw)], h).tobytes(), raw
    parts = _blocks(raw, block)
    packed = [zlib.compress(b) for b in parts]
    last = len(parts[-1]) if len(parts[-1]) != block else 0
    head = np.array([len(parts), block, last] + [len(c) for c in packed], h).tobytes()
    return head, b"".join(packed)


ENCODINGS = {  # name: (where, byte order, header type, zlib, block size)
    "inline-raw-u32": ("inline", "<", "UInt32", False, 0),
    "inline-zlib-u32": ("inline", "<", "UInt32", True, 32768),
    "inline-zlib-many-blocks": ("inline", "<", "UInt32", True, 100),
    "inline-zlib-u64-bigendian": ("inline", ">", "UInt64", True, 256),
    "inline-raw-u64": ("inline", "<", "UInt64", False, 0),
    "appended-raw-zlib": ("raw", "<", "UInt32", True, 500),
    "appended-raw-uncompressed-bigendian": ("raw", ">", "UInt32", False, 0),
    "appended-base64-zlib-u64": ("base64", "<", "UInt64", True, 300),
}


def _write_encoded(path: Path, points, conn, offs, where, order, header, compress, block) -> None:
    arrays = [(points.astype("f4").reshape(-1), "Float32", "", ' NumberOfComponents="3"'),
              (conn.astype("i4"), "Int32", ' Name="connectivity"', ""),
              (offs.astype("i8"), "Int64", ' Name="offsets"', "")]
    attr = (f'byte_order="{"LittleEndian" if order == "<" else "BigEndian"}" header_type="{header}"'
            + (' compressor="vtkZLibDataCompressor"' if compress else ""))
    elements, blob, text_blob = [], b"", ""
    for values, vtk_type, name, comps in arrays:
        head, data = _encode(values, order=order, header=header, compress=compress, block=block)
        if where == "inline":
            # VTK base64-encodes a compressed array's header and data separately, else together
            body = (base64.b64encode(head).decode() + base64.b64encode(data).decode() if compress
                    else base64.b64encode(head + data).decode())
            elements.append(f'<DataArray type="{vtk_type}"{name}{comps} format="binary">\n  {body}\n</DataArray>')
        elif where == "raw":
            elements.append(f'<DataArray type="{vtk_type}"{name}{comps} format="appended" offset="{len(blob)}"/>')
            blob += head + data
        else:
            elements.append(f'<DataArray type="{vtk_type}"{name}{comps} format="appended" '
                            f'offset="{len(text_blob)}"/>')
            text_blob += base64.b64encode(head).decode() + base64.b64encode(data).decode()
    xml = _piece(points, conn, offs, fmt_arrays=elements, header_attr=attr)
    if where == "inline":
        path.write_text(xml)
    elif where == "raw":
        head, tail = xml.rsplit("</VTKFile>", 1)
        path.write_bytes(head.encode() + b'<AppendedData encoding="raw">\n _' + blob
                         + b"\n</AppendedData>\n</VTKFile>" + tail.encode())
    else:
        head, tail = xml.rsplit("</VTKFile>", 1)
        path.write_text(head + f'<AppendedData encoding="base64">\n _{text_blob}\n</AppendedData>\n</VTKFile>' + tail)


@pytest.fixture(scope="module")
def ascii_mesh():
    """VTK's sphere (12 float32 points, 20 triangles) plus a quad and a pentagon, as the source."""
    m = read_vtp(DATA / "vtk_binary.vtp")
    conn = np.concatenate([m.connectivity, [0, 1, 2, 3], [4, 5, 6, 7, 8]])
    offs = np.concatenate([m.offsets, [m.offsets[-1] + 4, m.offsets[-1] + 9]])
    return m.points, conn, offs


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
def test_binary_files_encoded_here_read_back_exactly(tmp_path, ascii_mesh, encoding):
    """Every binary layout of the VTK XML format, encoded by this test: points and polygons equal
    the source arrays bit for bit."""
    points, conn, offs = ascii_mesh
    path = tmp_path / f"{encoding}.vtp"
    _write_encoded(path, points, conn, offs, *ENCODINGS[encoding])
    mesh = read_vtp(path)
    np.testing.assert_array_equal(mesh.points, points)
    np.testing.assert_array_equal(mesh.connectivity, conn)
    np.testing.assert_array_equal(mesh.offsets, offs)
    assert mesh.normals is None


def test_polygons_triangulate_as_fans():
    """Analytic: a quad (0 1 2 3) and a pentagon (4..8) give the fans about their first vertex."""
    from torchmsk.io.vtp import PolyData
    mesh = PolyData(np.zeros((9, 3)), np.array([0, 1, 2, 3, 4, 5, 6, 7, 8]), np.array([4, 9]))
    np.testing.assert_array_equal(mesh.triangles(), [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [4, 7, 8]])


@pytest.mark.parametrize("binary,compress", [(False, False), (True, False), (True, True)])
def test_writer_output_reads_back(tmp_path, binary, compress):
    """The small writer (used by caches and tests) round-trips through the reader, which the tests
    above check against VTK; its zlib output also decodes by this test's own zlib/base64 reading."""
    src = read_vtp(DATA / "vtk_binary.vtp")           # float32 values: the writer stores Float32
    path = tmp_path / "w.vtp"
    write_vtp(path, src.points, src.triangles(), normals=src.normals, binary=binary, compress=compress)
    back = read_vtp(path)
    np.testing.assert_array_equal(back.points, src.points)
    np.testing.assert_array_equal(back.triangles(), src.triangles())
    np.testing.assert_array_equal(back.normals, src.normals)
    if binary and compress:
        text = path.read_text()
        body = text.split('Name="Points" NumberOfComponents="3" format="binary">\n')[1].split("\n")[0]
        head = np.frombuffer(base64.b64decode(body[:24]), "<u4")
        assert head[0] == 1 and head[1] == src.n_points * 12
        data = zlib.decompress(base64.b64decode(body[24:]))
        np.testing.assert_array_equal(np.frombuffer(data, "<f4").reshape(-1, 3), src.points.astype(np.float32))


@pytest.mark.parametrize("mutate,needle", [
    (lambda t: t.replace('type="PolyData"', 'type="UnstructuredGrid"', 1), "PolyData"),
    (lambda t: t.replace('NumberOfPoints="12"', 'NumberOfPoints="13"', 1), "NumberOfPoints"),
    (lambda t: t[: len(t) // 2], "XML"),
    (lambda t: t.replace('format="ascii"', 'format="hex"', 1), "format"),
    (lambda t: t.replace('<VTKFile ', '<VTKFile compressor="vtkLZ4DataCompressor" ', 1), "compressor"),
])
def test_malformed_files_name_the_file_and_the_problem(tmp_path, mutate, needle):
    """Each defect gives a ModelError naming the file and what was expected."""
    path = tmp_path / "bad.vtp"
    path.write_text(mutate((DATA / "vtk_ascii.vtp").read_text()))
    with pytest.raises(ModelError, match=needle) as e:
        read_vtp(path)
    assert "bad.vtp" in str(e.value)


def test_corrupt_compressed_data_is_reported(tmp_path):
    """Analytic: flipping bytes inside a zlib block is detected, not decoded into garbage."""
    text = (DATA / "vtk_binary_zlib.vtp").read_text()
    start = text.index('format="binary"')
    start = text.index(">", start) + 1
    body = text[start:text.index("<", start)].strip()
    broken = body[:30] + ("A" if body[30] != "A" else "B") * 12 + body[42:]
    path = tmp_path / "corrupt.vtp"
    path.write_text(text.replace(body, broken, 1))
    with pytest.raises(ModelError, match="corrupt"):
        read_vtp(path)
