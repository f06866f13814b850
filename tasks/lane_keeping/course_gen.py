"""Varied Carolo-Cup-style courses from a seed, and the checks every course must pass.

A course is a figure eight of straights and arcs: from the crossing, lobe 1 turns one way by
360 - alpha degrees and comes back through the crossing at `alpha` (60..120 deg) to the first
pass, lobe 2 turns the other way by as much and closes the loop. Each lobe is drawn as a few
corners (hairpins up to 180 deg), corners with a counter-turn glued on (S-bends), net-zero
bumps (chicanes) and lane shifts, with straights between; the two straights through the
crossing (its four arms) are then solved so the lobe closes exactly. The whole course is mirrored,
rotated and shifted at random, so the crossing can sit anywhere and at any heading. Zero to two
zebra crossings go on straights, often right where a curve ends; lane width varies per course.

The building blocks live here too and the shipped figure eight (`track.build_course`) uses them:
`road_from_pieces` (straights and arcs to a polyline), `track_from_road` (lanes, edge lines, dashed
centre line and spawns around a road centre line), `crosswalk`.

`check_course` judges a finished `Track` (closure, radii, one crossing at a legal angle with
straight arms, no overlap or lack of clearance between road parts except at the crossing, zebras
on straight road); `generate_course` redraws (next sub-seed) until it passes, so an invalid course
is never written.

    python -m mjxlab.tasks.lane_keeping.track --kind varied --seed 3 --out course.json
    python -m mjxlab.tasks.lane_keeping.track --gallery 16 --out gallery.png
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mjxlab_deploy.lanesim.track import Spawn, Track, heading_deg, intersection_heading, rect_corners, rect_frame, resample_closed

# Carolo-Cup rules (Regelwerk, "Fahrbahn"): curves have an inner radius of at least 1000 mm, on
# lanes of about 400 mm. "Inner radius" is read here as the radius of the road's inner edge, so
# the road centre line bends no tighter than 1000 mm + one lane width.
MIN_INNER_RADIUS_MM = 1000.0
LANE_WIDTH_RANGE_MM = (350.0, 450.0)  # varied around the rule's ~400 mm
CROSSING_ANGLE_RANGE_DEG = (60.0, 120.0)
LINE_WIDTH_MM = 20.0
ZEBRA_LENGTH_MM = 400.0  # along the road, as crosswalk() draws it
APPROACH_MARGIN_MM = 100.0
MAX_ATTEMPTS = 500

Piece = tuple  # ("S", length_mm) or ("A", radius_mm, signed_degrees), as road_from_pieces reads them


@dataclass(frozen=True)
class CourseRules:
    """The limits a course is checked against (defaults: the Carolo-Cup numbers above)."""

    min_inner_radius: float = MIN_INNER_RADIUS_MM
    crossing_angle: tuple[float, float] = CROSSING_ANGLE_RANGE_DEG
    approach_margin: float = APPROACH_MARGIN_MM
    clearance_lanes: float = 1.0  # free floor between non-adjacent road parts, in lane widths
    max_lap_mm: float | None = None  # e.g. what an evaluation episode can drive (see the module's notes)


@dataclass
class Course:
    track: Track
    seed: int
    attempt: int  # sub-seed that gave the first valid draw
    features: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- roads from pieces


def road_from_pieces(pieces, spacing: float = 20.0) -> np.ndarray:
    """Points along straights ("S", length) and arcs ("A", radius, signed degrees) from the origin, heading east."""
    x, y, th = 0.0, 0.0, 0.0
    pts = [(x, y)]
    for piece in pieces:
        if piece[0] == "S":
            n = max(1, int(math.ceil(piece[1] / spacing)))
            for _ in range(n):
                x += math.cos(th) * piece[1] / n
                y += math.sin(th) * piece[1] / n
                pts.append((x, y))
        else:
            _, radius, degrees = piece
            sweep = math.radians(degrees)
            n = max(2, int(math.ceil(abs(sweep) * radius / spacing)))
            turn = 1.0 if sweep > 0 else -1.0
            cx, cy = x - turn * radius * math.sin(th), y + turn * radius * math.cos(th)
            start = th - turn * math.pi / 2
            for k in range(1, n + 1):
                a = start + sweep * k / n
                pts.append((cx + radius * math.cos(a), cy + radius * math.sin(a)))
            th += sweep
            x, y = pts[-1]
    return np.asarray(pts[:-1])  # the last point closes onto the first


def offset_closed(points: np.ndarray, distance: float) -> np.ndarray:
    """Offset a closed polyline to its left by `distance` (negative: right)."""
    nxt = np.roll(points, -1, axis=0)
    prv = np.roll(points, 1, axis=0)
    tangent = nxt - prv
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    return points + normal * distance


def crosswalk(center, heading_deg: float, lane_width: float) -> dict:
    """A zebra crossing across both lanes, stripes along the road (the shipped tracks' style)."""
    return {"center": center, "heading_deg": heading_deg, "length": 400.0, "width": 2 * lane_width, "stripe": 50.0, "gap": 50.0}


def track_from_road(road: np.ndarray, name: str, lane_width: float, line_width: float, intersections: list[dict],
                    crosswalks: list[dict], dash: float = 200.0, gap: float = 200.0, box_length: float = 250.0,
                    spawns_per_lane: int = 6) -> Track:
    """Lanes, edge lines, dashed centre line and spawns around a closed road centre line.

    `outer` is the right-hand lane of the road's direction, `inner` the other lane driven the
    other way.
    """
    half_lane = lane_width / 2
    track = Track(
        name=name,
        lane_width=lane_width,
        line_width=line_width,
        road=road,
        lanes={"outer": offset_closed(road, -half_lane), "inner": offset_closed(road, half_lane)[::-1].copy()},
        edge_lines=[offset_closed(road, lane_width), offset_closed(road, -lane_width)],
        center_lines=[{"points": road, "dash": dash, "gap": gap}],
        intersections=intersections,
        crosswalks=crosswalks,
        box_length=box_length,
    )
    track.spawns = make_spawns(track, spawns_per_lane)
    return track


def make_spawns(track: Track, per_lane: int) -> list[Spawn]:
    """Spawns spread evenly along each lane, at box centres, heading along the lane."""
    spawns = []
    for lane in track.lane_names:
        boxes = track.boxes(lane)
        for k in range(per_lane):
            box = int(round(k * len(boxes) / per_lane)) % len(boxes)
            quad = boxes.corners[box]
            back, front = quad[[0, 3]].mean(axis=0), quad[[1, 2]].mean(axis=0)
            centre = quad.mean(axis=0)
            spawns.append(Spawn(float(centre[0]), float(centre[1]), round(heading_deg(front - back), 2), box, lane))
    return spawns


# ----------------------------------------------------------------------------- geometry helpers


def min_centre_radius(lane_width: float, rules: CourseRules = CourseRules()) -> float:
    return rules.min_inner_radius + lane_width


def road_clearance(lane_width: float, line_width: float, rules: CourseRules = CourseRules()) -> float:
    """Least centre-to-centre distance of two road parts: two half roads with their edge lines,
    and the free floor between them."""
    return 2 * lane_width + line_width + rules.clearance_lanes * lane_width


def crossing_size(lane_width: float, line_width: float, angle_deg: float) -> list[float]:
    """[along, across] the first pass: the area both roads (plus a margin) share at `angle_deg`.

    At 90 deg it is the shipped tracks' square of 2 (lane_width + 3 line_width)."""
    across = 2 * (lane_width + 3 * line_width)
    a = math.radians(angle_deg)
    return [round(across / math.sin(a) + across * abs(math.cos(a)) / math.sin(a), 2), across]


def approach_length(lane_width: float, line_width: float, angle_deg: float, rules: CourseRules = CourseRules()) -> float:
    """How far from the crossing centre every arm must run straight: out of the crossing (its
    longer half-side) by one lane width plus a margin."""
    return crossing_size(lane_width, line_width, angle_deg)[0] / 2 + lane_width + rules.approach_margin


def crossing_reach(lane_width: float, line_width: float, angle_deg: float, rules: CourseRules = CourseRules()) -> float:
    """Radius about the crossing centre inside which its two roads may come closer than the road
    clearance: two straight roads at `angle_deg` draw that far apart only this far out."""
    return road_clearance(lane_width, line_width, rules) / math.sin(math.radians(angle_deg)) + rules.approach_margin


def _unit(deg: float) -> np.ndarray:
    return np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])


