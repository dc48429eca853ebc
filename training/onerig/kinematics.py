"""Rotations, forward kinematics and root space, batched in torch.

The same names exist in the browser runtime (web/core/kinematics.ts), so a function here and its
TypeScript twin can be checked against each other by fixtures.

Conventions (shared with the rig format):
- Y up, character faces +Z, the character's left is +X; right-handed.
- Rotation matrices act on column vectors; a joint's world rotation's columns are its local
  axes in world space: column 0 = "right" axis (+X, the character's left at rest), column 1 =
  "up" (+Y), column 2 = "forward" (+Z).
- Quaternions are (x, y, z, w), as in three.js.
- 6D rotation = (forward, up) = (column 2, column 1), the thesis's "pair of Cartesian forward
  and up vectors".
- A joint's local rotation is the product of its DOF rotations in file order (intrinsic):
  R_local = R_a1(t1) @ R_a2(t2) @ R_a3(t3); the root's translation DOFs add to its offset.
"""
from __future__ import annotations

import math

import torch

from onerig.rigs import ROT_AXES, TRANS_AXES, Rig

AXIS_INDEX = {"x": 0, "y": 1, "z": 2, "tx": 0, "ty": 1, "tz": 2}


def skew(v: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3] cross-product matrix."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(v.shape + (3,))


def axis_angle_to_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues. axis [..., 3] unit, angle [...] radians -> [..., 3, 3]."""
    k = skew(axis)
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return eye + s * k + (1 - c) * (k @ k)


def rotvec_to_matrix(v: torch.Tensor) -> torch.Tensor:
    """Rotation vector (axis * angle) [..., 3] -> [..., 3, 3]; the zero vector gives identity."""
    ang = v.norm(dim=-1)
    axis = v / ang.clamp_min(1e-12)[..., None]
    axis = torch.where((ang > 1e-12)[..., None], axis, torch.tensor([1.0, 0, 0], dtype=v.dtype, device=v.device))
    return axis_angle_to_matrix(axis, ang)


def matrix_to_axis_angle(r: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> rotation vector [..., 3] (axis * angle), via quaternions for stability."""
    q = matrix_to_quat(r)
    xyz, w = q[..., :3], q[..., 3:]
    sin_half = xyz.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(sin_half, w)
    scale = torch.where(sin_half > 1e-9, angle / sin_half.clamp_min(1e-12), 2.0 / w.clamp_min(1e-12))
    return xyz * scale


def rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Minimal rotation [..., 3, 3] taking direction a [..., 3] to direction b [..., 3]."""
    a = torch.nn.functional.normalize(a, dim=-1)
    b = torch.nn.functional.normalize(b, dim=-1)
    axis = torch.cross(a, b, dim=-1)
    s = axis.norm(dim=-1)
    c = (a * b).sum(-1)
    # antiparallel: any axis perpendicular to a
    perp = torch.cross(a, torch.tensor([1.0, 0.0, 0.0], dtype=a.dtype, device=a.device).expand_as(a), dim=-1)
    perp = torch.where(perp.norm(dim=-1, keepdim=True) > 1e-6, perp,
                       torch.cross(a, torch.tensor([0.0, 1.0, 0.0], dtype=a.dtype, device=a.device).expand_as(a), dim=-1))
    axis = torch.where((s > 1e-9)[..., None], axis / s.clamp_min(1e-12)[..., None],
                       torch.nn.functional.normalize(perp, dim=-1))
    return axis_angle_to_matrix(axis, torch.atan2(s, c))


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(x, y, z, w) [..., 4] -> [..., 3, 3] (normalises q)."""
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], -1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(r: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> (x, y, z, w) [..., 4] with w >= 0 (Shepperd's method, branch-free)."""
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    # four candidate |components|, pick the largest for a well-conditioned division
    cand = torch.stack([1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22], -1)
    i = cand.argmax(-1, keepdim=True)
    big = torch.sqrt(cand.gather(-1, i).clamp_min(1e-12)) * 0.5  # [..., 1]
    d21, d12 = r[..., 2, 1], r[..., 1, 2]
    d02, d20 = r[..., 0, 2], r[..., 2, 0]
    d10, d01 = r[..., 1, 0], r[..., 0, 1]
    rows = torch.stack([
        torch.stack([cand[..., 0], d01 + d10, d02 + d20, d21 - d12], -1),
        torch.stack([d01 + d10, cand[..., 1], d12 + d21, d02 - d20], -1),
        torch.stack([d02 + d20, d12 + d21, cand[..., 2], d10 - d01], -1),
        torch.stack([d21 - d12, d02 - d20, d10 - d01, cand[..., 3]], -1),
    ], -2)  # [..., 4(case), 4(xyzw)]
    q = rows.gather(-2, i[..., None].expand(i.shape[:-1] + (1, 4))).squeeze(-2) / (4 * big)
    return q * torch.where(q[..., 3:] < 0, -1.0, 1.0)


def matrix_to_6d(r: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> (forward, up) [..., 6]."""
    return torch.cat([r[..., :, 2], r[..., :, 1]], -1)


def sixd_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(forward, up) [..., 6] -> [..., 3, 3], Gram-Schmidt keeping forward exact."""
    f = torch.nn.functional.normalize(d6[..., :3], dim=-1)
    u = d6[..., 3:] - (d6[..., 3:] * f).sum(-1, keepdim=True) * f
    u = torch.nn.functional.normalize(u, dim=-1)
    x = torch.cross(u, f, dim=-1)  # right-handed: x = y cross z
    return torch.stack([x, u, f], -1)


class Kinematics:
    """A rig's FK, precomputed for batched use.

    q: DOF values [..., D] in the rig's DOF order (radians / metres).
    """

    def __init__(self, rig: Rig, dtype: torch.dtype = torch.float64):
        self.rig = rig
        self.dtype = dtype
        self.parents = [int(p) for p in rig.parents]
        self.offsets = torch.tensor(rig.offsets, dtype=dtype)  # [J, 3]
        eye = torch.eye(3, dtype=dtype)
        # Rotation DOFs grouped by slot (position inside their joint's DOF list), so local
        # rotations build in at most 3 vectorised steps instead of one per DOF. Each slot holds
        # every joint: a joint without a DOF in that slot gets a zero axis (identity rotation),
        # which avoids scatter/gather per step.
        per_joint: dict[int, list[int]] = {}
        for i, d in enumerate(rig.dofs):
            if d.axis in ROT_AXES:
                per_joint.setdefault(d.joint, []).append(i)
        self.dof_slot = torch.full((rig.num_dof,), -1, dtype=torch.long)
        self.slots: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = []
        for s in range(max((len(v) for v in per_joint.values()), default=0)):
            idx = torch.zeros(rig.num_joints, dtype=torch.long)
            axes = torch.zeros(rig.num_joints, 3, dtype=dtype)
            mask = torch.zeros(rig.num_joints, dtype=dtype)
            for j, v in per_joint.items():
                if len(v) > s:
                    idx[j], mask[j] = v[s], 1.0
                    axes[j] = eye[AXIS_INDEX[rig.dofs[v[s]].axis]]
                    self.dof_slot[v[s]] = s
            k = skew(axes)
            self.slots.append((idx, mask, k, k @ k))
        self.trans_dofs = [(i, AXIS_INDEX[d.axis]) for i, d in enumerate(rig.dofs) if d.axis in TRANS_AXES]
        self.dof_joint = torch.tensor([d.joint for d in rig.dofs])
        self.dof_axis = eye[[AXIS_INDEX[d.axis] for d in rig.dofs]]  # [D, 3] local axis
        self.is_rotation = torch.tensor([d.axis in ROT_AXES for d in rig.dofs])
        self.lo = torch.tensor([d.lo for d in rig.dofs], dtype=dtype)
        self.hi = torch.tensor([d.hi for d in rig.dofs], dtype=dtype)

    def rest_dofs(self, *batch: int) -> torch.Tensor:
        return torch.zeros(batch + (self.rig.num_dof,), dtype=self.dtype)

    def local_rotations(self, q: torch.Tensor, keep_partials: bool = False):
        """q [..., D] -> local rotations [..., J, 3, 3].

        With keep_partials, also returns per-slot partial products P_s [..., J, 3, 3] =
        R_a1 @ ... @ R_a(s) (the frame in which slot s's axis lives), for Jacobians.
        """
        eye = torch.eye(3, dtype=q.dtype)
        r = eye.expand(q.shape[:-1] + (self.rig.num_joints, 3, 3))
        partials = []
        for idx, mask, k, k2 in self.slots:
            partials.append(r)
            t = q[..., idx] * mask  # [..., J]
            r = r @ (eye + torch.sin(t)[..., None, None] * k + (1 - torch.cos(t))[..., None, None] * k2)
        return (r, partials) if keep_partials else r

    def root_offset(self, q: torch.Tensor) -> torch.Tensor:
        """[..., 3] root position: its offset plus translation DOFs."""
        o = self.offsets[0].expand(q.shape[:-1] + (3,)).clone()
        for i, a in self.trans_dofs:
            o[..., a] = o[..., a] + q[..., i]
        return o

    def forward(self, q: torch.Tensor, local: torch.Tensor | None = None):
        """q [..., D] -> world positions [..., J, 3], world rotations [..., J, 3, 3]."""
        if local is None:
            local = self.local_rotations(q)
        return forward_kinematics(self.parents, self.offsets, local, self.root_offset(q))

    __call__ = forward

    def dof_axes_world(self, world_rot: torch.Tensor, partials: list[torch.Tensor], dofs: torch.Tensor):
        """World axes [..., n, 3] of rotation DOFs `dofs` [n] (indices into the rig's DOFs)."""
        joints = self.dof_joint[dofs]
        parent = torch.tensor([self.parents[j] for j in joints.tolist()])
        eye = torch.eye(3, dtype=world_rot.dtype)
        pr = torch.where((parent >= 0)[:, None, None], world_rot[..., parent.clamp_min(0), :, :], eye)
        slot = self.dof_slot[dofs]
        frames = torch.stack([partials[s][..., j, :, :] for s, j in zip(slot.tolist(), joints.tolist())], -3)
        return ((pr @ frames) @ self.dof_axis[dofs][:, :, None].to(world_rot.dtype))[..., 0]


def forward_kinematics(parents: list[int], offsets: torch.Tensor, local_rot: torch.Tensor,
                       root_pos: torch.Tensor):
    """Generic FK. local_rot [..., J, 3, 3], offsets [J, 3], root_pos [..., 3].

    Returns world positions [..., J, 3] and rotations [..., J, 3, 3].
    """
    pos, rot = [], []
    for j, p in enumerate(parents):
        if p < 0:
            pos.append(root_pos)
            rot.append(local_rot[..., j, :, :])
        else:
            pos.append(pos[p] + (rot[p] @ offsets[j].to(local_rot.dtype)[:, None])[..., 0])
            rot.append(rot[p] @ local_rot[..., j, :, :])
    return torch.stack(pos, -2), torch.stack(rot, -3)


def ancestor_matrix(parents: list[int]) -> torch.Tensor:
    """[J, J]: entry (j, a) is 1 where joint a is j itself or one of its ancestors, the root
    excepted (the root has no bone). Joint positions are then the root's plus this matrix
    times the bone vectors (skeleton_positions)."""
    j = len(parents)
    a = torch.zeros(j, j, dtype=torch.float64)
    for k in range(j):
        i = k
        while parents[i] >= 0:
            a[k, i] = 1.0
            i = parents[i]
    return a


def skeleton_positions(rot: torch.Tensor, root_pos: torch.Tensor, parents: torch.Tensor, offsets: torch.Tensor,
                       ancestors: torch.Tensor) -> torch.Tensor:
    """Joint positions [..., J, 3] of the skeleton whose root-space (global) joint rotations are
    rot [..., J, 3, 3], its root joint at root_pos [..., 3]: pos_j = pos_parent + R_parent
    offset_j, what forward_kinematics of local_from_global(rot) gives, in three batched ops (bone
    vectors, one matmul with the ancestor matrix, the root) instead of a loop over the joints.
    parents [J] (the root's clamped to 0), offsets [J, 3] (the root's zero), ancestors [J, J]."""
    bones = (rot[..., parents, :, :] @ offsets[..., None])[..., 0]  # [..., J, 3], the root's zero
    return root_pos[..., None, :] + ancestors @ bones


def two_bone_ik(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor, t: torch.Tensor, pole: torch.Tensor):
    """Analytic two-bone IK: the rotations that bring a limb's end c to the target t.

    a, b, c [..., 3]: the limb's root (shoulder, hip), middle (elbow, knee) and end (hand,
    foot) joints; t [..., 3] the target; pole [3]: the bend direction used only where the limb
    is straight (the current bend plane decides otherwise). The segments a->b and b->c keep
    their lengths l1, l2; a target beyond l1 + l2 (or nearer than |l1 - l2|) is met as close
    as the limb allows, along the line from a. Returns (q1, q2) [..., 3, 3], root-space
    rotations: q1 about a turns the whole limb, q2 about b turns the lower segment after it,
    so b' = a + q1 (b - a) and c' = b' + q2 q1 (c - b). Minimal rotations (rotation_between):
    no twist is added about either segment, so a pose that already meets t is left unchanged."""
    ab, bc = b - a, c - b
    l1, l2 = ab.norm(dim=-1, keepdim=True), bc.norm(dim=-1, keepdim=True)
    at = t - a
    u = torch.nn.functional.normalize(at, dim=-1)
    span = (l1 + l2) * (1 - 1e-7)
    d = at.norm(dim=-1, keepdim=True).clamp(min=(l1 - l2).abs() * (1 + 1e-7) + 1e-9).minimum(span)
    cos_a = ((l1 * l1 + d * d - l2 * l2) / (2 * l1 * d).clamp_min(1e-12)).clamp(-1, 1)
    sin_a = (1 - cos_a * cos_a).clamp_min(0).sqrt()
    w = ab - (ab * u).sum(-1, keepdim=True) * u  # the elbow's side of the line a->t
    wp = pole.to(a.dtype) - (pole.to(a.dtype) * u).sum(-1, keepdim=True) * u
    w = torch.where(w.norm(dim=-1, keepdim=True) > 1e-6 * l1, w, wp)
    v = torch.nn.functional.normalize(w, dim=-1)
    b_new = a + l1 * (cos_a * u + sin_a * v)
    c_new = a + d * u
    q1 = rotation_between(ab, b_new - a)
    q2 = rotation_between((q1 @ bc[..., None])[..., 0], c_new - b_new)
    return q1, q2


def clavicle_swing(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor, t: torch.Tensor,
                   cap: float) -> torch.Tensor:
    """The clavicle's turn that brings an arm within reach of its hand's target.

    p, a, b, c [..., 3]: the clavicle joint, the arm's root (upper arm), middle (elbow) and end
    (hand) joints; t [..., 3] the target; cap: the largest turn (radians). Where t is beyond the
    arm's span (l1 + l2, with two_bone_ik's (1 - 1e-7)) from a, the rotation q0 [..., 3, 3]
    about p, in the plane of (a - p) and (t - p), by the smallest angle theta that brings
    a' = p + q0 (a - p) within the span of t, or by min(phi, cap) where that is not enough.
    With r = |a - p|, D = |t - p| and phi the angle between a - p and t - p,
    |t - a'|^2 = r^2 + D^2 - 2 r D cos(phi - theta), so theta = phi - arccos((r^2 + D^2 -
    span^2) / (2 r D)), clamped to [0, min(phi, cap)]. Exactly the identity where t is within
    the span (or a - p and t - p are parallel), so a pose that reaches is left as it is."""
    l1, l2 = (b - a).norm(dim=-1), (c - b).norm(dim=-1)
    span = (l1 + l2) * (1 - 1e-7)
    pa, pt = a - p, t - p
    r, d = pa.norm(dim=-1), pt.norm(dim=-1)
    n = torch.cross(pa, pt, dim=-1)
    s = n.norm(dim=-1)
    phi = torch.atan2(s, (pa * pt).sum(-1))
    cos_x = ((r * r + d * d - span * span) / (2 * r * d).clamp_min(1e-12)).clamp(-1, 1)
    swing = ((t - a).norm(dim=-1) > span) & (s > 1e-9 * r * d)
    theta = torch.where(swing, (phi - torch.arccos(cos_x)).clamp_min(0).minimum(phi.clamp_max(cap)), 0.0)
    axis = torch.where(swing[..., None], n / s.clamp_min(1e-12)[..., None], torch.tensor([1.0, 0.0, 0.0], dtype=p.dtype, device=p.device))
    return axis_angle_to_matrix(axis, theta)


LIMB_ROLES = tuple((f"{s}_{a}", f"{s}_{b}", f"{s}_{c}") for s in ("left", "right")
                   for a, b, c in (("upper_arm", "forearm", "hand"), ("thigh", "shin", "foot")))
# where a straight limb bends (root space): elbows down and back, knees forward
LIMB_POLES = {"hand": (0.0, -0.7071067811865476, -0.7071067811865476), "foot": (0.0, 0.0, 1.0)}
# the clavicle's largest turn toward a hand beyond the arm's reach (a shrug or a protraction;
# chosen on the validation clips, docs/training.md)
CLAVICLE_CAP = math.radians(25.0)


class Limbs:
    """The rig's skeleton posed by root-space rotations, its four limbs (upper arm, forearm,
    hand; thigh, shin, foot, per side) then bent by two_bone_ik so their ends reach given
    points: what the page draws from a pose whose positions and rotations disagree.

    An arm whose hand's point is beyond its span from the shoulder first swings its clavicle
    (the rig's left_shoulder / right_shoulder role, where it has one) toward it by
    clavicle_swing, at most clavicle_cap (radians): the clavicle's segment (the joints under the
    clavicle joint and above the upper arm) turns by q0. A limb's upper segment (the joints
    under its root joint and above its middle one, twist joints included) turns by q1 (q1 q0
    for an arm), its lower segment by q2 q1 (q2 q1 q0); the end joint and everything under it
    (hand and fingers, foot and toes) keep their root-space rotations, so the hand keeps its
    orientation. Bone lengths are the rig's by construction."""

    def __init__(self, rig: Rig, clavicle_cap: float = CLAVICLE_CAP):
        par = torch.tensor(rig.parents)
        self.parents, self.ancestors = par.clamp_min(0), ancestor_matrix(list(rig.parents))
        self.offsets = torch.tensor(rig.offsets) * (par >= 0)[:, None]
        self.clavicle_cap = clavicle_cap
        j = rig.num_joints
        under = torch.tensor([[rig.is_ancestor(a, b) for b in range(j)] for a in range(j)])  # [a, b]: b under a
        self.ends, self.upper, self.lower, self.poles, self.clavicles = [], [], [], [], []
        for a, b, c in LIMB_ROLES:
            ia, ib, ic = rig.role(a), rig.role(b), rig.role(c)
            self.ends.append(ic)
            self.upper.append(torch.nonzero(under[ia] & ~under[ib])[:, 0])
            self.lower.append(torch.nonzero(under[ib] & ~under[ic])[:, 0])
            self.poles.append(torch.tensor(LIMB_POLES[c.split("_")[-1]]))
            # an arm's clavicle joint and its segment (the joints it turns), or None
            clav = a.replace("upper_arm", "shoulder")
            self.clavicles.append((rig.role(clav), torch.nonzero(under[rig.role(clav)] & ~under[ia])[:, 0])
                                  if clav != a and rig.has_role(clav) else None)
        self.abc = torch.tensor([[rig.role(r) for r in limb] for limb in LIMB_ROLES])  # [4, 3]

    def skeleton(self, rot: torch.Tensor, root_pos: torch.Tensor) -> torch.Tensor:
        """Joint positions [..., J, 3] of the skeleton under root-space rotations rot [..., J, 3, 3]."""
        return skeleton_positions(rot, root_pos, self.parents, self.offsets.to(rot.dtype),
                                  self.ancestors.to(rot.dtype))

    def reach(self, rot: torch.Tensor, root_pos: torch.Tensor, ends: torch.Tensor):
        """rot [..., J, 3, 3] root-space rotations, root_pos [..., 3], ends [..., 4, 3] the points
        the limbs' ends should reach (LIMB_ROLES' order) -> (rotations, positions) of the skeleton
        with its limbs bent to them."""
        pos = self.skeleton(rot, root_pos)
        eye = torch.eye(3, dtype=rot.dtype)
        q = eye.expand(rot.shape).clone()
        for k, ((ia, ib, ic), upper, lower, pole, clav) in enumerate(zip(
                self.abc.tolist(), self.upper, self.lower, self.poles, self.clavicles)):
            a, b, c, t = pos[..., ia, :], pos[..., ib, :], pos[..., ic, :], ends[..., k, :]
            q0 = eye
            if clav is not None:
                p = pos[..., clav[0], :]
                q0 = clavicle_swing(p, a, b, c, t, self.clavicle_cap)
                # the arm turned with it about p; x + (q0 - I)(x - p) is x exactly where q0 is I
                a, b, c = (x + ((q0 - eye) @ (x - p)[..., None])[..., 0] for x in (a, b, c))
                q[..., clav[1], :, :] = q0[..., None, :, :]
            q1, q2 = two_bone_ik(a, b, c, t, pole)
            q1 = q1 @ q0
            q[..., upper, :, :] = q1[..., None, :, :]
            q[..., lower, :, :] = (q2 @ q1)[..., None, :, :]
        rot = q @ rot
        return rot, self.skeleton(rot, root_pos)


def local_from_global(parents: list[int], rot: torch.Tensor) -> torch.Tensor:
    """Global (or root-space) joint rotations [..., J, 3, 3] -> local rotations (R_parent^T R);
    the root keeps its own. What the renderer feeds to forward kinematics with the rig's
    own bone offsets."""
    out = [rot[..., 0, :, :]]
    for j in range(1, len(parents)):
        out.append(rot[..., parents[j], :, :].transpose(-1, -2) @ rot[..., j, :, :])
    return torch.stack(out, -3)


def root_frame(left_hip: torch.Tensor, right_hip: torch.Tensor):
    """Root space: origin on the ground under the midpoint of the hip joints (the thighs'
    roots), +X toward the left hip, Y up, +Z forward.

    Built from the two hip joints rather than the pelvis so a pelvis that bows forward (the
    generator's hip hinge, or any pitch) neither moves nor turns the root.
    left_hip, right_hip [..., 3] -> root position [..., 3], root rotation [..., 3, 3] (a yaw).
    """
    x = left_hip - right_hip
    x = torch.stack([x[..., 0], torch.zeros_like(x[..., 0]), x[..., 2]], -1)
    x = torch.nn.functional.normalize(x, dim=-1)
    up = torch.zeros_like(x)
    up[..., 1] = 1
    root_rot = torch.stack([x, up, torch.cross(x, up, dim=-1)], -1)
    mid = (left_hip + right_hip) / 2
    root_pos = torch.stack([mid[..., 0], torch.zeros_like(mid[..., 0]), mid[..., 2]], -1)
    return root_pos, root_rot


def to_root_space(pos: torch.Tensor, rot: torch.Tensor | None, root_pos: torch.Tensor, root_rot: torch.Tensor):
    """World -> root space. pos [..., N, 3], rot [..., N, 3, 3] (or None); root [..., 3], [..., 3, 3]."""
    # row-vector form: (R^T d)^T = d^T R
    p = ((pos - root_pos[..., None, :])[..., None, :] @ root_rot[..., None, :, :])[..., 0, :]
    r = None if rot is None else root_rot.transpose(-1, -2)[..., None, :, :] @ rot
    return p, r


def from_root_space(pos: torch.Tensor, rot: torch.Tensor | None, root_pos: torch.Tensor, root_rot: torch.Tensor):
    """Root space -> world; inverse of to_root_space."""
    p = (root_rot[..., None, :, :] @ pos[..., None])[..., 0] + root_pos[..., None, :]
    r = None if rot is None else root_rot[..., None, :, :] @ rot
    return p, r
