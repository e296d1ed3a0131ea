from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core import ransac
from core.geometry import rotation_error_deg
from core.kabsch import kabsch, kabsch_batched
from core.ransac import PoseEstimate, RansacConfig, solve_pose, valid_triplets


def random_pose(rng: np.random.Generator) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    pose[:3, 3] = rng.uniform(-3, 3, 3)
    return pose


def make_problem(rng: np.random.Generator, n: int = 400, noise: float = 0.0, outliers: float = 0.0):
    """Camera points in a frustum-like volume, their world points, corrupted world points."""
    world_from_camera = random_pose(rng)
    cam = np.c_[rng.uniform(-1.5, 1.5, (n, 2)), rng.uniform(0.5, 4.0, n)]
    world = cam @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
    cam_noisy = cam + rng.normal(0.0, noise, cam.shape) if noise else cam
    bad = rng.choice(n, int(round(outliers * n)), replace=False)
    lo, hi = world.min(axis=0), world.max(axis=0)
    world = world.copy()
    world[bad] = rng.uniform(lo, hi, (len(bad), 3))
    return cam_noisy, world, world_from_camera


def pose_ok(est: PoseEstimate, gt: np.ndarray) -> bool:
    if est.world_from_camera is None:
        return False
    t = np.linalg.norm(est.world_from_camera[:3, 3] - gt[:3, 3])
    return t < 0.05 and rotation_error_deg(gt[:3, :3], est.world_from_camera[:3, :3]) < 5.0


def test_kabsch_exact_and_batched_shapes():
    rng = np.random.default_rng(0)
    pose = random_pose(rng)
    src = rng.normal(size=(2, 10, 3))
    dst = src @ pose[:3, :3].T + pose[:3, 3]
    out = kabsch_batched(src, dst)
    assert out.shape == (2, 4, 4)
    np.testing.assert_allclose(out[0], pose, atol=1e-10)
    np.testing.assert_allclose(kabsch(src[1], dst[1]), pose, atol=1e-10)
    assert np.allclose(out[:, 3], [0, 0, 0, 1])


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    mirrored = src * np.array([1.0, 1.0, -1.0])
    rot = kabsch(src, mirrored)[:3, :3]
    assert np.linalg.det(rot) == pytest.approx(1.0)


def test_noiseless_pose_exact():
    rng = np.random.default_rng(2)
    for _ in range(5):
        cam, world, gt = make_problem(rng, n=200)
        est = solve_pose(cam, world, np.ones(len(cam), bool), rng=rng)
        assert est.reason is None
        np.testing.assert_allclose(est.world_from_camera, gt, atol=1e-6)
        assert est.inliers == len(cam) and est.inlier_mask.all()
        assert est.inlier_rmse < 1e-6


def test_1cm_noise_50pct_outliers_200_trials():
    rng = np.random.default_rng(3)
    ok = [pose_ok(solve_pose(c, w, np.ones(len(c), bool), rng=rng), gt)
          for c, w, gt in (make_problem(rng, noise=0.01, outliers=0.5) for _ in range(200))]
    assert np.mean(ok) == 1.0


def test_80pct_outliers_at_least_95pct():
    rng = np.random.default_rng(4)
    ok = [pose_ok(solve_pose(c, w, np.ones(len(c), bool), rng=rng), gt)
          for c, w, gt in (make_problem(rng, noise=0.01, outliers=0.8) for _ in range(200))]
    assert np.mean(ok) >= 0.95


@pytest.mark.parametrize("score", ["msac", "inliers", "inverse_mse"])
def test_every_score_recovers_the_pose(score):
    rng = np.random.default_rng(5)
    cam, world, gt = make_problem(rng, noise=0.005, outliers=0.3)
    est = solve_pose(cam, world, np.ones(len(cam), bool), config=RansacConfig(score=score), rng=rng)
    assert pose_ok(est, gt)


def test_unknown_score_is_an_error():
    rng = np.random.default_rng(6)
    cam, world, _ = make_problem(rng, n=50)
    with pytest.raises(ValueError, match="score"):
        solve_pose(cam, world, np.ones(50, bool), config=RansacConfig(score="nope"))


def test_movable_points_never_vote():
    rng = np.random.default_rng(7)
    cam, world, gt = make_problem(rng, n=300, noise=0.005)
    static = np.ones(300, bool)
    # Most points are movable and moved by a consistent rigid motion: a pose from them would
    # be wrong, and they dominate in number.
    static[:200] = False
    moved = random_pose(rng)
    world[:200] = world[:200] @ moved[:3, :3].T + moved[:3, 3]
    est = solve_pose(cam, world, static, rng=rng)
    assert pose_ok(est, gt)
    assert not est.inlier_mask[:200].any()


