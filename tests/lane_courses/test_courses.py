"""Training on a distribution of courses and evaluating on held-out ones (issue 13, bullets 3-4).

Small on purpose: one env of 3 tiny courses (a shipped file and two generated seeds) at a 20x16
camera and 20 mm texels, shared by the module; a handful of compilations.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxlab import config as config_lib
from mjxlab import jobs
from mjxlab.errors import ConfigError
from mjxlab.envs import wrap_for_training
from mjxlab.run.rundir import RunDir
from mjxlab.tasks.lane_keeping import course_gen
from mjxlab.tasks.lane_keeping import courses as courses_lib
from mjxlab.tasks.lane_keeping import evaluate as eval_lib
from mjxlab.tasks.lane_keeping import job
from mjxlab.tasks.lane_keeping.courses import CourseGenerator, CourseSpec, TrackSet
from mjxlab.tasks.lane_keeping.env import LaneEnvConfig, LaneKeepingEnv
from mjxlab_deploy.lanesim.camera import CameraSpec
from mjxlab_deploy.lanesim.track import Track

TINY = dict(backend="kinematic", camera=CameraSpec(width=20, height=16), texel_mm=20.0)
SET = TrackSet(files=("carolo_alt",), generate=CourseGenerator(count=2, first_seed=5))


@pytest.fixture(scope="module")
def env():
    return LaneKeepingEnv(LaneEnvConfig(**TINY, tracks=SET))


# ----------------------------------------------------------------------------- config


def test_env_tracks_config_shape_and_errors():
    cfg = config_lib.build(job.Config, {"task": "lane_keeping"},
                           ["env.tracks.files=[carolo_default]", "env.tracks.generate.count=3", "env.tracks.generate.first_seed=10"])
    specs = courses_lib.course_specs(cfg.env.track, cfg.env.tracks)
    assert [s.name for s in specs] == ["carolo_default", "gen10", "gen11", "gen12"]
    assert hash(cfg)  # frozen and hashable: the env cache's key
    # empty: env.track alone, as before
    assert courses_lib.course_specs("carolo_alt", TrackSet()) == (CourseSpec(file=str(courses_lib.resolve_track("carolo_alt"))),)
    with pytest.raises(ConfigError, match="env.track='carolo_alt' and env.tracks"):
        courses_lib.course_specs("carolo_alt", SET)
    with pytest.raises(FileNotFoundError, match="env.tracks.files='nope'"):
        courses_lib.course_specs("default", TrackSet(files=("nope",)))
    with pytest.raises(ConfigError, match="env.tracks.generat"):
        config_lib.build(job.Config, {"task": "lane_keeping"}, ["env.tracks.generat.count=3"])
    assert config_lib.load_config("configs/lane_keeping_courses_quick.yaml").env.tracks.generate.count == 64


def test_seed_ranges_and_refusal_of_trained_seeds(tmp_path):
    assert courses_lib.parse_seeds("1000-1003,7") == (1000, 1001, 1002, 1003, 7)
    with pytest.raises(ConfigError, match="--generate '10-2'"):
        courses_lib.parse_seeds("10-2")
    cfg = config_lib.build(job.Config, {"task": "lane_keeping"}, ["env.tracks.generate.count=64"])
    run = RunDir.create(tmp_path, "courses", cfg)
    request = jobs.build_request(job.EvalRequest, ["--generate", "60-70", "--tracks", "carolo_alt"], "lane_keeping eval")
    assert request.tracks == ("carolo_alt",) and request.generate == "60-70"
    with pytest.raises(ConfigError, match=r"trained on seed\(s\) 60, 61, 62, 63; pick seeds outside 0-63"):
        job.evaluation_courses(run, cfg, request)
    # seeds the run recorded in courses.json count too
    (run.path / courses_lib.COURSES_FILE).write_text(json.dumps({"courses": [{"seed": 1000}]}))
    with pytest.raises(ConfigError, match="1000"):
        job.evaluation_courses(run, cfg, dataclasses.replace(request, generate="1000-1001"))
    held_out = job.evaluation_courses(run, cfg, dataclasses.replace(request, generate="2000-2001"))
    assert [s.name for s in held_out] == ["carolo_alt", "gen2000", "gen2001"]
    assert courses_lib.courses_label(held_out) == "carolo_alt+gen2000-2001"


def test_curves_tighter_than_the_rule_are_one_key_and_held_out_courses_are_drawn_the_same_way(tmp_path):
    cfg = config_lib.build(job.Config, {"task": "lane_keeping"},
                           ["env.tracks.generate.count=2", "env.tracks.generate.min_inner_radius_mm=150"])
    specs = courses_lib.course_specs(cfg.env.track, cfg.env.tracks)
    tracks = [spec.load() for spec in specs]
    for track in tracks:  # each breaks the Carolo-Cup rule and passes the run's own
        assert any("below the minimum" in p for p in course_gen.check_course(track, course_gen.CourseRules()))
        assert course_gen.check_course(track, course_gen.CourseRules(min_inner_radius=150.0)) == []
    assert [c["min_inner_radius_mm"] for c in courses_lib.course_record(specs, tracks)["courses"]] == [150.0, 150.0]
    run = RunDir.create(tmp_path, "tight", cfg)
    request = jobs.build_request(job.EvalRequest, ["--generate", "1000-1001", "--tracks", "carolo_alt"], "lane_keeping eval")
    held_out = job.evaluation_courses(run, cfg, request)
    assert [s.min_inner_radius_mm for s in held_out if s.seed is not None] == [150.0, 150.0]
    with pytest.raises(ConfigError, match=r"env.tracks.generate.min_inner_radius_mm=0.0: .* must be > 0 mm"):
        courses_lib.course_specs("default", TrackSet(generate=CourseGenerator(count=1, min_inner_radius_mm=0.0)))


def test_lap_step_cap_fits_a_lap_and_keeps_1500_on_shipped_tracks():
    for name in ("carolo_default", "carolo_alt"):
        track = Track.load(courses_lib.resolve_track(name))
        assert courses_lib.lap_step_cap(track, 1500, 150.0, 100.0) == 1500
    long = CourseSpec(seed=5).load()
    longest = max(courses_lib.lane_lengths_mm(long).values())
    cap = courses_lib.lap_step_cap(long, 1500, 150.0, 100.0)
    assert cap == int(np.ceil(1.25 * longest / 15.0)) > 1500


# ----------------------------------------------------------------------------- env


def test_stacked_courses_render_and_box_like_each_alone(env):
    assert env.num_courses == 3 and env.spawns.shape[0] == 3
    alone = LaneKeepingEnv(LaneEnvConfig(**TINY), courses=(env.course_specs[2],))
    for spawn in (0, 7):
        stacked = env.reset_at(jax.random.PRNGKey(1), jnp.asarray(spawn), 2)
        single = alone.reset_at(jax.random.PRNGKey(1), jnp.asarray(spawn), 0)
        np.testing.assert_array_equal(np.asarray(stacked.obs), np.asarray(single.obs))
        assert float(stacked.obs.std()) > 0.01  # a real floor, not a padded texture
        step_s = env.step(stacked, jnp.asarray([0.2]))
        step_1 = alone.step(single, jnp.asarray([0.2]))
        assert float(step_s.reward) == float(step_1.reward)
        np.testing.assert_array_equal(np.asarray(step_s.obs), np.asarray(step_1.obs))


def test_courses_built_in_worker_processes_equal_those_built_here(env):
    specs = env.course_specs
    there = courses_lib.build_worlds(specs, TINY["camera"], TINY["texel_mm"], workers=2)
    assert [w.track.name for w in there] == [w.track.name for w in env.courses]  # specs' order kept
    for here, built in zip(env.courses, there):
        assert all(np.array_equal(a, b) for a, b in zip(here.camera.texture.levels, built.camera.texture.levels))
        assert np.array_equal(here.spawns, built.spawns)


def test_each_env_draws_its_course_at_reset(env):
    wrapped = wrap_for_training(env)
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 48))
    course = np.asarray(state.info["course"])
    assert set(course.tolist()) == {0, 1, 2}
    spawns = np.asarray(state.info["spawn"])
    counts = np.asarray(env.course_num_spawns)
    assert (spawns < counts[course]).all()
    # the spawn pose is the drawn course's own
    x, y, _ = jax.vmap(env.pose)(state)
    for i in range(6):
        s = env.courses[course[i]].spawns[spawns[i]]
        assert (float(x[i]), float(y[i])) == pytest.approx((s[0], s[1]), abs=1e-2)


# ----------------------------------------------------------------------------- evaluation


def test_box_segment_types_of_the_shipped_track():
    world = LaneKeepingEnv(LaneEnvConfig(**TINY)).world
    types = eval_lib.box_segment_types(world)
    names = {eval_lib.SEGMENT_TYPES[t] for lane in types for t in lane}
    assert {"straight", "crossing", "zebra", "curve_r<1m"} <= names  # carolo_default: 500-850 mm corners
    assert all(len(t) == len(world.track.boxes(lane)) for t, lane in zip(types, world.lane_names))


def test_rollout_over_courses_per_course_caps_summary_and_gallery(env, tmp_path):
    caps = tuple(courses_lib.lap_step_cap(s.load(), 10, 150.0, 100.0) for s in env.course_specs)
    assert caps[0] < caps[1]  # carolo_alt is shorter than the generated courses
    short = (30, 40, 50)
    capped = LaneKeepingEnv(LaneEnvConfig(**TINY, tracks=SET), max_steps=short)
    policy = lambda params, obs: jnp.zeros((obs.shape[0], 1))  # noqa: E731  straight ahead: leaves the lane somewhere
    episodes = jax.device_get(jax.jit(eval_lib.make_rollout(capped, policy, 1, capped.max_steps, 5))(None, jax.random.PRNGKey(0)))
    assert len(episodes["course"]) == sum(len(w.spawns) for w in capped.courses)
    for c, cap in enumerate(short):
        assert episodes["steps"][episodes["course"] == c].max() <= cap
    names = [s.name for s in capped.course_specs]
    summary = eval_lib.summarize_courses(episodes, capped.courses, names)
    assert [c["course"] for c in summary["per_course"]] == names
    assert summary["episodes"] == sum(c["episodes"] for c in summary["per_course"])
    failed = int(np.sum((episodes["departed"] > 0.5) | (episodes["stuck"] > 0.5)))
    assert sum(summary[f"departures/{t}"] for t in eval_lib.SEGMENT_TYPES) == failed
    assert summary["departures/straight_boxes_driven"] > 0
    path = tmp_path / "gallery.png"
    eval_lib.plot_course_gallery(capped.courses, episodes, summary, path)
    assert path.stat().st_size > 10_000
