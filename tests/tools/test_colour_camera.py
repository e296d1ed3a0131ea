"""tools.eval.colour_camera: on the sample scene, whose colour camera is its depth camera, the fit
started 6 % off the known focal length comes most of the way back, and the pose it fits beside
the known camera from render-matched answers (as the kitchen's constants are) is near none (it
absorbs what is left of the focal error along the optical axis: the tool's docstring says why
the fit stops short)."""
from __future__ import annotations

import numpy as np
import pytest

from scenes import open_dataset
from tools.eval.colour_camera import fit

SAMPLE = "scenes/sample"


@pytest.mark.slow
def test_fit_recovers_the_sample_camera():
    ds = open_dataset(SAMPLE)
    seq = ds.sequences()[0]
    known = ds.load_frame(seq, ds.frame_names(seq)[0]).intrinsics
    f, cx, cy, rotvec_deg, t = fit(SAMPLE, seq.split, 2, 3, 1.06 * known.fx, 0.15, views=400,
                                   render_match_only=True)
    truth = (known.fx + known.fy) / 2
    assert abs(f - truth) < 0.5 * abs(1.06 * known.fx - truth)
    assert abs(cx - known.cx) < 12 and abs(cy - known.cy) < 12
    assert np.linalg.norm(rotvec_deg) < 2.0 and np.linalg.norm(t) < 0.07