def pieces_displacement(pieces: list[Piece], heading_deg: float) -> tuple[np.ndarray, float]:
    """Exact end point (from the origin) and end heading of `pieces` driven from `heading_deg`."""
    pos, th = np.zeros(2), heading_deg
    for piece in pieces:
        if piece[0] == "S":
            pos = pos + piece[1] * _unit(th)
        else:
            _, radius, sweep = piece
            turn = math.copysign(1.0, sweep)
            a0, a1 = math.radians(th), math.radians(th + sweep)
            pos = pos + turn * radius * np.array([math.sin(a1) - math.sin(a0), math.cos(a0) - math.cos(a1)])
            th += sweep
    return pos, th


def close_lobe(pieces: list[Piece], heading_out: float, heading_in: float) -> tuple[float, float]:
    """Lengths of the straight out of the crossing (at heading_out) and the straight back into it
    (at heading_in) that bring `pieces` back to where they started."""
    disp, _ = pieces_displacement(pieces, heading_out)
    basis = np.stack([_unit(heading_out), _unit(heading_in)], axis=1)
    out_len, in_len = np.linalg.solve(basis, -disp)
    return float(out_len), float(in_len)


def eight_road(lobe1: list[Piece], lobe2: list[Piece], angle_deg: float, spacing: float = 20.0):
    """The road centre line of a figure eight crossing itself at `angle_deg` at the origin,
    first pass heading east; and the four arm lengths (out 1, in 1, out 2, in 2).

    lobe1 must turn by +-(360 - angle) degrees and lobe2 by the opposite amount."""
    turn1 = sum(p[2] for p in lobe1 if p[0] == "A")
    turn2 = sum(p[2] for p in lobe2 if p[0] == "A")
    if not (math.isclose(abs(turn1), 360.0 - angle_deg, abs_tol=1e-6) and math.isclose(turn1, -turn2, abs_tol=1e-6)):
        raise ValueError(f"lobes turn {turn1:.1f} and {turn2:.1f} deg; a figure eight at {angle_deg} deg needs +-{360 - angle_deg}")
    second = turn1  # heading of the second pass
    out1, in1 = close_lobe(lobe1, 0.0, second)
    out2, in2 = close_lobe(lobe2, second, second + turn2)
    arms = (out1, in1, out2, in2)
    if min(arms) <= 0:
        raise ValueError(f"the lobes cannot close with straight arms (arm lengths {np.round(arms, 1).tolist()})")
    pieces = [("S", out1), *lobe1, ("S", in1), ("S", out2), *lobe2, ("S", in2)]
    return road_from_pieces(pieces, spacing), arms


