"""Distributions of courses: which tracks an env trains or evaluates on, and what a run recorded.

`env.tracks` in the lane config names a set of courses; each env draws one uniformly at every
reset (`env.LaneKeepingEnv`). Left empty (the default), the env drives `env.track` alone, exactly
as before the distribution existed.

    env:
      tracks:
        files: [carolo_default, my_course.json]      # track files, or names of shipped tracks
        generate: {count: 64, first_seed: 0}          # course_gen seeds 0..63 (max_lap_m: redraw longer laps;
                                                      # min_inner_radius_mm: tighter curves than the rule's 1000)

A set resolves to a tuple of `CourseSpec`s (hashable: the env cache's key). `mjxlab eval RUN
--tracks FILE... | --generate 1000-1031` builds specs the same way; `training_seeds` reads which
generated seeds a run trained on (its config; the run also writes them to `courses.json`) so
that evaluation can refuse them.

On a set of courses the evaluation step cap must let a lap fit: `lap_step_cap` is
max(eval.max_steps, ceil(1.25 * longest lane / distance per control step)). The shipped tracks'
lanes are short enough that 1.25 laps fit the seed's 1500 steps, so their cap stays 1500. One
track alone (`env.track`, `eval --track`) is driven for eval.max_steps exactly.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import re
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mjxlab.errors import ConfigError
from mjxlab_deploy.lanesim.track import Track
from mjxlab_deploy.lanesim.camera import CameraSpec
from mjxlab_deploy.lanesim.world import LaneWorld

from . import course_gen
from .track import DEFAULT_TRACK, TRACKS_DIR

LAP_MARGIN = 1.25  # an evaluation episode may drive this many laps of the longest lane
COURSES_FILE = "courses.json"  # in the run directory: the courses a run trained on


@dataclass(frozen=True)
class CourseGenerator:
    """Courses drawn by `course_gen.generate_course`: seeds first_seed .. first_seed + count - 1."""

    count: int = 0
    first_seed: int = 0
    max_lap_m: float = 0.0  # redraw courses whose lap is longer (0: no limit)
    # the tightest curve's inner road edge: the Carolo-Cup rule's 1000 mm by default; lower it to train for
    # tracks that break the rule (the shipped seed tracks' curves have a ~500 mm centre radius: ~100 mm inner edge)
    min_inner_radius_mm: float = course_gen.MIN_INNER_RADIUS_MM

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(range(self.first_seed, self.first_seed + self.count))


@dataclass(frozen=True)
class TrackSet:
    """A distribution of courses: track files and/or generated ones (empty: `env.track` alone)."""

    files: tuple[str, ...] = ()
    generate: CourseGenerator = field(default_factory=CourseGenerator)

    @property
    def empty(self) -> bool:
        return not self.files and self.generate.count == 0


@dataclass(frozen=True)
class CourseSpec:
    """One course: a track file (resolved path), or a generated seed."""

    file: str = ""
    seed: int | None = None
    max_lap_m: float = 0.0
    min_inner_radius_mm: float = course_gen.MIN_INNER_RADIUS_MM

    @property
    def name(self) -> str:
        return f"gen{self.seed}" if self.seed is not None else Path(self.file).stem

    def load(self) -> Track:
        if self.seed is None:
            return Track.load(self.file)
        rules = course_gen.CourseRules(min_inner_radius=self.min_inner_radius_mm,
                                       max_lap_mm=1000.0 * self.max_lap_m if self.max_lap_m > 0 else None)
        track = course_gen.generate_course(self.seed, name=self.name, rules=rules).track
        track.source = f"generated:{self.seed}"
        return track


def _build_world(spec: CourseSpec, camera: CameraSpec, texel_mm: float) -> LaneWorld:
    return LaneWorld.from_track(spec.load(), camera, texel_mm)


PARALLEL_FROM_COURSES = 8  # below this, worker processes cost more than they save


def build_worlds(specs: tuple[CourseSpec, ...], camera: CameraSpec, texel_mm: float, workers: int | None = None) -> list[LaneWorld]:
    """Every course loaded and its floor rasterised (~1 s a course, numpy), in `specs`' order. From
    PARALLEL_FROM_COURSES courses on, in worker processes, one per available core (`workers`:
    how many; 1: here, one after another); the worlds are the same either way."""
    if workers is None:
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        workers = workers if len(specs) >= PARALLEL_FROM_COURSES else 1
    workers = max(1, min(workers, len(specs)))
    if workers == 1:
        return [_build_world(spec, camera, texel_mm) for spec in specs]
    # spawn, not fork: the parent runs JAX's threads, which a forked child must not inherit
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        return list(pool.map(_build_world, specs, [camera] * len(specs), [texel_mm] * len(specs)))


def resolve_track(name: str, key: str = "env.track") -> Path:
    """A track file, or the name of one shipped in tasks/lane_keeping/tracks/ (`default`: carolo_default)."""
    if name == "default":
        return DEFAULT_TRACK
    path = Path(name)
    if path.is_file():
        return path
    shipped = TRACKS_DIR / (name if name.endswith(".json") else f"{name}.json")
    if shipped.is_file():
        return shipped
    available = sorted(p.stem for p in TRACKS_DIR.glob("*.json"))
    raise FileNotFoundError(f"{key}={name!r}: no such file, and no shipped track of that name (shipped: {', '.join(available)})")


def course_specs(track: str, tracks: TrackSet) -> tuple[CourseSpec, ...]:
    """The courses of a lane env config: `tracks` when it names any, else `track` alone."""
    if tracks.empty:
        return (CourseSpec(file=str(resolve_track(track))),)
    if track != "default":
        raise ConfigError(f"env.track={track!r} and env.tracks both name courses; set one of them "
                          "(put the file into env.tracks.files to train on it among the others)")
    gen = tracks.generate
    if gen.count < 0 or gen.max_lap_m < 0:
        raise ConfigError(f"env.tracks.generate: count ({gen.count}) and max_lap_m ({gen.max_lap_m}) must be >= 0")
    if not gen.min_inner_radius_mm > 0:
        raise ConfigError(f"env.tracks.generate.min_inner_radius_mm={gen.min_inner_radius_mm}: the inner road edge's "
                          f"tightest radius must be > 0 mm (the Carolo-Cup rule: {course_gen.MIN_INNER_RADIUS_MM:.0f})")
    files = tuple(CourseSpec(file=str(resolve_track(f, "env.tracks.files"))) for f in tracks.files)
    return files + generated_specs(gen.seeds, gen)


def generated_specs(seeds: tuple[int, ...], gen: CourseGenerator) -> tuple[CourseSpec, ...]:
    """The generated courses of `seeds`, drawn under `gen`'s rules (a run's held-out courses: its training rules)."""
    return tuple(CourseSpec(seed=s, max_lap_m=gen.max_lap_m, min_inner_radius_mm=gen.min_inner_radius_mm) for s in seeds)


def parse_seeds(text: str, key: str = "--generate") -> tuple[int, ...]:
    """Seeds from "1000-1031", "7" or "1-4,9" (ranges inclusive), in the order given, no repeats."""
    seeds: list[int] = []
    for part in text.replace(" ", "").split(","):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m or (m.group(2) is not None and int(m.group(2)) < int(m.group(1))):
            raise ConfigError(f"{key} {text!r}: expected seeds like 1000-1031, 7 or 1-4,9 (ranges inclusive, ascending)")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        seeds += [s for s in range(lo, hi + 1) if s not in seeds]
    return tuple(seeds)


def held_out_specs(files: tuple[str, ...], generate: str, trained: set[int],
                   gen: CourseGenerator = CourseGenerator()) -> tuple[CourseSpec, ...]:
    """Evaluation courses from `--tracks` and `--generate` (drawn under `gen`'s rules, the run's); a seed the run
    trained on is refused by name."""
    seeds = parse_seeds(generate) if generate else ()
    seen = sorted(set(seeds) & trained)
    if seen:
        shown = ", ".join(map(str, seen[:8])) + (f" and {len(seen) - 8} more" if len(seen) > 8 else "")
        raise ConfigError(f"--generate {generate}: the run trained on seed(s) {shown}; pick seeds outside "
                          f"{seed_ranges(sorted(trained))} (held-out courses, e.g. 1000-1031)")
    return tuple(CourseSpec(file=str(resolve_track(f, "--tracks"))) for f in files) + generated_specs(seeds, gen)


def seed_ranges(seeds: list[int]) -> str:
    """[0, 1, 2, 7] -> "0-2,7" (sorted seeds)."""
    runs, start = [], None
    for i, s in enumerate(seeds):
        start = s if start is None else start
        if i + 1 == len(seeds) or seeds[i + 1] != s + 1:
            runs.append(f"{start}-{s}" if s != start else f"{s}")
            start = None
    return ",".join(runs)


def training_seeds(run_path: Path, tracks: TrackSet) -> set[int]:
    """Generated seeds a run trained on: its config's, and any its courses.json records."""
    seeds = set(tracks.generate.seeds)
    record = Path(run_path) / COURSES_FILE
    if record.is_file():
        seeds |= {c["seed"] for c in json.loads(record.read_text())["courses"] if c.get("seed") is not None}
    return seeds


