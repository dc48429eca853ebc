"""Rig import/export: round trips of the built-in rigs, role detection across naming schemes,
roles files, one-line errors for bad files, and the real public rigs in ../shared/rigs."""
from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from onerig.rigs import BUILTIN, RIG_DIR, RigError, load_rig
from onerig.rigs.exporters import export_bvh, export_gltf
from onerig.rigs.importers import import_rig
from onerig.rigs.roles import detect_roles, missing_roles

REPO_ROOT = Path(__file__).resolve().parents[2]
SHARED_RIGS = REPO_ROOT.parent / "shared" / "rigs"


def by_name(rig) -> dict:
    """name -> (parent name, offset): joint order aside, what a skeleton is."""
    return {n: (rig.joint_names[rig.parents[j]] if rig.parents[j] >= 0 else None, rig.offsets[j])
            for j, n in enumerate(rig.joint_names)}


def assert_same_skeleton(a, b, same_order: bool) -> None:
    if same_order:
        assert a.joint_names == b.joint_names
        assert list(a.parents) == list(b.parents)
        np.testing.assert_allclose(a.offsets, b.offsets, atol=1e-5)
    sa, sb = by_name(a), by_name(b)
    assert sa.keys() == sb.keys()
    for n in sa:
        assert sa[n][0] == sb[n][0], n
        np.testing.assert_allclose(sa[n][1], sb[n][1], atol=1e-5, err_msg=n)


# ---- round trips ----------------------------------------------------------------------------
@pytest.mark.parametrize("ext", ["bvh", "gltf", "glb"])
@pytest.mark.parametrize("name", BUILTIN)
def test_round_trip(tmp_path, name, ext):
    rig = load_rig(name)
    path = tmp_path / f"{name}.{ext}"
    (export_bvh if ext == "bvh" else export_gltf)(rig, path)
    back = import_rig(path, name=name)
    # BVH nests joints, so they come back depth-first; glTF keeps the rig's order.
    assert_same_skeleton(rig, back, same_order=ext != "bvh")
    assert back.roles == rig.roles
    assert back.name == name
    back.save(tmp_path / "back.json")  # validates and writes
    assert load_rig(tmp_path / "back.json").roles == rig.roles


def test_import_dofs_follow_roles(tmp_path):
    rig = load_rig("R1")
    export_gltf(rig, tmp_path / "r1.gltf")
    back = import_rig(tmp_path / "r1.gltf")

    def dof(role_or_name):
        j = back.role(role_or_name) if role_or_name in back.roles else back.index(role_or_name)
        return [(d.axis, round(np.degrees(d.lo), 3), round(np.degrees(d.hi), 3))
                for d in back.dofs if d.joint == j and d.is_rotation]

    assert dof("left_forearm") == [("x", -150, 0)]  # elbow hinge
    assert dof("right_shin") == [("x", 0, 150)]  # knee hinge
    assert dof("left_upper_arm") == [("x", -175, 55), ("z", -35, 170), ("y", -80, 80)]
    assert dof("right_upper_arm") == [("x", -175, 55), ("z", -170, 35), ("y", -80, 80)]  # mirrored
    assert dof("left_shoulder") == [("z", -10, 30), ("y", -25, 10)]
    assert dof("mixamorig:HeadTop_End") == []
    assert len(dof("mixamorig:LeftHandIndex1")) == 2
    root = [d.axis for d in back.dofs if d.joint == 0]
    assert root == ["tx", "ty", "tz", "x", "y", "z"]
    # The spine's range is shared by its joints (R1 has three).
    assert dof("mixamorig:Spine") == [("x", -10, 33.333), ("z", -13.333, 13.333), ("y", -20, 20)]


def _moved(rig, matrix=None, scale=1.0):
    """The rig with world positions rotated by matrix and multiplied by scale (file units)."""
    pos = rig.rest_positions() @ np.asarray(np.eye(3) if matrix is None else matrix).T * scale
    out = load_rig(rig.name)
    out.offsets = pos - np.array([pos[p] if p >= 0 else np.zeros(3) for p in rig.parents])
    return out


@pytest.mark.parametrize("scale", [100.0, 1 / 0.0254, 1000.0])
def test_bvh_units_detected(tmp_path, scale):
    """BVH in centimetres, inches and millimetres come back in metres."""
    rig = load_rig("R3")
    export_bvh(_moved(rig, scale=scale), tmp_path / "r3.bvh")
    back = import_rig(tmp_path / "r3.bvh")
    assert_same_skeleton(rig, back, same_order=False)
    assert back.source["metres_per_unit"] == pytest.approx(1 / scale)


