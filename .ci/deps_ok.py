"""Exit 0 when every dependency of pyproject.toml (runtime + the given extras) is installed in
this interpreter at a satisfying version and the project itself is installed; else 1.

Lets `make setup` do nothing (no network, no pip) when all is in place.
"""
from __future__ import annotations

import sys
import tomllib
from importlib import metadata
from pathlib import Path

from pip._vendor.packaging.requirements import Requirement


def missing(extras: list[str]) -> list[str]:
    project = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())["project"]
    reqs = list(project["dependencies"])
    for extra in extras:
        reqs += project.get("optional-dependencies", {}).get(extra, [])
    out = []
    for text in reqs:
        req = Requirement(text)
        try:
            version = metadata.version(req.name)
        except metadata.PackageNotFoundError:
            out.append(text)
            continue
        if req.specifier and not req.specifier.contains(version, prereleases=True):
            out.append(f"{text} (have {version})")
    try:
        metadata.version(project["name"])
    except metadata.PackageNotFoundError:
        out.append(project["name"])
    return out


if __name__ == "__main__":
    gaps = missing(sys.argv[1:])
    for g in gaps:
        print(f"missing: {g}")
    sys.exit(1 if gaps else 0)