def lane_lengths_mm(track: Track) -> dict[str, float]:
    return {lane: float(np.sum(np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T))) for lane, pts in track.lanes.items()}


def lap_step_cap(track: Track, min_steps: int, forward_speed_mm_s: float, control_period_ms: float) -> int:
    """Evaluation steps that let a lap fit: max(min_steps, ceil(LAP_MARGIN * longest lane / mm per step))."""
    per_step = forward_speed_mm_s * control_period_ms / 1000.0
    return max(int(min_steps), int(math.ceil(LAP_MARGIN * max(lane_lengths_mm(track).values()) / per_step)))


def course_record(specs: tuple[CourseSpec, ...], tracks: list[Track]) -> dict:
    """What a run writes to courses.json: each course's origin, lanes and a hash of its content."""
    courses = []
    for spec, track in zip(specs, tracks):
        digest = hashlib.sha256(json.dumps(track.to_dict(), sort_keys=True).encode()).hexdigest()[:16]
        courses.append({"name": spec.name, "file": spec.file or None, "seed": spec.seed, "max_lap_m": spec.max_lap_m,
                        "min_inner_radius_mm": spec.min_inner_radius_mm if spec.seed is not None else None,
                        "lane_length_m": {k: round(v / 1000, 3) for k, v in lane_lengths_mm(track).items()}, "sha256": digest})
    seeds = sorted(s.seed for s in specs if s.seed is not None)
    return {"count": len(courses), "generated_seeds": seed_ranges(seeds) if seeds else "", "courses": courses}


__all__ = ["CourseGenerator", "CourseSpec", "TrackSet", "build_worlds", "course_record", "courses_label", "course_specs", "generated_specs", "held_out_specs", "lap_step_cap",
           "lane_lengths_mm", "parse_seeds", "resolve_track", "seed_ranges", "training_seeds", "COURSES_FILE", "LAP_MARGIN"]


def courses_label(specs: tuple[CourseSpec, ...]) -> str:
    """A short name of a set of courses for directory names: "carolo_alt+gen1000-1031", "5files"."""
    files = [s.name for s in specs if s.seed is None]
    seeds = sorted(s.seed for s in specs if s.seed is not None)
    parts = (files if len(files) <= 3 else [f"{len(files)}files"]) + ([f"gen{seed_ranges(seeds)}"] if seeds else [])
    return "+".join(parts).replace(",", "_")
