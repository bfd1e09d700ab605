"""Torch ``Dataset`` over a dataset folder, with geometry-preserving augmentation.

Each item: the frame is turned into the detector input exactly as at run time
(``perception.preprocess``: height map from depth, INTER_AREA resize to ``input_size``),
then (``augment=True``) transformed by albumentations at the input size:

- geometric (flips, 90-degree rotations, small scale/shift) on the RGB and the height map
  together, with the boxes (``pascal_voc``) and, per car, its centre and front/rear
  keypoints (``xy``, ``remove_invisible=False``) moving with the pixels;
- photometric (brightness/contrast, Gaussian noise, blur) on the RGB planes only;
- depth noise on the height map only (per-pixel noise, a small offset, dropped pixels -> 0).

The heading after augmentation is recomputed from the transformed keypoints,
``atan2(-(vf - vr), uf - ur)``, so flips (which reverse handedness) come out right.
Randomness is a pure function of (seed, epoch, index): call ``set_epoch`` each epoch.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import albumentations as A
import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from uavguide.datasets.coco import CocoDataset, load_dataset
from uavguide.perception import preprocess as pp


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation strengths (probabilities and ranges)."""

    hflip_p: float = 0.5
    vflip_p: float = 0.5
    rotate90_p: float = 0.5  # non-square inputs: rotated, then centre-cropped/padded back
    affine_p: float = 0.5
    scale: tuple[float, float] = (0.9, 1.1)
    shift: float = 0.05  # fraction of the image size
    brightness_contrast_p: float = 0.5
    brightness: float = 0.2
    contrast: float = 0.2
    rgb_noise_p: float = 0.3
    rgb_noise_std: tuple[float, float] = (0.01, 0.04)  # of the [0, 1] range
    blur_p: float = 0.2
    height_noise_p: float = 0.5
    height_noise_std_m: float = 0.05  # [m] up to this per-pixel sigma
    height_offset_m: float = 0.10  # [m] up to this offset of the whole map (ground-fit bias)
    height_dropout: float = 0.01  # up to this share of pixels set to 0 (no return)


def heading_from_keypoints(front: np.ndarray, rear: np.ndarray) -> np.ndarray:
    """Image heading [rad] of front/rear points (..., 2): atan2(-(vf - vr), uf - ur)."""
    d = np.asarray(front, dtype=np.float64) - np.asarray(rear, dtype=np.float64)
    return np.arctan2(-d[..., 1], d[..., 0])


def _geometric(size: tuple[int, int], cfg: AugmentConfig) -> A.Compose:
    w, h = size
    rot = [A.RandomRotate90(p=cfg.rotate90_p)]
    if w != h:
        # A quarter turn swaps W and H; pad and centre-crop back so the aspect ratio
        # (and the car's shape) stays true. The padding reads as ground (0).
        side = max(w, h)
        rot = [
            A.Sequential(
                [
                    A.RandomRotate90(p=1.0),
                    A.PadIfNeeded(side, side, border_mode=cv2.BORDER_CONSTANT, fill=0, p=1.0),
                    A.CenterCrop(h, w, p=1.0),
                ],
                p=cfg.rotate90_p,
            )
        ]
    return A.Compose(
        [
            A.HorizontalFlip(p=cfg.hflip_p),
            A.VerticalFlip(p=cfg.vflip_p),
            *rot,
            A.Affine(
                scale=cfg.scale,
                translate_percent=(-cfg.shift, cfg.shift),
                rotate=0.0,
                keep_ratio=True,
                interpolation=cv2.INTER_LINEAR,
                border_mode=cv2.BORDER_CONSTANT,
                fill=0,
                p=cfg.affine_p,
            ),
        ],
        bbox_params=A.BboxParams(
            format="pascal_voc", label_fields=["box_index"], min_area=1.0, clip=True
        ),
        keypoint_params=A.KeypointParams(
            format="xy", label_fields=["kp_index"], remove_invisible=False
        ),
        seed=0,
    )


def _derive_seed(*keys: int) -> int:
    return int(np.random.SeedSequence(list(keys)).generate_state(1)[0])


def _reseed(t, seed: int) -> None:
    """Seed a transform tree with a distinct seed per node.

    albumentations 2.0's ``Compose.set_random_seed`` hands every child the same seed, so
    all children draw the same first number and fire together (HorizontalFlip with
    VerticalFlip, ...). Seeding each node from (seed, child index) decorrelates them.
    """
    t.set_random_seed(seed)
    if isinstance(t, A.BaseCompose):
        for i, child in enumerate(t.transforms):
            _reseed(child, _derive_seed(seed, i))


