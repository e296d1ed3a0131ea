"""A freshly generated small synthetic dataset, written once per test session through the CLI."""
from __future__ import annotations

from pathlib import Path

import pytest

SEED = 5


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    from service.cli import main

    root = tmp_path_factory.mktemp("synth") / "set"
    rc = main(["synth", "--out", str(root), "--scenes", "2", "--configs", "3", "--frames", "6", "--seed", str(SEED),
               "--width", "320", "--height", "240", "--held-out", "1"])
    assert rc == 0
    return root
