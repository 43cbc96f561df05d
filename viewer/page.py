"""Build the viewer page from a registration result.

The page holds everything it shows: the data (base64 float32/uint32 arrays in a JSON script tag) and our
own small WebGL renderer (``assets/viewer.js``, ``assets/viewer.css``, inlined). It loads nothing from
anywhere: its Content-Security-Policy allows inline script and style only (no fetch, no CDN, no image from
elsewhere), so it works offline and from a ``file://`` URL.

Everything is shown in the result's metric frame (metres, +Y up): the registered mesh and the scan are
both taken from the input frame with the result's ``frame`` (``rotation``, ``unit_scale``), so distances
are in millimetres whatever the scan's units.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import html
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ASSETS = Path(__file__).with_name("assets")
MAX_SCAN_POINTS_SHOWN = 60_000  # a subsample (even stride) of bigger scans is drawn; distances use them all
MIN_DISTANCE_SCALE_MM = 5.0
CSP = ("default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; img-src data:; "
       "base-uri 'none'; form-action 'none'")


@functools.lru_cache(maxsize=1)
def page_version() -> str:
    """12 hex digits of SHA-256 over this module and its assets: what a page was built with (the API
    caches a job's page under it, so a changed viewer builds pages afresh)."""
    h = hashlib.sha256(Path(__file__).read_bytes())
    for f in sorted(ASSETS.iterdir()):
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:12]


@dataclass
class ViewInputs:
    """What the page is made of, in the input's frame and units (as the files hold them)."""

    result: dict                       # result.json
    mesh_vertices: np.ndarray          # (V, 3) registered.ply
    mesh_faces: np.ndarray             # (F, 3)
    scan_points: np.ndarray            # (N, 3) the scan
    scan_to_template: np.ndarray | None = None  # (N,) int, -1 = clutter (correspondences.npz)
    confidence: np.ndarray | None = None        # (V,) in [0, 1] (correspondences.npz, when present)
    title: str = "registration"