def test_explicit_scale(tmp_path):
    rig = load_rig("R2")
    export_bvh(rig, tmp_path / "r2.bvh")
    back = import_rig(tmp_path / "r2.bvh", scale=0.5)
    assert_same_skeleton(_moved(rig, scale=0.5), back, same_order=False)


@pytest.mark.parametrize("turn", ["z_up", "facing_minus_z", "facing_plus_x"])
def test_axes_normalised(tmp_path, turn):
    """Z-up files and characters facing elsewhere are turned to Y up, facing +Z, left +X."""
    m = {"z_up": [[1, 0, 0], [0, 0, -1], [0, 1, 0]],  # y -> z
         "facing_minus_z": [[-1, 0, 0], [0, 1, 0], [0, 0, -1]],
         "facing_plus_x": [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]}[turn]
    rig = load_rig("R5")
    export_gltf(_moved(rig, m), tmp_path / "r5.glb")
    back = import_rig(tmp_path / "r5.glb")
    assert_same_skeleton(rig, back, same_order=True)
    assert back.roles == rig.roles


@pytest.mark.parametrize("turn", ["z_up", "facing_minus_z"])
def test_source_maps_rig_rest_back_to_the_file(tmp_path, turn):
    """source.axes, metres_per_unit and lift take every file position to the rig's rest position
    (what the page places a file's own bones by), and source.nodes names each joint's node."""
    from onerig.rigs.importers import read_gltf
    m = {"z_up": [[1, 0, 0], [0, 0, -1], [0, 1, 0]], "facing_minus_z": [[-1, 0, 0], [0, 1, 0], [0, 0, -1]]}[turn]
    rig = load_rig("R2")
    moved = _moved(rig, m, scale=100.0)  # a centimetre glTF, below the floor once turned
    moved.offsets[0] -= 30.0 * np.array(m) @ [0.0, 1.0, 0.0]  # 30 cm down the file's up axis
    export_gltf(moved, tmp_path / "r2.glb")
    back = import_rig(tmp_path / "r2.glb", scale=0.01)
    src = back.source
    assert src["lift"] > 0.25  # stood on the floor
    skel = read_gltf(tmp_path / "r2.glb")
    gltf_names = {n: j for j, n in enumerate(skel.names)}
    doc = json.loads((tmp_path / "r2.glb").read_bytes()[20:20 + int.from_bytes((tmp_path / "r2.glb").read_bytes()[12:16], "little")])
    axes = np.array(src["axes"]).reshape(3, 3)
    rest = back.rest_positions()
    for j, name in enumerate(back.joint_names):
        node = src["nodes"][j]
        assert doc["nodes"][node]["name"] == name
        mapped = src["metres_per_unit"] * axes @ skel.pos[gltf_names[name]] + [0.0, src["lift"], 0.0]
        np.testing.assert_allclose(mapped, rest[j], atol=1e-5, err_msg=name)


def test_bvh_source_has_no_nodes(tmp_path):
    export_bvh(load_rig("R3"), tmp_path / "r3.bvh")
    back = import_rig(tmp_path / "r3.bvh")
    assert "nodes" not in back.source and back.source["axes"] == [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]


@pytest.mark.parametrize("field, value, words", [
    ("axes", [1, 0, 0, 0, 1, 0, 0, 0], "9 numbers"),
    ("axes", [1, 0, 0, 0, 1, 0, 0, 0, -1], "not a rotation"),
    ("axes", [1, 1, 0, 0, 1, 0, 0, 0, 1], "not a rotation"),
    ("lift", "up", "source.lift"),
    ("lift", float("nan"), "source.lift"),
    ("nodes", [0, 1], "for each of the"),
    ("nodes", "all", "for each of the"),
    ("nodes", "dup", "twice"),
    ("nodes", "neg", "for each of the"),
])
def test_bad_source_fields_one_line(field, value, words):
    from onerig.rigs import parse_rig
    data = load_rig("R1").to_json()
    j = len(data["joints"])
    value = {"all": list(range(j - 1)) + [True], "dup": [0] * j, "neg": [-1] + list(range(1, j))}.get(value, value) \
        if isinstance(value, str) and value in ("all", "dup", "neg") else value
    data["source"] = {"file": "x.glb", field: value}
    with pytest.raises(RigError) as e:
        parse_rig(data, "bad.json")
    assert words in str(e.value) and "\n" not in str(e.value) and str(e.value).startswith("bad.json: ")


