"""The lane-keeping notebook runs top to bottom on CPU and shows its figures.

It is executed the way `pytest --nbmake notebooks/lane_keeping.ipynb` executes it (nbclient, an
ipykernel `python3` kernel, the notebook's folder as working directory), but driven from here so
the test can also look at what came out: the figures the notebook displays and the files it
writes. Outputs go to a temporary folder through `LANE_KEEPING_NOTEBOOK_OUT`; the notebook's
quick-preset training is shortened further through `LANE_KEEPING_NOTEBOOK_OVERRIDES`.
"""

import json
import os
import sys
from pathlib import Path

import nbformat
from nbclient import NotebookClient

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "lane_keeping.ipynb"

# the notebook's training, shortened (4 updates, 3 evaluations, shorter eval episodes): the test checks
# what the notebook shows and writes, not how far the policy gets
SHORT_RUN = "ppo.total_env_steps=8192 loop.eval_every_chunks=2 eval.max_steps=400"
OWN_FIGURES = 5  # track map, clean frames, randomised grid, quick-preset frames, reward terms of the scripted drive
RUN_PNGS = ("plots/learning_curves.png", "plots/diagnostics.png", "eval/last-carolo_default/seed0_failure_histogram.png",
            "eval/last-carolo_default/seed0_trajectories.png")


def test_notebook_is_stored_without_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(not c.outputs and c.execution_count is None for c in code), "clear the notebook's outputs before committing"


def test_notebook_runs_and_shows_its_figures(tmp_path, monkeypatch):
    # One test, not a fixture shared by several: under `pytest -n 2` those could land on two workers
    # and run the notebook twice.
    monkeypatch.setenv("LANE_KEEPING_NOTEBOOK_OUT", str(tmp_path))
    monkeypatch.setenv("LANE_KEEPING_NOTEBOOK_OVERRIDES", SHORT_RUN)
    monkeypatch.setenv("PATH", os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", ""))  # the kernelspec starts `python`
    monkeypatch.delenv("MPLBACKEND", raising=False)  # a non-inline backend would swallow the figures
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()

    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert not [o for o in outputs if o.output_type == "stream" and o.name == "stderr" and "Traceback" in o.text]
    pngs = [o for o in outputs if "image/png" in o.get("data", {})]
    gifs = [o for o in outputs if "image/gif" in o.get("data", {})]
    assert len(pngs) >= OWN_FIGURES + len(RUN_PNGS) and len(gifs) == 1
    assert all(len(o["data"]["image/png"]) > 10_000 for o in pngs)  # base64 of real figures, not empty axes

    runs = sorted((tmp_path / "runs").iterdir())
    assert len(runs) == 1
    run = runs[0]
    for name in RUN_PNGS:
        assert (run / name).stat().st_size > 10_000, name
    assert (run / "eval" / "last-carolo_default" / "rollout_seed0.gif").is_file() and (run / "summary.json").is_file()
    assert any(p.name.isdigit() for p in (run / "checkpoints").iterdir())

    for lane in ("outer", "inner"):
        rows = (tmp_path / f"boxes_{lane}.csv").read_text().splitlines()
        assert rows[0] == "box_id,x1,y1,x2,y2,x3,y3,x4,y4,is_intersection"
        assert rows[-1].endswith(",1") and len(rows) > 20  # boxes, then the intersection


FIELD_GRAPH_NOTEBOOK = NOTEBOOK.parent / "field_graph.ipynb"
# one chunk per phase: 20 steps, the preset's chunk length, so only the step counts differ from the preset
FIELD_GRAPH_SHORT_RUN = " ".join(f"train.{p}.steps=20" for p in ("phase1", "phase2", "phase3a", "phase3b"))
FIELD_GRAPH_FIGURES = 5  # losses, the three views, slots + predicted graph, ground-truth graph, field slice


def test_field_graph_notebook_is_stored_without_outputs():
    nb = nbformat.read(FIELD_GRAPH_NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    assert all(not c.outputs and c.execution_count is None for c in nb.cells if c.cell_type == "code")


def test_field_graph_notebook_runs_and_answers_its_queries(tmp_path, monkeypatch):
    monkeypatch.setenv("FIELD_GRAPH_NOTEBOOK_OUT", str(tmp_path))
    monkeypatch.setenv("FIELD_GRAPH_NOTEBOOK_OVERRIDES", FIELD_GRAPH_SHORT_RUN)
    monkeypatch.setenv("PATH", os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", ""))
    monkeypatch.delenv("MPLBACKEND", raising=False)
    nb = nbformat.read(FIELD_GRAPH_NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(FIELD_GRAPH_NOTEBOOK.parent)}}).execute()

    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    pngs = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(pngs) >= FIELD_GRAPH_FIGURES and all(len(o["data"]["image/png"]) > 5_000 for o in pngs)
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert '"query": "grasp_band"' in text and '"query": "support_chain"' in text
    # the notebook's own check of the grasp band against m g / (2 mu), to the printed digit
    line = next(line for line in text.splitlines() if line.startswith("m g / (2 mu) = "))
    by_hand, queried = (float(part.split()[-2]) for part in line.split(";"))
    assert by_hand == queried
    run = next((tmp_path / "runs").iterdir())
    assert json.loads((run / "phases.json").read_text())  # every phase recorded as done
