"""Small ``.vtp`` files written by VTK itself, in every encoding its XML writer has, to check
torchmsk's reader against the format's reference implementation.

What it writes, under ``tests/data/vtp/`` (a dozen files of a few kB):

  vtk_<mode>.vtp   one small sphere (vtkSphereSource, 12 points, 20 triangles, point normals)
                   written by vtkXMLPolyDataWriter as: ascii; inline binary, uncompressed and
                   zlib; appended raw, uncompressed and zlib (VTK's default); appended base64;
                   zlib with 64-byte blocks (many blocks); UInt64 headers; big-endian;
                   LZMA-compressed.
  vtk_strips.vtp   the same sphere as triangle strips (vtkStripper), appended raw zlib.
  vtk_reference.json  what VTK's own vtkXMLPolyDataReader + vtkTriangleFilter read back from
                   each file: points, normals, triangles (VTK's triangulation, with its winding).

Run with any Python that has the ``vtk`` wheel (it is not a torchmsk dependency), e.g.

    python -m venv /tmp/vtkenv && /tmp/vtkenv/bin/pip install vtk
    /tmp/vtkenv/bin/python scripts/make_vtp_vtk_files.py

Deterministic (VTK 9.x; written with VTK 9.7.2).
"""
from __future__ import annotations

import json
from pathlib import Path

import vtk
from vtk.util.numpy_support import vtk_to_numpy

OUT = Path(__file__).resolve().parents[1] / "tests" / "data" / "vtp"

MODES = {  # name: (data mode, compressor, encode appended, header UInt64, big endian, block size)
    "ascii": ("Ascii", None, False, False, False, None),
    "binary": ("Binary", None, False, False, False, None),
    "binary_zlib": ("Binary", "ZLib", False, False, False, None),
    "appended_raw": ("Appended", None, False, False, False, None),
    "appended_raw_zlib": ("Appended", "ZLib", False, False, False, None),
    "appended_base64": ("Appended", None, True, False, False, None),
    "binary_zlib_blocks": ("Binary", "ZLib", False, False, False, 64),
    "appended_zlib_uint64": ("Appended", "ZLib", False, True, False, None),
    "binary_bigendian": ("Binary", "ZLib", False, False, True, None),
    "appended_lzma": ("Appended", "LZMA", False, False, False, None),
}


def sphere() -> vtk.vtkPolyData:
    src = vtk.vtkSphereSource()
    src.SetThetaResolution(5)
    src.SetPhiResolution(4)
    src.SetRadius(0.05)
    src.SetCenter(0.01, -0.02, 0.03)
    src.Update()
    return src.GetOutput()


def write(pd, path: Path, mode, compressor, encode, uint64, big, block) -> None:
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(str(path))
    w.SetInputData(pd)
    getattr(w, "SetDataModeTo" + mode)()
    if compressor is None:
        w.SetCompressorTypeToNone()
    else:
        getattr(w, "SetCompressorTypeTo" + compressor)()
    w.SetEncodeAppendedData(encode)
    if uint64:
        w.SetHeaderTypeToUInt64()
    if big:
        w.SetByteOrderToBigEndian()
    if block:
        w.SetBlockSize(block)
    assert w.Write() == 1, path


def read_back(path: Path) -> dict:
    r = vtk.vtkXMLPolyDataReader()
    r.SetFileName(str(path))
    r.Update()
    pd = r.GetOutput()
    tri = vtk.vtkTriangleFilter()
    tri.SetInputData(pd)
    tri.Update()
    t = tri.GetOutput()
    cells = vtk_to_numpy(t.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    normals = pd.GetPointData().GetNormals()
    return {"points": vtk_to_numpy(pd.GetPoints().GetData()).astype(float).tolist(),
            "normals": None if normals is None else vtk_to_numpy(normals).astype(float).tolist(),
            "n_polys": pd.GetNumberOfPolys(), "n_strips": pd.GetNumberOfStrips(),
            "triangles": cells.astype(int).tolist()}


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    pd = sphere()
    ref = {"vtk_version": vtk.vtkVersion.GetVTKVersion(), "files": {}}
    for name, args in MODES.items():
        path = OUT / f"vtk_{name}.vtp"
        write(pd, path, *args)
        ref["files"][path.name] = read_back(path)
    stripper = vtk.vtkStripper()
    stripper.SetInputData(pd)
    stripper.Update()
    path = OUT / "vtk_strips.vtp"
    write(stripper.GetOutput(), path, "Appended", "ZLib", False, False, False, None)
    ref["files"][path.name] = read_back(path)
    (OUT / "vtk_reference.json").write_text(json.dumps(ref) + "\n")
    print(f"wrote {len(ref['files'])} files and vtk_reference.json to {OUT}")


if __name__ == "__main__":
    main()
