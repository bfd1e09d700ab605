"""A learned road segmenter for depth noisier than the camera's spec: two models, the
frame's own noise picks one.

The learned road models are networks. One trained at the spec's depth noise (the
renderer's default camera) breaks up on frames much noisier than that (docs/ROAD.md,
"Depth noisier than the spec"), and one trained across noise levels (``uavguide
train-road --set noise_scale_max=...``) need not match it at the spec's noise. So a
flight can carry both: ``NoiseSwitch(quiet, noisy, plane_config).segment(...)`` reads the
frame's noise as the plane segmenter does (``mask.noise_coeff_for``: the spec's
coefficient unless the frame shows more than ``noise_margin`` times it) and hands the
frame to ``noisy`` where it is noisier, to ``quiet`` otherwise. Frames at the spec's noise
segment exactly as with ``quiet`` alone.

    from uavguide.perception.road.noise_switch import NoiseSwitch
    seg = NoiseSwitch(RoadModelSegmenter(a), RoadModelSegmenter(b), RoadPlaneConfig())
    seg.segment(depth, K, T_world_cam)   # a RoadSegmentation, from a or b
    seg.noisy_frames, seg.frames          # how many went to b, of how many
"""

from __future__ import annotations

import numpy as np

from .mask import noise_coeff_for, valid_depth
from .plane_segmenter import RoadPlaneConfig


class NoiseSwitch:
    """``segment(depth, K, T_world_cam=None, sections=True, rgb=None)`` with ``quiet`` or
    ``noisy`` (two ``RoadModelSegmenter``), by the frame's depth noise; see the module doc."""

    def __init__(self, quiet, noisy, plane_config: RoadPlaneConfig | None = None):
        if quiet.needs_rgb != noisy.needs_rgb:
            raise ValueError(
                f"noise switch: {quiet.path.name} and {noisy.path.name} must take the same "
                f"frame planes (colour: {quiet.needs_rgb} and {noisy.needs_rgb})"
            )
        self.quiet, self.noisy = quiet, noisy
        self.config = plane_config or RoadPlaneConfig()
        self.frames = 0
        self.noisy_frames = 0

    @property
    def needs_rgb(self) -> bool:
        return self.quiet.needs_rgb

    def is_noisy(self, depth) -> bool:
        """The frame shows more than ``noise_margin`` times the spec's depth noise."""
        c = self.config
        depth = np.asarray(depth, dtype=np.float32)
        k = noise_coeff_for(depth, valid_depth(depth, c), c.noise_sigma_coeff, c.noise_margin)
        return k != c.noise_sigma_coeff

    def segment(self, depth, K, T_world_cam=None, sections: bool = True, rgb=None):
        noisy = self.is_noisy(depth)
        self.frames += 1
        self.noisy_frames += int(noisy)
        model = self.noisy if noisy else self.quiet
        return model.segment(depth, K, T_world_cam, sections=sections, rgb=rgb)
