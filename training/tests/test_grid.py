"""The experiment grid (onerig.train.grid) and its tables (onerig.eval.grid): the plan covers
the thesis's E0-E5 over every technique x MoGen x clustering layer; a tiny grid on a local Ray
instance, one task killed mid-run, reports it, goes on, and a rerun completes it."""
import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from onerig.eval.grid import holm
from onerig.models import REGISTRY
from onerig.train.checkpoint import CHECKPOINT, KILL_MID_WRITE, load_checkpoint
from onerig.train.config import TrainConfig
from onerig.train.grid import plan, select

TRAINING = Path(__file__).resolve().parents[1]
# a checkpoint after every epoch (loop.CHECKPOINT_SECONDS), so a run can be killed at a chosen one
ENV = {**os.environ, "PYTHONPATH": str(TRAINING), "ONERIG_CHECKPOINT_SECONDS": "0"}


def test_plan_is_the_thesis_grid_in_dependency_order():
    jobs = plan(TrainConfig(profile="tiny"), [2021, 7])
    assert len(jobs) == 2 * (10 + 16 * 13) and len(REGISTRY) == 16
    names = {j.name: j for j in jobs}
    seen = set()
    for j in jobs:  # every run after the runs it needs, which are in the plan
        assert set(j.needs) <= seen, j.name
        seen.add(j.name)
    for m in REGISTRY:
        for s in (2021, 7):
            assert f"R1-{m}-E1-tiny-s{s}" in names
            for rig in ("R2", "R3", "R4", "R5"):
                for e in ("E2", "E3", "E4"):
                    assert f"{rig}-{m}-{e}-tiny-s{s}" in names
    e3 = names["R3-fc-in-vae-lstm-E3-tiny-s7"].cfg
    assert e3.warm_from.endswith("R1-fc-in-vae-lstm-E1-tiny-s7") and e3.ae_from.endswith("R3-fe-moe-E0-sub16-tiny-s7")
    fs = names["R2-fs-lstm-E4-tiny-s2021"]
    assert fs.cfg.ae_from is None and fs.needs == ("R1-fs-lstm-E1-tiny-s2021",)
    assert names["R2-fs-lstm-E2-tiny-s2021"].cfg.ae_from.endswith("R2-fs-moe-E0-sub16-tiny-s2021")
    got = [j.name for j in select(jobs, ["R2-fc-cat-dec-moe-E3-*-s7"])]
    assert got == ["R1-fe-moe-E0-tiny-s7", "R2-fe-moe-E0-sub16-tiny-s7", "R1-fc-cat-dec-moe-E1-tiny-s7",
                   "R2-fc-cat-dec-moe-E3-tiny-s7"]


def test_holm_adjusts_a_family_step_down():
    # sorted 0.01, 0.02, 0.04 of m = 3 (None does not count): 0.03, 0.04, max(0.04, 0.04)
    assert holm([0.04, None, 0.01, 0.02]) == pytest.approx([0.04, None, 0.03, 0.04], abs=1e-12)
    assert holm([0.9, 0.6]) == [1.0, 1.0] and holm([]) == []


@pytest.fixture(scope="module")
def data(datasets):
    """Tiny datasets of R1 and R2, made by the real generator."""
    return datasets(("R1", "R2"), clips=8, frames=30)


