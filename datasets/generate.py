"""``uavguide dataset``: render a COCO-format RGB-D car-detection dataset.

    uavguide dataset --out data/train --frames 4000 --seed 0 --split train --workers 2

Frames are drawn the way the missions see the car: a world of the split, the car on the
road (random arc length, lateral offset within the lane, heading = road direction +-
``heading_noise_deg``, a share at random headings), the drone ``altitude_m`` above the
ground below it, offset so the car lands anywhere in the image (a share cut by the
border), random yaw, small roll/pitch; a share of negatives (drone over the road, no car).

Reproducible and resumable: frame i's random draws come from
``np.random.default_rng([seed, split_code, i, attempt])`` only, so the output does not
depend on the worker count; each file is written atomically and a frame's JSON sidecar
(``labels/NNNNNN.json``) is written last, so a frame with its sidecar is complete and a
re-run skips it. ``annotations.json`` is assembled from the sidecars at the end.
Frames render world by world (``by_world``), each world's scene built once per worker.
``--shard K/N`` renders one part of the dataset and ``uavguide dataset merge`` joins the
parts (``datasets/shards.py``). Format, seed ranges and shards: docs/DATASET.md.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uavguide import config as cfgmod
from uavguide import spawn
from uavguide.car import check_paint, parse_paint
from uavguide.datasets import coco, folder_check, sampling
from uavguide.datasets.frame_files import (
    annotation_record,
    image_record,
    read_sidecar,
    sidecar_path,
    write_frame_files,
)
from uavguide.datasets.noise import NoiseConfig
from uavguide.perception import camera
from uavguide.rules import SEM_CAR

GENERATOR_VERSION = 1
SPLITS = ("train", "val", "test")
SPLIT_CODE = {"train": 0, "val": 1, "test": 2}
# Procedural world seeds per split: base + (seed % 1000) * 1000 + k, k < 1000. The ranges
# are disjoint, so no dataset seed ever trains on a val or test world.
WORLD_SEED_BASE = {"train": 1_000_000, "val": 2_000_000, "test": 3_000_000}
MAX_WORLDS_PER_SPLIT = 1000
LOOK_CHOICES = ("summer", "winter", "mixed")
KINDS = ("car", "border", "negative")
# Last word of a frame's paint seed [seed, split code, index, PAINT_STREAM]: the attempts
# use 1..max_attempts, so the paint stream never meets theirs.
PAINT_STREAM = 1_000_001


@dataclass(frozen=True)
class DatasetConfig:
    """What a dataset's frames look like (defaults: configs/dataset.yaml documents them)."""

    width: int = camera.DEFAULT_WIDTH  # [px] (challenge camera 640x480; e.g. 320x240 too)
    height: int = camera.DEFAULT_HEIGHT  # [px]
    hfov_deg: float = camera.DEFAULT_HFOV_DEG  # [deg]
    max_range_m: float = 100.0  # [m] depth beyond is 0 (no return)
    noise: NoiseConfig = field(default_factory=NoiseConfig)  # depth noise (noise.py)
    look: str = "mixed"  # "summer" | "winter" | "mixed"
    winter_share: float = 0.5  # share of winter frames when look = "mixed"
    altitude_m: tuple[float, float] = (10.0, 20.0)  # [m] drone above the ground below it
    # ... and above the car's chassis within altitude_m +- this, else re-drawn: a drone over
    # a steep mountainside would otherwise see the road car 50 m below.
    car_altitude_slack_m: float = 3.0  # [m]
    roll_pitch_max_deg: float = 5.0  # [deg] drone roll and pitch drawn in +-this
    car_lateral_max_m: float = 2.4  # [m] |car centre offset| from the centre line (lane)
    heading_noise_deg: float = 20.0  # [deg] car yaw = road yaw + U(+-this)
    random_heading_share: float = 0.10  # share of cars at a uniformly random yaw
    road_end_margin_m: float = 5.0  # [m] cars and negatives keep this far from the road ends
    negative_share: float = 0.10  # frames with no car
    negative_offset_m: float = 4.0  # [m] negatives: drone within this of the road centre
    border_cut_share: float = 0.15  # cars whose centre is placed across an image edge
    # Border cuts: signed distance of the car centre inside the edge, in projected car
    # lengths (negative = outside the image).
    border_cut_range: tuple[float, float] = (-0.4, 0.3)
    interior_margin: float = 0.5  # other cars: centre >= this many car lengths from edges
    min_car_pixels: int = 30  # fewer car pixels: the frame is re-drawn (sliver rule)
    max_attempts: int = 20  # re-draws before a frame falls back to a negative
    worlds_train: int = 16  # procedural worlds per split (seed ranges: docs/DATASET.md)
    worlds_val: int = 4
    worlds_test: int = 4
    test_named_worlds: tuple[str, ...] = ("world1", "world2", "world3")
    worlds: tuple[str, ...] = ()  # non-empty: use exactly these worlds (any split)
    # key=value overrides of WorldConfig for the procedural ("seed:N") worlds, e.g.
    # ["length_min_m=120", "length_max_m=150"] for quick sets; named worlds ignore them.
    world_overrides: tuple[str, ...] = ()
    # The car's body paint (uavguide.car.parse_paint): a name, "r,g,b" in [0, 1], or
    # "random": a paint drawn per frame (its own seeded stream), recorded per annotation.
    car_paint: str = "random"

    def __post_init__(self):
        def need(ok: bool, what: str):
            if not ok:
                raise ValueError(what)

        need(self.width > 0 and self.height > 0, "width and height must be positive")
        need(self.look in LOOK_CHOICES, f"look must be one of {LOOK_CHOICES}, got {self.look!r}")
        lo, hi = self.altitude_m
        need(2.0 < lo <= hi, f"altitude_m must be (low, high) with 2 < low <= high, got {lo, hi}")
        for name in ("winter_share", "random_heading_share", "negative_share", "border_cut_share"):
            need(0.0 <= getattr(self, name) <= 1.0, f"{name} must be in [0, 1]")
        need(self.negative_share + self.border_cut_share <= 1.0, "negative + border shares > 1")
        b0, b1 = self.border_cut_range
        need(-1.0 <= b0 <= b1 <= 1.0, "border_cut_range must be (low, high) within [-1, 1]")
        need(0 <= self.roll_pitch_max_deg < 45.0, "roll_pitch_max_deg must be in [0, 45)")
        need(self.min_car_pixels >= 1 and self.max_attempts >= 1, "min_car_pixels, max_attempts")
        for n in ("worlds_train", "worlds_val", "worlds_test"):
            need(0 <= getattr(self, n) <= MAX_WORLDS_PER_SPLIT, f"{n} must be in [0, 1000]")
        check_paint(self.car_paint)


