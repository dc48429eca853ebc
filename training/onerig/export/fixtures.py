"""Parity fixtures for `npm test`, produced by the reference (PyTorch) implementation.

features-<rig>.json  the TypeScript feature pipeline against onerig.kinematics / features:
                     6D <-> matrix <-> quaternion, local rotations, FK, root space, costs,
                     target orientation
steps/<model>.json   one step of the model on STEP_BATCH held-out rows, with per-output
                     tolerances (onnxruntime-web must match PyTorch within them)
rollouts/<model>.json the closed loop (eval.closed_loop, which is the browser's loop) from a test
                     clip's first frame with its targets: key joint positions every frame
Matrices are row-major 9-vectors, quaternions (x, y, z, w). Numbers are rounded to 7 decimals
(0.1 um / 1e-7 rad) to keep the files small; inputs are rounded *before* the reference
computes from them, so rounding never shows up as a difference.
"""
from __future__ import annotations

import numpy as np
import torch

from onerig.data.features import N_TARGETS, costs_from_pose, groups, input_layout, joint_positions, joint_rotations
from onerig.data.reaching import target_rotation
from onerig.eval import closed_loop
from onerig.eval.aim import AimIntegral
from onerig.export.step_graph import example_inputs, io_names
from onerig.kinematics import (Limbs, forward_kinematics, local_from_global, matrix_to_6d, matrix_to_quat,
                               quat_to_matrix, root_frame, sixd_to_matrix, to_root_space)
from onerig.models.omg import OMG
from onerig.rigs import Rig

DECIMALS = 7
STEP_TOLERANCE = {"next_phase": 1e-4, "next_pose": 1e-4, "next_cost": 1e-4, "gating": 1e-5,
                  "h_next": 1e-5, "c_next": 1e-5}
ROLLOUT_TOLERANCE_M = 1e-3  # hand and foot positions, every frame


def r(a) -> list:
    """Rounded nested lists (what goes into the JSON)."""
    return np.round(np.asarray(a, dtype=np.float64), DECIMALS).tolist()


def rounded(a: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(a, dtype=np.float64), DECIMALS).astype(np.float32)


def feature_fixture(rig: Rig, x_test: np.ndarray, home: dict) -> dict:
    """home: the manifest rig entry's "home" (root space), which the browser uses."""
    j = rig.num_joints
    f = torch.from_numpy(rounded(x_test[0, 40])).double()  # one mid-reach frame
    sl = groups(j)
    pose, control = f[sl["S"]], f[sl["V"]]
    six = joint_rotations(pose, j)
    mat = sixd_to_matrix(six)
    quat = matrix_to_quat(mat)
    local = local_from_global(rig.parents, mat)
    pos = joint_positions(pose, j)
    fk_pos, fk_rot = forward_kinematics(rig.parents, torch.tensor(rig.offsets), local, pos[0])
    hips = [rig.role("left_thigh"), rig.role("right_thigh")]
    # a turned, shifted character: its hips in a world frame, and points/rotations into root space
    yaw = torch.tensor([[0.8, 0.0, 0.6], [0.0, 1.0, 0.0], [-0.6, 0.0, 0.8]], dtype=torch.float64)
    world_pos = pos @ yaw.T + torch.tensor([1.5, 0.0, -2.0], dtype=torch.float64)
    world_rot = yaw @ mat
    rp, rr = root_frame(world_pos[hips[0]], world_pos[hips[1]])
    back_pos, back_rot = to_root_space(world_pos, world_rot, rp, rr)
    targets = torch.tensor([[0.5, 1.2, 0.4], [-0.3, 0.9, 0.6]], dtype=torch.float64)
    f64 = dict(dtype=torch.float64)
    trot = target_rotation(targets, torch.tensor(home["shoulder"], **f64), torch.tensor(home["hand_pos"], **f64),
                           torch.tensor(home["hand_rot"], **f64).view(2, 3, 3))
    # the drawn pose of a pose whose positions disagree with its rotations: its ends moved, the
    # limbs bent to them (what PoseToBones draws). The left hand 1.5 cm beyond the straight arm
    # from the shoulder (a clavicle's swing makes that up), the right hand far out of reach (its
    # clavicle swings as far as it may), the feet within reach.
    limbs = Limbs(rig)
    moved = pos.clone()
    moved[limbs.ends] += torch.tensor([[0.0, 0.0, 0.0], [0.03, 0.02, -0.04], [-0.5, 0.3, 0.9],
                                       [-0.02, 0.03, 0.05]], dtype=torch.float64)
    left = limbs.ends[0]
    a, b, c = limbs.skeleton(mat, pos[0])[limbs.abc[0]]  # the left arm as FK draws it
    out = torch.nn.functional.normalize(pos[left] - a, dim=0) * ((b - a).norm() + (c - b).norm() + 0.015)
    moved[left] = torch.from_numpy(rounded(a + out)).double()
    moved_pose = pose.clone()
    moved_pose[slice(*input_layout(j)["pose"]["pos"])] = moved.flatten()
    drawn_rot, drawn_pos = limbs.reach(mat, moved[0], moved[limbs.ends])
    return {
        "rig": rig.name, "joints": j, "key": rig.key_joints, "hips": hips,
        "pose": r(pose), "control": r(control),
        "sixd_to_matrix": r(mat.reshape(j, 9)), "matrix_to_quat": r(quat),
        "quat_to_matrix": r(quat_to_matrix(quat).reshape(j, 9)), "matrix_to_6d": r(matrix_to_6d(mat)),
        "local_from_global": r(local.reshape(j, 9)),
        "forward_kinematics": {"pos": r(fk_pos), "rot": r(fk_rot.reshape(j, 9))},
        "limbs": {"pose": r(moved_pose), "ends": limbs.ends, "pos": r(drawn_pos), "rot": r(drawn_rot.reshape(j, 9))},
        "costs_from_pose": r(costs_from_pose(pose, control, j, rig.key_joints)),
        "root_space": {"world_pos": r(world_pos), "world_rot": r(world_rot.reshape(j, 9)),
                       "root_pos": r(rp), "root_rot": r(rr.reshape(9)),
                       "pos": r(back_pos), "rot": r(back_rot.reshape(j, 9))},
        "target_rotation": {"targets": r(targets), "rot": r(trot.reshape(2, 9))},
    }


