"""`python -m onerig adapt`: a rig file in, a model the page loads out; resume, bad input, roles."""
import dataclasses
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from onerig import adapt as ad
from onerig.train.config import TrainConfig
from onerig.export import validate_manifest
from onerig.rigs import load_rig
from onerig.rigs.exporters import export_bvh

FAST = dict(clips=30, frames=60, profile="tiny", minutes=10)


@pytest.fixture(scope="module")
def adapted(tmp_path_factory):
    """R4 exported as a BVH file and adapted with a roles file that moves its chest role."""
    d = tmp_path_factory.mktemp("adapt")
    export_bvh(load_rig("R4"), d / "r4.bvh")
    (d / "roles.json").write_text(json.dumps({"chest": "Spine"}))
    a = ad.Adapt(file=d / "r4.bvh", roles=d / "roles.json", out=d / "user", work=d / "work", **FAST)
    return a, ad.adapt(a)


def test_adapt_writes_a_model_the_page_loads(adapted):
    a, res = adapted
    manifest = json.loads((a.out / "manifest.json").read_text())
    validate_manifest(manifest, "user manifest")
    (m,) = manifest["models"]
    assert m["id"] == res["model"] == "r4-fe-moe-E4" and m["rig"] == "r4" and manifest["default_view"] == ["r4-fe-moe-E4"]
    onnx = (a.out / m["file"]).read_bytes()
    assert hashlib.sha256(onnx).hexdigest() == m["sha256"] and len(onnx) == m["bytes"]
    # E4: warm from R1's shipped core, which it tunes (so the packed model carries its own core)
    assert (m["experiment"], m["start"], m["training"]["core_from"]) == ("E4", "warm-tuned", None)
    run = json.loads((a.work / "r4" / "runs" / m["training"]["run"] / "config.json").read_text())["train"]
    assert run["warm_from"] == str(ad.CORE) and run["experiment"] == "E4"
    # a budget under LONG_MINUTES: the transfer ships its weights' moving average, and the
    # autoencoder trained half the profile's E0 epochs (the tiny profile's 2: 1)
    assert a.minutes < ad.LONG_MINUTES and run["ema"] == ad.SHORT_EMA and run["window_fraction"] == ad.SHORT_WINDOWS
    (e0,) = (a.work / "r4" / "runs").glob("*-E0-sub16-*")
    assert json.loads((e0 / "config.json").read_text())["train"]["epochs"] == 1
    assert manifest["rigs"]["r4"]["rig"]["roles"]["chest"] == "Spine"  # the roles file was applied
    assert 0 <= m["metrics"]["reactive_contact_accuracy"] <= 1 and m["metrics"]["contact_accuracy_ground_truth"] > 0
    assert m["metrics_of"]["pose"] == "drawn"
    assert not (a.work / "r4" / "export").exists()  # the staging folder is gone


def test_adapt_resumes_without_redoing_finished_stages(adapted, monkeypatch):
    a, _ = adapted
    run = a.work / "r4" / "runs"
    before = {p: p.stat().st_mtime_ns for p in run.rglob("checkpoint.pt")}
    onnx = a.out / "r4-fe-moe-E4.onnx"
    t = onnx.stat().st_mtime_ns
    res = ad.adapt(a)  # everything is there: nothing trains or exports again
    assert res["model"] == "r4-fe-moe-E4" and onnx.stat().st_mtime_ns == t
    assert {p: p.stat().st_mtime_ns for p in run.rglob("checkpoint.pt")} == before

    # interrupted during the export: the rerun exports without training again
    state = json.loads((a.work / "r4" / ad.STATE).read_text())
    del state["done"]["export"]
    (a.work / "r4" / ad.STATE).write_text(json.dumps(state))
    import onerig.export as export

    def killed(*args, **kw):
        raise KeyboardInterrupt
    monkeypatch.setattr(export, "export_all", killed)
    with pytest.raises(KeyboardInterrupt):
        ad.adapt(a)
    monkeypatch.undo()
    ad.adapt(a)
    assert {p: p.stat().st_mtime_ns for p in run.rglob("checkpoint.pt")} == before
    assert onnx.stat().st_mtime_ns > t
    assert [m["id"] for m in json.loads((a.out / "manifest.json").read_text())["models"]] == ["r4-fe-moe-E4"]