def split_worlds(cfg: DatasetConfig, split: str, seed: int) -> list[str]:
    """World names of a split (see docs/DATASET.md for the seed ranges)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if cfg.worlds:
        return list(cfg.worlds)
    n = {"train": cfg.worlds_train, "val": cfg.worlds_val, "test": cfg.worlds_test}[split]
    base = WORLD_SEED_BASE[split] + (seed % 1000) * 1000
    names = [f"seed:{base + k}" for k in range(n)]
    if split == "test":
        names += list(cfg.test_named_worlds)
    if not names:
        raise ValueError(f"split {split!r} has no worlds (worlds_{split} = 0)")
    return names


_WORLD_CACHE: dict[tuple, object] = {}


def build_world(name: str, overrides: tuple[str, ...] = ()):
    """``load_world(name)``, or for "seed:N" with ``overrides`` a World with those
    WorldConfig changes (cached: one world per process)."""
    from uavguide.datasets import world as wmod

    if not overrides or not name.startswith("seed:"):
        return wmod.load_world(name)
    key = (name, tuple(overrides))
    if key not in _WORLD_CACHE:
        seed = int(name[5:])
        wcfg = cfgmod.apply_overrides(wmod.WorldConfig(seed=seed), list(overrides))
        _WORLD_CACHE.clear()
        _WORLD_CACHE[key] = wmod.World(wcfg, name=name)
    return _WORLD_CACHE[key]


def check_world_overrides(overrides: tuple[str, ...]) -> None:
    """Raise ConfigError now (not in a worker) if an override is not a WorldConfig key."""
    if overrides:
        from uavguide.datasets import world as wmod

        cfgmod.apply_overrides(wmod.WorldConfig(), list(overrides))


# ---------------------------------------------------------------------------- rendering
class FrameRenderer:
    """Renders frames of one dataset. It holds one world at a time, with one renderer per
    look sharing one scene (the scene's BVH is most of a renderer's cost), so frames
    rendered world by world (``by_world``) build each world once."""

    def __init__(self, cfg: DatasetConfig, seed: int, split: str, root: Path, key: str):
        self.cfg, self.seed, self.split, self.root, self.key = cfg, seed, split, root, key
        self.worlds = split_worlds(cfg, split, seed)
        self._world_name: str | None = None
        self._world = None
        self._renderers: dict[str, object] = {}

    def _renderer(self, world_name: str, look: str):
        from uavguide.datasets.render import RenderConfig, Renderer

        if world_name != self._world_name:
            self._renderers.clear()
            self._world = build_world(world_name, self.cfg.world_overrides)
            self._world_name = world_name
        if look not in self._renderers:
            c = self.cfg
            rc = RenderConfig(
                width=c.width,
                height=c.height,
                hfov_deg=c.hfov_deg,
                max_range_m=c.max_range_m,
                look=look,
                noise=c.noise,
            )
            other = next(iter(self._renderers.values()), None)
            self._renderers[look] = (
                other.sharing_scene(rc) if other is not None else Renderer(self._world, rc)
            )
        return self._world, self._renderers[look]

    def world_of(self, index: int) -> str:
        return self.worlds[index % len(self.worlds)]

    def paint_of(self, index: int) -> tuple[float, float, float]:
        """The car's paint in frame ``index``: ``cfg.car_paint``, or for "random" a draw
        from its own stream, so a fixed paint leaves every other draw as it was."""
        rng = np.random.default_rng([self.seed, SPLIT_CODE[self.split], index, PAINT_STREAM])
        return parse_paint(self.cfg.car_paint, rng=rng)

    def render(self, index: int):
        """(frame, labels | None, kind, altitude) of frame ``index`` (deterministic)."""
        from uavguide.datasets.labels import car_labels

        cfg = self.cfg
        world_name = self.world_of(index)
        code = SPLIT_CODE[self.split]
        # The frame's look and kind are drawn once; each attempt re-draws the poses only,
        # so the kind shares hold whatever the re-draw rate.
        rng = np.random.default_rng([self.seed, code, index])
        look = sampling.frame_look(cfg, rng)
        kind = sampling.frame_kind(cfg, rng)
        paint = self.paint_of(index)
        for attempt in range(cfg.max_attempts):
            rng = np.random.default_rng([self.seed, code, index, attempt + 1])
            if attempt == cfg.max_attempts - 1:
                kind = "negative"  # last resort: a clean negative always exists
            world, renderer = self._renderer(world_name, look)
            if renderer.car_paint != paint:
                renderer.set_car_paint(paint)
            pose, _ = sampling.sample_frame(world, renderer, cfg, rng, kind)
            if renderer.car is not None:
                above_car = pose.z - renderer.car.z  # [m]
                lo, hi = cfg.altitude_m
                if not lo - cfg.car_altitude_slack_m <= above_car <= hi + cfg.car_altitude_slack_m:
                    continue
            altitude = pose.z - float(np.asarray(world.ground_height(pose.x, pose.y)))
            frame = renderer.render(pose, rng=rng, outputs=("depth", "rgb", "mask"))
            n_car = int(np.count_nonzero(frame.mask == SEM_CAR))
            if kind == "negative":
                if n_car == 0:
                    return frame, None, kind, altitude
                continue
            if n_car < cfg.min_car_pixels:
                continue  # sliver or hidden: re-draw (docs/DATASET.md, sliver rule)
            labels = car_labels(frame)
            if labels is not None:
                return frame, labels, kind, altitude
        raise RuntimeError(f"frame {index}: no valid frame in {cfg.max_attempts} attempts")

    def write(self, index: int) -> None:
        frame, labels, kind, altitude = self.render(index)
        write_frame_files(self.root, index, frame)
        image = image_record(index, frame, self.world_of(index), self.split, kind, altitude)
        paint = self.paint_of(index)
        anns = [annotation_record(index, labels, frame.car, paint)] if labels is not None else []
        side = {"key": self.key, "image": image, "annotations": anns}
        cfgmod.atomic_write_text(sidecar_path(self.root, index), coco.dumps_json(side) + "\n")


def by_world(indices, n_worlds: int) -> list[int]:
    """Frame indices in rendering order: world by world (frame i shows world
    ``i % n_worlds``), each world's frames in increasing order."""
    return sorted(indices, key=lambda i: (i % n_worlds, i))


