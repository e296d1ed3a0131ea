"""`reloc openapi --out openapi/openapi.json [--check]`: the OpenAPI document generated from the app.

--check exits 1 (printing where it differs) when the file is missing or stale, so CI catches an
API change whose document was not regenerated.
"""
from __future__ import annotations

import argparse
import difflib
import json
import sys
from pathlib import Path

from service.settings import REPO_ROOT

DEFAULT_OUT = REPO_ROOT / "openapi" / "openapi.json"


def openapi_text() -> str:
    """The document as committed: stable key order, 2-space indent, trailing newline."""
    from service.app import create_app
    from service.settings import Settings

    # Defaults only, so the environment cannot change the document.
    app = create_app(Settings.model_construct(**{k: f.default for k, f in Settings.model_fields.items()}))
    return json.dumps(app.openapi(), indent=2, ensure_ascii=False) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="file to write (default openapi/openapi.json)")
    parser.add_argument("--check", action="store_true", help="do not write; exit 1 when the file is stale")


def run(args: argparse.Namespace) -> int:
    text = openapi_text()
    out = Path(args.out)
    if args.check:
        current = out.read_text() if out.exists() else ""
        if current == text:
            print(f"{out} is up to date")
            return 0
        diff = difflib.unified_diff(current.splitlines(), text.splitlines(), str(out), "generated", lineterm="", n=1)
        print("\n".join(list(diff)[:60]), file=sys.stderr)
        print(f"{out} is stale: run `reloc openapi --out {out}`", file=sys.stderr)
        return 1
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out} ({len(text)} bytes)")
    return 0