def _b64(a: np.ndarray, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def _nice_ceil(x: float) -> float:
    """The smallest of 1, 2, 5 x 10^k that is >= x."""
    if x <= 0:
        return 1.0
    k = math.floor(math.log10(x))
    for m in (1, 2, 5, 10):
        if m * 10 ** k >= x * (1 - 1e-9):
            return float(m * 10 ** k)
    return float(10 ** (k + 1))


def _to_metric(points: np.ndarray, frame: dict | None) -> np.ndarray:
    """Input frame and units -> metres, +Y up (the inverse of the result's vertices_input formula)."""
    p = np.asarray(points, dtype=np.float64)
    if not frame or "rotation" not in frame:
        return p
    rot = np.asarray(frame["rotation"], dtype=np.float64).reshape(3, 3)
    return (p @ rot.T) * float(frame.get("unit_scale", 1.0))


def _vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit normals of a triangle mesh's vertices."""
    f = np.asarray(faces, dtype=np.int64)
    n = np.cross(verts[f[:, 1]] - verts[f[:, 0]], verts[f[:, 2]] - verts[f[:, 0]])
    out = np.zeros_like(verts)
    for k in range(3):
        np.add.at(out, f[:, k], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def surface_distance_mm(mesh: np.ndarray, faces: np.ndarray, scan: np.ndarray) -> np.ndarray:
    """Per mesh vertex, how far it lies from the scan, in mm (inputs in metres): along the vertex normal
    to the nearest scan point (point-to-plane, so the gaps between a point cloud's samples do not count)
    where that point is within 3 sampling spacings (the scan's median neighbour distance), else the
    straight distance to it (no scan there: a hole, or a part the scan did not see)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(scan)
    dist, idx = tree.query(mesh, k=1, workers=1)
    probe = scan[:: max(1, len(scan) // 5000)]
    spacing = float(np.median(tree.query(probe, k=2, workers=1)[0][:, 1]))
    along = np.abs(np.einsum("ij,ij->i", mesh - scan[idx], _vertex_normals(mesh, faces)))
    return np.where(dist <= 3 * spacing, along, dist) * 1000.0


def _colouring(inp: ViewInputs, mesh: np.ndarray, scan: np.ndarray) -> dict:
    """Per-vertex values and how to read them: confidence when the result has it, else the distance of
    each mesh vertex to the scan (:func:`surface_distance_mm`, clutter points left out)."""
    if inp.confidence is not None and len(inp.confidence) == len(mesh):
        values = np.clip(np.nan_to_num(np.asarray(inp.confidence, dtype=np.float64)), 0.0, 1.0)
        return {"by": "confidence", "label": "confidence", "unit": "", "min": 0.0, "max": 1.0,
                "higher_is_better": True, "values": values}
    body = scan
    if inp.scan_to_template is not None and len(inp.scan_to_template) == len(scan):
        kept = np.asarray(inp.scan_to_template) >= 0
        if kept.any():
            body = scan[kept]
    dist_mm = surface_distance_mm(mesh, inp.mesh_faces, body)
    vmax = max(MIN_DISTANCE_SCALE_MM, _nice_ceil(float(np.percentile(dist_mm, 95))))
    return {"by": "distance", "label": "distance to the scan", "unit": "mm", "min": 0.0, "max": vmax,
            "higher_is_better": False, "values": dist_mm,
            "stats": {"median_mm": round(float(np.median(dist_mm)), 2),
                      "p95_mm": round(float(np.percentile(dist_mm, 95)), 2),
                      "max_mm": round(float(dist_mm.max()), 2)}}


def _shown_scan(scan: np.ndarray, s2t: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The scan points drawn (an even stride when there are too many) and which of them are clutter."""
    clutter = (np.asarray(s2t) < 0) if s2t is not None and len(s2t) == len(scan) else np.zeros(len(scan), bool)
    step = max(1, math.ceil(len(scan) / MAX_SCAN_POINTS_SHOWN))
    return scan[::step], clutter[::step]


def page_data(inp: ViewInputs) -> dict:
    """The JSON the page's script reads."""
    frame = inp.result.get("frame")
    mesh = _to_metric(inp.mesh_vertices, frame)
    scan = _to_metric(inp.scan_points, frame)
    colour = _colouring(inp, mesh, scan)
    shown, clutter = _shown_scan(scan, inp.scan_to_template)
    metrics = inp.result.get("metrics") or {}
    return {
        "title": inp.title,
        "mesh": {"positions": _b64(mesh, "<f4"), "faces": _b64(inp.mesh_faces, "<u4"),
                 "values": _b64(colour.pop("values"), "<f4"), "vertices": int(len(mesh)),
                 "triangles": int(len(inp.mesh_faces))},
        "scan": {"positions": _b64(shown, "<f4"), "clutter": _b64(clutter, "u1"), "shown": int(len(shown)),
                 "points": int(len(scan))},
        "colour": colour,
        "quality": metrics.get("quality") or {},
        "timings": inp.result.get("timings_s") or {},
        "info": {k: v for k, v in {
            "body model": (inp.result.get("body_model") or {}).get("name"),
            "checkpoint": inp.result.get("checkpoint_id"),
            "options": ", ".join(f"{k}={v}" for k, v in (inp.result.get("options") or {}).items()),
            "scan": (inp.result.get("input") or {}).get("file"),
        }.items() if v},
    }


def build_html(inp: ViewInputs) -> str:
    """The whole page, one string."""
    data = json.dumps(page_data(inp), separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    style = (ASSETS / "viewer.css").read_text()
    script = (ASSETS / "viewer.js").read_text()
    return (
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\n"
        f"<meta http-equiv=\"Content-Security-Policy\" content=\"{CSP}\">\n"
        "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
        f"<title>nficp viewer: {html.escape(inp.title)}</title>\n<style>\n{style}</style></head>\n"
        "<body data-status=\"loading\">\n"
        "<main id=\"stage\"><canvas id=\"view\"></canvas><p id=\"status\" hidden></p>"
        "<p id=\"help\">drag: orbit &middot; shift-drag or right-drag: pan &middot; wheel: zoom &middot; "
        "double-click: reset</p></main>\n"
        "<aside id=\"panel\"><h1 id=\"title\"></h1><section id=\"legend\"></section>"
        "<section id=\"toggles\"></section><section id=\"quality\"></section>"
        "<section id=\"timings\"></section><section id=\"info\"></section></aside>\n"
        f"<script type=\"application/json\" id=\"nficp-data\">{data}</script>\n"
        f"<script>\n{script}</script>\n</body></html>\n"
    )


CONFIDENCE_KEYS = ("template_confidence", "vertex_confidence", "confidence")


def _confidence(corr: dict, n_vertices: int) -> np.ndarray | None:
    """Per-vertex confidence of a result, when its correspondences.npz has one for this mesh's vertices."""
    for name in CONFIDENCE_KEYS:
        a = corr.get(name)
        if a is not None and a.ndim == 1 and len(a) == n_vertices:
            return a
    return None


def render_result(result_json: Path, mesh_ply: Path, scan: Path, correspondences: Path | None = None,
                  limits=None, title: str | None = None) -> str:
    """The page of a result's files (``limits``: a ``model.options.ScanLimits`` for reading the scan; by
    default the service's caps from the environment)."""
    from model.options import ScanLimits
    from model.scan_io import load_scan

    caps = (limits or ScanLimits.from_env()).caps()
    result = json.loads(Path(result_json).read_text())
    mesh = load_scan(mesh_ply, **caps)
    if not mesh.is_mesh:
        raise ValueError(f"{mesh_ply} has no faces")
    points = load_scan(scan, **caps).points
    corr: dict = {}
    if correspondences is not None and Path(correspondences).is_file():
        with np.load(correspondences, allow_pickle=False) as z:
            corr = {k: z[k] for k in z.files}
    s2t = corr.get("scan_to_template")
    return build_html(ViewInputs(
        result=result, mesh_vertices=mesh.points, mesh_faces=mesh.faces, scan_points=points,
        scan_to_template=s2t if s2t is not None and s2t.ndim == 1 else None,
        confidence=_confidence(corr, len(mesh.points)),
        title=title or (result.get("input") or {}).get("file") or Path(scan).name))


def write_view(result_dir: Path, scan: Path, out: Path | None = None, title: str | None = None) -> Path:
    """Write the page of a CLI result folder (``result.json``, ``registered.ply``, ``correspondences.npz``)
    to ``out`` (default ``<result_dir>/view.html``); returns the path written."""
    d = Path(result_dir)
    page = render_result(d / "result.json", d / "registered.ply", Path(scan), d / "correspondences.npz",
                         title=title)
    out = Path(out) if out else d / "view.html"
    out.write_text(page, encoding="utf-8")
    return out
