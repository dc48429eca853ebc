"""Features, phase, dataset files."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from scipy.signal import butter, lfilter_zi

from onerig.data.dataset import column_names, generate_rig, load_dataset, save_dataset, split_clips
from onerig.data.features import compute_features, layout, num_features, rotation_cost
from onerig.data.phase import HALF_WINDOW, local_phase
from onerig.data.reaching import ReachConfig
from onerig.kinematics import Kinematics, matrix_to_quat
from onerig.rigs import load_rig


@pytest.fixture(scope="module")
def tiny():
    rig = load_rig("R3")
    return rig, generate_rig(rig, ReachConfig(clips=3, frames=120))


# ---- phase: a direct, loop-by-loop implementation of thesis eqs. 1-3 ------------------------
def _zscore_loop(g):
    out = np.zeros_like(g)
    n = len(g)
    for t in range(n):
        win = [g[min(max(i, 0), n - 1)] for i in range(t - HALF_WINDOW, t + HALF_WINDOW + 1)]  # edge pad
        mu = sum(win) / len(win)
        sigma = (sum((w - mu) ** 2 for w in win) / len(win)) ** 0.5
        out[t] = (g[t] - mu) / (sigma if sigma != 0 else 1.0)
    return out


def _lfilter_loop(b, a, x, z):
    """Transposed direct form II, one sample at a time (a[0] == 1)."""
    y, z = np.zeros_like(x), list(z)
    for n, xn in enumerate(x):
        yn = b[0] * xn + z[0]
        for k in range(len(z) - 1):
            z[k] = b[k + 1] * xn - a[k + 1] * yn + z[k + 1]
        z[-1] = b[-1] * xn - a[-1] * yn
        y[n] = yn
    return y


def _filtfilt_loop(x):
    b, a = butter(3, 0.1)
    pad = 3 * max(len(a), len(b))
    ext = np.concatenate([2 * x[0] - x[pad:0:-1], x, 2 * x[-1] - x[-2:-pad - 2:-1]])
    zi = lfilter_zi(b, a)
    y = _lfilter_loop(b, a, ext, zi * ext[0])
    y = _lfilter_loop(b, a, y[::-1], zi * y[-1])[::-1]
    return y[pad:-pad]


def _phase_loop(g, form):
    gb = _filtfilt_loop(_zscore_loop(g.astype(float)))
    out = np.zeros((len(g), 2))
    for t in range(len(g)):
        p = max(t - 1, 0)
        ds, dc = np.sin(gb[t]) - np.sin(gb[p]), np.cos(gb[t]) - np.cos(gb[p])
        out[t] = (ds, dc) if form == "delta" else (ds * np.sin(gb[t]), dc * np.cos(gb[t]))
    return out


@pytest.mark.parametrize("form", ["delta", "eq3"])
def test_phase_matches_loop_implementation(form):
    g = np.zeros(200)
    g[20:26] = 1  # a 5-frame hold and more, like a reach contact
    g[60:140] = 1  # resting at home
    g[150:152] = 1
    contacts = np.stack([g, 1 - g, np.ones(200), np.zeros(200)], -1)  # [T, K]
    ph = local_phase(contacts[None], form=form)[0]
    assert ph.shape == (200, 8)
    for k in range(4):
        np.testing.assert_allclose(ph[:, 2 * k:2 * k + 2], _phase_loop(contacts[:, k], form), atol=1e-12)
    assert np.abs(ph[:, 4:]).max() == 0  # constant contact: sigma 0 -> 1, no phase change
    assert np.abs(ph[:, :2]).max() > 1e-3


# ---- costs --------------------------------------------------------------------------------
def test_costs_zero_when_joint_sits_on_target():
    rig = load_rig("R1")
    kin = Kinematics(rig)
    q = (torch.rand(2, 20, rig.num_dof, dtype=torch.float64) - 0.5) * 0.5
    # legs and hips at rest: the feet's targets are their rest poses
    legs = {j for j in range(rig.num_joints) if j == rig.role("hips") or any(
        rig.is_ancestor(rig.role(f"{s}_thigh"), j) for s in ("left", "right"))}
    q[..., [i for i, d in enumerate(rig.dofs) if d.joint in legs]] = 0
    pos, rot = kin(q)
    hands = [rig.role("left_hand"), rig.role("right_hand")]
    tpos, tquat = pos[:, :, hands], matrix_to_quat(rot[:, :, hands])
    x = compute_features(rig, q.numpy(), tpos.numpy(), tquat.numpy(), np.ones((2, 20, 4)), 60.0)
    lay = layout(rig)
    a, b = lay["cost_pos"]
    np.testing.assert_allclose(x[..., a:b], 0, atol=1e-6)
    a, b = lay["cost_rot"]
    np.testing.assert_allclose(x[..., a:b], 0, atol=2e-4)  # arccos near 1 is steep: 2e-4*pi rad
    # and a quarter turn about the forward axis gives right/up angles of 1/2 and forward 0
    r = torch.eye(3, dtype=torch.float64)
    rz = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
    np.testing.assert_allclose(rotation_cost(rz, r).numpy(), [0.5, 0.5, 0.0], atol=1e-12)


def test_layout_is_contiguous_and_named():
    rig = load_rig("R4")
    lay = layout(rig)
    order = ["phase", "pos", "rot", "vel", "target_pos", "target_rot", "cost_pos", "cost_rot"]
    assert lay[order[0]][0] == 0
    for a, b in zip(order, order[1:]):
        assert lay[a][1] == lay[b][0]
    j, k = rig.num_joints, 4
    assert num_features(rig) == 2 * k + 12 * j + 15 * k
    assert lay["P"] == (0, 8) and lay["S"] == (8, 8 + 12 * j) and lay["V"][1] == num_features(rig)
    names = column_names(rig)
    assert len(names) == num_features(rig) and len(set(names)) == len(names)
    assert names[lay["pos"][0]] == f"pos/{rig.joint_names[0]}/x"


# ---- dataset ------------------------------------------------------------------------------
def test_features_recomputed_from_raw_are_identical(tiny, tmp_path):
    rig, arrays = tiny
    save_dataset(tmp_path / "R3.npz", arrays)
    d = load_dataset(tmp_path / "R3.npz")
    x = compute_features(rig, d["q"], d["target_pos"], d["target_quat"], d["contacts"], d["schema"]["fps"])
    assert np.array_equal(x, d["X"])


def test_dataset_schema_and_stats(tiny, tmp_path):
    rig, arrays = tiny
    s = json.loads(str(arrays["schema"]))
    assert s["schema"] == "onerig.dataset" and s["version"] == 1
    assert s["features"]["V"][1] == arrays["X"].shape[-1] == len(s["columns"])
    assert s["key_joints"] == rig.key_joints and s["selected_joints"] == rig.selected_joints
    x = arrays["X"][arrays["split"] == 0].reshape(-1, arrays["X"].shape[-1])
    np.testing.assert_allclose(arrays["mean"], x.mean(0), atol=1e-4)
    assert (arrays["std"] > 0).all()
    assert arrays["contacts"][..., 2:].all()  # feet always on their targets


def test_split_is_deterministic_80_10_10_with_16_percent_subset():
    split, subset = split_clips(960)
    assert [(split == i).sum() for i in range(3)] == [768, 96, 96]
    assert subset.sum() == 154 and (split[subset] == 0).all()
    s2, sub2 = split_clips(960)
    assert (s2 == split).all() and (sub2 == subset).all()


def test_bad_dataset_file_one_line_error(tmp_path):
    from onerig.data.dataset import DatasetError
    p = tmp_path / "x.npz"
    p.write_bytes(b"garbage")
    with pytest.raises(DatasetError) as e:
        load_dataset(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def test_data_cli_writes_dataset_and_report(tmp_path):
    rig_file = tmp_path / "myrig.json"
    load_rig("R4").save(rig_file)
    r = subprocess.run([sys.executable, "-m", "onerig", "data", "--rig", str(rig_file), "--clips", "2",
                        "--out", str(tmp_path / "out"), "--workers", "1"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "frames/s" in r.stdout
    out = tmp_path / "out"
    d = load_dataset(out / "R4.npz")
    assert d["X"].shape[:2] == (2, 300)
    rep = json.loads((out / "R4.report.json").read_text())
    assert rep["joint_limit_violations"] == 0 and rep["foot_slide_max_mm_per_clip"] <= 1.0
    assert sorted(p.name for p in (out / "R4.report").iterdir()) == [
        "hand_speed.png", "limits_bones_feet.png", "reach_success.png"]
    # a second run with the same settings keeps the file (resume)
    r = subprocess.run([sys.executable, "-m", "onerig", "data", "--rig", str(rig_file), "--clips", "2",
                        "--out", str(out), "--workers", "1"], capture_output=True, text=True)
    assert "kept" in r.stdout


def test_data_cli_bad_rig_is_one_line_exit_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "onerig", "data", "--rig", str(tmp_path / "nope.json"),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and "nope.json" in r.stderr and r.stderr.strip().count("\n") == 0
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())
