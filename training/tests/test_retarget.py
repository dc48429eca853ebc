"""The kinematic baseline (eval.retarget): a source rig's pose carried onto another rig."""
import numpy as np
import pytest
import torch

from onerig.data.dataset import load_dataset
from onerig.data.features import K, joint_positions
from onerig.eval import DrawnPose, closed_loop
from onerig.eval.retarget import Retarget, chain_length, evaluate_retarget
from onerig.models import build
from onerig.rigs import load_rig


@pytest.fixture(scope="module")
def data(datasets):
    return datasets(("R1", "R3"), clips=12, frames=60)


def _model(rig, path):
    d = load_dataset(path)
    torch.manual_seed(0)
    m = build("fe-moe", rig.num_joints, rig.selected_joints, rig.key_joints)
    m.set_stats(d["mean"], d["std"])
    return m.eval(), torch.from_numpy(d["X"])


def test_a_rig_carried_onto_itself_is_its_drawn_pose(data):
    """Source == target: every scale is 1 and every joint maps to itself, so the carried pose
    is the pose the page draws for the source (DrawnPose), and targets map to themselves."""
    rig = load_rig("R1")
    m, x = _model(rig, data / "R1.npz")
    rt = Retarget(m, rig, rig, x[0, 0], x[0, 0])
    assert torch.allclose(rt.scale, torch.ones_like(rt.scale))
    pose = closed_loop(m, x[:3, :20])[:, 1:, m.sl["S"]].reshape(-1, 12 * rig.num_joints).double()
    got = joint_positions(rt.carry(pose, None), rig.num_joints)
    want = joint_positions(DrawnPose(rig)(pose), rig.num_joints)
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
    v = x[:5, 10, m.sl["V"]].double()
    torch.testing.assert_close(rt.to_source_control(v), v)


def test_carried_hands_are_the_sources_scaled_and_targets_map_back(data):
    """R1 onto R3: a source hand at a mapped target puts the target's hand on the target (the
    two maps are inverses); the carried pose keeps R3's bone lengths."""
    s, t = load_rig("R1"), load_rig("R3")
    m, xs = _model(s, data / "R1.npz")
    xt = torch.from_numpy(load_dataset(data / "R3.npz")["X"])
    rt = Retarget(m, s, t, xs[0, 0], xt[0, 0])
    ratio = chain_length(t, "left_upper_arm", "left_hand") / chain_length(s, "left_upper_arm", "left_hand")
    assert abs(float(rt.scale[0]) - ratio) < 1e-9 and ratio != pytest.approx(1.0, abs=0.01)
    v = xt[:6, 30, rt.sl["V"]].double()
    targets = v[:, :3 * K].reshape(-1, K, 3)
    mapped = rt.to_source_control(v)[:, :3 * K].reshape(-1, K, 3)
    back = rt.anchor_t + (mapped - rt.anchor_s) * rt.scale
    torch.testing.assert_close(back, targets)
    pose_t = rt.carry(closed_loop(m, xs[:6, :15])[:, -1, m.sl["S"]].double(), None)
    p = joint_positions(pose_t, t.num_joints).numpy()
    par = t.parents
    child = np.nonzero(par >= 0)[0]
    assert np.abs(np.linalg.norm(p[:, child] - p[:, par[child]], axis=-1) - t.bone_lengths).max() < 1e-6


def test_evaluate_retarget_scores_the_target_rig(data):
    m, _ = _model(load_rig("R1"), data / "R1.npz")
    res = evaluate_retarget(m, data / "R1.npz", data / "R3.npz", "train", max_clips=4)
    cl = res["closed_loop"]
    assert res["rig"] == "R3" and res["source_rig"] == "R1" and cl["finite"]
    assert cl["bone_length_error_m"] < 1e-6 and cl["targets"] > 0
    assert 0 <= res["reactive"]["contact_accuracy"] <= 1
