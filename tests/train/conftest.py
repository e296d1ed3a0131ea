import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, os.path.dirname(__file__))


@pytest.fixture(scope="session")
def random_model_root(tmp_path_factory) -> Path:
    """A models/ folder holding one random-weight model named like the default model, exported
    with torch (the training tests only; the others use the shipped model, `model_root`)."""
    from methods.base import DEFAULT_MODEL
    from models.train.export import export_random_model

    root = tmp_path_factory.mktemp("models")
    export_random_model(str(root / DEFAULT_MODEL), seed=0)
    return root
