"""Localisation methods, by name.

A method is a package (or module) with one `Method` subclass (`methods.base`); this registry
names it. A composition (`requires`) reads the artifacts and state of the methods it names.
"""
from __future__ import annotations

import dataclasses
import importlib
import logging
import os
from typing import Any

from methods.base import Method, Resources, merge

log = logging.getLogger("reloc.methods")

# name -> "module:class"; imported when first used, so a deployment imports only what it runs
REGISTRY: dict[str, str] = {
    "views": "methods.views:Views",
    "paper": "methods.paper:Paper",
    "hybrid": "methods.hybrid:Hybrid",
    "gatsloc": "methods.gatsloc:GatsLoc",
    "colour": "methods.colour:Colour",
}


def add_plugins(spec: str) -> list[str]:
    """Add methods that live outside this package: 'name=module:Class,...' (RELOC_PLUGINS);
    returns the names added. A name of the registry's own methods cannot be taken over."""
    added = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        name, _, target = part.partition("=")
        name, target = name.strip(), target.strip()
        if not name or ":" not in target:
            raise ValueError(f"plugin {part!r} must be name=module:Class")
        if REGISTRY.get(name, target) != target:
            raise ValueError(f"plugin name {name!r} is taken by {REGISTRY[name]}")
        REGISTRY[name] = target
        added.append(name)
    return added


def learned(names: list[str] | tuple[str, ...]) -> list[str]:
    """Those of `names` prepared by the learn job: methods that learn, and compositions of
    any of them."""
    out: list[str] = []
    for name in with_requirements(names):
        cls = method_class(name)
        if cls.learns or any(req in out for req in cls.requires):
            out.append(name)
    return [n for n in out if n in names]


def load_models(models_dir: str | os.PathLike[str], threads: int) -> dict[str, Any]:
    """Every model installed under models_dir (one folder each), by folder name: the networks
    that methods with `needs_models` read. A broken one is logged and skipped, so that it
    cannot keep the others from serving."""
    from methods.paper.encoders import ModelBundle, available_models

    out: dict[str, Any] = {}
    for name, path in available_models(str(models_dir)).items():
        try:
            out[name] = ModelBundle.load(path, threads=threads)
        except Exception as exc:  # any failure to load is a broken model
            log.error("model not loaded", extra={"model": name, "error": f"{type(exc).__name__}: {exc}"})
    return out


def method_class(name: str) -> type[Method[Any, Any]]:
    if name not in REGISTRY:
        raise ValueError(f"unknown method {name!r}; methods: {', '.join(sorted(REGISTRY))}")
    module, cls = REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), cls)  # type: ignore[no-any-return]


def with_requirements(names: list[str] | tuple[str, ...]) -> list[str]:
    """`names` and every method they require, each after what it requires, without repeats."""
    out: list[str] = []

    def visit(name: str, path: tuple[str, ...]) -> None:
        if name in path:
            raise ValueError(f"methods require each other in a circle: {' -> '.join((*path, name))}")
        for req in method_class(name).requires:
            visit(req, (*path, name))
        if name not in out:
            out.append(name)

    for name in names:
        visit(name, ())
    return out


def parse_presets(spec: str, names: list[str]) -> dict[str, str]:
    """RELOC_PRESET: '' (every method's default), a preset name (for every method that has it,
    the default for the others) or 'method=preset,...'."""
    spec = spec.strip()
    out = {name: "default" for name in names}
    if not spec:
        return out
    if "=" not in spec:
        having = [n for n in names if spec in method_class(n).presets]
        if not having:
            raise ValueError(f"no method of {', '.join(names)} has a preset {spec!r}")
        out.update({n: spec for n in having})
        return out
    for part in spec.split(","):
        name, _, preset = part.partition("=")
        name, preset = name.strip(), preset.strip()
        if name not in out:
            raise ValueError(f"preset for {name!r}, which is not among the methods {', '.join(names)}")
        if preset not in method_class(name).presets:
            raise ValueError(f"method {name!r} has no preset {preset!r}")
        out[name] = preset
    return out


def configure(name: str, presets: dict[str, str] | None = None, overrides: dict[str, Any] | None = None) -> Any:
    """The config of method `name`: its Config's defaults, then its preset (from `presets`,
    method -> preset name; 'default' when absent), then `overrides` (a nested dict). The
    parts of a composition are configured as the methods they are, before its own preset."""
    presets = presets or {}
    cls = method_class(name)
    preset = presets.get(name, "default")
    if preset not in cls.presets:
        raise ValueError(f"method {name!r} has no preset {preset!r}; presets: {', '.join(sorted(cls.presets))}")
    conf = cls.Config()
    parts = {req: configure(req, presets) for req in cls.requires if hasattr(conf, req)}
    if parts:
        conf = dataclasses.replace(conf, **parts)
    return merge(merge(conf, cls.presets[preset]), overrides or {})


def build(name: str, presets: dict[str, str] | None = None, resources: Resources | None = None,
          overrides: dict[str, Any] | None = None) -> Method[Any, Any]:
    return method_class(name)(configure(name, presets, overrides), resources)
