"""Simulated LiDARs: a 2D push-broom scanner swept along the trajectory (as Oxford's SICK LMS-151)
and a rotating multi-beam LiDAR (as the in-house sets' Velodyne), ray-cast with occlusion, range
noise and dropped returns."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transloc3d.data.synth import geometry as G
from transloc3d.data.synth.city import Primitives
from transloc3d.errors import InputError


@dataclass
class SensorConfig:
    """The simulated LiDAR: push-broom or rotating, resolution, range, noise and dropouts."""

    kind: str = "pushbroom"  # or "rotating"
    height: float = 2.0
    max_range: float = 30.0
    range_noise: float = 0.02  # metres, standard deviation along the ray
    dropout: float = 0.03  # share of returns lost
    resolution_deg: float = 1.0  # angle between rays (push-broom) or azimuth step (rotating)
    fov_deg: float = 270.0  # push-broom field of view, centred on straight up
    tilt_deg: float = 10.0  # push-broom scan plane leaning forward from vertical
    scan_spacing: float = 0.25  # metres of trajectory between scans
    beams: int = 16  # rotating
    elevation_deg: tuple[float, float] = (-15.0, 12.0)  # rotating: lowest, highest beam


@dataclass
class Scene:
    """A run's primitives as arrays for the intersection routines."""

    planes: np.ndarray
    convex_xyr: np.ndarray
    convex_vel: np.ndarray
    cyl: np.ndarray
    cyl_vel: np.ndarray
    ell: np.ndarray

    @classmethod
    def from_primitives(cls, p: Primitives) -> Scene:
        return cls(
            np.array(p.convex).reshape(-1, 6, 4),
            np.array(p.convex_xy).reshape(-1, 3),
            np.array(p.convex_vel).reshape(-1, 3),
            np.array(p.cyl).reshape(-1, 5),
            np.array(p.cyl_vel).reshape(-1, 3),
            np.array(p.ell).reshape(-1, 5),
        )


def scan_directions(cfg: SensorConfig, heading: np.ndarray) -> np.ndarray:
    """(S, n, 3) unit ray directions of one scan at each heading (S,)."""
    f = np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], -1)
    left = np.stack([-np.sin(heading), np.cos(heading), np.zeros_like(heading)], -1)
    up = np.array([0.0, 0.0, 1.0])
    if cfg.kind == "pushbroom":
        half = np.radians(cfg.fov_deg / 2)
        theta = np.arange(-half, half + 1e-9, np.radians(cfg.resolution_deg))
        tilt = np.radians(cfg.tilt_deg)
        up_t = np.cos(tilt) * up + np.sin(tilt) * f  # (S, 3)
        return (
            np.cos(theta)[None, :, None] * up_t[:, None]
            + np.sin(theta)[None, :, None] * left[:, None]
        )
    if cfg.kind == "rotating":
        az = np.arange(0.0, 2 * np.pi, np.radians(cfg.resolution_deg))
        el = np.radians(np.linspace(*cfg.elevation_deg, cfg.beams))
        az, el = np.meshgrid(az, el)
        az, el = az.ravel(), el.ravel()
        ang = heading[:, None] + az[None]
        return np.stack(
            [
                np.cos(el) * np.cos(ang),
                np.cos(el) * np.sin(ang),
                np.broadcast_to(np.sin(el), ang.shape),
            ],
            -1,
        )
    raise InputError(f"sensor kind must be 'pushbroom' or 'rotating', got {cfg.kind!r}")


def _near(xy, r, vel, t_mid, span, pos, fwd, cfg: SensorConfig) -> np.ndarray:
    """Which objects can be hit from any sensor position of a chunk (conservative)."""
    if len(xy) == 0:
        return np.zeros(0, dtype=bool)
    c = xy + vel[:, :2] * t_mid
    reach = r + np.linalg.norm(vel[:, :2], axis=1) * span
    rel = c[None] - pos[:, None, :2]  # (S, K, 2)
    keep = (np.linalg.norm(rel, axis=-1) <= cfg.max_range + reach[None]).any(0)
    if cfg.kind == "pushbroom":
        # The scan plane contains the lateral axis: an object far ahead of or behind every scan
        # plane of the chunk cannot be hit (tilt lets a plane reach max_range * sin(tilt) ahead).
        along = np.abs((rel * fwd[:, None, :2]).sum(-1))
        slack = cfg.max_range * np.sin(np.radians(abs(cfg.tilt_deg))) + 0.5
        keep &= (along <= reach[None] + slack).any(0)
    return keep


def cast_chunk(scene: Scene, cfg: SensorConfig, pos, heading, times, rng) -> np.ndarray:
    """Ray-cast the scans at positions pos (S, 2) with headings (S,) fired at times (S,);
    returns the (m, 4) hits: x, y, z and the scan's index within the chunk."""
    dirs = scan_directions(cfg, heading)  # (S, n, 3)
    n = dirs.shape[1]
    origin = np.concatenate([pos, np.full((len(pos), 1), cfg.height)], 1)
    o = np.repeat(origin, n, 0)
    d = dirs.reshape(-1, 3)
    dt = np.repeat(times, n)
    t_mid, span = float(times.mean()), float(np.ptp(times) / 2 + 1e-6)
    fwd = np.stack([np.cos(heading), np.sin(heading)], -1)
    kc = _near(
        scene.convex_xyr[:, :2],
        scene.convex_xyr[:, 2],
        scene.convex_vel,
        t_mid,
        span,
        pos,
        fwd,
        cfg,
    )
    cyl = scene.cyl
    kz = _near(cyl[:, :2], cyl[:, 2], scene.cyl_vel, t_mid, span, pos, fwd, cfg)
    ell = scene.ell
    ke = _near(ell[:, :2], ell[:, 3], np.zeros((len(ell), 3)), t_mid, span, pos, fwd, cfg)
    vel_c = scene.convex_vel[kc]
    t = G.ray_convex(o, d, scene.planes[kc], vel_c if np.any(vel_c) else None, dt)
    cz = cyl[kz]
    vel_z = scene.cyl_vel[kz]
    t = np.minimum(t, G.ray_cylinders(o, d, cz[:, :2], cz[:, 2], cz[:, 3], cz[:, 4], vel_z, dt))
    ce = ell[ke]
    t = np.minimum(t, G.ray_ellipsoids(o, d, ce[:, :3], ce[:, 3], ce[:, 4]))
    t = np.minimum(t, G.ray_ground(o, d))
    hit = (t <= cfg.max_range) & (rng.random(len(t)) >= cfg.dropout)
    t = t[hit] + rng.normal(0.0, cfg.range_noise, int(hit.sum()))
    pts = o[hit] + t[:, None] * d[hit]
    scan = np.repeat(np.arange(len(pos)), n)[hit]
    return np.concatenate([pts, scan[:, None].astype(np.float64)], 1)
