"""Fuzz benchmark of upload validation: peak memory and time of each hostile (and a few honest) uploads.

Each case is written to a file and checked by ``model.scan_io.check_scan_file`` (what the API runs before
answering 202) in a fresh subprocess, whose peak resident memory is reset after its imports
(``/proc/self/clear_refs``) and read after the check (``VmHWM``): the extra peak is what that upload cost.
The bound the service keeps: extra peak <= 3 x the upload's size + 16 MB, and a verdict in seconds.

    .venv/bin/python scripts/fuzz_uploads.py                 # the table (markdown), ~6 MB uploads
    .venv/bin/python scripts/fuzz_uploads.py --mb 2 --json   # smaller, machine-readable
    .venv/bin/python scripts/fuzz_uploads.py --api http://127.0.0.1:8000 --pid <API pid>
        # the same uploads against a live `nficp serve`: the API process's peak RSS growth per upload,
        # and /healthz answering meanwhile

Exit status 1 when a case goes past the bound (the tests run a small version of this).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BOUND_FACTOR, BOUND_CONST_MB = 3.0, 16.0


def _ply_head(fmt: str, n: int, extra: str = "") -> bytes:
    return (f"ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
            f"property float z\n{extra}end_header\n").encode()


def _points(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 3)).astype(np.float32)


def _npz(members: dict[str, np.ndarray] | list[tuple[str, bytes]], compress: bool = True) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as zf:
        items = members.items() if isinstance(members, dict) else members
        for name, arr in items:
            if isinstance(arr, bytes):
                zf.writestr(name, arr)
            else:
                with zf.open(name + ".npy", "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, arr, allow_pickle=False)
    return buf.getvalue()


def _npy_header(descr: str, shape: tuple) -> bytes:
    d = repr({"descr": descr, "fortran_order": False, "shape": shape}).encode()
    pad = 64 - (10 + len(d) + 1) % 64
    head = d + b" " * pad + b"\n"
    return b"\x93NUMPY\x01\x00" + len(head).to_bytes(2, "little") + head


def _mesh(n_faces: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A strip of triangles (n_faces + 2 vertices)."""
    v = _points(n_faces + 2, seed)
    f = np.stack([np.arange(n_faces), np.arange(n_faces) + 1, np.arange(n_faces) + 2], axis=1)
    return v, f


def _ply_mesh_binary(endian: str, size: int) -> bytes:
    n = size // 25  # 12 bytes a vertex + 13 a triangle
    v, f = _mesh(n)
    rows = np.zeros(n, dtype=[("n", "u1"), ("v", endian + "i4", (3,))])
    rows["n"], rows["v"] = 3, f
    head = _ply_head("binary_" + ("big" if endian == ">" else "little") + "_endian", len(v),
                     f"element face {n}\nproperty list uchar int vertex_indices\n")
    return head + v.astype(endian + "f4").tobytes() + rows.tobytes()