def _place(points: np.ndarray, rotation_deg: float, mirror: bool, offset: np.ndarray) -> np.ndarray:
    pts = points * np.array([1.0, -1.0]) if mirror else points
    c, s = math.cos(math.radians(rotation_deg)), math.sin(math.radians(rotation_deg))
    return pts @ np.array([[c, s], [-s, c]]) + offset


def build_eight(lobe1: list[Piece], lobe2: list[Piece], angle_deg: float, lane_width: float = 400.0,
                line_width: float = LINE_WIDTH_MM, rotation_deg: float = 0.0, mirror: bool = False,
                offset=(0.0, 0.0), zebras: list[tuple[float, float, float]] = (), name: str = "course") -> Track:
    """A figure-eight Track; `zebras` are (x, y, heading_deg) in the unplaced frame (crossing at
    the origin, first pass east) and move with the course."""
    road, _ = eight_road(lobe1, lobe2, angle_deg)
    offset = np.asarray(offset, dtype=np.float64)
    heading = lambda h: ((-h if mirror else h) + rotation_deg) % 360.0  # noqa: E731
    centre = _place(np.zeros((1, 2)), rotation_deg, mirror, offset)[0]
    inter = {"center": centre.tolist(), "size": crossing_size(lane_width, line_width, angle_deg), "heading_deg": heading(0.0)}
    walks = [crosswalk(_place(np.array([[x, y]]), rotation_deg, mirror, offset)[0].tolist(), heading(h), lane_width)
             for x, y, h in zebras]
    return track_from_road(_place(road, rotation_deg, mirror, offset), name, lane_width, line_width, [inter], walks)


