"""datasets/loader.py: items match the run-time preprocessing; augmentation keeps the
boxes, centres and front/rear keypoints on the car and the heading consistent."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from uavguide.angles import wrap_angle
from uavguide.datasets import coco
from uavguide.datasets.loader import (
    AugmentConfig,
    DetectionDataset,
    collate_detection,
    heading_from_keypoints,
)
from uavguide.perception import camera
from uavguide.perception import preprocess as pp

FW, FH = 320, 240  # frame size
INPUT = (160, 120)  # detector input (W, H)
GROUND_M = 15.0  # [m] z-depth of the level ground
REAR_M, FRONT_M = 1.5, 1.0  # [m] the rear half of the test car is higher than the front
CAR_L, CAR_W = 60.0, 24.0  # [px] in the frame


def car_frame(cx, cy, ang):
    """Depth/mask/rgb of a level plane with a two-level car whose nose points ``ang``
    (image angle); labels as the generator writes them (continuous coordinates)."""
    d = np.array([math.cos(ang), -math.sin(ang)])  # image direction of the nose
    n = np.array([-d[1], d[0]])
    c = np.array([cx, cy])
    # pixel centres (u + 0.5, v + 0.5) inside each half of the rectangle
    vv, uu = np.mgrid[0:FH, 0:FW] + 0.5
    rel = np.stack([uu - cx, vv - cy], -1)
    a, b = rel @ d, rel @ n
    body = (np.abs(a) < CAR_L / 2) & (np.abs(b) < CAR_W / 2)
    depth = np.full((FH, FW), GROUND_M, np.float32)
    depth[body & (a < 0)] = GROUND_M - REAR_M
    depth[body & (a >= 0)] = GROUND_M - FRONT_M
    mask = np.where(body, 2, 1).astype(np.uint8)
    rgb = np.full((FH, FW, 3), 90, np.uint8)
    rgb[body] = (200, 20, 20)
    ys, xs = np.nonzero(body)
    bbox = [float(xs.min()), float(ys.min()), float(xs.max() + 1 - xs.min())]
    bbox.append(float(ys.max() + 1 - ys.min()))
    f, r = c + d * (CAR_L / 2 - 1.0), c - d * (CAR_L / 2 - 1.0)
    return depth, mask, rgb, bbox, f, r


def make_dataset(root: Path, n: int = 6, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    K = camera.intrinsics_for(FW, FH).K.tolist()
    T = camera.world_from_camera(camera.Pose(0.0, 0.0, GROUND_M)).tolist()
    pose = {"x": 0.0, "y": 0.0, "z": GROUND_M, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}
    images, anns = [], []
    for i in range(n):
        ang = float(rng.uniform(-math.pi, math.pi))
        cx, cy = float(rng.uniform(70, FW - 70)), float(rng.uniform(60, FH - 60))
        depth, mask, rgb, bbox, f, r = car_frame(cx, cy, ang)
        name = f"{i:06d}.png"
        coco.write_rgb(root / "rgb" / name, rgb)
        coco.write_depth(root / "depth" / name, depth)
        coco.write_mask(root / "mask" / name, mask)
        images.append(
            {
                "id": i + 1,
                "file_name": f"rgb/{name}",
                "width": FW,
                "height": FH,
                "depth_file": f"depth/{name}",
                "mask_file": f"mask/{name}",
                "K": K,
                "camera_pose": pose,
                "T_world_cam": T,
                "world": "hand-made",
                "look": "summer",
                "split": "train",
            }
        )
        anns.append(
            {
                "id": i + 1,
                "image_id": i + 1,
                "category_id": 1,
                "bbox": bbox,
                "area": float((mask == 2).sum()),
                "iscrowd": 0,
                "obb": [cx, cy, CAR_L, CAR_W, ang],
                "heading": ang,
                "center": [cx, cy],
                "keypoints": [float(f[0]), float(f[1]), 2, float(r[0]), float(r[1]), 2],
                "num_keypoints": 2,
                "car_pose": pose,
                "visible_fraction": 1.0,
            }
        )
    coco.write_annotations(root / coco.ANNOTATIONS_FILE, images, anns, {})
    return root


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("loader"))


def height_at(height: np.ndarray, p) -> float | None:
    """Median height [m] of the 3x3 input pixels around continuous point p; None outside."""
    u, v = int(math.floor(p[0])), int(math.floor(p[1]))
    h, w = height.shape
    if not (1 <= u < w - 1 and 1 <= v < h - 1):
        return None
    return float(np.median(height[v - 1 : v + 2, u - 1 : u + 2]))


def test_item_matches_runtime_preprocessing(root):
    ds = DetectionDataset(root, channels="rgbd", input_size=INPUT)
    data = coco.load_dataset(root)
    img = data.images[2]
    x, t = ds[2]
    assert x.dtype == torch.float32 and x.shape == (4, INPUT[1], INPUT[0])
    ref = pp.make_input(data.rgb(img), data.depth(img), "rgbd", INPUT)
    np.testing.assert_array_equal(x.numpy(), ref)
    a = data.annotations[img["id"]][0]
    s = INPUT[0] / FW  # frame -> input
    bx, by, bw, bh = a["bbox"]
    np.testing.assert_allclose(t["boxes"][0], [bx * s, by * s, (bx + bw) * s, (by + bh) * s])
    np.testing.assert_allclose(t["centers"][0], np.array(a["center"]) * s, rtol=1e-6)
    kp = a["keypoints"]
    np.testing.assert_allclose(t["keypoints"][0], [[kp[0] * s, kp[1] * s], [kp[3] * s, kp[4] * s]])
    assert t["headings"][0] == pytest.approx(a["heading"], abs=1e-6)
    assert t["image_id"] == img["id"] and t["labels"].tolist() == [1]
    assert t["scale"] == (FW / INPUT[0], FH / INPUT[1])
    d, _ = DetectionDataset(root, channels="depth", input_size=INPUT)[2]
    np.testing.assert_array_equal(d.numpy()[0], ref[3])


def test_augmentation_keeps_labels_on_the_car(root):
    ds = DetectionDataset(root, channels="rgbd", input_size=INPUT, augment=True, seed=3)
    plain = DetectionDataset(root, channels="rgbd", input_size=INPUT)
    changed = 0
    checked = 0
    for epoch in range(6):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            x, t = ds[i]
            height = x[3].numpy() * pp.HEIGHT_SCALE_M  # [m]
            car = height > 0.5 * FRONT_M
            for k in range(len(t["boxes"])):
                c = t["centers"][k].numpy()
                front, rear = t["keypoints"][k].numpy()
                # heading is the keypoints' image angle (flips reverse it correctly)
                hk = heading_from_keypoints(front, rear)
                assert abs(wrap_angle(float(t["headings"][k]) - hk)) < 1e-5
                hc = height_at(height, c)
                hf = height_at(height, c + 0.8 * (front - c))
                hr = height_at(height, c + 0.8 * (rear - c))
                if hc is not None:
                    assert hc > 0.8 * FRONT_M, (epoch, i, hc)
                if hf is not None and hr is not None:
                    # the front keypoint sits on the low (front) half, the rear on the high
                    assert abs(hf - FRONT_M) < 0.25 and abs(hr - REAR_M) < 0.25, (epoch, i)
                    checked += 1
                # the box is the car pixels' bounding box (to interpolation at its edges)
                ys, xs = np.nonzero(car)
                box = t["boxes"][k].numpy()
                tight = [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
                np.testing.assert_allclose(box, tight, atol=1.5)
            p = plain[i][1]
            if (
                len(t["boxes"])
                and abs(wrap_angle(float(t["headings"][0] - p["headings"][0]))) > 0.1
            ):
                changed += 1
    assert checked > 25
    assert changed > 10  # flips and rotations really happen


def test_augmentation_is_deterministic(root):
    a = DetectionDataset(root, channels="rgbd", input_size=INPUT, augment=True, seed=7)
    b = DetectionDataset(root, channels="rgbd", input_size=INPUT, augment=True, seed=7)
    for ds in (a, b):
        ds.set_epoch(2)
    for i in (0, 3):
        (xa, ta), (xb, tb) = a[i], b[i]
        assert torch.equal(xa, xb) and torch.equal(ta["boxes"], tb["boxes"])
        assert torch.equal(ta["keypoints"], tb["keypoints"])
    x0 = a[1][0]
    a.set_epoch(3)
    assert not torch.equal(a[1][0], x0)
    assert torch.equal(a[1][0], a[1][0])  # same (seed, epoch, index) -> same draw


def test_photometric_changes_rgb_only(root):
    cfg = AugmentConfig(
        hflip_p=0.0,
        vflip_p=0.0,
        rotate90_p=0.0,
        affine_p=0.0,
        brightness_contrast_p=1.0,
        rgb_noise_p=1.0,
        blur_p=1.0,
        height_noise_p=0.0,
    )
    aug = DetectionDataset(root, "rgbd", INPUT, augment=True, seed=1, augment_config=cfg)
    x, t = aug[0]
    ref, tr = DetectionDataset(root, "rgbd", INPUT)[0]
    np.testing.assert_array_equal(x[3].numpy(), ref[3].numpy())
    assert float(torch.abs(x[:3] - ref[:3]).mean()) > 1e-3
    assert torch.allclose(t["boxes"], tr["boxes"])
    assert dataclasses.replace(cfg, blur_p=0.5).blur_p == 0.5


def test_collate_and_dataloader(root):
    ds = DetectionDataset(root, channels="depth", input_size=INPUT, augment=True)
    loader = torch.utils.data.DataLoader(ds, batch_size=4, collate_fn=collate_detection)
    images, targets = next(iter(loader))
    assert images.shape == (4, 1, INPUT[1], INPUT[0]) and images.dtype == torch.float32
    assert len(targets) == 4 and targets[0]["boxes"].shape[1:] == (4,)
    assert targets[0]["keypoints"].shape[1:] == (2, 2)


def test_bad_channels(root):
    with pytest.raises(ValueError, match="channels must be one of"):
        DetectionDataset(root, channels="gray")


def test_plane_cache_serves_the_same_items(root, monkeypatch):
    """``use_plane_cache`` (filled by the trainer's ``cache_planes``): the same items
    within float16 storage, without reading a frame file again."""
    from uavguide.training.data import cache_planes

    ds = DetectionDataset(root, channels="rgbd", input_size=INPUT)
    before = [ds[i] for i in range(len(ds))]
    assert cache_planes(ds, num_workers=0)

    def no_read(*_a, **_k):
        raise AssertionError("a frame file was read with the cache in use")

    monkeypatch.setattr(ds.data, "rgb", no_read)
    monkeypatch.setattr(ds.data, "depth", no_read)
    for (a, ta), (b, tb) in zip(before, [ds[i] for i in range(len(ds))], strict=True):
        torch.testing.assert_close(a, b, atol=2e-3, rtol=2e-3)
        np.testing.assert_array_equal(ta["boxes"], tb["boxes"])
    ds.use_plane_cache(None)
    with pytest.raises(AssertionError, match="frame file was read"):
        ds[0]
