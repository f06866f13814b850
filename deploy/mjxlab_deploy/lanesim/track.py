"""Track files: lane centre lines, markings, intersection, crosswalks, spawns; progress boxes.

A track file is JSON (or YAML where PyYAML is installed), all lengths in mm:

    {"name": ..., "lane_width": 400, "line_width": 20,
     "road": [[x, y], ...],                       # road centre line, closed polyline
     "lanes": {"outer": [[x, y], ...], "inner": [...]},   # lane centre lines in driving order, closed
     "edge_lines": [[[x, y], ...], ...],          # solid lines (closed polylines, like every line here)
     "center_lines": [{"points": [[x, y], ...], "dash": 200, "gap": 200}],
     "intersections": [{"center": [x, y], "size": [along, across], "heading_deg": h}],  # at most one;
                                                  # unmarked inside, unsigned for progress; heading optional (0)
     "crosswalks": [{"center": [x, y], "heading_deg": h, "length": l, "width": w, "stripe": s, "gap": g}, ...],
     "box_length": 250,
     "spawns": [{"x": ..., "y": ..., "phi_deg": ..., "box_id": ..., "lane": "outer"}]}

Progress boxes are generated from each lane centre line: consecutive stations `box_length` apart
give convex quads one lane wide; stations inside an intersection (a rectangle `size` = [along,
across] its heading, rotated by `heading_deg` counter-clockwise about its centre) are skipped so
that the intersection is one unsigned box: that rotated rectangle's four corners. Boxes read and write the seed's `boxes.csv` format
(`box_id,x1,y1,x2,y2,x3,y3,x4,y4,is_intersection`).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# A box far away that nothing can enter: stands in for a missing intersection and pads lanes with
# fewer boxes. Large but exactly representable in float32, and of non-zero area.
FAR_BOX = np.array([[0.0, 0.0], [1000.0, 0.0], [1000.0, 1000.0], [0.0, 1000.0]]) + 1.0e7

REQUIRED_KEYS = ("lane_width", "line_width", "road", "lanes", "edge_lines", "center_lines", "spawns")
INTERSECTION_KEYS = ("center", "size")  # + optional heading_deg (default 0: axis-aligned)
CROSSWALK_KEYS = ("center", "heading_deg", "length", "width", "stripe", "gap")


class TrackError(ValueError):
    """A track file is malformed; the message names the key."""


@dataclass(frozen=True)
class Boxes:
    """The progress boxes of one lane, in driving order, plus the unsigned intersection box."""

    corners: np.ndarray  # [N, 4, 2] mm, counter-clockwise
    intersection: np.ndarray  # [4, 2] mm (a degenerate far-away box when the track has none)
    has_intersection: bool

    @property
    def centroids(self) -> np.ndarray:
        return self.corners.mean(axis=1)

    def __len__(self) -> int:
        return len(self.corners)


@dataclass(frozen=True)
class Spawn:
    x: float
    y: float
    phi_deg: float
    box_id: int
    lane: str


@dataclass
class Track:
    name: str
    lane_width: float
    line_width: float
    road: np.ndarray
    lanes: dict[str, np.ndarray]
    edge_lines: list[np.ndarray]
    center_lines: list[dict]
    intersections: list[dict] = field(default_factory=list)
    crosswalks: list[dict] = field(default_factory=list)
    box_length: float = 250.0
    spawns: list[Spawn] = field(default_factory=list)
    source: str = ""

    # -- io
    @classmethod
    def load(cls, path: str | Path) -> "Track":
        path = Path(path)
        if not path.is_file():
            raise TrackError(f"track file {str(path)!r} does not exist")
        text = path.read_text()
        if path.suffix in (".yaml", ".yml"):
            try:
                import yaml
            except ImportError as err:  # deploy installs without PyYAML
                raise TrackError(f"{path}: reading YAML tracks needs PyYAML; convert it to JSON or `pip install pyyaml`") from err
            data = yaml.safe_load(text)
        else:
            try:
                data = json.loads(text)
            except json.JSONDecodeError as err:
                raise TrackError(f"{path}: not valid JSON: {err}") from None
        track = cls.from_dict(data)
        track.source = str(path)
        return track

    @classmethod
    def from_dict(cls, data: dict) -> "Track":
        missing = [k for k in REQUIRED_KEYS if k not in data]
        if missing:
            raise TrackError(f"track is missing key(s) {missing}; required: {list(REQUIRED_KEYS)}")
        lanes = {name: _polyline(points, f"lanes.{name}") for name, points in data["lanes"].items()}
        if not lanes:
            raise TrackError("track has no lanes")
        spawns = []
        for i, s in enumerate(data["spawns"]):
            try:
                spawn = Spawn(float(s["x"]), float(s["y"]), float(s["phi_deg"]), int(s["box_id"]), str(s["lane"]))
            except (KeyError, TypeError, ValueError) as err:
                raise TrackError(f"spawns[{i}] needs x, y, phi_deg, box_id, lane: {err}") from None
            if spawn.lane not in lanes:
                raise TrackError(f"spawns[{i}] names lane {spawn.lane!r}; the track's lanes are {sorted(lanes)}")
            spawns.append(spawn)
        return cls(
            name=str(data.get("name", "track")),
            lane_width=float(data["lane_width"]),
            line_width=float(data["line_width"]),
            road=_polyline(data["road"], "road"),
            lanes=lanes,
            edge_lines=[_polyline(p, f"edge_lines[{i}]") for i, p in enumerate(data["edge_lines"])],
            center_lines=[{**c, "points": _polyline(c["points"], f"center_lines[{i}]")} for i, c in enumerate(data["center_lines"])],
            intersections=[_rect_dict(r, f"intersections[{i}]", INTERSECTION_KEYS) for i, r in enumerate(data.get("intersections", []))],
            crosswalks=[_rect_dict(r, f"crosswalks[{i}]", CROSSWALK_KEYS) for i, r in enumerate(data.get("crosswalks", []))],
            box_length=float(data.get("box_length", 250.0)),
            spawns=spawns,
        )

    def to_dict(self) -> dict:
        r = lambda a: np.round(np.asarray(a), 2).tolist()  # noqa: E731
        return {
            "name": self.name,
            "units": "mm",
            "lane_width": self.lane_width,
            "line_width": self.line_width,
            "road": r(self.road),
            "lanes": {k: r(v) for k, v in self.lanes.items()},
            "edge_lines": [r(p) for p in self.edge_lines],
            "center_lines": [{**c, "points": r(c["points"])} for c in self.center_lines],
            "intersections": self.intersections,
            "crosswalks": self.crosswalks,
            "box_length": self.box_length,
            "spawns": [vars(s) for s in self.spawns],
        }

    def save(self, path: str | Path) -> None:
        text = json.dumps(self.to_dict(), separators=(",", ":"))
        Path(path).write_text(text.replace("]],", "]],\n").replace('],"', '],\n"') + "\n")  # one polyline a line

    # -- geometry
    @property
    def lane_names(self) -> list[str]:
        return list(self.lanes)

    def boxes(self, lane: str) -> Boxes:
        if lane not in self.lanes:
            raise TrackError(f"no lane {lane!r}; the track's lanes are {sorted(self.lanes)}")
        return lane_boxes(self.lanes[lane], self.lane_width, self.box_length, self.intersections)

    def bounds(self, margin: float = 500.0) -> tuple[float, float, float, float]:
        pts = np.concatenate([self.road] + list(self.lanes.values()) + self.edge_lines)
        return (pts[:, 0].min() - margin, pts[:, 1].min() - margin, pts[:, 0].max() + margin, pts[:, 1].max() + margin)


def _rect_dict(rect, key: str, required: tuple[str, ...]) -> dict:
    """Check a rectangle entry (intersection or crosswalk); returned unchanged so files round-trip."""
    if not isinstance(rect, dict):
        raise TrackError(f"{key} must be an object with keys {list(required)}")
    missing = [k for k in required if k not in rect]
    if missing:
        raise TrackError(f"{key} is missing key(s) {missing}; required: {list(required)}")
    if np.shape(rect["center"]) != (2,) or ("size" in rect and np.shape(rect["size"]) != (2,)):
        raise TrackError(f"{key}: center (and size) must be [x, y] pairs in mm")
    return rect


def _polyline(points, key: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 2:
        raise TrackError(f"{key} must be a list of at least two [x, y] points in mm, got shape {arr.shape}")
    return arr


def resample_closed(points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Stations every ~`spacing` mm along a closed polyline, and the unit tangents there."""
    closed = np.vstack([points, points[:1]])
    seg = np.diff(closed, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = cum[-1]
    n = max(4, int(round(total / spacing)))
    s = np.linspace(0.0, total, n, endpoint=False)
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    frac = (s - cum[idx]) / np.maximum(seg_len[idx], 1e-9)
    pts = closed[idx] + seg[idx] * frac[:, None]
    tangent = seg[idx] / np.maximum(seg_len[idx], 1e-9)[:, None]
    return pts, tangent


def rect_frame(x, y, center, heading_deg: float = 0.0):
    """Coordinates along (u) and across (v) a rectangle's heading, from its centre."""
    th = math.radians(heading_deg)
    c, s = math.cos(th), math.sin(th)
    dx, dy = x - center[0], y - center[1]
    return dx * c + dy * s, -dx * s + dy * c


def in_rect(points: np.ndarray, center, size, margin: float = 0.0, heading_deg: float = 0.0) -> np.ndarray:
    half = np.asarray(size, dtype=np.float64) / 2 + margin
    pts = np.asarray(points, dtype=np.float64)
    u, v = rect_frame(pts[..., 0], pts[..., 1], center, heading_deg)
    return (np.abs(u) <= half[0]) & (np.abs(v) <= half[1])


def rect_corners(center, size, heading_deg: float = 0.0) -> np.ndarray:
    """The four corners, counter-clockwise from the back-right, of a rectangle rotated by heading_deg."""
    (cx, cy), (w, h) = center, size
    th = math.radians(heading_deg)
    c, s = math.cos(th), math.sin(th)
    local = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    return np.stack([cx + local[:, 0] * c - local[:, 1] * s, cy + local[:, 0] * s + local[:, 1] * c], axis=1)


def intersection_heading(inter: dict) -> float:
    return float(inter.get("heading_deg", 0.0))


def _runs_outside(inside: np.ndarray) -> list[np.ndarray]:
    """Index runs (cyclic) of consecutive False entries of `inside`."""
    n = len(inside)
    if not inside.any():
        return [np.arange(n)]
    start = int(np.argmax(inside))  # begin scanning at an inside sample so no run wraps past it
    order = (np.arange(n) + start) % n
    runs, current = [], []
    for k in order:
        if inside[k]:
            if current:
                runs.append(np.asarray(current))
            current = []
        else:
            current.append(k)
    if current:
        runs.append(np.asarray(current))
    return runs


def lane_boxes(centerline: np.ndarray, lane_width: float, box_length: float, intersections: list[dict],
               overlap: float = 10.0) -> Boxes:
    """Quads one lane wide and about `box_length` long, tiling the lane up to each intersection.

    The lane is cut where it enters an intersection; each piece outside is divided into equal
    boxes, so boxes end exactly at the intersection's edge. The intersection box is `overlap` mm
    larger than the cut, so no gap is left between them; where a lane meets the rectangle's side
    obliquely, the square end of its last box leaves a wedge, and the box grows by that wedge too.
    """
    if len(intersections) > 1:
        raise TrackError(f"a track has at most one intersection (one unsigned progress box), got {len(intersections)}")
    dense, tangent = resample_closed(centerline, 5.0)
    inside = np.zeros(len(dense), dtype=bool)
    for inter in intersections:
        inside |= in_rect(dense, inter["center"], inter["size"], heading_deg=intersection_heading(inter))
    half = lane_width / 2
    boxes = []
    for run in _runs_outside(inside):
        closed_loop = len(run) == len(dense)
        idx = np.append(run, run[0]) if closed_loop else run
        pts = dense[idx]
        seg = np.hypot(*np.diff(pts, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        n_boxes = max(1, int(round(cum[-1] / box_length)))
        stations = np.searchsorted(cum, np.linspace(0.0, cum[-1], n_boxes + 1))
        stations = np.clip(stations, 0, len(idx) - 1)
        for a_i, b_i in zip(stations[:-1], stations[1:]):
            a, b = pts[a_i], pts[b_i]
            ta, tb = tangent[idx[a_i]], tangent[idx[b_i]]
            na, nb = np.array([-ta[1], ta[0]]), np.array([-tb[1], tb[0]])
            # counter-clockwise: right-back, right-front, left-front, left-back
            boxes.append([a - na * half, b - nb * half, b + nb * half, a + na * half])
    if intersections:
        inter = intersections[0]
        grow = overlap + _oblique_wedge(tangent[inside != np.roll(inside, 1)], inter, half)
        size = np.asarray(inter["size"], dtype=np.float64) + 2 * grow
        inter_box, has_inter = rect_corners(inter["center"], size, intersection_heading(inter)), True
    else:
        inter_box, has_inter = FAR_BOX.copy(), False
    return Boxes(corners=np.asarray(boxes), intersection=inter_box, has_intersection=has_inter)


def _oblique_wedge(tangents: np.ndarray, inter: dict, half_lane: float) -> float:
    """How far a lane's square box end falls short of the intersection side it crosses at an angle.

    Rounded to 0.1 mm so a lane that meets the side square-on (every axis-aligned crossing) gets
    exactly 0, not floating-point dust, and its boxes stay what they always were.
    """
    if len(tangents) == 0:
        return 0.0
    tu, tv = rect_frame(tangents[:, 0], tangents[:, 1], (0.0, 0.0), intersection_heading(inter))
    # the side crossed is the one the lane runs most nearly square to
    square, slant = np.maximum(np.abs(tu), np.abs(tv)), np.minimum(np.abs(tu), np.abs(tv))
    return round(float(np.max(half_lane * slant / np.maximum(square, 1e-9))), 1)


def write_boxes_csv(boxes: Boxes, path: str | Path) -> None:
    """The seed's boxes.csv: one row per box, the intersection last with is_intersection=1."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["box_id", "x1", "y1", "x2", "y2", "x3", "y3", "x4", "y4", "is_intersection"])
        for i, quad in enumerate(boxes.corners):
            writer.writerow([i, *np.round(quad.reshape(-1), 2).tolist(), 0])
        if boxes.has_intersection:
            writer.writerow([len(boxes), *np.round(boxes.intersection.reshape(-1), 2).tolist(), 1])


def read_boxes_csv(path: str | Path) -> Boxes:
    normal, inter = [], None
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if not header or header[0].strip() != "box_id":
            raise TrackError(f"{path}: expected the header box_id,x1,y1,...,is_intersection")
        for row in reader:
            if not row:
                continue
            if len(row) != 10:
                raise TrackError(f"{path}: row {row[:1]} has {len(row)} columns, expected 10")
            quad = np.asarray([float(v) for v in row[1:9]]).reshape(4, 2)
            if int(row[9]) == 1:
                inter = quad
            else:
                normal.append((int(row[0]), quad))
    normal.sort(key=lambda t: t[0])
    corners = np.asarray([q for _, q in normal])
    if inter is None:
        return Boxes(corners, FAR_BOX.copy(), False)
    return Boxes(corners, inter, True)


def heading_deg(tangent: np.ndarray) -> float:
    return math.degrees(math.atan2(tangent[1], tangent[0]))
