"""Knobs of the refinement from depth (``refine.py``, ``cut_car.py``) and the car's raised
blob against the car's size (``uavguide.car.PRIUS``)."""

from __future__ import annotations

from dataclasses import dataclass

from uavguide.car import PRIUS

# The raised blob (pixels more than min_height_m up) against the body's length and width:
# the nose and tail slope below the bonnet line and the pixel grid rounds the outline, so
# the blob is 3 % shorter than the car; across, it is the body (whole cars of the val
# split: median 4.37 m of 4.5 m, 1.81 m of 1.8 m; 5-95 % 4.20-4.53 m and 1.76-1.93 m).
BLOB_LENGTH_SHARE = 0.97
BLOB_WIDTH_SHARE = 1.0


@dataclass(frozen=True)
class RefineConfig:
    """Knobs of the refinement from depth (see the module doc)."""

    min_height_m: float = 0.4  # [m] car pixels: this high above the fitted ground or more
    pad_px: int = 2  # [px] the box is widened by this before taking the pixels
    border_px: float = 1.0  # [px] boxes this near the image border are not refined
    cut_margin_px: float = 6.0  # [px] boxes this near it are completed if their blob reaches it
    min_pixels: int = 30
    min_elongation: float = 1.5  # sqrt(major / minor eigenvalue) of the blob
    max_change_deg: float = 25.0  # [deg] a larger correction is not trusted
    # the car's blob above the local ground (whole and cut cars): its extents, the car's
    # (``uavguide.car.PRIUS``) times BLOB_LENGTH_SHARE and BLOB_WIDTH_SHARE
    blob_length_m: float = PRIUS.length_m * BLOB_LENGTH_SHARE
    blob_width_m: float = PRIUS.width_m * BLOB_WIDTH_SHARE
    center_ahead_m: float = 0.04  # the labelled centre lies this far ahead of the blob's middle
    crop_pad: float = 0.1  # the box is widened by this share of its longer side
    # the local ground round a box: a plane fitted in inverse depth, exact for a plane
    # under perspective (off: fitted to the heights above the frame's global ground fit,
    # which bend across a crop where that fit is off)
    ground_from_depth: bool = True
    # that plane through the ring's pixels of most support (``car_blob._fit_plane``
    # ``robust``), not a least-squares fit to all of them
    ground_robust: bool = True
    # a whole car's axis from its blob above that local ground (``blob_axis`` with
    # ``ground``); off: from every pixel in its box above the frame's global ground fit
    axis_from_ground: bool = True
    # front from back by the car's side profile (``profile_front``): a car seen over at
    # least ``profile_min_m`` of its length from a visible end, its top heights (the
    # ``profile_top_q`` quantile in ``profile_bin_m`` bins) fitting the profile the other
    # way round better by ``profile_margin_m`` [m mean absolute] or more
    profile_front: bool = True
    whole_front: bool = True  # the same for whole cars, over their whole length
    profile_bin_m: float = 0.25
    # 0.5 m: the first two bins tell the tail (0.92-1.10 m) from the nose (0.66-0.80 m).
    # On the val slivers sets (valsl_*, 1145 slivers) 133 taken the wrong way round against
    # 144 with 1.0 m, no set worse; the cars a quarter in view the same (docs/DETECTOR.md)
    profile_min_m: float = 0.5
    profile_window_m: float = 1.5  # [m] the tops compared lie this near the visible end
    # (the tail rises to the roof within it, the nose stays low; farther on, a car cut at
    # the border shows its roof shorter than it is)
    profile_top_q: float = 90.0
    profile_margin_m: float = 0.15
    # a cut car's heights are raised by this before its front is told: along the true axis
    # its blob's top lies under the profile (median 0.02-0.12 m by share in view below 60 %,
    # 0.02-0.06 m at 10-60 %; scripts/cut_top_offsets.py), so a tail seen low fits the nose.
    # Chosen on val_slivers, val_cut and val_black: 0.06 m turns one val_black car a
    # quarter in view the wrong way round, 0.04 none (docs/DETECTOR.md)
    profile_cut_lift_m: float = 0.04
    profile_min_width: float = 0.6  # share of the car's width the blob must span across
    # (a strip along the car's side shows its flank, not its top)
    # a cut car's axis: of the two at right angles that its edges and size allow, the one
    # along which its top fits the side profile better by profile_axis_margin_m [m mean
    # absolute] or more (``cut_car._profile_axis``; chosen on data/val_slivers and
    # data/val_cut, docs/DETECTOR.md)
    profile_axis: bool = True
    profile_axis_margin_m: float = 0.01
    # ... comparing the top's shape: its heights less their median difference from the
    # profile. Along the true axis a cut car's top lies under the profile by a varying
    # amount: median 0.02-0.12 m, 90th percentile |offset| 0.08-0.35 m, more the less of
    # the car is in view (scripts/cut_top_offsets.py); off: the heights as they are
    profile_axis_shape: bool = True
    # whole cars' centres (``whole_car_centre``)
    whole_centre: bool = True
    size_tol: float = 0.1  # the blob's extents within this share of the sizes above
    # cut cars (``complete_cut_car``)
    complete_cut: bool = True
    edge_step_px: int = 3  # contour points this far apart give an edge direction
    min_end_px: int = 5  # a blob end is a car edge: this many contour points off the border,
    min_end_share: float = 0.6  # and this share of the end's points
    width_slack: float = 1.15  # a blob wider than this x the car's width is not seen across
    seen_tol: float = 0.2  # an axis seen whole is the car's length (width) within this share
    # boxes of cars cut by the border (``cut_car_box``): the extents of their blob taken
    # this low, since at the border the oblique view shows the car's sides down to the
    # ground (val split, AP 0.961 -> 0.982; docs/DETECTOR.md)
    cut_box: bool = True
    box_margin_px: float = 3.0  # [px] boxes this near the image border get their blob's box
    box_min_height_m: float = 0.15  # [m] car pixels for the box: this high above the local ground
    box_min_pixels: int = 5  # a strip of a car at the border may have only a few dozen
    # every other box (whole cars) gets its blob's box as well, taken as above (shipped
    # detector: val AP 0.932 -> 0.977; a detector with tighter boxes lost, 0.982 -> 0.977)
    whole_box: bool = True
    # at the border, depth dropouts (edge pixels without a return) next to the blob link its
    # parts, so a strip a dropout cuts keeps its whole box (val_slivers AP 0.927 -> 0.936,
    # 53 boxes better, 4 worse; val 0.977 -> 0.977). Not for whole cars: there it loses
    # (val 0.977 -> 0.973)
    cut_box_bridge: bool = True
    # at the border, colours unlike the ground's (``ground_contrast``) mark car pixels too,
    # whatever their height: a strip of a car's side there lies partly under
    # box_min_height_m, within the depth noise of the ground (red val_slivers-like set,
    # docs/DETECTOR.md: AP 0.946 without it, 0.976 with it; the red-only rule gave 0.964)
    cut_box_colour: bool = True
    # ``ground_contrast``: a pixel unlike every colour of the ground ring round the crop
    ground_band_m: float = 0.1  # [m] ring pixels this near the local ground are ground
    min_contrast: float = 40.0  # [8-bit] RGB distance to the nearest ring colour, at least
    contrast_spread: float = 3.0  # ... and this many times the ring's own spread
    ring_samples: int = 256  # ring colours compared with (an even subsample)

    def __post_init__(self):
        if self.min_pixels < 5 or self.min_elongation < 1.0 or self.max_change_deg <= 0:
            raise ValueError(
                "RefineConfig: min_pixels must be >= 5, min_elongation >= 1, max_change_deg > 0"
            )
        if min(self.blob_length_m, self.blob_width_m, self.width_slack) <= 0:
            raise ValueError("RefineConfig: blob_length_m, blob_width_m, width_slack must be > 0")
        if self.edge_step_px < 1 or not 0.0 < self.min_end_share <= 1.0:
            raise ValueError("RefineConfig: edge_step_px must be >= 1, min_end_share in (0, 1]")
        if self.box_min_pixels < 1 or self.box_margin_px < 0:
            raise ValueError("RefineConfig: box_min_pixels must be >= 1, box_margin_px >= 0")
        if not 0 <= self.min_contrast < 442 or self.contrast_spread < 0 or self.ring_samples < 12:
            raise ValueError(
                "RefineConfig: min_contrast must be in [0, 442), contrast_spread >= 0, "
                f"ring_samples >= 12, got {self.min_contrast}, {self.contrast_spread}, "
                f"{self.ring_samples}"
            )


DEFAULT_REFINE = RefineConfig()
