"""Track format: intersections at any heading, several crosswalks, per-track lane width, and the
shipped tracks unchanged (raster and boxes equal to what the code made before headings existed)."""

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from mjxlab.tasks.lane_keeping import course_gen as cg
from mjxlab.tasks.lane_keeping.track import TRACKS_DIR, CourseParams, build_course
from mjxlab_deploy.lanesim.raster import FLOOR, rasterize
from mjxlab_deploy.lanesim.rules import inside_convex
from mjxlab_deploy.lanesim.track import Track, TrackError, rect_corners, rect_frame, resample_closed

# Made at commit 7f2ced4 (before intersections had a heading) from the shipped files: sha256 of
# every mip level of rasterize(track, texel=5.0), and every lane's box corners and intersection box.
HEAD_FIXTURE = Path(__file__).parent / "fixtures" / "shipped_tracks_head.npz"
R = 1400.0


def eight(angle, heading, straight, lane_width=400.0, zebras=()):
    half = (360.0 - angle) / 2
    lobe1 = [("A", R, half), ("S", straight), ("A", R, half)]
    lobe2 = [("A", R, -half), ("S", straight), ("A", R, -half)]
    return cg.build_eight(lobe1, lobe2, angle, lane_width, rotation_deg=heading, offset=(3000.0, -2000.0), zebras=zebras)


def lookup(tex, points):
    level = tex.levels[0]
    j = ((points[:, 0] - tex.origin[0]) / tex.texel).astype(int)
    i = ((points[:, 1] - tex.origin[1]) / tex.texel).astype(int)
    return level[i, j]


def local_to_world(inter, u, v):
    th = math.radians(inter["heading_deg"])
    c, s = math.cos(th), math.sin(th)
    return np.stack([inter["center"][0] + u * c - v * s, inter["center"][1] + u * s + v * c], axis=-1)


CROSSINGS = [pytest.param(30.0, 30.0, 5000.0, id="30deg"), pytest.param(45.0, 45.0, 3000.0, id="45deg")]


@pytest.mark.parametrize("angle,heading,straight", CROSSINGS)
def test_rotated_crossing_is_unmarked_inside_and_marked_just_outside(angle, heading, straight):
    track = eight(angle, heading, straight)
    inter = track.intersections[0]
    assert inter["heading_deg"] == heading
    along, across = inter["size"]
    tex = rasterize(track, texel=10.0)
    px, py = np.meshgrid(np.arange(-along / 2 + 20, along / 2 - 20, 10.0), np.arange(-across / 2 + 20, across / 2 - 20, 10.0))
    inside = lookup(tex, local_to_world(inter, px.ravel(), py.ravel()))
    assert inside.max() <= FLOOR + 1e-6  # road and floor only: no paint anywhere in the rotated box
    # the first pass's edge lines just beyond the box's short sides...
    u = np.array([1, 1, -1, -1]) * (along / 2 + 25)
    v = np.array([1, -1, 1, -1]) * track.lane_width
    probes = local_to_world(inter, u, v)
    # ...the second pass's edge lines just beyond its long sides
    d2 = -math.radians(angle)  # the second pass's direction in the box's frame
    for lateral in (track.lane_width, -track.lane_width):
        for side in (1, -1):
            target = side * (across / 2 + 25)
            t = (target - lateral * math.cos(d2)) / math.sin(d2)
            probes = np.vstack([probes, local_to_world(inter, t * math.cos(d2) - lateral * math.sin(d2), target)[None]])
    assert lookup(tex, probes).min() > 0.6
    # the probes of the first pass lie in the box's axis-aligned hull: an unrotated test would unmark them
    hull = rect_corners(inter["center"], inter["size"], heading)
    assert np.all((probes[:4] > hull.min(axis=0)) & (probes[:4] < hull.max(axis=0)))


@pytest.mark.parametrize("angle,heading,straight", CROSSINGS)
def test_rotated_crossing_boxes_skip_it_and_its_box_is_the_rotated_rectangle(angle, heading, straight):
    track = eight(angle, heading, straight)
    inter = track.intersections[0]
    for lane in track.lane_names:
        boxes = track.boxes(lane)
        ends = np.concatenate([boxes.corners[:, [0, 3]].mean(axis=1), boxes.corners[:, [1, 2]].mean(axis=1)])
        u, v = rect_frame(ends[:, 0], ends[:, 1], inter["center"], heading)
        assert not np.any((np.abs(u) < inter["size"][0] / 2 - 6) & (np.abs(v) < inter["size"][1] / 2 - 6))
        gaps = np.hypot(*np.diff(np.vstack([boxes.centroids, boxes.centroids[:1]]), axis=0).T)
        assert np.sum(gaps > 1.8 * track.box_length) == 2  # the lane crosses twice
        assert np.all(gaps[gaps <= 1.8 * track.box_length] < 1.2 * track.box_length)
        # the unsigned box: the rotated rectangle, a little larger, counter-clockwise
        cu, cv = rect_frame(boxes.intersection[:, 0], boxes.intersection[:, 1], inter["center"], heading)
        np.testing.assert_allclose(np.abs(cu), np.abs(cu[0]), atol=1e-6)
        np.testing.assert_allclose(np.abs(cv), np.abs(cv[0]), atol=1e-6)
        assert np.abs(cu[0]) >= inter["size"][0] / 2 and np.abs(cv[0]) >= inter["size"][1] / 2
        assert not np.allclose(boxes.intersection[:, 0].min(), boxes.intersection[[0, 3], 0])  # not axis-aligned
        x, y = boxes.intersection.T
        assert np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0
        # every point of the lane is in a progress box or in the unsigned box (no wedge left at the oblique sides)
        pts, _ = resample_closed(track.lanes[lane], 10.0)
        quads = np.concatenate([boxes.corners, boxes.intersection[None]])
        assert inside_convex(np, pts[:, 0], pts[:, 1], quads).any(axis=-1).all()