def split_even(items: list, parts: int) -> list[list]:
    """``items`` cut into ``parts`` contiguous runs whose lengths differ by at most one."""
    q, r = divmod(len(items), parts)
    cuts = [k * q + min(k, r) for k in range(parts + 1)]
    return [items[cuts[k] : cuts[k + 1]] for k in range(parts)]


def _work(cfg_dict: dict, seed: int, split: str, root: str, key: str, indices, queue) -> None:
    """Worker process: write frames ``indices`` in order, putting 1 on ``queue`` per frame
    (an error's text instead if one fails)."""
    try:
        import cv2

        cv2.setNumThreads(1)
        cfg = cfgmod.from_dict(DatasetConfig, cfg_dict)
        fr = FrameRenderer(cfg, seed, split, Path(root), key)
        for i in indices:
            fr.write(i)
            queue.put(1)
    except BaseException as e:  # reported to the parent, which raises
        queue.put(f"{type(e).__name__}: {e}")


# ---------------------------------------------------------------------------- driver
def identity(cfg: DatasetConfig, seed: int, split: str) -> dict:
    """What fixes every frame's content (not the frame count nor the worker count)."""
    return {
        "version": GENERATOR_VERSION,
        "format_version": coco.FORMAT_VERSION,
        "seed": int(seed),
        "split": split,
        "config": cfgmod.to_dict(cfg),
    }


