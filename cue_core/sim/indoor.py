"""Indoor rooms: walls with doors, windows, curtains and pictures; furniture against walls and in
the middle, in contact (chairs under tables, cabinets under counters, beds against walls), clutter.

Ambiguity is built in on purpose: tables, desks and counters share heights and slab-on-legs
shapes; cabinets, closed bookshelves and refrigerators are boxes of similar size; doors and
pictures are thin slabs on walls; curtains and shower curtains are the same folded sheet; props
(ignore label) sit on every surface. The ``shifted`` variant draws shapes never seen in training
(round tables, pedestal chairs, L-shaped sofas, taller rooms, other proportions).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cue_core.data.classes import IGNORE_LABEL, INDOOR
from cue_core.sim.config import SceneConfig
from cue_core.sim.scene import MeshBuilder, Scene, rot_z

__all__ = ["make_room"]

C = {name: i for i, name in enumerate(INDOOR.names)}

# IR reflectivity range per class for ``SceneConfig.appearance == "distinct"`` (the default):
# typical materials at ~850 nm (matte paint, wood, fabric, glass, white appliances, ceramics),
# neighbours still overlapping. "ambiguous" draws most classes from one wide range instead.
_DISTINCT_REFL = {
    "wall": (0.70, 0.80), "floor": (0.25, 0.45), "cabinet": (0.45, 0.55), "bed": (0.80, 0.90),
    "chair": (0.15, 0.30), "sofa": (0.35, 0.45), "table": (0.55, 0.65), "door": (0.25, 0.35),
    "window": (0.03, 0.12), "bookshelf": (0.38, 0.48), "picture": (0.50, 0.70),
    "counter": (0.62, 0.72), "desk": (0.42, 0.52), "curtain": (0.55, 0.65),
    "refrigerator": (0.85, 0.95), "shower curtain": (0.75, 0.85), "toilet": (0.90, 1.00),
    "sink": (0.85, 0.95), "bathtub": (0.88, 0.98), "otherfurniture": (0.20, 0.40),
}

# RGB albedo palettes per class (the colour image of an RGB-D camera): one base colour per
# instance, drawn from its class's palette, jittered. Each class has its own materials, and
# neighbouring classes share some (white for doors, desks, appliances and ceramics; wood for
# cabinets, tables, desks, doors, chairs, bookshelves; grey and black for counters, chairs,
# desks, refrigerators; fabrics for sofas, beds and curtains), so colour narrows a point down
# to a few classes, not one. Walls are tinted paints, ceramics a neutral white: they differ in
# hue, not in brightness (the exposure varies per image). Classes not listed (props) draw any
# colour. The palettes were revised three times against the hardness check of
# docs/simulator.md ("How the defaults were reached").
_WHITE = (0.93, 0.93, 0.92)
_COLORS: dict[str, list[tuple[float, float, float]]] = {
    "wall": [(0.86, 0.80, 0.68), (0.76, 0.82, 0.88), (0.78, 0.86, 0.74), (0.88, 0.78, 0.78),
             (0.88, 0.86, 0.80)],
    "floor": [(0.62, 0.45, 0.28), (0.55, 0.55, 0.55), (0.30, 0.28, 0.32), (0.62, 0.38, 0.28)],
    "cabinet": [(0.80, 0.62, 0.40), (0.22, 0.28, 0.42), (0.45, 0.55, 0.42), (0.65, 0.66, 0.68)],
    "bed": [(0.90, 0.86, 0.76), (0.70, 0.78, 0.88), (0.62, 0.62, 0.66), (0.85, 0.70, 0.72)],
    "chair": [(0.15, 0.15, 0.16), (0.35, 0.22, 0.12), (0.60, 0.20, 0.20), (0.50, 0.50, 0.52)],
    "sofa": [(0.45, 0.45, 0.48), (0.25, 0.35, 0.55), (0.30, 0.45, 0.30), (0.40, 0.25, 0.15)],
    "table": [(0.70, 0.52, 0.32), (0.45, 0.30, 0.18), (0.82, 0.72, 0.56)],
    "door": [_WHITE, (0.55, 0.38, 0.22)],
    "window": [(0.55, 0.65, 0.75), (0.35, 0.42, 0.50)],
    "bookshelf": [(0.38, 0.25, 0.15), (0.18, 0.18, 0.18)],
    "picture": [(0.80, 0.30, 0.20), (0.20, 0.40, 0.70), (0.90, 0.80, 0.30), (0.30, 0.60, 0.40)],
    "counter": [(0.22, 0.20, 0.20), (0.48, 0.48, 0.46), (0.32, 0.36, 0.42)],
    "desk": [_WHITE, (0.20, 0.20, 0.20), (0.75, 0.60, 0.42)],
    "curtain": [(0.65, 0.20, 0.20), (0.75, 0.60, 0.20), (0.20, 0.50, 0.50), (0.20, 0.25, 0.45),
                (0.55, 0.45, 0.60)],
    "refrigerator": [(0.72, 0.73, 0.75), _WHITE, (0.15, 0.15, 0.16)],
    "shower curtain": [(0.55, 0.80, 0.85), (0.75, 0.65, 0.85), (0.90, 0.88, 0.55)],
    "toilet": [_WHITE], "sink": [_WHITE, (0.72, 0.73, 0.75)], "bathtub": [_WHITE],
    "otherfurniture": [(0.60, 0.60, 0.62), (0.80, 0.30, 0.20), (0.85, 0.65, 0.25)],
}
_COLOR_JITTER = 0.05  # std of each instance's colour around its palette entry


class _Room:
    """Placement state: the builder, the room size, and object footprints for the camera."""

    def __init__(self, rng: np.random.Generator, cfg: SceneConfig) -> None:
        self.rng = rng
        self.cfg = cfg
        self.shifted = cfg.variant == "shifted"
        self.b = MeshBuilder("indoor")
        # colours come from their own stream (a jumped copy), so the geometry and the IR
        # amplitude are the same draws with or without a colour image
        self.color_rng = np.random.Generator(rng.bit_generator.jumped())
        self.w = rng.uniform(3.5, 6.5)
        self.d = rng.uniform(3.0, 5.5)
        self.h = rng.uniform(2.9, 3.4) if self.shifted else rng.uniform(2.5, 2.9)
        self.objects: list[dict[str, Any]] = []  # centre, label, radius (for camera targets)
        self.footprints: list[tuple[np.ndarray, float]] = []  # (centre xy, radius) blocked
        self.surfaces: list[tuple[np.ndarray, np.ndarray, float, float]] = []  # props go here

    def u(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(min(lo, hi), max(lo, hi)))

    def inst(self, name: str, refl: tuple[float, float] = (0.2, 0.8)) -> int:
        """Open an instance of class ``name``; its IR reflectivity is drawn uniformly from
        ``refl`` (``appearance="ambiguous"``) or from the class's own range (``"distinct"``);
        one draw either way, so both appearances give the same geometry."""
        label = C[name] if name in C else IGNORE_LABEL
        if self.cfg.appearance == "distinct":
            refl = _DISTINCT_REFL.get(name, refl)
        return self.b.new_instance(label, self.u(*refl), self.color(name))

    def color(self, name: str) -> np.ndarray:
        """An RGB albedo for a new instance of ``name`` (from the colour stream)."""
        palette = _COLORS.get(name)
        if palette is None:
            return self.color_rng.uniform(0.1, 0.9, 3)
        base = np.asarray(palette[self.color_rng.integers(len(palette))])
        return base + _COLOR_JITTER * self.color_rng.normal(size=3)

    def note(self, name: str, centre: Any, radius: float) -> None:
        c = np.asarray(centre, dtype=np.float64)
        self.objects.append({"label": C.get(name, IGNORE_LABEL), "centre": c, "radius": radius})
        self.footprints.append((c[:2].copy(), radius))

    def surface(self, centre: Any, size: Any, top: float, yaw: float) -> None:
        self.surfaces.append((np.asarray(centre, float)[:2], np.asarray(size, float)[:2], top,
                              yaw))


def _local(origin: np.ndarray, yaw: float, x: float, y: float, z: float) -> np.ndarray:
    """Object-local (x right, y forward/out of the wall, z up) to room coordinates."""
    return origin + rot_z(yaw) @ np.array([x, y, z])


# ---------------------------------------------------------------------------------- pieces
def _legs(r: _Room, o: np.ndarray, yaw: float, w: float, d: float, h: float, inst: int,
          t: float = 0.05, inset: float = 0.04) -> None:
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = _local(o, yaw, sx * (w / 2 - inset), sy * (d / 2 - inset), h / 2)
            r.b.box(c, (t, t, h), inst, yaw, bottom=False)


def _table(r: _Room, o: np.ndarray, yaw: float, name: str = "table",
           size: tuple[float, float] | None = None) -> tuple[float, float, float]:
    w, d = size or (r.u(0.8, 2.0), r.u(0.6, 1.0))
    h = r.u(0.70, 0.78)
    inst = r.inst(name)
    top = r.u(0.025, 0.05)
    if r.shifted and name == "table" and r.rng.random() < 0.6:  # round pedestal table
        rad = max(w, d) / 2
        r.b.cylinder(o + [0, 0, h - top], rad, top, inst, segments=16)
        r.b.cylinder(o, 0.06, h - top, inst, segments=8)
        r.b.cylinder(o, rad * 0.5, 0.03, inst, segments=12)
        w = d = 2 * rad
    else:
        r.b.box(o + [0, 0, h - top / 2], (w, d, top), inst, yaw)
        _legs(r, o, yaw, w, d, h - top, inst, t=r.u(0.03, 0.07))
        if name == "desk" and r.rng.random() < 0.6:  # drawer block under one side
            bw = r.u(0.35, 0.45)
            side = r.rng.choice([-1, 1])
            c = _local(o, yaw, side * (w / 2 - bw / 2), 0, (h - top) / 2)
            r.b.box(c, (bw, d * 0.95, h - top), inst, yaw, bottom=False)
    r.note(name, o + [0, 0, h / 2], max(w, d) / 2)
    r.surface(o, (w, d), h, yaw)
    return w, d, h


def _chair(r: _Room, o: np.ndarray, yaw: float) -> None:
    inst = r.inst("chair")
    sw, sh = r.u(0.40, 0.50), r.u(0.42, 0.50)
    back = r.u(0.35, 0.5)
    if r.shifted or r.rng.random() < 0.25:  # office chair: column and star base
        r.b.cylinder(o, 0.3, 0.05, inst, segments=5)
        r.b.cylinder(o, 0.03, sh - 0.05, inst, segments=6)
    else:
        _legs(r, o, yaw, sw, sw, sh - 0.04, inst, t=0.03, inset=0.03)
    r.b.box(o + [0, 0, sh - 0.02], (sw, sw, 0.05), inst, yaw)
    r.b.box(_local(o, yaw, 0, -sw / 2 + 0.02, sh + back / 2), (sw, 0.04, back), inst, yaw)
    if r.rng.random() < 0.3:  # armrests
        for sx in (-1, 1):
            r.b.box(_local(o, yaw, sx * sw / 2, 0, sh + 0.2), (0.04, sw * 0.8, 0.04), inst, yaw)
    r.note("chair", o + [0, 0, 0.45], 0.3)


def _cabinet(r: _Room, o: np.ndarray, yaw: float, w: float, d: float, h: float,
             z0: float = 0.0, name: str = "cabinet") -> None:
    inst = r.inst(name)
    r.b.box(o + [0, 0, z0 + h / 2], (w, d, h), inst, yaw, bottom=z0 > 0)
    n = max(1, int(round(w / 0.5)))
    for i in range(n):  # door panels with handles on the front
        x = -w / 2 + (i + 0.5) * w / n
        r.b.box(_local(o, yaw, x, d / 2 + 0.008, z0 + h / 2), (w / n - 0.01, 0.016, h - 0.02),
                inst, yaw)
        r.b.box(_local(o, yaw, x + 0.15 * w / n, d / 2 + 0.025, z0 + h * 0.6),
                (0.02, 0.02, 0.12), inst, yaw)
    r.note(name, o + [0, 0, z0 + h / 2], max(w, d) / 2)
    if z0 == 0.0 and h < 1.3:
        r.surface(o, (w, d), h, yaw)


def _bookshelf(r: _Room, o: np.ndarray, yaw: float, w: float, d: float, h: float) -> None:
    inst = r.inst("bookshelf")
    t = 0.02
    for sx in (-1, 1):
        r.b.box(_local(o, yaw, sx * (w / 2 - t / 2), 0, h / 2), (t, d, h), inst, yaw, bottom=False)
    r.b.box(_local(o, yaw, 0, -d / 2 + t / 2, h / 2), (w, t, h), inst, yaw, bottom=False)
    n = max(2, int(h / r.u(0.3, 0.4)))
    for k in range(n + 1):
        z = k * (h - t) / n + t / 2
        r.b.box(_local(o, yaw, 0, 0, z), (w, d, t), inst, yaw)
        if k < n:  # books: thin boxes, part of the bookshelf as in ScanNet
            x = -w / 2 + t
            while x < w / 2 - 0.05:
                bw = r.u(0.02, 0.06)
                if r.rng.random() < 0.8:
                    bh = r.u(0.15, min(0.3, (h - t) / n - 0.02))
                    r.b.box(_local(o, yaw, x + bw / 2, r.u(-0.04, 0.02), z + t / 2 + bh / 2),
                            (bw, d * r.u(0.6, 0.9), bh), inst, yaw, bottom=False)
                x += bw + r.u(0.0, 0.02)
    if r.rng.random() < 0.25:  # closed (glass) front: looks like a cabinet
        r.b.box(_local(o, yaw, 0, d / 2, h / 2), (w, 0.01, h), inst, yaw)
    r.note("bookshelf", o + [0, 0, h / 2], max(w, d) / 2)


def _fridge(r: _Room, o: np.ndarray, yaw: float, w: float, d: float, h: float) -> None:
    inst = r.inst("refrigerator", (0.5, 0.9))
    r.b.box(o + [0, 0, h / 2], (w, d, h), inst, yaw, bottom=False)
    split = h * r.u(0.55, 0.7)
    r.b.box(_local(o, yaw, 0, d / 2 + 0.01, split / 2), (w - 0.01, 0.02, split - 0.01), inst, yaw)
    r.b.box(_local(o, yaw, 0, d / 2 + 0.01, (h + split) / 2), (w - 0.01, 0.02, h - split - 0.01),
            inst, yaw)
    r.b.box(_local(o, yaw, w / 2 - 0.06, d / 2 + 0.04, split * 0.8), (0.025, 0.04, 0.4), inst, yaw)
    r.note("refrigerator", o + [0, 0, h / 2], max(w, d) / 2)


def _basin(r: _Room, o: np.ndarray, yaw: float, w: float, d: float, top: float, inst: int) -> None:
    """A sink basin: rim walls and a bottom sunk below ``top``."""
    depth, t = r.u(0.12, 0.2), 0.02
    for sx in (-1, 1):
        r.b.box(_local(o, yaw, sx * w / 2, 0, top - depth / 2 + 0.02), (t, d, depth), inst, yaw)
    for sy in (-1, 1):
        r.b.box(_local(o, yaw, 0, sy * d / 2, top - depth / 2 + 0.02), (w, t, depth), inst, yaw)
    r.b.box(o + [0, 0, top - depth], (w, d, t), inst, yaw)
    r.b.cylinder(_local(o, yaw, 0, -d / 2 - 0.03, top), 0.015, 0.2, inst, segments=6)


def _counter(r: _Room, o: np.ndarray, yaw: float, w: float, d: float) -> None:
    h = r.u(0.86, 0.94)
    slab = r.u(0.03, 0.05)
    _cabinet(r, _local(o, yaw, 0, -0.03, 0), yaw, w, d - 0.06, h - slab)
    inst = r.inst("counter")
    r.b.box(o + [0, 0, h - slab / 2], (w + 0.02, d + 0.03, slab), inst, yaw)
    if r.rng.random() < 0.6:  # backsplash against the wall, part of the counter
        bh = r.u(0.1, 0.5)
        r.b.box(_local(o, yaw, 0, -d / 2 + 0.01, h + bh / 2), (w, 0.02, bh), inst, yaw)
    r.note("counter", o + [0, 0, h], max(w, d) / 2)
    if r.rng.random() < 0.6 and w > 1.0:
        sink = r.inst("sink", (0.5, 0.9))
        sx = r.u(-w / 2 + 0.4, w / 2 - 0.4)
        _basin(r, _local(o, yaw, sx, 0.05, 0), yaw, r.u(0.4, 0.6), r.u(0.35, 0.45), h, sink)
        r.note("sink", _local(o, yaw, sx, 0.05, h), 0.3)
    else:
        r.surface(o, (w, d), h, yaw)
    if r.rng.random() < 0.6:  # wall cabinets above
        _cabinet(r, _local(o, yaw, 0, -d / 2 + 0.18, 0), yaw, w, 0.35, r.u(0.6, 0.8),
                 z0=r.u(1.45, 1.6))


def _bed(r: _Room, o: np.ndarray, yaw: float, w: float, length: float) -> None:
    inst = r.inst("bed")
    top = r.u(0.45, 0.62)
    c = _local(o, yaw, 0, length / 2, 0)
    r.b.box(c + [0, 0, 0.12], (w, length, 0.24), inst, yaw, bottom=False)
    r.b.box(c + [0, 0, (top + 0.24) / 2], (w - 0.04, length - 0.04, top - 0.24), inst, yaw)
    r.b.box(_local(o, yaw, 0, 0.03, r.u(0.9, 1.2) / 2), (w + 0.04, 0.06, r.u(0.9, 1.2)), inst, yaw,
            bottom=False)
    for k in range(1 if w < 1.2 else 2):  # pillows and a rumpled blanket
        px = 0 if w < 1.2 else (k - 0.5) * w / 2
        r.b.blob(_local(o, yaw, px, 0.3, top + 0.06), (w / 4.5, 0.18, 0.08), inst, r.rng, 0.15)
    r.b.blob(_local(o, yaw, 0, length * 0.62, top + 0.02), (w / 2, length / 3, 0.05), inst,
             r.rng, 0.4)
    r.note("bed", c + [0, 0, top / 2], max(w, length) / 2)


def _sofa(r: _Room, o: np.ndarray, yaw: float, w: float, d: float) -> None:
    inst = r.inst("sofa")
    seat, back, arm = r.u(0.38, 0.46), r.u(0.75, 0.95), r.u(0.55, 0.68)
    c = _local(o, yaw, 0, d / 2, 0)
    r.b.box(c + [0, 0, seat / 2], (w, d, seat), inst, yaw, bottom=False)
    r.b.box(_local(o, yaw, 0, 0.1, back / 2), (w, 0.2, back), inst, yaw, bottom=False)
    for sx in (-1, 1):
        r.b.box(_local(o, yaw, sx * (w / 2 - 0.09), d / 2, arm / 2), (0.18, d, arm), inst, yaw,
                bottom=False)
    n = max(2, int(w / 0.6))
    for k in range(n):
        x = -w / 2 + 0.18 + (k + 0.5) * (w - 0.36) / n
        r.b.blob(_local(o, yaw, x, d / 2 + 0.05, seat + 0.05), ((w - 0.36) / n / 2, d / 2.4, 0.07),
                 inst, r.rng, 0.1)
    if r.shifted and r.rng.random() < 0.5:  # L-shaped corner part
        r.b.box(_local(o, yaw, w / 2 - d / 2, d + 0.5, seat / 2), (d, 1.0, seat), inst, yaw)
    r.note("sofa", c + [0, 0, seat], max(w, d) / 2)


def _toilet(r: _Room, o: np.ndarray, yaw: float) -> None:
    inst = r.inst("toilet", (0.6, 0.9))
    r.b.box(_local(o, yaw, 0, 0.1, 0.4 + 0.18), (0.42, 0.18, 0.36), inst, yaw)
    r.b.cylinder(_local(o, yaw, 0, 0.42, 0), r.u(0.16, 0.2), 0.4, inst, segments=10)
    r.b.cylinder(_local(o, yaw, 0, 0.45, 0.4), 0.21, 0.03, inst, segments=10)
    r.note("toilet", _local(o, yaw, 0, 0.35, 0.4), 0.4)


def _vanity(r: _Room, o: np.ndarray, yaw: float) -> None:
    w = r.u(0.5, 0.9)
    if r.rng.random() < 0.5:
        _cabinet(r, o, yaw, w, 0.45, 0.8)
        top = 0.8
    else:  # pedestal sink
        top = r.u(0.8, 0.88)
        ped = r.inst("sink", (0.6, 0.9))
        r.b.cylinder(_local(o, yaw, 0, 0.1, 0), 0.08, top - 0.15, ped, segments=8)
    inst = r.inst("sink", (0.6, 0.9))
    _basin(r, _local(o, yaw, 0, 0.23, 0), yaw, w * 0.9, 0.4, top + 0.02, inst)
    r.note("sink", _local(o, yaw, 0, 0.23, top), 0.35)


def _bathtub(r: _Room, o: np.ndarray, yaw: float, length: float) -> None:
    inst = r.inst("bathtub", (0.6, 0.9))
    w, h, t = r.u(0.7, 0.8), r.u(0.5, 0.6), 0.06
    c = _local(o, yaw, 0, w / 2, 0)
    for sx in (-1, 1):
        r.b.box(_local(o, yaw, sx * (length / 2 - t / 2), w / 2, h / 2), (t, w, h), inst, yaw,
                bottom=False)
    for sy in (0, 1):
        r.b.box(_local(o, yaw, 0, t / 2 + sy * (w - t), h / 2), (length, t, h), inst, yaw,
                bottom=False)
    r.b.box(c + [0, 0, 0.1], (length - 2 * t, w - 2 * t, 0.04), inst, yaw)
    r.note("bathtub", c + [0, 0, h / 2], length / 2)
    if r.rng.random() < 0.8:  # shower curtain along the open side, partly drawn
        cur = r.inst("shower curtain")
        frac = r.u(0.3, 1.0)
        a = _local(o, yaw, -length / 2, w - 0.02, 0)
        b = _local(o, yaw, -length / 2 + frac * length, w - 0.02, 0)
        r.b.sheet(a, b, h + r.u(0.0, 0.3), min(r.h - 0.2, 2.0), cur, folds=int(6 * frac) + 2,
                  depth=0.05)
        r.note("shower curtain", (a + b) / 2 + [0, 0, 1.2], 0.5)


def _other(r: _Room, o: np.ndarray, yaw: float) -> None:
    inst = r.inst("otherfurniture")
    kind = r.rng.integers(0, 5)
    if kind == 0:  # stool
        r.b.cylinder(o + [0, 0, r.u(0.4, 0.7)], r.u(0.15, 0.22), 0.04, inst, segments=10)
        _legs(r, o, yaw, 0.3, 0.3, 0.5, inst, t=0.025)
    elif kind == 1:  # ottoman / box
        s = r.u(0.35, 0.6)
        r.b.box(o + [0, 0, s / 2], (s * r.u(0.8, 1.5), s, s), inst, yaw, bottom=False)
    elif kind == 2:  # coat rack / floor lamp
        r.b.cylinder(o, 0.2, 0.03, inst, segments=8)
        r.b.cylinder(o, 0.02, r.u(1.5, 1.8), inst, segments=6)
        r.b.blob(o + [0, 0, 1.7], (0.2, 0.2, 0.12), inst, r.rng, 0.2)
    elif kind == 3:  # nightstand: a small cabinet-like box (confusable with cabinet)
        s = r.u(0.4, 0.55)
        r.b.box(o + [0, 0, s / 2], (s, s * 0.9, s), inst, yaw, bottom=False)
        r.b.box(_local(o, yaw, 0, s * 0.45 + 0.01, s * 0.7), (s * 0.8, 0.02, 0.12), inst, yaw)
        r.surface(o, (s, s), s, yaw)
    else:  # low open shelf / TV stand
        w, h = r.u(0.8, 1.6), r.u(0.4, 0.6)
        r.b.box(o + [0, 0, h - 0.02], (w, 0.4, 0.04), inst, yaw)
        r.b.box(o + [0, 0, 0.06], (w, 0.4, 0.04), inst, yaw)
        for sx in (-1, 1):
            r.b.box(_local(o, yaw, sx * w / 2, 0, h / 2), (0.03, 0.4, h), inst, yaw, bottom=False)
        r.surface(o, (w, 0.4), h, yaw)
    r.note("otherfurniture", o + [0, 0, 0.4], 0.35)


# ---------------------------------------------------------------------------------- layout
_WALL_ITEMS = [  # (kind, width range along the wall, weight)
    ("cabinet", (0.5, 1.4), 1.0), ("bookshelf", (0.6, 1.2), 1.0),
    ("refrigerator", (0.6, 0.9), 0.8),
    ("counter", (1.2, 2.8), 1.3), ("desk", (1.0, 1.6), 1.1), ("bed", (0.9, 1.8), 0.7),
    ("sofa", (1.5, 2.4), 0.8), ("toilet", (0.6, 0.8), 1.0), ("vanity", (0.6, 0.95), 0.8),
    ("bathtub", (1.5, 1.8), 0.6), ("otherfurniture", (0.5, 1.0), 1.2),
]
#: Wall items of the classes with the fewest points: weight * ``SceneConfig.small_objects`` **
#: exponent (bathtubs, which carry the shower curtains and rarely fit a wall, the rarest).
_SMALL_ITEMS = {"sofa": 1, "toilet": 1, "vanity": 1, "bathtub": 2, "otherfurniture": 1}


def _wall_item(r: _Room, kind: str, o: np.ndarray, yaw: float, w: float) -> float:
    """Place ``kind`` with its back at wall point ``o`` facing ``yaw``; returns its depth."""
    if kind == "cabinet":
        d, h = r.u(0.4, 0.6), r.u(0.6, 2.0)
        _cabinet(r, _local(o, yaw, 0, d / 2, 0), yaw, w, d, h)
    elif kind == "bookshelf":
        d, h = r.u(0.28, 0.4), r.u(0.9, 2.0)
        _bookshelf(r, _local(o, yaw, 0, d / 2, 0), yaw, w, d, h)
    elif kind == "refrigerator":
        d = r.u(0.6, 0.75)
        _fridge(r, _local(o, yaw, 0, d / 2, 0), yaw, w, d, r.u(1.5, 1.9))
    elif kind == "counter":
        d = r.u(0.55, 0.65)
        _counter(r, _local(o, yaw, 0, d / 2, 0), yaw, w, d)
    elif kind == "desk":
        d = r.u(0.55, 0.8)
        dw, dd, _ = _table(r, _local(o, yaw, 0, d / 2, 0), yaw, "desk", (w, d))
        if r.rng.random() < 0.85:  # chair pushed partly under
            _chair(r, _local(o, yaw, r.u(-0.2, 0.2), d * r.u(0.6, 1.2), 0),
                   yaw + np.pi + r.u(-0.5, 0.5))
    elif kind == "bed":
        d = r.u(1.9, 2.1)
        _bed(r, o, yaw, w, d)
        if r.rng.random() < 0.6:
            _other(r, _local(o, yaw, w / 2 + 0.3, 0.25, 0), yaw)
    elif kind == "sofa":
        d = r.u(0.8, 1.0)
        _sofa(r, o, yaw, w, d)
    elif kind == "toilet":
        d = 0.7
        _toilet(r, o, yaw)
    elif kind == "vanity":
        d = 0.5
        _vanity(r, _local(o, yaw, 0, 0.23, 0), yaw)
    elif kind == "bathtub":
        d = 0.8
        _bathtub(r, o, yaw, w)
    else:
        d = 0.5
        _other(r, _local(o, yaw, 0, 0.3, 0), yaw)
    return d


def _doors(r: _Room, a: np.ndarray, b: np.ndarray, yaw: float) -> list[tuple[float, float]]:
    """Doors on the wall from ``a`` to ``b``; returns the blocked intervals along the wall."""
    length = float(np.linalg.norm(b - a))
    ux = (b - a) / length
    n = np.array([-ux[1], ux[0], 0.0])  # into the room
    busy: list[tuple[float, float]] = []
    for _ in range(int(r.rng.random() < 0.6) + int(r.rng.random() < 0.2)):
        dw = r.u(0.8, 1.0)
        s = r.u(0.2, max(0.25, length - dw - 0.2))
        if any(not (s + dw < lo or s > hi) for lo, hi in busy):
            continue
        busy.append((s - 0.15, s + dw + 0.15))
        inst = r.inst("door", (0.3, 0.7))
        c = a + ux * (s + dw / 2) + n * 0.025
        r.b.box(c + [0, 0, 1.02], (dw, 0.04, 2.04), inst, yaw)
        r.b.box(c + ux * (dw / 2 - 0.1) + n * 0.04 + [0, 0, 1.0], (0.12, 0.03, 0.03), inst, yaw)
        for side in (-1, 1):  # frame
            r.b.box(c + ux * side * (dw / 2 + 0.03) + n * 0.01 + [0, 0, 1.05], (0.06, 0.06, 2.1),
                    inst, yaw)
        r.note("door", c + [0, 0, 1.0], dw / 2)
    return busy


def _wall_decor(r: _Room, a: np.ndarray, b: np.ndarray, yaw: float,
                doors: list[tuple[float, float]], furniture: list[tuple[float, float]]) -> None:
    """Windows with curtains and pictures on the wall from ``a`` to ``b`` (inside face)."""
    length = float(np.linalg.norm(b - a))
    ux = (b - a) / length
    n = np.array([-ux[1], ux[0], 0.0])  # into the room
    busy = list(doors)

    def free(s0: float, s1: float, spans: list[tuple[float, float]]) -> bool:
        return all(s1 < lo or s0 > hi for lo, hi in spans)

    for _ in range(r.rng.integers(0, 3)):
        ww = r.u(0.6, 1.8)
        s = r.u(0.3, max(0.35, length - ww - 0.3))
        if not free(s - 0.1, s + ww + 0.1, busy):
            continue
        z0, z1 = r.u(0.8, 1.0), min(r.h - 0.25, r.u(1.9, 2.3))
        inst = r.inst("window", (0.05, 0.3))
        c = a + ux * (s + ww / 2) + n * 0.01
        r.b.box(c + [0, 0, (z0 + z1) / 2], (ww, 0.02, z1 - z0), inst, yaw)
        for dz in (z0, z1):  # frame
            r.b.box(c + n * 0.03 + [0, 0, dz], (ww + 0.06, 0.06, 0.05), inst, yaw)
        r.note("window", c + [0, 0, (z0 + z1) / 2], ww / 2)
        busy.append((s - 0.05, s + ww + 0.05))
        if r.rng.random() < 0.75:
            cur = r.inst("curtain")
            p = a + n * 0.12
            for side in (-1, 1):
                cw = r.u(0.3, 0.5 * ww + 0.3)  # partly drawn over the window
                s0 = s - 0.3 if side < 0 else s + ww + 0.3 - cw
                if r.rng.random() < 0.9 and free(s0, s0 + cw, doors):
                    # full length, or down to the sill where furniture stands in front
                    z_lo = r.u(0.0, 0.3) if free(s0, s0 + cw, furniture) else z0 - 0.05
                    r.b.sheet(p + ux * s0, p + ux * (s0 + cw), z_lo, r.h - 0.1, cur,
                              folds=max(2, int(cw / 0.12)), depth=0.07)
                    busy.append((s0, s0 + cw))
            r.note("curtain", c + n * 0.12 + [0, 0, 1.3], ww / 2)
    for _ in range(r.rng.integers(1, 4)):
        pw, ph = r.u(0.3, 1.2), r.u(0.3, 0.9)
        s = r.u(0.2, max(0.25, length - pw - 0.2))
        if not free(s, s + pw, busy):
            continue
        busy.append((s, s + pw))
        inst = r.inst("picture", (0.2, 0.8))
        c = a + ux * (s + pw / 2) + n * 0.015
        r.b.box(c + [0, 0, r.u(1.3, 1.9)], (pw, 0.03, ph), inst, yaw)
        r.note("picture", c + [0, 0, 1.5], pw / 2)


def _clutter(r: _Room) -> None:
    """Props (ScanNet's otherprop: ignore label) on surfaces and on the floor."""
    prop = r.b.new_instance(IGNORE_LABEL, 0.5, r.color("prop"))
    for centre, size, top, yaw in r.surfaces:
        for _ in range(r.rng.poisson(2.5 * r.cfg.clutter)):
            x, y = (r.rng.uniform(-0.45, 0.45, 2) * size)
            c = np.array([*(centre + rot_z(yaw)[:2, :2] @ [x, y]), top])
            s = r.rng.uniform(0.04, 0.3, 3) * [1, 1, 1.2]
            if r.rng.random() < 0.4:
                r.b.cylinder(c, s[0] / 2, s[2], prop, segments=8)
            else:
                r.b.box(c + [0, 0, s[2] / 2], s, prop, r.u(0, np.pi), bottom=False)
    for _ in range(r.rng.poisson(3 * r.cfg.clutter)):
        c = np.array([r.u(0.3, r.w - 0.3), r.u(0.3, r.d - 0.3), 0.0])
        s = r.rng.uniform(0.1, 0.45, 3)
        r.b.box(c + [0, 0, s[2] / 2], s, prop, r.u(0, np.pi), bottom=False)


def _blocked(r: _Room, xy: np.ndarray, radius: float) -> bool:
    return any(np.linalg.norm(xy - c) < radius + rr for c, rr in r.footprints)


def make_room(rng: np.random.Generator, cfg: SceneConfig) -> Scene:
    """A furnished room, axis-aligned in [0, w] x [0, d], floor at z=0.

    ``meta`` holds ``room`` (w, d, h), ``objects`` (camera targets: label, centre, radius) and
    ``footprints`` (blocked floor discs) for placing cameras.
    """
    r = _Room(rng, cfg)
    w, d, h = r.w, r.d, r.h
    floor = r.inst("floor", (0.2, 0.6))
    r.b.box((w / 2, d / 2, -0.05), (w + 0.4, d + 0.4, 0.1), floor)
    ceil = r.b.new_instance(IGNORE_LABEL, 0.5, r.color("wall"))
    r.b.box((w / 2, d / 2, h + 0.05), (w + 0.4, d + 0.4, 0.1), ceil)
    corners = [np.array(p, float) for p in ((0, 0, 0), (w, 0, 0), (w, d, 0), (0, d, 0))]
    walls = []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        ux = (b - a) / np.linalg.norm(b - a)
        yaw = float(np.arctan2(ux[1], ux[0]))
        inst = r.inst("wall", (0.3, 0.7))
        mid = (a + b) / 2 - np.array([-ux[1], ux[0], 0]) * 0.05
        r.b.box(mid + [0, 0, h / 2], (np.linalg.norm(b - a) + 0.2, 0.1, h + 0.1), inst, yaw)
        walls.append((a, b, yaw))
    if r.shifted and rng.random() < 0.6:  # a column / wall stub (L-shaped room)
        inst = r.inst("wall", (0.3, 0.7))
        c = np.array([r.u(1.5, w - 1.5), r.u(1.5, d - 1.5), h / 2])
        r.b.box(c, (r.u(0.3, 1.5), r.u(0.3, 0.6), h), inst, r.u(0, np.pi))
        r.footprints.append((c[:2], 0.8))

    weights = np.array([it[2] * cfg.small_objects ** _SMALL_ITEMS.get(it[0], 0)
                        for it in _WALL_ITEMS])
    density = cfg.furniture_density
    for a, b, yaw in walls:
        length = float(np.linalg.norm(b - a))
        ux = (b - a) / length
        n = np.array([-ux[1], ux[0], 0.0])
        doors = _doors(r, a, b, yaw)
        busy: list[tuple[float, float]] = []
        s = r.u(0.0, 0.4)
        while s < length - 0.5:
            if rng.random() > 0.85 * min(1.0, density):
                s += r.u(0.3, 1.0)
                continue
            kind, (lo, hi), _ = _WALL_ITEMS[rng.choice(len(weights), p=weights / weights.sum())]
            iw = r.u(lo, hi)
            if s + iw > length - 0.05:
                break
            hit = [hi for lo, hi in doors if not (s + iw < lo or s > hi)]
            if hit:  # keep doors clear
                s = max(hit) + 0.05
                continue
            gap = r.u(0.0, 0.05)
            o = a + ux * (s + iw / 2) + n * gap
            # Items face into the room: local y axis = n, so yaw_item = wall yaw.
            _wall_item(r, kind, o, yaw, iw)
            busy.append((s, s + iw))
            s += iw + r.u(0.05, 0.4)
        _wall_decor(r, a, b, yaw, doors, busy)

    for _ in range(rng.poisson(3.0 * density) + 1):  # free-standing groups in the middle
        for _try in range(20):
            xy = np.array([r.u(1.0, w - 1.0), r.u(1.0, d - 1.0)])
            if not _blocked(r, xy, 0.8):
                break
        else:
            continue
        o = np.array([*xy, 0.0])
        yaw = r.u(0, np.pi) if r.shifted else float(rng.choice([0, np.pi / 2])) + r.u(-0.2, 0.2)
        kind = rng.choice(["table", "table", "desk", "sofa", "otherfurniture", "otherfurniture",
                           "chair", "island"])
        if kind in ("table", "desk"):
            tw, td, _ = _table(r, o, yaw, str(kind))
            for _ in range(rng.integers(2, 7)):  # chairs around, some under the table
                side = rng.integers(0, 4)
                ang = yaw + side * np.pi / 2
                dist = (td if side % 2 == 0 else tw) / 2 * r.u(0.3, 1.4)
                off = rot_z(ang) @ np.array([r.u(-0.3, 0.3), dist, 0])
                _chair(r, o + off, ang + np.pi + r.u(-0.4, 0.4))
        elif kind == "sofa":
            _sofa(r, o, yaw, r.u(1.5, 2.2), r.u(0.8, 1.0))
        elif kind == "island":  # kitchen island: counter on cabinets, free-standing
            _counter(r, o, yaw, r.u(1.2, 2.2), r.u(0.7, 1.0))
        elif kind == "chair":
            _chair(r, o, r.u(0, 2 * np.pi))
        else:
            _other(r, o, yaw)
    _clutter(r)
    meta = {"room": (w, d, h), "objects": r.objects, "footprints": r.footprints}
    return r.b.build(meta)
