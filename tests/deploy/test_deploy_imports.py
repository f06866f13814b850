"""``mjxlab_deploy`` stands alone: no JAX/flax/mujoco/torch/onnx, and its CLI runs as a process."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time

import _lane_onnx as lane

BLOCKED = ("jax", "jaxlib", "flax", "mujoco", "mujoco_mjx", "torch", "onnx", "brax")

IMPORT_ALL = f"""
import importlib, json, pkgutil, sys
BLOCKED = {BLOCKED!r}

class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked on the robot: {{name}}")
        return None

sys.meta_path.insert(0, Block())
import mjxlab_deploy
def fail(name):
    raise ImportError(f"cannot import {{name}}")
names = [m.name for m in pkgutil.walk_packages(mjxlab_deploy.__path__, "mjxlab_deploy.", onerror=fail)]
for name in names:
    importlib.import_module(name)
print(json.dumps({{"modules": names, "leaked": sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)}}))
"""


def test_every_module_imports_without_the_training_stack(deploy_env):
    out = subprocess.run([sys.executable, "-c", IMPORT_ALL], env=deploy_env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    for needed in ("mjxlab_deploy.lane_policy", "mjxlab_deploy.eyebot.runner", "mjxlab_deploy.hal.fake_eye",
                   "mjxlab_deploy.hal.sim_eye"):
        assert needed in report["modules"]
    assert report["leaked"] == []


def test_cli_dry_run_as_a_process(tmp_path, deploy_env):
    model = lane.lane_model(tmp_path / "lane.onnx")
    tel = tmp_path / "t.csv"
    cmd = [sys.executable, "-m", "mjxlab_deploy.eyebot.runner", "--hal", "fake", "--onnx", str(model),
           "--mode", "eval", "--episodes", "1", "--max-steps", "5", "--period-ms", "20", "--telemetry", str(tel)]
    out = subprocess.run(cmd, env=deploy_env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    rows = list(csv.DictReader(open(tel)))
    assert len(rows) == 5 and all(abs(float(r["jitter_ms"])) < 15 for r in rows)  # real clock, 20 ms period
    assert "episode 0 eval lane.onnx: 5 steps" in out.stderr


def test_sigint_to_the_process_stops_it_cleanly(tmp_path, deploy_env):
    model = lane.lane_model(tmp_path / "lane.onnx")
    tel = tmp_path / "t.csv"
    cmd = [sys.executable, "-m", "mjxlab_deploy.eyebot.runner", "--hal", "fake", "--onnx", str(model),
           "--mode", "eval", "--episodes", "1", "--period-ms", "10", "--telemetry", str(tel)]
    proc = subprocess.Popen(cmd, env=deploy_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not tel.exists() or tel.read_text().count("\n") < 4):
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "stopped by SIGINT (Ctrl-C). Motors stopped." in err
    assert "Traceback" not in err
