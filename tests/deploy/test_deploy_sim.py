"""The simulated HAL: the same runner loop closed-loop on sim time (stand-in simulator)."""

from __future__ import annotations

import json
import math
import sys
import time
import types

import numpy as np
import pytest

import _lane_onnx as lane
from mjxlab_deploy.eyebot.loop import EyeBotRunner, RunConfig
from mjxlab_deploy.eyebot.runner import main
from mjxlab_deploy.hal.sim_eye import SimEye, make_sim_platform


class StandInSim:
    """A straight 1-D lane: forward progress at the commanded speed, lateral drift from the
    steering, a camera frame whose lane lines shift with the lateral offset."""

    def __init__(self, length_mm: float = 1500.0, obstacle_ms: tuple[float, float] | None = None) -> None:
        self.spawns = [(0.0, -30.0), (0.0, 30.0)]
        self.length_mm = length_mm
        self.obstacle_ms = obstacle_ms
        self.resets: list[int] = []
        self.commands: list[tuple[float, float]] = []
        self.t_ms = 0.0
        self.reset(0)
        self.resets.clear()

    @classmethod
    def from_track_file(cls, path, seed=0, **settings):
        sim = cls()
        sim.track, sim.seed, sim.settings = path, seed, settings
        return sim

    def reset(self, spawn_index: int) -> None:
        self.resets.append(spawn_index)
        self.x, self.y = self.spawns[spawn_index]
        self.lin = self.ang = 0.0

    def set_speed(self, lin_mm_s: float, ang_deg_s: float) -> None:
        self.lin, self.ang = lin_mm_s, ang_deg_s
        self.commands.append((lin_mm_s, ang_deg_s))

    def advance(self, ms: float) -> None:
        self.t_ms += ms
        self.x += self.lin * ms / 1000.0
        self.y += 0.01 * self.ang * ms / 1000.0 * self.lin / 150.0

    def gray_frame(self) -> np.ndarray:
        frame = np.full((120, 160), 40, np.uint8)
        shift = int(np.clip(self.y / 5.0, -20, 20))
        frame[:, 28 + shift : 32 + shift] = 220
        frame[:, 128 + shift : 132 + shift] = 220
        return frame

    def psd_front_mm(self) -> int:
        if self.obstacle_ms and self.obstacle_ms[0] <= self.t_ms < self.obstacle_ms[1]:
            return 80
        return 2000

    @property
    def episode_done(self) -> bool:
        return self.x >= self.length_mm or abs(self.y) > 300

    @property
    def progress(self) -> float:
        return min(1.0, self.x / self.length_mm)


@pytest.fixture
def model(tmp_path):
    return lane.lane_model(tmp_path / "lane.onnx")


def test_closed_loop_on_sim_time_runs_faster_than_real_time(model, tmp_path):
    sim = StandInSim(length_mm=1500.0)
    platform = make_sim_platform(sim)
    cfg = RunConfig(models=(model,), mode="eval", episodes=2, telemetry=tmp_path / "t.csv")
    wall = time.perf_counter()
    results = EyeBotRunner(platform, cfg).run()
    wall = time.perf_counter() - wall
    assert sim.resets == [0, 1]  # one episode per spawn, in catalogue order
    assert [r.reason for r in results] == ["done", "done"] and [r.progress for r in results] == [1.0, 1.0]
    steps = sum(r.steps for r in results)
    assert steps == 2 * math.ceil(1500 / 15)  # 150 mm/s * 100 ms = 15 mm per step
    assert sim.t_ms == pytest.approx(steps * 100.0)  # sim time = steps x period, exactly
    assert wall < 0.25 * sim.t_ms / 1000.0  # far faster than the 20 s it simulated
    assert all(lin == 150 for lin, _ in sim.commands if lin) and sim.commands[-1] == (0, 0)


def test_sim_failsafe_and_oswait_advance_sim_time(model):
    sim = StandInSim(length_mm=600.0, obstacle_ms=(500.0, 800.0))
    results = EyeBotRunner(make_sim_platform(sim), RunConfig(models=(model,), mode="eval", episodes=1)).run()
    assert results[0].paused_cycles == 3 and results[0].reason == "done"
    eye = SimEye(StandInSim())
    eye.OSWait(250)
    assert eye.time_s == 0.25 and eye.sim.t_ms == 250.0


def test_cli_sim_end_to_end(model, tmp_path, monkeypatch, capsys):
    made = []

    class Recorder(StandInSim):
        @classmethod
        def from_track_file(cls, path, seed=0, **settings):
            sim = super().from_track_file(path, seed, **settings)
            made.append(sim)
            return sim

    monkeypatch.setitem(sys.modules, "mjxlab_deploy.lanesim", types.SimpleNamespace(LaneSim=Recorder))
    track = tmp_path / "track.yaml"
    track.write_text("stand-in")
    argv = ["--sim", str(track), "--onnx", str(model), "--sim-seed", "4", "--sim-opt", "latency_ms=30",
            "--sim-opt", "noise=low", "--telemetry", str(tmp_path / "t.csv"), "--summary", str(tmp_path / "s.json")]
    assert main(argv) == 0
    sim = made[0]
    assert (sim.track, sim.seed, sim.settings) == (str(track), 4, {"latency_ms": 30, "noise": "low"})
    summary = json.loads((tmp_path / "s.json").read_text())
    assert len(summary["episodes"]) == len(sim.spawns)  # default budget: the spawn catalogue
    assert summary["mean_progress"] == 1.0 and summary["mode"] == "eval"
    assert "mean progress 1.0000" in capsys.readouterr().err


def test_cli_sim_option_is_the_arm_clients_flag_and_the_old_spelling_still_works(model, tmp_path, monkeypatch, capsys):
    made = []

    class Recorder(StandInSim):
        @classmethod
        def from_track_file(cls, path, seed=0, **settings):
            made.append(settings)
            return super().from_track_file(path, seed, **settings)

    monkeypatch.setitem(sys.modules, "mjxlab_deploy.lanesim", types.SimpleNamespace(LaneSim=Recorder))
    track = tmp_path / "track.yaml"
    track.write_text("stand-in")
    argv = ["--sim", str(track), "--onnx", str(model), "--episodes", "1"]
    assert main([*argv, "--sim-option", "latency_ms=30", "--sim-opt", "noise=low"]) == 0
    assert made == [{"latency_ms": 30, "noise": "low"}]
    assert main([*argv, "--sim-option", "latency_ms"]) == 2  # not KEY=VALUE: refused before the HAL starts
    assert "--sim-option must be KEY=VALUE with KEY a Python identifier, got 'latency_ms'" in capsys.readouterr().err
    assert len(made) == 1
