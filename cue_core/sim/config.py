"""Configuration of the simulator: sensors, scenes, hardness factors, label noise, datasets.

Defaults are written once, here. Load from YAML with :func:`cue_core.config.load_yaml`; every
class checks its ranges in ``validate()``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, get_args

from cue_core.config import check_range
from cue_core.errors import ConfigError

__all__ = [
    "LidarConfig",
    "DepthCameraConfig",
    "SceneConfig",
    "FactorConfig",
    "LabelNoiseConfig",
    "PairConfig",
    "DatasetConfig",
    "shifted_lidar",
    "shifted_camera",
    "APPEARANCES",
]

#: Per-class reflectivity kinds of :class:`SceneConfig` (``appearance``); the first is the default.
Appearance = Literal["distinct", "ambiguous"]
APPEARANCES: tuple[str, ...] = get_args(Appearance)


@dataclass
class LidarConfig:
    """A spinning LiDAR (sensor frame: x forward, y left, z up; ring 0 = lowest beam)."""

    beams: int = 32  # number of lasers (rings)
    fov_up_deg: float = 10.0  # elevation of the highest beam
    fov_down_deg: float = -30.0  # elevation of the lowest beam
    azimuth_steps: int = 1024  # firings per revolution
    min_range: float = 0.8  # m; closer returns are dropped (the car body)
    max_range: float = 60.0  # m; farther returns are dropped
    range_noise: float = 0.02  # m, std of additive range noise
    range_noise_rel: float = 0.001  # std of range noise proportional to range
    beam_jitter_deg: float = 0.08  # std of per-beam elevation calibration error (fixed per scan)
    dropout: float = 0.04  # probability a return is lost at random
    grazing_dropout: float = 0.5  # extra loss probability at grazing incidence, * (1-|cos|)^2
    intensity_noise: float = 0.05  # std of additive intensity noise (intensity in [0, 1])
    mount_height: float = 1.73  # m above the road
    frame_id: str = "lidar"

    def validate(self) -> None:
        check_range("lidar.beams", self.beams, 1, 256)
        check_range("lidar.azimuth_steps", self.azimuth_steps, 8, 8192)
        if self.fov_up_deg <= self.fov_down_deg:
            raise ConfigError("lidar.fov_up_deg must be > lidar.fov_down_deg")
        check_range("lidar.min_range", self.min_range, 0.0)
        if self.max_range <= self.min_range:
            raise ConfigError("lidar.max_range must be > lidar.min_range")
        for name in ("range_noise", "range_noise_rel", "beam_jitter_deg", "intensity_noise"):
            check_range(f"lidar.{name}", getattr(self, name), 0.0)
        check_range("lidar.dropout", self.dropout, 0.0, 1.0)
        check_range("lidar.grazing_dropout", self.grazing_dropout, 0.0, 1.0)


@dataclass
class DepthCameraConfig:
    """A depth camera (optical frame: z forward, x right, y down), organized height x width."""

    width: int = 192  # pixels
    height: int = 144  # pixels
    hfov_deg: float = 70.0  # horizontal field of view, used when fx is None
    fx: float | None = None  # focal length in pixels; None: from hfov_deg
    fy: float | None = None  # None: equal to fx
    cx: float | None = None  # principal point; None: image centre
    cy: float | None = None
    min_depth: float = 0.3  # m
    max_depth: float = 4.5  # m
    noise_a: float = 0.0012  # axial noise std = scale * (a + b * (z - 0.4)^2), Kinect model
    noise_b: float = 0.0019
    noise_scale: float = 1.5  # multiplies the axial noise
    dropout: float = 0.03  # random missing pixels
    grazing_dropout: float = 0.6  # extra missing probability * (1-|cos|)^2
    edge_dropout: float = 0.3  # probability a pixel at a depth edge is missing
    flying_pixels: float = 0.3  # probability an edge pixel gets a depth between fg and bg
    height_range: tuple[float, float] = (1.1, 1.7)  # camera height above the floor, m
    pitch_range_deg: tuple[float, float] = (-40.0, -5.0)  # look-down angle range
    frame_id: str = "camera_depth_optical_frame"
    # IR amplitude per pixel (ToF / structured-light cameras give one): the surface's
    # reflectivity x incidence falloff x range falloff + noise; False = no intensity channel.
    intensity: bool = True
    intensity_noise: float = 0.03
    # True: the camera divides the range falloff out with its own depth (a calibrated
    # reflectivity image, as some ToF SDKs give), so only the incidence falloff remains.
    intensity_range_compensated: bool = False
    # An RGB image registered to the depth (an RGB-D camera): the instance's albedo x Lambert
    # shading x a per-image auto-exposure gain x the white balance + noise, 0 where no return;
    # False = no colour. Colour draws come from their own stream: the other arrays are the same.
    color: bool = True
    color_noise: float = 0.03  # std of additive noise per channel (colour in [0, 1])
    color_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)  # white balance (R, G, B gains)
    exposure_range: tuple[float, float] = (0.8, 1.2)  # per-image auto-exposure gain

    def validate(self) -> None:
        check_range("camera.width", self.width, 4, 4096)
        check_range("camera.height", self.height, 4, 4096)
        check_range("camera.hfov_deg", self.hfov_deg, 1.0, 170.0)
        check_range("camera.min_depth", self.min_depth, 0.0)
        if self.max_depth <= self.min_depth:
            raise ConfigError("camera.max_depth must be > camera.min_depth")
        for name in ("dropout", "grazing_dropout", "edge_dropout", "flying_pixels"):
            check_range(f"camera.{name}", getattr(self, name), 0.0, 1.0)
        for name in ("noise_a", "noise_b", "noise_scale", "intensity_noise", "color_noise"):
            check_range(f"camera.{name}", getattr(self, name), 0.0)
        if len(self.color_gain) != 3 or min(self.color_gain) < 0:
            raise ConfigError(f"camera.color_gain must be three gains >= 0, got {self.color_gain}")
        lo, hi = self.exposure_range
        if not 0 < lo <= hi:
            raise ConfigError(f"camera.exposure_range must be (low, high) with 0 < low <= high, "
                              f"got {self.exposure_range}")

    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels, filling the defaults."""
        fx = self.fx if self.fx is not None else (
            0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2))
        fy = self.fy if self.fy is not None else fx
        cx = self.cx if self.cx is not None else (self.width - 1) / 2
        cy = self.cy if self.cy is not None else (self.height - 1) / 2
        return fx, fy, cx, cy


