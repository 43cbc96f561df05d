"""Tests for model/scan_io.py: round-trips with vertex order kept, hostile inputs, normalisation."""

from __future__ import annotations

import builtins
import io
import json
import os
import pickle
import subprocess
import sys
import tracemalloc
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
import trimesh

from model import scan_io
from model.errors import ScanError
from model.scan_io import (
    SUPPORTED_TYPES,
    Normalization,
    file_type_from_name,
    load_scan,
    load_scan_bytes,
    normalize,
    parse_units,
    resolve_units,
    parse_up_axis,
    ply_bytes,
    save_ply,
    sniff_scan_bytes,
)

REPO = Path(__file__).resolve().parents[1]
RNG_SEED = 1234


# --------------------------------------------------------------------------------------------------
# fixtures: a small mesh with its vertices shuffled, so "order kept" is a real check


@pytest.fixture(scope="module")
def mesh() -> tuple[np.ndarray, np.ndarray]:
    """(162, 3) vertices in a shuffled order and (320, 3) faces re-indexed to match."""
    m = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(RNG_SEED)
    perm = rng.permutation(len(m.vertices))
    inv = np.argsort(perm)
    verts = np.asarray(m.vertices)[perm] * np.array([0.3, 0.9, 0.2])  # not a sphere: a body-ish blob
    faces = inv[np.asarray(m.faces)]
    return verts, faces.astype(np.int64)


@pytest.fixture(scope="module")
def cloud() -> np.ndarray:
    """(300, 3) random points, no structure: any reordering by a loader would show."""
    return np.random.default_rng(RNG_SEED + 1).uniform(-1.0, 1.0, size=(300, 3))


def _err(data: bytes, file_type: str, **caps) -> ScanError:
    with pytest.raises(ScanError) as ei:
        load_scan_bytes(data, file_type, **caps)
    assert ei.value.message  # every refusal says what is wrong
    return ei.value


def _fmt(x: float) -> str:
    return repr(float(x))


def _obj_text(verts: np.ndarray, faces: np.ndarray | None) -> bytes:
    """OBJ of the kind trimesh's loader reorders or duplicates vertices for.

    Two material groups (trimesh then builds one mesh per material, each with every vertex), and
    per-corner texture indices unrelated to the vertex indices (a texture atlas with seams).
    """
    lines = ["# test", "mtllib does_not_exist.mtl", "o body"]
    lines += [f"v {_fmt(a)} {_fmt(b)} {_fmt(c)}" for a, b, c in verts]
    if faces is not None:
        lines += [f"vt {k / (3 * len(faces))} 0.5" for k in range(3 * len(faces))]
        lines += ["vn 0 1 0"]
        half = len(faces) // 2
        for name, chunk, start in (("skin", faces[:half], 0), ("cloth", faces[half:], half)):
            lines += [f"g {name}", f"usemtl {name}", "s 1"]
            lines += [
                "f " + " ".join(f"{i + 1}/{3 * (start + j) + c + 1}/1" for c, i in enumerate(f))
                for j, f in enumerate(chunk)
            ]
    return ("\n".join(lines) + "\n").encode()


def _off_text(verts: np.ndarray, faces: np.ndarray) -> bytes:
    lines = ["OFF", "# a comment", f"{len(verts)} {len(faces)} 0"]
    lines += [" ".join(_fmt(x) for x in v) for v in verts]
    lines += ["3 " + " ".join(str(i) for i in f) for f in faces]
    return ("\n".join(lines) + "\n").encode()


