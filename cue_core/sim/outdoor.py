"""Outdoor streets: road with parking strips and curbs, sidewalks, terrain, buildings with
recesses, fences, irregular vegetation, trees, poles with signs, parked cars in rows, trucks,
vans, two-wheelers, people and riders.

Ambiguity on purpose: road, parking and other-ground are flat at the same height (parking is set
apart only by a painted line, other-ground by a low island); the sidewalk only by a curb; grass
(terrain) rolls into low bushes (vegetation); vans sit between cars and trucks; riders are people
on bikes; trunks, poles and sign posts are thin vertical cylinders. The ``shifted`` variant uses
other proportions (wider roads, taller buildings, boxier cars, other tree shapes).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cue_core.data.classes import OUTDOOR
from cue_core.sim.config import SceneConfig
from cue_core.sim.scene import MeshBuilder, Scene, rot_z

__all__ = ["make_street"]

C = {name: i for i, name in enumerate(OUTDOOR.names)}

# LiDAR reflectivity per class (mean, spread) for ``appearance == "ambiguous"``: overlapping on
# purpose.
_REFL = {
    "road": (0.15, 0.06), "parking": (0.17, 0.06), "sidewalk": (0.25, 0.08),
    "other-ground": (0.22, 0.08), "building": (0.35, 0.15), "fence": (0.35, 0.15),
    "vegetation": (0.45, 0.12), "trunk": (0.35, 0.1), "terrain": (0.4, 0.12),
    "pole": (0.4, 0.15), "traffic-sign": (0.85, 0.1), "car": (0.4, 0.2), "truck": (0.4, 0.2),
    "other-vehicle": (0.4, 0.2), "bicycle": (0.3, 0.15), "motorcycle": (0.35, 0.15),
    "person": (0.3, 0.1), "bicyclist": (0.3, 0.1), "motorcyclist": (0.3, 0.1),
}
# For ``SceneConfig.appearance == "distinct"``: typical 905 nm remissions per class (dark asphalt,
# lighter paved parking, concrete, gravel, grass and leaves bright in the near infrared,
# retro-reflective signs), narrower spreads; the incidence and range falloff still mix them.
_DISTINCT_REFL = {
    "road": (0.10, 0.03), "parking": (0.28, 0.04), "sidewalk": (0.45, 0.04),
    "other-ground": (0.36, 0.04), "building": (0.55, 0.06), "fence": (0.40, 0.05),
    "vegetation": (0.80, 0.05), "trunk": (0.30, 0.04), "terrain": (0.68, 0.04),
    "pole": (0.50, 0.05), "traffic-sign": (0.95, 0.03), "car": (0.22, 0.05),
    "truck": (0.60, 0.05), "other-vehicle": (0.42, 0.05), "bicycle": (0.35, 0.05),
    "motorcycle": (0.15, 0.04), "person": (0.65, 0.05), "bicyclist": (0.75, 0.04),
    "motorcyclist": (0.55, 0.04),
}
# Revision 2 of the distinct table (``SceneConfig.distinct_revision``): the classes that stayed
# near 0 IoU moved apart from the neighbours they were taken for: light gravel and paved
# islands (other-ground) bright against the concrete they lie in, dark (painted, wooden)
# fences, riders in high-visibility (bicyclists) or dark leather (motorcyclists) clothing.
_DISTINCT_REFL_2 = {**_DISTINCT_REFL, "other-ground": (0.80, 0.04), "fence": (0.28, 0.04),
                    "bicyclist": (0.85, 0.04), "motorcyclist": (0.42, 0.04)}


class _Street:
    def __init__(self, rng: np.random.Generator, cfg: SceneConfig) -> None:
        self.rng = rng
        self.cfg = cfg
        self.shifted = cfg.variant == "shifted"
        self.b = MeshBuilder("outdoor")
        self.L = cfg.street_length

    def u(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(min(lo, hi), max(lo, hi)))

    def inst(self, name: str) -> int:
        table = _REFL
        if self.cfg.appearance == "distinct":
            table = _DISTINCT_REFL if self.cfg.distinct_revision == 1 else _DISTINCT_REFL_2
        m, s = table[name]
        return self.b.new_instance(C[name], float(np.clip(self.rng.normal(m, s), 0.02, 1.0)))

    def count(self, mean_per_100m: float, small: bool = False) -> int:
        """How many objects on this street, ``mean_per_100m`` on average (``small``: one of the
        classes with few points, scaled by ``SceneConfig.small_objects``)."""
        k = self.cfg.small_objects if small else 1.0
        return int(self.rng.poisson(mean_per_100m * self.L / 100 * self.cfg.furniture_density
                                    * k))


def _ground(s: _Street, name: str, y0: float, y1: float, z: float, rough: float = 0.0) -> None:
    inst = s.inst(name)
    if rough > 0:
        nx, ny = max(2, int(s.L / 2)), max(2, int(abs(y1 - y0) / 1.0) + 1)
        zz = z + rough * s.rng.normal(size=(ny, nx))
        zz[:, :] = (zz + np.roll(zz, 1, 1) + np.roll(zz, 1, 0)) / 3
        s.b.heightfield(-s.L / 2, s.L / 2, y0, y1, zz, inst)
    else:
        s.b.box((0, (y0 + y1) / 2, z - 0.1), (s.L, abs(y1 - y0), 0.2), inst, bottom=False)


def _car(s: _Street, x: float, y: float, yaw: float, z: float = 0.0) -> None:
    inst = s.inst("car")
    length, w = s.u(3.8, 4.9), s.u(1.65, 1.9)
    hb, hc = s.u(0.55, 0.8), s.u(0.45, 0.6)
    if s.shifted:
        hb += 0.2
    o = np.array([x, y, z])
    R = rot_z(yaw)
    s.b.box(o + [0, 0, 0.3 + hb / 2], (length, w, hb), inst, yaw)
    cab = s.u(0.45, 0.65) * length
    s.b.box(o + R @ [s.u(-0.3, 0.1) * length / 2, 0, 0] + [0, 0, 0.3 + hb + hc / 2],
            (cab, w * 0.9, hc), inst, yaw)
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = o + R @ [sx * length * 0.32, sy * (w / 2 - 0.1), 0.32]
            s.b.cylinder(c, 0.32, 0.22, inst, segments=10, axis="y", yaw=yaw)


def _truck(s: _Street, x: float, y: float, yaw: float, name: str = "truck") -> None:
    inst = s.inst(name)
    o = np.array([x, y, 0.0])
    R = rot_z(yaw)
    if name == "truck":
        length, w, h = s.u(6.0, 10.0), s.u(2.3, 2.55), s.u(2.6, 3.6)
        cab = 2.0
        s.b.box(o + R @ [-cab / 2, 0, 0] + [0, 0, 0.8 + (h - 0.8) / 2],
                (length - cab, w, h - 0.8), inst, yaw)
        s.b.box(o + R @ [(length - cab) / 2, 0, 0] + [0, 0, 0.5 + 1.1], (cab, w, 2.2), inst, yaw)
    else:  # other-vehicle: vans and buses
        length = s.u(4.8, 6.0) if s.rng.random() < 0.6 else s.u(9.0, 12.0)
        w, h = s.u(1.9, 2.5), s.u(1.9, 2.4) if length < 7 else s.u(2.9, 3.2)
        s.b.box(o + [0, 0, 0.35 + (h - 0.35) / 2], (length, w, h - 0.35), inst, yaw)
    for sx in (-0.35, 0.35):
        for sy in (-1, 1):
            c = o + R @ [sx * length, sy * (w / 2 - 0.15), 0.45]
            s.b.cylinder(c, 0.45, 0.3, inst, segments=10, axis="y", yaw=yaw)


def _two_wheeler(s: _Street, o: np.ndarray, yaw: float, inst: int, motor: bool,
                 label: int | None = None) -> None:
    R = rot_z(yaw)
    wr = s.u(0.3, 0.36)
    base = 0.9 if motor else 0.55
    for sx in (-1, 1):  # wheels: thin discs, frame: thin bars
        s.b.cylinder(o + R @ [sx * base, 0, wr], wr, 0.06 if not motor else 0.14, inst,
                     segments=12, axis="y", yaw=yaw, label=label)
    if motor:
        s.b.box(o + [0, 0, 0.65], (1.2, 0.45, 0.45), inst, yaw, label=label)
    else:
        s.b.box(o + [0, 0, 0.7], (1.0, 0.04, 0.04), inst, yaw, label=label)
        s.b.box(o + R @ [-0.2, 0, 0] + [0, 0, 0.55], (0.04, 0.04, 0.5), inst, yaw, label=label)
        s.b.box(o + R @ [0.45, 0, 0] + [0, 0, 0.75], (0.04, 0.5, 0.04), inst, yaw, label=label)


def _person(s: _Street, o: np.ndarray, inst: int, seated: bool = False, yaw: float = 0.0) -> None:
    height = s.u(1.5, 1.95)
    legs = 0.47 * height
    base = o + ([0, 0, 0.55] if seated else [0, 0, 0])
    if not seated:
        for sy in (-1, 1):
            s.b.box(base + rot_z(yaw) @ [0, sy * 0.1, legs / 2], (0.14, 0.13, legs), inst, yaw,
                    bottom=False)
    torso = 0.33 * height
    s.b.box(base + [0, 0, legs + torso / 2], (s.u(0.22, 0.32), s.u(0.38, 0.5), torso), inst, yaw)
    s.b.blob(base + [0, 0, legs + torso + 0.12], (0.1, 0.09, 0.12), inst, s.rng, 0.05,
             resolution=4)


def _tree(s: _Street, x: float, y: float) -> None:
    trunk = s.inst("trunk")
    th, tr = s.u(1.8, 4.0), s.u(0.08, 0.3)
    s.b.cylinder((x, y, 0.0), tr, th + 0.5, trunk, segments=8)
    crown = s.inst("vegetation")
    r = s.u(1.2, 3.0)
    if s.shifted and s.rng.random() < 0.5:  # conifer-like: tall, narrow
        s.b.blob((x, y, th + 1.5 * r), (r * 0.6, r * 0.6, 1.8 * r), crown, s.rng, 0.3)
    else:
        for _ in range(s.rng.integers(1, 4)):
            c = (x + s.u(-0.5, 0.5) * r, y + s.u(-0.5, 0.5) * r, th + r * s.u(0.6, 1.0))
            s.b.blob(c, (r * s.u(0.7, 1.1), r * s.u(0.7, 1.1), r * s.u(0.6, 0.9)), crown, s.rng,
                     0.35)


def _pole(s: _Street, x: float, y: float, sign: bool) -> None:
    inst = s.inst("pole")
    if sign:
        h, r = s.u(2.2, 3.2), s.u(0.03, 0.05)
    else:
        h, r = s.u(4.0, 8.0), s.u(0.06, 0.12)
    s.b.cylinder((x, y, 0.0), r, h, inst, segments=6)
    if not sign and s.rng.random() < 0.6:  # lamp arm
        s.b.box((x, y - np.sign(y) * 0.6, h - 0.1), (0.1, 1.2, 0.08), inst)
    if sign or s.rng.random() < 0.3:
        si = s.inst("traffic-sign")
        size = s.u(0.5, 0.9)
        zs = h - size / 2 if sign else s.u(2.3, 3.0)
        yaw = s.u(-0.4, 0.4) + (np.pi / 2 if s.rng.random() < 0.7 else 0.0)
        if s.rng.random() < 0.5:
            s.b.cylinder((x, y, zs), size / 2, 0.02, si, segments=12, axis="x", yaw=yaw)
        else:
            s.b.box((x, y, zs), (0.02, size, size), si, yaw)


def _building_row(s: _Street, side: int, y_front: float) -> None:
    x = -s.L / 2
    while x < s.L / 2:
        w = s.u(6.0, 20.0)
        if s.rng.random() < min(0.2 * s.cfg.small_objects, 0.3):  # gap: fence, bushes, a yard
            fence = s.inst("fence")
            h = s.u(0.8, 2.0)
            if s.rng.random() < 0.5:  # slatted fence: many thin boards
                for k in np.arange(x, x + w, s.u(0.12, 0.3)):
                    s.b.box((k, side * y_front, h / 2), (0.06, 0.03, h), fence, bottom=False)
                s.b.box((x + w / 2, side * y_front, h * 0.8), (w, 0.05, 0.08), fence)
            else:
                s.b.box((x + w / 2, side * y_front, h / 2), (w, 0.06, h), fence, bottom=False)
            if s.rng.random() < 0.6:
                veg = s.inst("vegetation")
                for k in np.arange(x + 0.5, x + w - 0.5, 1.2):
                    s.b.blob((k, side * (y_front + 0.8), s.u(0.4, 0.8)),
                             (s.u(0.6, 1.0), s.u(0.5, 0.8), s.u(0.5, 1.1)), veg, s.rng, 0.4)
            x += w
            continue
        inst = s.inst("building")
        hmax = 24.0 if s.shifted else 16.0
        h = s.u(4.0, hmax)
        setback = s.u(0.0, 1.5)
        depth = 10.0
        y = side * (y_front + setback + depth / 2)
        s.b.box((x + w / 2, y, h / 2), (w, depth, h), inst, bottom=False)
        n_rec = s.rng.integers(0, 3)
        for _ in range(n_rec):  # recesses (doorways) and protrusions (bays, balconies)
            rw = s.u(1.0, 3.0)
            rx = s.u(x + 0.5, x + w - rw - 0.5)
            if s.rng.random() < 0.5:
                s.b.box((rx + rw / 2, side * (y_front + setback - 0.4), s.u(2.5, h - 1) / 2 + 1),
                        (rw, 0.8, s.u(0.3, 1.0)), inst)
            else:
                s.b.box((rx + rw / 2, side * (y_front + setback - 0.6), 1.5), (rw, 1.2, 3.0),
                        inst, bottom=False)
        x += w + s.u(0.0, 1.0)


def make_street(rng: np.random.Generator, cfg: SceneConfig) -> Scene:
    """A straight street along x through the origin (road surface z=0).

    ``meta`` holds ``lanes`` (y of the sensor lanes), ``length`` and ``objects`` (label, centre).
    """
    s = _Street(rng, cfg)
    half_road = s.u(3.0, 4.0) if not s.shifted else s.u(4.0, 5.5)
    park = [s.u(2.0, 2.6) if rng.random() < 0.75 else 0.0 for _ in range(2)]
    curb = s.u(0.10, 0.16)
    walk = [s.u(1.5, 4.0) for _ in range(2)]
    grass = [s.u(0.0, 5.0) if rng.random() < 0.7 else 0.0 for _ in range(2)]
    objects: list[dict[str, Any]] = []

    _ground(s, "road", -half_road, half_road, 0.0)
    if rng.random() < 0.5:  # median island: other-ground
        og = s.inst("other-ground")
        for seg in range(s.rng.integers(1, 4)):
            x0 = s.u(-s.L / 2, s.L / 2 - 20)
            s.b.box((x0 + 10, 0.0, 0.04), (20.0, s.u(1.0, 2.5), 0.08), og, bottom=False)
    edges = []
    for k, side in enumerate((-1, 1)):
        y = half_road
        if park[k] > 0:
            # parking at road level (a painted line apart), slightly different roughness
            pk = s.inst("parking")
            s.b.box((0, side * (y + park[k] / 2), -0.09 + s.u(0.0, 0.015)), (s.L, park[k], 0.18),
                    pk, bottom=False)
            y += park[k]
        sw = s.inst("sidewalk")  # curb face and walk: one sidewalk instance
        s.b.box((0, side * (y + walk[k] / 2), curb - 0.1), (s.L, walk[k], 0.2), sw, bottom=False)
        for _ in range(s.rng.poisson(1.2 * cfg.small_objects)):  # gravel / driveway: other-ground
            og = s.inst("other-ground")
            x0 = s.u(-s.L / 2, s.L / 2 - 10)
            s.b.box((x0 + 5, side * (y + walk[k] / 2), curb + 0.01), (s.u(4, 10), walk[k], 0.02),
                    og, bottom=False)
        y_walk = y
        y += walk[k]
        if grass[k] > 0:
            _ground(s, "terrain", side * y, side * (y + grass[k]), curb, rough=0.06)
            for _ in range(s.count(10)):  # low bushes on the grass: terrain vs vegetation
                veg = s.inst("vegetation")
                c = (s.u(-s.L / 2, s.L / 2), side * (y + s.u(0.3, grass[k])), curb)
                s.b.blob(c, (s.u(0.3, 1.2), s.u(0.3, 1.0), s.u(0.15, 0.6)), veg, rng, 0.4)
            y += grass[k]
        edges.append((y_walk, y))
        _building_row(s, side, y)
        # street furniture on the sidewalk edge
        for _ in range(s.count(6)):
            _pole(s, s.u(-s.L / 2, s.L / 2), side * (y_walk + 0.4), sign=False)
        for _ in range(s.count(10)):
            _pole(s, s.u(-s.L / 2, s.L / 2), side * (y_walk + s.u(0.3, 0.8)), sign=True)
        for _ in range(s.count(10)):
            x = s.u(-s.L / 2, s.L / 2)
            yy = side * (y_walk + walk[k] + (s.u(0.5, grass[k]) if grass[k] > 1 else -0.8))
            _tree(s, x, yy)
            objects.append({"label": C["trunk"], "centre": np.array([x, yy, 1.0])})
        for _ in range(s.count(10)):
            o = np.array([s.u(-s.L / 2, s.L / 2), side * (y_walk + s.u(0.3, walk[k] - 0.3)), curb])
            _person(s, o, s.inst("person"), yaw=s.u(0, 2 * np.pi))
        for _ in range(s.count(6, small=True)):
            o = np.array([s.u(-s.L / 2, s.L / 2), side * (y_walk + s.u(0.4, walk[k] - 0.2)), curb])
            yaw = s.u(-0.3, 0.3) + rng.choice([0, np.pi / 2])
            _two_wheeler(s, o, yaw, s.inst("bicycle"), motor=False)
        for _ in range(s.count(3, small=True)):
            o = np.array([s.u(-s.L / 2, s.L / 2), side * (y_walk + s.u(0.5, walk[k] - 0.3)), curb])
            _two_wheeler(s, o, s.u(-0.3, 0.3), s.inst("motorcycle"), motor=True)
        # parked vehicles in a row
        if park[k] > 0:
            x = -s.L / 2 + s.u(0, 4)
            yc = side * (half_road + park[k] / 2)
            while x < s.L / 2 - 5:
                if rng.random() < 0.25 * cfg.furniture_density:
                    r = rng.random()
                    if r < 0.1:
                        _truck(s, x + 4, yc, s.u(-0.05, 0.05), "truck")
                        x += 10
                    elif r < 0.25:
                        _truck(s, x + 3, yc, s.u(-0.05, 0.05), "other-vehicle")
                        x += 7
                    elif r < 0.45:
                        o = np.array([x + 1, yc, 0.0])
                        _two_wheeler(s, o, s.u(-0.3, 0.3) + np.pi / 2 * (r < 0.35),
                                     s.inst("motorcycle"), motor=True)
                        x += 2.5
                    else:
                        _car(s, x + 2.5, yc, s.u(-0.06, 0.06))
                        x += 5.5 + s.u(0.3, 2.0)
                else:
                    x += s.u(1.0, 6.0)
    # traffic on the road: cars, riders, people crossing
    lanes = [-half_road / 2, half_road / 2]
    for _ in range(s.count(4)):
        _car(s, s.u(-s.L / 2, s.L / 2), float(rng.choice(lanes)) + s.u(-0.3, 0.3),
             s.u(-0.05, 0.05) + np.pi * rng.integers(0, 2))
    for _ in range(s.count(1.0)):
        _truck(s, s.u(-s.L / 2, s.L / 2), float(rng.choice(lanes)),
               s.u(-0.05, 0.05) + np.pi * rng.integers(0, 2), "truck" if rng.random() < 0.5
               else "other-vehicle")
    for name, motor, per in (("bicyclist", False, 5), ("motorcyclist", True, 4)):
        for _ in range(s.count(per, small=True)):
            yy = rng.choice([-1, 1]) * s.u(half_road - 1.2, half_road + 0.5 * park[0])
            o = np.array([s.u(-s.L / 2, s.L / 2), yy, 0.0])
            yaw = s.u(-0.2, 0.2) + np.pi * rng.integers(0, 2)
            inst = s.inst(name)
            _two_wheeler(s, o, yaw, inst, motor=motor)
            _person(s, o + [0, 0, 0.2 if motor else 0.25], inst, seated=True, yaw=yaw)
            objects.append({"label": C[name], "centre": o})
    for _ in range(s.count(3)):
        o = np.array([s.u(-s.L / 2, s.L / 2), s.u(-half_road, half_road), 0.0])
        _person(s, o, s.inst("person"), yaw=s.u(0, 2 * np.pi))
    meta = {"lanes": lanes, "length": s.L, "half_road": half_road, "objects": objects}
    return s.b.build(meta)