def test_the_training_recipe_of_a_budget(tmp_path):
    """Short budgets give the transfer the E0's time and average its weights; from LONG_MINUTES
    on the profile's settings stand. A run that has started goes on with its own settings."""
    ae, tr = TrainConfig(rig="R4", experiment="E0", subset=True), TrainConfig(rig="R4", experiment="E4")
    assert (ae.resolved().epochs, tr.resolved().epochs, tr.resolved().lr_step, tr.resolved().window_fraction) == (40, 200, 80, 0.5)
    # a quarter of the windows over twice the epochs, the decay every twice the steps: the profile's windows and decay
    short = {"ema": ad.SHORT_EMA, "window_fraction": ad.SHORT_WINDOWS, "epochs": 400, "lr_step": 160}
    assert ad.training_recipe(5, ae, tr) == {"ae": {"epochs": 20}, "transfer": short}
    tiny = ad.training_recipe(5, dataclasses.replace(ae, profile="tiny"), dataclasses.replace(tr, profile="tiny"))
    assert tiny["ae"] == {"epochs": 1} and tiny["transfer"]["window_fraction"] == ad.SHORT_WINDOWS
    assert ad.training_recipe(ad.LONG_MINUTES, ae, tr) == {"ae": {}, "transfer": {}}
    run = tmp_path / "r-fe-moe-E4-cpu-s2021"
    assert ad._started(run, {"ema": 0.99}) == {"ema": 0.99}  # not started: the budget's
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"train": {"ema": 0.0, "epochs": 40}, "model": {}}))
    assert ad._started(run, {"ema": 0.99}) == {"ema": 0.0}
    assert ad._started(run, {}) == {}


def test_a_larger_budget_trains_a_shortened_transfer_again_and_the_same_budget_does_not(adapted):
    """The transfer's schedule is fitted to the budget (loop.fit_schedule); the tiny profile's
    epochs always fit (its 2 over a quarter of its windows: 8, adapt.training_recipe), so the stage
    record says what a 5-minute run on a slow CPU leaves: 40 of 200 epochs, complete."""
    a, _ = adapted
    state_file = a.work / "r4" / ad.STATE
    state = json.loads(state_file.read_text())
    rec = state["done"]["transfer"]
    assert (rec["epochs"], rec["of"], rec["planned"], rec["minutes"]) == (8, 8, 8, a.minutes)
    run = a.work / "r4" / "runs" / rec["run"] / "checkpoint.pt"
    t = run.stat().st_mtime_ns
    state["done"]["transfer"] = {**rec, "planned": 200}  # shortened to its budget
    state_file.write_text(json.dumps(state))
    ad.adapt(a)  # the same budget: nothing trains again
    assert run.stat().st_mtime_ns == t
    ad.adapt(dataclasses.replace(a, minutes=a.minutes + 1))  # a larger one: trained again from its start
    assert run.stat().st_mtime_ns > t
    rec = json.loads(state_file.read_text())["done"]["transfer"]
    assert (rec["epochs"], rec["of"], rec["planned"], rec["minutes"]) == (8, 8, 8, a.minutes + 1)


def test_new_data_trains_again_and_long_holds_reach_the_data(adapted):
    """Other data settings (here --hold-max) regenerate the data, and the runs trained on the old
    data are not kept: the autoencoder and the transfer train again on the new one."""
    from onerig.data.dataset import config_hash, dataset_path, existing_hash
    from onerig.data.reaching import ReachConfig
    a, _ = adapted
    runs = a.work / "r4" / "runs"
    before = {p.relative_to(runs): p.stat().st_mtime_ns for p in runs.rglob("checkpoint.pt")}
    assert len(before) == 2
    data = dataset_path(a.work / "r4" / "data", "r4")
    rig = load_rig(str(a.work / "r4" / "rig.json"))
    held = ReachConfig(clips=FAST["clips"], frames=FAST["frames"], hold_frames_max=40)
    assert existing_hash(data) != config_hash(rig, held)
    b = dataclasses.replace(a, hold_max=40)
    ad.adapt(b)
    after = {p.relative_to(runs): p.stat().st_mtime_ns for p in runs.rglob("checkpoint.pt")}
    assert after.keys() == before.keys() and all(after[k] > before[k] for k in before)
    assert existing_hash(data) == config_hash(rig, held)  # the data of the long holds
    ad.adapt(b)  # the same settings again: nothing trains
    assert {p.relative_to(runs): p.stat().st_mtime_ns for p in runs.rglob("checkpoint.pt")} == after
    ad.adapt(a)  # back to the thesis's holds for the tests after this one


