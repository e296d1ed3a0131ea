"""Tiny `reloc bench track` on the sample scene: the three passes, and a wrong prior that
changes no answer."""
from __future__ import annotations

import json

import pytest

from service.cli import main


@pytest.mark.slow
@pytest.mark.usefixtures("mesh_cache")
@pytest.mark.parametrize("http", [False, True])
def test_bench_track_reports_three_passes(tmp_path, capsys, http):
    out = tmp_path / "track.json"
    assert main(["bench", "track", "--data", "scenes/sample", "--vertices", "3000", "--frames", "4",
                 "--method", "views", "--preset", "sparse", "--out", str(out), *(["--http"] if http else [])]) == 0
    f = json.loads(out.read_text())
    assert f["http"] is http
    for name in ("global", "tracked", "wrong_prior"):
        assert f[name]["ms"]["n"] == 4 and f[name]["ms"]["median"] > 0
        assert 0.0 <= f[name]["pose_5cm_5deg"] <= 1.0 and 0.0 <= f[name]["from_prior"] <= 1.0
    assert f["global"]["from_prior"] == 0.0 and f["wrong_prior"]["from_prior"] == 0.0
    assert f["wrong_prior"]["answers_changed"] == 0
    assert "differ from the global search's" in capsys.readouterr().out