def _arm_out(rig):
    """R1 with its arms turned out sideways (a T-pose), each about the forward axis at its shoulder."""
    out = load_rig("R1")
    pos = rig.rest_positions()
    for s, turn in (("left", [[0, -1, 0], [1, 0, 0], [0, 0, 1]]), ("right", [[0, 1, 0], [-1, 0, 0], [0, 0, 1]])):
        top = rig.role(f"{s}_upper_arm")
        arm = [j for j in range(rig.num_joints) if rig.is_ancestor(top, j)]
        pos[arm] = (pos[arm] - pos[top]) @ np.array(turn, dtype=float).T + pos[top]
    out.offsets = pos - np.array([pos[p] if p >= 0 else np.zeros(3) for p in rig.parents])
    return out


def test_arms_out_at_rest_bend_forward(tmp_path):
    """A T-pose rig's elbows hinge about the vertical (flexion takes the hand forward, not a
    twist of the forearm), and the IK's home pose lowers its arms to its sides."""
    import torch

    from onerig.data.ik import IKConfig, ReachIK
    from onerig.kinematics import Kinematics
    export_gltf(_arm_out(load_rig("R1")), tmp_path / "t.glb")
    rig = import_rig(tmp_path / "t.glb", name="t")
    hanging = import_rig(_gltf_of(tmp_path, load_rig("R1")), name="r1")
    kin = Kinematics(rig)
    for s in ("left", "right"):
        elbow = [d for d in rig.dofs if d.joint == rig.role(f"{s}_forearm")]
        assert [d.axis for d in elbow] == ["y"]
        assert [d.axis for d in hanging.dofs if d.joint == hanging.role(f"{s}_forearm")] == ["x"]  # as R1
        q = kin.rest_dofs().clone()
        i = rig.dofs.index(elbow[0])
        q[i] = -math.pi / 2 if s == "left" else math.pi / 2  # flexed 90 degrees, within the hinge's range
        assert elbow[0].lo <= q[i] <= elbow[0].hi
        pos, _ = kin.forward(q)
        rest, _ = kin.forward(kin.rest_dofs())
        h, e = rig.role(f"{s}_hand"), rig.role(f"{s}_forearm")
        assert float(pos[h, 2] - rest[h, 2]) > 0.9 * float(torch.linalg.norm(rest[h] - rest[e])), s  # forward
    ik = ReachIK(rig, IKConfig())
    home, _ = ik.kin.forward(ik.q_pref)
    for s in ("left", "right"):
        assert float(home[rig.role(f"{s}_hand"), 1]) < float(home[rig.role(f"{s}_upper_arm"), 1]) - 0.3  # by its side


def _gltf_of(tmp_path, rig):
    export_gltf(rig, tmp_path / "hanging.glb")
    return tmp_path / "hanging.glb"


def test_sides_named_from_viewer(tmp_path):
    """Left/right names swapped (toes then point backwards once 'left' is +X): the character is
    turned to face +Z and the roles follow its body, not its names."""
    rig = load_rig("R1")
    swap = {n: n.replace("Left", "\0").replace("Right", "Left").replace("\0", "Right") for n in rig.joint_names}
    mirrored = load_rig("R1")
    mirrored.joint_names = [swap[n] for n in rig.joint_names]
    mirrored.roles = {}
    export_gltf(mirrored, tmp_path / "mirrored.gltf")
    back = import_rig(tmp_path / "mirrored.gltf")
    assert back.source.get("side_names_mirrored") is True
    expected = {r: ([swap[s] for s in v] if r == "spine" else swap[v]) for r, v in rig.roles.items()}
    assert back.roles == expected  # left_hand is "mixamorig:RightHand", the hand at +X
    pos = back.rest_positions()
    assert pos[back.role("left_hand"), 0] > 0 and pos[back.role("left_toe"), 2] > pos[back.role("left_foot"), 2]


