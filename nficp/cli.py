"""The ``nficp`` command line: it stands above model/, worker/ and service/ and composes them.

Heavy imports (torch, the pipeline, the web stack) happen inside each command, so ``nficp --help`` is instant
and ``nficp serve`` does not load torch into the API process.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

# torch-free: the job options' choices, defaults and checks, the same the API and the engine apply
from model.options import (DEFAULTS, DEVICES, KINDS, NFICP_STEPS_MAX, REFINEMENTS, UNITS, UP_AXES, canonical,
                           canonical_up, parse_options)
from model.mesh_formats import MESH_FORMATS  # light: trimesh is imported only to write


def _job_options(args, *names: str) -> dict:
    """The job options given on the command line, checked by ``model.options`` (bad_option otherwise)."""
    return parse_options({n: getattr(args, n) for n in names}).sent()


def _register(args) -> int:
    from model.pipeline import load_engine, register_file

    options = _job_options(args, "refinement", "up", "units", "kind", "nficp_steps")
    engine = load_engine(args.checkpoint, device=args.device, body_model=args.body_model)
    result = register_file(engine, Path(args.scan), Path(args.out), options,
                           progress=(lambda stage, frac: print(f"[{stage}] {frac:.0%}", file=sys.stderr))
                           if args.verbose else None, mesh_formats=args.mesh_format)
    print(json.dumps({"out": str(args.out), "timings_s": result["timings_s"], "metrics": result["metrics"]},
                     indent=2))
    return 0


def _correspond(args) -> int:
    from model.pipeline import correspond_files, load_engine

    options = _job_options(args, "refinement", "up", "units", "kind")
    engine = load_engine(args.checkpoint, device=args.device, body_model=args.body_model)
    result = correspond_files(engine, Path(args.a), Path(args.b), Path(args.out), options)
    print(json.dumps({"out": str(args.out), "timings_s": result["timings_s"]}, indent=2))
    return 0


def _train(args) -> int:
    from model.train import train

    summary = train(args.out, steps=args.steps, minutes=args.minutes, batch=args.batch, lr=args.lr,
                    device=args.device, seed=args.seed, export=args.export, init=args.init, ema=args.ema)
    print(json.dumps(summary, indent=2))
    return 0


def _evaluate(args) -> int:
    from model.evaluate import evaluate, format_table

    report = evaluate(checkpoint=args.checkpoint, num_scans=args.scans, device=args.device,
                      kinds=args.kinds.split(","), seed=args.seed)
    print(json.dumps(report, indent=2) if args.json else format_table(report))
    return 0


def _build_body_model(args) -> int:
    import numpy as np

    from model.anny_smpl import build_anny_smpl
    from model.body_model import DEFAULT_BODY_MODEL

    arrays = build_anny_smpl(num_samples=args.samples, seed=args.seed)
    out = Path(args.out or DEFAULT_BODY_MODEL)
    np.savez_compressed(out, **arrays)
    print(f"wrote {out} (shape space explains {float(arrays['shape_explained_variance']):.5f} of the variance)")
    return 0


def _serve(args) -> int:
    from nficp.serve import serve_main

    return serve_main(args.host, args.port, workers=args.workers)


def _worker(args) -> int:
    from nficp.serve import worker_main

    return worker_main(concurrency=args.concurrency)


def _view(args) -> int:
    from viewer import write_view

    result_dir = Path(args.dir)
    scan = args.scan
    if scan is None:  # the scan named in result.json, where it is still found from here
        named = json.loads((result_dir / "result.json").read_text()).get("input", {}).get("file", "")
        found = [p for p in (Path(named), result_dir / named) if named and p.is_file()]
        if not found:
            print(f"nficp: error: the scan {named!r} of {result_dir} is not found here: pass --scan", file=sys.stderr)
            return 2
        scan = found[0]
    out = write_view(result_dir, Path(scan), Path(args.out) if args.out else None)
    print(out)
    return 0


def _submit(args) -> int:
    from nficp.client import Client, submit_many

    options = json.loads(args.options) if args.options else None
    with Client(args.url, args.api_key, retry_for=args.retry_for,
                on_retry=lambda why: print(f"nficp submit: {why}", file=sys.stderr)) as client:
        report = submit_many(client, args.scans, Path(args.out), options=options, callback_url=args.callback_url,
                             poll_s=args.poll)
    print(json.dumps(report, indent=2))
    return 0 if all(r["status"] == "succeeded" for r in report.values()) else 1


def _mesh_formats(value: str) -> tuple[str, ...]:
    formats = tuple(f.strip().lower() for f in value.split(",") if f.strip())
    bad = [f for f in formats if f not in MESH_FORMATS]
    if bad or not formats:
        raise argparse.ArgumentTypeError(f"choose from {', '.join(MESH_FORMATS)}, got {value!r}")
    return formats


def _engine_args(p: argparse.ArgumentParser) -> None:
    # Unset options are left to the engine, which fills in model.options.DEFAULTS (shown here).
    p.add_argument("--device", default=DEFAULTS["device"], choices=DEVICES)
    p.add_argument("--checkpoint", default=None, help="checkpoint file (default: the shipped one)")
    p.add_argument("--body-model", default=None,
                   help="SMPL-format .pkl/.npz results are given in, e.g. SMPL_NEUTRAL.pkl (default: NFICP_BODY_MODEL, "
                        "else the shipped Anny-built model); the fit still uses the checkpoint's model")
    p.add_argument("--up", default=None, type=canonical_up, choices=UP_AXES,
                   help=f"the scan's up axis (default {DEFAULTS['up']}; a bare axis such as z means +z)")
    p.add_argument("--units", default=None, type=canonical, choices=UNITS, help=f"default {DEFAULTS['units']}")
    p.add_argument("--kind", default=None, type=canonical, choices=KINDS,
                   help=f"full: bidirectional Chamfer; partial: scan-to-model only; cluttered: model-to-scan only "
                        f"(default {DEFAULTS['kind']})")
    p.add_argument("--refinement", default=None, type=canonical, choices=REFINEMENTS,
                   help=f"default {DEFAULTS['refinement']}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nficp", description="NF-ICP registration of 3D human scans")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("register", help="register a body model to one scan")
    p.add_argument("scan")
    p.add_argument("--out", required=True)
    p.add_argument("--nficp-steps", type=int, default=None,
                   help=f"NF-ICP test-time steps, 0..{NFICP_STEPS_MAX} (default {DEFAULTS['nficp_steps']})")
    p.add_argument("--mesh-format", type=_mesh_formats, default=("ply",), metavar="ply,obj,glb",
                   help="registered mesh formats to write, comma-separated (registered.ply is always written)")
    p.add_argument("-v", "--verbose", action="store_true")
    _engine_args(p)
    p.set_defaults(func=_register)

    p = sub.add_parser("correspond", help="dense correspondence between two scans, through the body model")
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--out", required=True)
    _engine_args(p)
    p.set_defaults(func=_correspond)

    p = sub.add_parser("view", help="write one self-contained HTML viewer of a result folder (scan + mesh)")
    p.add_argument("dir", help="a folder written by `nficp register`")
    p.add_argument("--scan", default=None, help="the scan it registered (default: the file result.json names, "
                   "if found from here or in the folder)")
    p.add_argument("--out", default=None, help="the HTML file to write (default: DIR/view.html)")
    p.set_defaults(func=_view)

    p = sub.add_parser("submit", help="register many scans on a running service and download every result")
    p.add_argument("scans", nargs="+", help="scan files, folders of scans, or globs")
    p.add_argument("--url", required=True, help="the service, e.g. http://127.0.0.1:8000")
    p.add_argument("--api-key", default=os.environ.get("NFICP_API_KEY"), help="default: $NFICP_API_KEY")
    p.add_argument("--out", required=True, help="each result goes to OUT/<scan name>/")
    p.add_argument("--options", default=None, help='job options for all, JSON, e.g. \'{"refinement": "none"}\'')
    p.add_argument("--callback-url", default=None, help="POSTed to (signed) when each job ends")
    p.add_argument("--poll", type=float, default=2.0, help="seconds between polls")
    p.add_argument("--retry-for", type=float, default=600.0,
                   help="seconds to keep retrying a request while the service is unreachable (default 600)")
    p.set_defaults(func=_submit)

    p = sub.add_parser("train", help="train the LVD16 backbone on synthetic scans (resumable)")
    p.add_argument("--out", default="runs/train")
    p.add_argument("--steps", type=int, default=100000)
    p.add_argument("--minutes", type=float, default=None, help="wall-clock budget for this run")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=DEFAULTS["device"], choices=DEVICES)
    p.add_argument("--export", default=None, help="where to write the shippable checkpoint")
    p.add_argument("--init", default=None,
                   help="start a new run from this checkpoint's weights (fresh optimiser), e.g. the shipped "
                        "model/checkpoints/lvd16.pt; ignored when --out already holds a run to resume")
    p.add_argument("--ema", type=float, default=0.0,
                   help="export a moving average of the weights with this decay per step (e.g. 0.999); "
                        "0 (default): the last step's weights")
    p.set_defaults(func=_train)

    p = sub.add_parser("evaluate", help="the ablation table on the held-out synthetic set")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--scans", type=int, default=20)
    p.add_argument("--kinds", default="clean,noisy,partial,cluttered")
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--device", default=DEFAULTS["device"], choices=DEVICES)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_evaluate)

    p = sub.add_parser("build-body-model", help="rebuild the free SMPL-format body model from Anny")
    p.add_argument("--out", default=None)
    p.add_argument("--samples", type=int, default=512)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_build_body_model)

    p = sub.add_parser("serve", help="API plus a worker on this machine (embedded broker unless REDIS_URL)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--workers", type=int, default=1)
    p.set_defaults(func=_serve)

    p = sub.add_parser("worker", help="a Celery worker for the configured broker")
    p.add_argument("--concurrency", type=int, default=1)
    p.set_defaults(func=_worker)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # noqa: BLE001 - the CLI reports every failure as one line, no traceback
        from model.errors import ScanError

        if isinstance(exc, ScanError):
            print(f"nficp: error [{exc.code}]: {exc.message}", file=sys.stderr)
            return 2
        if isinstance(exc, (FileNotFoundError, PermissionError, IsADirectoryError)):
            print(f"nficp: error: {exc}", file=sys.stderr)
            return 2
        print(f"nficp: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
