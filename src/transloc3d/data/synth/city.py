"""A procedural city on a street grid, the route the vehicle drives, and what changes per run.

World frame: x = east, y = north, z = up, metres, ground at z = 0. Blocks of ``pitch`` metres sit
between streets; their sides are lined with buildings of very different sizes (sheds, houses with
gable roofs, long blocks, towers, walls, gaps with trees); the sidewalks carry poles, trees and
parking slots. Each run sees the same static city with changes (parked cars moved, some trees and
poles gone) and its own moving cars and pedestrians.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from transloc3d.data.synth.geometry import box_planes, gable_planes
from transloc3d.errors import InputError

FRONT = 8.0  # street centreline to the building frontage line, metres
LANE = 1.8  # lane centre offset from the street centreline
PARKING = 4.6
SIDEWALK = 6.2

# Building types: probability, length, depth, height ranges (metres)
BUILDING_TYPES = {
    "shed": (0.15, (2.5, 4.5), (2.5, 4.0), (2.2, 3.0)),
    "house": (0.30, (7.0, 12.0), (7.0, 10.0), (4.5, 7.0)),
    "block": (0.15, (20.0, 45.0), (12.0, 20.0), (9.0, 18.0)),
    "tower": (0.07, (10.0, 16.0), None, (25.0, 45.0)),
    "wall": (0.13, (8.0, 25.0), (0.3, 0.3), (1.2, 2.5)),
    "gap": (0.20, (4.0, 12.0), None, None),
}


@dataclass
class CityConfig:
    """The street grid of the synthetic city and the density of its objects."""

    blocks_x: int = 3
    blocks_y: int = 2
    pitch: float = 80.0
    route_edges: int = 6
    northing0: float = 5_000_000.0  # where the world origin lies in map coordinates
    easting0: float = 500_000.0
    tree_keep: float = 0.9  # probability that a tree is there in a given run
    pole_keep: float = 0.95
    parking_occupancy: float = 0.6
    moving_cars_per_100m: float = 2.0
    pedestrians_per_100m: float = 3.0


@dataclass
class Primitives:
    """Ray-castable shapes; ``tag`` groups the primitives of one object (for per-run changes)."""

    convex: list[np.ndarray] = field(default_factory=list)  # (6, 4) planes each
    convex_xy: list[tuple[float, float, float]] = field(default_factory=list)  # x, y, bound r
    convex_kind: list[str] = field(default_factory=list)
    convex_vel: list[tuple[float, float, float]] = field(default_factory=list)
    cyl: list[tuple[float, float, float, float, float]] = field(default_factory=list)  # x,y,r,z0,z1
    cyl_kind: list[str] = field(default_factory=list)
    cyl_vel: list[tuple[float, float, float]] = field(default_factory=list)
    ell: list[tuple[float, float, float, float, float]] = field(default_factory=list)  # x,y,z,r,hh
    ell_kind: list[str] = field(default_factory=list)

    def add_box(self, x, y, yaw, length, depth, z0, z1, kind, vel=(0.0, 0.0, 0.0)):
        half = np.array([[length / 2, depth / 2, (z1 - z0) / 2]])
        self.convex.append(box_planes(np.array([[x, y, (z0 + z1) / 2]]), half, np.array([yaw]))[0])
        self.convex_xy.append((x, y, float(np.hypot(length, depth) / 2)))
        self.convex_kind.append(kind)
        self.convex_vel.append(vel)

    def add_gable(self, x, y, yaw, length, depth, z0, ridge, kind):
        half = np.array([[length / 2, depth / 2]])
        planes = gable_planes(np.array([[x, y]]), half, np.array([yaw]), [z0], [ridge])[0]
        self.convex.append(planes)
        self.convex_xy.append((x, y, float(np.hypot(length, depth) / 2)))
        self.convex_kind.append(kind)
        self.convex_vel.append((0.0, 0.0, 0.0))

    def add_cylinder(self, x, y, r, z0, z1, kind, vel=(0.0, 0.0, 0.0)):
        self.cyl.append((x, y, r, z0, z1))
        self.cyl_kind.append(kind)
        self.cyl_vel.append(vel)

    def add_tree(self, x, y, rng):
        trunk = rng.uniform(2.0, 3.5)
        crown_r, crown_h = rng.uniform(1.5, 3.0), rng.uniform(1.5, 3.0)
        self.add_cylinder(x, y, rng.uniform(0.15, 0.3), 0.0, trunk + crown_h, "tree")
        self.ell.append((x, y, trunk + crown_h, crown_r, crown_h))
        self.ell_kind.append("tree")

    def add_car(self, x, y, yaw, rng, kind, vel=(0.0, 0.0, 0.0)):
        length, width = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9)
        self.add_box(x, y, yaw, length, width, 0.2, 1.0, kind, vel)
        self.add_box(x, y, yaw, length * 0.55, width * 0.9, 1.0, rng.uniform(1.4, 1.6), kind, vel)


@dataclass
class City:
    """A generated city: its static objects and the route every run drives."""

    config: CityConfig
    static: Primitives  # buildings
    trees: list[tuple[float, float, int]]  # x, y, seed: present or not per run
    poles: list[tuple[float, float, float, float]]  # x, y, r, height
    parking: list[tuple[float, float, float]]  # x, y, yaw of each slot
    route: np.ndarray  # (m, 2) grid intersections visited, world xy
    footprints: list[tuple[str, np.ndarray]]  # kind, (4, 2) corners: for the preview


def _corners(x, y, yaw, length, depth) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [length / 2, depth / 2]
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def _random_route(cfg: CityConfig, rng: np.random.Generator) -> np.ndarray:
    """A self-avoiding walk of route_edges streets over the grid intersections."""
    nx, ny = cfg.blocks_x + 1, cfg.blocks_y + 1
    for _ in range(1000):
        node = (int(rng.integers(nx)), int(rng.integers(ny)))
        path = [node]
        while len(path) <= cfg.route_edges:
            x, y = path[-1]
            steps = [(x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)]
            steps = [s for s in steps if 0 <= s[0] < nx and 0 <= s[1] < ny and s not in path]
            if not steps:
                break
            path.append(steps[int(rng.integers(len(steps)))])
        if len(path) == cfg.route_edges + 1:
            return np.array(path, dtype=np.float64) * cfg.pitch
    raise InputError(
        f"no route of {cfg.route_edges} streets fits a {cfg.blocks_x} x {cfg.blocks_y} grid"
    )


def _line_block_side(prims: Primitives, foot, rng, start, tangent, inward, length, trees):
    """Fill one side of a block with a row of buildings, walls and gaps."""
    yaw = float(np.arctan2(tangent[1], tangent[0]))
    kinds = list(BUILDING_TYPES)
    probs = np.array([BUILDING_TYPES[k][0] for k in kinds])
    u = rng.uniform(0.0, 3.0)
    max_depth = 0.5 * (length + 2 * 1.0) - 1.0
    while u < length - 2.5:
        kind = kinds[int(rng.choice(len(kinds), p=probs / probs.sum()))]
        _, lr, dr, hr = BUILDING_TYPES[kind]
        run = min(rng.uniform(*lr), length - u)
        if kind == "gap":
            for _ in range(int(rng.integers(0, 3))):
                p = start + (u + rng.uniform(0, run)) * tangent + rng.uniform(2, 8) * inward
                trees.append((float(p[0]), float(p[1]), int(rng.integers(2**31))))
            u += run
            continue
        depth = min(run if dr is None else rng.uniform(*dr), max_depth)
        setback = rng.uniform(0.0, 1.0) if kind == "wall" else rng.uniform(0.0, 4.0)
        c = start + (u + run / 2) * tangent + (setback + depth / 2) * inward
        height = rng.uniform(*hr)
        prims.add_box(c[0], c[1], yaw, run, depth, 0.0, height, kind)
        foot.append((kind, _corners(c[0], c[1], yaw, run, depth)))
        if kind in ("house", "shed") and rng.random() < (0.8 if kind == "house" else 0.5):
            # Ridge along the longer side of the footprint, as most gable roofs are.
            along = run >= depth
            r_yaw = yaw if along else yaw + np.pi / 2
            r_len, r_dep = (run, depth) if along else (depth, run)
            ridge = rng.uniform(0.25, 0.45) * r_dep
            prims.add_gable(c[0], c[1], r_yaw, r_len, r_dep, height, ridge, "roof")
        u += run + rng.uniform(0.0, 2.5)


def build_city(cfg: CityConfig, seed: int) -> City:
    """The static city and the route for a seed (the same for every run)."""
    rng = np.random.default_rng([seed, 0xC17])
    prims, foot, trees, poles, parking = Primitives(), [], [], [], []
    p = cfg.pitch
    side = p - 2 * FRONT
    for i in range(cfg.blocks_x):
        for j in range(cfg.blocks_y):
            x0, y0 = i * p + FRONT, j * p + FRONT
            corners = [np.array(c) for c in ((x0, y0), (x0 + side, y0), (x0 + side, y0 + side))]
            corners.append(np.array((x0, y0 + side)))
            for k in range(4):
                a, b = corners[k], corners[(k + 1) % 4]
                t = (b - a) / side
                inward = np.array([-t[1], t[0]])  # corners run counter-clockwise
                _line_block_side(prims, foot, rng, a, t, inward, side, trees)
    # Sidewalk furniture along every street, both sides.
    edges = []
    for i in range(cfg.blocks_x + 1):
        for j in range(cfg.blocks_y + 1):
            if i < cfg.blocks_x:
                edges.append(((i * p, j * p), ((i + 1) * p, j * p)))
            if j < cfg.blocks_y:
                edges.append(((i * p, j * p), (i * p, (j + 1) * p)))
    for a, b in edges:
        a, b = np.array(a, float), np.array(b, float)
        t = (b - a) / p
        n = np.array([-t[1], t[0]])
        yaw = float(np.arctan2(t[1], t[0]))
        for sgn in (1.0, -1.0):
            u = rng.uniform(8.0, 20.0)
            while u < p - 8.0:
                q = a + u * t + sgn * SIDEWALK * n
                poles.append((q[0], q[1], rng.uniform(0.08, 0.15), rng.uniform(4.0, 8.0)))
                u += rng.uniform(18.0, 30.0)
            u = rng.uniform(8.0, 14.0)
            while u < p - 8.0:
                if rng.random() < 0.6:
                    q = a + u * t + sgn * (SIDEWALK + 0.6) * n
                    trees.append((float(q[0]), float(q[1]), int(rng.integers(2**31))))
                u += rng.uniform(8.0, 20.0)
            u = 10.0
            while u < p - 10.0:
                if rng.random() < 0.7:  # some stretches have no parking
                    q = a + u * t + sgn * PARKING * n
                    parking.append((float(q[0]), float(q[1]), yaw))
                u += 6.5
    route = _random_route(cfg, rng)
    return City(cfg, prims, trees, poles, parking, route, foot)


def densify_route(route: np.ndarray, step: float, smooth: float = 12.0) -> np.ndarray:
    """Points every ``step`` metres along the route polyline, corners rounded by a moving average
    over ``smooth`` metres (a car does not turn on the spot)."""
    seg = np.diff(route, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    s = np.arange(0.0, lengths.sum(), step)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    pts = route[k] + seg[k] * ((s - cum[k]) / lengths[k])[:, None]
    w = max(1, int(round(smooth / step)))
    pad = np.concatenate([np.repeat(pts[:1], w, 0), pts, np.repeat(pts[-1:], w, 0)])
    kernel = np.ones(2 * w + 1) / (2 * w + 1)
    return np.stack([np.convolve(pad[:, i], kernel, mode="valid") for i in range(2)], 1)


def run_world(city: City, rng: np.random.Generator, path: np.ndarray, speed: float) -> Primitives:
    """The primitives one run sees: the static city, this run's trees, poles and parked cars,
    and moving cars and pedestrians met along ``path`` (xy every few decimetres)."""
    cfg = city.config
    prims = Primitives()
    for name in ("convex", "convex_xy", "convex_kind", "convex_vel"):
        getattr(prims, name).extend(getattr(city.static, name))
    for x, y, tseed in city.trees:
        if rng.random() < cfg.tree_keep:
            prims.add_tree(x, y, np.random.default_rng(tseed))  # same tree whenever present
    for x, y, r, h in city.poles:
        if rng.random() < cfg.pole_keep:
            prims.add_cylinder(x, y, r, 0.0, h, "pole")
    for x, y, yaw in city.parking:
        if rng.random() < cfg.parking_occupancy:
            j = rng.uniform(-0.6, 0.6)
            prims.add_car(x + j * np.cos(yaw), y + j * np.sin(yaw), yaw, rng, "parked car")
    # Moving objects are placed where the vehicle meets them: at arc position s the vehicle is
    # there at time s / speed, and the object is near it then.
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    length = float(seg.sum())
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    normal = np.stack([-tang[:, 1], tang[:, 0]], 1)
    for count, kind in (
        (cfg.moving_cars_per_100m, "moving car"),
        (cfg.pedestrians_per_100m, "pedestrian"),
    ):
        for _ in range(rng.poisson(count * length / 100.0)):
            k = int(np.searchsorted(cum, rng.uniform(0, length)))
            k = min(k, len(path) - 1)
            t_meet = cum[k] / speed
            if kind == "moving car":
                lateral = LANE * rng.choice([-1.0, 1.0])  # oncoming or the vehicle's own lane
                v = tang[k] * rng.uniform(4.0, 12.0) * rng.choice([-1.0, 1.0])
            else:
                lateral = rng.choice([-1.0, 1.0]) * rng.uniform(5.4, 7.2)
                v = tang[k] * rng.uniform(0.8, 1.6) * rng.choice([-1.0, 1.0])
            p = path[k] + lateral * normal[k] + rng.uniform(-5, 5) * tang[k]
            # Position at time 0 such that it is at p at t_meet.
            p0 = p - v * t_meet
            vel = (float(v[0]), float(v[1]), 0.0)
            if kind == "moving car":
                yaw = float(np.arctan2(v[1], v[0]))
                prims.add_car(p0[0], p0[1], yaw, rng, kind, vel)
            else:
                prims.add_cylinder(p0[0], p0[1], 0.25, 0.0, rng.uniform(1.5, 1.9), kind, vel)
    return prims
