"""The car detector's training recipe: ``TrainConfig`` (configs/detector.yaml, ``--set``).

The checkpoint stores it (``train_config``), so a run's recipe travels with its weights;
the exported ONNX file carries it in its metadata.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from uavguide.perception.detection.model import DetectorConfig

from .assign import AssignConfig
from .loss import LossConfig

DEVICES = ("auto", "cpu", "cuda")
AMP_MODES = ("auto", "off", "bf16", "fp16")


@dataclass(frozen=True)
class TrainConfig:
    # the recipe's head reads a 1x1 reduction to 32 channels: 12 % faster at inference at
    # a test heading error of 1.48 deg (docs/DETECTOR.md); DetectorConfig's own default,
    # 0, has each head's 3x3 read the neck directly
    model: DetectorConfig = field(default_factory=lambda: DetectorConfig(head_reduce=32))
    assign: AssignConfig = field(default_factory=AssignConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    # 21 epochs of the 6000-frame set (3927 iterations of batch 32) fit the 60-minute
    # budget on 2 idle CPU cores (~0.77 s an rgbd iteration); scale epochs with the set's size
    epochs: int = 21
    batch_size: int = 32  # global batch (split over DDP processes)
    lr: float = 3e-3  # AdamW peak learning rate
    weight_decay: float = 0.05  # on conv weights only (not BN, biases)
    warmup_epochs: float = 1.0  # linear warm-up from warmup_start_factor * lr
    warmup_start_factor: float = 0.01
    min_lr_ratio: float = 0.02  # cosine decays to lr * min_lr_ratio
    ema_decay: float = 0.999
    ema_tau: float = 300.0  # [iterations] EMA decay ramp: decay * (1 - exp(-n / tau))
    grad_clip: float = 10.0  # max gradient norm; 0 = off
    augment: bool = True
    # keep each frame's decoded, preprocessed planes in memory (float16; ~150 KB a depth
    # frame at 320x240): PNG decoding and the ground fit (~10 ms a frame) happen once, so
    # an epoch costs only augmentation (~3 ms a frame)
    cache: bool = True
    # DataLoader processes per training process; each worker's augmentation draws depend
    # on the count, so a different count gives a different (equally valid) run
    num_workers: int = 2
    threads: int = 0  # torch threads per process; 0 = available cores / processes
    seed: int = 0
    eval_interval: int = 2  # validate every N epochs (and after the last)
    score_threshold: float = 0.5  # operating point for precision, recall, heading error
    nms_iou: float = 0.5
    max_iters_per_epoch: int = 0  # 0 = the whole training set (smaller for smoke tests)
    device: str = "auto"  # "auto" (CUDA when available, else CPU) | "cpu" | "cuda"
    # mixed precision of the training forward pass (loss in float32): "auto" = bf16 on a
    # CUDA device that supports it, else fp16 with a gradient scaler, and off on CPU
    # (CPU runs stay bit-identical to float32 training); "off" | "bf16" | "fp16" force it
    amp: str = "auto"
    progress: bool = True  # tqdm bar per epoch (rank 0)
    # warm start: a detector checkpoint whose weights (EMA if stored) start this run; the
    # stem's input channels are mapped by name (preprocess.CHANNELS), new ones start at
    # zero, so a depth model grows into an rgbd one computing the same outputs at first
    init: str = ""
    # True: tensors of ``init`` that do not fit this model (another head, e.g.
    # model.head_reduce) keep their fresh weights instead of stopping the run
    init_partial: bool = False

    def __post_init__(self):
        for name in ("epochs", "batch_size", "eval_interval"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r}: expected an integer >= 1")
        if not self.lr > 0:
            raise ValueError(f"lr={self.lr!r}: expected a learning rate > 0")
        if self.device not in DEVICES:
            raise ValueError(f"device {self.device!r} is not one of {list(DEVICES)}")
        if self.amp not in AMP_MODES:
            raise ValueError(f"amp {self.amp!r} is not one of {list(AMP_MODES)}")
