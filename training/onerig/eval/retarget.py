"""The kinematic baseline: one rig's model driving another rig by retargeting, no training.

What a user could pick instead of a learned transfer: R1's model (the source) runs on R1's
skeleton toward the new rig's targets mapped into R1's proportions; every frame its pose is
carried onto the new rig (the target) and its hands and feet are put where R1's went, scaled
by the ratio of the limbs' lengths, with two-bone IK (kinematics.Limbs). Scored by the same
closed loops and metrics as a model of the target rig (`evaluate_retarget`), so it is one more
row of the transfer table: the learned transfer should beat it on naturalness and match it on
reach.

The carry-over, per frame, in root space (both rigs' rest local rotations are identity, so
root-space rotations of joints with the same role mean the same thing on both):
- joints with a role (hips, chest, neck, head, clavicles, the limbs' joints, hands, feet,
  toes) take the source joint's root-space rotation; the spine's joints between hips and chest
  take the source spine joint at the same fraction of the spine; every other joint (fingers,
  twist joints, extra spine or neck joints) keeps its local rotation of the target clip's first
  frame;
- the root joint moves as the source's, scaled by the ratio of the legs' lengths;
- hands and feet: e_target = anchor_target + (e_source - anchor_source) * s, anchors the upper
  arms' (thighs') rest positions, s the ratio of the arm's (leg's) chain length; and targets
  the other way, t_source = anchor_source + (t_target - anchor_target) / s.
Velocities are the target pose's frame differences (they are not scored or drawn).
"""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from onerig.data.dataset import generator_config, load_dataset, split_indices
from onerig.data.features import K, N_COST, costs_from_pose, groups, input_layout, joint_positions, joint_rotations
from onerig.kinematics import Limbs, local_from_global, matrix_to_6d, root_frame, sixd_to_matrix, to_root_space
from onerig.models.omg import OMG
from onerig.rigs import KEY_ROLES, ROLE_NAMES, Rig, parse_rig

# the limb whose chain length scales each key joint (KEY_ROLES' order) and the joint it hangs from
KEY_CHAINS = (("left_upper_arm", "left_hand"), ("right_upper_arm", "right_hand"),
              ("left_thigh", "left_foot"), ("right_thigh", "right_foot"))


def rest_root_space(rig: Rig) -> np.ndarray:
    """The rig's rest joint positions [J, 3] in its root space."""
    p = torch.from_numpy(rig.rest_positions()).double()
    rp, rr = root_frame(p[rig.role("left_thigh")], p[rig.role("right_thigh")])
    return to_root_space(p, None, rp, rr)[0].numpy()


def chain_length(rig: Rig, a: str, b: str) -> float:
    """Length of the bone chain from role a down to role b (m)."""
    ia, i, n = rig.role(a), rig.role(b), 0.0
    while i != ia:
        n += float(np.linalg.norm(rig.offsets[i]))
        i = int(rig.parents[i])
    return n


def joint_map(source: Rig, target: Rig) -> np.ndarray:
    """[J_target]: the source joint whose root-space rotation each target joint takes, or -1
    (keeps its own local rotation)."""
    out = np.full(target.num_joints, -1)
    for r in ROLE_NAMES:
        if target.has_role(r) and source.has_role(r):
            out[target.role(r)] = source.role(r)
    ss, ts = source.spine, target.spine
    for i, j in enumerate(ts):
        f = i / max(len(ts) - 1, 1)
        out[j] = ss[round(f * (len(ss) - 1))]
    return out


