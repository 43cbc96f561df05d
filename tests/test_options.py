"""One source of truth for job options and scan limits (model.options): the API, the engine and the CLI
accept and refuse the same options, and every process applies the same caps."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from model.errors import ScanError
from model.options import DEFAULTS, MAX_UPLOAD_BYTES, JobOptions, ScanLimits, parse_options

ROOT = Path(__file__).resolve().parents[1]

CASES = [
    {}, {"up": "y"}, {"up": "-Z"}, {"up": "sideways"}, {"up": 3}, {"units": "CM"}, {"units": "inch"},
    {"refinement": "detail"}, {"refinement": "extreme"}, {"kind": "partial"}, {"kind": "robot"},
    {"nficp_steps": 0}, {"nficp_steps": 200}, {"nficp_steps": 201}, {"nficp_steps": -1}, {"nficp_steps": "5"},
    {"device": "cuda"}, {"device": "tpu"}, {"colour": "red"},
]


def _verdict(fn, opts):
    try:
        return ("ok", fn(opts))
    except ScanError as e:
        return ("refused", e.code)


@pytest.mark.parametrize("opts", CASES, ids=[str(c) for c in CASES])
def test_api_engine_and_cli_give_one_verdict(opts):
    from model.pipeline import RegistrationOptions
    from nficp.cli import build_parser
    from service.errors import APIError
    from service.uploads import options_from_obj

    def api(o):
        try:
            return options_from_obj(o).engine_options()
        except APIError as e:
            raise ScanError(e.code, e.message, e.status) from None

    def engine(o):
        r = RegistrationOptions.from_dict(o)
        return {k: getattr(r, k) for k in o if k != "device"}

    a, e = _verdict(api, opts), _verdict(engine, opts)
    assert a[0] == e[0], (a, e)
    if a[0] == "ok":
        assert a[1] == {k: v for k, v in e[1].items() if k in a[1]}  # canonical values, the same ones
    else:
        assert a[1] == e[1] == "bad_option"
    # the CLI's flags take the same values (argparse refuses what the schema refuses)
    flags = {"up": "--up", "units": "--units", "refinement": "--refinement", "kind": "--kind",
             "nficp_steps": "--nficp-steps"}
    if len(opts) == 1 and next(iter(opts)) in flags and isinstance(next(iter(opts.values())), str):
        (k, v), = opts.items()
        try:
            args = build_parser().parse_args(["register", "s.ply", "--out", "o", f"{flags[k]}={v}"])
            from nficp.cli import _job_options

            cli = ("ok", _job_options(args, k))
        except SystemExit:
            cli = ("refused", "bad_option")
        except ScanError as err:
            cli = ("refused", err.code)
        assert cli[0] == a[0], (cli, a)


def test_defaults_and_resolved_options():
    o = parse_options({"up": "z", "device": "cpu"})
    assert o.sent() == {"up": "+z", "device": "cpu"}
    assert o.resolved() == {**DEFAULTS, "up": "+z", "device": "cpu"}
    assert o.engine_options() == {"up": "+z"}
    assert JobOptions().resolved() == DEFAULTS
    with pytest.raises(ScanError) as err:
        parse_options([1, 2])
    assert err.value.code == "bad_option"


def test_result_records_the_options_that_ran_with_defaults():
    import torch

    from model.pipeline import RegistrationOptions

    engine = SimpleNamespace(device=torch.device("cpu"))
    ran = RegistrationOptions.from_dict({"up": "z", "device": "auto"}).ran(engine)
    assert ran == {"refinement": DEFAULTS["refinement"], "up": "+z", "units": DEFAULTS["units"],
                   "kind": DEFAULTS["kind"], "nficp_steps": DEFAULTS["nficp_steps"], "device": "cpu"}


def test_one_byte_cap_in_one_unit_everywhere(monkeypatch):
    from jobstore.settings import Settings
    from model import scan_io

    for var in ("NFICP_MAX_UPLOAD_BYTES", "NFICP_MAX_POINTS", "NFICP_MIN_POINTS"):
        monkeypatch.delenv(var, raising=False)
    assert Settings().max_upload_bytes == scan_io.DEFAULT_MAX_BYTES == ScanLimits().max_bytes == MAX_UPLOAD_BYTES
    assert Settings().scan_limits == ScanLimits() == ScanLimits.from_env()
    monkeypatch.setenv("NFICP_MAX_UPLOAD_BYTES", "5000")
    monkeypatch.setenv("NFICP_MAX_POINTS", "3000000")
    monkeypatch.setenv("NFICP_MIN_POINTS", "7")
    assert Settings().scan_limits == ScanLimits.from_env() == ScanLimits(5000, 3_000_000, 7)


def _xyz(tmp_path: Path, n: int) -> Path:
    rng = np.random.default_rng(0)
    path = tmp_path / "scan.xyz"
    path.write_text("".join(f"{x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in rng.normal(size=(n, 3))))
    return path


@pytest.mark.parametrize("fn", ["register_file", "correspond_files"])
def test_the_worker_loads_scans_with_the_configured_caps(tmp_path, monkeypatch, fn):
    """The worker calls register_file/correspond_files without caps: they must be the service's
    (NFICP_MAX_POINTS...), not the loader's defaults, so what the API accepted is what the worker loads."""
    from model import pipeline

    scan = _xyz(tmp_path, 300)
    monkeypatch.setenv("NFICP_MAX_POINTS", "200")
    monkeypatch.setenv("NFICP_MIN_POINTS", "10")
    args = (scan,) if fn == "register_file" else (scan, scan)
    with pytest.raises(ScanError) as err:  # refused on load, before the engine (None here) is touched
        getattr(pipeline, fn)(None, *args, tmp_path / "out")
    assert err.value.code == "too_many_points" and "200" in err.value.message
    # explicit limits win over the environment
    with pytest.raises(ScanError) as err:
        getattr(pipeline, fn)(None, *args, tmp_path / "out", limits=ScanLimits(max_bytes=100))
    assert err.value.code == "too_large"


def test_the_options_module_is_light():
    code = ("import sys, model.options, service.schemas\n"
            "print(sorted(m for m in ('torch', 'numpy', 'trimesh', 'model.pipeline') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
