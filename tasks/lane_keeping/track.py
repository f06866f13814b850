"""Procedural Carolo-Cup-style courses: a figure eight of two rounded rectangles.

The road crosses itself at a four-way intersection (unmarked inside), has straights, corners of
several radii and a pedestrian crossing, and carries two lanes driven in opposite directions:
`outer` (right-hand lane of the road's direction) and `inner` (the other lane, driven the other
way). Edge lines are solid, the centre line is dashed. The file format, box generation and the
seed's boxes.csv live in `mjxlab_deploy.lanesim.track` so the robot-side simulator reads them too.

    python -m mjxlab.tasks.lane_keeping.track --seed 3 --out my_track.json
    python -m mjxlab.tasks.lane_keeping.track --kind varied --seed 3 --out course.json   # course_gen.py
    python -m mjxlab.tasks.lane_keeping.track --gallery 16 --out gallery.png
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mjxlab_deploy.lanesim.track import Track, resample_closed, write_boxes_csv

from . import course_gen
from .course_gen import crosswalk, make_spawns, road_from_pieces, track_from_road

TRACKS_DIR = Path(__file__).parent / "tracks"
DEFAULT_TRACK = TRACKS_DIR / "carolo_default.json"


@dataclass(frozen=True)
class CourseParams:
    """Lobe 1 spans [0, w1] x [0, h1] with left corners r1..r3; lobe 2 spans [-w2, 0] x [-h2, 0]."""

    w1: float = 2000.0
    h1: float = 1800.0
    r1: float = 600.0
    r2: float = 500.0
    r3: float = 750.0
    w2: float = 1800.0
    h2: float = 2000.0
    r4: float = 550.0
    r5: float = 850.0
    r6: float = 500.0
    crosswalk_fraction: float = 0.5  # position along lobe 1's far straight
    lane_width: float = 400.0
    line_width: float = 20.0
    dash: float = 200.0
    gap: float = 200.0
    box_length: float = 250.0
    spawns_per_lane: int = 6


def build_course(p: CourseParams, name: str = "carolo") -> Track:
    s = [p.w1 - p.r1, p.h1 - p.r1 - p.r2, p.w1 - p.r2 - p.r3, p.h1 - p.r3, p.h2 - p.r4, p.w2 - p.r4 - p.r5, p.h2 - p.r5 - p.r6, p.w2 - p.r6]
    half_cross = p.lane_width + 3 * p.line_width
    if min(s[0], s[3], s[4], s[7]) < half_cross + p.box_length:
        raise ValueError("straights next to the intersection are too short for the corner radii")
    if min(s) <= 0 or min(p.r1, p.r2, p.r3, p.r4, p.r5, p.r6) < p.lane_width + 100:
        raise ValueError("corner radii must leave every lane a positive radius and every straight a positive length")
    road = road_from_pieces(
        [("S", s[0]), ("A", p.r1, 90), ("S", s[1]), ("A", p.r2, 90), ("S", s[2]), ("A", p.r3, 90), ("S", s[3]),
         ("S", s[4]), ("A", p.r4, -90), ("S", s[5]), ("A", p.r5, -90), ("S", s[6]), ("A", p.r6, -90), ("S", s[7])]
    )
    crosswalk_y = p.r1 + s[1] * p.crosswalk_fraction
    return track_from_road(
        road, name, p.lane_width, p.line_width,
        intersections=[{"center": [0.0, 0.0], "size": [2 * half_cross, 2 * half_cross]}],
        crosswalks=[crosswalk([p.w1, crosswalk_y], 90.0, p.lane_width)],
        dash=p.dash, gap=p.gap, box_length=p.box_length, spawns_per_lane=p.spawns_per_lane,
    )


def random_params(seed: int) -> CourseParams:
    """A different, valid course for every seed (sizes and radii drawn, then checked)."""
    rng = np.random.default_rng(seed)
    for _ in range(1000):
        w1, h1, w2, h2 = rng.uniform(1600, 2300, size=4)
        radii = rng.uniform(520, 950, size=6)
        params = CourseParams(w1, h1, *radii[:3], w2, h2, *radii[3:], crosswalk_fraction=float(rng.uniform(0.35, 0.65)))
        try:
            build_course(params)
        except ValueError:
            continue
        return params
    raise RuntimeError("no valid course found")


def write_track(track: Track, path: Path, with_boxes: bool = True) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    track.save(path)
    if with_boxes:
        for lane in track.lane_names:
            write_boxes_csv(track.boxes(lane), path.with_name(f"{path.stem}_boxes_{lane}.csv"))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Generate a Carolo-Cup-style track file (and its boxes.csv files), or a gallery")
    ap.add_argument("--seed", type=int, default=None, help="random course; omit for the default course (kind eight)")
    ap.add_argument("--kind", choices=("eight", "varied"), default="eight",
                    help="eight: the rounded-rectangle figure eight the shipped tracks come from (carolo_alt is --seed 7); "
                         "varied: course_gen's courses (any crossing angle and heading, hairpins, S-bends, zebras)")
    ap.add_argument("--max-lap-m", type=float, default=None, help="varied: redraw courses whose lap is longer")
    ap.add_argument("--min-inner-radius-mm", type=float, default=course_gen.MIN_INNER_RADIUS_MM,
                    help="varied: the tightest curve's inner road edge (default: the Carolo-Cup rule's 1000)")
    ap.add_argument("--gallery", type=int, default=None, metavar="N",
                    help="draw N varied courses (seeds from --seed, default 0) into --out (a PNG) instead")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if not args.min_inner_radius_mm > 0:
        ap.error(f"--min-inner-radius-mm {args.min_inner_radius_mm:g}: must be > 0")
    rules = course_gen.CourseRules(min_inner_radius=args.min_inner_radius_mm,
                                   max_lap_mm=None if args.max_lap_m is None else 1000.0 * args.max_lap_m)
    if args.gallery is not None:
        first = args.seed or 0
        course_gen.draw_gallery(range(first, first + args.gallery), args.out, rules=rules)
        print(f"wrote {args.out}: varied courses, seeds {first}..{first + args.gallery - 1}")
        return
    if args.kind == "varied":
        course = course_gen.generate_course(0 if args.seed is None else args.seed, name=args.out.stem, rules=rules)
        track = course.track
    else:
        params = CourseParams() if args.seed is None else random_params(args.seed)
        track = build_course(params, name=args.out.stem)
    write_track(track, args.out)
    lengths = {lane: float(np.sum(np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T))) for lane, pts in track.lanes.items()}
    print(f"wrote {args.out}: lanes {', '.join(f'{k} {v / 1000:.2f} m' for k, v in lengths.items())}, "
          f"{', '.join(f'{k} {len(track.boxes(k))} boxes' for k in track.lane_names)}"
          + (f"; {course.features}" if args.kind == "varied" else ""))


if __name__ == "__main__":
    main()


__all__ = ["CourseParams", "build_course", "crosswalk", "make_spawns", "track_from_road", "random_params", "write_track", "DEFAULT_TRACK", "resample_closed"]
