"""Road edges from a road mask: cross sections traced along the road, on its surface.

    from uavguide.perception.road.edges import add_edges
    add_edges(seg, K, T_world_cam, trace_step_px=16.0, edge_step_px=6.0, tangent_halfwin=3)

The mask's principal direction (PCA) sets cross-section lines; from the one through the
image centre the road is traced outwards run by run (overlap with the previous section,
so a hairpin's other arm is not taken), then every section is re-cut perpendicular to
the local direction of the traced centre chain. The first and last mask pixels of each
cut give the left and right edges (sub-pixel: where the bilinearly sampled mask crosses
0.5); cuts that reach the image border are dropped, and with ``edge_max_angle_deg`` those
whose edge the mask's boundary meets far from square (a cut that runs into a road's end
edge, or along a ragged one). Edge pixels are back-projected onto
the road surface (not the noisy depth), then moved to the world with ``T_world_cam``.
Continuous pixel (u, v) coordinates put pixel centres at (u + 0.5, v + 0.5).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from uavguide.perception import camera

from .plane import RoadSurface
from .segmentation import REASON_NO_EDGES, RoadSegmentation


def add_edges(
    seg: RoadSegmentation,
    K: np.ndarray,
    T: np.ndarray | None,
    *,
    trace_step_px: float,
    edge_step_px: float,
    tangent_halfwin: int,
    edge_max_angle_deg: float = 0.0,
) -> None:
    """Fill ``seg``'s edges, centre and direction from its mask and surface (in place):
    trace the mask's centre chain, cut it perpendicular, intersect the cuts' ends
    with the road surface, and move them to the world when ``T`` (4, 4) is given. A mask
    that gives no cross section makes ``seg`` not ok (``REASON_NO_EDGES``).

    ``trace_step_px``: spacing of the coarse sections that trace the road; ``edge_step_px``:
    spacing of the final cross sections; ``tangent_halfwin``: centre-chain neighbours
    each side for the local direction; ``edge_max_angle_deg``: a cut is dropped where the
    mask's boundary normal at either edge lies more than this off the cut (0: no test)
    (``RoadPlaneConfig``'s fields of these names)."""
    _add_edges(seg, K, T, trace_step_px, edge_step_px, tangent_halfwin, edge_max_angle_deg)
    if len(seg.center_px) == 0:
        seg.ok, seg.reason = False, REASON_NO_EDGES


EDGE_NORMAL_SIGMA_PX = 1.5  # [px] the mask's blur before its gradient (``mask_gradient``)


def mask_gradient(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d/du, d/dv) (H, W) float32 of a float mask blurred by ``EDGE_NORMAL_SIGMA_PX``:
    it points into the mask, across its boundary."""
    smooth = cv2.GaussianBlur(mask, (0, 0), EDGE_NORMAL_SIGMA_PX)
    return cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(
        smooth, cv2.CV_32F, 0, 1, ksize=3
    )


def _add_edges(seg, K, T, trace_step_px, edge_step_px, tangent_halfwin, max_angle_deg) -> None:
    e1 = _principal_direction(seg.mask)
    if e1 is None:
        return
    seg.direction_px = e1
    chain, longest = _trace(seg.mask, e1, trace_step_px)
    if len(chain) == 0:
        return
    chain = _extend(_resample(chain, edge_step_px), trace_step_px, edge_step_px)
    reach = longest + 2 * trace_step_px  # cuts need not be longer than the runs [px]
    left_px, right_px = _cut_perpendicular(seg.mask, chain, e1, tangent_halfwin, reach,
                                           max_angle_deg)  # fmt: skip
    lc, ok_l = _on_surface(left_px, K, seg.surface)
    rc, ok_r = _on_surface(right_px, K, seg.surface)
    ok = ok_l & ok_r
    left_px, right_px, lc, rc = left_px[ok], right_px[ok], lc[ok], rc[ok]
    seg.edges_px = (left_px, right_px)
    seg.edges_cam = (lc, rc)
    seg.center_px = 0.5 * (left_px + right_px)
    seg.center_cam = 0.5 * (lc + rc)
    if T is None or len(lc) == 0:
        return
    lw, rw = camera.transform_points(T, lc), camera.transform_points(T, rc)
    seg.edges_world = (lw, rw)
    seg.center_world = 0.5 * (lw + rw)
    seg.direction_world = _chain_direction(seg.center_world[:, :2])


def _chain_direction(xy: np.ndarray) -> np.ndarray | None:
    """Unit principal direction of ordered points (M, 2), signed from first to last."""
    if len(xy) < 2:
        return None
    X = xy - xy.mean(0)
    _, vecs = np.linalg.eigh(X.T @ X)
    d = vecs[:, 1]
    return d if (xy[-1] - xy[0]) @ d >= 0 else -d


def _principal_direction(mask: np.ndarray) -> np.ndarray | None:
    """Unit (du, dv) of the mask's major axis (PCA of its pixels), pointing image-up."""
    vv, uu = np.nonzero(mask[::2, ::2])
    if len(uu) < 3:
        return None
    X = np.stack([uu, vv], 1).astype(float)
    X -= X.mean(0)
    _, vecs = np.linalg.eigh(X.T @ X)
    e1 = vecs[:, 1]
    if e1[1] > 0 or (e1[1] == 0 and e1[0] < 0):
        e1 = -e1
    return e1


def _remap(img: np.ndarray, pts: np.ndarray, interpolation: int) -> np.ndarray:
    """img sampled at continuous points (..., 2): pixel centres sit at (u + 0.5, v + 0.5)."""
    mx = np.ascontiguousarray(pts[..., 0] - 0.5, dtype=np.float32)
    my = np.ascontiguousarray(pts[..., 1] - 0.5, dtype=np.float32)
    return cv2.remap(img, mx, my, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _trace(mask: np.ndarray, e1: np.ndarray, step: float) -> tuple[np.ndarray, float]:
    """Coarse centre chain (S, 2) [px] along +e1 of the road through the image centre,
    and the longest run taken [px].

    Sections perpendicular to e1 every ``step`` px; from the one through the centre the
    road is followed outwards, taking in each section the run that overlaps the previous
    one most, so that a second road arm in view (hairpin) is not jumped to.
    """
    h, w = mask.shape
    e2 = np.array([e1[1], -e1[0]])
    o = np.array([w / 2.0, h / 2.0])
    L = int(math.ceil(math.hypot(w, h) / 2.0)) + 1
    ns = int(L / step)
    t = np.arange(-ns, ns + 1) * step  # (S,) along e1 [px]
    r = np.arange(-L, L + 1, dtype=float)  # (R,) along e2 [px]
    pts = o + t[:, None, None] * e1 + r[None, :, None] * e2  # (S, R, 2)
    vals = _remap(mask.view(np.uint8), pts, cv2.INTER_NEAREST)  # (S, R)
    pad = np.zeros((len(t), len(r) + 2), np.int8)
    pad[:, 1:-1] = vals
    d = np.diff(pad, axis=1)
    rows, starts = np.nonzero(d == 1)
    ends = np.nonzero(d == -1)[1] - 1  # same row-major order as the starts
    bounds = np.searchsorted(rows, np.arange(len(t) + 1))

    k0, j0 = ns, L  # section through the centre, index of r = 0
    a, b = starts[bounds[k0] : bounds[k0 + 1]], ends[bounds[k0] : bounds[k0 + 1]]
    if len(a) == 0:
        return np.zeros((0, 2)), 0.0
    gap = np.where((a <= j0) & (j0 <= b), 0, np.minimum(np.abs(a - j0), np.abs(b - j0)))
    first = (int(a[gap.argmin()]), int(b[gap.argmin()]))
    chosen = {k0: first}
    for direction in (1, -1):
        prev, k = first, k0 + direction
        while 0 <= k < len(t):
            a, b = starts[bounds[k] : bounds[k + 1]], ends[bounds[k] : bounds[k + 1]]
            overlap = np.minimum(b, prev[1]) - np.maximum(a, prev[0]) + 1
            if len(a) == 0 or overlap.max() <= 0:
                break
            i = int(overlap.argmax())
            prev = chosen[k] = (int(a[i]), int(b[i]))
            k += direction
    ks = np.array(sorted(chosen))
    mid = np.array([(chosen[k][0] + chosen[k][1]) / 2.0 for k in ks]) - j0
    longest = max(chosen[k][1] - chosen[k][0] + 1 for k in ks)
    return o + t[ks, None] * e1 + mid[:, None] * e2, float(longest)


def _resample(chain: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` px along a polyline (S, 2)."""
    if len(chain) < 2:
        return chain
    seg = np.linalg.norm(np.diff(chain, axis=0), axis=1)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    q = np.arange(0.0, s[-1] + 1e-9, step)
    return np.stack([np.interp(q, s, chain[:, 0]), np.interp(q, s, chain[:, 1])], 1)


def _extend(chain: np.ndarray, length: float, step: float) -> np.ndarray:
    """Chain (S, 2) continued straight by ``length`` px at both ends (points ``step`` apart).

    The coarse trace stops up to one trace step short of where the road leaves the mask
    (a road end, the image border); cuts from the extra points that miss the road are
    dropped later.
    """
    if len(chain) < 2:
        return chain
    k = np.arange(1, int(math.ceil(length / step)) + 1)[:, None] * step
    i = min(3, len(chain) - 1)
    t0 = chain[0] - chain[i]
    t1 = chain[-1] - chain[-1 - i]
    t0, t1 = t0 / max(np.linalg.norm(t0), 1e-9), t1 / max(np.linalg.norm(t1), 1e-9)
    return np.concatenate([chain[0] + k[::-1] * t0, chain, chain[-1] + k * t1])


def _cut_perpendicular(mask, centres, e1, halfwin, reach=None, max_angle_deg: float = 0.0):
    """Cut the mask perpendicular to the local chain direction at each centre (S, 2).

    Along each cut, the mask is sampled bilinearly (1 px steps) outwards both ways; the
    edge is where it crosses 0.5, linearly interpolated (sub-pixel for straight edges).
    Cuts whose edge is outside the image or that miss the road are dropped, and with
    ``max_angle_deg`` > 0 those where the boundary's normal (the gradient of the mask,
    smoothed) at either edge lies more than that off the cut: near a road's end the
    traced chain turns into the end edge and its cuts run across the road's end.
    Returns left, right (M, 2) [px], left as seen facing along the chain.
    """
    h, w = mask.shape
    n = len(centres)
    if n >= 2:
        idx = np.arange(n)
        tan = centres[np.minimum(idx + halfwin, n - 1)] - centres[np.maximum(idx - halfwin, 0)]
    else:
        tan = e1[None, :].copy()
    norm = np.linalg.norm(tan, axis=1)
    tan = np.where(norm[:, None] > 1e-9, tan / np.maximum(norm, 1e-9)[:, None], e1)
    left_n = np.stack([tan[:, 1], -tan[:, 0]], 1)  # (S, 2): image up -> left is -u
    R = int(math.hypot(w, h)) + 2 if reach is None else int(min(reach, math.hypot(w, h))) + 2
    r = np.arange(0, R, dtype=float)
    mf = mask.astype(np.float32)
    grad = None
    if max_angle_deg > 0:
        grad = mask_gradient(mf)
        min_cos = math.cos(math.radians(max_angle_deg))
    rows = np.arange(n)
    out = []
    for sign in (1.0, -1.0):
        pts = centres[:, None, :] + sign * r[None, :, None] * left_n[:, None, :]  # (S, R, 2)
        vals = _remap(mf, pts, cv2.INTER_LINEAR)  # (S, R) in [0, 1]
        road = vals >= 0.5
        j = np.argmin(road, axis=1)  # first sample off the road (0: centre off the road)
        pj = pts[rows, j]
        inside = (pj[:, 0] >= 0) & (pj[:, 0] < w) & (pj[:, 1] >= 0) & (pj[:, 1] < h)
        good = (j > 0) & inside & road[rows, j - 1]
        v0, v1 = vals[rows, j - 1], vals[rows, j]
        frac = np.clip((v0 - 0.5) / np.maximum(v0 - v1, 1e-6), 0.0, 1.0)
        edge = (j - 1) + frac  # [px] from the centre
        at = centres + sign * edge[:, None] * left_n
        if grad is not None:  # the boundary's normal there, against the cut's direction
            g = np.stack([_remap(gk, at[None], cv2.INTER_LINEAR)[0] for gk in grad], -1)
            gn = np.linalg.norm(g, axis=1)
            good &= (gn > 1e-3) & (np.abs((g * left_n).sum(1)) >= min_cos * gn)
        out.append((at, good))
    (left, gl), (right, gr) = out
    good = gl & gr
    return left[good], right[good]


def _on_surface(px: np.ndarray, K: np.ndarray, surface: RoadSurface):
    """Continuous pixels (M, 2) -> camera points (M, 3) on the road surface, valid (M,)."""
    return surface.intersect(camera.pixel_to_camera(px[:, 0], px[:, 1], 1.0, K))
