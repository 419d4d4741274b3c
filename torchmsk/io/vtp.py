"""VTK PolyData XML files (``.vtp``): the bone meshes of OpenSim models (``Geometry/*.vtp``).

>>> mesh = read_vtp("Geometry/femur_r.vtp")
>>> mesh.points (N, 3), mesh.triangles() (F, 3), mesh.normals (N, 3) or None

:func:`read_vtp` reads every encoding VTK's ``vtkXMLPolyDataWriter`` produces (the VTK file
format's "XML file formats" section): ``format="ascii"``; inline ``format="binary"`` (base64); and
``format="appended"`` with the ``<AppendedData>`` block either base64 or raw bytes. Binary data is
uncompressed or compressed in blocks (``vtkZLibDataCompressor``, also ``vtkLZMADataCompressor``),
with ``UInt32`` or ``UInt64`` headers, either byte order. Polygons (``<Polys>``) are kept as VTK
gives them (``connectivity``/``offsets``) and triangulated as fans; triangle strips
(``<Strips>``) are triangulated keeping a consistent winding; vertices and lines are ignored
(they have no surface). :func:`write_vtp` is a small writer (ASCII, or inline binary, zlib
compressed or not) for tests and caches.

No torch here: this is a file parser.
"""
from __future__ import annotations

import base64
import lzma
import os
import re
import zlib
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from ..errors import ModelError

__all__ = ["PolyData", "read_vtp", "write_vtp"]

_VTK_TYPES = {
    "Int8": "i1", "UInt8": "u1", "Int16": "i2", "UInt16": "u2", "Int32": "i4", "UInt32": "u4",
    "Int64": "i8", "UInt64": "u8", "Float32": "f4", "Float64": "f8",
    # legacy names some writers use
    "Char": "i1", "UChar": "u1", "Short": "i2", "UShort": "u2", "Int": "i4", "UInt": "u4",
    "Long": "i8", "ULong": "u8", "Float": "f4", "Double": "f8",
}


@dataclass
class PolyData:
    """A surface mesh as stored in a ``.vtp`` piece.

    Attributes:
        points: ``(N, 3)`` float64 vertex positions (file units, OpenSim meshes are metres).
        connectivity, offsets: the polygons in VTK's layout: polygon ``i`` has the vertices
            ``connectivity[offsets[i-1]:offsets[i]]`` (``offsets[-1] == len(connectivity)``).
        strips: ``(connectivity, offsets)`` of triangle strips, or None.
        normals: ``(N, 3)`` float64 per-vertex normals if the file has them, else None.
        file: where it was read from.
    """
    points: np.ndarray
    connectivity: np.ndarray
    offsets: np.ndarray
    strips: tuple[np.ndarray, np.ndarray] | None = None
    normals: np.ndarray | None = None
    file: str = ""

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def n_polys(self) -> int:
        return len(self.offsets)

    def polygons(self) -> list[np.ndarray]:
        """Each polygon's vertex indices (a list: polygons may have different sizes)."""
        return np.split(self.connectivity, self.offsets[:-1])

    def triangles(self) -> np.ndarray:
        """``(F, 3)`` int64 triangles: polygons as fans about their first vertex, then strips."""
        tris = [_fan_triangles(self.connectivity, self.offsets)]
        if self.strips is not None:
            tris.append(_strip_triangles(*self.strips))
        return np.concatenate(tris, axis=0)


