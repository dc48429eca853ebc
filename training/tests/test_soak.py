"""The soak (onerig.eval.soak) in short: two shipped models, 2,000 frames of random, unreachable
and home targets in onnxruntime, every bound held; and the checks see a model that drifts off,
goes non-finite or stays away from home."""
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onerig.cli import main
from onerig.data.features import input_layout
from onerig.data.reaching import clamp_to_reach
from onerig.eval.soak import (FAR, HOME_TOLERANCE, MARGIN, Schedule, broken, chain_lengths, read_manifest, session, soak,
                              soak_model)
from onerig.rigs import load_rig

MODELS = Path(__file__).resolve().parents[2] / "public" / "models"
# the LSTM (its state fed back too) and another rig's model; both hold every bound over the full
# soak's 100,000 frames too (results/soak.json)
SHORT = ["R1-fe-lstm-E1", "R3-fe-moe-E4"]


@pytest.fixture(scope="module")
def manifest():
    return read_manifest(MODELS)


def entry(manifest, mid):
    return next(m for m in manifest["models"] if m["id"] == mid)


def test_two_shipped_models_hold_every_bound_over_2000_frames():
    rows = soak(MODELS, SHORT, frames=2000, batch=8)
    assert [r["id"] for r in rows] == SHORT
    for r in rows:
        assert r["frames"] == 2000 and r["characters"] == 8 and r["finite"], r
        assert broken(r) == {}, (r["id"], broken(r))
        # the schedule gave every kind of target, and the hands were checked coming home
        assert r["home_returns"] >= 8 and r["reachable_targets"] > 20 and r["unreachable_targets"] > 5, r
        assert r["home_error_m"]["max"] <= HOME_TOLERANCE and 0 < r["furthest_joint_m"] < r["furthest_bound_m"]
        assert 0 < r["touched"] <= 1 and r["closest_approach_m"] < 0.5


def test_chain_lengths_are_the_bone_chains_from_the_root():
    rig = load_rig("R1")
    chain = chain_lengths(rig)
    hand = rig.role("left_hand")
    path, j = 0.0, hand
    while rig.parents[j] >= 0:
        path += float(np.linalg.norm(rig.offsets[j]))
        j = rig.parents[j]
    assert chain[0] == 0 and chain[hand] == pytest.approx(path)
    # no pose of the skeleton puts a joint further from the root than its chain: not the rest pose either
    rest = rig.rest_positions()
    assert (np.linalg.norm(rest - rest[0], axis=-1) <= chain + 1e-9).all()


def faulty(manifest, mid, fault):
    """The model's session with fault(frame, outputs) applied to what each step returns."""
    run, frame = session(MODELS / entry(manifest, mid)["file"]).run, [0]

    def step(names, feeds):
        out = run(names, feeds)
        fault(frame[0], out)
        frame[0] += 1
        return out
    return step


def test_the_checks_see_a_drifting_a_nonfinite_and_a_stuck_model(manifest):
    e = entry(manifest, "R1-fe-moe-E1")
    pos = slice(*input_layout(31)["pose"]["pos"])

    def drift(f, out):  # character 0's hand pulled away a centimetre a frame
        hand = 3 * load_rig("R1").role("left_hand")
        out[1][0, pos.start + hand] += 0.01 * f

    r = soak_model(MODELS, manifest, e, 300, 2, 7, run=faulty(manifest, e["id"], drift))
    assert r["finite"] and "reach" in broken(r) and r["furthest_joint_m"] > r["furthest_bound_m"], r
    assert r["beyond_chain_m"] > MARGIN

    def nan(f, out):
        if f == 123:
            out[1][1, 0] = np.nan

    r = soak_model(MODELS, manifest, e, 300, 2, 7, run=faulty(manifest, e["id"], nan))
    assert not r["finite"] and r["first_nonfinite_frame"] == 123 and list(broken(r)) == ["finite"]

    def stuck(f, out):  # both hands held out in front, whatever the targets
        for h in ("left_hand", "right_hand"):
            j = pos.start + 3 * load_rig("R1").role(h)
            out[1][:, j:j + 3] = [0.0, 1.2, 0.5]

    r = soak_model(MODELS, manifest, e, 900, 2, 7, run=faulty(manifest, e["id"], stuck))
    assert r["home_returns"] > 0 and "home" in broken(r) and r["home_error_m"]["p50"] > HOME_TOLERANCE, r

    def stuck_late(f, out):  # character 1's left hand held out in front from frame 500 on
        if f >= 500:
            j = pos.start + 3 * load_rig("R1").role("left_hand")
            out[1][1, j:j + 3] = [0.0, 1.2, 0.5]

    r = soak_model(MODELS, manifest, e, 1000, 2, 7, run=faulty(manifest, e["id"], stuck_late))
    w = r["worst_home"]  # the worst return is named where it happened, to replay it
    assert (w["character"], w["hand"]) == (1, "left") and 500 <= w["frame"] < 1000, w
    assert w["m"] == r["home_error_m"]["max"] > HOME_TOLERANCE and f"frame {w['frame']}" in broken(r)["home"]