def _photometric(cfg: AugmentConfig) -> A.Compose:
    return A.Compose(
        [
            A.RandomBrightnessContrast(
                brightness_limit=cfg.brightness,
                contrast_limit=cfg.contrast,
                p=cfg.brightness_contrast_p,
            ),
            A.GaussNoise(std_range=cfg.rgb_noise_std, p=cfg.rgb_noise_p),
            A.OneOf(
                [A.GaussianBlur(blur_limit=(3, 5)), A.MotionBlur(blur_limit=(3, 5))],
                p=cfg.blur_p,
            ),
        ],
        seed=0,
    )


def pack_planes(planes):
    """``load_planes`` output with float16 image planes (half the memory of a frame cache);
    labels stay float64. Heights are clipped into float16's range first: an overflow (a
    grazing ground fit) would become inf, then NaN in augmentation."""
    rgb, height, labels, scale = planes
    f16 = None if rgb is None else rgb.astype(np.float16)
    h16 = None if height is None else np.clip(height, -6e4, 6e4).astype(np.float16)
    return f16, h16, labels, scale


def unpack_planes(packed):
    """The inverse of ``pack_planes`` (float32 planes, copied labels)."""
    rgb, height, labels, scale = packed
    rgb = None if rgb is None else rgb.astype(np.float32)
    height = None if height is None else height.astype(np.float32)
    return rgb, height, {k: v.copy() for k, v in labels.items()}, scale