class Retarget:
    """A source rig's model as a model of the target rig, for the closed loops of onerig.eval
    (closed_loop, reactive_loop): the same step / control_for / sl / eval interface, the
    source's own pose and state carried in `state`. Only closed loops are meaningful: the step
    ignores the pose it is given (the target's) and advances the source's."""

    def __init__(self, model: OMG, source: Rig, target: Rig, source_start: torch.Tensor, target_start: torch.Tensor,
                 fps: float = 60.0):
        """source_start: a source frame [F_source] the source model starts from (phase and
        pose); target_start: a target frame [F_target] whose pose gives the target's local
        rotations of joints without a source counterpart and its root's starting point; fps:
        the target data's (for the carried pose's velocities)."""
        self.model, self.source, self.target = model, source, target
        self.sl = groups(target.num_joints)
        self.js, self.jt = source.num_joints, target.num_joints
        ssl = model.sl
        self.start_phase, self.start_pose = source_start[ssl["P"]].double(), source_start[ssl["S"]].double()
        t_pose = target_start[self.sl["S"]].double()
        self.t_local0 = local_from_global(list(target.parents), sixd_to_matrix(joint_rotations(t_pose, self.jt)))
        self.t_root0 = joint_positions(t_pose, self.jt)[0]
        self.s_root0 = joint_positions(self.start_pose, self.js)[0]
        self.map = joint_map(source, target)
        self.limbs = Limbs(target)
        rs, rt = rest_root_space(source), rest_root_space(target)
        self.anchor_s = torch.tensor(np.stack([rs[source.role(a)] for a, _ in KEY_CHAINS]))  # [K, 3]
        self.anchor_t = torch.tensor(np.stack([rt[target.role(a)] for a, _ in KEY_CHAINS]))
        self.scale = torch.tensor([chain_length(target, a, b) / chain_length(source, a, b) for a, b in KEY_CHAINS],
                                  dtype=torch.float64)[:, None]  # [K, 1]
        self.leg = float(self.scale[2:].mean())
        self.limb_of_key = [self.limbs.ends.index(target.role(r)) for r in KEY_ROLES]  # Limbs' order
        self.fps = fps
        self.key_s, self.key_t = source.key_joints, target.key_joints
        # what the closed loops read of a model's config: the aim's integral, on the target's hands
        self.cfg = SimpleNamespace(aim_integral=model.cfg.aim_integral, fps=fps, joints=self.jt,
                                   key=list(target.key_joints))

    def eval(self):
        self.model.eval()
        return self

    def control_for(self, pose: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """The target's X^V for a target pose (costs recomputed from it), as OMG.control_for."""
        return torch.cat([control[..., :-N_COST], costs_from_pose(pose, control, self.jt, self.key_t)], -1)

    def to_source_control(self, control: torch.Tensor) -> torch.Tensor:
        """Target X^V [B, 15K] -> source X^V: the key joints' target positions mapped into the
        source's proportions, rotations as they are (costs left for control_for)."""
        out = control.clone().double()
        tp = out[..., :3 * K].reshape(out.shape[:-1] + (K, 3))
        out[..., :3 * K] = (self.anchor_s + (tp - self.anchor_t) / self.scale).flatten(-2)
        return out

    def carry(self, pose_s: torch.Tensor, prev_t: torch.Tensor | None) -> torch.Tensor:
        """Source pose rows [B, 12 J_s] -> target pose rows [B, 12 J_t] (see the module's doc)."""
        b = pose_s.shape[0]
        rot_s = sixd_to_matrix(joint_rotations(pose_s, self.js))
        pos_s = joint_positions(pose_s, self.js)
        rot = torch.empty(b, self.jt, 3, 3, dtype=torch.float64)
        par = self.target.parents
        for j in range(self.jt):
            m = self.map[j]
            if m >= 0:
                rot[:, j] = rot_s[:, m]
            elif par[j] < 0:
                rot[:, j] = self.t_local0[j]
            else:
                rot[:, j] = rot[:, par[j]] @ self.t_local0[j]
        root = self.t_root0 + (pos_s[:, 0] - self.s_root0) * self.leg
        ends_k = self.anchor_t + (pos_s[:, self.key_s] - self.anchor_s) * self.scale  # [B, K, 3]
        ends = torch.empty(b, 4, 3, dtype=torch.float64)
        for k, limb in enumerate(self.limb_of_key):
            ends[:, limb] = ends_k[:, k]
        rot, pos = self.limbs.reach(rot, root, ends)
        lay = input_layout(self.jt)["pose"]
        out = torch.zeros(b, 12 * self.jt, dtype=torch.float64)
        out[:, slice(*lay["pos"])] = pos.flatten(-2)
        out[:, slice(*lay["rot"])] = matrix_to_6d(rot).flatten(-2)
        if prev_t is not None:
            out[:, slice(*lay["vel"])] = (out[:, slice(*lay["pos"])] - prev_t[:, slice(*lay["pos"])].double()) * self.fps
        return out

    def step(self, phase, pose, control, state=None):
        """One frame: the source model steps from its own pose toward the mapped targets; its
        new pose is carried onto the target. state: (source phase, source pose, source model
        state, last target pose)."""
        if state is None:
            b = control.shape[0]
            sp, spose, sstate, prev = self.start_phase.expand(b, -1), self.start_pose.expand(b, -1), None, pose
        else:
            sp, spose, sstate, prev = state
        dt = next(self.model.parameters()).dtype
        c_s = self.model.control_for(spose.to(dt), self.to_source_control(control).to(dt))
        out = self.model.step(sp.to(dt), spose.to(dt), c_s, sstate)
        pose_t = self.carry(out["pose"].double(), prev).to(control.dtype)
        return {"state": (out["phase"], out["pose"], out["state"], pose_t), "phase": out["phase"].to(control.dtype),
                "pose": pose_t}


@torch.no_grad()
def evaluate_retarget(model: OMG, source_data: str | Path, target_data: str | Path, split: str = "test",
                      max_clips: int | None = None) -> dict:
    """The kinematic baseline's metrics on the target rig's clips: the same closed loops and
    metrics as eval.evaluate (no teacher-forced one-step: the source model never sees the
    target's true pose)."""
    from onerig.eval import closed_loop, loop_aim, metrics, reactive_metrics
    ds, dt_ = load_dataset(source_data), load_dataset(target_data)
    source = parse_rig(ds["schema"]["rig"], str(source_data))
    target = parse_rig(dt_["schema"]["rig"], str(target_data))
    x = dt_["X"][split_indices(dt_, split)[:max_clips]]
    xs = ds["X"][split_indices(ds, split)[:1]]
    fps, cfg = dt_["schema"]["fps"], generator_config(dt_)
    rt = Retarget(model, source, target, torch.from_numpy(xs[0, 0]), torch.from_numpy(x[0, 0]), fps)
    xt = torch.from_numpy(x)
    pred = closed_loop(rt, xt, loop_aim(rt, target, cfg)).numpy()
    return {"rig": target.name, "split": split, "model": "kinematic-retarget", "source_rig": source.name,
            "pose": "drawn",
            "closed_loop": metrics(target, pred, x, fps, dt_["mean"], dt_["std"], cfg.contact_radius),
            "reactive": reactive_metrics(target, rt, x, cfg, drawn=True)}