def identity_key(ident: dict) -> str:
    return hashlib.sha256(coco.dumps_json(ident).encode()).hexdigest()[:16]


def _clean_tmp(root: Path) -> None:
    """Remove half-written temporaries an interrupted run left behind."""
    for sub in ("rgb", "depth", "mask", "labels", "."):
        d = root / sub
        if d.is_dir():
            for p in d.glob(".*.tmp"):
                p.unlink(missing_ok=True)


def dataset_meta(cfg: DatasetConfig, seed: int, split: str, frames: int) -> dict:
    """The content of a dataset's ``dataset.yaml`` (a shard adds its ``shard: K/N``)."""
    ident = identity(cfg, seed, split)
    worlds = split_worlds(cfg, split, seed)
    return {"key": identity_key(ident), **ident, "frames": int(frames), "worlds": worlds}


def generate(
    out: str | Path,
    frames: int,
    seed: int = 0,
    split: str = "train",
    cfg: DatasetConfig | None = None,
    workers: int = 1,
    progress: bool = True,
    shard: tuple[int, int] | None = None,
) -> dict:
    """Render (or finish) a dataset in ``out``; returns a summary dict. ``shard`` (K, N)
    renders only the K-th of N parts of it (``datasets/shards.py``; no annotations.json
    until ``uavguide dataset merge``)."""
    cfg = cfg or DatasetConfig()
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    check_world_overrides(cfg.world_overrides)
    root = Path(out)
    meta = dataset_meta(cfg, seed, split, frames)
    key, worlds = meta["key"], meta["worlds"]
    indices = list(range(frames))
    if shard is not None:
        from uavguide.datasets import shards

        indices = shards.shard_frames(frames, len(worlds), *shard)
        meta["shard"] = shards.shard_text(*shard)
    folder_check.check_meta(root, meta)
    cfgmod.save_yaml(root / coco.CONFIG_FILE, meta)
    _clean_tmp(root)
    todo = [i for i in indices if read_sidecar(root, i, key) is None]
    t0 = time.perf_counter()
    _run(cfg, seed, split, root, key, todo, worlds, workers, len(indices), progress)
    elapsed = time.perf_counter() - t0
    if shard is not None:
        return _summary(len(indices), len(todo), elapsed, shard=meta["shard"])
    return assemble(root, frames, key, meta, len(todo), elapsed)


def _summary(frames: int, rendered: int, elapsed: float, **more) -> dict:
    fps = round(rendered / elapsed, 2) if rendered and elapsed > 0 else None
    return {"frames": frames, "rendered": rendered, "seconds": round(elapsed, 2), "fps": fps,
            **more}  # fmt: skip


def _run(cfg, seed, split, root, key, todo, worlds, workers, frames, progress) -> None:
    from tqdm import tqdm

    bar = tqdm(
        total=frames,
        initial=frames - len(todo),
        unit="frame",
        disable=not progress,
        file=sys.stderr,
        desc=f"dataset {split}",
    )
    try:
        order = by_world(todo, len(worlds))
        if workers <= 1 or len(order) <= 1:
            fr = FrameRenderer(cfg, seed, split, root, key)
            for i in order:
                fr.write(i)
                bar.update(1)
            return
        # Each worker takes a contiguous run of the world-ordered frames: it builds only
        # the worlds of its run (a world split between two runs is built by both).
        parts = [p for p in split_even(order, workers) if p]
        _run_workers(cfgmod.to_dict(cfg), seed, split, str(root), key, parts, bar)
    finally:
        bar.close()


