"""Sensors by ray casting (Open3D ``RaycastingScene``): a spinning LiDAR and a depth camera.

Both return a :class:`Scan`; the hardness factors are filled by :mod:`cue_core.sim.factors`.
Frames: the LiDAR frame is x forward, y left, z up (ring 0 = lowest beam, points in firing order:
azimuth outer, beam inner); the depth camera frame is the optical frame (z forward, x right,
y down), organized row-major height x width with NaN where there is no return.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cue_core.data.classes import IGNORE_LABEL
from cue_core.errors import DataError
from cue_core.sim.config import DepthCameraConfig, LidarConfig
from cue_core.sim.scene import Scene

__all__ = ["Scan", "scan_lidar", "scan_depth", "R_BODY_OPTICAL", "lidar_directions"]

# Body (x forward, y left, z up) <- optical (z forward, x right, y down).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

_ARRAYS = ("xyz", "intensity", "ring", "label", "instance", "pose", "rgb")


@dataclass
class Scan:
    """One scan (or fused fragment), numpy arrays, points in the sensor frame.

    Attributes:
        xyz: (N, 3) float32; organized depth scans have N = height * width, NaN = no return.
        intensity: (N,) float32 in [0, 1] (LiDAR; depth camera IR amplitude, 0 where no
            return) or None.
        ring: (N,) uint16 beam index (LiDAR) or None.
        label: (N,) uint16 class id, 255 = ignore (and every NaN point).
        instance: (N,) uint16 instance id, 0 = none.
        pose: (4, 4) float64 sensor -> world.
        stamp: seconds.
        factors: name -> (N,) array, the per-point hardness causes (see factors.py).
        domain: "indoor" or "outdoor".
        height, width: organized size (depth camera), else None.
        frame_id: sensor frame name used in bags.
        rgb: (N, 3) float32 colour in [0, 1] (depth camera with a colour image, 0 where no
            return) or None.
    """

    xyz: np.ndarray
    intensity: np.ndarray | None
    ring: np.ndarray | None
    label: np.ndarray
    instance: np.ndarray
    pose: np.ndarray
    stamp: float
    factors: dict[str, np.ndarray] = field(default_factory=dict)
    domain: str = "indoor"
    height: int | None = None
    width: int | None = None
    frame_id: str = "sensor"
    rgb: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def organized(self) -> bool:
        """True for a height x width (depth camera) scan."""
        return self.height is not None and self.width is not None

    def valid(self) -> np.ndarray:
        """(N,) bool, points with a finite return."""
        return np.isfinite(self.xyz).all(axis=1)

    def world_xyz(self) -> np.ndarray:
        """(N, 3) float64 points in the world frame (NaN kept)."""
        return self.xyz.astype(np.float64) @ self.pose[:3, :3].T + self.pose[:3, 3]

    def to_npz_dict(self, prefix: str = "") -> dict[str, Any]:
        """Flat arrays for ``np.savez`` (factors as ``factor_<name>``)."""
        out: dict[str, Any] = {}
        for name in _ARRAYS:
            value = getattr(self, name)
            if value is not None:
                out[prefix + name] = value
        for name, value in self.factors.items():
            out[f"{prefix}factor_{name}"] = value
        out[prefix + "meta"] = np.array([self.stamp, self.height or 0, self.width or 0])
        out[prefix + "strings"] = np.array([self.domain, self.frame_id])
        return out

    @classmethod
    def from_npz_dict(cls, data: Any, prefix: str = "") -> Scan:
        """Inverse of :meth:`to_npz_dict` (``data``: an ``np.load`` result or a dict)."""
        try:
            meta = np.asarray(data[prefix + "meta"])
            domain, frame_id = (str(s) for s in data[prefix + "strings"])
            keys = list(data.keys())
            arrays = {n: (np.asarray(data[prefix + n]) if prefix + n in keys else None)
                      for n in _ARRAYS}
            fp = prefix + "factor_"
            factors = {k[len(fp):]: np.asarray(data[k]) for k in keys if k.startswith(fp)}
        except (KeyError, ValueError) as err:
            raise DataError(f"not a cue_core scan archive: {err}") from err
        h, w = int(meta[1]), int(meta[2])
        return cls(xyz=arrays["xyz"], intensity=arrays["intensity"], ring=arrays["ring"],
                   label=arrays["label"], instance=arrays["instance"], pose=arrays["pose"],
                   stamp=float(meta[0]), factors=factors, domain=domain,
                   height=h or None, width=w or None, frame_id=frame_id, rgb=arrays["rgb"])


def lidar_directions(cfg: LidarConfig, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Unit ray directions in the LiDAR frame, firing order (azimuth outer, beam inner).

    Returns:
        dirs (R, 3) float64, ring (R,) uint16, elevation (R,) float64 rad, with
        R = azimuth_steps * beams; per-beam elevation errors and the start azimuth are random.
    """
    el = np.radians(np.linspace(cfg.fov_down_deg, cfg.fov_up_deg, cfg.beams))
    el = el + np.radians(cfg.beam_jitter_deg) * rng.normal(size=cfg.beams)
    az0 = rng.uniform(0, 2 * np.pi)
    az = az0 + np.arange(cfg.azimuth_steps) * (2 * np.pi / cfg.azimuth_steps)
    e, a = np.meshgrid(el, az)  # (A, B)
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    ring = np.tile(np.arange(cfg.beams, dtype=np.uint16), cfg.azimuth_steps)
    return dirs, ring, e.ravel()


