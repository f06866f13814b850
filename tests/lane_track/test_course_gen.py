"""The varied course generator: valid, reproducible courses; a checker that rejects bad ones;
generated files that the robot-side track reader and its progress boxes take as they are."""

import math

import numpy as np

from mjxlab.tasks.lane_keeping import course_gen as cg
from mjxlab.tasks.lane_keeping.course_gen import road_from_pieces, track_from_road
from mjxlab.tasks.lane_keeping.track import main, write_track
from mjxlab_deploy.lanesim.rules import inside_convex
from mjxlab_deploy.lanesim.track import Track, resample_closed


def test_fifty_seeds_give_valid_varied_courses():
    angles, zebras, corners = [], [], []
    for seed in range(50):
        course = cg.generate_course(seed)
        track, f = course.track, course.features
        assert cg.check_course(track) == []
        assert 60.0 <= f["crossing_angle"] <= 120.0
        assert f["min_inner_radius"] >= cg.MIN_INNER_RADIUS_MM
        assert cg.LANE_WIDTH_RANGE_MM[0] <= track.lane_width <= cg.LANE_WIDTH_RANGE_MM[1]
        assert 0 <= len(track.crosswalks) == f["zebras"] <= 2
        assert len(track.intersections) == 1 and "heading_deg" in track.intersections[0]
        assert {s.lane for s in track.spawns} == {"outer", "inner"}
        angles.append(f["crossing_angle"])
        zebras.append(f["zebras"])
        corners.append(f["corners"])
    assert max(angles) - min(angles) > 40 and set(zebras) == {0, 1, 2} and len(set(corners)) > 3  # variety


def test_same_seed_same_file_other_seed_other_file(tmp_path):
    for name in ("a", "b"):
        write_track(cg.generate_course(11).track, tmp_path / name / "course.json")
    assert (tmp_path / "a/course.json").read_bytes() == (tmp_path / "b/course.json").read_bytes()
    assert (tmp_path / "a/course_boxes_inner.csv").read_bytes() == (tmp_path / "b/course_boxes_inner.csv").read_bytes()
    write_track(cg.generate_course(12).track, tmp_path / "c" / "course.json")
    assert (tmp_path / "a/course.json").read_bytes() != (tmp_path / "c/course.json").read_bytes()


def test_checker_rejects_a_course_that_overlaps_itself():
    r = 1400.0  # every radius legal for a 400 mm lane; a bump pushes one side into the other
    bump = [("A", r, 80.0), ("A", r, -80.0), ("A", r, -80.0), ("A", r, 80.0)]
    along = 4 * r * math.sin(math.radians(80.0))
    road = road_from_pieces([("S", 1000.0), *bump, ("S", 1000.0), ("A", r, 180.0), ("S", 2000.0 + along), ("A", r, 180.0)])
    track = track_from_road(road, "bump", 400.0, 20.0, [{"center": [500.0, 0.0], "size": [920.0, 920.0]}], [])
    problems = cg.check_course(track)
    assert any("overlaps itself" in p for p in problems)
    assert not any("radius" in p for p in problems)


def test_checker_rejects_a_crossing_without_straight_approach():
    lobe1 = [("A", 1400.0, 180.0), ("A", 2000.0, 90.0)]  # closes with 800 mm arms: a 90 deg crossing needs 960
    lobe2 = [("A", 1400.0, -180.0), ("A", 2000.0, -90.0)]
    track = cg.build_eight(lobe1, lobe2, 90.0, 400.0)
    problems = cg.check_course(track)
    assert problems and all("straight for only" in p for p in problems)
    longer = [("A", 1400.0, 180.0), ("A", 1600.0, 90.0)]  # 1200 mm arms
    assert cg.check_course(cg.build_eight(longer, [(p[0], p[1], -p[2]) for p in longer], 90.0, 400.0)) == []


def test_checker_rejects_tight_corners_and_illegal_crossing_angles():
    half = 155.0
    lobe = [("A", 1400.0, half), ("S", 4000.0), ("A", 1400.0, half)]
    track = cg.build_eight(lobe, [(p[0], p[1], -p[2]) if p[0] == "A" else p for p in lobe], 50.0, 400.0)
    assert any("crossing angle 50.0" in p for p in cg.check_course(track))
    assert any("below the minimum" in p for p in cg.check_course(track, cg.CourseRules(min_inner_radius=1200.0)))


def test_generated_course_loads_in_the_robot_side_reader_and_its_boxes_cover_both_lanes_in_order(tmp_path):
    main(["--kind", "varied", "--seed", "5", "--out", str(tmp_path / "course.json")])
    track = Track.load(tmp_path / "course.json")
    assert track.intersections[0]["heading_deg"] % 90.0 != 0.0  # seed 5 has a rotated crossing
    for lane in track.lane_names:
        boxes = track.boxes(lane)
        assert boxes.has_intersection
        pts, _ = resample_closed(track.lanes[lane], 10.0)
        quads = np.concatenate([boxes.corners, boxes.intersection[None]])
        assert inside_convex(np, pts[:, 0], pts[:, 1], quads).any(axis=-1).all()
        # in driving order: each box's front edge is the next one's back edge, except across the crossing
        fronts = boxes.corners[:, [1, 2]].mean(axis=1)
        backs = np.roll(boxes.corners[:, [0, 3]].mean(axis=1), -1, axis=0)
        jumps = np.hypot(*(backs - fronts).T)
        assert np.sum(jumps > 1.0) == 2
        # driving the lane enters the boxes one after another, each once a lap
        inside = inside_convex(np, pts[:, 0], pts[:, 1], boxes.corners)
        seen = np.argmax(inside, axis=1)[inside.any(axis=1)]
        visits = seen[np.r_[True, np.diff(seen) != 0]]
        assert np.all(np.mod(np.diff(visits), len(boxes)) == 1)
        assert len(np.unique(visits)) == len(boxes)


def test_gallery_draws_courses_titled_with_their_features(tmp_path):
    out = tmp_path / "gallery.png"
    main(["--gallery", "4", "--out", str(out)])
    assert out.stat().st_size > 10_000