# ---- role detection across naming schemes ---------------------------------------------------
# R1's roles renamed into other schemes. Format fields: {s} the scheme's side word, {S} its
# first letter, {f}/{F} the finger word (thumb/index/middle), {k} its number, {b} the parent's name.
SCHEMES = {
    "unreal": dict(side=("l", "r"), hips="pelvis", spine=["spine_01", "spine_02", "spine_03"],
                   neck="neck_01", head="head", shoulder="clavicle_{s}", upper_arm="upperarm_{s}",
                   forearm="lowerarm_{s}", hand="hand_{s}", thigh="thigh_{s}", shin="calf_{s}",
                   foot="foot_{s}", toe="ball_{s}", finger="{f}_01_{s}", end="{b}_end"),
    "unity": dict(side=("Left", "Right"), hips="Hips", spine=["Spine", "Chest", "UpperChest"],
                  neck="Neck", head="Head", shoulder="{s}Shoulder", upper_arm="{s}UpperArm",
                  forearm="{s}LowerArm", hand="{s}Hand", thigh="{s}UpperLeg", shin="{s}LowerLeg",
                  foot="{s}Foot", toe="{s}Toes", finger="{s}{F}Proximal", end="{b}End"),
    "blender": dict(side=("L", "R"), hips="hips", spine=["spine", "spine.001", "spine.002"],
                    neck="neck", head="head", shoulder="shoulder.{s}", upper_arm="upper_arm.{s}",
                    forearm="forearm.{s}", hand="hand.{s}", thigh="thigh.{s}", shin="shin.{s}",
                    foot="foot.{s}", toe="toe.{s}", finger="f_{f}.01.{s}", end="{b}_end"),
    "blender_underscore": dict(side=("L", "R"), hips="DEF-hips", spine=["DEF-spine", "DEF-spine.001", "DEF-spine.002"],
                               neck="DEF-neck", head="DEF-head", shoulder="DEF-shoulder_{s}",
                               upper_arm="DEF-upper_arm_{s}", forearm="DEF-forearm_{s}", hand="DEF-hand_{s}",
                               thigh="DEF-thigh_{s}", shin="DEF-shin_{s}", foot="DEF-foot_{s}",
                               toe="DEF-toe_{s}", finger="DEF-f_{f}.01_{s}", end="{b}_end"),
    "cmu": dict(side=("Left", "Right"), hips="Hips", spine=["LowerBack", "Spine", "Spine1"],
                neck="Neck", head="Head", shoulder="{s}Shoulder", upper_arm="{s}Arm",
                forearm="{s}ForeArm", hand="{s}Hand", thigh="{s}UpLeg", shin="{s}Leg",
                foot="{s}Foot", toe="{s}ToeBase", finger="{s}Hand{F}1", end="{b}_End"),
    # CMU via the cgspeed BVH release: here "LeftShoulder" is the upper arm, after LeftCollar.
    "cmu_cgspeed": dict(side=("Left", "Right"), hips="Hips", spine=["lowerback", "Chest", "Chest2"],
                        neck="Neck", head="Head", shoulder="{s}Collar", upper_arm="{s}Shoulder",
                        forearm="{s}Elbow", hand="{s}Wrist", thigh="{s}Hip", shin="{s}Knee",
                        foot="{s}Ankle", toe="{s}Toe", finger="{S}{F}", end="{b}_End"),
    "biped": dict(side=("L", "R"), hips="Bip001 Pelvis", spine=["Bip001 Spine", "Bip001 Spine1", "Bip001 Spine2"],
                  neck="Bip001 Neck", head="Bip001 Head", shoulder="Bip001 {s} Clavicle",
                  upper_arm="Bip001 {s} UpperArm", forearm="Bip001 {s} Forearm", hand="Bip001 {s} Hand",
                  thigh="Bip001 {s} Thigh", shin="Bip001 {s} Calf", foot="Bip001 {s} Foot",
                  toe="Bip001 {s} Toe0", finger="Bip001 {s} Finger{k}", end="{b}Nub"),
    "prefix_underscore": dict(side=("L", "R"), hips="Hips", spine=["Spine_1", "Spine_2", "Spine_3"],
                              neck="Neck", head="Head", shoulder="{s}_Clavicle", upper_arm="{s}_UpperArm",
                              forearm="{s}_Forearm", hand="{s}_Hand", thigh="{s}_Thigh", shin="{s}_Calf",
                              foot="{s}_Foot", toe="{s}_Toe", finger="{s}_{F}1", end="{b}_end"),
    "words": dict(side=("Left", "Right"), hips="Hips", spine=["Spine", "Spine1", "Spine2"],
                  neck="Neck", head="Head", shoulder="{s}_Shoulder", upper_arm="{s}_Arm",
                  forearm="{s}_ForeArm", hand="{s}_Hand", thigh="{s}_UpLeg", shin="{s}_Leg",
                  foot="{s}_Foot", toe="{s}_ToeBase", finger="{s}_{F}_1", end="{b}_End"),
}


