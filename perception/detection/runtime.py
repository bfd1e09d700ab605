"""Run an exported detector with ONNX Runtime, its preprocessing read from the model file.

The ``.onnx`` written by ``training/export.py`` is self-describing: its metadata_props
(``META_*`` keys below, each a JSON string) hold the input channels, input size,
normalisation (``preprocess.PREPROCESS_META``), strides, class names, output layout,
decode defaults and the configs the model was trained with. ``OnnxDetector`` reads them,
refuses a model whose preprocessing it does not know, and maps detections back to frame
pixels. Decoding is ``perception.detection.decode.decode``, the same as for PyTorch.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..camera import DEFAULT_HFOV_DEG
from ..preprocess import PREPROCESS_META, height_above_ground, input_scale, make_input
from .decode import Detections, decode
from .refine import DEFAULT_REFINE, RefineConfig, refine_detections

MODEL_FORMAT = "uavguide-detector-onnx"
MODEL_FORMAT_VERSION = 1
INPUT_NAME = "images"

# metadata_props keys; every value is JSON text
META_FORMAT = "format"  # MODEL_FORMAT
META_VERSION = "format_version"  # MODEL_FORMAT_VERSION
META_INPUT_NAME = "input_name"  # "images"
META_INPUT_LAYOUT = "input_layout"  # "NCHW"
META_CHANNELS = "channels"  # "depth" | "rgb" | "rgbd"
META_IN_CHANNELS = "in_channels"  # C
META_INPUT_SIZE = "input_size"  # [W, H] [px]
META_WINDOW_MULTIPLE = "window_multiple"  # H, W dynamic: any multiple of this (max stride)
META_PREPROCESS = "preprocess"  # preprocess.PREPROCESS_META
META_STRIDES = "strides"  # [8, 16]
META_OUTPUT_NAMES = "output_names"  # ["p8", "p16"]
META_OUTPUT_LAYOUT = "output_layout"  # {"shape": ..., "channels": decode.OUTPUT_CHANNELS}
META_CLASS_NAMES = "class_names"  # ["ugv"]
META_SCORE_THRESHOLD = "score_threshold"  # default operating threshold
META_NMS_IOU = "nms_iou"
META_MAX_DETECTIONS = "max_detections"
META_MODEL_CONFIG = "model_config"  # DetectorConfig.to_dict()
META_TRAIN_CONFIG = "train_config"  # from the checkpoint (or null)
META_DATASET_CONFIG = "dataset_config"  # from the checkpoint (or null)
REQUIRED_META = (
    META_FORMAT,
    META_CHANNELS,
    META_IN_CHANNELS,
    META_INPUT_SIZE,
    META_PREPROCESS,
    META_STRIDES,
    META_OUTPUT_NAMES,
    META_SCORE_THRESHOLD,
    META_NMS_IOU,
)
# The parts of PREPROCESS_META that change the numbers fed to the network: a model made
# with other values would be fed wrong inputs, so they must match this code's.
_PREPROCESS_CHECKED = ("version", "rgb_scale", "height_scale_m", "height_clip_m", "resize")


class ModelError(ValueError):
    """A model file is missing, corrupt or not a uavguide detector, or an input does not fit."""


def read_metadata(model_proto_or_session) -> dict:
    """metadata_props of an onnx ModelProto or an ORT session -> dict of decoded JSON."""
    if hasattr(model_proto_or_session, "get_modelmeta"):
        raw = model_proto_or_session.get_modelmeta().custom_metadata_map
    else:
        raw = {p.key: p.value for p in model_proto_or_session.metadata_props}
    out = {}
    for k, v in raw.items():
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def check_frame(rgb, depth, channels: str, name: str) -> tuple[int, int]:
    """Check one frame against a model's ``channels``; returns the frame size (W, H).

    RGB must be (H, W, 3) uint8, depth (H, W) float [m]; what the channels do not use
    is ignored. ``ModelError`` names the model and what was expected and given.
    """
    needs_rgb, needs_depth = channels in ("rgb", "rgbd"), channels in ("depth", "rgbd")
    if needs_rgb and rgb is None:
        raise ModelError(f"model {name} (channels {channels!r}) needs an RGB image, got none")
    if needs_depth and depth is None:
        raise ModelError(f"model {name} (channels {channels!r}) needs a depth image, got none")
    size = None
    if needs_rgb:
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ModelError(f"model {name}: rgb must be (H, W, 3), got shape {rgb.shape}")
        if rgb.dtype != np.uint8:
            raise ModelError(f"model {name}: rgb must be uint8, got {rgb.dtype}")
        size = (rgb.shape[1], rgb.shape[0])
    if needs_depth:
        depth = np.asarray(depth)
        if depth.ndim != 2:
            raise ModelError(f"model {name}: depth must be (H, W) [m], got shape {depth.shape}")
        if not np.issubdtype(depth.dtype, np.floating):
            raise ModelError(
                f"model {name}: depth must be float metres, got {depth.dtype} "
                "(dataset PNGs are uint16 mm: read them with datasets.coco.read_depth)"
            )
        dsize = (depth.shape[1], depth.shape[0])
        if size is not None and dsize != size:
            raise ModelError(f"model {name}: rgb {size} and depth {dsize} sizes differ")
        size = dsize
    return size


def training_hfov_deg(data_config) -> float:
    """The horizontal field of view [deg] of a model's training frames, from the data
    config of its checkpoint or export metadata ({"dataset": {"config": {"hfov_deg"}}});
    the challenge camera's when it is not recorded."""
    try:
        return float(data_config["dataset"]["config"]["hfov_deg"])
    except (KeyError, TypeError, ValueError):
        return DEFAULT_HFOV_DEG