def test_weights_help_sampling_under_heavy_outliers():
    rng = np.random.default_rng(8)
    cam, world, gt = make_problem(rng, n=1000, noise=0.005)
    bad = rng.choice(1000, 950, replace=False)
    world[bad] = rng.uniform(world.min(0), world.max(0), (950, 3))
    weights = np.ones(1000)
    weights[bad] = 0.2  # a routing confidence that is merely informative
    cfg = RansacConfig(max_draws=1024)
    hits_w = sum(pose_ok(solve_pose(cam, world, np.ones(1000, bool), weights, cfg, np.random.default_rng(s)), gt)
                 for s in range(10))
    assert hits_w >= 9


def test_same_seed_same_answer():
    rng = np.random.default_rng(9)
    cam, world, _ = make_problem(rng, noise=0.01, outliers=0.5)
    a = solve_pose(cam, world, np.ones(len(cam), bool), rng=np.random.default_rng(1))
    b = solve_pose(cam, world, np.ones(len(cam), bool), rng=np.random.default_rng(1))
    np.testing.assert_array_equal(a.world_from_camera, b.world_from_camera)


@pytest.mark.parametrize("n", [0, 1, 2])
def test_fewer_than_3_points_is_nan(n):
    rng = np.random.default_rng(10)
    est = solve_pose(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), np.ones(n, bool))
    assert est.world_from_camera is None and est.reason == "too_few_correspondences"
    assert est.inlier_mask is None


def test_all_movable_is_nan():
    rng = np.random.default_rng(11)
    cam, world, _ = make_problem(rng, n=100)
    est = solve_pose(cam, world, np.zeros(100, bool))
    assert est.world_from_camera is None and est.reason == "too_few_correspondences"


def test_non_finite_points_are_not_usable():
    rng = np.random.default_rng(12)
    cam, world, _ = make_problem(rng, n=10)
    cam[:8] = np.nan
    est = solve_pose(cam, world, np.ones(10, bool))
    assert est.reason == "too_few_correspondences"


def test_collinear_input_is_nan():
    rng = np.random.default_rng(13)
    s = rng.uniform(0, 3, 100)
    cam = np.c_[s, 2 * s, 0.5 + s]
    pose = random_pose(rng)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    est = solve_pose(cam, world, np.ones(100, bool))
    assert est.world_from_camera is None and est.reason == "no_hypothesis"


def test_coincident_points_are_nan():
    est = solve_pose(np.ones((50, 3)), np.zeros((50, 3)), np.ones(50, bool))
    assert est.reason == "no_hypothesis"


def test_pure_noise_gives_low_inliers_or_no_hypothesis():
    rng = np.random.default_rng(14)
    cam = rng.uniform(-2, 2, (300, 3))
    world = rng.uniform(-2, 2, (300, 3))
    est = solve_pose(cam, world, np.ones(300, bool), config=RansacConfig(min_inliers=20), rng=rng)
    assert est.world_from_camera is None and est.reason in ("low_inliers", "no_hypothesis")


def test_mismatched_lengths_are_a_caller_error():
    with pytest.raises(ValueError):
        solve_pose(np.zeros((5, 3)), np.zeros((4, 3)), np.ones(5, bool))


def test_valid_triplets_rejects_non_rigid():
    cfg = RansacConfig()
    cam = np.array([[[0, 0, 1], [1, 0, 1], [0, 1, 1]]], dtype=float)
    np.testing.assert_array_equal(valid_triplets(cam, cam + 5.0, cfg), [True])
    stretched = cam * np.array([2.0, 1.0, 1.0])
    np.testing.assert_array_equal(valid_triplets(cam, stretched, cfg), [False])
    close = cam * 0.05
    np.testing.assert_array_equal(valid_triplets(close, close, cfg), [False])


def test_paper_configuration_solves_clean_input():
    rng = np.random.default_rng(15)
    cam, world, gt = make_problem(rng, n=200, noise=0.002)
    est = solve_pose(cam, world, np.ones(200, bool), config=RansacConfig.paper(), rng=rng)
    assert pose_ok(est, gt) and est.hypotheses <= 1024


def _same_estimate(a: PoseEstimate, b: PoseEstimate) -> bool:
    def same(x, y):
        return (x is None and y is None) or (x is not None and y is not None and np.array_equal(x, y, equal_nan=True))
    return (same(a.world_from_camera, b.world_from_camera) and same(a.inlier_mask, b.inlier_mask)
            and same(a.inlier_rmse, b.inlier_rmse) and same(a.score, b.score)
            and (a.inliers, a.reason, a.static_count, a.hypotheses)
            == (b.inliers, b.reason, b.static_count, b.hypotheses))