def rename_r1(scheme: dict) -> tuple[list[str], dict]:
    """R1's joint names in another scheme, and R1's roles in those names."""
    rig = load_rig("R1")
    inv = {v: r for r, v in rig.roles.items() if r != "spine"}
    names = {}
    for j, n in enumerate(rig.joint_names):  # parents first, so {b} is known
        role = inv.get(n)
        s = scheme["side"][1 if "Right" in n else 0]
        if n in rig.roles["spine"]:
            names[n] = scheme["spine"][rig.roles["spine"].index(n)]
        elif role in ("hips", "neck", "head"):
            names[n] = scheme[role]
        elif role:
            names[n] = scheme[role.split("_", 1)[1]].format(s=s)
        elif n.endswith("_End"):
            names[n] = scheme["end"].format(b=names[rig.joint_names[rig.parents[j]]])
        else:  # R1's fingers: Thumb1, Index1, Middle1
            f = next(w for w in ("Thumb", "Index", "Middle") if w in n)
            names[n] = scheme["finger"].format(s=s, S=s[0], f=f.lower(), F=f,
                                               k=("Thumb", "Index", "Middle").index(f))
    roles = {r: ([names[s] for s in v] if r == "spine" else names[v]) for r, v in rig.roles.items()}
    return [names[n] for n in rig.joint_names], roles


@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_roles_in_other_schemes(scheme):
    rig = load_rig("R1")
    names, expected = rename_r1(SCHEMES[scheme])
    assert len(set(names)) == len(names)
    assert detect_roles(names, rig.parents, rig.offsets) == expected


def test_roles_structural():
    """Generic names (no hand/foot words) and twist joints: roles from the chain structure."""
    rig = load_rig("R5")  # has upper_arm_twist.L / forearm_twist.L between the arm joints
    generic = {n: n for n in rig.joint_names}
    for side, s in (("left", "L"), ("right", "R")):
        for k, r in enumerate(("upper_arm", "forearm", "hand")):
            generic[rig.roles[f"{side}_{r}"]] = f"arm_joint_{s}_{k + 1}"
        for k, r in enumerate(("thigh", "shin", "foot", "toe")):
            generic[rig.roles[f"{side}_{r}"]] = f"leg_joint_{s}_{k + 1}"
        generic[f"upper_arm_twist.{s}"] = f"ArmRoll_{s}"
        generic[f"forearm_twist.{s}"] = f"ForeArmTwist_{s}"
    names = [generic[n] for n in rig.joint_names]
    roles = detect_roles(names, rig.parents, rig.offsets)
    expected = {r: ([generic[s] for s in v] if r == "spine" else generic[v]) for r, v in rig.roles.items()}
    assert roles == expected
    assert "ArmRoll_L" not in roles.values()


def test_roles_split_segments():
    """Rigify splits limb bones (upper_arm.L, upper_arm.L.001): the role is the first segment."""
    names, par, off = ["DEF-hips", "DEF-spine", "DEF-spine.001", "DEF-neck", "DEF-head"], \
        [-1, 0, 1, 2, 3], [[0, 1, 0], [0, .1, 0], [0, .2, 0], [0, .2, 0], [0, .1, 0]]
    for s, x in (("L", 1), ("R", -1)):
        b = len(names)
        names += [f"DEF-shoulder.{s}", f"DEF-upper_arm.{s}", f"DEF-upper_arm.{s}.001",
                  f"DEF-forearm.{s}", f"DEF-forearm.{s}.001", f"DEF-hand.{s}"]
        par += [2, b, b + 1, b + 2, b + 3, b + 4]
        off += [[x * .05, .1, 0], [x * .1, 0, 0], [x * .13, 0, 0], [x * .13, 0, 0], [x * .12, 0, 0], [x * .12, 0, 0]]
        b = len(names)
        names += [f"DEF-thigh.{s}", f"DEF-thigh.{s}.001", f"DEF-shin.{s}", f"DEF-shin.{s}.001",
                  f"DEF-foot.{s}", f"DEF-toe.{s}"]
        par += [0, b, b + 1, b + 2, b + 3, b + 4]
        off += [[x * .1, 0, 0], [0, -.2, 0], [0, -.2, 0], [0, -.2, 0], [0, -.2, 0], [0, -.05, .1]]
    roles = detect_roles(names, par, off)
    assert roles["left_upper_arm"] == "DEF-upper_arm.L" and roles["right_forearm"] == "DEF-forearm.R"
    assert roles["left_thigh"] == "DEF-thigh.L" and roles["left_shin"] == "DEF-shin.L"
    assert roles["spine"] == ["DEF-spine", "DEF-spine.001"] and not missing_roles(roles)