# ----------------------------------------------------------------------------- the checks


def _turn_curvature(points: np.ndarray) -> np.ndarray:
    """Turning angle per unit length at every vertex of a closed polyline (1/mm)."""
    seg = np.roll(points, -1, axis=0) - points
    length = np.hypot(seg[:, 0], seg[:, 1])
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.abs(np.angle(np.exp(1j * (heading - np.roll(heading, 1)))))
    return turn / np.maximum((length + np.roll(length, 1)) / 2, 1e-9)


def _passes(dense: np.ndarray, inter: dict) -> list[np.ndarray]:
    """Runs of road samples (cyclic index arrays) inside the intersection rectangle."""
    inside = _in_inter(dense, inter)
    n = len(inside)
    if inside.all() or not inside.any():
        return [np.arange(n)] if inside.all() else []
    start = int(np.argmin(inside))  # an outside sample, so no run wraps past the scan's start
    runs, current = [], []
    for k in (np.arange(n) + start) % n:
        if inside[k]:
            current.append(k)
        elif current:
            runs.append(np.asarray(current))
            current = []
    if current:
        runs.append(np.asarray(current))
    return runs


def _in_inter(points: np.ndarray, inter: dict) -> np.ndarray:
    u, v = rect_frame(points[:, 0], points[:, 1], inter["center"], intersection_heading(inter))
    return (np.abs(u) <= inter["size"][0] / 2) & (np.abs(v) <= inter["size"][1] / 2)