def _fan_triangles(connectivity: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Fan triangulation of polygons (exact for the convex polygons mesh files hold)."""
    if len(offsets) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    starts = np.concatenate([[0], offsets[:-1]])
    sizes = offsets - starts
    n_tri = np.clip(sizes - 2, 0, None)
    poly = np.repeat(np.arange(len(sizes)), n_tri)            # polygon of each triangle
    k = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)   # 0.. within polygon
    first = starts[poly]
    return np.stack([connectivity[first], connectivity[first + k + 1],
                     connectivity[first + k + 2]], axis=-1).astype(np.int64)


def _strip_triangles(connectivity: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Triangle strips: triangle k of a strip is (v_k, v_k+1, v_k+2), every odd one as
    (v_k+1, v_k, v_k+2) so all keep the strip's winding (as vtkTriangleFilter decomposes strips)."""
    if len(offsets) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    starts = np.concatenate([[0], offsets[:-1]])
    n_tri = np.clip(offsets - starts - 2, 0, None)
    strip = np.repeat(np.arange(len(offsets)), n_tri)
    k = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    i = starts[strip] + k
    a, b, c = connectivity[i], connectivity[i + 1], connectivity[i + 2]
    odd = (k % 2) == 1
    return np.stack([np.where(odd, b, a), np.where(odd, a, b), c], axis=-1).astype(np.int64)


# ---- reading ------------------------------------------------------------------------------------
@dataclass
class _Encoding:
    """What the ``<VTKFile>`` element says about binary data."""
    byte_order: str            # "<" or ">"
    header: np.dtype           # UInt32 or UInt64 block headers
    compressor: str | None     # None, "zlib", "lzma"
    appended: bytes | str | None   # the appended block: bytes (raw) or str (base64), after "_"


def _split_appended(raw: bytes, where: str) -> tuple[bytes, bytes | str | None]:
    """Cut a raw ``<AppendedData>`` block out of the file so the rest parses as XML."""
    start = raw.find(b"<AppendedData")
    if start < 0:
        return raw, None
    tag_end = raw.find(b">", start)
    underscore = raw.find(b"_", tag_end)
    end = raw.rfind(b"</AppendedData>")
    if tag_end < 0 or underscore < 0 or end < underscore:
        raise ModelError(f"{where}: <AppendedData> block is not terminated by </AppendedData>; "
                         "the file is truncated or not a VTK XML file")
    tag = raw[start:tag_end + 1].decode("ascii", "replace")
    data = raw[underscore + 1:end]
    if 'encoding="base64"' in tag:
        try:
            data = data.decode("ascii").strip()
        except UnicodeDecodeError:
            raise ModelError(f"{where}: <AppendedData encoding='base64'> holds non-ASCII bytes") from None
    elif 'encoding="raw"' not in tag:
        raise ModelError(f"{where}: <AppendedData> encoding must be 'raw' or 'base64', got {tag!r}")
    return raw[:start] + b"<AppendedData/>" + raw[end + len(b"</AppendedData>"):], data


def _encoding(root: ElementTree.Element, appended, where: str) -> _Encoding:
    order = root.get("byte_order", "LittleEndian")
    if order not in ("LittleEndian", "BigEndian"):
        raise ModelError(f"{where}: byte_order must be LittleEndian or BigEndian, got {order!r}")
    bo = "<" if order == "LittleEndian" else ">"
    header = root.get("header_type", "UInt32")
    if header not in ("UInt32", "UInt64"):
        raise ModelError(f"{where}: header_type must be UInt32 or UInt64, got {header!r}")
    comp = root.get("compressor")
    kinds = {None: None, "": None, "vtkZLibDataCompressor": "zlib", "vtkLZMADataCompressor": "lzma"}
    if comp not in kinds:
        raise ModelError(f"{where}: compressor {comp!r} is not supported (zlib and LZMA are); "
                         "re-save the mesh uncompressed or with vtkZLibDataCompressor")
    return _Encoding(bo, np.dtype(bo + _VTK_TYPES[header]), kinds[comp], appended)


def _b64(text: str, start_char: int, n_bytes: int) -> bytes:
    n_chars = 4 * ((n_bytes + 2) // 3)
    return base64.b64decode(text[start_char:start_char + n_chars])[:n_bytes]


def _header_split(text: str, pos: int, header_bytes: int) -> tuple[bytes, callable]:
    """Decode a base64 header at ``pos`` and say how to decode the data after it.

    VTK encodes a compressed array's header and its data as two base64 strings, an uncompressed
    one as a single string. The two agree when the header's length is a multiple of 3; otherwise
    the header alone ends in '=' padding, which tells them apart."""
    chunk = 4 * ((header_bytes + 2) // 3)
    separate = header_bytes % 3 == 0 or text[pos + chunk - 1:pos + chunk] == "="
    if separate:
        head = base64.b64decode(text[pos:pos + chunk])[:header_bytes]
        return head, lambda n: _b64(text, pos + chunk, n)
    return _b64(text, pos, header_bytes), lambda n: _b64(text, pos, header_bytes + n)[header_bytes:]


def _binary_blob(source: bytes | str, pos: int, enc: _Encoding, where: str) -> bytes:
    """The (decompressed) bytes of one binary array starting at ``pos`` of a raw (bytes) or base64
    (str) source: a header of block sizes, then the data."""
    hs = enc.header.itemsize
    raw = isinstance(source, bytes)

    def header_and_reader(n_items: int):
        nb = n_items * hs
        if raw:
            return source[pos:pos + nb], lambda n: source[pos + nb:pos + nb + n]
        return _header_split(source, pos, nb)

    try:
        if enc.compressor is None:
            head, read = header_and_reader(1)
            n_bytes = int(np.frombuffer(head, enc.header)[0])
            data = read(n_bytes)
            if len(data) != n_bytes:
                raise ValueError(f"expected {n_bytes} bytes, found {len(data)}")
            return data
        first = (source[pos:pos + 3 * hs] if raw else base64.b64decode(source[pos:pos + 4 * hs]))
        n_blocks, block, last = (int(x) for x in np.frombuffer(first[:3 * hs], enc.header))
        head, read = header_and_reader(3 + n_blocks)
        sizes = np.frombuffer(head, enc.header)[3:].astype(np.int64)
        packed = read(int(sizes.sum()))
        ends = np.cumsum(sizes)
        decompress = zlib.decompress if enc.compressor == "zlib" else lzma.decompress
        out = b"".join(decompress(packed[e - s:e]) for s, e in zip(sizes, ends))
        expected = block * (n_blocks - 1) + (last if last else block) if n_blocks else 0
        if len(out) != expected:
            raise ValueError(f"decompressed {len(out)} bytes, header says {expected}")
        return out
    except (ValueError, IndexError, OverflowError, zlib.error, lzma.LZMAError, base64.binascii.Error) as e:
        raise ModelError(f"{where}: corrupt binary data ({e}); the file is truncated or was "
                         "written with a different header_type/compressor than it declares") from e


def _data_array(el: ElementTree.Element, enc: _Encoding, where: str) -> np.ndarray:
    """A ``<DataArray>``'s values, flat, in the file's type."""
    name = el.get("Name", "")
    label = f"{where}: DataArray {name!r}" if name else f"{where}: DataArray"
    vtk_type = el.get("type")
    if vtk_type not in _VTK_TYPES:
        raise ModelError(f"{label}: type {vtk_type!r} is not a VTK numeric type")
    dtype = np.dtype(enc.byte_order + _VTK_TYPES[vtk_type])
    fmt = el.get("format", "ascii")
    text = el.text or ""           # only the text before child elements such as <InformationKey>
    if fmt == "ascii":
        # floats keep the text's precision (as OpenSim's reader does), whatever their declared width
        target = np.float64 if dtype.kind == "f" else dtype.newbyteorder("=")
        try:
            return np.array(text.split(), dtype=target)
        except ValueError as e:
            raise ModelError(f"{label}: ASCII values do not parse as {vtk_type} ({e})") from e
    if fmt == "binary":
        blob = _binary_blob(re.sub(r"\s+", "", text), 0, enc, label)
    elif fmt == "appended":
        if enc.appended is None:
            raise ModelError(f"{label}: format='appended' but the file has no <AppendedData>")
        offset = el.get("offset")
        if offset is None:
            raise ModelError(f"{label}: format='appended' without an offset attribute")
        blob = _binary_blob(enc.appended, _count(el, "offset", 0, label), enc, label)
    else:
        raise ModelError(f"{label}: format must be ascii, binary or appended, got {fmt!r}")
    if len(blob) % dtype.itemsize:
        raise ModelError(f"{label}: {len(blob)} bytes is not a whole number of {vtk_type} values")
    return np.frombuffer(blob, dtype).astype(dtype.newbyteorder("="))


def _count(el: ElementTree.Element, name: str, default: int, where: str) -> int:
    """A non-negative integer attribute (a count or an offset)."""
    text = el.get(name)
    try:
        value = default if text is None else int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise ModelError(f"{where}: {name}={text!r} is not a non-negative integer")
    return value


def _cells(piece: ElementTree.Element, tag: str, enc: _Encoding, where: str
           ) -> tuple[np.ndarray, np.ndarray] | None:
    block = piece.find(tag)
    if block is None:
        return None
    arrays = {a.get("Name"): a for a in block.findall("DataArray")}
    if "connectivity" not in arrays or "offsets" not in arrays:
        raise ModelError(f"{where}: <{tag}> needs DataArrays named 'connectivity' and 'offsets'")
    conn = _data_array(arrays["connectivity"], enc, f"{where} <{tag}>").astype(np.int64)
    offs = _data_array(arrays["offsets"], enc, f"{where} <{tag}>").astype(np.int64)
    if len(offs) and (offs[-1] != len(conn) or np.any(np.diff(offs) < 0)):
        raise ModelError(f"{where}: <{tag}> offsets must increase to len(connectivity)="
                         f"{len(conn)}, last is {offs[-1]}")
    return conn, offs


def read_vtp(path: str | os.PathLike) -> PolyData:
    """Read a VTK PolyData XML file (first piece).

    Returns:
        :class:`PolyData` with float64 ``points (N, 3)``, int64 polygons, optional normals.
    Raises:
        ModelError: not a PolyData file, unknown encoding or compressor, corrupt or inconsistent
            data; the message names the file and the array.
        FileNotFoundError: no such file.
    """
    where = str(path)
    raw = Path(path).read_bytes()
    xml, appended = _split_appended(raw, where)
    try:
        root = ElementTree.fromstring(xml)
    except ElementTree.ParseError as e:
        raise ModelError(f"{where}: not well-formed XML ({e}); expected a VTK PolyData file") from e
    if root.tag != "VTKFile" or root.get("type") != "PolyData":
        raise ModelError(f"{where}: expected <VTKFile type='PolyData'>, got <{root.tag} "
                         f"type={root.get('type')!r}>")
    enc = _encoding(root, appended, where)
    piece = root.find("PolyData/Piece")
    if piece is None:
        raise ModelError(f"{where}: no <PolyData><Piece> element")
    n_points = _count(piece, "NumberOfPoints", 0, where)
    points_el = piece.find("Points/DataArray")
    if points_el is None:
        raise ModelError(f"{where}: <Piece> has no <Points><DataArray>")
    points = _data_array(points_el, enc, where).astype(np.float64)
    if points.size != 3 * n_points:
        raise ModelError(f"{where}: <Points> holds {points.size} values, expected 3 x "
                         f"NumberOfPoints = {3 * n_points}")
    points = points.reshape(n_points, 3)
    polys = _cells(piece, "Polys", enc, where)
    conn, offs = polys if polys is not None else (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(offs) != _count(piece, "NumberOfPolys", len(offs), where):
        raise ModelError(f"{where}: <Polys> has {len(offs)} cells, NumberOfPolys says "
                         f"{piece.get('NumberOfPolys')}")
    strips = _cells(piece, "Strips", enc, where)
    for c in (conn, strips[0] if strips else conn):
        if len(c) and (c.min() < 0 or c.max() >= n_points):
            raise ModelError(f"{where}: cell vertex index {int(c.max())} out of range for "
                             f"{n_points} points")
    normals = None
    point_data = piece.find("PointData")
    if point_data is not None:
        wanted = point_data.get("Normals", "Normals")
        for a in point_data.findall("DataArray"):
            if a.get("Name") == wanted and a.get("NumberOfComponents", "1") == "3":
                normals = _data_array(a, enc, where).astype(np.float64)
                # a writer's mistake; normals can be recomputed
                normals = normals.reshape(n_points, 3) if normals.size == 3 * n_points else None
    return PolyData(points, conn, offs, strips, normals, where)


# ---- writing --------------------------------------------------------------------------------------
def _encode_binary(values: np.ndarray, compress: bool) -> str:
    """Inline base64 the way VTK writes it (UInt32 headers, little endian, one zlib block)."""
    data = np.ascontiguousarray(values).astype(values.dtype.newbyteorder("<")).tobytes()
    if not compress:
        return base64.b64encode(np.uint32(len(data)).astype("<u4").tobytes() + data).decode()
    packed = zlib.compress(data)
    header = np.array([1, len(data), len(data), len(packed)], dtype="<u4").tobytes()
    return base64.b64encode(header).decode() + base64.b64encode(packed).decode()


def write_vtp(path: str | os.PathLike, points: np.ndarray, triangles: np.ndarray, *,
              normals: np.ndarray | None = None, binary: bool = False, compress: bool = True) -> None:
    """Write a triangle mesh as a ``.vtp`` (``points (N, 3)``, ``triangles (F, 3)``, optional
    ``normals (N, 3)``): ASCII, or inline base64 binary (zlib-compressed when ``compress``)."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    tris = np.asarray(triangles, dtype=np.int32).reshape(-1, 3)
    compress = binary and compress

    def array(values: np.ndarray, vtk_type: str, name: str, components: int = 1) -> str:
        if binary:
            body = _encode_binary(values.reshape(-1), compress)
        else:
            body = " ".join(repr(float(v)) if values.dtype.kind == "f" else str(int(v))
                            for v in values.reshape(-1))
        comps = f' NumberOfComponents="{components}"' if components != 1 else ""
        fmt = "binary" if binary else "ascii"
        return (f'<DataArray type="{vtk_type}" Name="{name}"{comps} format="{fmt}">\n{body}\n'
                f'</DataArray>\n')

    comp = ' compressor="vtkZLibDataCompressor"' if compress else ""
    parts = ['<?xml version="1.0"?>\n',
             f'<VTKFile type="PolyData" version="0.1" byte_order="LittleEndian" '
             f'header_type="UInt32"{comp}>\n<PolyData>\n',
             f'<Piece NumberOfPoints="{len(points)}" NumberOfVerts="0" NumberOfLines="0" '
             f'NumberOfStrips="0" NumberOfPolys="{len(tris)}">\n']
    if normals is not None:
        parts += ['<PointData Normals="Normals">\n',
                  array(np.asarray(normals, dtype=np.float32), "Float32", "Normals", 3),
                  '</PointData>\n']
    parts += ['<Points>\n', array(points, "Float32", "Points", 3), '</Points>\n',
              '<Polys>\n', array(tris, "Int32", "connectivity"),
              array(np.arange(3, 3 * len(tris) + 1, 3, dtype=np.int32), "Int32", "offsets"),
              '</Polys>\n</Piece>\n</PolyData>\n</VTKFile>\n']
    from .storage import atomic_write_text
    atomic_write_text(path, "".join(parts))
