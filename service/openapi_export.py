"""Write the app's OpenAPI document to ``openapi/openapi.json``: ``python -m service.openapi_export``.

A test regenerates it and fails when the committed file has drifted from the code.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "openapi" / "openapi.json"


def openapi_document() -> dict:
    from .main import create_app
    from .settings import Settings

    # Fixed settings: the document must not depend on the machine's environment.
    return create_app(Settings(broker_url="redis://127.0.0.1:6379/0", data_dir=Path("data"))).openapi()


def render() -> str:
    return json.dumps(openapi_document(), indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    out = Path((argv or sys.argv[1:] or [str(OUT)])[0])
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render())
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
