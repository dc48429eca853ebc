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
Every block is joint-major (joint 0's xyz, then joint 1's ...). `layout(rig)` is the one place
the slices are defined; the dataset schema and the manifest carry it on.
"""
from __future__ import annotations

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


def layout(rig: Rig) -> dict[str, tuple[int, int]]:
    """Feature block name -> (start, stop) columns; also "P", "S", "V" for the three groups."""
    out, start = {}, 0
    groups: dict[str, list[int]] = {}
    for name, group, width, per in BLOCKS:
        n = width * (rig.num_joints if per == "joint" else K)
        out[name] = (start, start + n)
        groups.setdefault(group, []).extend([start, start + n])
        start += n
    for g, v in groups.items():
        out[g] = (min(v), max(v))
    return out


def num_features(rig: Rig) -> int:
    return layout(rig)["V"][1]


def rotation_cost(target_rot: torch.Tensor, joint_rot: torch.Tensor) -> torch.Tensor:
    """Angles between matching axes (right, up, forward) / pi. [..., 3, 3] x2 -> [..., 3]."""
    dot = (target_rot * joint_rot).sum(-2)  # column-wise dot products
    return torch.arccos(dot.clamp(-1.0, 1.0)) / math.pi


def costs_from_pose(pose: torch.Tensor, control: torch.Tensor, joints: int, key: list[int]) -> torch.Tensor:
    """Cost features recomputed from a (decoded) pose and the targets, differentiably.

    pose [..., 12J] (the X^S block: pos 3J | rot 6J | vel 3J), control [..., 15K] (the X^V block)
    -> [..., 6K] = cost_pos (3K) | cost_rot (3K). Used by the closed-loop rollout (a moved
    target takes effect through it) and by autoregressive training.
    """
    key_t = torch.as_tensor(key)
    pos = pose[..., :3 * joints].unflatten(-1, (joints, 3))[..., key_t, :]
    rot = sixd_to_matrix(pose[..., 3 * joints:9 * joints].unflatten(-1, (joints, 6))[..., key_t, :])
    tp = control[..., :3 * K].unflatten(-1, (K, 3))
    tr = sixd_to_matrix(control[..., 3 * K:9 * K].unflatten(-1, (K, 6)))
    dot = (tr * rot).sum(-2).clamp(-1 + 1e-6, 1 - 1e-6)  # finite arccos gradient
    return torch.cat([(tp - pos).flatten(-2), (torch.arccos(dot) / math.pi).flatten(-2)], -1)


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