def test_snake_has_no_roles():
    names = [f"seg{i}" for i in range(12)]
    parents = [-1] + list(range(11))
    offsets = [[0, 0, 0.1]] * 12
    assert missing_roles(detect_roles(names, parents, offsets))


# ---- roles files ----------------------------------------------------------------------------
def test_roles_file_overrides(tmp_path):
    rig = load_rig("R4")
    export_bvh(rig, tmp_path / "r4.bvh")
    roles = tmp_path / "roles.json"
    # A new chest: the spine follows, from the hips to it.
    roles.write_text(json.dumps({"chest": "Spine", "left_toe": "LeftToeBase"}))
    back = import_rig(tmp_path / "r4.bvh", roles_file=roles)
    assert back.roles["chest"] == "Spine" and back.roles["spine"] == ["Spine"]
    assert back.roles["left_hand"] == "LeftHand"  # the rest is still detected
    roles.write_text(json.dumps({"spine": ["Spine1"], "left_hand": "LeftFingerBase"}))
    back = import_rig(tmp_path / "r4.bvh", roles_file=roles)
    assert back.roles["spine"] == ["Spine1"] and back.roles["left_hand"] == "LeftFingerBase"
    assert back.roles["right_hand"] == "RightHand"


@pytest.mark.parametrize("content, words", [
    ("{not json", "not readable roles JSON"),
    ('["left_hand"]', "must be a JSON object"),
    ('{"left_hand": "NoSuchJoint"}', "NoSuchJoint"),
    ('{"spine": "Spine"}', "list of joint names"),
    ('{"left_elbow": "LeftForeArm"}', "unknown role"),
])
def test_bad_roles_file(tmp_path, content, words):
    export_bvh(load_rig("R4"), tmp_path / "r4.bvh")
    (tmp_path / "roles.json").write_text(content)
    with pytest.raises(RigError) as e:
        import_rig(tmp_path / "r4.bvh", roles_file=tmp_path / "roles.json")
    assert words in str(e.value) and "\n" not in str(e.value)


# ---- malformed and non-humanoid files -------------------------------------------------------
def _snake_bvh() -> str:
    lines, depth = ["HIERARCHY", "ROOT seg0", "{", "OFFSET 0 100 0", "CHANNELS 6 Xposition Yposition "
                    "Zposition Zrotation Xrotation Yrotation"], 1
    for i in range(1, 10):
        lines += [f"JOINT seg{i}", "{", "OFFSET 0 0 10", "CHANNELS 3 Zrotation Xrotation Yrotation"]
        depth += 1
    lines += ["End Site", "{", "OFFSET 0 0 5", "}"] + ["}"] * depth + ["MOTION", "Frames: 0", "Frame Time: 0.03"]
    return "\n".join(lines) + "\n"


def _bad_files(tmp: Path) -> dict[str, Path]:
    export_bvh(load_rig("R1"), tmp / "full.bvh")
    text = (tmp / "full.bvh").read_text()
    files = {
        "truncated.bvh": text[: text.index("mixamorig:LeftUpLeg") + 40],
        "snake.bvh": _snake_bvh(),
        "no-nodes.gltf": json.dumps({"asset": {"version": "2.0"}, "scenes": [{"nodes": []}]}),
        "garbage.glb": bytes(range(256)) * 3,
        "garbage.gltf": b"\x89PNG\r\n\x1a\n" + bytes(200),
        "garbage.bvh": bytes(range(255, -1, -1)),
        "empty.bvh": "",
        "bad-offset.bvh": text.replace("OFFSET 0.000000 0.999310", "OFFSET 0.0 zero", 1),
        "truncated.glb": b"glTF\x02\x00\x00\x00\xff\xff\x00\x00" + bytes(20),
        "robot-no-legs.gltf": json.dumps({"asset": {"version": "2.0"}, "nodes": [
            {"name": "Hips", "children": [1], "translation": [0, 1, 0]},
            {"name": "Spine", "children": [2], "translation": [0, 0.3, 0]},
            {"name": "Head", "translation": [0, 0.3, 0]}]}),
        "model.fbx": "Kaydara FBX Binary",
    }
    out = {}
    for name, data in files.items():
        p = tmp / name
        (p.write_bytes if isinstance(data, bytes) else p.write_text)(data)
        out[name] = p
    return out