def _hits(scene: Scene, pose: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
    world_dirs = dirs @ pose[:3, :3].T
    hit = scene.cast(pose[:3, 3], world_dirs)
    cos = np.abs((hit["normal"] * world_dirs).sum(1))
    hit["cos"] = np.where(np.isfinite(hit["t"]), np.clip(cos, 0.0, 1.0), 0.0)
    return hit


def _labels(scene: Scene, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ok = tri >= 0
    label = np.full(len(tri), IGNORE_LABEL, np.uint16)
    instance = np.zeros(len(tri), np.uint16)
    label[ok] = scene.tri_label[tri[ok]]
    instance[ok] = scene.tri_instance[tri[ok]]
    return label, instance


def scan_lidar(scene: Scene, pose: np.ndarray, cfg: LidarConfig, rng: np.random.Generator,
               stamp: float = 0.0) -> tuple[Scan, np.ndarray]:
    """One LiDAR revolution from ``pose`` (sensor -> world, (4, 4)).

    Returns:
        the scan (unorganized, returns only; factors ``range`` and ``incidence`` set) and the
        per-point footprint area (N,) in m^2 (for the visible-fraction factor).
    """
    dirs, ring, el = lidar_directions(cfg, rng)
    hit = _hits(scene, pose, dirs)
    t = hit["t"].astype(np.float64)
    keep = np.isfinite(t) & (t >= cfg.min_range) & (t <= cfg.max_range)
    p_drop = cfg.dropout + cfg.grazing_dropout * (1 - hit["cos"]) ** 2
    keep &= rng.random(len(t)) >= p_drop
    t, dirs, ring, el, cos = t[keep], dirs[keep], ring[keep], el[keep], hit["cos"][keep]
    label, instance = _labels(scene, hit["tri"][keep])
    r = t + rng.normal(size=len(t)) * (cfg.range_noise + cfg.range_noise_rel * t)
    xyz = (dirs * r[:, None]).astype(np.float32)
    refl = scene.reflectivity[instance].astype(np.float64)
    inten = refl * (0.25 + 0.75 * cos) / (1 + (t / 80.0) ** 2)
    inten = np.clip(inten + cfg.intensity_noise * rng.normal(size=len(t)), 0, 1)
    d_az, d_el = 2 * np.pi / cfg.azimuth_steps, np.radians(cfg.fov_up_deg - cfg.fov_down_deg) / \
        max(cfg.beams - 1, 1)
    foot = t ** 2 * d_az * d_el * np.cos(el) / np.maximum(cos, 0.1)
    scan = Scan(xyz=xyz, intensity=inten.astype(np.float32), ring=ring.astype(np.uint16),
                label=label, instance=instance, pose=np.asarray(pose, np.float64), stamp=stamp,
                factors={"range": t.astype(np.float32),
                         "incidence": np.arccos(cos).astype(np.float32)},
                domain="outdoor", frame_id=cfg.frame_id)
    return scan, foot


def scan_depth(scene: Scene, pose: np.ndarray, cfg: DepthCameraConfig, rng: np.random.Generator,
               stamp: float = 0.0) -> tuple[Scan, np.ndarray]:
    """One depth image from ``pose`` (optical frame -> world, (4, 4)).

    Returns:
        the organized scan (H*W points, NaN where no return; ``range`` and ``incidence``
        factors NaN there) and the per-pixel footprint area (H*W,) m^2 (0 where no return).
    """
    fx, fy, cx, cy = cfg.intrinsics()
    H, W = cfg.height, cfg.width
    v, u = np.mgrid[0:H, 0:W]
    ray = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, dtype=np.float64)], -1)
    ray = ray.reshape(-1, 3)
    dirs = ray / np.linalg.norm(ray, axis=1, keepdims=True)
    hit = _hits(scene, pose, dirs)
    z = (hit["t"] * dirs[:, 2]).astype(np.float64)  # inf stays inf
    valid = np.isfinite(z) & (z >= cfg.min_depth) & (z <= cfg.max_depth)
    zi = np.where(valid, z, np.inf).reshape(H, W)
    # Depth edges: a 4-neighbour differs by more than a depth-relative threshold.
    thr = 0.04 + 0.03 * np.where(np.isfinite(zi), zi, 0)
    edge = np.zeros((H, W), bool)
    other = np.full((H, W), np.inf)
    for axis in (0, 1):
        for shift in (1, -1):
            nb = np.roll(zi, shift, axis)
            with np.errstate(invalid="ignore"):
                d = np.abs(np.nan_to_num(nb - zi, nan=np.inf, posinf=np.inf, neginf=np.inf))
            e = d > thr
            edge |= e
            other = np.where(e & np.isfinite(nb) & (nb > zi) & ~np.isfinite(other), nb, other)
    edge, other = edge.ravel(), other.ravel()
    fly = valid & edge & np.isfinite(other) & (rng.random(H * W) < cfg.flying_pixels)
    z = np.where(fly, z + rng.uniform(0.1, 0.9, H * W) * (other - z), z)
    p_drop = cfg.dropout + cfg.grazing_dropout * (1 - hit["cos"]) ** 2 + cfg.edge_dropout * edge
    valid &= rng.random(H * W) >= p_drop
    sigma = cfg.noise_scale * (cfg.noise_a + cfg.noise_b * (np.where(valid, z, 0) - 0.4) ** 2)
    zn = z + sigma * rng.normal(size=H * W)
    xyz = np.where(valid[:, None], ray * zn[:, None], np.nan).astype(np.float32)
    label, instance = _labels(scene, np.where(valid, hit["tri"], -1))
    rng_ = np.where(valid, hit["t"], np.nan).astype(np.float32)
    inc = np.where(valid, np.arccos(hit["cos"]), np.nan).astype(np.float32)
    foot = np.where(valid, z ** 2 / (fx * fy) / np.maximum(hit["cos"], 0.1), 0.0)
    inten = None
    if cfg.intensity:
        refl = scene.reflectivity[instance].astype(np.float64)
        amp = refl * (0.3 + 0.7 * hit["cos"])
        if not cfg.intensity_range_compensated:
            amp = amp / (1.0 + (np.where(valid, z, 0) / 3.0) ** 2)
        amp = np.clip(amp + cfg.intensity_noise * rng.normal(size=H * W), 0.0, 1.0)
        inten = np.where(valid, amp, 0.0).astype(np.float32)
    rgb = _color_image(scene, instance, valid, hit["cos"], cfg, rng) if cfg.color else None
    scan = Scan(xyz=xyz, intensity=inten, ring=None, label=label, instance=instance,
                pose=np.asarray(pose, np.float64), stamp=stamp,
                factors={"range": rng_, "incidence": inc}, domain="indoor",
                height=H, width=W, frame_id=cfg.frame_id, rgb=rgb)
    return scan, foot


def _color_image(scene: Scene, instance: np.ndarray, valid: np.ndarray, cos: np.ndarray,
                 cfg: DepthCameraConfig, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) float32 colour: albedo x Lambert shading x exposure x white balance + noise.

    Draws from a jumped copy of ``rng``: ``rng`` itself is not advanced, so the other arrays of
    this and later scans are the same with or without colour.
    """
    crng = np.random.Generator(rng.bit_generator.jumped())
    albedo = (scene.color if scene.color is not None
              else np.full((scene.num_instances + 1, 3), 0.5, np.float32))
    shade = (0.55 + 0.45 * np.clip(cos, 0.0, 1.0))[:, None]
    exposure = crng.uniform(*cfg.exposure_range)
    rgb = albedo[instance].astype(np.float64) * shade * exposure * np.asarray(cfg.color_gain)
    rgb = np.clip(rgb + cfg.color_noise * crng.normal(size=rgb.shape), 0.0, 1.0)
    return np.where(valid[:, None], rgb, 0.0).astype(np.float32)
