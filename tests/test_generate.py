"""datasets/generate.py: the dataset CLI renders valid, exact, reproducible, resumable sets."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from uavguide import config as cfgmod
from uavguide.angles import wrap_angle
from uavguide.datasets import coco, generate, sampling
from uavguide.perception import camera

SEED = 1  # its 12 frames hold 6 interior cars, 4 border cuts and 2 negatives
FRAMES = 12
WORLD = "seed:1001000"  # train range: 1_000_000 + (seed % 1000) * 1000
SETTINGS = [
    "width=160",
    "height=120",
    "worlds_train=1",  # one short world keeps the test fast
    "world_overrides=[length_min_m=120, length_max_m=150]",
    "negative_share=0.2",
    "border_cut_share=0.25",
]


def cli_args(out: Path, workers: int = 1, seed: int = SEED) -> list[str]:
    args = ["--out", str(out), "--frames", str(FRAMES), "--seed", str(seed), "--split", "train"]
    args += ["--workers", str(workers), "--quiet"]
    for s in SETTINGS:
        args += ["--set", s]
    return args


def small_config() -> generate.DatasetConfig:
    return cfgmod.load_config(generate.DatasetConfig, overrides=SETTINGS)


def files_of(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("gen") / "a"
    assert generate.main(cli_args(out)) == 0
    return out


def test_writes_a_valid_coco_dataset(base):
    api = coco.check_pycocotools(base / coco.ANNOTATIONS_FILE)
    assert len(api.getImgIds()) == FRAMES
    ds = coco.load_dataset(base, decode_images=True)
    assert [c["name"] for c in ds.categories] == ["ugv"]
    assert ds.categories[0]["keypoints"] == ["front", "rear"]
    assert ds.categories[0]["skeleton"] == [[1, 2]]
    meta = yaml.safe_load((base / coco.CONFIG_FILE).read_text())
    assert meta["seed"] == SEED and meta["split"] == "train" and meta["frames"] == FRAMES
    assert meta["version"] == generate.GENERATOR_VERSION
    assert meta["config"]["width"] == 160 and meta["config"]["altitude_m"] == [10.0, 20.0]
    assert cfgmod.from_dict(generate.DatasetConfig, meta["config"]) == small_config()
    assert meta["worlds"] == [WORLD]
    img = ds.images[0]
    assert img["file_name"] == "rgb/000000.png" and img["depth_file"] == "depth/000000.png"
    assert (img["width"], img["height"]) == (160, 120) and img["split"] == "train"
    K = np.array(img["K"])
    np.testing.assert_allclose(K, camera.intrinsics_for(160, 120).K, atol=1e-6)


def test_labels_match_the_mask_and_sampling_ranges(base):
    ds = coco.load_dataset(base)
    kinds = {"car": 0, "border": 0, "negative": 0}
    for img in ds.images:
        kinds[img["kind"]] += 1
        car = ds.mask(img) == 2
        anns = ds.annotations[img["id"]]
        p = img["camera_pose"]
        assert 10.0 - 1e-6 <= img["altitude_m"] <= 20.0 + 1e-6
        assert max(abs(p["roll"]), abs(p["pitch"])) <= math.radians(5.0) + 1e-9
        T = camera.world_from_camera(camera.Pose(**p))
        np.testing.assert_allclose(img["T_world_cam"], T, atol=1e-5)
        if img["kind"] == "negative":
            assert not anns and not car.any()
            continue
        (a,) = anns
        assert 7.0 <= p["z"] - a["car_pose"]["z"] <= 23.0  # altitude_m +- car_altitude_slack_m
        ys, xs = np.nonzero(car)
        assert len(xs) >= 30 and a["area"] == len(xs)  # sliver rule: >= min_car_pixels
        tight = [xs.min(), ys.min(), xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()]
        np.testing.assert_allclose(a["bbox"], tight, atol=1.0)
        kp = a["keypoints"]
        for u, v, flag in (kp[0:3], kp[3:6]):
            assert flag == (2 if (0 <= u < 160 and 0 <= v < 120) else 1)
        assert abs(wrap_angle(a["heading"] - math.atan2(-(kp[1] - kp[4]), kp[0] - kp[3]))) < 1e-5
        if img["kind"] == "car":
            assert a["visible_fraction"] > 0.5
    assert kinds == {"car": 6, "border": 4, "negative": 2}


def test_files_hold_exactly_what_was_rendered(base):
    """Re-rendering a frame gives the files' content: depth to 1 mm, RGB and mask exact."""
    cfg = small_config()
    meta = yaml.safe_load((base / coco.CONFIG_FILE).read_text())
    fr = generate.FrameRenderer(cfg, SEED, "train", base, meta["key"])
    ds = coco.load_dataset(base)
    for img in ds.images[:3]:
        frame, _, _, _ = fr.render(img["frame_index"])
        depth = ds.depth(img)
        ok = (frame.depth > 0) & (frame.depth < coco.DEPTH_MAX_M)
        assert np.abs(depth[ok] - frame.depth[ok]).max() <= 0.0005 + 1e-6
        assert not depth[~ok].any()
        np.testing.assert_array_equal(ds.rgb(img), frame.rgb)
        np.testing.assert_array_equal(ds.mask(img), frame.mask)