@torch.no_grad()
def step_fixture(model: OMG, x_test: np.ndarray, batch: int) -> dict:
    rows = rounded(np.stack([x_test[c, 30 + 17 * c] for c in range(batch)]))
    feeds = [torch.from_numpy(rounded(t.numpy())) for t in example_inputs(model, rows)]
    ins, outs = io_names(model)
    state = (feeds[3], feeds[4]) if len(feeds) > 3 else None
    o = model.step(feeds[0], feeds[1], feeds[2], state)
    got = [o["phase"], o["pose"], o["cost"], o["gating"]] + (list(o["state"]) if state else [])
    return {"inputs": {n: {"shape": list(t.shape), "data": r(t.flatten())} for n, t in zip(ins, feeds)},
            "outputs": {n: {"shape": list(t.shape), "data": r(t.flatten())} for n, t in zip(outs, got)},
            "tolerance": {n: STEP_TOLERANCE[n] for n in outs}}


@torch.no_grad()
def rollout_fixture(model: OMG, x_test: np.ndarray, frames: int, reach: dict | None) -> dict:
    """Closed loop from test clip 0's first frame; targets given as change points. reach: the
    rig's reach volume (its manifest entry's), which the aim integral keeps pushed targets in."""
    x = torch.from_numpy(rounded(x_test[:1, :frames]))
    sl = model.sl
    aim = AimIntegral.of(model.cfg, reach)  # the hands' aim integral, if the model steps with one: its push kept
    if aim:
        aim.trace = []
    pred = closed_loop(model, x, aim)[0]
    tgt = x[0, :, sl["V"]][:, :N_TARGETS]  # target_pos 3K | target_rot 6K per frame (X^V starts with them)
    changes = [0] + [t for t in range(1, frames) if not torch.equal(tgt[t], tgt[t - 1])]
    j = model.cfg.joints
    key = model.cfg.key
    pos = joint_positions(pred[:, sl["S"]], j)[:, key]
    return {"frames": frames, "phase": r(x[0, 0, sl["P"]]), "pose": r(x[0, 0, sl["S"]]),
            "targets": [{"frame": t, "data": r(tgt[t])} for t in changes],
            "key_positions": r(pos.reshape(frames, 3 * len(key))),
            # the push on each hand every step (m, its length; frame 0's steps frame 1), [] without one
            "aim_push_m": r(torch.stack(aim.trace)[:, 0].norm(dim=-1)) if aim else [],
            "tolerance_m": ROLLOUT_TOLERANCE_M}