BAD = ["truncated.bvh", "snake.bvh", "no-nodes.gltf", "garbage.glb", "garbage.gltf", "garbage.bvh",
       "empty.bvh", "bad-offset.bvh", "truncated.glb", "robot-no-legs.gltf", "model.fbx"]


@pytest.mark.parametrize("bad", BAD)
def test_bad_file_one_line_error(tmp_path, bad):
    path = _bad_files(tmp_path)[bad]
    with pytest.raises(RigError) as e:
        import_rig(path)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(path) + ": ")
    if bad in ("snake.bvh", "robot-no-legs.gltf"):
        assert "not a humanoid: missing roles" in msg
        assert "left_hand" in msg
    if bad == "no-nodes.gltf":
        assert "no nodes" in msg
    if bad == "truncated.bvh":
        assert "truncated" in msg


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "onerig", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("bad", ["truncated.bvh", "snake.bvh", "no-nodes.gltf", "garbage.glb"])
def test_cli_bad_file_exits_2_writes_nothing(tmp_path, bad):
    path = _bad_files(tmp_path)[bad]
    out = tmp_path / "out.json"
    r = _cli("import-rig", path, "--out", out, cwd=tmp_path)
    assert r.returncode == 2
    assert not out.exists() and not list(tmp_path.glob("out.json*"))
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and path.name in lines[0]


