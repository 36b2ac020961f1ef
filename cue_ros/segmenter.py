"""The segmenter node: PointCloud2 in, the same cloud with per-point label and uncertainty out.

Run it as ``ros2 run cue_ros segmenter --ros-args --params-file config/segmenter_cue_plus.yaml``
or, with the pip ROS wheels, ``python -m cue_ros.segmenter --ros-args ...``. Interfaces, fields,
parameters and diagnostics keys: ``docs/segmenter.md``.

Design (keeping up): the subscription (keep-last-1, its own MutuallyExclusiveCallbackGroup) only
puts the message into a one-message "latest cloud" slot and wakes a worker thread; a cloud still
waiting in the slot when a newer one arrives is dropped and counted (``dropped_backlog``), so no
backlog can build however slow the model is. The worker thread converts, runs the
:class:`~cue_core.pipeline.SegmentationPipeline` (under ``torch.inference_mode``) and publishes
exactly one labelled cloud per processed input. Parameter services, the diagnostics timer and the
subscription run on a two-thread executor, so a model swap (a ``method`` change loads the new
checkpoint inside the parameter callback, before the value applies) never blocks the input.

Everything a message goes through is :meth:`CloudProcessor.process`, which needs no DDS: the
fuzz test calls it in-process, the worker calls it for every cloud.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Literal

import numpy as np
import torch

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String

from cue_core.config import check_range, from_dict
from cue_core.errors import ConfigError, CueError, DataError, PointCloudError
from cue_core.methods import SEGMENTATION_METHODS
from cue_core.pipeline import (
    MissingInputField,
    PipelineConfig,
    SegmentationPipeline,
    SegmentationResult,
    cloud_inputs,
    output_fields,
)
from cue_core.shipped import DOMAINS, SHIPPED_METHODS, load_segmentation_pipeline
from cue_ros.pointcloud import append_fields, read_points

__all__ = [
    "NODE_NAME",
    "SegmenterConfig",
    "PARAMETERS",
    "COUNTERS",
    "ProcessOptions",
    "SegmenterStats",
    "CloudProcessor",
    "SegmenterNode",
    "classes_message",
    "run",
    "main",
]

NODE_NAME = "segmenter"
_PIPE = PipelineConfig()  # read-only: the pipeline's defaults, the one place they are written


@dataclass
class SegmenterConfig:
    """The node's parameters (one flat namespace, the same names as in the YAML files)."""

    # Uncertainty method; the shipped ones run without `checkpoint`.
    method: str = "cue_plus"
    # Domain of the shipped model: outdoor (LiDAR) or indoor (depth camera).
    domain: Literal["outdoor", "indoor"] = "outdoor"
    # Explicit checkpoint file ("" = the model the index lists for domain + method).
    checkpoint: str = ""
    # Directory with index.json + checkpoints replacing the shipped weights ("" = shipped).
    model_dir: str = ""
    # Calibration JSON (bag_eval --fit-calibration) replacing the checkpoint's map ("" = none).
    calibration: str = ""
    # Inference device.
    device: Literal["cpu", "cuda"] = "cpu"
    voxel_size: float = _PIPE.voxel_size
    max_points: int = _PIPE.max_points
    min_points: int = _PIPE.min_points
    max_range: float = _PIPE.max_range
    intensity_scale: float = _PIPE.intensity_scale
    threads: int = _PIPE.threads
    # Input field names.
    x_field: str = "x"
    y_field: str = "y"
    z_field: str = "z"
    intensity_field: str = "intensity"
    # Packed colour field (float32 0x00RRGGBB), read only by models with a colour input.
    rgb_field: str = "rgb"
    # Append a packed `rgb` field coloured by uncertainty (RViz: colour transformer RGB8).
    publish_rgb: bool = True
    # Uncertainty mapped to blue (first) .. red (second).
    uncertainty_colormap_range: list[float] = field(default_factory=lambda: [0.0, 1.0])
    # Points above this uncertainty count into the diagnostics' fraction_uncertain.
    uncertainty_threshold: float = 0.5
    # Seconds between /diagnostics messages.
    diagnostics_period: float = 1.0
    # QoS of `points` (REP-2003 sensor data: best effort, keep last) and `points_labelled`.
    input_qos_depth: int = 1
    input_qos_reliability: Literal["best_effort", "reliable"] = "best_effort"
    output_qos_depth: int = 2
    output_qos_reliability: Literal["best_effort", "reliable"] = "reliable"

    def validate(self) -> None:
        """Value checks that need no other parameter (ConfigError naming the parameter)."""
        if self.method not in SEGMENTATION_METHODS:
            raise ConfigError(f"method {self.method!r} is unknown; allowed: "
                              f"{list(SEGMENTATION_METHODS)}")
        PipelineConfig(**self.pipeline_kwargs()).validate()
        for name in ("x_field", "y_field", "z_field", "intensity_field", "rgb_field"):
            if not getattr(self, name):
                raise ConfigError(f"{name} must not be empty")
        rng = self.uncertainty_colormap_range
        if len(rng) != 2 or not all(math.isfinite(v) for v in rng) or not rng[0] < rng[1]:
            raise ConfigError("uncertainty_colormap_range must be two finite numbers [vmin, "
                              f"vmax] with vmin < vmax, got {list(rng)}")
        check_range("diagnostics_period", self.diagnostics_period, 0.0, low_open=True)
        check_range("input_qos_depth", self.input_qos_depth, 1, 100)
        check_range("output_qos_depth", self.output_qos_depth, 1, 100)

    def check_model_source(self) -> None:
        """A method without a shipped model needs an explicit ``checkpoint``."""
        if not self.checkpoint and self.method not in SHIPPED_METHODS:
            raise ConfigError(
                f"method {self.method!r} has no shipped model; set `checkpoint` to a checkpoint "
                f"trained for it (shipped: {list(SHIPPED_METHODS)})")

    def pipeline_kwargs(self) -> dict[str, Any]:
        """The :class:`PipelineConfig` fields of this config."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(PipelineConfig)}


@dataclass(frozen=True)
class ParamSpec:
    """How one parameter is declared: description, range, read-only."""

    description: str
    low: float | None = None
    high: float | None = None
    read_only: bool = False


#: Descriptor data of every parameter (names = SegmenterConfig fields).
PARAMETERS: dict[str, ParamSpec] = {
    "method": ParamSpec("uncertainty method: se, temp_scaling, cue, cue_plus, cue_plus_summed "
                        "(shipped); au, dul, rul, mcd, aux_error need `checkpoint`; switchable "
                        "at run time"),
    "domain": ParamSpec("shipped model domain: outdoor or indoor"),
    "checkpoint": ParamSpec("explicit checkpoint file; empty = the indexed model of domain + "
                            "method"),
    "model_dir": ParamSpec("directory with index.json and checkpoints; empty = the shipped "
                           "cue_core/weights"),
    "calibration": ParamSpec("calibration JSON replacing the checkpoint's confidence map; "
                             "empty = the checkpoint's"),
    "device": ParamSpec("inference device: cpu or cuda"),
    "voxel_size": ParamSpec("voxel edge in metres; 0 = the checkpoint's", 0.0, 10.0),
    "max_points": ParamSpec("clouds with more points are dropped (counted)", 1, 100_000_000),
    "min_points": ParamSpec("clouds with fewer finite points get no labels", 1, 100_000_000),
    "max_range": ParamSpec("points farther than this (m) get no label; 0 = no limit", 0.0, 1e5),
    "intensity_scale": ParamSpec("intensity is divided by this before the network", 1e-9, 1e9),
    "threads": ParamSpec("torch intra-op threads; 0 = torch's default", 0, 256),
    "x_field": ParamSpec("name of the x field of the input"),
    "y_field": ParamSpec("name of the y field of the input"),
    "z_field": ParamSpec("name of the z field of the input"),
    "intensity_field": ParamSpec("name of the intensity field (read if the model uses it)"),
    "rgb_field": ParamSpec("name of the packed colour field (read if the model uses colour)"),
    "publish_rgb": ParamSpec("append a packed rgb field coloured by uncertainty"),
    "uncertainty_colormap_range": ParamSpec("[vmin, vmax]: uncertainty mapped blue .. red"),
    "uncertainty_threshold": ParamSpec("diagnostics fraction_uncertain counts points above "
                                       "this uncertainty", 0.0, 1e9),
    "diagnostics_period": ParamSpec("seconds between /diagnostics messages", 0.01, 3600.0,
                                    read_only=True),
    "input_qos_depth": ParamSpec("history depth of the points subscription", 1, 100,
                                 read_only=True),
    "input_qos_reliability": ParamSpec("points subscription: best_effort or reliable",
                                       read_only=True),
    "output_qos_depth": ParamSpec("history depth of points_labelled", 1, 100, read_only=True),
    "output_qos_reliability": ParamSpec("points_labelled: reliable or best_effort",
                                        read_only=True),
}

#: Parameters whose change needs a new pipeline (the model is reloaded before the value applies).
_MODEL_PARAMETERS = frozenset(
    ["method", "domain", "checkpoint", "model_dir", "calibration", "device"]
    + [f.name for f in dataclasses.fields(PipelineConfig)])

#: Diagnostics counters (each reason its own key), in the order they are published.
COUNTERS: dict[str, str] = {
    "clouds_in": "clouds received",
    "clouds_out": "labelled clouds published",
    "clouds_empty": "clouds with zero points (published with the new, empty fields)",
    "clouds_bigendian": "big-endian clouds (read and answered in their byte order)",
    "clouds_with_invalid_points": "clouds with points that got no label (NaN/inf, range)",
    "clouds_below_min_points": "clouds with fewer than min_points finite points (all 255)",
    "points_no_label": "points published with label 255",
    "dropped_backlog": "clouds replaced by a newer one before they were processed",
    "dropped_truncated": "len(data) != row_step * height",
    "dropped_malformed": "inconsistent layout (fields, point_step, row_step, datatypes)",
    "dropped_no_xyz": "no x/y/z field of the configured names",
    "dropped_no_intensity": "the model reads intensity and the cloud has none",
    "dropped_no_rgb": "the model reads colour and the cloud has no rgb field",
    "dropped_too_many_points": "more points than max_points",
    "dropped_field_conflict": "the input already has a label/uncertainty/confidence field",
    "dropped_pipeline_error": "the pipeline refused the cloud (e.g. coordinates off the grid)",
    "dropped_internal_error": "unexpected error (logged with its traceback)",
    "model_swaps": "models loaded at run time (parameter changes)",
}


@dataclass(frozen=True)
class ProcessOptions:
    """How messages are read and answered (the non-model parameters)."""

    x_field: str = "x"
    y_field: str = "y"
    z_field: str = "z"
    intensity_field: str = "intensity"
    publish_rgb: bool = True
    rgb_range: tuple[float, float] = (0.0, 1.0)
    uncertainty_threshold: float = 0.5
    rgb_field: str = "rgb"

    @classmethod
    def from_config(cls, cfg: SegmenterConfig) -> ProcessOptions:
        """The options a :class:`SegmenterConfig` sets."""
        lo, hi = cfg.uncertainty_colormap_range
        return cls(cfg.x_field, cfg.y_field, cfg.z_field, cfg.intensity_field,
                   cfg.publish_rgb, (float(lo), float(hi)), cfg.uncertainty_threshold,
                   cfg.rgb_field)


class SegmenterStats:
    """Thread-safe counters and rolling windows behind the diagnostics.

    Latency: the last 100 processed clouds (receipt -> labelled message built). Uncertainty mean
    and fraction above the threshold: labelled points of the last 10 processed clouds.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.counters: dict[str, int] = {k: 0 for k in COUNTERS}
        self._latency: deque[float] = deque(maxlen=100)
        self._uncert: deque[tuple[float, int, int]] = deque(maxlen=10)

    def inc(self, key: str, by: int = 1) -> None:
        """Add ``by`` to counter ``key`` (one of :data:`COUNTERS`)."""
        with self._lock:
            self.counters[key] += by

    def record(self, latency_s: float, uncertainty: np.ndarray, threshold: float) -> None:
        """Add one processed cloud: latency and its labelled points' uncertainties (K,)."""
        u = uncertainty[np.isfinite(uncertainty)]
        with self._lock:
            self._latency.append(latency_s)
            self._uncert.append((float(u.sum(dtype=np.float64)), int(u.size),
                                 int((u > threshold).sum())))

    def snapshot(self) -> dict[str, float | int]:
        """Counters plus latency_p50_ms / latency_p95_ms, mean_uncertainty, fraction_uncertain."""
        with self._lock:
            out: dict[str, float | int] = dict(self.counters)
            lat = np.asarray(self._latency, np.float64) * 1e3
            s = sum(x[0] for x in self._uncert)
            n = sum(x[1] for x in self._uncert)
            above = sum(x[2] for x in self._uncert)
        out["latency_p50_ms"] = float(np.percentile(lat, 50)) if lat.size else math.nan
        out["latency_p95_ms"] = float(np.percentile(lat, 95)) if lat.size else math.nan
        out["mean_uncertainty"] = s / n if n else math.nan
        out["fraction_uncertain"] = above / n if n else math.nan
        return out