def test_a_second_rig_joins_the_user_manifest(adapted, tmp_path):
    a, _ = adapted
    export_bvh(load_rig("R2"), tmp_path / "mine.bvh")
    b = ad.Adapt(file=tmp_path / "mine.bvh", out=a.out, work=tmp_path / "work", **FAST)
    ad.adapt(b)
    manifest = json.loads((a.out / "manifest.json").read_text())
    assert sorted(m["id"] for m in manifest["models"]) == ["mine-fe-moe-E4", "r4-fe-moe-E4"]
    assert sorted(manifest["rigs"]) == ["mine", "r4"]
    assert all((a.out / m["file"]).is_file() for m in manifest["models"])


@pytest.mark.parametrize("bad", ["truncated", "roles", "hold"])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, bad):
    export_bvh(load_rig("R4"), tmp_path / "r4.bvh")
    args = [str(tmp_path / "r4.bvh")]
    if bad == "truncated":
        text = (tmp_path / "r4.bvh").read_text()
        (tmp_path / "r4.bvh").write_text(text[:len(text) // 3])
    elif bad == "hold":  # shorter than the thesis's 5 frames: not a long hold
        args += ["--hold-max", "3"]
    else:
        (tmp_path / "roles.json").write_text('{"left_hand": "NoSuchJoint"}')
        args += ["--roles", str(tmp_path / "roles.json")]
    p = subprocess.run([sys.executable, "-m", "onerig", "adapt", *args, "--out", str(tmp_path / "user"),
                        "--work", str(tmp_path / "work"), "--profile", "tiny"], capture_output=True, text=True)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert ("r4.bvh" in lines[0] + str(tmp_path / "roles.json")) if bad != "hold" else "--hold-max" in lines[0]
    assert ("NoSuchJoint" in lines[0]) if bad == "roles" else True
    assert not (tmp_path / "user").exists() and not (tmp_path / "work").exists()


def test_the_data_follow_the_budget_unless_given():
    """Under LONG_MINUTES, 480 thesis clips on the grid; from it on, 960 clips with long holds
    (what the mannequin and the robot need for 80 %), half of them off the grid (what the robot
    needs for 80 % there); --clips / --hold-max / --spawn always win."""
    assert ad.recipe(5) == {"clips": 480, "hold_max": 0, "spawn": "grid"}
    assert ad.recipe(ad.LONG_MINUTES - 0.5) == {"clips": 480, "hold_max": 0, "spawn": "grid"}
    assert ad.recipe(ad.LONG_MINUTES) == ad.recipe(18) == {"clips": 960, "hold_max": 90, "spawn": "mixed"}
    assert ad.recipe(18, clips=300) == {"clips": 300, "hold_max": 90, "spawn": "mixed"}
    assert ad.recipe(18, hold_max=0, spawn="grid") == {"clips": 960, "hold_max": 0, "spawn": "grid"}
    assert ad.recipe(5, clips=960, hold_max=90, spawn="mixed") == {"clips": 960, "hold_max": 90, "spawn": "mixed"}
    with pytest.raises(ad.AdaptError, match="--spawn"):
        ad.adapt(ad.Adapt(file=Path("x.bvh"), spawn="anywhere"))
    # the CLI leaves both unset, so the budget decides
    from onerig.cli import build_parser
    args = build_parser().parse_args(["adapt", "x.bvh", "--minutes", "18"])
    assert (args.clips, args.hold_max, args.spawn) == (None, None, None)
