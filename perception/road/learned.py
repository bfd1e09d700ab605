"""Learned road segmenter: a tiny encoder-decoder on depth (and colour), run with ONNX Runtime.

The network sees planes of the frame (``road_input``, notes below): the height above the
fitted ground (the detector's depth channel, so altitude does not change it), the local
surface tilt (needs K) and, for a model trained with them, the frame's colour (``rgb``:
a road laid flush with the ground beside it has no edge in depth), at ``input_size``
(160x128: a 320x240 frame at half size), and predicts a road logit at ``out_stride`` (2)
of its input. The model's metadata says which planes it takes; ``segment(..., rgb=...)``
hands the colour to one that needs it.
``RoadModelSegmenter`` resizes the logits to the frame (bilinear, ``cv2.INTER_LINEAR``),
thresholds them and then computes everything else as the plane segmenter does, with
its own functions:

    from uavguide.perception.road.learned import RoadModelSegmenter
    seg = RoadModelSegmenter("models/road_segmenter.onnx").segment(depth, K, T_world_cam)
    seg.mask, seg.edges_world, seg.center_world   # a segmentation.RoadSegmentation

1. Mask = logit > ``threshold`` (from the model's metadata), depth dropouts included (the
   network bridges them; a road with holes has false edges). The car is
   labelled road in training (it occupies the road surface), so the mask runs under it
   and the road's edges are not cut at a car.
2. Plane: least squares (``plane.fit_plane_lsq``, stereo-noise weights 1 / z^4) on a
   strided cloud of mask pixels, refit on the pixels within ``plane_band_m`` of it (the car
   and mask errors are not road surface), then ``plane.fit_surface`` (the along-road
   correction of graded bends), as the plane segmenter's final refit.
3. Edges, centre line and world points: ``edges.add_edges`` (cross sections,
   sub-pixel edges, back-projection onto the surface) on the learned mask.
   ``segment(..., sections=False)`` stops after step 2's plane (no surface, no cross
   sections, and so no no-edges test): mask, plane and heights, which is all a flight's
   guidance reads (a third less time a frame).

Errors: a missing, corrupt or foreign model file (or one made with other preprocessing)
raises ``ModelError`` (from ``perception.detection.runtime``) naming the file; a depth frame
that is not (H, W) float metres or a bad K raises ``ModelError`` too. A frame without
road comes back ``ok=False`` with a reason, as from the plane segmenter.

The network definition needs torch; the runtime does not (``build_model`` imports it
when called), so a flight that only runs the ONNX model never loads torch.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..detection.runtime import (
    _PREPROCESS_CHECKED,  # the preprocessing fields that change the network's input
    META_CHANNELS,
    META_FORMAT,
    META_IN_CHANNELS,
    META_INPUT_LAYOUT,
    META_INPUT_SIZE,
    META_OUTPUT_NAMES,
    META_PREPROCESS,
    ModelError,
    check_frame,
    read_metadata,
)
from ..preprocess import PREPROCESS_META
from .edges import add_edges
from .mask import depth_noise_sigma, valid_depth
from .plane import RoadSurface, fit_plane_lsq, fit_surface, orient_plane
from .plane_segmenter import RoadPlaneConfig, RoadPlaneSegmenter
from .road_input import (
    ROAD_INPUTS,
    frame_channels,
    input_channels,
    road_input,
    road_preprocess_meta,
)
from .segmentation import (
    REASON_NO_DEPTH,
    REASON_OK,
    REASON_TOO_FEW,
    RoadSegmentation,
    failed_segmentation,
)

MODEL_FORMAT = "uavguide-road-segmenter-onnx"
MODEL_FORMAT_VERSION = 1
DEFAULT_MODEL = "models/road_segmenter.onnx"
# road-specific metadata_props keys (the shared ones are detection.runtime.META_*)
META_OUTPUT_STRIDE = "output_stride"  # input px per output px
META_THRESHOLD = "threshold"  # logit threshold of the mask (0 = probability 0.5)
META_OUTPUT_LAYOUT = "output_layout"
META_LABELS = "labels"  # what the network was trained to call road
META_INPUTS = "inputs"  # RoadNetConfig.inputs, the planes in channel order
META_ROAD_PREPROCESS = "road_preprocess"  # road_input.road_preprocess_meta(inputs)
REQUIRED_META = (
    META_FORMAT,
    META_CHANNELS,
    META_IN_CHANNELS,
    META_INPUT_SIZE,
    META_PREPROCESS,
    META_OUTPUT_NAMES,
    META_OUTPUT_STRIDE,
    META_THRESHOLD,
    META_INPUTS,
    META_ROAD_PREPROCESS,
)
REASON_NO_ROAD = "no road in the mask"


# ----------------------------------------------------------------------------- network
@dataclass(frozen=True)
class RoadNetConfig:
    """Hyperparameters of the road network; checkpoints and ONNX metadata store them."""

    # input planes, in order (ROAD_INPUTS); "rgb" adds the colour frame (configs/road_rgbd.yaml)
    inputs: tuple[str, ...] = ("height", "tilt")
    # (W, H) [px], multiples of 16: a 320x240 frame at half size (its height 120 -> 128);
    # 4x cheaper than full size and a receptive field that spans the frame
    input_size: tuple[int, int] = (160, 128)
    widths: tuple[int, int, int, int] = (16, 24, 32, 64)  # encoder at strides 2, 4, 8, 16
    context_dilations: tuple[int, ...] = (2, 4)  # extra 3x3 convs at stride 16 (context)
    out_stride: int = 2  # the logits' stride in input px: 2 (decoder to stride 2) or 4

    def __post_init__(self):
        bad = [c for c in self.inputs if c not in ROAD_INPUTS] or len(set(self.inputs)) < len(
            self.inputs
        )
        if not self.inputs or bad:
            raise ValueError(f"inputs {self.inputs} must be distinct names from {ROAD_INPUTS}")
        w, h = self.input_size
        if w <= 0 or h <= 0 or w % 16 or h % 16:
            raise ValueError(f"input_size {self.input_size} must be positive multiples of 16")
        if len(self.widths) != 4 or min(self.widths) < 1:
            raise ValueError(f"widths must be 4 positive channel counts, got {self.widths}")
        if self.out_stride not in (2, 4):
            raise ValueError(f"out_stride must be 2 or 4, got {self.out_stride}")

    @property
    def in_channels(self) -> int:
        return input_channels(self.inputs)

    @property
    def strides(self) -> tuple[int]:
        """The one output's stride (``training/export.py`` names outputs p<stride>)."""
        return (self.out_stride,)

    def to_dict(self) -> dict:
        return {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()
        }

    @classmethod
    def from_dict(cls, data: dict) -> RoadNetConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown RoadNetConfig key {unknown[0]!r}; valid: {sorted(names)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


@functools.cache
def _network_class():
    """The RoadNet nn.Module class (defined on first use: torch is imported only here)."""
    import torch
    from torch import nn

    def cbr(c_in: int, c_out: int, s: int = 1, d: int = 1) -> nn.Sequential:
        """3x3 conv (no bias) -> BatchNorm -> ReLU; BatchNorm folds into the conv on export."""
        return nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, s, padding=d, dilation=d, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )

    class RoadNet(nn.Module):
        """(B, C, H, W) input planes -> (B, 1, H / s, W / s) road logits, s = out_stride.

        Encoder: a stride-2 3x3 conv per level (channels ``widths`` at strides 2, 4, 8, 16),
        one more 3x3 conv at 8 and dilated 3x3 convs at 16 (a receptive field of ~300 input
        px: a whole road cross-section and what is beside it). Decoder (FPN-like, cheap at
        high resolution): 1x1 conv of the coarser level, bilinear x2 upsampling, added to
        the encoder level, one 3x3 conv; down to ``out_stride``; a 1x1 conv to the logit.
        """

        def __init__(self, config: RoadNetConfig = RoadNetConfig()):
            super().__init__()
            self.config = config
            c2, c4, c8, c16 = config.widths
            self.e2 = cbr(config.in_channels, c2, s=2)  # (B, c2, H/2, W/2)
            self.e4 = cbr(c2, c4, s=2)  # (B, c4, H/4, W/4)
            self.e8 = nn.Sequential(cbr(c4, c8, s=2), cbr(c8, c8))  # (B, c8, H/8, W/8)
            self.e16 = nn.Sequential(
                cbr(c8, c16, s=2), *(cbr(c16, c16, d=d) for d in config.context_dilations)
            )  # (B, c16, H/16, W/16)
            self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)
            self.lat8, self.d8 = nn.Conv2d(c16, c8, 1), cbr(c8, c8)
            self.lat4, self.d4 = nn.Conv2d(c8, c4, 1), cbr(c4, c4)
            if config.out_stride == 2:
                self.lat2, self.d2 = nn.Conv2d(c4, c2, 1), cbr(c2, c2)
            self.head = nn.Conv2d(c2 if config.out_stride == 2 else c4, 1, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            f2 = self.e2(x)
            f4 = self.e4(f2)
            f8 = self.e8(f4)
            y = self.e16(f8)
            y = self.d8(self.up(self.lat8(y)) + f8)  # (B, c8, H/8, W/8)
            y = self.d4(self.up(self.lat4(y)) + f4)  # (B, c4, H/4, W/4)
            if self.config.out_stride == 2:
                y = self.d2(self.up(self.lat2(y)) + f2)  # (B, c2, H/2, W/2)
            return self.head(y)  # (B, 1, H/s, W/s) logits

    return RoadNet


def build_model(config: RoadNetConfig = RoadNetConfig()):
    """A freshly initialised ``RoadNet`` (torch ``nn.Module``) for ``config``."""
    return _network_class()(config)


def model_info(model, config: RoadNetConfig) -> dict:
    """Parameter count and multiply-accumulates of one input frame (conv layers)."""
    import torch
    from torch import nn

    macs = []

    def hook(mod, _inp, out):
        macs.append(mod.weight[0].numel() * out.numel())  # (c_in / groups) kh kw per output

    w, h = config.input_size
    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            model(torch.zeros(1, config.in_channels, h, w))
    finally:
        model.train(was_training)
        for hnd in handles:
            hnd.remove()
    params = sum(p.numel() for p in model.parameters())
    return {"params": int(params), "gmacs": sum(macs) / 1e9, "input_size": [w, h]}


# ----------------------------------------------------------------------------- runtime
def resolve_model_path(path: str | Path) -> Path:
    """``path`` as given if it exists; a relative one is also looked up in the repository
    root (so the default works from any working directory of a source checkout)."""
    from uavguide.config import repo_path

    return repo_path(path)


def _session(path: Path, threads: int):
    """ORT CPU session with the detector's settings (sequential, ``threads`` intra-op)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3  # errors only
    try:
        return ort.InferenceSession(
            str(path), sess_options=opts, providers=["CPUExecutionProvider"]
        )
    except Exception as e:  # ORT raises its own Fail/InvalidProtobuf types
        raise ModelError(f"model file {path} is corrupt or not ONNX: {e}") from e


@dataclass(frozen=True)
class RoadModelGeometry:
    """Knobs of the geometry after the network (plane refit; the edges are ``edges.add_edges``)."""

    fit_points: int = 1500  # strided mask pixels in the plane fit (3000: 1 ms more, <= 2 cm)
    plane_band_m: float = 0.15  # refit on mask pixels this close to the first plane [m]
    plane_band_sigmas: float = 3.0  # ... or this many stereo-noise sigmas, if larger
    min_inlier_share: float = 0.03  # road pixels / valid pixels below this -> too few


class RoadModelSegmenter:
    """``segment(depth, K, T_world_cam=None) -> RoadSegmentation`` from the learned mask.

    ``path``: the exported ONNX model (``uavguide train-road --export``); preprocessing,
    input size, output stride and threshold come from its metadata. ``threshold``
    overrides the logit threshold. ``plane_config`` sets the depth limits, stereo-noise
    law and edge tracing shared with the plane segmenter.
    """

    def __init__(
        self,
        path: str | Path = DEFAULT_MODEL,
        threads: int = 1,
        threshold: float | None = None,
        plane_config: RoadPlaneConfig | None = None,
        geometry: RoadModelGeometry = RoadModelGeometry(),
    ):
        self.path = resolve_model_path(path)
        if not self.path.is_file():
            raise ModelError(
                f"road model file {self.path} does not exist (train and export one with "
                "`uavguide train-road ... --export models/road_segmenter.onnx`)"
            )
        self.session = _session(self.path, threads)
        self.metadata = read_metadata(self.session)
        self._check_metadata()
        m = self.metadata
        self.input_size = (int(m[META_INPUT_SIZE][0]), int(m[META_INPUT_SIZE][1]))
        self.channels: str = m[META_CHANNELS]  # what the frame must provide: "depth" | "rgbd"
        self.inputs: tuple[str, ...] = tuple(m[META_INPUTS])
        self.in_channels = input_channels(self.inputs)
        self.out_stride = int(m[META_OUTPUT_STRIDE])
        self.default_threshold = float(m[META_THRESHOLD])
        self.threshold = self.default_threshold if threshold is None else float(threshold)
        self.output_names: list[str] = list(m[META_OUTPUT_NAMES])
        self._check_graph()
        self.geometry = geometry
        # The plane segmenter lends its ray cache and its config (depth limits, noise law,
        # edge tracing).
        self._plane = RoadPlaneSegmenter(plane_config or RoadPlaneConfig())

    # -------------------------------------------------------------- validation
    def _check_metadata(self) -> None:
        m, p = self.metadata, self.path
        missing = [k for k in REQUIRED_META if k not in m]
        if missing:
            raise ModelError(
                f"model file {p} is not a uavguide road segmenter export: metadata lacks "
                f"{missing} (export it with `uavguide train-road --export ...`)"
            )
        if m[META_FORMAT] != MODEL_FORMAT:
            raise ModelError(
                f"model file {p}: format {m[META_FORMAT]!r}, expected {MODEL_FORMAT!r}"
            )
        if m.get(META_INPUT_LAYOUT, "NCHW") != "NCHW":
            raise ModelError(f"model file {p}: input layout {m[META_INPUT_LAYOUT]!r}, not NCHW")
        inputs = m[META_INPUTS]
        if (
            not isinstance(inputs, list)
            or not inputs
            or any(c not in ROAD_INPUTS for c in inputs)
            or int(m[META_IN_CHANNELS]) != input_channels(inputs)
        ):
            raise ModelError(
                f"model file {p}: inputs {inputs!r} ({m[META_IN_CHANNELS]} channels) are not "
                f"planes of {ROAD_INPUTS}"
            )
        if m[META_CHANNELS] != frame_channels(inputs):
            raise ModelError(f"model file {p}: channels {m[META_CHANNELS]!r}, expected "
                             f"{frame_channels(inputs)!r} for inputs {inputs}")  # fmt: skip
        road_pre = m[META_ROAD_PREPROCESS]
        expected = road_preprocess_meta(inputs)
        if road_pre != expected:
            got = road_pre if isinstance(road_pre, dict) else {}
            keys = set(expected) | set(got)
            diff = sorted(k for k in keys if got.get(k) != expected.get(k))
            raise ModelError(
                f"model file {p}: road preprocessing differs from this code's in {diff}; the "
                "model needs the preprocessing it was trained with"
            )
        pre = m[META_PREPROCESS]
        for k in _PREPROCESS_CHECKED:
            if not isinstance(pre, dict) or pre.get(k) != PREPROCESS_META.get(k):
                got = pre.get(k) if isinstance(pre, dict) else pre
                raise ModelError(
                    f"model file {p}: preprocessing {k} = {got!r}, this code has "
                    f"{PREPROCESS_META.get(k)!r}; the model needs the preprocessing it was "
                    "trained with"
                )

    def _check_graph(self) -> None:
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise ModelError(f"model file {self.path}: expected 1 input, has {len(inputs)}")
        self.input_name = inputs[0].name
        w, h = self.input_size
        shape = list(inputs[0].shape)
        if len(shape) != 4 or shape[1:] != [self.in_channels, h, w]:
            raise ModelError(
                f"model file {self.path}: graph input {shape} does not match the metadata "
                f"(B, {self.in_channels}, {h}, {w})"
            )
        names = [o.name for o in self.session.get_outputs()]
        if names != self.output_names or len(names) != 1:
            raise ModelError(
                f"model file {self.path}: outputs {names}, metadata says {self.output_names}"
            )

    # -------------------------------------------------------------- network
    @property
    def needs_rgb(self) -> bool:
        """The model takes the colour frame (``segment(..., rgb=...)``)."""
        return "rgb" in self.inputs

    def preprocess(self, depth: np.ndarray, K: np.ndarray, rgb=None) -> np.ndarray:
        """Depth (H, W) float [m], K (3, 3) and the colour frame (H, W, 3) uint8 when the
        model takes it -> network input (C, h, w) float32."""
        check_frame(rgb, depth, self.channels, self.path.name)
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ModelError(f"model {self.path.name}: K must be a (3, 3) intrinsic matrix")
        return road_input(depth, K, self.inputs, self.input_size,
                          rgb if self.needs_rgb else None)  # fmt: skip

    def run_raw(self, batch: np.ndarray) -> np.ndarray:
        """(B, C, h, w) float32 inputs -> (B, 1, h / s, w / s) float32 logits."""
        w, h = self.input_size
        c = self.in_channels
        if not isinstance(batch, np.ndarray) or batch.dtype != np.float32:
            got = batch.dtype if isinstance(batch, np.ndarray) else type(batch).__name__
            raise ModelError(f"model {self.path.name}: input must be float32, got {got}")
        if batch.ndim != 4 or batch.shape[1:] != (c, h, w):
            raise ModelError(
                f"model {self.path.name}: input must be (B, {c}, {h}, {w}), got {batch.shape}"
            )
        return self.session.run(self.output_names, {self.input_name: batch})[0]

    def logits(self, depth: np.ndarray, K: np.ndarray, rgb=None) -> np.ndarray:
        """Depth (H, W) [m], K (and the colour frame) -> road logits (H, W) float32 at the
        frame's resolution."""
        x = self.preprocess(depth, K, rgb)
        out = self.run_raw(x[None])[0, 0]  # (h / s, w / s)
        hh, ww = np.asarray(depth).shape
        # INTER_LINEAR with half-pixel centres = torch bilinear, align_corners=False (training)
        return cv2.resize(out, (ww, hh), interpolation=cv2.INTER_LINEAR)

    def predict_mask(self, depth: np.ndarray, K: np.ndarray, rgb=None) -> np.ndarray:
        """Depth (H, W) [m], K (and the colour frame) -> (H, W) bool road mask of the
        network alone (no geometry)."""
        return self.logits(depth, K, rgb) > self.threshold

    # -------------------------------------------------------------- segment
    def segment(self, depth, K, T_world_cam=None, sections: bool = True,
                rgb=None) -> RoadSegmentation:  # fmt: skip
        """Road of one depth frame (H, W) [m] (0 = no return), intrinsics K (3, 3) and an
        optional camera pose (4, 4) for the world fields; see the module doc.
        ``sections=False``: mask, plane and heights only (steps 1-2 without the surface).
        ``rgb``: the colour frame (H, W, 3) uint8, needed by a model that takes it."""
        t0 = time.perf_counter()
        c = self._plane.config
        logits = self.logits(depth, K, rgb)  # checks the frame and K
        depth = np.asarray(depth, dtype=np.float32)
        K = np.asarray(K, dtype=float).reshape(3, 3)
        T = None if T_world_cam is None else np.asarray(T_world_cam, dtype=float).reshape(4, 4)
        h, w = depth.shape
        valid = valid_depth(depth, c)
        n_valid = int(valid.sum())
        if n_valid < max(c.min_valid_share * h * w, 50):
            return failed_segmentation(REASON_NO_DEPTH, (h, w), t0, T=T)
        # The network's mask as it is: its receptive field bridges depth dropouts (edges of
        # the car, noise), which would otherwise leave holes; the geometry uses valid depth.
        mask = logits > self.threshold
        road_pts = mask & valid
        share = float(road_pts.sum()) / n_valid
        if share < self.geometry.min_inlier_share:
            reason = REASON_NO_ROAD if not mask.any() else REASON_TOO_FEW
            return failed_segmentation(reason, (h, w), t0, share=share, T=T)

        rays = self._plane.rays_for(K, h, w)  # (H, W, 3) float32, z = 1
        up = np.array([0.0, 0.0, -1.0]) if T is None else T[:3, :3].T @ np.array([0, 0, 1.0])
        plane, surface = self._fit_surface(rays, depth, road_pts, up, sections)
        n = plane[:3].astype(np.float32)
        height = depth * (rays[..., 0] * n[0] + rays[..., 1] * n[1] + n[2]) + np.float32(plane[3])
        height[~valid] = np.nan
        seg = RoadSegmentation(
            ok=True,
            reason=REASON_OK,
            mask=mask,
            height_above_plane=height,
            plane=tuple(float(x) for x in plane),
            surface=surface,
            inlier_share=share,
            T_world_cam=T,
        )
        if sections:  # the plane segmenter's cross sections, back-projection, no-edges test
            add_edges(seg, K, T, trace_step_px=c.trace_step_px, edge_step_px=c.edge_step_px,
                      tangent_halfwin=c.tangent_halfwin,
                      edge_max_angle_deg=c.edge_max_angle_deg)  # fmt: skip
        seg.time_ms = (time.perf_counter() - t0) * 1e3
        return seg

    def _fit_surface(self, rays, depth, mask, up, surface: bool = True):
        """(plane, road surface) in the camera frame of the points of ``mask`` (H, W) bool
        (valid depth only); see the module doc. ``surface=False``: the plane's flat surface
        (no along-road fit)."""
        g = self.geometry
        stride = max(1, int(round(math.sqrt(mask.sum() / g.fit_points))))
        sub = mask[::stride, ::stride]
        z = depth[::stride, ::stride][sub].astype(float)  # (N,)
        pts = rays[::stride, ::stride][sub].astype(float) * z[:, None]  # (N, 3)
        sigma = depth_noise_sigma(z, self._plane.config.noise_sigma_coeff)  # (N,) stereo noise [m]
        wgt = 1.0 / np.maximum(sigma, 1e-3) ** 2
        plane = orient_plane(fit_plane_lsq(pts, wgt), up)
        for _ in range(2):  # drop the car (1.5 m up) and stray mask pixels, refit
            band = np.maximum(g.plane_band_m, g.plane_band_sigmas * sigma)
            inl = np.abs(pts @ plane[:3] + plane[3]) < band
            if inl.sum() < 10:
                break
            plane = orient_plane(fit_plane_lsq(pts[inl], wgt[inl]), up)
        band = np.maximum(g.plane_band_m, g.plane_band_sigmas * sigma)
        inl = np.abs(pts @ plane[:3] + plane[3]) < band
        if surface and self._plane.config.surface_iters and inl.sum() >= 20:
            return plane, fit_surface(pts[inl], plane, [wgt[inl]], start_degree=3)
        return plane, RoadSurface.flat(plane)