@dataclass
class SceneConfig:
    """How scenes are drawn. ``shifted`` draws unseen layouts and object shapes."""

    variant: Literal["standard", "shifted"] = "standard"
    furniture_density: float = 1.0  # multiplies the number of furniture pieces / street objects
    clutter: float = 1.0  # multiplies small clutter objects (indoor: ignore-labelled props)
    street_length: float = 140.0  # m (outdoor)
    # per-class reflectivity (LiDAR intensity / IR amplitude): "distinct" = each class its
    # material's own, narrower range; "ambiguous" = overlapping ranges (most indoor classes one
    # wide range; the only kind before manifest format 2, used by the benchmark of
    # docs/results.md and the shipped models). Same geometry either way (the same random draws).
    appearance: Appearance = APPEARANCES[0]
    # multiplies how often the classes with the fewest points are placed (outdoor: bicycles,
    # motorcycles, riders, gravel patches, fenced gaps; indoor: sofas, toilets, vanities, other
    # furniture, and bathtubs with their shower curtains by its square), so a short run sees
    # enough of them. 1.0 = the counts before manifest format 3, the same random draws (the
    # benchmark of docs/results.md and the shipped models).
    small_objects: float = 2.0
    # revision of the "distinct" reflectivity table: 1 = before manifest format 3; 2 = outdoor
    # gravel / paved islands (other-ground) bright, fences dark, bicyclists bright and
    # motorcyclists dark, apart from the neighbours they were taken for (sidewalk; buildings,
    # vans; people). Ignored by "ambiguous".
    distinct_revision: int = 2

    def validate(self) -> None:
        if self.appearance not in APPEARANCES:
            raise ConfigError(f"scene.appearance must be one of {list(APPEARANCES)}, "
                              f"got {self.appearance!r}")
        check_range("scene.furniture_density", self.furniture_density, 0.1, 5.0)
        check_range("scene.clutter", self.clutter, 0.0, 5.0)
        check_range("scene.small_objects", self.small_objects, 0.0, 5.0)
        check_range("scene.distinct_revision", self.distinct_revision, 1, 2)
        check_range("scene.street_length", self.street_length, 40.0, 1000.0)


@dataclass
class FactorConfig:
    """Per-point hardness factors; lengths in metres, None means the domain default."""

    density_voxel: float | None = None  # voxel edge for points-per-voxel (indoor 0.05, out 0.2)
    boundary_cap: float | None = None  # boundary distances are capped here (indoor 0.5, out 2)
    confusable_radius: float | None = None  # partner class within this -> flag (0.5 / 2.0)

    def resolved(self, domain: str) -> tuple[float, float, float]:
        """(density_voxel, boundary_cap, confusable_radius) for ``domain``."""
        d = (0.05, 0.5, 0.5) if domain == "indoor" else (0.2, 2.0, 2.0)
        return (self.density_voxel or d[0], self.boundary_cap or d[1],
                self.confusable_radius or d[2])

    def validate(self) -> None:
        for name in ("density_voxel", "boundary_cap", "confusable_radius"):
            value = getattr(self, name)
            if value is not None:
                check_range(f"factors.{name}", value, 0.0, low_open=True)


