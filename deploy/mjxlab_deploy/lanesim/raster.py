"""The floor as a texture: road surface and white markings, anti-aliased, with a mip pyramid.

Each texel holds the floor's brightness averaged over its area (coverage of every line computed
from its distance, with a one-texel linear ramp), and each mip level is the 2x2 box average of the
one below. The camera samples the level that matches a pixel's footprint on the floor, so far,
foreshortened stripes average out instead of shimmering.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .track import Track, intersection_heading, rect_frame, resample_closed

ROAD = 0.12  # dark road surface
FLOOR = 0.38  # the hall floor around the course
LINE = 0.92  # white paint


@dataclass(frozen=True)
class FloorTexture:
    levels: tuple[np.ndarray, ...]  # level 0 first, each [H_l, W_l] float32
    origin: tuple[float, float]  # world mm of texel (0, 0)'s corner
    texel: float  # mm per texel at level 0
    background: float = FLOOR

    def flat(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All levels in one array plus each level's offset and (height, width), for flat gathers."""
        sizes = np.array([lv.shape for lv in self.levels], dtype=np.int32)
        offsets = np.concatenate([[0], np.cumsum(sizes[:, 0] * sizes[:, 1])[:-1]]).astype(np.int32)
        data = np.concatenate([lv.reshape(-1) for lv in self.levels]).astype(np.float32)
        return data, offsets, sizes


def _segments_distance(shape, origin, texel, points: np.ndarray, reach: float, closed: bool, want_arclength: bool = False):
    """Per-texel distance to a polyline (inf beyond `reach`) and the arc length at the closest point."""
    h, w = shape
    dist = np.full(shape, np.inf, dtype=np.float64)
    arc = np.zeros(shape, dtype=np.float64)
    pts = np.vstack([points, points[:1]]) if closed else points
    cum = 0.0
    for a, b in zip(pts[:-1], pts[1:]):
        seg = b - a
        length = float(np.hypot(*seg))
        if length < 1e-9:
            continue
        lo = np.minimum(a, b) - reach
        hi = np.maximum(a, b) + reach
        i0 = max(0, int((lo[1] - origin[1]) / texel))
        i1 = min(h, int((hi[1] - origin[1]) / texel) + 2)
        j0 = max(0, int((lo[0] - origin[0]) / texel))
        j1 = min(w, int((hi[0] - origin[0]) / texel) + 2)
        if i0 >= i1 or j0 >= j1:
            cum += length
            continue
        ys = origin[1] + (np.arange(i0, i1) + 0.5) * texel
        xs = origin[0] + (np.arange(j0, j1) + 0.5) * texel
        px, py = np.meshgrid(xs, ys)
        t = np.clip(((px - a[0]) * seg[0] + (py - a[1]) * seg[1]) / length**2, 0.0, 1.0)
        d = np.hypot(px - (a[0] + t * seg[0]), py - (a[1] + t * seg[1]))
        window = dist[i0:i1, j0:j1]
        closer = d < window
        window[closer] = d[closer]
        if want_arclength:
            arc[i0:i1, j0:j1][closer] = (cum + t * length)[closer]
        cum += length
    return dist, arc


def _coverage(dist: np.ndarray, half_width: float, texel: float) -> np.ndarray:
    """Fraction of a texel covered by a band of `half_width` around the line (linear ramp)."""
    return np.clip((half_width - dist) / texel + 0.5, 0.0, 1.0)


def _texel_centres(shape, origin, texel):
    h, w = shape
    ys = origin[1] + (np.arange(h) + 0.5) * texel
    xs = origin[0] + (np.arange(w) + 0.5) * texel
    return np.meshgrid(xs, ys)


def rasterize(track: Track, texel: float = 5.0, num_levels: int = 6) -> FloorTexture:
    """Paint the track into a texture of `texel` mm and build its mip pyramid."""
    x0, y0, x1, y1 = track.bounds(margin=600.0)
    size = 2 ** (num_levels - 1)  # level sizes stay integral
    w = int(np.ceil((x1 - x0) / texel / size) * size)
    h = int(np.ceil((y1 - y0) / texel / size) * size)
    origin = (x0, y0)
    shape = (h, w)
    half_road = track.lane_width  # two lanes, each lane_width wide
    line_half = track.line_width / 2

    road_dist, _ = _segments_distance(shape, origin, texel, track.road, half_road + 2 * texel, closed=True)
    img = FLOOR + (ROAD - FLOOR) * _coverage(road_dist, half_road + line_half, texel)

    px, py = _texel_centres(shape, origin, texel)
    unmarked = np.zeros(shape, dtype=bool)
    for inter in track.intersections:
        u, v = rect_frame(px, py, inter["center"], intersection_heading(inter))
        unmarked |= (np.abs(u) < inter["size"][0] / 2) & (np.abs(v) < inter["size"][1] / 2)
    crosswalk_mask = np.zeros(shape, dtype=bool)
    for cw in track.crosswalks:
        u, v = rect_frame(px, py, cw["center"], cw["heading_deg"])
        crosswalk_mask |= (np.abs(u) < cw["length"] / 2) & (np.abs(v) < cw["width"] / 2)

    paint = np.zeros(shape, dtype=np.float64)
    for line in track.edge_lines:
        d, _ = _segments_distance(shape, origin, texel, line, line_half + 2 * texel, closed=True)
        paint = np.maximum(paint, _coverage(d, line_half, texel))
    for centre in track.center_lines:
        pts = centre["points"]
        d, arc = _segments_distance(shape, origin, texel, pts, line_half + 2 * texel, closed=True, want_arclength=True)
        period = centre["dash"] + centre["gap"]
        phase = np.mod(arc, period)
        dash = _coverage(np.abs(phase - centre["dash"] / 2), centre["dash"] / 2, texel)
        dash = np.where(crosswalk_mask, 0.0, dash)
        paint = np.maximum(paint, _coverage(d, line_half, texel) * dash)
    for cw in track.crosswalks:
        u, v = rect_frame(px, py, cw["center"], cw["heading_deg"])
        period = cw["stripe"] + cw["gap"]
        across = np.mod(v + cw["width"] / 2, period)
        stripe = _coverage(np.abs(across - cw["stripe"] / 2), cw["stripe"] / 2, texel)
        inside = _coverage(np.abs(u), cw["length"] / 2, texel) * _coverage(np.abs(v), cw["width"] / 2 - cw["gap"] / 2, texel)
        paint = np.maximum(paint, stripe * inside)
    paint = np.where(unmarked, 0.0, paint)
    img = img + (LINE - img) * paint

    levels = [img.astype(np.float32)]
    for _ in range(num_levels - 1):
        prev = levels[-1]
        levels.append(prev.reshape(prev.shape[0] // 2, 2, prev.shape[1] // 2, 2).mean(axis=(1, 3)).astype(np.float32))
    return FloorTexture(levels=tuple(levels), origin=origin, texel=texel)


__all__ = ["FloorTexture", "rasterize", "resample_closed", "ROAD", "FLOOR", "LINE"]