def test_tiny_grid_with_a_killed_task_goes_on_and_a_rerun_completes_it(data, tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "results"
    cmd = [sys.executable, "-m", "onerig", "grid", "--profile", "tiny", "--cpus", "2", "--data", str(data),
           "--runs", str(runs), "--out", str(out), "--only", "R2-fe-lstm-E3-*", "R2-fe-moe-E2-*"]
    killed = "R1-fe-lstm-E1-tiny-s2021"
    # the worker training it kills itself (SIGKILL) half way through writing its epoch-2
    # checkpoint: epoch 1's is whole, so the rerun resumes from it
    r = subprocess.run(cmd, env={**ENV, KILL_MID_WRITE: f"{killed}:2"}, capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr[-3000:]
    lines = r.stderr.splitlines()
    assert any(re.search(rf"\] {killed}: FAILED: its worker died", x) for x in lines), r.stderr[-3000:]
    assert any("R2-fe-lstm-E3-tiny-s2021: skipped (needs " + killed in x for x in lines), r.stderr[-3000:]
    # the grid went on: the runs that do not need the killed one finished and were evaluated
    assert (runs / "R2-fe-moe-E2-tiny-s2021" / "eval-test.json").exists()
    assert "| R2 | fe-moe |" in (out / "grid.md").read_text()
    assert load_checkpoint(runs / killed / CHECKPOINT)["epoch"] == 1 and not (runs / killed / "metrics.json").exists()
    e0 = runs / "R1-fe-moe-E0-tiny-s2021" / CHECKPOINT
    before = e0.stat().st_mtime_ns

    r = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "R1-fe-moe-E0-tiny-s2021: already trained" in r.stderr and e0.stat().st_mtime_ns == before
    assert re.search(rf"\] {killed}: trained in", r.stderr), r.stderr[-3000:]
    with open(runs / killed / "loss.csv") as f:  # each epoch once: resumed, not redone or lost
        assert [row["epoch"] for row in csv.DictReader(f)] == ["1", "2"]
    for name in (killed, "R2-fe-lstm-E3-tiny-s2021", "R2-fe-moe-E2-tiny-s2021"):
        assert json.loads((runs / name / "eval-test.json").read_text())["run"] == name
    assert "grid: 5 of 5 runs done" in r.stderr.strip().splitlines()[-1]
    grid = json.loads((out / "grid.json").read_text())
    assert {x["run"] for x in grid["runs"]} == {killed, "R2-fe-lstm-E3-tiny-s2021", "R2-fe-moe-E2-tiny-s2021"}
    # results --grid: the same runs' tables again (from the cached evaluations) and the plots
    r = subprocess.run([sys.executable, "-m", "onerig", "results", "--grid", "--profile", "tiny", "--runs", str(runs),
                        "--data", str(data), "--out", str(tmp_path / "again"), "--img", str(tmp_path / "img")],
                       env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "again" / "grid.md").read_text().startswith("# The experiment grid")
    assert all((tmp_path / "img" / f"grid-{q}.png").stat().st_size > 1000 for q in ("rq1", "rq2"))


def fake(model: str, rig: str, experiment: str, recon: list, contact: list) -> dict:
    """An evaluation answer (run_metrics) with the fields the grid's tables read."""
    loop = {"clips": len(recon), "reconstruction": sum(recon) / len(recon), "position_error_m": 0.1,
            "rotation_error_rad": 0.1, "contact_accuracy": sum(contact) / len(contact),
            "per_clip_reconstruction": recon}
    return {"run": f"{rig}-{model}-{experiment}", "closed_loop": loop, "one_step": {"reconstruction": 0.01},
            "reactive": {"contact_accuracy": loop["contact_accuracy"], "per_clip_contact_accuracy": contact},
            "parameters": 10, "flops_per_step": 2e6, "final": {"adv": 0.25},
            "train": {"rig": rig, "model": model, "experiment": experiment, "seed": 2021, "profile": "grid"}}


def test_grid_tables_test_the_right_direction_and_label_fs_as_e5(tmp_path):
    from onerig.eval.grid import write_grid
    good, bad = [0.01 * i for i in range(1, 13)], [1 + 0.01 * i for i in range(1, 13)]
    hit, miss = [1.0] * 12, [0.0] * 6 + [1.0] * 6
    runs = [fake("fe-moe", "R1", "E1", good, hit), fake("fe-lstm", "R1", "E1", bad, miss),
            fake("fs-moe", "R1", "E1", bad, miss), fake("fe-moe", "R2", "E2", bad, miss),
            fake("fe-moe", "R2", "E3", good, hit), fake("fe-moe", "R2", "E4", bad, miss)]
    write_grid(runs, tmp_path, plots=False)
    md = (tmp_path / "grid.md").read_text()
    # MoE's reconstruction is lower on every clip: one-sided p small, a win after Holm's correction
    rq1 = next(x for x in md.splitlines() if x.startswith("| 2021 | R1 | E1 | fe |"))
    assert rq1.count(" *") == 2, rq1
    t = json.loads((tmp_path / "grid.json").read_text())
    e3, e4 = (next(r for r in t["rq2"] if r["experiment"] == e) for e in ("E3", "E4"))
    assert e3["p_recon_holm"] < 0.05 and e3["p_contact_holm"] < 0.05  # warm beats cold
    assert e4["p_recon"] > 0.3  # the same clips as cold: no win
    assert "| 2021 | R1 | E5/E1 | moe |" in md  # FS against FE, labelled E5
    assert "MoE beats LSTM after Holm's correction on reconstruction in 1 and on contact in 1 of 1 pairs." in md
