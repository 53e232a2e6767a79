"""Batched analytic ray intersections: convex polyhedra (boxes, gable roofs), capped vertical
cylinders, vertical-axis ellipsoids and the ground plane.

Every function takes R rays (origins ``o`` and unit directions ``d``, both (R, 3)) and K objects
and returns the distance to the nearest hit per ray, ``inf`` where nothing is hit. Objects that
move carry a velocity; ``dt`` (R,) is each ray's time relative to the objects' reference time, so
a moving object is intersected where it is when that ray is fired.
"""

from __future__ import annotations

import numpy as np

INF = np.inf
EPS = 1e-9


def box_planes(center, half, yaw) -> np.ndarray:
    """(K, 6, 4) half-spaces n . p <= c of yaw-rotated boxes; center (K, 3), half (K, 3)."""
    center, half = np.atleast_2d(center), np.atleast_2d(half)
    cy, sy = np.cos(yaw), np.sin(yaw)
    ax = np.stack([cy, sy, 0 * cy], -1)
    ay = np.stack([-sy, cy, 0 * cy], -1)
    az = np.broadcast_to(np.array([0.0, 0.0, 1.0]), ax.shape)
    planes = []
    for axis, h in ((ax, half[:, 0]), (ay, half[:, 1]), (az, half[:, 2])):
        c = (axis * center).sum(-1)
        planes.append(np.concatenate([axis, (c + h)[:, None]], -1))
        planes.append(np.concatenate([-axis, (-c + h)[:, None]], -1))
    return np.stack(planes, 1)


def gable_planes(center, half, yaw, base_z, ridge_height) -> np.ndarray:
    """(K, 6, 4) half-spaces of gable roofs: a triangular prism whose ridge runs along the box's
    x axis, from height base_z to base_z + ridge_height; half (K, 2) is the footprint."""
    center, half = np.atleast_2d(center), np.atleast_2d(half)
    base_z, ridge_height = np.asarray(base_z, float), np.asarray(ridge_height, float)
    cy, sy = np.cos(yaw), np.sin(yaw)
    ax = np.stack([cy, sy, 0 * cy], -1)
    ay = np.stack([-sy, cy, 0 * cy], -1)
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), ax.shape)
    cx = ax[:, 0] * center[:, 0] + ax[:, 1] * center[:, 1]
    cyy = ay[:, 0] * center[:, 0] + ay[:, 1] * center[:, 1]
    slope = ridge_height / half[:, 1]
    rows = [
        np.concatenate([ax, (cx + half[:, 0])[:, None]], -1),
        np.concatenate([-ax, (-cx + half[:, 0])[:, None]], -1),
        np.concatenate([-up, -base_z[:, None]], -1),
    ]
    top = base_z + ridge_height
    for sign in (1.0, -1.0):
        # z + sign * slope * (y - cy) <= top, written as n . p <= c
        n = up + sign * slope[:, None] * ay
        c = top + sign * slope * cyy
        rows.append(np.concatenate([n, c[:, None]], -1))
    rows.append(np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (len(center), 1)))  # padding: always in
    return np.stack(rows, 1)


def ray_convex(o, d, planes, velocity=None, dt=None) -> np.ndarray:
    """Nearest entry distance of each ray into any of the convex polyhedra ``planes`` (K, F, 4)."""
    if len(planes) == 0:
        return np.full(len(o), INF)
    n, c = planes[..., :3], planes[..., 3]
    num = c[None] - np.einsum("rj,kfj->rkf", o, n)  # (R, K, F)
    if velocity is not None:
        num = num + np.einsum("kfj,kj->kf", n, velocity)[None] * dt[:, None, None]
    den = np.einsum("rj,kfj->rkf", d, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / den
    t_in = np.where(den < -EPS, t, -INF).max(-1)
    t_out = np.where(den > EPS, t, INF).min(-1)
    parallel_out = ((np.abs(den) <= EPS) & (num < 0)).any(-1)
    hit = (t_in <= t_out) & (t_in > 0) & ~parallel_out
    return np.where(hit, t_in, INF).min(-1)


def ray_cylinders(o, d, center, radius, z0, z1, velocity=None, dt=None) -> np.ndarray:
    """Nearest hit on capped vertical cylinders (side and top): center (K, 2)."""
    if len(center) == 0:
        return np.full(len(o), INF)
    rel = o[:, None, :2] - center[None]  # (R, K, 2)
    if velocity is not None:
        rel = rel - velocity[None, :, :2] * dt[:, None, None]
    dxy = d[:, None, :2]
    a = (dxy**2).sum(-1)
    b = 2 * (rel * dxy).sum(-1)
    cc = (rel**2).sum(-1) - radius[None] ** 2
    disc = b * b - 4 * a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        z_side = o[:, None, 2] + t_side * d[:, None, 2]
        side = (disc > 0) & (a > EPS) & (t_side > 0) & (z_side >= z0) & (z_side <= z1)
        t_top = (z1[None] - o[:, None, 2]) / d[:, None, 2]
        p_top = rel + t_top[..., None] * dxy
        top = (t_top > 0) & ((p_top**2).sum(-1) <= radius[None] ** 2)
    t = np.minimum(np.where(side, t_side, INF), np.where(top, t_top, INF))
    return t.min(-1)


def ray_ellipsoids(o, d, center, radius, half_height) -> np.ndarray:
    """Nearest hit on ellipsoids with a vertical axis (tree crowns): center (K, 3)."""
    if len(center) == 0:
        return np.full(len(o), INF)
    scale = (radius / half_height)[None, :]  # stretch z so that the ellipsoid becomes a sphere
    rel = o[:, None, :] - center[None]
    rel = np.concatenate([rel[..., :2], rel[..., 2:] * scale[..., None]], -1)
    dd = np.broadcast_to(d[:, None, :], rel.shape)
    dd = np.concatenate([dd[..., :2], dd[..., 2:] * scale[..., None]], -1)
    a = (dd**2).sum(-1)
    b = 2 * (rel * dd).sum(-1)
    cc = (rel**2).sum(-1) - radius[None] ** 2
    disc = b * b - 4 * a * cc
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    return np.where((disc > 0) & (t > 0), t, INF).min(-1)


def ray_ground(o, d) -> np.ndarray:
    """Distance to the ground plane z = 0 for rays pointing down."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[:, 2] / d[:, 2]
    return np.where((d[:, 2] < -EPS) & (t > 0), t, INF)