def _npy(arr: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


def _npz(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _npy_header_only(shape: tuple[int, ...]) -> bytes:
    """An .npy header declaring ``shape`` float64, without the data."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": shape})
    return buf.getvalue()


def _ply_double_with_normals(verts: np.ndarray, normals: np.ndarray) -> bytes:
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment TextureFile /etc/hostname\n"
        f"element vertex {len(verts)}\n"
        "property double x\nproperty double y\nproperty double z\n"
        "property double nx\nproperty double ny\nproperty double nz\nend_header\n"
    ).encode()
    return header + np.hstack([verts, normals]).astype("<f8").tobytes()


# --------------------------------------------------------------------------------------------------
# import hygiene


def test_module_does_not_import_torch_or_other_model_modules() -> None:
    code = (
        "import sys, model.scan_io; "
        "assert 'torch' not in sys.modules, 'torch imported'; "
        "print(sorted(m for m in sys.modules if m == 'model' or m.startswith('model.')))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['model', 'model.errors', 'model.options', 'model.scan_io']"  # options: the caps


# --------------------------------------------------------------------------------------------------
# file types


@pytest.mark.parametrize(
    "name, expected",
    [("scan.ply", "ply"), ("SCAN.PLY", "ply"), ("a.b.obj", "obj"), ("C:\\scans\\body.Stl", "stl"),
     ("/tmp/x.off", "off"), ("p.xyz", "xyz"), ("p.pts", "pts"), ("p.txt", "txt"), ("a.npy", "npy"),
     ("a.npz", "npz"), (Path("dir/a.ply"), "ply")],
)
def test_file_type_from_name(name, expected) -> None:
    assert file_type_from_name(name) == expected
    assert expected in SUPPORTED_TYPES


@pytest.mark.parametrize("name", ["scan", "scan.", "scan.fbx", "scan.ply.gz", "", "dir.ply/scan"])
def test_file_type_from_name_refuses_unknown(name) -> None:
    with pytest.raises(ScanError) as ei:
        file_type_from_name(name)
    assert (ei.value.code, ei.value.status) == ("unsupported_type", 415)


def test_unknown_explicit_type_and_suffix(tmp_path: Path, cloud: np.ndarray) -> None:
    e = _err(b"1 2 3\n", "fbx")
    assert (e.code, e.status) == ("unsupported_type", 415)
    p = tmp_path / "scan.dae"
    p.write_bytes(b"<xml/>")
    with pytest.raises(ScanError) as ei:
        load_scan(p)
    assert (ei.value.code, ei.value.status) == ("unsupported_type", 415)
    # an explicit type overrides the suffix
    q = tmp_path / "scan.bin"
    q.write_bytes(_npy(cloud))
    np.testing.assert_array_equal(load_scan(q, file_type="NPY").points, cloud)


# --------------------------------------------------------------------------------------------------
# round-trips: every format, vertex order kept, values within 1e-6


def _stl_expected(verts, faces):
    return verts[faces].reshape(-1, 3), np.arange(3 * len(faces)).reshape(-1, 3)


def _cases(verts: np.ndarray, faces: np.ndarray, cloud: np.ndarray):
    """(label, bytes, type, expected points, expected faces or None)."""
    sv, sf = _stl_expected(verts, faces)
    ascii_ply = trimesh.Trimesh(verts, faces, process=False).export(file_type="ply", encoding="ascii")
    txt_lines = "# x, y, z, intensity\n" + "".join(f"{_fmt(a)}, {_fmt(b)}, {_fmt(c)}, 7\n" for a, b, c in cloud)
    pts_lines = f"{len(cloud)}\n" + "".join(f"{_fmt(a)} {_fmt(b)} {_fmt(c)} 0.5 255 0 0\n" for a, b, c in cloud)
    return [
        ("ply-binary-mesh", ply_bytes(verts, faces), "ply", verts, faces),
        ("ply-binary-cloud", ply_bytes(cloud), "ply", cloud, None),
        ("ply-ascii-mesh", ascii_ply, "ply", verts, faces),
        ("obj-mesh", _obj_text(verts, faces), "obj", verts, faces),
        ("obj-cloud", _obj_text(cloud, None), "obj", cloud, None),
        ("stl-binary", trimesh.Trimesh(verts, faces, process=False).export(file_type="stl"), "stl", sv, sf),
        ("stl-ascii", trimesh.Trimesh(verts, faces, process=False).export(file_type="stl_ascii").encode(),
         "stl", sv, sf),
        ("off", _off_text(verts, faces), "off", verts, faces),
        ("xyz", "".join(f"{_fmt(a)} {_fmt(b)} {_fmt(c)}\n" for a, b, c in cloud).encode(), "xyz", cloud, None),
        ("txt-csv", txt_lines.encode(), "txt", cloud, None),
        ("pts", pts_lines.encode(), "pts", cloud, None),
        ("npy", _npy(cloud), "npy", cloud, None),
        ("npy-wide-float32", _npy(np.hstack([cloud, cloud]).astype(np.float32)), "npy", cloud, None),
        ("npz-points-faces", _npz(points=verts, faces=faces.astype(np.int32)), "npz", verts, faces),
        ("npz-vertices", _npz(vertices=cloud), "npz", cloud, None),
    ]


def test_round_trip_every_format_keeps_order(mesh, cloud) -> None:
    verts, faces = mesh
    seen = set()
    for label, data, ft, exp_pts, exp_faces in _cases(verts, faces, cloud):
        seen.add(ft)
        scan = load_scan_bytes(data, ft)
        assert scan.file_type == ft, label
        assert scan.points.dtype == np.float64 and scan.points.shape == exp_pts.shape, label
        # same order, same values: float32 formats (binary PLY, STL) stay within 1e-6 at this scale
        np.testing.assert_allclose(scan.points, exp_pts, atol=1e-6, rtol=0, err_msg=label)
        if exp_faces is None:
            assert scan.faces is None and not scan.is_mesh, label
        else:
            assert scan.is_mesh and scan.faces.dtype == np.int64, label
            np.testing.assert_array_equal(scan.faces, exp_faces, err_msg=label)
    assert seen == set(SUPPORTED_TYPES)


def test_ply_double_normals_exact_and_texture_not_opened(cloud, monkeypatch) -> None:
    normals = cloud / np.linalg.norm(cloud, axis=1, keepdims=True)
    data = _ply_double_with_normals(cloud, normals)
    opened = []
    real_open = builtins.open

    def spy(file, *a, **k):
        opened.append(str(file))
        return real_open(file, *a, **k)

    monkeypatch.setattr(builtins, "open", spy)
    monkeypatch.setattr(io, "open", spy)
    scan = load_scan_bytes(data, "ply")
    assert not any("hostname" in p for p in opened), opened
    np.testing.assert_array_equal(scan.points, cloud)  # doubles: bit-exact
    np.testing.assert_allclose(scan.normals, normals, atol=1e-12)


def test_obj_mtllib_is_never_opened(tmp_path: Path, mesh, monkeypatch) -> None:
    verts, faces = mesh
    (tmp_path / "evil.mtl").write_text("newmtl skin\nmap_Kd /etc/hostname\n")
    text = _obj_text(verts, faces).replace(b"does_not_exist.mtl", str(tmp_path / "evil.mtl").encode())
    path = tmp_path / "scan.obj"
    path.write_bytes(text)
    opened = []
    real_open = io.open

    def spy(file, *a, **k):
        opened.append(str(file))
        return real_open(file, *a, **k)

    monkeypatch.setattr(builtins, "open", spy)
    monkeypatch.setattr(io, "open", spy)
    scan = load_scan(path)
    assert opened == [str(path)]  # the scan itself, nothing it references
    np.testing.assert_array_equal(scan.faces, faces)


def test_obj_quads_negative_indices_and_ngon_fan(cloud) -> None:
    body = "".join(f"v {_fmt(a)} {_fmt(b)} {_fmt(c)} 0.1 0.2 0.3\n" for a, b, c in cloud)  # v with colours
    body += "f 1 2 3 4\n"  # quad -> (0,1,2), (0,2,3)
    body += "f -1 -2 -3\n"  # relative to the 300 vertices read so far
    body += "f 5//1 6//1 7//1 8//1 9//1\n"  # pentagon, v//vn
    scan = load_scan_bytes(body.encode(), "obj")
    np.testing.assert_array_equal(scan.points, cloud)
    np.testing.assert_array_equal(
        scan.faces, [[0, 1, 2], [0, 2, 3], [299, 298, 297], [4, 5, 6], [4, 6, 7], [4, 7, 8]]
    )


def test_pts_header_and_extra_columns(cloud) -> None:
    text = f"{len(cloud)}\n" + "".join(f"{a} {b} {c} -1200 10 20 30\n" for a, b, c in cloud)
    np.testing.assert_allclose(load_scan_bytes(text.encode(), "pts").points, cloud, atol=1e-12)


def test_sniff_summary(mesh) -> None:
    verts, faces = mesh
    s = sniff_scan_bytes(ply_bytes(verts, faces), "ply")
    assert set(s) == {"file_type", "num_points", "num_faces", "bbox_min", "bbox_max"}
    assert (s["file_type"], s["num_points"], s["num_faces"]) == ("ply", 162, 320)
    np.testing.assert_allclose(s["bbox_min"], verts.min(axis=0), atol=1e-6)
    np.testing.assert_allclose(s["bbox_max"], verts.max(axis=0), atol=1e-6)
    json.dumps(s)  # plain JSON types for the API
    with pytest.raises(ScanError):
        sniff_scan_bytes(b"", "ply")


def test_save_ply_round_trip_and_no_temp_left(tmp_path: Path, mesh) -> None:
    verts, faces = mesh
    out = tmp_path / "registered.ply"
    save_ply(out, verts, faces)
    save_ply(tmp_path / "cloud.ply", verts)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cloud.ply", "registered.ply"]
    assert out.read_bytes().startswith(b"ply\nformat binary_little_endian")
    scan = load_scan(out)
    np.testing.assert_allclose(scan.points, verts, atol=1e-6)
    np.testing.assert_array_equal(scan.faces, faces)
    assert load_scan(tmp_path / "cloud.ply").faces is None


def test_load_scan_too_large_from_file_size(tmp_path: Path, cloud) -> None:
    p = tmp_path / "a.npy"
    p.write_bytes(_npy(cloud))
    with pytest.raises(ScanError) as ei:
        load_scan(p, max_bytes=100)
    assert (ei.value.code, ei.value.status) == ("too_large", 413)


# --------------------------------------------------------------------------------------------------
# hostile and malformed inputs: ScanError with the right code and status, and nothing else


@pytest.mark.parametrize("ft", SUPPORTED_TYPES)
@pytest.mark.parametrize("data", [b"", b"   \n\t\r\n"])
def test_empty(ft, data) -> None:
    e = _err(data, ft)
    assert (e.code, e.status) == ("empty", 422)


@pytest.mark.parametrize("ft", SUPPORTED_TYPES)
def test_random_bytes(ft) -> None:
    rng = np.random.default_rng(zlib.crc32(ft.encode()))
    for n in (17, 84, 1000, 5000):
        e = _err(rng.bytes(n), ft)
        assert (e.code, e.status) == ("unparsable", 422), (ft, n, e.code, e.message)


@pytest.mark.parametrize("ft", SUPPORTED_TYPES)
def test_plain_text_is_unparsable(ft) -> None:
    text = b"Dear team,\nplease find attached the scan of v 2 of the model.\nRegards\n"
    e = _err(text, ft)
    assert (e.code, e.status) == ("unparsable", 422), e.message


def test_text_named_obj() -> None:
    for text in (b"hello world\n", b"vertex list:\nv one two three\n", b"v 1 2\n" * 200):
        e = _err(text, "obj")
        assert (e.code, e.status) == ("unparsable", 422), text[:20]


def test_truncated_binary_ply(mesh) -> None:
    verts, faces = mesh
    data = ply_bytes(verts, faces)
    body = data.index(b"end_header\n") + len(b"end_header\n")
    for cut in (3, 40, body - 3, body, body + 1, body + 12 * 50, len(data) - 1):
        e = _err(data[:cut], "ply")
        assert (e.code, e.status) == ("unparsable", 422), (cut, e.code)
    e = _err(data + b"\x00" * 7, "ply")  # trailing junk: lengths disagree
    assert e.code == "unparsable"


def test_truncated_ascii_ply(mesh) -> None:
    verts, faces = mesh
    data = trimesh.Trimesh(verts, faces, process=False).export(file_type="ply", encoding="ascii")
    for frac in (0.3, 0.6, 0.99):
        e = _err(data[: int(len(data) * frac)], "ply")
        assert (e.code, e.status) == ("unparsable", 422)


def _header(fmt: str, n_vertex: int, n_face: int = 0) -> bytes:
    h = f"ply\nformat {fmt} 1.0\nelement vertex {n_vertex}\nproperty float x\nproperty float y\nproperty float z\n"
    if n_face:
        h += f"element face {n_face}\nproperty list uchar int vertex_indices\n"
    return (h + "end_header\n").encode()


@pytest.mark.parametrize(
    "data, ft",
    [
        (_header("ascii", 4_000_000_000) + b"0 0 0\n1 1 1\n", "ply"),
        (_header("binary_little_endian", 4_000_000_000) + b"\x00" * 24, "ply"),
        (_header("ascii", 200, 4_000_000_000) + b"0 0 0\n" * 200, "ply"),
        (b"OFF\n4000000000 1 0\n0 0 0\n", "off"),
        (b"4000000000\n0 0 0\n1 1 1\n", "pts"),
        (_npy_header_only((4_000_000_000, 3)) + b"\x00" * 48, "npy"),
    ],
    ids=["ply-ascii-vertices", "ply-binary-vertices", "ply-faces", "off", "pts", "npy"],
)
def test_header_claiming_billions_is_refused_without_allocating(data, ft) -> None:
    tracemalloc.start()
    try:
        e = _err(data, ft)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert (e.code, e.status) == ("too_many_points", 413)
    assert peak < 5 * 2**20, peak  # nothing proportional to the claimed count


def test_npz_member_claiming_billions() -> None:
    z = io.BytesIO()
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("points.npy", _npy_header_only((4_000_000_000, 3)) + b"\x00" * 4096)
    e = _err(z.getvalue(), "npz")
    assert (e.code, e.status) == ("too_many_points", 413)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite(cloud, bad) -> None:
    pts = cloud.copy()
    pts[17, 1] = bad
    for data, ft in [
        (_npy(pts), "npy"),
        (ply_bytes(pts), "ply"),
        ("".join(f"{a} {b} {c}\n" for a, b, c in pts).encode(), "xyz"),
        (_npz(points=pts), "npz"),
    ]:
        e = _err(data, ft)
        assert (e.code, e.status) == ("non_finite", 422), ft
    e = _err(b"1e999 0 0\n" + b"".join(f"{i} 0 0\n".encode() for i in range(200)), "xyz")  # overflow -> inf
    assert e.code == "non_finite"


def test_too_few_points(cloud) -> None:
    e = _err(b"1 2 3\n", "xyz")
    assert (e.code, e.status) == ("too_few_points", 422)
    e = _err(_npy(np.tile([[1.0, 2.0, 3.0]], (500, 1))), "npy")  # 500 copies of one point
    assert e.code == "too_few_points"
    e = _err(ply_bytes(np.vstack([cloud[:50]] * 10)), "ply")  # 500 rows, 50 distinct
    assert e.code == "too_few_points"
    assert load_scan_bytes(_npy(cloud[:50]), "npy", min_points=50).num_points == 50


def test_too_many_points_and_too_large(mesh, cloud) -> None:
    verts, faces = mesh
    for data, ft in [(_npy(cloud), "npy"), (ply_bytes(cloud), "ply"), (_obj_text(cloud, None), "obj"),
                     (_npz(points=cloud), "npz"), ("".join(f"{a} {b} {c}\n" for a, b, c in cloud).encode(), "xyz"),
                     (trimesh.Trimesh(verts, faces, process=False).export(file_type="stl"), "stl")]:
        e = _err(data, ft, max_points=150, min_points=10)
        assert (e.code, e.status) == ("too_many_points", 413), ft
        e = _err(data, ft, max_bytes=len(data) - 1)
        assert (e.code, e.status) == ("too_large", 413), ft
        assert load_scan_bytes(data, ft, max_bytes=len(data)).num_points >= 150


def test_npy_pickle_and_bad_arrays(cloud) -> None:
    class Boom:
        def __reduce__(self):  # would run at unpickling time
            return (os.system, ("echo pwned",))

    obj = np.empty(3, dtype=object)
    obj[:] = [Boom(), 1, 2]
    cases = {
        "object": _npy(obj, allow_pickle=True),
        "object-2d": _npy(np.array([[1, 2, 3]] * 200, dtype=object), allow_pickle=True),
        "raw-pickle": pickle.dumps(cloud),
        "two-columns": _npy(cloud[:, :2]),
        "one-d": _npy(cloud.ravel()),
        "bool": _npy(cloud > 0),
        "complex": _npy(cloud.astype(np.complex128)),
        "structured": _npy(np.zeros(200, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])),
        "truncated": _npy(cloud)[:-10],
    }
    for label, data in cases.items():
        e = _err(data, "npy")
        assert (e.code, e.status) == ("unparsable", 422), label


def test_npz_bad(cloud) -> None:
    cases = {
        "no-key": _npz(arr_0=cloud),
        "wrong-key": _npz(pts=cloud, faces=np.zeros((1, 3), dtype=np.int64)),
        "faces-float": _npz(points=cloud, faces=np.zeros((2, 3))),
        "faces-quads": _npz(points=cloud, faces=np.zeros((2, 4), dtype=np.int64)),
        "faces-out-of-range": _npz(points=cloud, faces=np.array([[0, 1, 300]])),
        "faces-negative": _npz(points=cloud, faces=np.array([[0, 1, -1]])),
        "points-object": _npz(points=np.array([[1, 2, 3]] * 200, dtype=object)),
        "npy-not-zip": _npy(cloud),
    }
    for label, data in cases.items():
        e = _err(data, "npz")
        assert (e.code, e.status) == ("unparsable", 422), (label, e.code)
    assert "points" in _err(_npz(arr_0=cloud), "npz").message


def test_faces_out_of_range(cloud) -> None:
    n = len(cloud)
    ascii_ply = _header("ascii", n, 2) + b"".join(f"{a} {b} {c}\n".encode() for a, b, c in cloud)
    for bad in (n, -1):
        data = ascii_ply + b"3 0 1 2\n" + f"3 0 1 {bad}\n".encode()
        assert _err(data, "ply").code == "unparsable"
    obj = "".join(f"v {a} {b} {c}\n" for a, b, c in cloud)
    for face in (f"f 1 2 {n + 1}\n", "f 0 1 2\n", f"f 1 2 -{n + 1}\n", "f 1 2\n", "f a b c\n"):
        assert _err((obj + face).encode(), "obj").code == "unparsable", face
    off = f"OFF\n{n} 1 0\n" + "".join(f"{a} {b} {c}\n" for a, b, c in cloud) + f"3 0 1 {n}\n"
    assert _err(off.encode(), "off").code == "unparsable"


def test_pts_count_mismatch_and_ragged(cloud) -> None:
    rows = "".join(f"{a} {b} {c}\n" for a, b, c in cloud)
    assert _err(f"{len(cloud) + 5}\n{rows}".encode(), "pts").code == "unparsable"
    assert _err((rows + "1 2\n").encode(), "xyz").code == "unparsable"
    assert _err(b"\xff\xfe" + rows.encode("utf-16-le"), "xyz").code == "unparsable"  # NUL bytes


def test_not_bytes() -> None:
    assert _err("1 2 3\n", "xyz").code == "unparsable"


def test_mutation_fuzz_never_escapes(mesh, cloud) -> None:
    """Random byte flips, insertions and truncations of valid files: a Scan or a ScanError, nothing else."""
    verts, faces = mesh
    rng = np.random.default_rng(RNG_SEED + 7)
    seeds = [(d, ft) for _, d, ft, _, _ in _cases(verts[:120], faces[faces.max(axis=1) < 120], cloud[:120])]
    for data, ft in seeds:
        for _ in range(12):
            b = bytearray(data)
            op = rng.integers(3)
            if op == 0:
                for i in rng.integers(0, len(b), size=rng.integers(1, 8)):
                    b[i] = int(rng.integers(256))
            elif op == 1:
                i = int(rng.integers(len(b)))
                b[i:i] = rng.bytes(int(rng.integers(1, 16)))
            else:
                del b[int(rng.integers(len(b))):]
            try:
                scan = load_scan_bytes(bytes(b), ft, min_points=10)
            except ScanError as e:
                assert e.code in {"unparsable", "empty", "non_finite", "too_few_points", "too_many_points",
                                  "too_large"} and e.status in (413, 422), (ft, e.code)
            else:
                assert scan.points.ndim == 2 and scan.points.shape[1] == 3 and np.isfinite(scan.points).all()
                if scan.faces is not None:
                    assert scan.faces.min() >= 0 and scan.faces.max() < len(scan.points)


# --------------------------------------------------------------------------------------------------
# normalisation

_AXES = {"+x": [1, 0, 0], "-x": [-1, 0, 0], "+y": [0, 1, 0], "-y": [0, -1, 0], "+z": [0, 0, 1], "-z": [0, 0, -1]}


@pytest.mark.parametrize("up", list(_AXES))
def test_parse_up_axis_is_proper_rotation_onto_y(up) -> None:
    r = parse_up_axis(up)
    assert r.shape == (3, 3)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_array_equal(r @ np.array(_AXES[up], float), [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(parse_up_axis(up.upper()), r)
    r[0, 0] = 42.0  # a copy: callers cannot corrupt the table
    assert parse_up_axis(up)[0, 0] != 42.0


@pytest.mark.parametrize("bad", ["y+", "up", "+w", "", "++y", "xy", None, 3, "+"])
def test_parse_up_axis_bad(bad) -> None:
    with pytest.raises(ScanError) as ei:
        parse_up_axis(bad)
    assert (ei.value.code, ei.value.status) == ("bad_option", 422)


def test_bare_axis_means_positive() -> None:
    np.testing.assert_array_equal(parse_up_axis("z"), parse_up_axis("+z"))
    np.testing.assert_array_equal(parse_up_axis(" -X "), parse_up_axis("-x"))


@pytest.mark.parametrize("bad", ["inch", "M2", "", None, 1.0, "km"])
def test_parse_units_bad(bad) -> None:
    with pytest.raises(ScanError) as ei:
        parse_units(bad)
    assert (ei.value.code, ei.value.status) == ("bad_option", 422)
    with pytest.raises(ScanError):
        normalize(np.zeros((5, 3)) + np.arange(5)[:, None], units=bad)


@pytest.mark.parametrize("units, per_m", [("m", 1.0), ("cm", 100.0), ("mm", 1000.0)])
@pytest.mark.parametrize("up", list(_AXES))
def test_normalize_round_trip_every_axis_and_unit(up, units, per_m) -> None:
    rng = np.random.default_rng(RNG_SEED + 3)
    # a body-like blob in metres, Y up, off-centre; then expressed in the scan's frame and units
    body_m = rng.uniform(-1, 1, size=(2000, 3)) * [0.25, 0.9, 0.15] + [3.0, 1.0, -2.0]
    r = parse_up_axis(up)
    scan = (body_m @ r) * per_m  # inverse rotation: scan frame has `up` as its up axis
    out, norm = normalize(scan, up=up, units=units)
    np.testing.assert_allclose(norm.invert(out), scan, atol=1e-9, rtol=0)
    np.testing.assert_allclose(norm.apply(scan), out, atol=1e-12)
    ext = out.max(axis=0) - out.min(axis=0)
    assert ext.max() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose((out.max(axis=0) + out.min(axis=0)) / 2, 0.0, atol=1e-12)
    assert int(np.argmax(ext)) == 1  # the body's height ends up along Y
    # the up direction in the scan's frame maps to +Y
    d = norm.apply(scan[:1] + np.array(_AXES[up], float) * per_m) - out[:1]
    np.testing.assert_allclose(d / np.linalg.norm(d), [[0.0, 1.0, 0.0]], atol=1e-12)
    # metric view for the body model: metres, Y up, the original body
    np.testing.assert_allclose(norm.to_metres_frame(scan), body_m, atol=1e-9)
    np.testing.assert_allclose(norm.normalized_to_metres(out), body_m, atol=1e-9)
    assert norm.scale == pytest.approx(1.0 / np.ptp(body_m, axis=0).max(), rel=1e-12)
    # serialisable, and the copy behaves identically
    again = Normalization.from_dict(json.loads(json.dumps(norm.to_dict())))
    np.testing.assert_allclose(again.invert(out), scan, atol=1e-9, rtol=0)
    assert norm.to_dict()["units"] == units and norm.to_dict()["up"] == up


@pytest.mark.parametrize("units, per_m", [("m", 1.0), ("cm", 100.0), ("mm", 1000.0)])
@pytest.mark.parametrize("height", [0.6, 1.05, 1.8, 2.4])  # a torso seen alone, a child, adults, a raised arm
def test_auto_units_read_the_unit_off_a_persons_size(units, per_m, height) -> None:
    rng = np.random.default_rng(RNG_SEED + 4)
    body_m = rng.uniform(-0.5, 0.5, size=(500, 3)) * [0.4 * height, height, 0.2] + [0.3, 0.9, -0.2]
    scan = (body_m @ parse_up_axis("+z")) * per_m
    out, norm = normalize(scan, up="z", units="auto")
    assert norm.units == units and norm.unit_scale == pytest.approx(1.0 / per_m)
    stated, _ = normalize(scan, up="z", units=units)
    np.testing.assert_array_equal(out, stated)
    np.testing.assert_allclose(norm.to_metres_frame(scan), body_m, atol=1e-9)


def test_auto_units_bands() -> None:
    from model.options import units_for_extent

    assert [units_for_extent(x) for x in (0.3, 2.9, 12.0, 20.0, 20.01, 180.0, 500.0, 500.1, 1800.0)] == \
        ["m", "m", "m", "m", "cm", "cm", "cm", "mm", "mm"]  # 12 m: a room round a person, in metres
    assert resolve_units(np.array([[0.0, 0, 0], [0, 1800.0, 0], [np.nan, 0, 0]]), " AUTO ") == "mm"
    assert resolve_units(np.zeros((3, 3)), "cm") == "cm"  # a stated unit stands
    with pytest.raises(ScanError) as ei:  # the points are checked before "auto" reads them
        normalize(np.zeros((4, 2)), units="auto")
    assert ei.value.code == "unparsable"


def test_normalize_refuses_degenerate() -> None:
    for pts, code in [(np.ones((10, 3)), "too_few_points"), (np.zeros((0, 3)), "empty"),
                      (np.array([[0, 0, 0], [1, np.nan, 0]]), "non_finite"), (np.zeros((4, 2)), "unparsable")]:
        with pytest.raises(ScanError) as ei:
            normalize(pts)
        assert ei.value.code == code


# --------------------------------------------------------------------------------------------------
# the numpy fast path for binary little-endian PLY (and the in-place submit-time check)


def _ply_custom(props: list[tuple[str, str]], rows: np.ndarray, *, faces: np.ndarray | None = None,
                face_types: tuple[str, str] = ("uchar", "int"), face_name: str = "vertex_indices",
                eol: str = "\n", comments: tuple[str, ...] = ()) -> bytes:
    """A binary little-endian PLY with the vertex properties given as (PLY type, name)."""
    codes = {t: scan_io._PLY_NUMPY_TYPES[t] for t, _ in props}
    lines = ["ply", "format binary_little_endian 1.0", *(f"comment {c}" for c in comments),
             f"element vertex {len(rows)}", *(f"property {t} {n}" for t, n in props)]
    if faces is not None:
        lines += [f"element face {len(faces)}", f"property list {face_types[0]} {face_types[1]} {face_name}"]
    lines.append("end_header")
    vdt = np.dtype([(n, "<" + codes[t]) for t, n in props])
    v = np.zeros(len(rows), dtype=vdt)
    for j, (_, n) in enumerate(props):
        v[n] = rows[:, j]
    body = v.tobytes()
    if faces is not None:
        c, i = (scan_io._PLY_NUMPY_TYPES[t] for t in face_types)
        f = np.zeros(len(faces), dtype=[("n", "<" + c), ("v", "<" + i, (3,))])
        f["n"], f["v"] = 3, faces
        body += f.tobytes()
    return (eol.join(lines) + eol).encode() + body


def _mutated(data: bytes, rng, op: str, byte=None, insert=None) -> bytes:
    """``data`` with a few bytes changed (``flip``; ``byte()`` picks each new value), something inserted
    (``insert()`` picks it) or the end cut off."""
    b = bytearray(data)
    if op == "flip":
        for i in rng.integers(0, len(b), size=rng.integers(1, 8)):
            b[i] = int(byte() if byte else rng.integers(256))
    elif op == "insert":
        i = int(rng.integers(len(b)))
        b[i:i] = insert() if insert else rng.bytes(int(rng.integers(1, 16)))
    else:
        del b[int(rng.integers(len(b))):]
    return bytes(b)


def _fast_taken(data: bytes) -> bool:
    return scan_io._fast_ply_layout(data, scan_io._ply_header(data)) is not None


def _slow(data: bytes, monkeypatch, **caps):
    with monkeypatch.context() as m:
        m.setattr(scan_io, "FAST_PLY", False)
        return _outcome(lambda: load_scan_bytes(data, "ply", **caps))


def _outcome(fn):
    """A scan's arrays, or the refusal's (code, status, message): what two paths must agree on."""
    try:
        s = fn()
    except ScanError as e:
        return ("error", e.code, e.status, e.message)
    return ("scan", s.points, s.faces, s.normals)


def _same(a, b) -> bool:
    if a[0] != b[0]:
        return False
    if a[0] == "error":
        return a == b
    return all((x is None and y is None) or (x is not None and y is not None and x.dtype == y.dtype
                                              and np.array_equal(x, y)) for x, y in zip(a[1:], b[1:]))


def _check_file(tmp_path: Path, data: bytes, **caps):
    p = tmp_path / "upload.ply"
    p.write_bytes(data)
    try:
        info = scan_io.check_scan_file(p, "ply", **caps)
    except ScanError as e:
        return ("error", e.code, e.status, e.message)
    return ("info", info.num_points, info.num_faces)


def _fast_files(mesh, cloud):
    verts, faces = mesh
    normals = cloud / np.linalg.norm(cloud, axis=1, keepdims=True)
    rgb = np.random.default_rng(RNG_SEED + 3).integers(0, 256, size=(len(cloud), 3))
    f3 = [("float", "x"), ("float", "y"), ("float", "z")]
    return {
        "trimesh-export-mesh": ply_bytes(verts, faces),
        "trimesh-export-cloud": ply_bytes(cloud),
        "double-normals": _ply_double_with_normals(cloud, normals),
        "float-rgb-after": _ply_custom(f3 + [("uchar", "red"), ("uchar", "green"), ("uchar", "blue")],
                                       np.hstack([cloud, rgb])),
        "interleaved-x-red-y-z": _ply_custom([("float", "x"), ("uchar", "red"), ("float", "y"), ("float", "z")],
                                             np.hstack([cloud[:, :1], rgb[:, :1], cloud[:, 1:]])),
        "order-z-y-x": _ply_custom([("float", "z"), ("float", "y"), ("float", "x")], cloud[:, ::-1]),
        "mixed-types": _ply_custom([("double", "x"), ("float", "y"), ("int", "z")],
                                   np.hstack([cloud[:, :2], np.round(cloud[:, 2:] * 1000)])),
        "mesh-uint-ushort-faces": _ply_custom(f3, verts, faces=faces, face_types=("uint", "ushort"),
                                              face_name="vertex_index"),
        "mesh-crlf-comments": _ply_custom(f3, verts, faces=faces, eol="\r\n",
                                          comments=("made by a scanner", "TextureFile /etc/hostname")),
        "zero-faces": _ply_custom(f3, cloud, faces=np.zeros((0, 3), int)),
        "cloud-with-uv": _ply_custom(f3 + [("float", "u"), ("float", "v")], np.hstack([cloud, cloud[:, :2]])),
        "negative-zero-and-duplicates": _ply_custom(f3, np.vstack([cloud[:150], -0.0 * cloud[:50]])),
    }


def test_fast_ply_equals_trimesh_path(mesh, cloud, monkeypatch, tmp_path) -> None:
    """Every file the fast path takes gives exactly the arrays (values and dtypes) the trimesh path gives,
    and check_scan_file counts what load_scan loads."""
    for name, data in _fast_files(mesh, cloud).items():
        assert _fast_taken(data), name
        fast, slow = _outcome(lambda: load_scan_bytes(data, "ply")), _slow(data, monkeypatch)
        assert fast[0] == "scan" and _same(fast, slow), name
        assert _check_file(tmp_path, data) == ("info", len(fast[1]), 0 if fast[2] is None else len(fast[2])), name
        p = tmp_path / "scan.ply"
        p.write_bytes(data)
        assert _same(_outcome(lambda: load_scan(p)), slow), name
    verts, faces = mesh
    s = load_scan_bytes(ply_bytes(verts, faces), "ply")
    np.testing.assert_allclose(s.points, verts, atol=1e-6)  # float32 on disk, order kept
    np.testing.assert_array_equal(s.faces, faces)


def test_fast_path_declines_what_it_does_not_read_like_trimesh(mesh, cloud) -> None:
    """ASCII, big-endian, quads, extra elements, odd headers, wrong sizes: left to trimesh."""
    verts, faces = mesh
    f3 = [("float", "x"), ("float", "y"), ("float", "z")]
    good = _ply_custom(f3, verts, faces=faces)
    body = good.index(b"end_header\n") + len(b"end_header\n")
    declined = {
        "ascii": trimesh.Trimesh(verts, faces, process=False).export(file_type="ply", encoding="ascii"),
        "big-endian": good.replace(b"binary_little_endian", b"binary_big_endian", 1),
        "comment-before-format": good.replace(b"ply\n", b"ply\ncomment first\n", 1),
        "blank-header-line": good.replace(b"element face", b"\nelement face", 1),
        "end_header-inside-a-word": good.replace(b"end_header\n", b"comment xend_headerx\nend_header\n", 1),
        "float-face-indices": _ply_custom(f3, verts, faces=faces, face_types=("uchar", "float")),
        "quads": good[:body + 12 * len(verts)] + b"\x04" + good[body + 12 * len(verts) + 1:],  # first row: 4
        "other-list-name": _ply_custom(f3, verts, faces=faces, face_name="indices"),
        "extra-element": good[:body].replace(b"end_header", b"element edge 0\nproperty int vertex1\nend_header")
        + good[body:],
        "duplicate-property": _ply_custom(f3 + [("float", "red")], np.hstack([verts, verts[:, :1]]))
        .replace(b"property float red", b"property float x", 1),
        "list-in-vertex": good.replace(b"property float z", b"property float z\nproperty list uchar int n", 1),
        "format-line-with-more": good.replace(b"little_endian 1.0", b"little_endian 1.0 ascii", 1),
        "texcoords-with-faces": _ply_custom(f3 + [("float", "s"), ("float", "t")], np.hstack([verts, verts[:, :2]]),
                                            faces=faces),
        "trailing-junk": good + b"\x00" * 7,
        "truncated": good[:-5],
    }
    for name, data in declined.items():
        try:
            parsed = scan_io._ply_header(data)
        except ScanError:
            continue
        assert scan_io._fast_ply_layout(data, parsed) is None, name


def test_fast_path_refusals_match_trimesh_path(mesh, cloud, monkeypatch, tmp_path) -> None:
    """Truncated, oversized, NaN, too few, out-of-range faces: the same code, status and message from
    the fast path, the trimesh path and the in-place check."""
    verts, faces = mesh
    f3 = [("float", "x"), ("float", "y"), ("float", "z")]
    mesh_ply = _ply_custom(f3, verts, faces=faces)
    cloud_ply = ply_bytes(cloud)
    body = mesh_ply.index(b"end_header\n") + len(b"end_header\n")
    nan = cloud.copy()
    nan[[3, 50, 51]] = [np.nan, np.inf, -np.inf]
    bad_faces = faces.copy()
    bad_faces[7, 1] = len(verts)
    cases = {
        **{f"truncated-at-{c}": (mesh_ply[:c], {}) for c in (body, body + 12 * 50, len(mesh_ply) - 1)},
        "trailing-junk": (mesh_ply + b"\x00" * 7, {}),
        "too-many-points": (cloud_ply, {"max_points": 299}),
        "too-many-faces": (mesh_ply, {"max_points": 70}),
        "too-large": (cloud_ply, {"max_bytes": len(cloud_ply) - 1}),
        "billions-declared": (_header("binary_little_endian", 4_000_000_000) + b"\x00" * 24, {}),
        "non-finite": (ply_bytes(nan), {}),
        "too-few-distinct": (ply_bytes(np.vstack([cloud[:50]] * 10)), {}),
        "too-few-with-negative-zero": (_ply_custom(f3, np.vstack([cloud[:60], -0.0 * cloud[:60]])),
                                       {"min_points": 110}),
        "faces-out-of-range": (_ply_custom(f3, verts, faces=bad_faces), {}),
        "empty-vertex-element": (_header("binary_little_endian", 0), {}),
        "not-a-ply": (b"   \n\t", {}),
        "no-xyz": (_ply_custom([("float", "x"), ("float", "y")], cloud[:, :2]), {}),
    }
    for name, (data, caps) in cases.items():
        fast = _outcome(lambda: load_scan_bytes(data, "ply", **caps))
        slow = _slow(data, monkeypatch, **caps)
        assert fast[0] == "error" and fast == slow, (name, fast, slow)
        checked = _check_file(tmp_path, data, **caps)
        assert checked == _outcome(lambda: load_scan(tmp_path / "upload.ply", **caps)), name
        if name != "too-large":  # a file's size is refused before reading, with its own wording
            assert checked == fast, name
    # the NaN count in the message is computed on the file's own float32 numbers
    assert _outcome(lambda: load_scan_bytes(ply_bytes(nan), "ply"))[3].startswith("3 of 300 points")


def test_fast_path_mutation_fuzz_agrees_with_trimesh(mesh, cloud, monkeypatch, tmp_path) -> None:
    """Random byte flips, insertions and cuts of binary PLYs: all three readers reach the same verdict."""
    verts, faces = mesh
    rng = np.random.default_rng(RNG_SEED + 11)
    seeds = [ply_bytes(verts, faces), ply_bytes(cloud),
             _ply_custom([("float", "x"), ("uchar", "red"), ("float", "y"), ("float", "z")],
                         np.hstack([cloud[:, :1], np.zeros((300, 1)), cloud[:, 1:]]))]
    taken = 0
    for data in seeds:
        for _ in range(60):
            op = rng.integers(4)
            if op == 1:  # the body only, where the fast path does its own reading
                b = bytearray(data)
                i = int(rng.integers(len(b) - 12 * 100, len(b)))
                b[i:i + 4] = np.array([rng.choice([np.nan, np.inf, 1e30, -0.0])], "<f4").tobytes()
                mutated = bytes(b)
            else:
                mutated = _mutated(data, rng, ("flip", None, "insert", "cut")[op])
            fast = _outcome(lambda: load_scan_bytes(mutated, "ply", min_points=10))
            slow = _slow(mutated, monkeypatch, min_points=10)
            assert _same(fast, slow), (fast[:2], slow[:2])
            checked = _check_file(tmp_path, mutated, min_points=10)
            if fast[0] == "error":
                assert checked == fast
            else:
                assert checked == ("info", len(fast[1]), 0 if fast[2] is None else len(fast[2]))
            try:
                taken += _fast_taken(mutated)
            except ScanError:
                pass
    assert taken > 40  # the fuzz did exercise the fast path, not only the fallback


def test_check_scan_file_other_types_and_fast_path_off(mesh, cloud, monkeypatch, tmp_path) -> None:
    verts, faces = mesh
    for label, data, ft, ev, ef in _cases(verts, faces, cloud):
        p = tmp_path / f"scan.{ft}"
        p.write_bytes(data)
        info = scan_io.check_scan_file(p)
        assert (info.file_type, info.num_points, info.num_faces) == (ft, len(ev), 0 if ef is None else len(ef)), label
    p = tmp_path / "big.ply"
    p.write_bytes(ply_bytes(cloud))
    with pytest.raises(ScanError) as ei:
        scan_io.check_scan_file(p, max_bytes=100)
    assert (ei.value.code, ei.value.status) == ("too_large", 413)
    monkeypatch.setattr(scan_io, "FAST_PLY", False)  # NFICP_SCAN_FAST_PATH=0: the full parse, same answer
    assert scan_io.check_scan_file(p).num_points == 300


def test_fast_path_flag_from_environment() -> None:
    assert [scan_io._env_flag(v) for v in (None, "", "1", "yes", "0", "off", " False ", "no")] == [
        True, True, True, True, False, False, False, False]
    code = "import model.scan_io as s; print(s.FAST_PLY)"
    env = {**os.environ, "NFICP_SCAN_FAST_PATH": "0"}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "False", out.stderr


def test_enough_distinct_is_exact() -> None:
    """Against np.unique(axis=0) on many duplicates, few values per column, -0.0, any dtype."""
    rng = np.random.default_rng(RNG_SEED + 5)
    for trial in range(300):
        n = int(rng.integers(1, 3000))
        per = int(rng.integers(1, 8))
        vals = rng.normal(size=(per, 3))
        pts = np.stack([vals[rng.integers(0, per, n), c] for c in range(3)], axis=1)
        if trial % 3 == 0:
            pts[rng.random(n) < 0.3] *= -0.0
        if trial % 4 == 0:
            pts = np.vstack([pts, rng.normal(size=(int(rng.integers(0, 200)), 3))])
            pts = pts[rng.permutation(len(pts))]
        dt = (np.float64, np.float32, np.int32)[trial % 3]
        pts = (pts * 5).astype(dt) if dt is np.int32 else pts.astype(dt)
        distinct = len(np.unique(pts, axis=0))
        for k in (1, 2, distinct, distinct + 1, 100):
            assert scan_io._enough_distinct(pts, k) == (distinct >= k), (trial, k, distinct)


def test_enough_distinct_hostile_copies_are_cheap() -> None:
    """Two million copies of 99 points: decided exactly without sorting whole rows (was seconds)."""
    import time

    rng = np.random.default_rng(RNG_SEED + 6)
    pts = rng.normal(size=(99, 3)).astype(np.float32)[np.sort(rng.integers(0, 99, 2_000_000))]
    t0 = time.perf_counter()
    assert not scan_io._enough_distinct(pts, 100)
    assert scan_io._enough_distinct(pts, 99)
    assert time.perf_counter() - t0 < 5.0  # generous for a loaded CI machine; ~0.6 s here


# --------------------------------------------------------------------------------------------------
# every PLY layout and STL: our bounded readers give trimesh's arrays on the files trimesh reads, refuse
# hostile ones fast, and check_scan_file (the API) reaches load_scan's (the worker's) verdict


def _ply_file(fmt: str, props: list[tuple[str, str]], rows: np.ndarray, polys=None, index_type=("uchar", "int"),
              before: tuple[str, int] | None = None, after: tuple[str, int] | None = None) -> bytes:
    """A PLY of ``fmt`` (ascii, binary_little_endian, binary_big_endian): vertex ``props`` with ``rows``,
    optional ``polys`` (lists of corners, ragged allowed in ASCII), and an extra element of ``n`` rows
    (one int and one list of 2 ints) ``before`` the vertices or ``after`` the faces."""
    codes = scan_io._PLY_NUMPY_TYPES
    extra = "property int a\nproperty list uchar int pair\n"
    head = ["ply", f"format {fmt} 1.0"]
    if before:
        head += [f"element {before[0]} {before[1]}", extra.strip()]
    head += [f"element vertex {len(rows)}", *(f"property {t} {n}" for t, n in props)]
    if polys is not None:
        head += [f"element face {len(polys)}", f"property list {index_type[0]} {index_type[1]} vertex_indices"]
    if after:
        head += [f"element {after[0]} {after[1]}", extra.strip()]
    out = ("\n".join(head + ["end_header"]) + "\n").encode()
    if fmt == "ascii":
        def extra_rows(n):
            return "".join(f"{i} 2 {i} {i + 1}\n" for i in range(n))
        body = extra_rows(before[1]) if before else ""
        body += "".join(" ".join(repr(float(x)) if codes[t][0] == "f" else str(int(x)) for (t, _), x in zip(props, r))
                        + "\n" for r in rows)
        if polys is not None:
            body += "".join(f"{len(p)} " + " ".join(str(int(i)) for i in p) + "\n" for p in polys)
        body += extra_rows(after[1]) if after else ""
        return out + body.encode()
    e = "<" if fmt == "binary_little_endian" else ">"
    xdt = np.dtype([("a", e + "i4"), ("n", "u1"), ("pair", e + "i4", (2,))])

    def extra_block(n):
        x = np.zeros(n, dtype=xdt)
        x["a"], x["n"], x["pair"] = np.arange(n), 2, np.stack([np.arange(n), np.arange(n) + 1], 1)
        return x.tobytes()

    vdt = np.dtype([(n, e + codes[t]) for t, n in props])
    v = np.zeros(len(rows), dtype=vdt)
    for j, (_, n) in enumerate(props):
        v[n] = rows[:, j]
    body = (extra_block(before[1]) if before else b"") + v.tobytes()
    if polys is not None:
        p = np.asarray(polys)
        fdt = np.dtype([("n", e + codes[index_type[0]]), ("v", e + codes[index_type[1]], (p.shape[1],))])
        f = np.zeros(len(p), dtype=fdt)
        f["n"], f["v"] = p.shape[1], p
        body += f.tobytes()
    return out + body + (extra_block(after[1]) if after else b"")


def _trimesh_ply(data: bytes) -> dict:
    from trimesh.exchange.ply import load_ply

    return load_ply(io.BytesIO(data), fix_texture=False, skip_materials=True)


def _tri_set(faces: np.ndarray) -> set:
    return {frozenset(map(int, f)) for f in faces}


def _check_any(tmp_path: Path, data: bytes, ft: str, **caps):
    p = tmp_path / f"upload.{ft}"
    p.write_bytes(data)
    try:
        info = scan_io.check_scan_file(p, ft, **caps)
    except ScanError as e:
        return ("error", e.code, e.status, e.message)
    return ("info", info.num_points, info.num_faces)


def _load_verdict(data: bytes, ft: str, **caps):
    try:
        s = load_scan_bytes(data, ft, **caps)
    except ScanError as e:
        return ("error", e.code, e.status, e.message)
    return ("info", s.num_points, s.num_faces)


PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


@pytest.mark.parametrize("fmt", PLY_FORMATS)
def test_every_ply_layout_reads_as_trimesh_does(fmt, mesh, cloud, tmp_path) -> None:
    """Big-endian and ASCII meshes, normals, colours, extra elements with lists before and after, uint16
    indices: the points, faces and normals trimesh reads (and check_scan_file counts what load_scan loads)."""
    verts, faces = mesh
    normals = cloud / np.linalg.norm(cloud, axis=1, keepdims=True)
    rgb = np.random.default_rng(RNG_SEED + 9).integers(0, 256, size=(len(cloud), 3))
    f3 = [("float", "x"), ("float", "y"), ("float", "z")]
    files = {
        "mesh": _ply_file(fmt, f3, verts, faces),
        "mesh-ushort-uint": _ply_file(fmt, f3, verts, faces, index_type=("ushort", "uint")),
        "cloud-normals-rgb": _ply_file(fmt, [("double", "x"), ("double", "y"), ("double", "z"), ("float", "nx"),
                                             ("float", "ny"), ("float", "nz"), ("uchar", "red"),
                                             ("uchar", "green"), ("uchar", "blue")],
                                       np.hstack([cloud, normals, rgb])),
        "mesh-extra-elements": _ply_file(fmt, f3 + [("uchar", "red")], np.hstack([verts, verts[:, :1] * 0 + 7]),
                                         faces, before=("junk", 5), after=("tail", 9)),
    }
    for name, data in files.items():
        ours, ref = load_scan_bytes(data, "ply"), _trimesh_ply(data)
        np.testing.assert_array_equal(ours.points, np.asarray(ref["vertices"], dtype=np.float64), err_msg=name)
        if "faces" in ref:
            np.testing.assert_array_equal(ours.faces, ref["faces"], err_msg=name)
        else:
            assert ours.faces is None, name
        if "vertex_normals" in ref:
            np.testing.assert_array_equal(ours.normals, np.asarray(ref["vertex_normals"], dtype=np.float64))
        assert _check_any(tmp_path, data, "ply") == ("info", ours.num_points, ours.num_faces), name
    np.testing.assert_allclose(load_scan_bytes(files["mesh"], "ply").points, verts, atol=1e-6)  # order kept


@pytest.mark.parametrize("fmt", PLY_FORMATS)
def test_ply_polygons_become_the_triangles_trimesh_makes(fmt, mesh, tmp_path) -> None:
    """Quads (and, in ASCII, triangles, quads and pentagons mixed): fanned polygon by polygon, the same
    triangles as trimesh's triangulation (all-quad files trimesh left as quads, which were refused)."""
    from trimesh.geometry import triangulate_quads

    verts, _ = mesh
    rng = np.random.default_rng(RNG_SEED + 10)
    quads = [list(rng.choice(len(verts), 4, replace=False)) for _ in range(50)]
    polys = quads if fmt != "ascii" else [q[:3] if i % 3 == 0 else q + ([int(q[0]) ^ 1] if i % 3 == 2 else [])
                                          for i, q in enumerate(quads)]
    data = _ply_file(fmt, [("float", "x"), ("float", "y"), ("float", "z")], verts, polys)
    s = load_scan_bytes(data, "ply")
    assert _tri_set(s.faces) == _tri_set(triangulate_quads([np.asarray(p) for p in polys]))
    assert len(s.faces) == sum(len(p) - 2 for p in polys)
    np.testing.assert_array_equal(s.faces[:2], [[polys[0][0], polys[0][1], polys[0][2]],
                                                [polys[1][0], polys[1][1], polys[1][2]]][:2 if fmt == "ascii" else 1]
                                  + ([] if fmt == "ascii" else [[polys[0][0], polys[0][2], polys[0][3]]]))
    assert _check_any(tmp_path, data, "ply") == ("info", len(verts), len(s.faces))


def test_stl_reads_as_trimesh_does_and_more(mesh, tmp_path) -> None:
    """Binary and ASCII STL: trimesh's corners in order; ASCII with several solids in a row too."""
    from trimesh.exchange.stl import load_stl

    verts, faces = mesh
    tm = trimesh.Trimesh(verts, faces, process=False)
    for data in (tm.export(file_type="stl"), tm.export(file_type="stl_ascii").encode()):
        s, ref = load_scan_bytes(data, "stl"), load_stl(io.BytesIO(data))
        np.testing.assert_array_equal(s.points, np.asarray(ref["vertices"], dtype=np.float64))
        np.testing.assert_array_equal(s.faces, ref["faces"])
        assert _check_any(tmp_path, data, "stl") == ("info", 3 * len(faces), len(faces))
    one = tm.export(file_type="stl_ascii").encode()
    two = load_scan_bytes(one + b"\n" + one.replace(b"solid", b"SOLID"), "stl")
    np.testing.assert_array_equal(two.points, np.vstack([verts[faces].reshape(-1, 3)] * 2))
    assert _check_any(tmp_path, one + one, "stl") == ("info", 6 * len(faces), 2 * len(faces))


def _be_cloud(n: int) -> bytes:
    return _header("binary_big_endian", n) + np.random.default_rng(3).normal(size=(n, 3)).astype(">f4").tobytes()


@pytest.mark.parametrize("label,data,ft,code,words", [
    ("be-10-vertices-then-junk", _be_cloud(10)[:-0 or None] + b"\x01" * 5_000_000, "ply", "unparsable",
     "bytes after the elements"),
    ("be-truncated", _be_cloud(500)[:-5], "ply", "unparsable", "truncated"),
    ("binary-list-lengths-differ", _header("binary_big_endian", 200, 2) + _be_cloud(200)[len(_header(
        "binary_big_endian", 200)):] + b"\x03" + b"\0" * 12 + b"\x02" + b"\0" * 12, "ply", "unparsable",
     "differ in length"),
    ("binary-list-of-billions", _header("binary_little_endian", 200).replace(
        b"end_header", b"element junk 1\nproperty list uint int v\nend_header") + b"\0" * 2400
     + np.uint32(4_000_000_000).tobytes(), "ply", "unparsable", "declares 4000000000 items"),
    ("element-twice", _header("ascii", 1).replace(b"end_header", b"element vertex 1\nend_header"), "ply",
     "unparsable", "declared twice"),
    ("ascii-face-out-of-range", _header("ascii", 120, 1) + b"".join(f"{i} {i % 7} 1\n".encode() for i in range(120))
     + b"3 0 1 120\n", "ply", "unparsable", "outside 0..119"),
    ("ascii-face-not-an-integer", _header("ascii", 120, 1) + b"".join(f"{i} {i % 7} 1\n".encode() for i in range(120))
     + b"3 0 1 2.5\n", "ply", "unparsable", "not an integer"),
    ("ascii-face-of-two", _header("ascii", 120, 1) + b"".join(f"{i} {i % 7} 1\n".encode() for i in range(120))
     + b"2 0 1\n", "ply", "unparsable", "2 corners"),
    ("ascii-row-too-short", _header("ascii", 120) + b"".join(f"{i} {i % 7} 1\n".encode() for i in range(119))
     + b"1 2\n", "ply", "unparsable", "too few numbers"),
    ("ascii-row-too-long", _header("ascii", 120) + b"".join(f"{i} {i % 7} 1\n".encode() for i in range(119))
     + b"1 2 3 4\n", "ply", "unparsable", "does not match"),
    ("ascii-faces-then-junk", _header("ascii", 120, 1) + b"".join(f"{i} {i % 7} 1\n".encode() for i in range(120))
     + b"3 0 1 2\n" + b"junk\n" * 100_000, "ply", "unparsable", "after the rows"),
    ("stl-unknown-line", b"solid a\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nrm -rf\n", "stl", "unparsable",
     "line 5"),
    ("stl-no-endsolid", b"solid a\nfacet normal 0 0 1\nouter loop\n" + b"vertex 0 0 0\n" * 300, "stl", "unparsable",
     "endsolid"),
    ("stl-not-three-a-facet", b"solid a\n" + b"vertex 0 0 0\n" * 301 + b"endsolid a\n", "stl", "unparsable",
     "not three a facet"),
    ("stl-binary-bad-length", b"\0" * 80 + np.uint32(1000).tobytes() + b"\0" * 49_999, "stl", "unparsable",
     "neither binary"),
    ("stl-binary-too-many", b"\0" * 80 + np.uint32(1000).tobytes() + b"\0" * 50_000, "stl", "too_many_points",
     "3000 points"),
])
def test_hostile_ply_and_stl_are_refused_fast_and_alike(label, data, ft, code, words, tmp_path) -> None:
    import time

    caps = {"max_points": 2000} if label == "stl-binary-too-many" else {}
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        e = _err(data, ft, **caps)
        dt = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert (e.code, e.status) == (code, 413 if code == "too_many_points" else 422), (label, e.code, e.message)
    assert words in e.message, (label, e.message)
    assert dt < 2.0, (label, dt)
    assert peak < 2_000_000 + len(data) // 4, (label, peak)  # no copy of the upload, let alone arrays per line
    assert _check_any(tmp_path, data, ft, **caps) == ("error", e.code, e.status, e.message), label


def test_ascii_ply_with_many_faces_costs_about_its_size(tmp_path) -> None:
    """100 vertices and 600,000 triangles in ASCII (4.8 MB): trimesh's reader made an array per line
    (~60x the upload, ~300 MB); ours reads windows of text with numpy: the result's own arrays (twice, while
    the windows' pieces are joined) and no more."""
    data = (_header("ascii", 100, 600_000) + b"".join(f"{i} {i % 7} {i % 3}\n".encode() for i in range(100))
            + b"3 0 1 2\n" * 600_000)
    tracemalloc.start()
    try:
        s = load_scan_bytes(data, "ply")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert (s.num_points, s.num_faces) == (100, 600_000)
    result = s.points.nbytes + s.faces.nbytes  # 14.4 MB of int64 triangles
    assert peak < 2 * result + len(data) + 2_000_000, (peak, result)
    assert _check_any(tmp_path, data, "ply") == ("info", 100, 600_000)


@pytest.mark.parametrize("fmt", ["binary_big_endian", "ascii", "stl-binary", "stl-ascii"])
def test_mutated_ply_and_stl_checked_as_loaded(fmt, mesh, cloud, tmp_path) -> None:
    """Random byte flips, insertions and cuts: check_scan_file (the API's check) reaches exactly the
    verdict of load_scan_bytes (the worker's load), code and message included."""
    verts, faces = mesh
    tm = trimesh.Trimesh(verts, faces, process=False)
    ft = "stl" if fmt.startswith("stl") else "ply"
    seeds = {"binary_big_endian": [_ply_file(fmt, [("float", "x"), ("float", "y"), ("float", "z")], verts, faces),
                                   _be_cloud(300)],
             "ascii": [_ply_file(fmt, [("float", "x"), ("float", "y"), ("float", "z")], verts, faces),
                       tm.export(file_type="ply", encoding="ascii")],
             "stl-binary": [tm.export(file_type="stl")],
             "stl-ascii": [tm.export(file_type="stl_ascii").encode()]}[fmt]
    rng = np.random.default_rng(RNG_SEED + 12)
    verdicts = set()
    for data in seeds:
        for _ in range(60):
            mutated = _mutated(data, rng, ("flip", "insert", "cut")[rng.integers(3)],
                               byte=lambda: rng.choice([rng.integers(256), ord(" "), ord("\n"), ord("9"), ord("-")]),
                               insert=lambda: rng.choice([rng.bytes(int(rng.integers(1, 16))), b"\n", b" 7",
                                                          b"3 1 2 3\n"]))
            loaded = _load_verdict(mutated, ft, min_points=10)
            assert _check_any(tmp_path, mutated, ft, min_points=10) == loaded, loaded
            verdicts.add(loaded[1] if loaded[0] == "error" else "ok")
    assert "ok" in verdicts and len(verdicts) >= 2, verdicts  # the fuzz reached both kinds of verdict
