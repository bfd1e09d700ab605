"""The car's paint: parse_paint's specs and errors, the random mixture, paint_class."""

from __future__ import annotations

import colorsys
from collections import Counter

import numpy as np
import pytest

from uavguide.car import PAINTS, PRIUS, paint_class, parse_paint


def test_names_triples_and_sequences():
    assert parse_paint("red") == PRIUS.paint
    assert parse_paint(" White ") == PAINTS["white"]
    assert parse_paint("0.1, 0.2,0.3") == (0.1, 0.2, 0.3)
    assert parse_paint([0.0, 1.0, 0.5]) == (0.0, 1.0, 0.5)
    for name, rgb in PAINTS.items():
        assert paint_class(rgb) == name


@pytest.mark.parametrize("bad", ["pink", "1,2,3", "0.1,0.2", "0.1,x,0.3", "-0.1,0,0", ""])
def test_bad_spec_is_a_one_line_error_naming_it(bad):
    with pytest.raises(ValueError) as e:
        parse_paint(bad)
    msg = str(e.value)
    assert repr(bad) in msg and "\n" not in msg and "random" in msg


def test_random_is_seeded_and_wide():
    a = [parse_paint("random", rng=np.random.default_rng(7)) for _ in range(3)]
    assert a[0] == a[1] == a[2]  # same seed, same paint
    rng = np.random.default_rng(0)
    draws = [parse_paint("random", rng=rng) for _ in range(4000)]
    assert all(0.0 <= v <= 1.0 for p in draws for v in p)
    classes = Counter(paint_class(p) for p in draws)
    n = len(draws)
    assert classes["white"] / n > 0.12 and classes["black"] / n > 0.12
    assert (classes["grey"] + classes["silver"]) / n > 0.12
    hsv = np.array([colorsys.rgb_to_hsv(*p) for p in draws])
    chroma = hsv[hsv[:, 1] >= 0.3]
    hist = np.histogram(chroma[:, 0], bins=6, range=(0, 1))[0]
    assert hist.min() > 0.7 * hist.mean()  # hue uniform on the circle
    assert chroma[:, 2].min() < 0.25 and chroma[:, 2].max() > 0.9  # value spread


def test_dataset_paint_random_per_frame_and_fixed_paint_leaves_the_rest(tmp_path):
    """``car_paint=random`` paints each frame's car from its own stream and records it per
    annotation; a fixed paint draws nothing, so poses, depth and masks are those of any
    other paint, and the RGB differs on the car only."""
    from uavguide import config as cfgmod
    from uavguide.datasets import generate
    from uavguide.rules import SEM_CAR

    settings = ["width=160", "height=120", "worlds_train=1", "negative_share=0.0",
                "world_overrides=[length_min_m=120, length_max_m=150]"]  # fmt: skip

    def renderer(paint: str):
        cfg = cfgmod.load_config(
            generate.DatasetConfig, overrides=[*settings, f"car_paint={paint}"]
        )
        return generate.FrameRenderer(cfg, 3, "train", tmp_path, "k")

    rand, red = renderer("random"), renderer("red")
    paints = [rand.paint_of(i) for i in range(4)]
    assert len(set(paints)) == 4 and paints == [rand.paint_of(i) for i in range(4)]
    assert red.paint_of(0) == PRIUS.paint
    for i in range(2):
        a, la, _, _ = rand.render(i)
        b, lb, _, _ = red.render(i)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.mask, b.mask)
        assert la["bbox"] == lb["bbox"]
        off = a.mask != SEM_CAR
        np.testing.assert_array_equal(a.rgb[off], b.rgb[off])
        assert np.any(a.rgb[~off] != b.rgb[~off])
    rand.write(0)
    side = generate.read_sidecar(tmp_path, 0, "k")
    assert side["annotations"][0]["paint"] == pytest.approx(list(paints[0]))
    with pytest.raises(ValueError, match="'pink'"):
        renderer("pink")


def test_follow_config_takes_one_paint():
    from uavguide.pipeline.following.config import FollowConfig

    assert FollowConfig().car_paint == "world"  # the world's own car
    assert FollowConfig(car_paint="0.2,0.3,0.4").car_paint == "0.2,0.3,0.4"
    with pytest.raises(ValueError, match="one paint"):
        FollowConfig(car_paint="random")  # a run's car wears one paint throughout
    with pytest.raises(ValueError, match="'pink'"):
        FollowConfig(car_paint="pink")


def test_world_paint_is_red_in_named_worlds_and_the_worlds_own_elsewhere():
    from uavguide.car import world_paint
    from uavguide.pipeline.following.config import FollowConfig, car_paint_rgb

    assert world_paint("world2") == PAINTS["red"]
    seeds = [world_paint(f"seed:{i}") for i in range(1, 41)]
    assert seeds == [world_paint(f"seed:{i}") for i in range(1, 41)]  # fixed per world
    classes = Counter(paint_class(rgb) for rgb in seeds)
    assert len(classes) >= 5, classes  # seed:N worlds have cars of many colours
    assert car_paint_rgb(FollowConfig(world="seed:3")) == world_paint("seed:3")
    assert car_paint_rgb(FollowConfig(world="seed:3", car_paint="white")) == PAINTS["white"]
