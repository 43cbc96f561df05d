"""The registered mesh as PLY, OBJ or GLB, vertex order kept (vertex i is body-model vertex i in every format).

Torch-free: the API converts ``registered.ply`` on request with it, the CLI writes the formats asked for.
Importing it is light (numpy and trimesh are imported by the functions), so the CLI can list the formats.
"""

from __future__ import annotations

from pathlib import Path

# format -> (file name suffix, media type)
MESH_FORMATS = {
    "ply": ("ply", "application/octet-stream"),
    "obj": ("obj", "text/plain; charset=utf-8"),
    "glb": ("glb", "model/gltf-binary"),
}


def mesh_bytes(vertices, faces, fmt: str) -> bytes:
    """(V, 3) vertices and (F, 3) faces as one file of ``fmt`` (ply, obj or glb): no merging, no reordering,
    no normals or materials; OBJ coordinates keep 8 decimals, PLY and GLB are float32."""
    import numpy as np
    import trimesh

    from model.scan_io import ply_bytes

    if fmt not in MESH_FORMATS:
        raise ValueError(f"mesh format must be one of {sorted(MESH_FORMATS)}, got {fmt!r}")
    if fmt == "ply":
        return ply_bytes(vertices, faces)
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
    if fmt == "obj":
        return mesh.export(file_type="obj", include_normals=False, include_texture=False, digits=8).encode()
    return mesh.export(file_type="glb")


def read_mesh(path: str | Path):
    """(V, 3) vertices and (F, 3) faces (numpy arrays) of a mesh file, vertex order kept."""
    import numpy as np
    import trimesh

    mesh = trimesh.load(Path(path), process=False, force="mesh")
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def convert_mesh_file(path: str | Path, fmt: str) -> bytes:
    """The mesh file at ``path`` (e.g. a job's registered.ply) as ``fmt`` bytes."""
    if fmt == "ply" and Path(path).suffix == ".ply":
        return Path(path).read_bytes()
    return mesh_bytes(*read_mesh(path), fmt)