def test_crosswalks_right_after_a_curve_and_several_of_them():
    half = 135.0
    lobe1 = [("A", R, half), ("S", 3000.0), ("A", R, half)]
    lobe2 = [("A", R, -half), ("S", 3000.0), ("A", R, -half)]
    out1 = cg.close_lobe(lobe1, 0.0, 270.0)[0]
    first, h1 = cg.pieces_displacement([("S", out1), lobe1[0]], 0.0)  # where the first curve ends
    zebras = [(*(first + 210.0 * np.array([math.cos(math.radians(h1)), math.sin(math.radians(h1))])), h1),
              (*(first + 1500.0 * np.array([math.cos(math.radians(h1)), math.sin(math.radians(h1))])), h1)]
    track = cg.build_eight(lobe1, lobe2, 90.0, 400.0, rotation_deg=20.0, zebras=zebras)
    assert len(track.crosswalks) == 2 and not [p for p in cg.check_course(track) if "zebra" in p]
    tex = rasterize(track, texel=10.0)
    for cw in track.crosswalks:
        u, v = np.meshgrid(np.arange(-150.0, 150.0, 10.0), np.arange(-350.0, 350.0, 10.0))
        th = math.radians(cw["heading_deg"])
        pts = np.stack([cw["center"][0] + u.ravel() * math.cos(th) - v.ravel() * math.sin(th),
                        cw["center"][1] + u.ravel() * math.sin(th) + v.ravel() * math.cos(th)], axis=1)
        painted = lookup(tex, pts) > 0.8
        assert 0.3 < painted.mean() < 0.7  # stripes and gaps
    # the curve's edge lines are painted right up to the zebra that follows it
    cw = track.crosswalks[0]
    th = math.radians(cw["heading_deg"])
    back = np.asarray(cw["center"]) - (cw["length"] / 2 + 30.0) * np.array([math.cos(th), math.sin(th)])
    normal = np.array([-math.sin(th), math.cos(th)])
    assert lookup(tex, np.stack([back + track.lane_width * normal, back - track.lane_width * normal])).min() > 0.6
    again = Track.from_dict(track.to_dict())
    assert again.crosswalks == track.crosswalks and again.intersections == track.intersections


@pytest.mark.parametrize("lane_width", [350.0, 450.0])
def test_lane_width_is_honoured_by_raster_and_boxes(lane_width):
    track = eight(90.0, 0.0, 1500.0, lane_width=lane_width)
    tex = rasterize(track, texel=10.0)
    inter = track.intersections[0]
    assert inter["size"] == [2 * (lane_width + 60), 2 * (lane_width + 60)]
    # on the first pass, 1 m past the crossing: road up to the edge line, floor beyond it
    probe = lambda lateral: local_to_world(inter, 1000.0, lateral)  # noqa: E731
    assert lookup(tex, np.stack([probe(0.8 * lane_width), probe(-0.8 * lane_width)])).max() < FLOOR - 0.1
    assert lookup(tex, np.stack([probe(lane_width + 40), probe(-lane_width - 40)])).min() == pytest.approx(FLOOR)
    for lane in track.lane_names:
        c = track.boxes(lane).corners
        np.testing.assert_allclose(np.hypot(*(c[:, 3] - c[:, 0]).T), lane_width, rtol=1e-6)


def test_more_than_one_intersection_is_refused():
    track = eight(90.0, 0.0, 1500.0)
    data = track.to_dict()
    data["intersections"] = data["intersections"] * 2
    with pytest.raises(TrackError, match="at most one intersection"):
        Track.from_dict(data).boxes("outer")
    data["intersections"] = [{"center": [0, 0]}]
    with pytest.raises(TrackError, match="size"):
        Track.from_dict(data)


@pytest.mark.parametrize("name", ["carolo_default", "carolo_alt"])
def test_shipped_tracks_rasterise_and_box_exactly_as_before(name):
    head = np.load(HEAD_FIXTURE)
    track = Track.load(TRACKS_DIR / f"{name}.json")
    assert "heading_deg" not in track.intersections[0]  # old files stay valid as they are
    tex = rasterize(track, texel=5.0)
    assert [hashlib.sha256(np.ascontiguousarray(lv).tobytes()).hexdigest() for lv in tex.levels] == list(head[f"{name}/raster_sha256"])
    for lane in track.lane_names:
        boxes = track.boxes(lane)
        assert np.array_equal(boxes.corners, head[f"{name}/{lane}/corners"])
        assert np.array_equal(boxes.intersection, head[f"{name}/{lane}/intersection"])


def test_shipped_default_is_still_what_its_command_writes(tmp_path):
    path = tmp_path / "carolo_default.json"
    build_course(CourseParams(), name="carolo_default").save(path)
    assert path.read_bytes() == (TRACKS_DIR / "carolo_default.json").read_bytes()
