"""Heading refinement from the car's raised pixels (perception/refine.py)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from uavguide.perception.decode import Detections
from uavguide.perception.refine import RefineConfig, blob_axis, refine_headings


def car_height(heading_deg: float, size=(160, 120), centre=(80.0, 60.0), length_px=60.0):
    """Height map [m]: a 1.5 m high length x 0.4 length rectangle at image heading h (the
    detector's convention: direction (cos h, -sin h) in (u, v)) on flat ground. A pixel is
    car where its centre is inside, as the ray-casting renderer samples."""
    w, hgt = size
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(hgt) + 0.5)
    a = math.radians(heading_deg)
    along = (uu - centre[0]) * math.cos(a) - (vv - centre[1]) * math.sin(a)
    across = (uu - centre[0]) * math.sin(a) + (vv - centre[1]) * math.cos(a)
    inside = (np.abs(along) <= length_px / 2) & (np.abs(across) <= 0.2 * length_px)
    return np.where(inside, np.float32(1.5), np.float32(0.0))


def dets(box, heading_rad) -> Detections:
    return Detections(
        boxes=np.array([box], np.float32),
        scores=np.array([0.9], np.float32),
        headings=np.array([heading_rad], np.float32),
        centers=np.array([[(box[0] + box[2]) / 2, (box[1] + box[3]) / 2]], np.float32),
    )


def box_of(h) -> list[float]:
    vv, uu = np.nonzero(h > 0)
    return [uu.min(), vv.min(), uu.max() + 1.0, vv.max() + 1.0]


@pytest.mark.parametrize("true_deg", [0.0, 33.0, 90.0, 151.0, -120.0])
def test_axis_recovers_the_body_heading_and_the_network_picks_the_end(true_deg):
    h = car_height(true_deg)
    axis = blob_axis(h, box_of(h))
    assert axis is not None
    err = math.degrees(abs((axis - math.radians(true_deg) + math.pi / 2) % math.pi - math.pi / 2))
    assert err < 0.5  # modulo 180 deg
    net = math.radians(true_deg + 12.0)  # the network 12 deg off, the right end
    out = refine_headings(dets(box_of(h), net), h)
    d = (out.headings[0] - math.radians(true_deg) + math.pi) % (2 * math.pi) - math.pi
    assert abs(math.degrees(d)) < 0.5  # full circle: the network chose the direction


def test_untrusted_blobs_keep_the_network_heading():
    h = car_height(30.0)
    net = math.radians(30.0 + 40.0)  # more than max_change_deg away
    assert refine_headings(dets(box_of(h), net), h).headings[0] == pytest.approx(net)
    # a box at the image border (a cut car)
    h_cut = car_height(0.0, centre=(20.0, 60.0))
    b = box_of(h_cut)
    assert b[0] == 0 and blob_axis(h_cut, b) is None
    # a round blob has no axis
    round_ = np.zeros((120, 160), np.float32)
    cv2.circle(round_, (80, 60), 20, 1.5, -1)
    assert blob_axis(round_, box_of(round_)) is None
    # too few raised pixels, and no detections at all
    assert blob_axis(np.zeros((120, 160), np.float32), [50, 40, 90, 80]) is None
    assert len(refine_headings(Detections.empty(), h)) == 0


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="min_elongation"):
        RefineConfig(min_elongation=0.5)
