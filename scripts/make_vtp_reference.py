"""OpenSim's own reading of real OpenSim bone meshes, to check torchmsk's ``.vtp`` reader.

What it writes: ``tests/data/vtp/simtk_meshes.json`` — for a few ASCII ``Geometry/*.vtp`` files of
opensim-models, what Simbody's ``SimTK::PolygonalMesh::loadFile`` (the reader OpenSim's
visualizer uses) finds: vertex and face counts, the polygon sizes, two checksums over all vertices
(sum of positions, and sum of (i+1) * position_i) and over all faces (sum of (k+1) * vertex index
k of each face, k = 0.. within the face), the first three faces and three sample vertices.

Run (deterministic, a second):

    TORCHMSK_DATA=/work/shared/data /work/osimenv/bin/python scripts/make_vtp_reference.py
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import opensim

FILES = ["pelvis.vtp", "femur_r.vtp", "foot.vtp", "hat_ribs.vtp", "r_patella.vtp"]
OUT = Path(__file__).resolve().parents[1] / "tests" / "data" / "vtp" / "simtk_meshes.json"


def summary(path: Path) -> dict:
    m = opensim.PolygonalMesh()
    m.loadFile(str(path))
    nv, nf = m.getNumVertices(), m.getNumFaces()
    verts = [[m.getVertexPosition(i)[k] for k in range(3)] for i in range(nv)]
    faces = [[m.getFaceVertex(f, k) for k in range(m.getNumVerticesForFace(f))] for f in range(nf)]
    sizes: dict[str, int] = {}
    for f in faces:
        sizes[str(len(f))] = sizes.get(str(len(f)), 0) + 1
    r = lambda x: float(f"{x:.12g}")
    return {
        "n_vertices": nv, "n_faces": nf, "face_sizes": sizes,
        "vertex_sum": [r(sum(v[k] for v in verts)) for k in range(3)],
        "vertex_weighted_sum": [r(sum((i + 1) * v[k] for i, v in enumerate(verts))) for k in range(3)],
        "face_checksum": sum((k + 1) * x for f in faces for k, x in enumerate(f)),
        "first_faces": faces[:3],
        "sample_vertices": {str(i): [r(x) for x in verts[i]] for i in (0, nv // 2, nv - 1)},
    }


def main() -> None:
    opensim.Logger.setLevelString("error")
    root = Path(os.environ.get("TORCHMSK_DATA", "/work/shared/data")) / "opensim-models" / "Geometry"
    out = {"source": "SimTK::PolygonalMesh::loadFile (OpenSim 4.6 Python wheel)",
           "meshes": {name: summary(root / name) for name in FILES}}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