class FrameDetector:
    """What OnnxDetector and factory.TorchDetector share: frame checks,
    preprocessing, decode, the heading refinement and the detect* methods; a subclass sets
    ``path, channels, input_size, strides, score_threshold, nms_iou, max_detections,
    window_multiple, refine`` and implements ``run_raw``.

    ``refine`` (a ``refine.RefineConfig``, None = off): headings from the axis of the car's
    raised pixels in the height map (``perception/detection/refine.py``), whenever depth is given.
    """

    window_multiple: int | None = None
    refine: RefineConfig | None = None
    hfov_deg: float = DEFAULT_HFOV_DEG  # the training frames' field of view (fx for refine)

    @property
    def needs_rgb(self) -> bool:
        return self.channels in ("rgb", "rgbd")

    @property
    def needs_depth(self) -> bool:
        return self.channels in ("depth", "rgbd")

    def run_raw(self, batch: np.ndarray) -> list[np.ndarray]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _frame_size(self, rgb, depth) -> tuple[int, int]:
        return check_frame(rgb, depth, self.channels, self.path.name)

    def _prepare(self, rgb, depth, input_size) -> tuple[np.ndarray, np.ndarray | None]:
        """Model input (C, H, W) and the frame's height map (None without depth or need)."""
        height = None
        if depth is not None and (self.needs_depth or self.refine is not None):
            height = height_above_ground(depth)
        x = make_input(
            rgb if self.needs_rgb else None,
            depth if self.needs_depth else None,
            self.channels,
            input_size,
            height=height if self.needs_depth else None,
        )
        return x, height

    def _refined(self, dets: Detections, height, depth, width_px: int, rgb=None) -> Detections:
        """``dets`` refined from depth (``refine.py``); ``width_px``: the width of an image
        with the training frames' field of view at the scale of ``depth`` (fx from it);
        ``rgb``, where given: the car's paint joins the blobs of boxes at the border."""
        if self.refine is None or height is None:
            return dets
        fx = (width_px / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)
        return refine_detections(dets, height, depth, fx, self.refine, rgb)

    def preprocess(self, rgb=None, depth=None) -> tuple[np.ndarray, tuple[float, float]]:
        """One frame -> model input (C, H, W) float32 and (sx, sy) input -> frame scale."""
        size = self._frame_size(rgb, depth)
        x, _ = self._prepare(rgb, depth, self.input_size)
        return x, input_scale(size, self.input_size)

    def detect(self, rgb: np.ndarray | None = None, depth: np.ndarray | None = None) -> Detections:
        """One frame -> detections in frame pixels."""
        size = self._frame_size(rgb, depth)
        x, height = self._prepare(rgb, depth, self.input_size)
        sx, sy = input_scale(size, self.input_size)
        dets = self._decode(self.run_raw(x[None]))[0].scaled(sx, sy)
        return self._refined(dets, height, depth, size[0], rgb)

    def detect_window(
        self, rgb: np.ndarray | None = None, depth: np.ndarray | None = None
    ) -> Detections:
        """A window of a frame at the model's input scale (no resize; both sides multiples
        of ``window_multiple``) -> detections in window pixels.

        The following loop renders and searches only a window round the tracked car; the
        network is fully convolutional, so a window is seen as the same part of a full
        frame would be (zero padding at its border, as at the image's)."""
        m = self.window_multiple
        if m is None:
            raise ModelError(
                f"model {self.path.name} has a fixed input size {self.input_size}: re-export "
                "it with `uavguide export` for windows"
            )
        fw, fh = self._frame_size(rgb, depth)
        if fw < m or fh < m or fw % m or fh % m:
            raise ModelError(
                f"model {self.path.name}: a window's sides must be multiples of {m}, got {fw}x{fh}"
            )
        x, height = self._prepare(rgb, depth, (fw, fh))
        # a window is at the model's input scale: fx is that of an input-size frame
        dets = self._decode(self.run_raw(x[None]))[0]
        return self._refined(dets, height, depth, self.input_size[0], rgb)

    def detect_batch(
        self,
        rgbs: Sequence[np.ndarray] | None = None,
        depths: Sequence[np.ndarray] | None = None,
    ) -> list[Detections]:
        """Several frames in one runtime call -> detections per frame in frame pixels."""
        n = len(rgbs) if rgbs is not None else len(depths) if depths is not None else 0
        if n == 0:
            return []
        rgbs = list(rgbs) if rgbs is not None else [None] * n
        depths = list(depths) if depths is not None else [None] * n
        if len(rgbs) != n or len(depths) != n:
            raise ModelError(f"got {len(rgbs)} rgb and {len(depths)} depth frames")
        prepped = []
        for r, d in zip(rgbs, depths, strict=True):
            size = self._frame_size(r, d)
            x, height = self._prepare(r, d, self.input_size)
            prepped.append((x, input_scale(size, self.input_size), height, d, size[0], r))
        dets = self._decode(self.run_raw(np.stack([p[0] for p in prepped])))
        return [
            self._refined(det.scaled(*scale), height, d, width, r)
            for det, (_, scale, height, d, width, r) in zip(dets, prepped, strict=True)
        ]

    def _decode(self, outputs: list[np.ndarray]) -> list[Detections]:
        return decode(
            outputs,
            self.strides,
            score_threshold=self.score_threshold,
            nms_iou=self.nms_iou,
            max_detections=self.max_detections,
        )