class CloudProcessor:
    """One PointCloud2 -> its labelled cloud (or None when dropped); no DDS involved.

    Args:
        pipeline: the model to run (swap with :meth:`set_pipeline`).
        options: field names, rgb, threshold.
        stats: counters to update (a fresh one when None).
        warn: called with (reason key, message) when a cloud is dropped (the node throttles).
    """

    def __init__(
        self, pipeline: SegmentationPipeline, options: ProcessOptions | None = None,
        stats: SegmenterStats | None = None, warn: Callable[[str, str], None] | None = None,
    ) -> None:
        self._lock = threading.Lock()
        self._pipeline = pipeline
        self._options = options or ProcessOptions()
        self.stats = stats or SegmenterStats()
        self._warn = warn or (lambda key, text: None)

    @property
    def pipeline(self) -> SegmentationPipeline:
        """The pipeline in use."""
        return self._pipeline

    def set_pipeline(self, pipeline: SegmentationPipeline) -> None:
        """Use ``pipeline`` from the next cloud on."""
        with self._lock:
            self._pipeline = pipeline

    def set_options(self, options: ProcessOptions) -> None:
        """Use ``options`` from the next cloud on."""
        with self._lock:
            self._options = options

    def _drop(self, key: str, text: str) -> None:
        self.stats.inc(key)
        self._warn(key, text)

    def process(self, msg: Any, received: float | None = None) -> PointCloud2 | None:
        """Label one cloud; bad input is counted and answered with None, never raised.

        Args:
            msg: a PointCloud2 (rclpy's).
            received: ``time.monotonic()`` when it arrived (latency start); now when None.

        Returns:
            The input cloud (header, every point and field, height x width, byte order) plus
            label / uncertainty / confidence (/ rgb), or None when the cloud was dropped.
        """
        start = time.monotonic() if received is None else received
        with self._lock:
            pipeline, opts = self._pipeline, self._options
        try:
            return self._process(msg, pipeline, opts, start)
        except Exception as err:  # the node must survive anything a message can do
            self._drop("dropped_internal_error",
                       f"unexpected error on a cloud: {err}\n{traceback.format_exc()}")
            return None

    def _read(
        self, msg: Any, pipeline: SegmentationPipeline, opts: ProcessOptions,
    ) -> tuple[np.ndarray, tuple[np.ndarray | None, np.ndarray | None]] | None:
        """The points of an acceptable cloud (structured (N,)) and the model's extra inputs
        (intensity, rgb; None where it does not read them), or None (dropped, counted)."""
        try:
            height, row_step = int(msg.height), int(msg.row_step)
            size = memoryview(msg.data).nbytes
        except (TypeError, ValueError, AttributeError) as err:
            self._drop("dropped_malformed", f"malformed cloud: {err}")
            return None
        if size != row_step * height:
            self._drop("dropped_truncated", f"cloud data has {size} bytes but row_step * "
                       f"height = {row_step} * {height} = {row_step * height}; dropped")
            return None
        try:
            points = read_points(msg)
        except PointCloudError as err:
            self._drop("dropped_malformed", f"malformed cloud dropped: {err}")
            return None
        names = points.dtype.names or ()
        n = int(points.shape[0])
        missing = [a for a in (opts.x_field, opts.y_field, opts.z_field) if a not in names]
        if n and missing:
            self._drop("dropped_no_xyz",
                       f"cloud has no field(s) {missing} (fields: {list(names)}); dropped")
            return None
        if n > pipeline.config.max_points:
            self._drop("dropped_too_many_points",
                       f"cloud has {n} points, more than max_points={pipeline.config.max_points}")
            return None
        clash = [k for k in ("label", "uncertainty", "confidence") if k in _names(msg, points)]
        if clash:
            self._drop("dropped_field_conflict",
                       f"input already has field(s) {clash}; rename them upstream")
            return None
        if n:
            try:
                inputs = cloud_inputs(points, pipeline.checkpoint.model.input_fields(),
                                      opts.intensity_field, opts.rgb_field)
            except MissingInputField as err:
                self._drop(f"dropped_no_{err.kind}", str(err))
                return None
        else:
            inputs = (None, None)
        return points, inputs

    def _process(
        self, msg: Any, pipeline: SegmentationPipeline, opts: ProcessOptions, start: float,
    ) -> PointCloud2 | None:
        read = self._read(msg, pipeline, opts)
        if read is None:
            return None
        points, (inten, rgb) = read
        n = int(points.shape[0])
        if n == 0:
            result = _empty_result(0)
            self.stats.inc("clouds_empty")
        else:
            with np.errstate(over="ignore", invalid="ignore"):
                xyz = np.stack([points[a].astype(np.float32)
                                for a in (opts.x_field, opts.y_field, opts.z_field)], axis=1)
            threads = pipeline.config.threads
            if threads and torch.get_num_threads() != threads:
                torch.set_num_threads(threads)  # per thread under OpenMP: set in the worker
            try:
                result = pipeline.run(xyz, inten, rgb=rgb)
            except DataError as err:
                self._drop("dropped_pipeline_error", f"cloud refused by the pipeline: {err}")
                return None
        use_rgb = opts.publish_rgb and "rgb" not in _names(msg, points)
        out = append_fields(msg, output_fields(result, rgb_range=opts.rgb_range if use_rgb
                                               else None))
        if bool(msg.is_bigendian):
            self.stats.inc("clouds_bigendian")
        no_label = int(n - result.valid.sum())
        if no_label:
            self.stats.inc("points_no_label", no_label)
            self.stats.inc("clouds_with_invalid_points")
            if int(pipeline.valid_mask(xyz).sum()) < pipeline.config.min_points:
                self.stats.inc("clouds_below_min_points")
        self.stats.inc("clouds_out")
        self.stats.record(time.monotonic() - start, result.uncertainty[result.valid],
                          opts.uncertainty_threshold)
        return out


