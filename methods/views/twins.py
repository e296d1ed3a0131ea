"""The poses at which a box-like room's shell looks the same: its twins of a pose.

A frame that sees little but the shell of a rectangular room (walls, floor, ceiling, a corner)
fits the depth as well at the poses the rectangle's symmetries take it to: turned half a turn
about the room's centre, and turned a quarter turn about the point that maps one end of a wall
onto its other end (one corner onto the next). Retrieval may find only one of them, the wrong
one when the index holds no view near the true pose (a camera lower, higher or more tilted than
its views), and a margin over the verified candidates alone then calls the answer unambiguous.
`verify_poses` also verifies the answer's twins (`twin_turns` of the scene times the answer),
and the margin counts them: where the frame shows what tells the corners apart (furniture, a
door, a poster, a longer wall), the twins score worse and the margin stands.

The rectangle is the smallest one around the mesh's vertices seen along gravity. A scene that
is no such box (a real scan's irregular outline, an L-shaped flat) gets twins that fit nothing,
which leave the margin as it was.
"""
from __future__ import annotations

import numpy as np


def footprint_rectangle(points: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """(corner (3,), u (3,), v (3,), length along u, length along v): the smallest-area
    rectangle around points (N, 3) projected on the plane normal to `up`; its corner lies at
    the points' lowest height along up. u, v, up form a right-handed frame."""
    from scipy.spatial import ConvexHull

    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    seed = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, seed)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    pts = np.asarray(points, np.float64)
    flat = np.stack([pts @ e1, pts @ e2], axis=1)
    hull = flat[ConvexHull(flat).vertices]
    edges = np.roll(hull, -1, axis=0) - hull
    angles = np.unique(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2))
    best: tuple[float, float, np.ndarray, np.ndarray] | None = None
    for a in angles:   # the smallest rectangle has a side along an edge of the hull
        c, s = np.cos(a), np.sin(a)
        rot = np.array([[c, s], [-s, c]])
        q = hull @ rot.T
        lo, hi = q.min(axis=0), q.max(axis=0)
        area = float(np.prod(hi - lo))
        if best is None or area < best[0]:
            best = (area, a, lo, hi)
    assert best is not None
    _, a, lo, hi = best
    c, s = np.cos(a), np.sin(a)
    u = c * e1 + s * e2
    v = -s * e1 + c * e2
    corner = lo[0] * u + lo[1] * v + float((pts @ up).min()) * up
    return corner, u, v, float(hi[0] - lo[0]), float(hi[1] - lo[1])


def twin_turns(points: np.ndarray, up: np.ndarray, min_side: float = 1.0) -> np.ndarray:
    """(S, 4, 4) world transforms T, each taking a pose to one of its twins (T @ pose): half a
    turn about up through the footprint rectangle's centre, and a quarter turn either way about
    the point that maps the ends of each of its four walls onto each other (for a wall of
    length L, L / 2 in from its middle: the centre of the square of side L on it). Turns that
    coincide (a square room's) come once. None for a footprint with a side under min_side."""
    corner, u, v, length, width = footprint_rectangle(points, up)
    if min(length, width) < min_side:
        return np.zeros((0, 4, 4))
    up = np.cross(u, v)
    pivots: list[tuple[float, float, float]] = [(length / 2, width / 2, np.pi)]
    for a, b in ((length / 2, length / 2), (length / 2, width - length / 2),
                 (width / 2, width / 2), (length - width / 2, width / 2)):
        pivots += [(a, b, np.pi / 2), (a, b, -np.pi / 2)]
    out: list[np.ndarray] = []
    for a, b, angle in pivots:
        t = _turn_about(up, angle, corner + a * u + b * v)
        if not any(np.allclose(t, o, atol=1e-6) for o in out):
            out.append(t)
    return np.stack(out)


def _turn_about(axis: np.ndarray, angle: float, pivot: np.ndarray) -> np.ndarray:
    """(4, 4) rotation by angle (radians) about the unit axis through pivot."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    rot = np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = pivot - rot @ pivot
    return out
