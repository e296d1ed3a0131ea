"""The committed OpenAPI file is what the app generates, and it documents the errors."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from service.openapi_cmd import DEFAULT_OUT, openapi_text


def test_committed_openapi_is_current():
    assert DEFAULT_OUT.exists(), "run `reloc openapi --out openapi/openapi.json`"
    assert DEFAULT_OUT.read_text() == openapi_text(), "openapi/openapi.json is stale: run `make openapi`"


def test_openapi_lists_contract_and_errors():
    doc = json.loads(openapi_text())
    paths = doc["paths"]
    expected = {
        ("get", "/healthz"): {"200"},
        ("get", "/readyz"): {"200", "503"},
        ("get", "/scenes"): {"200"},
        ("get", "/scenes/{scene_id}"): {"200", "404", "422"},
        ("put", "/admin/scenes/{scene_id}"): {"200", "201", "401", "413", "422"},
        ("delete", "/admin/scenes/{scene_id}"): {"204", "401", "404", "422"},
        ("post", "/scenes/{scene_id}/localize"): {"200", "401", "404", "413", "422", "429"},
    }
    for (method, path), codes in expected.items():
        responses = paths[path][method]["responses"]
        assert codes <= set(responses), (method, path, sorted(responses))
        for code in codes - {"200", "201", "204"}:
            ref = responses[code]["content"]["application/json"]["schema"]["$ref"]
            assert ref.endswith("/ErrorResponse")
    form = doc["components"]["schemas"]
    localize_body = next(v for k, v in form.items() if "localize" in k.lower())
    assert {"rgb", "fx", "fy", "cx", "cy"} <= set(localize_body["required"])
    assert "depth" in localize_body["properties"] and "depth" not in localize_body["required"]  # optional
    assert "depth_scale" in localize_body["properties"]
    scene_id = paths["/scenes/{scene_id}"]["get"]["parameters"][0]["schema"]
    assert scene_id["pattern"].startswith("^[A-Za-z0-9_\\-]") and scene_id["maxLength"] == 64


def test_check_flag_detects_staleness(tmp_path: Path):
    stale = tmp_path / "openapi.json"
    stale.write_text("{}\n")
    cmd = [sys.executable, "-m", "service.cli", "openapi", "--check", "--out", str(stale)]
    assert subprocess.run(cmd, capture_output=True).returncode == 1
    assert subprocess.run(cmd[:-3] + ["--out", str(stale)], capture_output=True).returncode == 0
    assert subprocess.run(cmd, capture_output=True).returncode == 0