def _straight_reach(dense: np.ndarray, tangent: np.ndarray, k: int, step: float, tol: float) -> tuple[float, float]:
    """How far the road stays on the line through sample k, backwards and forwards (mm)."""
    n = len(dense)
    normal = np.array([-tangent[k, 1], tangent[k, 0]])
    reach = []
    for direction in (-1, 1):
        idx = (k + direction * np.arange(1, n // 2)) % n
        off = np.abs((dense[idx] - dense[k]) @ normal)
        bent = np.nonzero(off > tol)[0]
        reach.append((bent[0] if len(bent) else len(idx)) * step)
    return reach[0], reach[1]


def check_course(track: Track, rules: CourseRules = CourseRules(), spacing: float = 25.0) -> list[str]:
    """Every way `track` breaks the course rules, as sentences; an empty list is a valid course."""
    problems: list[str] = []
    road = track.road
    lane_width, line_width = track.lane_width, track.line_width

    # closure: the polyline's closing segment is no longer than its others
    seg = np.hypot(*np.diff(np.vstack([road, road[:1]]), axis=0).T)
    if seg[-1] > 2.0 * np.median(seg[:-1]) + 1.0:
        problems.append(f"road is not closed: its end is {seg[-1]:.0f} mm from its start")

    r_min = min_centre_radius(lane_width, rules)
    curvature = _turn_curvature(road)
    worst = int(np.argmax(curvature))
    if curvature[worst] > 1.02 / r_min:
        problems.append(f"radius {1 / curvature[worst]:.0f} mm at {np.round(road[worst]).tolist()} is below the minimum "
                        f"{r_min:.0f} mm (inner radius {rules.min_inner_radius:.0f} mm + lane width)")

    dense, tangent = resample_closed(road, spacing)
    total = float(np.sum(seg))
    step = total / len(dense)
    if rules.max_lap_mm is not None and total > rules.max_lap_mm:
        problems.append(f"lap of {total / 1000:.1f} m is longer than {rules.max_lap_mm / 1000:.1f} m")
    near_crossing = np.zeros(len(dense), dtype=bool)
    if len(track.intersections) != 1:
        problems.append(f"a course has exactly one crossing, this one has {len(track.intersections)}")
    else:
        inter = track.intersections[0]
        passes = _passes(dense, inter)
        if len(passes) != 2:
            problems.append(f"the road passes the crossing {len(passes)} times; a four-way crossing is passed twice")
        else:
            centre = np.asarray(inter["center"], dtype=np.float64)
            ks = [int(run[np.argmin(np.hypot(*(dense[run] - centre).T))]) for run in passes]
            if max(float(np.hypot(*(dense[k] - centre))) for k in ks) > spacing:
                problems.append("the road does not run through the crossing's centre on both passes")
            angle = math.degrees(math.acos(np.clip(tangent[ks[0]] @ tangent[ks[1]], -1.0, 1.0)))
            lo, hi = rules.crossing_angle
            if not lo <= angle <= hi:
                problems.append(f"crossing angle {angle:.1f} deg is outside [{lo:.0f}, {hi:.0f}]")
            angle = min(max(angle, 5.0), 175.0)
            need = approach_length(lane_width, line_width, angle, rules)
            for p, k in enumerate(ks):
                back, ahead = _straight_reach(dense, tangent, k, step, tol=1.0)
                if min(back, ahead) < need - 2 * step:
                    problems.append(f"pass {p + 1} through the crossing is straight for only {min(back, ahead):.0f} mm "
                                    f"on one arm; every arm needs {need:.0f} mm from the centre")
            near_crossing = np.hypot(*(dense - centre).T) < crossing_reach(lane_width, line_width, angle, rules)

    # no overlap and enough clearance between parts of the road that are not neighbours along it
    clearance = road_clearance(lane_width, line_width, rules)
    # on a curve no tighter than r_min, points this far apart along it are at least `clearance` apart
    neighbours = 2 * r_min * math.asin(clearance / (2 * r_min)) if clearance < 2 * r_min else math.pi * r_min
    s = np.arange(len(dense)) * step
    ds = np.abs(s[:, None] - s[None, :])
    apart_along = np.minimum(ds, total - ds) > neighbours + 2 * step
    dist = np.hypot(dense[:, None, 0] - dense[None, :, 0], dense[:, None, 1] - dense[None, :, 1])
    too_close = apart_along & (dist < clearance) & ~(near_crossing[:, None] & near_crossing[None, :])
    if too_close.any():
        i, j = np.unravel_index(np.argmin(np.where(too_close, dist, np.inf)), dist.shape)
        kind = "overlaps itself" if dist[i, j] < 2 * lane_width + line_width else "lacks clearance"
        problems.append(f"road {kind} away from the crossing: {dist[i, j]:.0f} mm between {np.round(dense[i]).tolist()} "
                        f"and {np.round(dense[j]).tolist()} (needs {clearance:.0f} mm centre to centre)")

    for z, cw in enumerate(track.crosswalks):
        c = np.asarray(cw["center"], dtype=np.float64)
        k = int(np.argmin(np.hypot(*(dense - c).T)))
        if np.hypot(*(dense[k] - c)) > spacing:
            problems.append(f"zebra {z} is not on the road")
            continue
        if abs(math.sin(math.radians(cw["heading_deg"]) - math.atan2(tangent[k, 1], tangent[k, 0]))) > math.sin(math.radians(2)):
            problems.append(f"zebra {z} does not run along the road")
        back, ahead = _straight_reach(dense, tangent, k, step, tol=1.0)
        if min(back, ahead) < cw["length"] / 2 - 2 * step:
            problems.append(f"zebra {z} is not on a straight")
        for inter in track.intersections:
            if _in_inter(rect_corners(c, [cw["length"], cw["width"]], cw["heading_deg"]), inter).any() or \
                    _in_inter(c[None], {**inter, "size": np.asarray(inter["size"]) + cw["length"] + 2 * track.box_length}).any():
                problems.append(f"zebra {z} is at the crossing")
    return problems


# ----------------------------------------------------------------------------- the generator


def _radius(rng, r_min: float) -> float:
    return r_min + 10.0 * round(min(rng.exponential(350.0), 1500.0) / 10.0)


def _straight(rng, short: bool = False) -> list[Piece]:
    if rng.random() < (0.5 if short else 0.25):
        return []
    return [("S", float(round(rng.uniform(100.0, 500.0) if short else rng.uniform(300.0, 1500.0))))]


def draw_lobe(rng, turn_deg: float, r_min: float) -> list[Piece]:
    """Corners summing to `turn_deg` (signed), with S-bends, chicanes and lane shifts among them."""
    sign = math.copysign(1.0, turn_deg)
    n_corners = int(rng.integers(2, 5))
    for _ in range(100):
        angles = rng.dirichlet(np.full(n_corners, 2.0)) * abs(turn_deg)
        if angles.max() <= 180.0 and angles.min() >= 30.0:
            break
    else:
        angles = np.full(n_corners, abs(turn_deg) / n_corners)
    features: list[list[float]] = []
    for a in angles:
        counter = rng.uniform(25.0, 70.0)
        if rng.random() < 0.3 and a + counter <= 180.0:  # S-bend: a counter-turn glued to the corner
            pair = [-sign * counter, sign * (a + counter)]
            features.append(pair if rng.random() < 0.5 else pair[::-1])
        else:
            features.append([sign * a])
    for _ in range(int(rng.choice([0, 0, 1, 1, 2]))):
        a, side = rng.uniform(20.0, 50.0), rng.choice([-1.0, 1.0])
        features.insert(int(rng.integers(0, len(features) + 1)),
                        [side * a, -2 * side * a, side * a] if rng.random() < 0.6 else [side * a, -side * a])  # chicane / lane shift
    pieces: list[Piece] = []
    for f, arcs in enumerate(features):
        if f:
            pieces += _straight(rng)
        for i, sweep in enumerate(arcs):
            if i:
                pieces += _straight(rng, short=True)
            pieces.append(("A", _radius(rng, r_min), float(sweep)))
    return pieces


def _draw_closing_lobe(rng, turn_deg: float, heading_out: float, r_min: float, need: float, tries: int = 200):
    for _ in range(tries):
        lobe = draw_lobe(rng, turn_deg, r_min)
        arms = close_lobe(lobe, heading_out, heading_out + turn_deg)
        if min(arms) >= need and max(arms) <= need + 2500.0:
            return lobe
    return None


def _zebra_spots(rng, pieces: list[Piece], arms: set[int], count: int) -> list[tuple[float, float, float]]:
    """(x, y, heading_deg) of up to `count` zebras on distinct straights of the lobes (not the
    crossing's arms), half of them right where a curve ends."""
    candidates, pos, th = [], np.zeros(2), 0.0
    for i, piece in enumerate(pieces):
        if piece[0] == "S" and i not in arms and piece[1] >= ZEBRA_LENGTH_MM + 100.0:
            candidates.append((i, pos.copy(), th))
        pos_step, th = pieces_displacement([piece], th)
        pos = pos + pos_step
    spots = []
    for c in sorted(rng.permutation(len(candidates))[:count]):
        i, start, heading = candidates[c]
        lo, hi = ZEBRA_LENGTH_MM / 2 + 50.0, pieces[i][1] - ZEBRA_LENGTH_MM / 2 - 50.0
        at = lo if rng.random() < 0.5 else rng.uniform(lo, hi)
        x, y = start + at * _unit(heading)
        spots.append((float(x), float(y), heading % 360.0))
    return spots


def _draw(rng, rules: CourseRules, name: str) -> tuple[Track, dict]:
    lane_width = 5.0 * round(rng.uniform(*LANE_WIDTH_RANGE_MM) / 5.0)
    angle = float(round(rng.uniform(*rules.crossing_angle), 1))
    r_min = min_centre_radius(lane_width, rules)
    need = approach_length(lane_width, LINE_WIDTH_MM, angle, rules)
    lobe1 = _draw_closing_lobe(rng, 360.0 - angle, 0.0, r_min, need)
    lobe2 = _draw_closing_lobe(rng, angle - 360.0, 360.0 - angle, r_min, need) if lobe1 else None
    if lobe2 is None:
        raise ValueError("no lobe closes with straight arms")
    out1, in1 = close_lobe(lobe1, 0.0, 360.0 - angle)
    out2, in2 = close_lobe(lobe2, 360.0 - angle, 0.0)
    pieces = [("S", out1), *lobe1, ("S", in1), ("S", out2), *lobe2, ("S", in2)]
    arms = {0, len(lobe1) + 1, len(lobe1) + 2, len(pieces) - 1}
    zebras = _zebra_spots(rng, pieces, arms, int(rng.integers(0, 3)))
    mirror, rotation = bool(rng.random() < 0.5), float(round(rng.uniform(0.0, 360.0), 1))
    road, _ = eight_road(lobe1, lobe2, angle)
    shift = -_place(road, rotation, mirror, np.zeros(2)).min(axis=0)  # road's lower-left at the origin
    track = build_eight(lobe1, lobe2, angle, lane_width, rotation_deg=rotation, mirror=mirror, offset=shift,
                        zebras=zebras, name=name)
    arcs = [p for p in pieces if p[0] == "A"]
    features = {
        "corners": len(arcs),
        "hairpins": sum(abs(p[2]) >= 150.0 for p in arcs),
        "min_inner_radius": min(p[1] for p in arcs) - lane_width,
        "crossing_angle": angle,
        "zebras": len(zebras),
        "lane_width": lane_width,
        "length_m": round(float(np.sum(np.hypot(*np.diff(np.vstack([road, road[:1]]), axis=0).T))) / 1000.0, 2),
    }
    return track, features


def generate_course(seed: int, name: str | None = None, rules: CourseRules = CourseRules()) -> Course:
    """The first draw from sub-seeds (seed, 0), (seed, 1), ... that passes `check_course`."""
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([seed, attempt])
        try:
            track, features = _draw(rng, rules, name or f"course_{seed}")
        except ValueError:
            continue
        if not check_course(track, rules):
            return Course(track, seed, attempt, features)
    raise RuntimeError(f"no valid course in {MAX_ATTEMPTS} draws for seed {seed}")


def draw_gallery(seeds, path: str | Path, columns: int = 4, rules: CourseRules = CourseRules()) -> None:
    """Courses side by side, each titled with its seed and features."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = list(seeds)
    rows = math.ceil(len(seeds) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4 * columns, 4 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for ax, seed in zip(axes.ravel(), seeds):
        course = generate_course(seed, rules=rules)
        t, f = course.track, course.features
        for line in t.edge_lines:
            ax.plot(*np.vstack([line, line[:1]]).T, color="black", lw=0.7)
        ax.plot(*np.vstack([t.road, t.road[:1]]).T, color="0.6", lw=0.5, ls=(0, (2, 2)))
        for inter in t.intersections:
            box = rect_corners(inter["center"], inter["size"], intersection_heading(inter))
            ax.fill(*box.T, color="tab:red", alpha=0.35, lw=0)
        for cw in t.crosswalks:
            ax.fill(*rect_corners(cw["center"], [cw["length"], cw["width"]], cw["heading_deg"]).T, color="tab:blue", lw=0)
        ax.set_aspect("equal")
        ax.set_title(f"seed {seed}: {f['corners']} corners, r_in>={f['min_inner_radius']:.0f} mm\n"
                     f"crossing {f['crossing_angle']:.0f} deg, {f['zebras']} zebra(s), lane {f['lane_width']:.0f} mm, "
                     f"{f['length_m']:.1f} m", fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


__all__ = ["Course", "CourseRules", "crosswalk", "make_spawns", "road_from_pieces", "track_from_road", "MIN_INNER_RADIUS_MM", "LANE_WIDTH_RANGE_MM", "approach_length", "build_eight",
           "check_course", "close_lobe", "crossing_size", "draw_gallery", "draw_lobe", "eight_road", "generate_course",
           "min_centre_radius", "road_clearance"]