def _names(msg: Any, points: np.ndarray) -> set[str]:
    """Field names and component names (``name_i`` of count > 1 fields) of a cloud."""
    return set(points.dtype.names or ()) | {str(f.name) for f in msg.fields}


def _empty_result(n: int) -> SegmentationResult:
    return SegmentationResult(np.full(n, 255, np.uint16), np.full(n, np.nan, np.float32),
                              np.zeros(n, np.float32), np.zeros(n, bool))


def classes_message(pipeline: SegmentationPipeline, checkpoint: str) -> String:
    """The ``~/classes`` JSON: method, domain, checkpoint, and id -> name + RGB colour."""
    ckpt = pipeline.checkpoint
    doc = {
        "method": pipeline.method,
        "domain": ckpt.domain,
        "checkpoint": checkpoint,
        "no_label": 255,
        "classes": [
            {"id": i, "name": name, "color": [int(c) for c in ckpt.class_colors[i]]}
            for i, name in enumerate(ckpt.class_names)
        ],
    }
    return String(data=json.dumps(doc))


def _qos(depth: int, reliability: str) -> QoSProfile:
    rel = (ReliabilityPolicy.BEST_EFFORT if reliability == "best_effort"
           else ReliabilityPolicy.RELIABLE)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=rel,
                      durability=DurabilityPolicy.VOLATILE)