def test_cli_import_then_rigs(tmp_path):
    export_bvh(load_rig("R2"), tmp_path / "monster.bvh")
    out = tmp_path / "monster.json"
    r = _cli("import-rig", tmp_path / "monster.bvh", "--out", out, "--name", "monster", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = _cli("rigs", out, cwd=tmp_path)
    assert r.returncode == 0 and "monster" in r.stdout


# ---- real public rigs (../shared/rigs, not copied into the repo) -----------------------------
REAL = {
    # file: (roles file for files that are not humanoid by our roles, or None; height range m)
    "cmu-131_01.bvh": (None, (1.0, 2.2)),
    "godot-mannequiny.glb": (None, (1.0, 2.2)),
    "rigged-figure.gltf": (None, (1.0, 2.2)),
    # Robot with forearms as its last bones (fists modelled on them): the hands are the forearm
    # end sites the importer recovers from the skinned vertices, so a roles file must say so.
    "godot-platformer-robot.glb": ({"left_hand": "l-forearm_end", "right_hand": "r-forearm_end"}, (1.0, 2.2)),
    # No hand bones (the palms hang off the forearm) and IK feet beside the legs, not below
    # them. It is a 4 m robot in glTF's metres, which the importer keeps.
    "robot-expressive.glb": ({"left_hand": "Palm2.L", "right_hand": "Palm2.R",
                              "left_foot": "LowerLeg.L_end", "right_foot": "LowerLeg.R_end"}, (3.5, 4.5)),
}


def _need_shared():
    if not SHARED_RIGS.is_dir():
        pytest.skip(f"real rigs folder {SHARED_RIGS} is absent")


@pytest.mark.parametrize("fname", sorted(REAL))
def test_real_rig(tmp_path, fname):
    _need_shared()
    path = SHARED_RIGS / fname
    roles, (lo, hi) = REAL[fname]
    roles_file = None
    if roles is not None:
        with pytest.raises(RigError) as e:
            import_rig(path)
        msg = str(e.value)
        assert "\n" not in msg and fname in msg and "not a humanoid: missing roles" in msg
        for r in roles:
            assert r in msg
        roles_file = tmp_path / "roles.json"
        roles_file.write_text(json.dumps(roles))
    rig = import_rig(path, roles_file=roles_file)
    assert not missing_roles(rig.roles)
    rig.save(tmp_path / "rig.json")
    rig = load_rig(tmp_path / "rig.json")
    pos = rig.rest_positions()
    assert lo <= rig.height <= hi, rig.height
    assert pos[:, 1].min() >= -1e-6
    for s in ("left", "right"):
        assert pos[rig.role(f"{s}_hand"), 1] > pos[rig.role(f"{s}_foot"), 1]
        assert pos[rig.role(f"{s}_hand"), 1] < pos[rig.role("head"), 1]
    assert pos[rig.role("head"), 1] > pos[rig.role("hips"), 1]
    assert pos[rig.role("left_hand"), 0] > 0 > pos[rig.role("right_hand"), 0]  # left is +X
    assert pos[rig.role("left_thigh"), 0] > pos[rig.role("right_thigh"), 0]


def test_real_rig_details():
    _need_shared()
    cmu = import_rig(SHARED_RIGS / "cmu-131_01.bvh")
    assert cmu.source["metres_per_unit"] == pytest.approx(0.0254 / 0.45)  # CMU length unit
    assert cmu.offsets[cmu.index("LHipJoint")].tolist() == [0.0, 0.0, 0.0]  # zero-length bone kept
    assert cmu.roles["left_upper_arm"] == "LeftShoulder" and cmu.roles["left_shoulder"] == "LeftCollar"
    assert [d for d in cmu.dofs if d.joint == cmu.index("LHipJoint")] == []
    man = import_rig(SHARED_RIGS / "godot-mannequiny.glb")
    assert man.roles["hips"] == "pelvis" and man.roles["left_toe"] == "ball.l"
    assert man.rest_positions()[man.index("head_end"), 1] > 1.7  # head top from the mesh
    fig = import_rig(SHARED_RIGS / "rigged-figure.gltf")  # generic names, structure decides
    assert fig.roles["left_hand"] == "arm_joint_L_3" and fig.roles["left_toe"] == "leg_joint_L_5"
    assert fig.roles["head"] == "neck_joint_2"


def test_real_cli_cmu(tmp_path):
    _need_shared()
    out = tmp_path / "cmu.json"
    r = _cli("import-rig", SHARED_RIGS / "cmu-131_01.bvh", "--out", out, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = _cli("rigs", out, cwd=tmp_path)
    assert r.returncode == 0 and "cmu-131_01" in r.stdout


def _split_glb(glb: Path, out: Path) -> Path:
    """glb as a .gltf with its buffer in a .bin beside it and one (made-up) texture file."""
    data = glb.read_bytes()
    n, = struct.unpack_from("<I", data, 12)
    doc = json.loads(data[20:20 + n])
    m, = struct.unpack_from("<I", data, 20 + n)
    (out / "body 0.bin").write_bytes(data[28 + n:28 + n + m])
    doc["buffers"] = [{"uri": "body%200.bin", "byteLength": m}]
    (out / "skin.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(37)))
    doc["images"] = [{"uri": "skin.png"}]
    path = out / "body.gltf"
    path.write_text(json.dumps(doc))
    return path


def test_pack_glb_carries_a_gltfs_separate_files(tmp_path):
    """A .gltf whose buffer and texture are files beside it packs into one GLB that reads the
    same: every accessor equal, the texture's bytes in the binary chunk with its mime type."""
    from onerig.rigs.importers import _Gltf, pack_glb
    src = RIG_DIR / "robot-expressive.glb"
    gltf = _split_glb(src, tmp_path)
    packed = tmp_path / "packed.glb"
    packed.write_bytes(pack_glb(gltf))
    a, b = _Gltf(src), _Gltf(packed)
    assert len(b.list("buffers")) == 1 and "uri" not in b.list("buffers")[0]
    for i in range(len(a.list("accessors"))):
        assert np.array_equal(a.accessor(i), b.accessor(i)), i
    im = b.list("images")[0]
    bv = b.list("bufferViews")[im["bufferView"]]
    assert im["mimeType"] == "image/png" and "uri" not in im
    assert b.buffer(0)[bv["byteOffset"]:bv["byteOffset"] + bv["byteLength"]] == (tmp_path / "skin.png").read_bytes()
    # the same rig either way, and its missing .bin is the importer's one-line error
    assert import_rig(packed, RIG_DIR / "robot.roles.json").parents.tolist() == import_rig(src, RIG_DIR / "robot.roles.json").parents.tolist()
    # the page gets it as the rig's mesh: one .glb beside the models (export.mesh_entry)
    from onerig.export import mesh_entry
    rig = import_rig(gltf, RIG_DIR / "robot.roles.json", name="body")
    stage = tmp_path / "stage"
    stage.mkdir()
    entry = mesh_entry(rig, tmp_path, stage)
    assert entry["file"] == "body.glb" and (stage / "body.glb").read_bytes() == packed.read_bytes()
    (tmp_path / "body 0.bin").unlink()
    with pytest.raises(RigError, match=r"body\.gltf: buffer file 'body%200\.bin' not found"):
        pack_glb(gltf)
