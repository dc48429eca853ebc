"""Batched damped-least-squares IK with a posture prior, for the reaching generator.

Why by hand: no maintained Python IK library solves thousands of independent rigs at once with
joint limits and a per-joint posture prior; this is ~one Gauss-Newton step on

    |W^1/2 (J dq - e)|^2 + |K^1/2 (q + dq - q_pref)|^2 + s |q + dq - q_prev|^2 + lambda^2 |dq|^2

per call, vectorised over the batch. Objectives: hand positions and orientations, and a soft
head look-at. Legs, hips and fingers are not solved: they stay at rest, so feet are planted by
construction, and the spine bends and twists to reach far targets. The one exception is a
hip hinge: the pelvis may pitch forward about the axis through both hip joints while the thighs
counter-rotate by the same angle, so the legs keep their world pose and the feet stay exactly
planted while the character bows toward low targets.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from onerig.kinematics import Kinematics, matrix_to_axis_angle
from onerig.rigs import Rig


ARM_LOWER_DEG = 75.0  # how far the preferred pose lowers an arm held out sideways at rest


@dataclass
class IKConfig:
    iterations: int = 3  # Gauss-Newton steps per frame (warm-started from the previous frame)
    damping: float = 0.05  # lambda: Levenberg-Marquardt damping
    smooth: float = 0.05  # pull toward last frame's pose: a velocity penalty against chatter
    rot_weight: float = 0.12  # m per rad: orientation matters less than position
    look_weight: float = 0.03
    max_step: float = 0.12  # m: clamp the position error seen by one step
    max_speed: float = 6.0  # rad/s: joint speed limit per DOF (Bio-IK's "maximum velocity")
    max_accel: float = 60.0  # rad/s^2: a joint cannot reverse in one frame, so no chatter
    max_hand_speed: float = 2.5  # m/s: a hand far behind its path catches up no faster
    # posture prior stiffness per joint group (pulls toward rest); the spine is stiffer than
    # the arms so it only leans and twists when the arms alone fall short
    k_spine: float = 0.06
    k_neck: float = 0.02
    k_clavicle: float = 0.03
    k_arm: float = 0.003
    k_twist: float = 0.01
    k_hand: float = 0.02
    k_pelvis: float = 0.08
    hip_hinge: bool = True
    elbow_bend_deg: float = 20.0  # the preferred (home) pose relaxes the elbows by this much


class ReachIK:
    """IK over the DOFs that move in reaching: spine, neck, head, clavicles, arms, hands."""

    def __init__(self, rig: Rig, cfg: IKConfig, dtype=torch.float64):
        self.rig, self.cfg = rig, cfg
        self.kin = Kinematics(rig, dtype)
        self.hands = [rig.role("left_hand"), rig.role("right_hand")]
        self.head = rig.role("head")
        hips = rig.role("hips")
        chains = set()
        for end in self.hands + [self.head]:
            j = end
            while j >= 0 and j != hips:
                chains.add(j)
                j = int(rig.parents[j])
        act = [i for i, d in enumerate(rig.dofs) if d.is_rotation and d.joint in chains]
        self.hinge = self._hip_hinge(hips) if cfg.hip_hinge else None
        if self.hinge is not None:
            act.append(self.hinge["pitch"])
        self.active = torch.tensor(act)
        joints = self.kin.dof_joint[self.active].tolist()
        self.pivot_joint = torch.tensor(joints)
        self.lo, self.hi = self.kin.lo[self.active].clone(), self.kin.hi[self.active].clone()
        if self.hinge is not None:  # the thighs must be able to counter-rotate
            self.lo[-1] = max(self.lo[-1], -self.hinge["thigh_hi"])
            self.hi[-1] = min(self.hi[-1], -self.hinge["thigh_lo"])
        # column masks [3(hand L, hand R, head), n]: which DOFs move which end effector
        anc = [[rig.is_ancestor(j, e) for j in joints] for e in self.hands + [self.head]]
        self.moves = torch.tensor(anc, dtype=dtype)
        neck_head = {rig.role("head")} | ({rig.role("neck")} if rig.has_role("neck") else set())
        self.moves[2] *= torch.tensor([float(j in neck_head) for j in joints], dtype=dtype)
        self.q_pref = self._preferred_pose()
        # [2] DOF index lists (into the rig's DOFs) that move only the left / only the right hand
        only = [(self.moves[h] > 0) & (self.moves[1 - h] == 0) for h in range(2)]
        self.arm_dofs = [self.active[o] for o in only]
        # the prior competes with J^T J, which grows with limb length squared: scale it with the
        # rig so a small rig bends like a big one (scale = hips height / 1 m)
        self.scale = float(rig.rest_positions()[hips, 1])
        self.stiff = torch.tensor([self._stiffness(j, i) for j, i in zip(joints, act)], dtype=dtype) * self.scale ** 2

    def _preferred_pose(self) -> torch.Tensor:
        """[D] the pose the prior pulls toward and clips start from: rest, with the elbows
        (each forearm's first rotation DOF) bent by elbow_bend_deg within their limits.
        A straight arm is a singular IK pose; a slightly bent one is also how people stand.
        An arm held out sideways at rest (a T-pose rig) is lowered by arm_lower_deg first (its
        upper arm's z, as importers.ROLE_DOF_ARM_OUT), so its hands rest by its sides too (a
        constant, not a config field: rigs with hanging arms, the bundled five, are unchanged)."""
        from onerig.rigs.importers import arms_out_at_rest

        q = self.kin.rest_dofs()
        rest = self.rig.rest_positions()
        roles = {f"{s}_{r}": self.rig.role(f"{s}_{r}") for s in ("left", "right") for r in ("upper_arm", "forearm")}
        for s in arms_out_at_rest(rest, roles):
            j = self.rig.role(f"{s}_upper_arm")
            z = [i for i, d in enumerate(self.rig.dofs) if d.joint == j and d.axis == "z"]
            if z:  # left arm along +X: negative z lowers it; the right one mirrors
                d, a = self.rig.dofs[z[0]], math.radians(ARM_LOWER_DEG) * (-1 if s == "left" else 1)
                q[z[0]] = min(max(a, d.lo), d.hi)
        for s in ("left", "right"):
            j = self.rig.role(f"{s}_forearm")
            rot = [i for i, d in enumerate(self.rig.dofs) if d.joint == j and d.is_rotation]
            if rot:
                d = self.rig.dofs[rot[0]]
                bend = math.radians(self.cfg.elbow_bend_deg)
                q[rot[0]] = -bend if d.lo <= -bend else (bend if d.hi >= bend else 0.0)
        return q

    def _hip_hinge(self, hips: int) -> dict | None:
        """DOF indices for the hip hinge, or None if this rig's DOF layout cannot do it exactly.

        Needs: an "x" rotation DOF on the hips, translations ty/tz on the root, and thighs whose
        first rotation DOF is "x" (so thigh = R_x(-pitch) undoes the pelvis pitch exactly).
        """
        rig = self.rig
        by_axis = {d.axis: i for i, d in enumerate(rig.dofs) if d.joint == hips}
        thighs = [rig.role("left_thigh"), rig.role("right_thigh")]
        if "x" not in by_axis or "ty" not in by_axis or "tz" not in by_axis:
            return None
        if any(int(rig.parents[t]) != hips for t in thighs):
            return None
        tx = []
        for t in thighs:
            rot = [i for i, d in enumerate(rig.dofs) if d.joint == t and d.is_rotation]
            if not rot or rig.dofs[rot[0]].axis != "x":
                return None
            tx.append(rot[0])
        rest = torch.tensor(rig.rest_positions(), dtype=self.kin.dtype)
        # pivot: the point on the hip axis (mean of the two hip joints)
        pivot = rest[thighs].mean(0)
        return {"pitch": by_axis["x"], "ty": by_axis["ty"], "tz": by_axis["tz"], "thighs": tx,
                "pivot": pivot, "root": rest[hips],
                "thigh_lo": max(rig.dofs[i].lo for i in tx), "thigh_hi": min(rig.dofs[i].hi for i in tx)}

    def couple_hinge(self, q: torch.Tensor) -> torch.Tensor:
        """Set root translation and thigh pitch from the pelvis pitch (in place; q [B, D])."""
        h = self.hinge
        if h is None:
            return q
        th = q[:, h["pitch"]]
        c, s = torch.cos(th), torch.sin(th)
        d = h["root"] - h["pivot"]  # root relative to the hip axis; R_x acts on (y, z)
        q[:, h["ty"]] = h["pivot"][1] + c * d[1] - s * d[2] - h["root"][1]
        q[:, h["tz"]] = h["pivot"][2] + s * d[1] + c * d[2] - h["root"][2]
        for i in h["thighs"]:
            q[:, i] = -th
        return q

    def _stiffness(self, joint: int, dof: int) -> float:
        r, c = self.rig, self.cfg
        if self.hinge is not None and dof == self.hinge["pitch"]:
            return c.k_pelvis
        if joint in r.spine:
            return c.k_spine
        if joint in (r.role("head"),) or (r.has_role("neck") and joint == r.role("neck")):
            return c.k_neck
        for s in ("left", "right"):
            if r.has_role(f"{s}_shoulder") and joint == r.role(f"{s}_shoulder"):
                return c.k_clavicle
            if joint == r.role(f"{s}_hand"):
                return c.k_hand
            if joint in (r.role(f"{s}_upper_arm"), r.role(f"{s}_forearm")):
                return c.k_arm
        return c.k_twist  # twist/roll joints between the arm roles

    def solve(self, q: torch.Tensor, q_prev: torch.Tensor, hand_pos: torch.Tensor, hand_rot: torch.Tensor,
              look_at: torch.Tensor, fps: float, iterations: int | None = None, speed_limit: bool = True,
              prior_scale: float | torch.Tensor = 1.0, v_prev: torch.Tensor | None = None,
              q_pref: torch.Tensor | None = None):
        """One frame of tracking.

        q, q_prev [B, D] (q_prev: last frame, for the speed limit; v_prev [B, D] its change from the
        frame before, for the acceleration limit; q_pref [B, D] overrides the preferred pose);
        hand_pos [B, 2, 3] desired
        wrist positions; hand_rot [B, 2, 3, 3] desired wrist orientations; look_at [B, 3].
        prior_scale (a float or [B, 1]) < 1 weakens the posture prior: the static reachability
        check uses it, and the generator relaxes it while a hand is still short of its target.
        Returns q [B, D].
        """
        c = self.cfg
        kin, act = self.kin, self.active
        lo, hi = self.lo, self.hi
        if speed_limit:
            dmax = c.max_speed / fps
            step_lo, step_hi = torch.full_like(q_prev[:, act], -dmax), torch.full_like(q_prev[:, act], dmax)
            if v_prev is not None:
                amax = c.max_accel / fps ** 2
                step_lo = torch.maximum(step_lo, v_prev[:, act] - amax)
                step_hi = torch.minimum(step_hi, v_prev[:, act] + amax)
            # joint limits always win over the motion limits
            lo, hi = lo.expand_as(step_lo), hi.expand_as(step_hi)
            lo, hi = (torch.clamp(q_prev[:, act] + step_lo, lo, hi), torch.clamp(q_prev[:, act] + step_hi, lo, hi))
        stiff = self.stiff * prior_scale
        pref = (self.q_pref if q_pref is None else q_pref)[..., act]
        smooth = c.smooth if speed_limit else 0.0
        # row weights [B, 15]: hand positions, hand rotations (relaxed with the prior), look-at
        ps = torch.as_tensor(prior_scale, dtype=q.dtype).reshape(-1, 1).expand(len(q), 1)
        pw, rw = torch.ones(len(q), 3, dtype=q.dtype), (c.rot_weight ** 2) * ps.expand(len(q), 3)
        w = torch.cat([pw, rw, pw, rw, torch.full((len(q), 3), (c.look_weight * self.scale) ** 2, dtype=q.dtype)], 1)
        for it in range(c.iterations if iterations is None else iterations):
            local, partials = kin.local_rotations(q, keep_partials=True)
            pos, rot = kin.forward(q, local)
            if it == 0 and speed_limit:  # this frame's goal: at most max_hand_speed away
                start = pos[:, self.hands]
                step = hand_pos - start
                n_ = step.norm(dim=-1, keepdim=True)
                hand_pos = start + step * torch.clamp(c.max_hand_speed / fps / n_.clamp_min(1e-9), max=1.0)
            axes = kin.dof_axes_world(rot, partials, act)  # [B, n, 3]
            piv = pos[:, self.pivot_joint]  # [B, n, 3]
            if self.hinge is not None:
                piv = piv.clone()
                piv[:, -1] = self.hinge["pivot"]
            rows, errs = [], []
            for h, jh in enumerate(self.hands):
                jp = torch.cross(axes, pos[:, jh, None] - piv, dim=-1) * self.moves[h][None, :, None]
                jr = axes * self.moves[h][None, :, None]
                e = hand_pos[:, h] - pos[:, jh]
                norm = e.norm(dim=-1, keepdim=True)
                e = e * torch.clamp(c.max_step / norm.clamp_min(1e-9), max=1.0)
                er = matrix_to_axis_angle(hand_rot[:, h] @ rot[:, jh].transpose(-1, -2))
                rows += [jp, jr]
                errs += [e, er]
            # look-at: rotate the head's forward axis toward the target direction
            f = rot[:, self.head, :, 2]
            d = torch.nn.functional.normalize(look_at - pos[:, self.head], dim=-1)
            rows.append(axes * self.moves[2][None, :, None])
            errs.append(torch.cross(f, d, dim=-1))
            jac = torch.cat(rows, -1).transpose(-1, -2)  # [B, 15, n]
            err = torch.cat(errs, -1)  # [B, 15]
            jtw = jac.transpose(-1, -2) * w[:, None, :]  # [B, n, 15]
            a = jtw @ jac + torch.diag_embed(stiff + smooth + c.damping ** 2 + 0 * q[:, :1])
            b = ((jtw @ err[..., None])[..., 0] - stiff * (q[:, act] - pref)
                 + smooth * (q_prev[:, act] - q[:, act]))
            dq = torch.cholesky_solve(b[..., None], torch.linalg.cholesky(a))[..., 0]  # a is SPD
            qa = torch.clamp(q[:, act] + dq, lo, hi)
            q = q.clone()
            q[:, act] = qa
            self.couple_hinge(q)
        return q