def _descriptor(name: str, default: Any, spec: ParamSpec) -> ParameterDescriptor:
    desc = ParameterDescriptor(
        name=name, type=Parameter.Type.from_parameter_value(default).value,
        description=spec.description, read_only=spec.read_only)
    if spec.low is not None:
        if isinstance(default, bool) or not isinstance(default, (int, float)):
            raise TypeError(f"range on non-numeric parameter {name}")
        if isinstance(default, int):
            desc.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high),
                                               step=1)]
        else:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(spec.low), to_value=float(spec.high), step=0.0)]
    choices = {"domain": DOMAINS, "device": ("cpu", "cuda"),
               "input_qos_reliability": ("best_effort", "reliable"),
               "output_qos_reliability": ("best_effort", "reliable"),
               "method": SEGMENTATION_METHODS}.get(name)
    if choices:
        desc.additional_constraints = "one of: " + ", ".join(choices)
    return desc


def _plain(value: Any) -> Any:
    if isinstance(value, (list, tuple)) or type(value).__name__ == "array":
        return [float(v) if isinstance(v, (int, float)) else v for v in value]
    return value


class SegmenterNode(Node):
    """ROS 2 adapter around :class:`CloudProcessor` (see the module docstring for the design).

    Raises (from the constructor):
        InvalidParameterValueException / InvalidParameterTypeException: a start-up parameter is
            invalid (the reason is in the exception).
        CueError: the model cannot be loaded.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self._ready = False
        self._warn_times: dict[str, float] = {}
        # Registered before any declaration, so start-up overrides go through the same checks.
        self.add_on_set_parameters_callback(self._on_set_parameters)
        defaults = dataclasses.asdict(SegmenterConfig())
        for name, spec in PARAMETERS.items():
            self.declare_parameter(name, defaults[name], _descriptor(name, defaults[name], spec))
        self.config = self._config_from({})
        self.config.check_model_source()
        pipeline = self._load(self.config)
        self.stats = SegmenterStats()
        self.processor = CloudProcessor(pipeline, ProcessOptions.from_config(self.config),
                                        self.stats, self._throttled_warn)
        cfg = self.config
        self._slot: tuple[Any, float] | None = None
        self._cond = threading.Condition()
        self._stopping = False
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._classes_pub = self.create_publisher(String, "~/classes", latched)
        self._out_pub = self.create_publisher(
            PointCloud2, "points_labelled", _qos(cfg.output_qos_depth, cfg.output_qos_reliability))
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._publish_classes()
        self._worker = threading.Thread(target=self._work, name="segmenter-worker", daemon=True)
        self._worker.start()
        self._sub = self.create_subscription(
            PointCloud2, "points", self._on_cloud,
            _qos(cfg.input_qos_depth, cfg.input_qos_reliability),
            callback_group=MutuallyExclusiveCallbackGroup())
        self._timer = self.create_timer(cfg.diagnostics_period, self._publish_diagnostics)
        self._ready = True
        self.get_logger().info(
            f"segmenting {self._sub.topic_name} -> {self._out_pub.topic_name} with "
            f"{pipeline.method} ({self._checkpoint_name(cfg)}) on {cfg.device}")

    # ---------------------------------------------------------------- parameters

    def _current(self) -> dict[str, Any]:
        return {name: _plain(self.get_parameter(name).value) for name in PARAMETERS
                if self.has_parameter(name)}

    def _config_from(self, updates: dict[str, Any]) -> SegmenterConfig:
        values = self._current()
        values.update(updates)
        return from_dict(SegmenterConfig, values, "segmenter")

    def _load(self, cfg: SegmenterConfig) -> SegmentationPipeline:
        return load_segmentation_pipeline(
            cfg.method, cfg.domain, checkpoint=cfg.checkpoint, model_dir=cfg.model_dir,
            calibration=cfg.calibration, config=PipelineConfig(**cfg.pipeline_kwargs()),
            device=cfg.device)

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        updates = {p.name: _plain(p.value) for p in params if p.name in PARAMETERS}
        try:
            cfg = self._config_from(updates)
            if not self._ready:  # start-up: each value on its own; the model loads after
                return SetParametersResult(successful=True)
            if not _MODEL_PARAMETERS.isdisjoint(updates):
                cfg.check_model_source()
                pipeline = self._load(cfg)  # before the value applies: a failure keeps the old
                self.processor.set_pipeline(pipeline)
                self.stats.inc("model_swaps")
                self.get_logger().info(f"model swapped: {pipeline.method} "
                                       f"({self._checkpoint_name(cfg)})")
            self.processor.set_options(ProcessOptions.from_config(cfg))
            self.config = cfg
            if not _MODEL_PARAMETERS.isdisjoint(updates):
                self._publish_classes()
        except CueError as err:
            self.get_logger().warning(f"parameter change refused: {err}")
            return SetParametersResult(successful=False, reason=str(err))
        except Exception as err:  # e.g. a CUDA runtime error: refuse, keep the running model
            if not self._ready:
                raise
            self.get_logger().error(f"parameter change refused: {type(err).__name__}: {err}")
            return SetParametersResult(successful=False, reason=f"{type(err).__name__}: {err}")
        return SetParametersResult(successful=True)

    def _checkpoint_name(self, cfg: SegmenterConfig) -> str:
        if cfg.checkpoint:
            return cfg.checkpoint
        where = cfg.model_dir or "shipped"
        return f"{where}:{cfg.domain}/{cfg.method}"

    # ---------------------------------------------------------------- data path

    def _on_cloud(self, msg: PointCloud2) -> None:
        now = time.monotonic()
        self.stats.inc("clouds_in")
        with self._cond:
            if self._slot is not None:
                self.stats.inc("dropped_backlog")
            self._slot = (msg, now)
            self._cond.notify()

    def _work(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return
                msg, received = self._slot
                self._slot = None
            out = self.processor.process(msg, received)
            if out is not None:
                try:
                    self._out_pub.publish(out)
                except Exception as err:  # context shut down under us: stop quietly
                    if not self._stopping:
                        self.get_logger().error(f"publishing failed: {err}")
                    return

    def stop(self, timeout: float = 0.5) -> None:
        """Stop the worker thread (waits at most ``timeout`` s for a cloud in progress)."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._worker.join(timeout)

    def _throttled_warn(self, key: str, text: str, period: float = 5.0) -> None:
        now = time.monotonic()
        if key == "dropped_internal_error" or now - self._warn_times.get(key, -1e9) >= period:
            self._warn_times[key] = now
            self.get_logger().warning(f"[{key}] {text}")

    # ---------------------------------------------------------------- outputs

    def _publish_classes(self) -> None:
        self._classes_pub.publish(
            classes_message(self.processor.pipeline, self._checkpoint_name(self.config)))

    def _publish_diagnostics(self) -> None:
        snap = self.stats.snapshot()
        drops = {k: v for k, v in snap.items() if k.startswith("dropped_") and v}
        status = DiagnosticStatus(
            name=f"{self.get_fully_qualified_name()}: segmentation", hardware_id="cue_ros",
            level=DiagnosticStatus.OK, message="ok")
        if any(k != "dropped_backlog" for k in drops):
            status.level = DiagnosticStatus.WARN
            status.message = "dropped clouds: " + ", ".join(f"{k}={v}" for k, v in drops.items())
        pipeline = self.processor.pipeline
        info = {"method": pipeline.method, "checkpoint": self._checkpoint_name(self.config),
                "device": self.config.device,
                "uncertainty_threshold": self.config.uncertainty_threshold}
        values = [KeyValue(key=k, value=_fmt(v)) for k, v in {**snap, **info}.items()]
        status.values = values
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.6g}"
    return str(value)


