"""Per-frame features, exactly as thesis 4.1.2-4.1.4, all in root space.

X = X^P | X^S | X^V, with J joints and K = 4 key joints (left hand, right hand, left foot,
right foot):
  phase        X^P  2K  local motion phase (dsin, dcos) per key joint
  pos          X^S  3J  joint positions
  rot          X^S  6J  joint rotations as (forward, up) vectors
  vel          X^S  3J  joint linear velocities (m/s; 0 on the first frame)
  target_pos   X^V  3K  target positions
  target_rot   X^V  6K  target rotations (forward, up)
  cost_pos     X^V  3K  target - joint position
  cost_rot     X^V  3K  angles between the target's and the joint's right, up and forward
                        axes, divided by pi
Every block is joint-major (joint 0's xyz, then joint 1's ...). This module is the one place
the layout is defined: `layout` (absolute columns of a frame), `groups` (the three groups and
the costs as slices) and `input_layout` (the blocks inside each graph input, what the manifest
carries to the runtime) all derive from BLOCKS.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import torch

from onerig.data.phase import local_phase
from onerig.kinematics import Kinematics, matrix_to_6d, quat_to_matrix, root_frame, sixd_to_matrix, to_root_space
from onerig.rigs import Rig

K = 4
BLOCKS = (  # (name, group, width per joint, per "joint" or "key")
    ("phase", "P", 2, "key"),
    ("pos", "S", 3, "joint"),
    ("rot", "S", 6, "joint"),
    ("vel", "S", 3, "joint"),
    ("target_pos", "V", 3, "key"),
    ("target_rot", "V", 6, "key"),
    ("cost_pos", "V", 3, "key"),
    ("cost_rot", "V", 3, "key"),
)
INPUTS = {"P": "phase", "S": "pose", "V": "control"}  # feature group -> the step graph's input
COST_BLOCKS = ("cost_pos", "cost_rot")  # the part of X^V the model predicts and the loop recomputes
TARGET_BLOCKS = ("target_pos", "target_rot")  # the part of X^V the page sets


def _width(names, joints: int = 0) -> int:
    return sum(w * (joints if per == "joint" else K) for n, g, w, per in BLOCKS if n in names or g in names)


N_PHASE, N_CONTROL = _width(("P",)), _width(("V",))  # 8, 60 (rig-independent: per key joint)
N_COST, N_TARGETS = _width(COST_BLOCKS), _width(TARGET_BLOCKS)  # 24, 36


def pose_width(joints: int) -> int:
    """Width of X^S, the pose block (12J)."""
    return _width(("S",), joints)


@functools.lru_cache(maxsize=None)
def _layout(joints: int) -> tuple:
    out, start = {}, 0
    groups: dict[str, list[int]] = {}
    for name, group, width, per in BLOCKS:
        n = width * (joints if per == "joint" else K)
        out[name] = (start, start + n)
        groups.setdefault(group, []).extend([start, start + n])
        start += n
    for g, v in groups.items():
        out[g] = (min(v), max(v))
    return tuple(out.items())


def layout(rig: Rig | int) -> dict[str, tuple[int, int]]:
    """Feature block name -> (start, stop) columns of a frame; also "P", "S", "V" for the
    three groups. rig: a Rig or its joint count J."""
    return dict(_layout(rig if isinstance(rig, int) else rig.num_joints))


def num_features(rig: Rig | int) -> int:
    return layout(rig)["V"][1]


def groups(joints: int) -> dict[str, slice]:
    """Slices of a frame: the groups "P", "S", "V" and "cost" (the costs inside X^V)."""
    lay = layout(joints)
    out = {g: slice(*lay[g]) for g in INPUTS}
    out["cost"] = slice(lay[COST_BLOCKS[0]][0], lay[COST_BLOCKS[-1]][1])
    return out


def input_layout(joints: int) -> dict[str, dict[str, list[int]]]:
    """The blocks inside each step-graph input, offsets relative to the input:
    {"phase": {"phase": [0, 8]}, "pose": {"pos": [0, 3J], ...}, "control": {...}}."""
    lay = layout(joints)
    out: dict[str, dict[str, list[int]]] = {name: {} for name in INPUTS.values()}
    for block, group, _, _ in BLOCKS:
        g0 = lay[group][0]
        out[INPUTS[group]][block] = [lay[block][0] - g0, lay[block][1] - g0]
    return out


def joint_positions(pose, joints: int):
    """Joint positions [..., J, 3] of pose blocks X^S [..., 12J] (numpy or torch)."""
    a, b = input_layout(joints)["pose"]["pos"]
    return pose[..., a:b].reshape(tuple(pose.shape[:-1]) + (joints, 3))


def joint_rotations(pose, joints: int):
    """Joint rotations as 6D (forward, up) [..., J, 6] of pose blocks X^S [..., 12J]."""
    a, b = input_layout(joints)["pose"]["rot"]
    return pose[..., a:b].reshape(tuple(pose.shape[:-1]) + (joints, 6))


def rotation_cost(target_rot: torch.Tensor, joint_rot: torch.Tensor) -> torch.Tensor:
    """Angles between matching axes (right, up, forward) / pi. [..., 3, 3] x2 -> [..., 3].

    The value is arccos of the dot product clamped to [-1, 1] (0 at perfect alignment), in the
    data and in every rollout alike. When a gradient is taken, it flows through arccos clamped
    to +-(1 - 1e-6), where its derivative is finite (a straight-through guard: the value stays
    the exact one)."""
    dot = (target_rot * joint_rot).sum(-2)  # column-wise dot products
    exact = torch.arccos(dot.clamp(-1.0, 1.0))
    if torch.is_grad_enabled() and dot.requires_grad:
        safe = torch.arccos(dot.clamp(-1 + 1e-6, 1 - 1e-6))
        exact = safe + (exact - safe).detach()
    return exact / math.pi


def costs_from_pose(pose: torch.Tensor, control: torch.Tensor, joints: int, key: list[int]) -> torch.Tensor:
    """Cost features recomputed from a (decoded) pose and the targets, differentiably.

    pose [..., 12J] (the X^S block), control [..., 15K] (the X^V block) -> [..., 6K] =
    cost_pos (3K) | cost_rot (3K). Used by the closed-loop rollout (a moved target takes effect
    through it) and by autoregressive training.
    """
    c = input_layout(joints)["control"]
    key_t = torch.as_tensor(key)
    pos = joint_positions(pose, joints)[..., key_t, :]
    rot = sixd_to_matrix(joint_rotations(pose, joints)[..., key_t, :])
    tp = control[..., slice(*c["target_pos"])].unflatten(-1, (K, 3))
    tr = sixd_to_matrix(control[..., slice(*c["target_rot"])].unflatten(-1, (K, 6)))
    costs = {"cost_pos": (tp - pos).flatten(-2), "cost_rot": rotation_cost(tr, rot).flatten(-2)}
    return torch.cat([costs[b] for b in COST_BLOCKS], -1)


def key_targets(rig: Rig, hand_pos: torch.Tensor, hand_rot: torch.Tensor):
    """Hand targets [..., 2, 3], [..., 2, 3, 3] -> all key targets [..., K, 3], [..., K, 3, 3].
    Feet targets are their rest poses (feet stay planted)."""
    rest = torch.tensor(rig.rest_positions(), dtype=hand_pos.dtype)
    feet = rest[[rig.role("left_foot"), rig.role("right_foot")]].expand(hand_pos.shape[:-2] + (2, 3))
    eye = torch.eye(3, dtype=hand_pos.dtype).expand(hand_rot.shape[:-3] + (2, 3, 3))
    return torch.cat([hand_pos, feet], -2), torch.cat([hand_rot, eye], -3)


def compute_features(rig: Rig, q: np.ndarray, hand_target_pos: np.ndarray, hand_target_quat: np.ndarray,
                     contacts: np.ndarray, fps: float, kin: Kinematics | None = None) -> np.ndarray:
    """Raw clip data -> features X [N, T, F] (float32).

    q [N, T, D] DOF values; hand_target_pos [N, T, 2, 3] world; hand_target_quat [N, T, 2, 4]
    (x, y, z, w) world; contacts [N, T, K]. Computed in float64 from exactly these values, so
    recomputing from the stored (float32) raw arrays reproduces the stored features bit for bit.
    """
    kin = kin or Kinematics(rig)
    qt = torch.tensor(q, dtype=torch.float64)
    pos, rot = kin(qt)  # [N, T, J, 3], [N, T, J, 3, 3]
    root_p, root_r = root_frame(pos[..., rig.role("left_thigh"), :], pos[..., rig.role("right_thigh"), :])
    pos, rot = to_root_space(pos, rot, root_p, root_r)
    vel = torch.zeros_like(pos)
    vel[:, 1:] = (pos[:, 1:] - pos[:, :-1]) * fps
    tp, tr = key_targets(rig, torch.tensor(hand_target_pos, dtype=torch.float64),
                         quat_to_matrix(torch.tensor(hand_target_quat, dtype=torch.float64)))
    tp, tr = to_root_space(tp, tr, root_p, root_r)
    key = rig.key_joints
    cost_p = tp - pos[..., key, :]
    cost_r = rotation_cost(tr, rot[..., key, :, :])
    phase = torch.tensor(local_phase(contacts))
    n, t = q.shape[:2]
    blocks = [phase, pos, matrix_to_6d(rot), vel, tp, matrix_to_6d(tr), cost_p, cost_r]
    return torch.cat([b.reshape(n, t, -1) for b in blocks], -1).to(torch.float32).numpy()