def test_worker_count_does_not_change_a_byte(base, tmp_path):
    out = tmp_path / "b"
    assert generate.main(cli_args(out, workers=2)) == 0
    assert files_of(out) == files_of(base)


def test_resume_recreates_identical_output(base, tmp_path):
    out = tmp_path / "c"
    shutil.copytree(base, out)
    (out / "rgb" / "000002.png").unlink()
    (out / "depth" / "000007.png").unlink()
    (out / "labels" / "000010.json").unlink()
    (out / coco.ANNOTATIONS_FILE).unlink()
    (out / "mask" / ".000004.png.x1y2.tmp").write_bytes(b"half a file")  # interrupted write
    summary = generate.generate(out, FRAMES, SEED, "train", small_config(), progress=False)
    assert summary["rendered"] == 3
    assert files_of(out) == files_of(base)


def test_refuses_to_mix_configs(base, capsys):
    assert generate.main(cli_args(base, seed=SEED + 1)) == 2
    assert "another config, seed or split" in capsys.readouterr().err


def test_split_world_ranges_are_disjoint():
    cfg = generate.DatasetConfig()
    seen = {s: set() for s in generate.SPLITS}
    for seed in range(0, 3000, 97):
        for split in generate.SPLITS:
            seen[split] |= set(generate.split_worlds(cfg, split, seed))
    assert not seen["train"] & seen["val"] and not seen["train"] & seen["test"]
    assert not seen["val"] & seen["test"]
    test0 = generate.split_worlds(cfg, "test", 0)
    assert test0[-3:] == ["world1", "world2", "world3"] and test0[0] == "seed:3000000"
    assert generate.split_worlds(cfg, "val", 2)[:2] == ["seed:2002000", "seed:2002001"]
    assert len(generate.split_worlds(cfg, "train", 0)) == cfg.worlds_train


def test_frame_kind_and_look_shares():
    cfg = generate.DatasetConfig()
    rngs = [np.random.default_rng([1, i]) for i in range(20000)]
    kinds = [sampling.frame_kind(cfg, r) for r in rngs]
    assert abs(kinds.count("negative") / len(kinds) - cfg.negative_share) < 0.01
    assert abs(kinds.count("border") / len(kinds) - cfg.border_cut_share) < 0.01
    looks = [sampling.frame_look(cfg, r) for r in rngs[:4000]]
    assert abs(looks.count("winter") / len(looks) - 0.5) < 0.03


def test_drone_is_placed_to_see_the_point(base):
    world = generate.build_world(WORLD, small_config().world_overrides)  # cached
    K = camera.intrinsics_for(640, 480).K
    x, y, z, _ = (float(v) for v in world.road_point(100.0))
    p = np.array([x, y, z + 0.75])
    for uv, angles, alt in [
        ((10.0, 470.0), (0.05, -0.08, 2.0), 18.0),
        ((320.5, 240.5), (0, 0, 0), 10.0),
    ]:
        pose = sampling.drone_over_point(world, p, uv, angles, alt, K)
        got, _ = camera.project(p, K, camera.camera_from_world(pose))
        np.testing.assert_allclose(got, uv, atol=1e-6)
        assert pose.z - float(world.ground_height(pose.x, pose.y)) == pytest.approx(alt, abs=0.02)


def test_loader_reads_rendered_frames(base):
    """Augmented items of real renders: the car centre lands on car-high pixels."""
    from uavguide.datasets.loader import DetectionDataset
    from uavguide.perception import preprocess as pp

    ds = DetectionDataset(base, channels="rgbd", input_size=(160, 120), augment=True, seed=1)
    hits = 0
    for epoch in range(2):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            x, t = ds[i]
            height = x[3].numpy() * pp.HEIGHT_SCALE_M
            for c in t["centers"].numpy():
                u, v = int(c[0]), int(c[1])
                if 1 <= u < 159 and 1 <= v < 119:
                    assert np.median(height[v - 1 : v + 2, u - 1 : u + 2]) > 0.5
                    hits += 1
    assert hits >= 8


def test_default_config_file_matches_the_defaults():
    path = Path(__file__).resolve().parents[1] / "configs" / "dataset.yaml"
    assert cfgmod.load_config(generate.DatasetConfig, path) == generate.DatasetConfig()


def test_cli_rejects_bad_settings(tmp_path, capsys):
    out = tmp_path / "x"
    assert generate.main(["--out", str(out), "--frames", "2", "--set", "altitud_m=3"]) == 2
    assert "altitud_m" in capsys.readouterr().err
    assert generate.main(["--out", str(out), "--frames", "2", "--set", "look=spring"]) == 2
    assert "look must be one of" in capsys.readouterr().err
    bad = ["--out", str(out), "--frames", "2", "--set", "world_overrides=[lenght_m=3]"]
    assert generate.main(bad) == 2
    assert "lenght_m" in capsys.readouterr().err
    assert not (out / coco.ANNOTATIONS_FILE).exists()
