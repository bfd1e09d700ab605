"""The shipped models are real: they still work on freshly rendered frames.

The test set is rendered here, from test-split worlds with a seed the shipped model's
training never saw (its model card records the data seeds), so the file cannot be a
leftover that only matches old data.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from uavguide import REPO_ROOT
from uavguide.datasets.generate import main as generate_main
from uavguide.training.evaluate import main as evaluate_main

# every shipped detector, each with its card (an alternative model is added here)
DETECTORS = ("detector",)


@pytest.mark.parametrize("name", DETECTORS)
def test_detector_and_card_are_shipped(name):
    model, card_path = REPO_ROOT / "models" / f"{name}.onnx", REPO_ROOT / "models" / f"{name}.md"
    assert model.is_file(), f"{model} is missing"
    assert card_path.is_file(), f"{card_path} (model card) is missing"
    card = card_path.read_text()
    for needed in ("uavguide dataset", "uavguide train", "uavguide export", "AP50"):
        assert needed in card, f"model card lacks {needed!r}"


@pytest.fixture(scope="module")
def fresh_frames(tmp_path_factory) -> Path:
    data = tmp_path_factory.mktemp("fresh") / "data"
    # Seed 977 is not one of the model card's data seeds; test split = unseen worlds.
    rc = generate_main(
        [
            "--out", str(data), "--frames", "24", "--seed", "977", "--split", "test",
            "--workers", "1", "--quiet", "--set", "width=320", "--set", "height=240",
            "--set", "worlds_test=2", "--set", "test_named_worlds=[world1]",
        ]
    )  # fmt: skip
    assert rc == 0
    return data


@pytest.mark.parametrize("name", DETECTORS)
def test_shipped_detector_on_fresh_frames(name, fresh_frames: Path, tmp_path: Path):
    model, out = REPO_ROOT / "models" / f"{name}.onnx", tmp_path / "eval"
    assert (
        evaluate_main(["--model", str(model), "--data", str(fresh_frames), "--out", str(out)]) == 0
    )
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["AP50"] >= 0.95, metrics
    assert metrics["heading_error_deg_mean"] <= 10.0, metrics
