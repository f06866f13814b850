"""The host loop's promises under a kill: training that finished is on disk before the (possibly
long) final evaluation starts, so a run killed during it resumes with nothing to redo; and a
resumed run's metrics say where it resumed."""

import time
from dataclasses import dataclass

import numpy as np
import pytest

from mjxlab.run.checkpoint import Checkpointer
from mjxlab.run.loop import LoopConfig, Trainable, checkpoint_dir, run_loop
from mjxlab.run import plots
from mjxlab.run.rundir import RunDir, read_jsonl


@dataclass
class NoConfig:
    task: str = "none"


def counting_trainable(total: int = 30, per_chunk: int = 10) -> Trainable:
    return Trainable(
        init=lambda: {"n": np.int64(0)},
        chunk=lambda s: ({"n": s["n"] + per_chunk}, {"loss": np.float32(1.0)}),
        steps=lambda s: int(s["n"]),
        total_steps=total,
        chunk_steps=per_chunk,
        step_unit="env_steps",
        checkpoint_tree=lambda s: s,
        restore=lambda s, tree: {"n": np.int64(tree["n"])},
    )


def test_the_last_chunk_is_checkpointed_before_the_final_evaluation_runs(tmp_path):
    run = RunDir.create(tmp_path, "loop", NoConfig())
    seen = {}

    def evaluate(state, chunk_index):
        if int(state["n"]) == 30:  # the final evaluation: what would a kill now leave on disk?
            seen["latest_checkpoint"] = Checkpointer(checkpoint_dir(run)).latest_step()
        return {"eval/score": float(state["n"])}

    loop = LoopConfig(eval_every_chunks=0, checkpoint_every_chunks=100, progress_bar=False)
    _, summary = run_loop(counting_trainable(), loop, run, evaluate)
    assert seen["latest_checkpoint"] == 30
    assert summary["eval/score"] == 30.0
    # resumed after that kill: nothing left to train, the final state is evaluated once
    _, again = run_loop(counting_trainable(), loop, run, evaluate, resume=True)
    assert again["env_steps"] == 30 and again["eval/score"] == 30.0


def test_a_resumed_run_marks_where_its_training_episodes_start_afresh(tmp_path):
    run = RunDir.create(tmp_path, "loop", NoConfig())
    loop = LoopConfig(eval_every_chunks=0, checkpoint_every_chunks=1, progress_bar=False)
    killed = counting_trainable(total=50)
    inner = killed.chunk

    def chunk(s):
        if int(s["n"]) == 20:
            raise KeyboardInterrupt  # Ctrl-C during the third chunk
        return inner(s)

    with pytest.raises(KeyboardInterrupt):
        run_loop(killed._replace(chunk=chunk), loop, run, None)
    run_loop(counting_trainable(total=50), loop, run, None, resume=True)
    rows = read_jsonl(run.metrics_file)
    assert [r["env_steps"] for r in rows] == [10, 20, 30, 40, 50]
    # only the first row after the resume says so, with the checkpoint's step; the plot draws its line there
    assert [r.get("resumed_from") for r in rows] == [None, None, 20, None, None]
    assert plots._resumes(rows, "env_steps") == [20]


def test_a_run_stopped_by_its_time_limit_resumes_with_nothing_to_train(tmp_path):
    run = RunDir.create(tmp_path, "loop", NoConfig())
    loop = LoopConfig(eval_every_chunks=0, checkpoint_every_chunks=100, progress_bar=False, time_limit_s=0.05)
    chunks = []
    slow = counting_trainable(total=50)
    inner = slow.chunk

    def chunk(s):
        chunks.append(int(s["n"]))
        time.sleep(0.1)  # past the limit after the first chunk
        return inner(s)

    evaluate = lambda state, chunk_index: {"eval/score": float(state["n"])}  # noqa: E731
    _, summary = run_loop(slow._replace(chunk=chunk), loop, run, evaluate)
    assert summary["env_steps"] == 10 and summary["stopped_at_time_limit_s"] == 0.05 and chunks == [0]
    _, again = run_loop(slow._replace(chunk=chunk), loop, run, evaluate, resume=True)
    # the limit counts the run's wall clock, not the call's: nothing more is trained, the last state is evaluated
    assert chunks == [0] and again["env_steps"] == 10 and again["eval/score"] == 10.0
    assert again["stopped_at_time_limit_s"] == 0.05


def test_a_kill_between_a_checkpoint_and_its_metrics_row_loses_no_row(tmp_path, monkeypatch):
    from mjxlab.run.rundir import MetricsLogger

    run = RunDir.create(tmp_path, "loop", NoConfig())
    loop = LoopConfig(eval_every_chunks=0, checkpoint_every_chunks=1, progress_bar=False)
    write_row = MetricsLogger.log

    def killed_at_20(self, step, metrics):
        if step == 20:
            raise SystemExit("killed")  # the checkpoint at 20 is on disk, its row is not
        write_row(self, step, metrics)

    monkeypatch.setattr(MetricsLogger, "log", killed_at_20)
    with pytest.raises(SystemExit):
        run_loop(counting_trainable(total=40), loop, run, None)
    assert [r["env_steps"] for r in read_jsonl(run.metrics_file)] == [10]
    monkeypatch.setattr(MetricsLogger, "log", write_row)
    run_loop(counting_trainable(total=40), loop, run, None, resume=True)
    rows = read_jsonl(run.metrics_file)
    assert [r["env_steps"] for r in rows] == [10, 20, 30, 40]
    assert rows[1]["loss"] == 1.0  # the row the kill cut off, with what the chunk measured