@dataclass
class LabelNoiseConfig:
    """Optional annotation noise: labels flipped to the neighbouring class near boundaries."""

    fraction: float = 0.0  # probability a point within `band` of a boundary is flipped
    band: float | None = None  # m; None: 0.05 indoor, 0.2 outdoor

    def resolved_band(self, domain: str) -> float:
        """The band width for ``domain``."""
        return self.band if self.band is not None else (0.05 if domain == "indoor" else 0.2)

    def validate(self) -> None:
        check_range("label_noise.fraction", self.fraction, 0.0, 1.0)
        if self.band is not None:
            check_range("label_noise.band", self.band, 0.0, low_open=True)


@dataclass
class PairConfig:
    """Registration pairs: indoor fused fragments, outdoor LiDAR scans a few metres apart."""

    overlap_bins: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)  # bin edges of the overlap ratio
    overlap_cell: float | None = None  # m, cell for the overlap ratio; None: 0.075 / 0.3
    fragment_views: int = 5  # depth views fused per indoor fragment
    fragment_voxel: float = 0.025  # m, voxel of the fused fragment
    fragments_per_scene: int = 8  # fragments along one indoor trajectory
    lidar_spacing: tuple[float, float] = (1.0, 12.0)  # m between the scans of a pair
    scans_per_street: int = 12  # LiDAR poses along one street to draw pairs from

    def validate(self) -> None:
        bins = self.overlap_bins
        if len(bins) < 2 or any(b >= a for a, b in zip(bins[1:], bins)) or bins[0] < 0 \
                or bins[-1] > 1:
            raise ConfigError(f"pairs.overlap_bins must increase within [0, 1], got {bins}")
        check_range("pairs.fragment_views", self.fragment_views, 1, 100)
        check_range("pairs.fragment_voxel", self.fragment_voxel, 0.0, low_open=True)
        check_range("pairs.fragments_per_scene", self.fragments_per_scene, 2, 200)
        check_range("pairs.scans_per_street", self.scans_per_street, 2, 200)
        if self.lidar_spacing[0] > self.lidar_spacing[1]:
            raise ConfigError("pairs.lidar_spacing must be (low, high) with low <= high")


def shifted_lidar() -> LidarConfig:
    """The test-time "different sensor": 40 beams, narrower FOV, higher mount, more noise."""
    return LidarConfig(beams=40, fov_up_deg=7.0, fov_down_deg=-22.0, azimuth_steps=900,
                       range_noise=0.04, range_noise_rel=0.002, dropout=0.08,
                       intensity_noise=0.1, mount_height=1.95, beam_jitter_deg=0.15)


def shifted_camera() -> DepthCameraConfig:
    """The test-time "different sensor": wider FOV, other resolution, twice the noise, a warmer
    white balance."""
    return DepthCameraConfig(width=212, height=120, hfov_deg=86.0, noise_scale=3.0,
                             dropout=0.06, edge_dropout=0.5, flying_pixels=0.5,
                             height_range=(0.9, 1.9), intensity_noise=0.06, color_noise=0.06,
                             color_gain=(1.12, 1.0, 0.85), exposure_range=(0.65, 1.3))


@dataclass
class DatasetConfig:
    """A dataset on disk: splits, sizes, sensors and scenes (``--help`` of make_dataset)."""

    domain: Literal["indoor", "outdoor"] = "indoor"
    kind: Literal["scans", "pairs"] = "scans"
    seed: int = 0  # fixes every split
    n_train: int = 300  # scans (or pairs) per split
    n_val: int = 60
    n_test: int = 60  # in-distribution test part
    n_shifted: int = 60  # shifted test part (unseen layouts/shapes, more noise, other sensor)
    scans_per_scene: int = 3  # scans of one scene stay in one split
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: DepthCameraConfig = field(default_factory=DepthCameraConfig)
    shifted_lidar: LidarConfig = field(default_factory=shifted_lidar)
    shifted_camera: DepthCameraConfig = field(default_factory=shifted_camera)
    scene: SceneConfig = field(default_factory=SceneConfig)
    factors: FactorConfig = field(default_factory=FactorConfig)
    label_noise: LabelNoiseConfig = field(default_factory=LabelNoiseConfig)
    pairs: PairConfig = field(default_factory=PairConfig)

    def validate(self) -> None:
        for name in ("n_train", "n_val", "n_test", "n_shifted"):
            check_range(name, getattr(self, name), 0)
        check_range("scans_per_scene", self.scans_per_scene, 1, 100)
