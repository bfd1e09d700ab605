"""datasets/coco.py: the dataset format's writer, reader and validator."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from uavguide.datasets import coco
from uavguide.perception import camera

W, H = 64, 48


def pose_dict(z=15.0):
    return {"x": 1.0, "y": 2.0, "z": z, "roll": 0.0, "pitch": 0.0, "yaw": 0.5}


def make_dataset(root: Path, n: int = 3) -> Path:
    """A tiny hand-made dataset: a car rectangle per frame (none in the last)."""
    K = camera.intrinsics_for(W, H).K.tolist()
    T = camera.world_from_camera(camera.Pose(1.0, 2.0, 15.0, yaw=0.5)).tolist()
    images, anns = [], []
    for i in range(n):
        name = f"{i:06d}.png"
        mask = np.ones((H, W), np.uint8)
        depth = np.full((H, W), 15.0, np.float32)
        rgb = np.full((H, W, 3), 80, np.uint8)
        if i < n - 1:
            x0, y0 = 10 + 5 * i, 12
            mask[y0 : y0 + 8, x0 : x0 + 20] = 2
            depth[mask == 2] = 13.5
            rgb[mask == 2] = (220, 10, 10)
            anns.append(
                {
                    "id": i + 1,
                    "image_id": i + 1,
                    "category_id": 1,
                    "bbox": [float(x0), float(y0), 20.0, 8.0],
                    "area": 160.0,
                    "iscrowd": 0,
                    "obb": [x0 + 10.0, y0 + 4.0, 20.0, 8.0, 0.0],
                    "heading": 0.0,
                    "center": [x0 + 10.0, y0 + 4.0],
                    "keypoints": [x0 + 20.0, y0 + 4.0, 2, float(x0), y0 + 4.0, 2],
                    "num_keypoints": 2,
                    "car_pose": pose_dict(0.0),
                    "visible_fraction": 1.0,
                }
            )
        coco.write_rgb(root / "rgb" / name, rgb)
        coco.write_depth(root / "depth" / name, depth)
        coco.write_mask(root / "mask" / name, mask)
        images.append(
            {
                "id": i + 1,
                "file_name": f"rgb/{name}",
                "width": W,
                "height": H,
                "depth_file": f"depth/{name}",
                "mask_file": f"mask/{name}",
                "K": K,
                "camera_pose": pose_dict(),
                "T_world_cam": T,
                "world": "seed:1",
                "look": "summer",
                "split": "train",
            }
        )
    coco.write_annotations(root / coco.ANNOTATIONS_FILE, images, anns, {"version": 1})
    return root


def edit_annotations(root: Path, fn) -> None:
    path = root / coco.ANNOTATIONS_FILE
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


def test_roundtrip_and_pycocotools(tmp_path):
    root = make_dataset(tmp_path)
    ds = coco.load_dataset(root, decode_images=True)
    assert len(ds) == 3 and [img["id"] for img in ds.images] == [1, 2, 3]
    assert [len(ds.annotations[i]) for i in (1, 2, 3)] == [1, 1, 0]
    assert ds.categories[0]["name"] == "ugv"
    assert ds.categories[0]["keypoints"] == ["front", "rear"]
    rgb, mask = ds.rgb(ds.images[0]), ds.mask(ds.images[0])
    assert rgb.shape == (H, W, 3) and tuple(rgb[12, 10]) == (220, 10, 10)  # RGB order kept
    ys, xs = np.nonzero(mask == 2)
    assert ds.annotations[1][0]["bbox"] == [xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1]
    api = coco.check_pycocotools(root / coco.ANNOTATIONS_FILE)
    assert len(api.getImgIds()) == 3 and len(api.getAnnIds()) == 2
    assert api.loadCats(1)[0]["name"] == "ugv"


def test_annotations_json_is_byte_stable(tmp_path):
    a = make_dataset(tmp_path / "a")
    b = make_dataset(tmp_path / "b")
    fa, fb = (p / coco.ANNOTATIONS_FILE for p in (a, b))
    assert fa.read_bytes() == fb.read_bytes()
    for sub in ("rgb", "depth", "mask"):
        assert (a / sub / "000000.png").read_bytes() == (b / sub / "000000.png").read_bytes()


def test_depth_png_roundtrip_to_1mm(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.2, 65.0, (40, 50)).astype(np.float32)
    depth[0, :5] = [0.0, np.nan, np.inf, 70.0, -1.0]  # no return, bad, beyond 65.535 m
    coco.write_depth(tmp_path / "d.png", depth)
    back = coco.read_depth(tmp_path / "d.png")
    assert back.dtype == np.float32 and back.shape == depth.shape
    assert np.all(back[0, :5] == 0.0)
    ok = np.ones_like(depth, bool)
    ok[0, :5] = False
    assert np.abs(back[ok] - depth[ok]).max() <= 0.0005 + 1e-6
    raw = coco.png_header(tmp_path / "d.png")
    assert raw[2] == 16  # 16-bit PNG


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda d: d["annotations"][0].update(bbox=[50.0, 10.0, 20.0, 8.0]), ["bbox", "outside"]),
        (lambda d: d["annotations"][0].update(bbox=[-3.0, 10.0, 20.0, 8.0]), ["bbox", "outside"]),
        (lambda d: d["annotations"][0].update(category_id=7), ["category_id", "unknown"]),
        (lambda d: d["annotations"][1].update(bbox="10 10 20 8"), ["annotations[1]", "'bbox'"]),
        (lambda d: d["annotations"][0].update(heading="north"), ["'heading'", "number"]),
        (lambda d: d["annotations"][0].update(iscrowd=True), ["'iscrowd'", "integer"]),
        (lambda d: d["annotations"][0].pop("keypoints"), ["missing field 'keypoints'"]),
        (lambda d: d["images"][2].update(K=[[1, 0], [0, 1]]), ["images[2]", "'K'", "3x3"]),
        (lambda d: d["images"][0]["camera_pose"].pop("yaw"), ["'camera_pose'", "'yaw'"]),
        (lambda d: d["images"][1].pop("depth_file"), ["missing field 'depth_file'"]),
        (lambda d: d["annotations"][0].update(image_id=99), ["image_id", "99"]),
        (lambda d: d["annotations"][1].update(id=1), ["duplicate annotation id"]),
        (lambda d: d.pop("categories"), ["missing field 'categories'"]),
    ],
)
def test_bad_annotations_name_file_and_field(tmp_path, edit, words):
    root = make_dataset(tmp_path)
    edit_annotations(root, edit)
    with pytest.raises(coco.DatasetError) as e:
        coco.load_dataset(root)
    msg = str(e.value)
    assert str(root / coco.ANNOTATIONS_FILE) in msg
    for w in words:
        assert w in msg, msg


def test_corrupt_png_names_the_file(tmp_path):
    root = make_dataset(tmp_path)
    bad = root / "rgb" / "000001.png"
    bad.write_bytes(b"this is not a png")
    with pytest.raises(coco.DatasetError, match="000001.png.*not a PNG"):
        coco.load_dataset(root)
    # a PNG whose data is truncated: the header passes, decoding does not
    good = (root / "rgb" / "000000.png").read_bytes()
    bad.write_bytes(good[:40])
    with pytest.raises(coco.DatasetError, match=r"rgb/000001.png: cannot decode"):
        coco.load_dataset(root, decode_images=True)
    with pytest.raises(coco.DatasetError, match="cannot decode"):
        coco.read_rgb(bad)


def test_missing_or_wrong_image_files(tmp_path):
    root = make_dataset(tmp_path)
    (root / "depth" / "000002.png").unlink()
    with pytest.raises(coco.DatasetError, match=r"depth/000002.png: file is missing"):
        coco.load_dataset(root)
    with pytest.raises(coco.DatasetError, match="file is missing"):
        coco.read_depth(root / "depth" / "000002.png")
    # an 8-bit PNG where the 16-bit depth belongs
    coco.write_mask(root / "depth" / "000002.png", np.zeros((H, W), np.uint8))
    with pytest.raises(coco.DatasetError, match=r"depth/000002.png.*bit depth 8.*'depth_file'"):
        coco.load_dataset(root)
    # the right kind of PNG at the wrong size
    coco.write_depth(root / "depth" / "000002.png", np.zeros((H, W + 1), np.float32))
    with pytest.raises(coco.DatasetError, match=r"depth/000002.png: size 65x48 differs"):
        coco.load_dataset(root)


def test_invalid_json_and_missing_file(tmp_path):
    with pytest.raises(coco.DatasetError, match="annotations.json: file is missing"):
        coco.load_dataset(tmp_path)
    root = make_dataset(tmp_path)
    (root / coco.ANNOTATIONS_FILE).write_text("{not json")
    with pytest.raises(coco.DatasetError, match="annotations.json: invalid JSON"):
        coco.load_dataset(root)


def test_writer_refuses_invalid_records(tmp_path):
    root = make_dataset(tmp_path)
    doc = json.loads((root / coco.ANNOTATIONS_FILE).read_text())
    doc["annotations"][0]["bbox"] = [0.0, 0.0, W + 5.0, 8.0]
    with pytest.raises(coco.DatasetError, match="bbox"):
        coco.write_annotations(tmp_path / "x.json", doc["images"], doc["annotations"])
    assert not (tmp_path / "x.json").exists()