def test_soak_cli_writes_its_table_and_fails_on_bad_input(tmp_path, capsys):
    out = tmp_path / "soak.json"
    assert main(["soak", "--models", str(MODELS), "--only", "R1-fs-moe-E1", "--frames", "300", "--characters", "2",
                 "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert "| R1-fs-moe-E1 | 300 x 2 | yes |" in table
    res = json.loads(out.read_text())
    assert res["frames"] == 300 and [m["id"] for m in res["models"]] == ["R1-fs-moe-E1"]
    assert main(["soak", "--models", str(MODELS), "--only", "R9-none"]) == 2
    assert "no model R9-none" in capsys.readouterr().err
    assert main(["soak", "--models", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "manifest.json: missing" in err
    (tmp_path / "manifest.json").write_text(json.dumps({"models": [{"id": "x", "file": "x.onnx"}], "rigs": {}}))
    assert main(["soak", "--models", str(tmp_path)]) == 2
    assert "manifest" in capsys.readouterr().err


REACH = {"centre": [0.05, 0.9, 0.1], "radii": [0.7, 0.35], "height": [0.55, 1.25], "contact_radius": 0.1}


@settings(max_examples=400, deadline=None)
@given(st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3))
def test_clamp_to_reach_keeps_points_inside_and_brings_the_rest_in(p):
    """The front half of the reach cylinder: inside unchanged; behind turned to the nearer side
    at the same distance; beyond the radius onto the rim in the same direction; heights clamped."""
    (cx, _, cz), r_max, (y0, y1) = REACH["centre"], 0.7, REACH["height"]
    q = clamp_to_reach(p, REACH)
    dx, dz, d_in = p[0] - cx, p[2] - cz, math.hypot(p[0] - cx, p[2] - cz)
    qx, qz = q[0] - cx, q[2] - cz
    assert math.hypot(qx, qz) <= r_max + 1e-9 and qz >= -1e-9 and y0 <= q[1] <= y1
    assert q[1] == min(max(p[1], y0), y1)
    if dz >= -1e-9 and d_in <= r_max + 1e-9:  # inside: x and z exactly as they came
        assert (q[0], q[2]) == (p[0], p[2])
    elif dz >= -1e-9:  # in front, beyond the radius: on the rim, in the same direction
        assert math.hypot(qx, qz) == pytest.approx(r_max, abs=1e-9)
        assert qx * dx + qz * dz == pytest.approx(d_in * r_max, rel=1e-9)
    else:  # behind: to the side it is on, as far from the axis (at most the radius)
        assert qz == 0 and qx == pytest.approx(math.copysign(min(d_in, r_max), dx if dx != 0 else 1.0), abs=1e-12)
    assert np.allclose(clamp_to_reach(q, REACH), q, rtol=0, atol=1e-12)  # a clamped point is inside (to rounding)


def test_the_soak_gives_the_model_far_targets_within_reach_and_measures_the_set_ones(manifest):
    """Out-of-reach targets reach the model moved into the volume (as the page's Rollout gives
    them); reachable and home targets go as they are; the targets the checks measure stay as set."""
    e = manifest["rigs"]["R2"]
    s = Schedule(e, batch=32, seed=3)
    lay = input_layout(0)["control"]
    tp, tr = lay["target_pos"][0], lay["target_rot"][0]
    far = near = 0
    for f in range(40):
        for b in range(32):
            s.switch(b, f)
            for h in range(2):
                pos, rot = slice(tp + 3 * h, tp + 3 * h + 3), slice(tr + 6 * h, tr + 6 * h + 6)
                got, want = s.model_targets[b], s.targets[b]
                if s.kind[b, h] == FAR:
                    far += 1
                    assert np.allclose(got[pos], clamp_to_reach(want[pos], e["reach"]), atol=1e-6)
                    assert not np.allclose(got[pos], want[pos]) and not np.allclose(got[rot], want[rot])
                else:
                    near += 1
                    assert np.array_equal(got[pos], want[pos]) and np.array_equal(got[rot], want[rot])
    assert far > 100 and near > 100


def test_soaking_models_side_by_side_gives_the_rows_of_one_after_another():
    one = soak(MODELS, SHORT, frames=300, batch=2)
    two = soak(MODELS, SHORT, frames=300, batch=2, workers=2)
    drop = lambda rows: [{k: v for k, v in r.items() if k != "seconds"} for r in rows]  # noqa: E731
    assert [r["id"] for r in two] == SHORT and drop(two) == drop(one)
