"""Install what you use: the default is everything, [api] and [worker] name each role's needs, and the light
distribution packaging/api (the API alone) has no torch and the [api] list exactly. That the API process
imports no torch is tests/service/test_service_static.py's and tests/service/test_mesh_formats.py's."""

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _project(path):
    return tomllib.loads(path.read_text())["project"]


def _names(reqs):
    return {r.split(";")[0].split("=")[0].split(">")[0].split("<")[0].split("[")[0].strip().lower() for r in reqs}


def test_default_is_everything_and_the_extras_name_each_role():
    main = _project(ROOT / "pyproject.toml")
    extras = main["optional-dependencies"]
    assert "torch" not in _names(extras["api"]) and "torch" in _names(extras["worker"])
    assert set(extras["api"]) | set(extras["worker"]) <= set(main["dependencies"])
    assert set(main["dependencies"]) - set(extras["api"]) - set(extras["worker"]) == {"anny>=0.6", "warp-lang>=1.0"}
    assert _project(ROOT / "packaging" / "api" / "pyproject.toml")["dependencies"] == extras["api"]


def test_the_api_distribution_builds_without_torch(tmp_path):
    run = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                          str(ROOT / "packaging" / "api"), "-w", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    wheel = next(tmp_path.glob("nficp_api-*.whl"))
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        meta = zf.read(next(n for n in names if n.endswith("METADATA"))).decode()
    requires = [line.split(":", 1)[1].strip() for line in meta.splitlines() if line.startswith("Requires-Dist:")]
    assert requires and "torch" not in _names(requires)
    assert {"service/main.py", "jobstore/settings.py", "model/options.py", "model/scan_io.py",
            "model/mesh_formats.py", "nficp/cli.py"} <= names
    assert {"viewer/page.py", "viewer/assets/viewer.js", "viewer/assets/viewer.css", "nficp/client.py",
            "jobstore/callbacks.py"} <= names  # GET /v1/jobs/{id}/view, nficp submit, callbacks
    assert not any(n.endswith(".pt") for n in names)  # no checkpoint: the API never loads the engine