@pytest.mark.parametrize("outliers", [0.5, 0.9, 0.95])
@pytest.mark.parametrize("config", [RansacConfig(), RansacConfig(confidence=1.0), RansacConfig.paper(),
                                    RansacConfig(attempts=40, chunk=7)])
def test_drawing_in_blocks_gives_the_chunk_by_chunk_result(monkeypatch, outliers, config):
    """Same estimate, and the generator left where chunk-by-chunk drawing leaves it (callers
    draw on from it), also when the loop stops inside a block."""
    rng = np.random.default_rng(16)
    cam, world, _ = make_problem(rng, n=1500, noise=0.01, outliers=outliers)
    weights = rng.uniform(0.2, 1.0, len(cam))
    for w in (None, weights):
        results = []
        for block in (1, ransac._MAX_BLOCK_CHUNKS):
            monkeypatch.setattr(ransac, "_MAX_BLOCK_CHUNKS", block)
            gen = np.random.default_rng(3)
            results.append((solve_pose(cam, world, np.ones(len(cam), bool), w, config, gen), gen.bit_generator.state))
        (a, state_a), (b, state_b) = results
        assert _same_estimate(a, b) and state_a == state_b


@pytest.mark.parametrize("kind", ["uniform", "spread", "concentrated"])
def test_triplet_sampler_is_inverse_cdf_sampling_and_sequential(kind):
    rng = np.random.default_rng(17)
    n = 3000
    p = {"uniform": np.ones(n), "spread": rng.uniform(0.01, 1.0, n),
         "concentrated": np.where(rng.random(n) < 0.05, 1.0, 1e-12)}[kind]
    sampler = ransac.TripletSampler(n, p)
    cdf = np.cumsum(p)
    cdf /= cdf[-1]
    expected = np.minimum(np.searchsorted(cdf, np.random.default_rng(1).random((5000, 3)), side="right"), n - 1)
    gen = np.random.default_rng(1)
    np.testing.assert_array_equal(np.concatenate([sampler.draw(1000, gen), sampler.draw(4000, gen)]), expected)
    uniform = ransac.TripletSampler(n, None)
    a, b = np.random.default_rng(2), np.random.default_rng(2)
    np.testing.assert_array_equal(np.concatenate([uniform.draw(7, a), uniform.draw(300, a)]), uniform.draw(307, b))
    assert a.bit_generator.state == b.bit_generator.state


def test_screened_checks_agree_with_valid_triplets():
    """Including many triplets whose first pair is within a millimetre of the rigidity tolerance."""
    rng = np.random.default_rng(18)
    cfg = RansacConfig()
    cam = rng.uniform(-2.0, 2.0, (400, 3))
    world = cam * rng.choice([1.0, 1.02, 1.05, 1.1], (400, 1)) + rng.normal(0.0, 0.02, (400, 3))
    tri = rng.integers(0, 400, (20000, 3))
    expected = valid_triplets(cam[tri], world[tri], cfg)
    assert 0 < expected.sum() < len(tri)
    np.testing.assert_array_equal(ransac._valid_indices(cam, world, tri, cfg), expected)


def test_several_poses_of_a_frame_that_fits_two_places():
    """Two rigid motions in one set of correspondences (a repeated structure): the best pose
    and the other place, both found by one RANSAC; the first is solve_pose's answer."""
    rng = np.random.default_rng(5)
    cam, world, gt = make_problem(rng, n=300)
    other = random_pose(rng)
    half = np.arange(len(cam)) < 120
    world[half] = cam[half] @ other[:3, :3].T + other[:3, 3]
    args = (cam, world, np.ones(len(cam), bool))
    poses = ransac.solve_poses(*args, rng=np.random.default_rng(0), count=3)
    best = solve_pose(*args, rng=np.random.default_rng(0))
    np.testing.assert_allclose(poses[0].world_from_camera, best.world_from_camera)
    assert pose_ok(poses[0], gt) and len(poses) >= 2
    assert any(pose_ok(p, other) for p in poses[1:])
    # every pose after the first is another place
    for p in poses[1:]:
        assert np.linalg.norm(p.world_from_camera[:3, 3] - gt[:3, 3]) > 0.3 or \
            rotation_error_deg(p.world_from_camera[:3, :3], gt[:3, :3]) > 15.0


def test_one_place_gives_one_pose():
    rng = np.random.default_rng(6)
    cam, world, _ = make_problem(rng, n=200, noise=0.01)
    poses = ransac.solve_poses(cam, world, np.ones(len(cam), bool), rng=rng, count=4)
    assert len(poses) == 1 and poses[0].reason is None


def test_several_poses_of_nothing_is_one_failure():
    poses = ransac.solve_poses(np.zeros((2, 3)), np.zeros((2, 3)), np.ones(2, bool), count=4)
    assert len(poses) == 1 and poses[0].reason == "too_few_correspondences"