def run(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C / SIGTERM; returns the exit code (in-process use, tests).

    Exit codes: 0 after Ctrl-C / SIGTERM, 2 for an invalid parameter at start-up, 1 when the
    model cannot be loaded.

    Args:
        args: command line including ``--ros-args ...`` (default ``sys.argv``).
    """
    rclpy.init(args=sys.argv if args is None else args)
    logger = rclpy.logging.get_logger(NODE_NAME)
    node = None
    try:
        try:
            node = SegmenterNode()
        except (InvalidParameterValueException, InvalidParameterTypeException,
                ConfigError) as err:
            logger.error(f"invalid parameter: {err}")
            return 2
        except CueError as err:
            logger.error(f"cannot start: {err}")
            return 1
        executor = MultiThreadedExecutor(num_threads=2)
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except RuntimeError:
            # A signal can shut the context down while the executor builds its wait set (rclpy
            # then raises RCLError, a RuntimeError): that is a clean shutdown too.
            if rclpy.ok():
                raise
        finally:
            executor.shutdown(timeout_sec=0.2)
        return 0
    finally:
        if node is not None:
            node.stop()
            node.destroy_node()
        rclpy.try_shutdown()


def main() -> None:
    """Console entry of ``segmenter`` and ``python -m cue_ros.segmenter`` (exit codes: see run).

    After :func:`run` has shut ROS down in order, the process ends with ``os._exit``: the
    interpreter's own finalisation (torch and DDS libraries) takes 1-3 s, which would break the
    promise to stop within a second of SIGTERM.
    """
    code = run()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    main()
