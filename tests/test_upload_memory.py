"""Bounded cost of validating any upload: each hostile case of scripts/fuzz_uploads.py is checked by
``check_scan_file`` in a fresh process whose peak RSS growth must stay under 3x the upload + 16 MB, with a
verdict in seconds and a short error message (no echo of what the upload holds)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("fuzz_uploads", ROOT / "scripts" / "fuzz_uploads.py")
fuzz = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fuzz)

MB = 3.0
EXPECTED = {  # hostile cases and their verdicts (the honest ones must pass)
    "ply_ascii_120v_junk_lines": "422 unparsable", "txt_one_long_line": "422 unparsable",
    "obj_huge_polygon": "422 unparsable", "off_120v_junk_lines": "422 unparsable",
    "npz_float128_points": "422 unparsable", "npz_16_columns_compressed": "422 unparsable",
    "npz_many_members": "422 unparsable", "npy_float128": "422 unparsable",
    "xyz_short_rows": "422 too_few_points", "obj_v_lines": "422 too_few_points",
    "ply_be_10v_junk": "422 unparsable", "ply_ascii_faces_junk_rows": "422 unparsable",
    "stl_binary_bad_length": "422 unparsable", "stl_ascii_junk": "422 unparsable",
    "stl_ascii_vertex_lines": "422 too_few_points",
}
ACCEPTED = {"ply_binary_extra_element", "ply_be_list_element", "ply_ascii_mixed_polygons",
            "ply_ascii_100v_many_faces"}  # odd but valid: accepted, at a bounded cost


@pytest.fixture(scope="module")
def rows():
    return {r["case"]: r for r in fuzz.run_all(MB)}


@pytest.mark.parametrize("case", sorted(fuzz.cases(MB)))
def test_validation_of_any_upload_is_bounded(rows, case):
    r = rows[case]
    assert r["extra_bytes"] is not None, r["verdict"]
    assert r["within_bound"], (f"{case}: peak grew {r['extra_bytes'] / 1e6:.1f} MB for a "
                               f"{r['bytes'] / 1e6:.1f} MB upload (bound {fuzz.bound_bytes(r['bytes']) / 1e6:.0f} MB)")
    assert r["seconds"] < 10, r
    assert r["message_chars"] < 400, r  # e.g. an archive's member names are not echoed back
    if case in EXPECTED:
        assert r["verdict"] == EXPECTED[case]
    elif case.endswith("_honest") or case in ACCEPTED:
        assert r["verdict"].startswith("ok"), r


def test_big_uploads_of_binary_layouts_cost_no_copy():
    """At 20 MB the bound's constant no longer hides a copy: big-endian PLY and binary STL were read by
    trimesh at ~5x their size; they are checked on views (one native copy of the points at most)."""
    for r in fuzz.run_all(20.0, ["ply_be_honest", "ply_be_mesh_honest", "stl_binary_honest"]):
        assert r["verdict"].startswith("ok"), r
        assert r["extra_bytes"] < 2.5 * r["bytes"] + 4e6, (r["case"], r["extra_bytes"] / r["bytes"])