class DetectionDataset(Dataset):
    """Detector training/eval items from a dataset folder.

    Item: ``(image (C, H, W) float32, target)`` with target ``boxes`` (N, 4) xyxy in
    input pixels, ``labels`` (N,) int64 (1 = ugv), ``headings`` (N,) image angle [rad],
    ``centers`` (N, 2), ``keypoints`` (N, 2, 2) (front, rear) in input pixels,
    ``image_id`` int, ``scale`` (sx, sy) = frame pixels per input pixel.
    Without augmentation the headings are the dataset's; with it, from the keypoints.
    """

    def __init__(
        self,
        root: str | os.PathLike | CocoDataset,
        channels: str = "depth",
        input_size: tuple[int, int] = (320, 240),
        augment: bool = False,
        seed: int = 0,
        augment_config: AugmentConfig | None = None,
    ):
        if channels not in pp.CHANNELS:
            raise ValueError(f"channels must be one of {sorted(pp.CHANNELS)}, got {channels!r}")
        self.data = root if isinstance(root, CocoDataset) else load_dataset(Path(root))
        self.channels = channels
        self.input_size = (int(input_size[0]), int(input_size[1]))
        self.augment = bool(augment)
        self.seed = int(seed)
        self.epoch = 0
        self.augment_config = augment_config or AugmentConfig()
        self._geo = _geometric(self.input_size, self.augment_config) if augment else None
        self._photo = _photometric(self.augment_config) if augment else None
        self._names = pp.CHANNELS[channels]
        self._plane_cache: dict | None = None  # index -> pack_planes(...) (use_plane_cache)

    def __len__(self) -> int:
        return len(self.data)

    def use_plane_cache(self, store: dict | None) -> None:
        """Serve ``load_planes`` from ``store`` (index -> ``pack_planes(load_planes(i))``,
        filled once, e.g. by ``training.data.cache_planes``); None: decode again.
        DataLoader workers started by fork share the store copy-on-write."""
        self._plane_cache = store

    def set_epoch(self, epoch: int) -> None:
        """Choose the augmentation draw (a DataLoader re-pickles the dataset every epoch
        unless ``persistent_workers``; call this before iterating)."""
        self.epoch = int(epoch)

    def _rng_seed(self, index: int) -> int:
        return _derive_seed(self.seed, self.epoch, index)

    def load_planes(self, index: int):
        """(rgb01 (H, W, 3) | None, height [m] (H, W) | None, labels, scale) at the input
        size; labels hold float64 numpy arrays in input pixels."""
        if self._plane_cache is not None:
            return unpack_planes(self._plane_cache[index])
        img = self.data.images[index]
        size = self.input_size
        rgb01 = height = None
        if "r" in self._names:
            rgb01 = pp.normalize_rgb(pp.resize_to_input(self.data.rgb(img), size))
        if "height" in self._names:
            height = pp.resize_to_input(pp.height_above_ground(self.data.depth(img)), size)
        sx, sy = pp.input_scale((img["width"], img["height"]), size)
        anns = self.data.annotations[img["id"]]
        s = np.array([1.0 / sx, 1.0 / sy])
        boxes = np.array([a["bbox"] for a in anns], dtype=np.float64).reshape(-1, 4)
        boxes[:, 2:] += boxes[:, :2]  # xywh -> xyxy
        boxes *= np.tile(s, 2)
        kps = np.array([a["keypoints"] for a in anns], dtype=np.float64).reshape(-1, 2, 3)
        labels = {
            "boxes": boxes,
            "centers": np.array([a["center"] for a in anns], dtype=np.float64).reshape(-1, 2) * s,
            "keypoints": kps[:, :, :2] * s,  # (N, 2, 2) front, rear
            "headings": np.array([a["heading"] for a in anns], dtype=np.float64),
        }
        return rgb01, height, labels, (sx, sy)

    def __getitem__(self, index: int):
        rgb01, height, labels, scale = self.load_planes(index)
        if self.augment:
            rgb01, height, labels = self._augment(index, rgb01, height, labels)
        hn = pp.normalize_height(height) if height is not None else None
        image = pp.stack_channels(rgb01, hn, self.channels)
        n = len(labels["boxes"])
        target = {
            "boxes": torch.as_tensor(labels["boxes"], dtype=torch.float32).reshape(n, 4),
            "labels": torch.ones(n, dtype=torch.int64),
            "headings": torch.as_tensor(labels["headings"], dtype=torch.float32).reshape(n),
            "centers": torch.as_tensor(labels["centers"], dtype=torch.float32).reshape(n, 2),
            "keypoints": torch.as_tensor(labels["keypoints"], dtype=torch.float32).reshape(n, 2, 2),
            "image_id": int(self.data.images[index]["id"]),
            "scale": scale,
        }
        return torch.from_numpy(image), target

    def _augment(self, index: int, rgb01, height, labels):
        cfg = self.augment_config
        seed = self._rng_seed(index)
        rng = np.random.default_rng(seed)
        # One stacked float image so every plane gets the same warp: (H, W, 3 + 1 | 3 | 1).
        planes = [
            p for p in (rgb01, None if height is None else height[..., None]) if p is not None
        ]
        stacked = np.concatenate(planes, axis=2)
        n = len(labels["boxes"])
        w, h = self.input_size
        boxes = np.clip(labels["boxes"], 0.0, [w, h, w, h])
        pts = np.concatenate([labels["centers"][:, None, :], labels["keypoints"]], axis=1).reshape(
            -1, 2
        )  # (3N, 2): centre, front, rear per car
        _reseed(self._geo, seed)
        out = self._geo(
            image=stacked,
            bboxes=boxes,
            box_index=np.arange(n),
            keypoints=pts,
            kp_index=np.arange(3 * n),
        )
        stacked = out["image"]
        kept = np.asarray(out["box_index"], dtype=int)
        pts = np.asarray(out["keypoints"], dtype=np.float64)[:, :2].reshape(n, 3, 2)[kept]
        new = {
            "boxes": np.asarray(out["bboxes"], dtype=np.float64).reshape(-1, 4),
            "centers": pts[:, 0],
            "keypoints": pts[:, 1:3],
            "headings": heading_from_keypoints(pts[:, 1], pts[:, 2]),
        }
        if rgb01 is not None:
            rgb01 = np.ascontiguousarray(stacked[..., :3])
            _reseed(self._photo, _derive_seed(seed, 1))
            rgb01 = np.clip(self._photo(image=rgb01)["image"], 0.0, 1.0).astype(np.float32)
        if height is not None:
            height = np.ascontiguousarray(stacked[..., -1], dtype=np.float32)
            if rng.random() < cfg.height_noise_p:
                height = _height_noise(height, rng, cfg)
        return rgb01, height, new


def _height_noise(height: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig):
    """Stereo-like depth errors on the height map (H, W) [m]."""
    sigma = rng.uniform(0.0, cfg.height_noise_std_m)
    out = height + rng.normal(0.0, sigma, size=height.shape).astype(np.float32)
    out += np.float32(rng.uniform(-cfg.height_offset_m, cfg.height_offset_m))
    drop = rng.random(height.shape) < rng.uniform(0.0, cfg.height_dropout)
    out[drop] = 0.0
    return out.astype(np.float32, copy=False)


def collate_detection(batch):
    """[(image, target)] -> (images (B, C, H, W), [target])."""
    images = torch.stack([b[0] for b in batch], dim=0)
    return images, [b[1] for b in batch]
