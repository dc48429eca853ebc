"""Closed-loop evaluation and the metrics, on the real generator's data and a tiny model."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from onerig.data.features import costs_from_pose
from onerig.data.reaching import ReachConfig
from onerig.eval import closed_loop, delayed, evaluate, metrics, target_events
from onerig.models import build
from onerig.rigs import load_rig


@pytest.fixture(scope="module")
def data(datasets):
    return datasets(("R4",), clips=30, frames=90), load_rig("R4")


def _model(rig, path):
    from onerig.data.dataset import load_dataset
    d = load_dataset(path)
    torch.manual_seed(0)
    m = build("fe-moe", rig.num_joints, rig.selected_joints, rig.key_joints)
    m.set_stats(d["mean"], d["std"])
    return m, torch.from_numpy(d["X"][:4])


def test_ground_truth_scores_perfectly_against_itself(data):
    d, rig = data
    res = evaluate(None, d / "R4.npz", "train")
    cl = res["closed_loop"]
    assert cl["reconstruction"] == 0 and cl["position_error_m"] == 0
    assert cl["targets"] > 0 and cl["contact_accuracy"] == cl["contact_accuracy_ground_truth"] > 0.3
    assert cl["foot_skating"] == 0 and cl["bone_length_error_m"] < 1e-6
    assert cl["closest_approach_m"] < 0.1  # the median target is touched
    # a hand frozen at its first pose misses what it never approaches
    x = load_dataset_x(d / "R4.npz")
    still = np.repeat(x[:, :1], x.shape[1], 1)
    ms = metrics(rig, still, x, 60.0, np.zeros(x.shape[-1]), np.ones(x.shape[-1]), 0.1)
    assert ms["contact_accuracy"] < cl["contact_accuracy"] and ms["missed_while_approaching"] < 0.2
    assert all(v[0] == v[1] < 1 for v in cl["distance_left_after_frames"].values())  # the hands approach
    late = res["contact_accuracy_when_late"]  # on time scores the same; far too late cannot touch
    assert late["0"] == cl["contact_accuracy"] and late["15"] < 0.5 * late["0"]


def load_dataset_x(path):
    from onerig.data.dataset import load_dataset
    return load_dataset(path)["X"]


def test_delayed_clips_are_the_clip_late():
    x = np.arange(2 * 6 * 3, dtype=np.float32).reshape(2, 6, 3)
    y = delayed(x, 2)
    assert np.array_equal(y[:, 2:], x[:, :4]) and np.array_equal(y[:, :2], x[:, :1].repeat(2, 1))
    assert delayed(x, 0) is x


def test_closed_loop_feeds_back_recomputed_costs(data):
    d, rig = data
    m, x = _model(rig, d / "R4.npz")
    y = closed_loop(m, x)
    assert torch.equal(y[:, 0], x[:, 0]) and torch.isfinite(y).all()
    sl = m.sl
    # the targets come from the clip, the costs from the model's own decoded pose
    assert torch.equal(y[:, 1:, sl["V"]][..., :36], x[:, 1:, sl["V"]][..., :36])
    rec = costs_from_pose(y[:, 1:, sl["S"]], y[:, 1:, sl["V"]], rig.num_joints, rig.key_joints)
    torch.testing.assert_close(y[:, 1:, sl["cost"]], rec)
    # a moved target takes effect through the recomputed cost
    moved = x.clone()
    moved[:, :, sl["V"].start:sl["V"].start + 3] += 0.3  # left hand target 30 cm along +X
    y2 = closed_loop(m, moved)
    assert not torch.allclose(y2[:, 2:, sl["S"]], y[:, 2:, sl["S"]])


def test_target_events_from_a_hand_made_pattern():
    home = np.zeros((2, 3))
    tp = np.zeros((1, 20, 2, 3))
    tp[0, 3:8, 0] = [1, 0, 0]  # left: one target 3..8
    tp[0, 8:12, 0] = [0, 1, 0]  # then another straight after (a new spawn)
    tp[0, 15:20, 1] = [0, 0, 1]  # right: one until the clip's end
    assert target_events(tp, home) == [(0, 0, 3, 8), (0, 0, 8, 12), (0, 1, 15, 20)]


def test_metrics_see_a_pose_error(data):
    d, rig = data
    from onerig.data.dataset import load_dataset
    dd = load_dataset(d / "R4.npz")
    x = dd["X"][:3]
    bad = x.copy()
    j = rig.num_joints
    bad[:, 1:, 8:8 + 3 * j] += 0.05  # every joint 5 cm off along x, y and z
    m = metrics(rig, bad, x, 60.0, dd["mean"], dd["std"], 0.1)
    assert abs(m["position_error_m"] - 0.05 * 3 ** 0.5) < 1e-5 and m["reconstruction"] > 0


def test_eval_cli_on_a_trained_tiny_run(data, tmp_path):
    d, rig = data
    runs = tmp_path / "runs"
    r = subprocess.run([sys.executable, "-m", "onerig", "train", "--rig", "R4", "--profile", "tiny",
                        "--data", str(d), "--runs", str(runs)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    run = next(runs.iterdir())
    r = subprocess.run([sys.executable, "-m", "onerig", "eval", str(run), "--data", str(d), "--split", "train",
                        "--max-clips", "3", "--stability", "300"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    res = json.loads((run / "eval-train.json").read_text())
    assert res["closed_loop"]["finite"] and res["parameters"] > 1e6 and res["flops_per_step"] > 1e6
    assert 0 <= res["reactive"]["contact_accuracy"] <= 1 and len(res["reactive"]["per_clip_contact_accuracy"]) == 3
    assert "reactive closed loop: contact accuracy" in r.stdout
    st = res["stability"]
    assert st["frames"] == 300 and st["finite"] and st["target_blocks"] >= 1
    assert "one_step" in res and res["one_step"]["reconstruction"] < res["closed_loop"]["reconstruction"] * 10


def test_train_cli_subset_trains_the_e0_on_the_16_percent_subset(data, tmp_path):
    """`train --experiment E0 --subset` is the autoencoder an E2-E4 run starts from: its run is
    named -sub16 and its config says so (without the flag: the whole train split)."""
    d, rig = data
    runs = tmp_path / "runs"
    for extra in ([], ["--subset"]):
        r = subprocess.run([sys.executable, "-m", "onerig", "train", "--rig", "R4", "--profile", "tiny", "--experiment",
                            "E0", "--data", str(d), "--runs", str(runs), *extra], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in runs.iterdir())
    assert names == ["R4-fe-moe-E0-sub16-tiny-s2021", "R4-fe-moe-E0-tiny-s2021"], names
    cfg = json.loads((runs / names[0] / "config.json").read_text())["train"]
    assert cfg["subset"] is True
    assert json.loads((runs / names[1] / "config.json").read_text())["train"]["subset"] is False


def test_flop_count_includes_the_lstm():
    """The FLOP counter must see the LSTM's matmuls (oneDNN's fused kernel hides them): FE-LSTM
    counts at least 2 * 4h * (in + h) per layer plus its output layer."""
    from onerig.eval import complexity
    rig = load_rig("R1")
    m = build("fe-lstm", rig.num_joints, rig.selected_joints, rig.key_joints)
    h, n_in = 256, 8 + 256 + 128  # phase + latent + CostEnc output
    lstm_flops = 2 * 4 * h * ((n_in + h) + 3 * (h + h)) + 2 * h * m.mogen.out.out_features
    assert complexity(m)["flops_per_step"] >= lstm_flops


def test_results_cache_follows_the_checkpoint(data, tmp_path):
    from onerig.eval.results import run_metrics
    from onerig.train.config import TrainConfig
    from onerig.train.loop import CHECKPOINT, train
    d, rig = data
    run = train(TrainConfig(rig="R4", profile="tiny", data=str(d), runs=str(tmp_path)), progress=False)
    first = run_metrics(run, str(d))
    cached = json.loads((run / "eval-test.json").read_text())
    cached["closed_loop"]["contact_accuracy"] = -1.0  # a marker: read back only while the checkpoint is unchanged
    (run / "eval-test.json").write_text(json.dumps(cached))
    assert run_metrics(run, str(d))["closed_loop"]["contact_accuracy"] == -1.0
    ck = torch.load(run / CHECKPOINT, weights_only=True)
    ck["model"]["dec.l3.bias"] += 0.5  # "retrained"
    torch.save(ck, run / CHECKPOINT)
    again = run_metrics(run, str(d))
    assert again["closed_loop"]["contact_accuracy"] >= 0
    assert again["closed_loop"]["reconstruction"] != first["closed_loop"]["reconstruction"]
    # an evaluation of an older metric version is redone, for the same checkpoint
    again["eval_version"] -= 1
    again["closed_loop"]["contact_accuracy"] = -1.0
    (run / "eval-test.json").write_text(json.dumps(again))
    redone = run_metrics(run, str(d))
    assert redone["closed_loop"]["contact_accuracy"] >= 0 and "reactive" in redone


def test_wins_counts_cells_per_seed_and_across_seeds():
    from onerig.eval.results import wins

    def row(seed, rig, exp, pc, pr=0.5, prc=0.5):
        return {"seed": seed, "rig": rig, "model": "fe-moe", "experiment": exp, "p_contact": pc, "p_recon": pr,
                "p_contact_reactive": prc}
    rows = [row(1, "R2", "E3", 0.001), row(1, "R3", "E3", 0.002), row(1, "R4", "E3", 0.2, 0.001, 0.001),
            row(2, "R2", "E3", 0.003), row(2, "R3", "E3", 0.05), row(2, "R4", "E3", None, prc=0.009)]
    contact, reactive, recon = wins(rows, [1, 2])
    assert contact == ("Warm beats cold on contact accuracy at p < 0.01: seed 1 in 2 of 3 cells, "
                       "seed 2 in 1 of 3 cells; at every seed in 1 (R2 fe-moe E3).")
    assert reactive.endswith("seed 1 in 1 of 3 cells, seed 2 in 1 of 3 cells; at every seed in 1 (R4 fe-moe E3).")
    assert recon.endswith("seed 1 in 1 of 3 cells, seed 2 in 0 of 3 cells; at every seed in 0.")
    assert wins(rows[:3], [1])[0] == "Warm beats cold on contact accuracy at p < 0.01: seed 1 in 2 of 3 cells."


class Replay:
    """A stand-in model that plays the clips back k frames late, whatever its inputs: a model
    exactly as good as the data, only slower."""

    def __init__(self, rig, x, k):
        from onerig.data.features import groups
        self.sl, self.rig, self.x, self.k, self.t = groups(rig.num_joints), rig, x, k, 0

    def eval(self):
        self.t = 0

    def control_for(self, pose, control):
        return torch.cat([control[..., :-24], costs_from_pose(pose, control, self.rig.num_joints,
                                                              self.rig.key_joints)], -1)

    def step(self, phase, pose, control, state=None):
        self.t += 1
        f = self.x[:, max(0, self.t - self.k)]
        return {"state": None, "phase": f[:, self.sl["P"]], "pose": f[:, self.sl["S"]]}


def test_reactive_loop_waits_for_a_late_hand(data):
    from onerig.data.dataset import load_dataset
    from onerig.eval import clip_schedule, reactive_loop, reactive_metrics
    d, rig = data
    dd = load_dataset(d / "R4.npz")
    x, cfg = dd["X"], ReachConfig.from_json(dd["schema"]["generator"])
    on_time = reactive_metrics(rig, Replay(rig, torch.from_numpy(x), 0), x, cfg)
    late = reactive_metrics(rig, Replay(rig, torch.from_numpy(x), 8), x, cfg)
    gt = evaluate(None, d / "R4.npz", "train")
    fixed_late = metrics(rig, delayed(x, 8), x, 60.0, dd["mean"], dd["std"], cfg.contact_radius)["contact_accuracy"]
    # 8 frames late misses nearly everything on the clip's schedule, not on the reactive one
    assert fixed_late < 0.2 * gt["closed_loop"]["contact_accuracy_ground_truth"]
    assert late["contact_accuracy"] > 0.8 * on_time["contact_accuracy"] > 0.2
    assert late["frames_to_contact"][0] >= late["frames_to_contact"][1] + 7  # touched 8 frames later
    assert late["targets"] == len(target_events(x[..., rig.num_joints * 12 + 8:][..., :6].reshape(x.shape[:2] + (2, 3)),
                                                x[0, 0, rig.num_joints * 12 + 8:][:6].reshape(2, 3)))
    # the loop feeds the model the schedule's current targets, with costs from its own pose
    m, _ = _model(rig, d / "R4.npz")
    xt = torch.from_numpy(x[:4])
    sched, _ = clip_schedule(rig, xt, cfg)
    y = reactive_loop(m, rig, xt, sched)
    sl = m.sl
    torch.testing.assert_close(y[:, -1, sl["V"]][..., :3], sched.current[:, 0, :3])
    rec = costs_from_pose(y[:, :, sl["S"]], y[:, :, sl["V"]], rig.num_joints, rig.key_joints)
    torch.testing.assert_close(y[:, :, sl["cost"]], rec)


def test_drawn_pose_is_the_skeleton_under_the_rotations(data):
    """The data is its own skeleton (drawn == stored). A rotation error in the upper arm moves
    the plain skeleton's hand; the drawn pose bends the arm back so the hand is the pose's own,
    the elbow moves instead and every bone keeps its length. The stored positions are kept."""
    from onerig.data.features import groups, joint_positions
    from onerig.eval import DrawnPose
    d, rig = data
    x = load_dataset_x(d / "R4.npz")[:3]
    dp, plain = DrawnPose(rig), DrawnPose(rig, reach=False)
    assert np.abs(dp.clips(x) - x).max() < 1e-5
    assert np.abs(plain.clips(x) - x).max() < 1e-5
    bad = x.copy()
    sl, j = groups(rig.num_joints)["S"], rig.num_joints
    rot0 = sl.start + 3 * j + 6 * rig.role("left_upper_arm")
    bad[..., rot0:rot0 + 3] = [1.0, 0.0, 0.0]  # the upper arm's forward axis turned sideways
    hand, elbow = rig.role("left_hand"), rig.role("left_forearm")
    stored = joint_positions(x[..., sl], j)
    fk, drawn = joint_positions(plain.clips(bad)[..., sl], j), joint_positions(dp.clips(bad)[..., sl], j)
    assert np.linalg.norm(fk[..., hand, :] - stored[..., hand, :], axis=-1).min() > 0.05
    assert np.linalg.norm(drawn[..., hand, :] - stored[..., hand, :], axis=-1).max() < 1e-5
    assert np.linalg.norm(drawn[..., elbow, :] - stored[..., elbow, :], axis=-1).max() > 0.02
    par = rig.parents
    child = np.nonzero(par >= 0)[0]
    assert np.abs(np.linalg.norm(drawn[..., child, :] - drawn[..., par[child], :], axis=-1) - rig.bone_lengths).max() < 1e-5
    assert np.array_equal(joint_positions(bad[..., sl], j), joint_positions(x[..., sl], j))
