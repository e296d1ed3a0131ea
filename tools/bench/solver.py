"""`reloc bench solver`: latency of the pose solver plus ICP on 4,000 correspondences.

A synthetic room (walls, floor, furniture boxes; ~100k vertices) is ray-cast at 640 x 480 from
a handheld-like pose; ground-truth correspondences are corrupted with noise and outliers as
in `reloc eval --oracle`; each run times solve_pose (1024 hypotheses) and ICP (source points
from the depth + point-to-plane refinement) with a fresh seed. Prints the median over the runs.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--correspondences", type=int, default=4000)
    p.add_argument("--noise", type=float, default=0.01, help="metres on the camera points")
    p.add_argument("--outliers", type=float, default=0.5, help="fraction of wrong matches")
    p.add_argument("--runs", type=int, default=50, help="timed runs (at least 30 for the acceptance figure)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--score", choices=["msac", "inliers", "inverse_mse"], default="msac")
    p.add_argument("--out", help="also write the figures as JSON here")


def bench_room(subdivisions: int = 7):
    """(vertices (N, 3) float32, faces (M, 3) int32) of a 6 x 5 x 3 m room with furniture."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh()
    for size, origin, sub in (((6.0, 5.0, 3.0), (0, 0, 0), subdivisions), ((1.2, 0.6, 0.8), (1.0, 0.3, 0), 4),
                              ((0.6, 2.0, 1.8), (5.2, 2.5, 0), 4), ((1.5, 0.9, 0.75), (2.5, 2.0, 0), 4),
                              ((0.5, 0.5, 0.5), (2.9, 2.2, 0.75), 3)):
        box = o3d.geometry.TriangleMesh.create_box(*size)
        box.translate(np.asarray(origin, dtype=np.float64))
        mesh += box.subdivide_midpoint(sub)
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.int32)


def single_threaded_blas() -> None:
    """The solver's matrix products are tiny: OpenBLAS threads only contend for the cores (on
    a loaded machine a threaded product of that size is many times slower than a single-threaded
    one); a server runs one such solve per worker, so this is also how it should be deployed."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(limits=1, user_api="blas")


def run(args: argparse.Namespace) -> int:
    single_threaded_blas()
    from core.geometry import Intrinsics, look_at, rotation_error_deg
    from core.icp import IcpTarget, icp_source_points, refine_icp
    from core.ransac import RansacConfig, solve_pose
    from core.render import MeshRenderer
    from tools.eval.oracle import OracleConfig, oracle_correspondences

    vertices, faces = bench_room()
    intr = Intrinsics(525.0, 525.0, 320.0, 240.0, 640, 480)
    gt = look_at(np.array([4.6, 0.9, 1.5]), np.array([1.8, 3.2, 0.8]), np.array([0.0, 0.0, 1.0]))
    depth = MeshRenderer(vertices, faces).render(gt, intr).depth
    static = np.ones(len(vertices), bool)
    t0 = time.perf_counter()
    target = IcpTarget.from_mesh(vertices, faces)
    target_ms = (time.perf_counter() - t0) * 1000.0
    cfg = RansacConfig(score=args.score)
    corr = oracle_correspondences(vertices, static, depth, intr, gt,
                                  OracleConfig(noise=args.noise, outliers=args.outliers,
                                               max_correspondences=args.correspondences),
                                  np.random.default_rng(0))
    n = len(corr.camera_points)
    print(f"bench solver: {len(vertices)} vertices, {n} correspondences ({args.noise * 100:.1f} cm noise, "
          f"{args.outliers:.0%} outliers), {args.runs} runs; ICP target built once in {target_ms:.0f} ms")
    solve_ms, src_ms, icp_ms, total_ms, ok = [], [], [], [], []
    for i in range(args.warmup + args.runs):
        rng = np.random.default_rng(i)
        t = time.perf_counter()
        est = solve_pose(corr.camera_points, corr.world_points, corr.static, corr.weights, cfg, rng)
        t1 = time.perf_counter()
        src = icp_source_points(depth, intr, rng=rng)
        t2 = time.perf_counter()
        pose = est.world_from_camera
        if pose is not None:
            res = refine_icp(pose, src, target)
            pose = res.world_from_camera
        t3 = time.perf_counter()
        if i < args.warmup:
            continue
        solve_ms.append((t1 - t) * 1000.0)
        src_ms.append((t2 - t1) * 1000.0)
        icp_ms.append((t3 - t2) * 1000.0)
        total_ms.append((t3 - t) * 1000.0)
        ok.append(pose is not None and np.linalg.norm(pose[:3, 3] - gt[:3, 3]) < 0.05
                  and rotation_error_deg(pose[:3, :3], gt[:3, :3]) < 5.0)
    figures = {
        "correspondences": n, "runs": args.runs,
        "median_total_ms": float(np.median(total_ms)), "p90_total_ms": float(np.percentile(total_ms, 90)),
        "median_solve_pose_ms": float(np.median(solve_ms)), "median_icp_source_ms": float(np.median(src_ms)),
        "median_refine_icp_ms": float(np.median(icp_ms)), "pose_5cm_5deg": float(np.mean(ok)),
    }
    print(f"solve_pose {figures['median_solve_pose_ms']:.1f} ms, "
          f"ICP source points {figures['median_icp_source_ms']:.1f} ms, "
          f"refine_icp {figures['median_refine_icp_ms']:.1f} ms (medians)")
    print(f"solver + ICP: median {figures['median_total_ms']:.1f} ms, p90 {figures['p90_total_ms']:.1f} ms "
          f"over {args.runs} runs; Pose(5cm,5deg) {figures['pose_5cm_5deg']:.2f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(figures, f, indent=2)
    return 0
