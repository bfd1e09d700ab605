"""The shipped models are real: they still work on freshly rendered frames.

The test set is rendered here, from test-split worlds with a seed the shipped model's
training never saw (its model card records the data seeds), so the file cannot be a
leftover that only matches old data.
"""

from __future__ import annotations

import json
from pathlib import Path

from uavguide import REPO_ROOT
from uavguide.datasets.generate import main as generate_main
from uavguide.training.evaluate import main as evaluate_main

DETECTOR = REPO_ROOT / "models" / "detector.onnx"
CARD = REPO_ROOT / "models" / "detector.md"


def test_detector_and_card_are_shipped():
    assert DETECTOR.is_file(), f"{DETECTOR} is missing: `make demo` needs it"
    assert CARD.is_file(), f"{CARD} (model card) is missing"
    card = CARD.read_text()
    for needed in ("uavguide dataset", "uavguide train", "uavguide export", "AP50"):
        assert needed in card, f"model card lacks {needed!r}"


def test_shipped_detector_on_fresh_frames(tmp_path: Path):
    data = tmp_path / "fresh"
    # Seed 977 is not one of the model card's data seeds; test split = unseen worlds. The
    # shipped model is trained on the red car (models/detector.md), so the frames are red.
    rc = generate_main(
        [
            "--out", str(data), "--frames", "24", "--seed", "977", "--split", "test",
            "--car-paint", "red",
            "--workers", "1", "--quiet", "--set", "width=320", "--set", "height=240",
            "--set", "worlds_test=2", "--set", "test_named_worlds=[world1]",
        ]
    )  # fmt: skip
    assert rc == 0
    out = tmp_path / "eval"
    assert evaluate_main(["--model", str(DETECTOR), "--data", str(data), "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["AP50"] >= 0.95, metrics
    assert metrics["heading_error_deg_mean"] <= 10.0, metrics