def _run_workers(cfg_dict, seed, split, root, key, parts, bar) -> None:
    """Render ``parts`` (lists of frame indices) in one spawned process each."""
    import queue as queue_mod

    ctx = spawn.context()
    q = ctx.Queue()
    procs = [
        ctx.Process(target=_work, args=(cfg_dict, seed, split, root, key, p, q), daemon=True)
        for p in parts
    ]
    with spawn.main_hidden():  # the workers start here
        for p in procs:
            p.start()
    left = sum(len(p) for p in parts)
    try:
        while left:
            try:
                msg = q.get(timeout=1.0)
            except queue_mod.Empty:
                if any(p.exitcode not in (None, 0) for p in procs):
                    raise RuntimeError("a dataset worker died") from None
                continue
            if isinstance(msg, str):
                raise RuntimeError(f"dataset worker: {msg}")
            left -= msg
            bar.update(msg)
    finally:
        for p in procs:
            if left:
                p.terminate()
            p.join()


def assemble(root: Path, frames: int, key: str, meta: dict, rendered: int, elapsed: float):
    """Write ``annotations.json`` from the frames' sidecars, validate the dataset and
    return its summary (``rendered`` frames in ``elapsed`` seconds this run)."""
    images, anns = [], []
    kinds = dict.fromkeys(KINDS, 0)
    for i in range(frames):
        side = read_sidecar(root, i, key)
        if side is None:
            raise coco.DatasetError(f"{sidecar_path(root, i)}: frame {i} is incomplete")
        images.append(side["image"])
        anns += side["annotations"]
        kinds[side["image"].get("kind", "car")] += 1
    info = {
        "description": "uavguide car detection dataset",
        "version": GENERATOR_VERSION,
        "format_version": coco.FORMAT_VERSION,
        "seed": meta["seed"],
        "split": meta["split"],
        "key": key,
        "frames": frames,
    }
    ann_path = root / coco.ANNOTATIONS_FILE
    coco.write_annotations(ann_path, images, anns, info)
    coco.check_pycocotools(ann_path)
    coco.load_dataset(root)  # validates every record and file header
    return _summary(frames, rendered, elapsed, annotations=len(anns), **kinds)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uavguide dataset",
        description="Render a COCO-format RGB-D car-detection dataset (docs/DATASET.md).",
    )
    p.add_argument("--out", required=True, help="dataset folder (created; re-runs resume)")
    p.add_argument("--frames", type=int, required=True, help="number of frames")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (frames and worlds)")
    p.add_argument("--split", choices=SPLITS, default="train", help="which worlds to use")
    p.add_argument("--workers", type=int, default=1, help="rendering processes")
    p.add_argument("--config", default=None, help="YAML DatasetConfig (configs/dataset.yaml)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set width=320 --set height=240",
    )
    p.add_argument(
        "--shard",
        default=None,
        metavar="K/N",
        help="render only the K-th of N parts (1 <= K <= N); join them with "
        "'uavguide dataset merge' (docs/DATASET.md)",
    )
    p.add_argument(
        "--car-paint",
        default=None,
        metavar="SPEC",
        help="the car's body paint: red, white, black, silver, grey, blue, green, yellow, "
        "orange, 'r,g,b' in [0, 1], or random (default: the config's car_paint, random)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["merge"]:
        from uavguide.datasets import shards

        return shards.main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        cfgmod.check_out_dir(args.out)
        cfgmod.check_arg(args.frames >= 1, "--frames", args.frames, "an integer >= 1")
        cfgmod.check_arg(args.workers >= 1, "--workers", args.workers, "an integer >= 1")
        overrides = list(args.overrides)
        if args.car_paint is not None:
            overrides.append(f"car_paint={args.car_paint}")
        cfg = cfgmod.load_config(DatasetConfig, args.config, overrides)
        shard = None
        if args.shard is not None:
            from uavguide.datasets import shards

            shard = shards.parse_shard(args.shard)
        summary = generate(
            args.out,
            args.frames,
            seed=args.seed,
            split=args.split,
            cfg=cfg,
            workers=args.workers,
            progress=not args.quiet,
            shard=shard,
        )
    except (cfgmod.ConfigError, coco.DatasetError, ValueError) as e:
        print(f"uavguide dataset: error: {e}", file=sys.stderr)
        return 2
    if shard is not None:
        print(f"{args.out}: shard {summary['shard']}, {summary['frames']} frames, "
              f"{summary['rendered']} rendered in {summary['seconds']} s "
              f"({summary['fps']} frames/s)")  # fmt: skip
        return 0
    print(
        f"{args.out}: {summary['frames']} frames ({summary['car']} car, {summary['border']} "
        f"border-cut, {summary['negative']} negative), {summary['rendered']} rendered in "
        f"{summary['seconds']} s ({summary['fps']} frames/s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