class OnnxDetector(FrameDetector):
    """An exported car detector on ONNX Runtime (CPU).

    ``detect(rgb, depth)`` takes one frame at any resolution (RGB (H, W, 3) uint8, depth
    (H, W) float [m]; what the model's channels need) and returns ``Detections`` in
    frame pixels. ``detect_window`` takes a window of a frame at the model's input scale
    (sides multiples of ``window_multiple``; models exported with dynamic H and W).
    """

    def __init__(
        self,
        path: str | Path,
        threads: int = 1,
        score_threshold: float | None = None,
        nms_iou: float | None = None,
        max_detections: int | None = None,
        refine: RefineConfig | None = DEFAULT_REFINE,
    ):
        import onnxruntime as ort

        self.refine = refine
        self.path = Path(path)
        if not self.path.is_file():
            raise ModelError(f"model file {self.path} does not exist")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3  # errors only
        try:
            self.session = ort.InferenceSession(
                str(self.path), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as e:  # ORT raises its own Fail/InvalidProtobuf types
            raise ModelError(f"model file {self.path} is corrupt or not ONNX: {e}") from e
        self.metadata = read_metadata(self.session)
        self._check_metadata()
        m = self.metadata
        self.channels: str = m[META_CHANNELS]
        self.in_channels: int = int(m[META_IN_CHANNELS])
        self.input_size: tuple[int, int] = (int(m[META_INPUT_SIZE][0]), int(m[META_INPUT_SIZE][1]))
        self.strides: tuple[int, ...] = tuple(int(s) for s in m[META_STRIDES])
        # None: the graph's H, W are fixed at input_size (an export without dynamic windows)
        wm = m.get(META_WINDOW_MULTIPLE)
        self.window_multiple: int | None = None if wm is None else int(wm)
        self.output_names: list[str] = list(m[META_OUTPUT_NAMES])
        self.class_names: list[str] = list(m.get(META_CLASS_NAMES, ["ugv"]))
        self.default_score_threshold = float(m[META_SCORE_THRESHOLD])  # the exported one
        self.score_threshold = float(
            m[META_SCORE_THRESHOLD] if score_threshold is None else score_threshold
        )
        self.nms_iou = float(m[META_NMS_IOU] if nms_iou is None else nms_iou)
        self.max_detections = int(
            m.get(META_MAX_DETECTIONS, 10) if max_detections is None else max_detections
        )
        self.hfov_deg = training_hfov_deg(m.get(META_DATASET_CONFIG))
        self._check_graph()

    # -------------------------------------------------------------- validation
    def _check_metadata(self) -> None:
        m = self.metadata
        missing = [k for k in REQUIRED_META if k not in m]
        if missing:
            raise ModelError(
                f"model file {self.path} is not a uavguide detector export: metadata lacks "
                f"{missing} (re-export with `uavguide export`)"
            )
        if m[META_FORMAT] != MODEL_FORMAT:
            raise ModelError(
                f"model file {self.path}: format {m[META_FORMAT]!r}, expected {MODEL_FORMAT!r}"
            )
        if m.get(META_INPUT_LAYOUT, "NCHW") != "NCHW":
            raise ModelError(
                f"model file {self.path}: input layout {m[META_INPUT_LAYOUT]!r}, "
                "this runtime feeds NCHW"
            )
        pre = m[META_PREPROCESS]
        for k in _PREPROCESS_CHECKED:
            if pre.get(k) != PREPROCESS_META.get(k):
                raise ModelError(
                    f"model file {self.path}: preprocessing {k} = {pre.get(k)!r}, this code "
                    f"has {PREPROCESS_META.get(k)!r}; the model needs the preprocessing it "
                    "was trained with"
                )

    def _check_graph(self) -> None:
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise ModelError(f"model file {self.path}: expected 1 input, has {len(inputs)}")
        self.input_name = inputs[0].name
        shape = inputs[0].shape  # e.g. ["batch", 1, 240, 320] or ["batch", 1, "height", "width"]
        w, h = self.input_size
        expected = [self.in_channels, h, w]
        got = list(shape[1:])
        if self.window_multiple is not None and len(shape) == 4:
            # dynamic H and W: symbolic names in the graph
            got[1:] = [d if isinstance(d, int) else e for d, e in zip(got[1:], (h, w), strict=True)]
        if len(shape) != 4 or got != expected:
            raise ModelError(
                f"model file {self.path}: graph input {shape} does not match the metadata "
                f"(B, {self.in_channels}, {h}, {w})"
            )
        names = [o.name for o in self.session.get_outputs()]
        if names != self.output_names:
            raise ModelError(
                f"model file {self.path}: outputs {names}, metadata says {self.output_names}"
            )

    # -------------------------------------------------------------- inference
    def run_raw(self, batch: np.ndarray) -> list[np.ndarray]:
        """(B, C, H, W) float32 preprocessed inputs -> raw outputs per stride (B, 9, h, w)."""
        w, h = self.input_size
        if not isinstance(batch, np.ndarray) or batch.dtype != np.float32:
            got = batch.dtype if isinstance(batch, np.ndarray) else type(batch).__name__
            raise ModelError(f"model {self.path.name}: input must be float32, got {got}")
        m = self.window_multiple
        if m is not None and batch.ndim == 4 and batch.shape[1] == self.in_channels:
            bh, bw = batch.shape[2:]
            if bh < m or bw < m or bh % m or bw % m:
                raise ModelError(
                    f"model {self.path.name}: input H and W must be positive multiples of "
                    f"{m}, got {tuple(batch.shape)}"
                )
        elif batch.ndim != 4 or batch.shape[1:] != (self.in_channels, h, w):
            raise ModelError(
                f"model {self.path.name}: input must be (B, {self.in_channels}, {h}, {w}) "
                f"({self.channels}), got {tuple(batch.shape)}"
            )
        return self.session.run(self.output_names, {self.input_name: batch})
