"""`reloc config [--check]`: the README's configuration reference, generated from `Settings`
and the methods' presets.

The README carries the tables between the markers below; `reloc config` rewrites them and
`--check` exits 1 when they are stale, so a new setting cannot ship undocumented.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import methods as registry
from service.settings import REPO_ROOT, Settings

README = REPO_ROOT / "README.md"
START, END = "<!-- config:start (reloc config writes this) -->", "<!-- config:end -->"


def _default(value: Any) -> str:
    if value is None or value == "":
        return "unset"
    if isinstance(value, Path):
        return f"`{value.relative_to(REPO_ROOT)}`" if value.is_relative_to(REPO_ROOT) else f"`{value}`"
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, int) and value >= 1024 * 1024 and value % (1024 * 1024) == 0:
        return f"{value // (1024 * 1024)} MiB"
    return f"`{value}`"


def reference() -> str:
    """The markdown of both tables: the variables, then the methods and their presets."""
    lines = ["| variable | default | meaning |", "| --- | --- | --- |"]
    for name, field in Settings.model_fields.items():
        lines.append(f"| `RELOC_{name.upper()}` | {_default(field.default)} | {field.description or ''} |")
    lines += ["", "| method | presets (`RELOC_PRESET`) | needs models | what it is |", "| --- | --- | --- | --- |"]
    for name in registry.REGISTRY:
        cls = registry.method_class(name)
        doc = (sys.modules[cls.__module__].__doc__ or "").strip().splitlines()[0]
        lines.append(f"| `{name}` | {', '.join(f'`{p}`' for p in cls.presets)} | "
                     f"{'yes' if cls.needs_models else 'no'} | {doc.split(': ', 1)[-1]} |")
    return "\n".join(lines)


def rewritten(text: str) -> str:
    if START not in text or END not in text:
        raise ValueError(f"README.md lacks the markers {START} ... {END}")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{reference()}\n{END}{tail}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--check", action="store_true", help="do not write; exit 1 when the README's tables are stale")


def run(args: argparse.Namespace) -> int:
    text = README.read_text()
    new = rewritten(text)
    if args.check:
        if new == text:
            print(f"{README} configuration reference is up to date")
            return 0
        print(f"{README}: the configuration reference is stale: run `reloc config`", file=sys.stderr)
        return 1
    README.write_text(new)
    print(f"wrote the configuration reference into {README}")
    return 0