def _ply_mesh_ascii(size: int, mixed: bool = False) -> bytes:
    n = size // 45
    v, f = _mesh(n)
    rows = [f"3 {a} {b} {c}" if not mixed or i % 2 else f"4 {a} {b} {c} {a}" for i, (a, b, c) in enumerate(f)]
    return (_ply_head("ascii", len(v), f"element face {n}\nproperty list uchar int vertex_indices\n")
            + "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in v).encode() + ("\n".join(rows) + "\n").encode())


def _stl_binary(n: int) -> bytes:
    rows = np.zeros(n, dtype=[("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rows["v"] = _points(3 * n).reshape(n, 3, 3)
    return b"solid binary".ljust(80, b" ") + np.uint32(n).tobytes() + rows.tobytes()


def _stl_ascii(n: int) -> bytes:
    tri = _points(3 * n).reshape(n, 3, 3)
    facets = "".join("facet normal 0 0 1\n outer loop\n" + "".join(f"  vertex {x:.6f} {y:.6f} {z:.6f}\n"
                                                                      for x, y, z in t)
                     + " endloop\nendfacet\n" for t in tri)
    return ("solid honest\n" + facets + "endsolid honest\n").encode()


def cases(mb: float) -> dict[str, tuple[str, Callable[[], bytes]]]:
    """name -> (file type, bytes maker); sizes scale with ``mb``."""
    size = int(mb * 1_000_000)
    lines = size // 2
    rows = size // 30
    return {
        # the case: a header declaring 120 vertices, then millions of junk lines
        "ply_ascii_120v_junk_lines": ("ply", lambda: _ply_head("ascii", 120)
                                      + b"".join(f"{i} 0 0\n".encode() for i in range(120)) + b"0\n" * lines),
        "ply_ascii_honest": ("ply", lambda: _ply_head("ascii", rows) + "".join(
            f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in _points(rows)).encode()),
        "ply_binary_honest": ("ply", lambda: _ply_head("binary_little_endian", size // 12)
                              + _points(size // 12).tobytes()),
        "ply_binary_extra_element": ("ply", lambda: (
            "ply\nformat binary_little_endian 1.0\nelement vertex 200\nproperty float x\nproperty float y\n"
            f"property float z\nelement junk {size // 4}\nproperty float v\nend_header\n").encode()
            + _points(200).tobytes() + b"\0" * (size // 4 * 4)),
        "xyz_short_rows": ("xyz", lambda: b"1 2 3\n" * (size // 6)),
        "xyz_comment_lines": ("xyz", lambda: b"#\n" * lines),
        "xyz_blank_lines": ("xyz", lambda: b"1 2 3\n" * 10 + b" \n" * lines),
        "xyz_honest": ("xyz", lambda: "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in _points(rows)).encode()),
        "txt_one_long_line": ("txt", lambda: b"1 " * (size // 2)),
        "obj_v_lines": ("obj", lambda: b"v 0 0 0\n" * (size // 8)),
        "obj_huge_polygon": ("obj", lambda: b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf " + b"1 2 3 " * (size // 6) + b"\n"),
        "obj_comment_lines": ("obj", lambda: b"v 0 0 0\n" + b"#\n" * lines),
        "off_120v_junk_lines": ("off", lambda: b"OFF\n120 0 0\n" + b"".join(
            f"{i} 0 0\n".encode() for i in range(120)) + b"x\n" * lines),
        "npz_float128_points": ("npz", lambda: _npz({"points": np.zeros((min(2_000_000, size), 3),
                                                                         dtype=np.longdouble)})),
        "npz_16_columns_compressed": ("npz", lambda: _npz({"points": np.zeros((2_000_000, 16))})),
        "npz_many_members": ("npz", lambda: _npz([(f"member_{i:07d}_" + "n" * 40, b"")
                                                  for i in range(size // 150)], compress=False)),
        "npz_honest": ("npz", lambda: _npz({"points": _points(size // 12).astype(np.float32)}, compress=False)),
        "npy_16_columns": ("npy", lambda: _npy_header("<f8", (size // 128, 16)) + b"\0" * (size // 128 * 128)),
        "npy_float128": ("npy", lambda: _npy_header("<f16", (size // 48, 3)) + b"\0" * (size // 48 * 48)),
        "stl_ascii_junk": ("stl", lambda: b"solid x\n" + b"facet normal 0 0 0\n" * (size // 19)),
        # big-endian binary PLY: honest, 10 declared vertices then junk, an extra list element
        "ply_be_honest": ("ply", lambda: _ply_head("binary_big_endian", size // 12)
                          + _points(size // 12).astype(">f4").tobytes()),
        "ply_be_10v_junk": ("ply", lambda: _ply_head("binary_big_endian", 10)
                            + _points(10).astype(">f4").tobytes() + b"\x01" * size),
        "ply_be_list_element": ("ply", lambda: _ply_head("binary_big_endian", 200,
                                                         f"element junk {size // 5}\nproperty list uchar int v\n")
                                + _points(200).astype(">f4").tobytes() + b"\x01\x00\x00\x00\x00" * (size // 5)),
        "ply_be_mesh_honest": ("ply", lambda: _ply_mesh_binary(">", size)),
        # ASCII PLY with faces: honest (triangles; triangles and quads), many faces on few vertices, junk
        "ply_ascii_faces_honest": ("ply", lambda: _ply_mesh_ascii(size)),
        "ply_ascii_mixed_polygons": ("ply", lambda: _ply_mesh_ascii(size, mixed=True)),
        "ply_ascii_100v_many_faces": ("ply", lambda: _ply_head("ascii", 100, f"element face {size // 8}\n"
                                                             "property list uchar int vertex_indices\n")
                                      + b"".join(f"{i} {i % 7} {i % 3}\n".encode() for i in range(100))
                                      + b"3 0 1 2\n" * (size // 8)),
        "ply_ascii_faces_junk_rows": ("ply", lambda: _ply_head("ascii", 100, f"element face {size // 4}\n"
                                                             "property list uchar int vertex_indices\n")
                                      + b"".join(f"{i} {i % 7} {i % 3}\n".encode() for i in range(100))
                                      + b"x\n" * (size // 4)),
        # STL: honest binary and ASCII, a binary one whose length does not match its count
        "stl_binary_honest": ("stl", lambda: _stl_binary(size // 50)),
        "stl_binary_bad_length": ("stl", lambda: _stl_binary(size // 50)[:-7]),
        "stl_ascii_honest": ("stl", lambda: _stl_ascii(size // 250)),
        "stl_ascii_vertex_lines": ("stl", lambda: b"solid x\n" + b"vertex 1 2 3\n" * (size // 13)
                                   + b"endsolid x\n"),
    }


# ------------------------------------------------------------------------------------------------------
# one check in a fresh process

_CHILD = r"""
import json, resource, sys, time
from model.scan_io import check_scan_file
from model.errors import ScanError

def status(field):
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
reset = True
try:
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")  # reset VmHWM to the current RSS: the peak from here on is the check's
except OSError:
    reset = False
base = status("VmRSS") if reset else status("VmHWM")
t0 = time.perf_counter()
try:
    info = check_scan_file(sys.argv[1], sys.argv[2])
    verdict = f"ok ({info.num_points} points)"
except ScanError as e:
    verdict = f"{e.status} {e.code}"
    msg_len = len(e.message)
dt = time.perf_counter() - t0
print(json.dumps({"verdict": verdict, "seconds": dt, "extra_bytes": status("VmHWM") - base,
                  "message_chars": locals().get("msg_len", 0)}))
"""


def measure_file(path: Path, file_type: str, env: dict | None = None, timeout: float = 300) -> dict:
    e = {**os.environ, **(env or {})}
    e.setdefault("OMP_NUM_THREADS", "1")
    out = subprocess.run([sys.executable, "-c", _CHILD, str(path), file_type], cwd=ROOT, env=e,
                         capture_output=True, text=True, timeout=timeout)
    if out.returncode != 0:
        return {"verdict": f"crashed (rc {out.returncode}): {out.stderr.strip()[-300:]}", "seconds": None,
                "extra_bytes": None, "message_chars": 0}
    return json.loads(out.stdout.strip().splitlines()[-1])


def bound_bytes(size: int) -> float:
    return BOUND_FACTOR * size + BOUND_CONST_MB * 1e6


def run_all(mb: float, names: list[str] | None = None, env: dict | None = None) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for name, (ftype, make) in cases(mb).items():
            if names and name not in names:
                continue
            path = Path(d) / f"{name}.{ftype}"
            path.write_bytes(make())
            size = path.stat().st_size
            r = measure_file(path, ftype, env)
            r.update(case=name, type=ftype, bytes=size,
                     within_bound=r["extra_bytes"] is not None and r["extra_bytes"] <= bound_bytes(size))
            rows.append(r)
            path.unlink()
    return rows


# ------------------------------------------------------------------------------------------------------
# the same against a live API


def _hwm_reset(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _proc_status(pid: int, field: str) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    return 0


def run_api(url: str, pid: int, mb: float, names: list[str] | None = None) -> list[dict]:
    import threading

    import httpx

    rows = []
    for name, (ftype, make) in cases(mb).items():
        if names and name not in names:
            continue
        data = make()
        _hwm_reset(pid)
        base = _proc_status(pid, "VmRSS")
        health: list[float] = []
        stop = threading.Event()

        def probe():
            with httpx.Client(timeout=30) as c:
                while not stop.is_set():
                    t = time.perf_counter()
                    c.get(url + "/healthz")
                    health.append(time.perf_counter() - t)
                    time.sleep(0.05)

        th = threading.Thread(target=probe)
        th.start()
        t0 = time.perf_counter()
        r = httpx.post(url + "/v1/jobs", files={"scan": (f"x.{ftype}", data)}, timeout=300)
        dt = time.perf_counter() - t0
        stop.set()
        th.join()
        extra = _proc_status(pid, "VmHWM") - base
        try:
            body = r.json()
            code = (body.get("error") or {}).get("code") or body.get("status")
        except ValueError:
            code = "?"
        rows.append({"case": name, "type": ftype, "bytes": len(data), "verdict": f"{r.status_code} {code}",
                     "seconds": dt, "extra_bytes": extra, "message_chars": len(r.text),
                     "healthz_max_s": max(health) if health else None,
                     "within_bound": extra <= bound_bytes(len(data))})
    return rows


def table(rows: list[dict]) -> str:
    head = ("| case | type | upload MB | verdict | seconds | extra peak RSS MB | x upload | bound | 422 chars |"
            + (" /healthz max s |" if any("healthz_max_s" in r for r in rows) else ""))
    sep = "|" + "---|" * (head.count("|") - 1)
    out = [head, sep]
    for r in rows:
        mbytes = r["bytes"] / 1e6
        extra = None if r["extra_bytes"] is None else r["extra_bytes"] / 1e6
        secs = "-" if r["seconds"] is None else f"{r['seconds']:.2f}"
        ex = "-" if extra is None else f"{extra:.1f}"
        ratio = "-" if extra is None else f"{extra / mbytes:.2f}"
        line = (f"| {r['case']} | {r['type']} | {mbytes:.1f} | {r['verdict']} | {secs} | {ex} | {ratio} | "
                f"{'ok' if r['within_bound'] else 'OVER'} | {r['message_chars']} |")
        if "healthz_max_s" in r:
            line += f" {r['healthz_max_s'] or 0:.3f} |"
        out.append(line)
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mb", type=float, default=6.0, help="size of each hostile upload (default 6 MB)")
    p.add_argument("--case", action="append", help="run only these cases (repeat)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--api", default=None, help="URL of a live API (POST /v1/jobs); needs --pid")
    p.add_argument("--pid", type=int, default=None, help="the API process id, for its peak RSS")
    args = p.parse_args(argv)
    if args.api:
        if not args.pid:
            p.error("--api needs --pid")
        rows = run_api(args.api, args.pid, args.mb, args.case)
    else:
        rows = run_all(args.mb, args.case)
    print(json.dumps(rows, indent=2) if args.json else table(rows))
    return 0 if all(r["within_bound"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
