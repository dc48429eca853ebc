"""The five built-in rigs and rig-file validation."""
import json
import subprocess
import sys

import pytest

from onerig.rigs import BUILTIN, RIG_DIR, RigError, load_rig, parse_rig

THESIS_TABLE = {  # thesis 4.1.1: joints, DOF, average bone length (m)
    "R1": (31, 71, 0.175), "R2": (31, 71, 0.191), "R3": (29, 65, 0.189),
    "R4": (24, 60, 0.210), "R5": (32, 74, 0.169),
}


@pytest.mark.parametrize("name", BUILTIN)
def test_builtin_rig_matches_thesis_table(name):
    rig = load_rig(name)
    joints, dof, bone = THESIS_TABLE[name]
    assert rig.num_joints == joints
    assert rig.num_dof == dof
    assert round(rig.avg_bone_length, 3) == bone
    assert [rig.joint_names[j] for j in rig.key_joints] == [rig.roles[r] for r in
                                                           ("left_hand", "right_hand", "left_foot", "right_foot")]
    # Y up, facing +Z, left is +X: the left hand is at +X, the head above the hips above the feet
    rest = rig.rest_positions()
    assert rest[rig.role("left_hand"), 0] > 0 > rest[rig.role("right_hand"), 0]
    assert rest[rig.role("head"), 1] > rest[rig.role("hips"), 1] > rest[rig.role("left_foot"), 1]


def test_rigs_differ_in_topology_and_proportion():
    rigs = {n: load_rig(n) for n in BUILTIN}
    spine = {n: len(r.roles["spine"]) for n, r in rigs.items()}
    assert spine == {"R1": 3, "R2": 3, "R3": 2, "R4": 2, "R5": 4}
    assert not rigs["R4"].has_role("left_shoulder") and rigs["R1"].has_role("left_shoulder")
    assert any("twist" in j for j in rigs["R5"].joint_names)

    def ratio(r, a, b):  # arm length / leg length
        rest = r.rest_positions()
        arm = abs(rest[r.role(f"left_{a}"), 1] - rest[r.role("left_hand"), 1])
        leg = rest[r.role(f"left_{b}"), 1] - rest[r.role("left_foot"), 1]
        return arm / leg
    # the monster's arms are long and its legs short compared with the game rig
    assert ratio(rigs["R2"], "upper_arm", "thigh") > 1.5 * ratio(rigs["R1"], "upper_arm", "thigh")


def _rig_json(name="R1"):
    return json.loads((RIG_DIR / f"{name}.json").read_text())


def _expect_error(data, match, tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(RigError) as e:
        load_rig(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg and match in msg, msg
    # and the CLI says the same in one line, exit code 2
    r = subprocess.run([sys.executable, "-m", "onerig", "rigs", str(path)], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and match in r.stderr


def test_cycle_rejected(tmp_path):
    d = _rig_json()
    d["joints"][1]["parent"] = 2
    d["joints"][2]["parent"] = 1
    _expect_error(d, "cycle", tmp_path)


def test_missing_role_rejected(tmp_path):
    d = _rig_json()
    del d["roles"]["left_hand"]
    _expect_error(d, "missing role left_hand", tmp_path)


def test_inverted_limits_rejected(tmp_path):
    d = _rig_json()
    d["joints"][5]["dof"][0].update({"min": 30, "max": -30})
    _expect_error(d, "limits inverted", tmp_path)


def test_zero_length_chain_rejected(tmp_path):
    d = _rig_json()
    rig = parse_rig(d)
    chain = [rig.role("left_forearm"), rig.role("left_hand")]
    for j in chain:
        d["joints"][j]["offset"] = [0.0, 0.0, 0.0]
    d["joints"][rig.index(rig.roles["left_upper_arm"])]["offset"] = [0.0, 0.0, 0.0]
    _expect_error(d, "zero-length chain from left_upper_arm to left_hand", tmp_path)


def test_not_json_rejected(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{ not json")
    with pytest.raises(RigError, match="broken.json: not readable JSON"):
        load_rig(path)


def test_save_round_trip(tmp_path):
    rig = load_rig("R5")
    rig.save(tmp_path / "r5.json")
    again = load_rig(tmp_path / "r5.json")
    assert again.to_json() == rig.to_json()


def test_rigs_cli_prints_table():
    r = subprocess.run([sys.executable, "-m", "onerig", "rigs"], capture_output=True, text=True, check=True)
    lines = r.stdout.splitlines()
    assert lines[0].split()[:4] == ["rig", "joints", "DOF", "avg"]
    for name, (j, d, b) in THESIS_TABLE.items():
        row = next(line for line in lines if line.startswith(name))
        assert row.split()[1:4] == [str(j), str(d), f"{b:.3f}"]


def test_boolean_is_not_a_number(tmp_path):
    d = _rig_json()
    d["joints"][3]["offset"][0] = True
    _expect_error(d, "offset must be 3 finite numbers", tmp_path)
