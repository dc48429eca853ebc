"""Rotation conversions, forward kinematics and root space against independent references."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from onerig.data.ik import IKConfig, ReachIK
from onerig.kinematics import (Kinematics, from_root_space, matrix_to_6d, matrix_to_axis_angle, matrix_to_quat,
                               quat_to_matrix, root_frame, rotation_between, rotvec_to_matrix, sixd_to_matrix,
                               to_root_space)
from onerig.rigs import BUILTIN, load_rig

torch.manual_seed(0)


def random_rotations(n):
    return torch.tensor(Rotation.random(n, random_state=1).as_matrix())


def test_quaternion_matches_scipy():
    r = random_rotations(200)
    q = matrix_to_quat(r).numpy()
    ref = Rotation.from_matrix(r.numpy()).as_quat()  # (x, y, z, w)
    ref *= np.sign(ref[:, 3:])
    np.testing.assert_allclose(q, ref, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(torch.tensor(ref)).numpy(), r.numpy(), atol=1e-12)


def test_6d_is_forward_and_up_and_round_trips():
    r = random_rotations(100)
    d6 = matrix_to_6d(r)
    np.testing.assert_allclose(d6[:, :3], r[:, :, 2])  # forward = local +Z in world
    np.testing.assert_allclose(d6[:, 3:], r[:, :, 1])  # up = local +Y
    np.testing.assert_allclose(sixd_to_matrix(d6).numpy(), r.numpy(), atol=1e-12)
    # Gram-Schmidt also repairs a perturbed pair into a proper rotation
    m = sixd_to_matrix(d6 + 0.05 * torch.randn_like(d6))
    np.testing.assert_allclose(torch.linalg.det(m).numpy(), 1.0, atol=1e-9)


def test_axis_angle_and_rotation_between():
    r = random_rotations(50)
    np.testing.assert_allclose(matrix_to_axis_angle(r).numpy(), Rotation.from_matrix(r.numpy()).as_rotvec(), atol=1e-9)
    a, b = torch.randn(50, 3, dtype=torch.float64), torch.randn(50, 3, dtype=torch.float64)
    m = rotation_between(a, b)
    np.testing.assert_allclose((m @ a[..., None])[..., 0].numpy(),
                               (b / b.norm(dim=-1, keepdim=True) * a.norm(dim=-1, keepdim=True)).numpy(), atol=1e-9)


@pytest.mark.parametrize("name", BUILTIN)
def test_fk_matches_independent_scipy_chain(name):
    rig = load_rig(name)
    kin = Kinematics(rig)
    lo, hi = kin.lo, kin.hi
    q = lo + (hi - lo) * torch.rand(3, rig.num_dof, dtype=torch.float64)
    pos, rot = kin(q)
    for b in range(3):
        wp, wr = {}, {}
        for j in range(rig.num_joints):
            local = Rotation.identity()
            for i, d in enumerate(rig.dofs):  # intrinsic, file order: R = R1 R2 R3
                if d.joint == j and d.is_rotation:
                    local = local * Rotation.from_rotvec(np.eye(3)["xyz".index(d.axis)] * q[b, i].item())
            off = rig.offsets[j].copy()
            p = rig.parents[j]
            if p < 0:
                for i, d in enumerate(rig.dofs):
                    if d.joint == j and not d.is_rotation:
                        off["xyz".index(d.axis[1])] += q[b, i].item()
                wp[j], wr[j] = off, local
            else:
                wp[j], wr[j] = wp[p] + wr[p].apply(off), wr[p] * local
        np.testing.assert_allclose(pos[b].numpy(), np.stack([wp[j] for j in range(rig.num_joints)]), atol=1e-12)
        np.testing.assert_allclose(rot[b].numpy(), np.stack([wr[j].as_matrix() for j in range(rig.num_joints)]),
                                   atol=1e-12)


def test_rest_pose_fk_is_rest_positions():
    rig = load_rig("R3")
    pos, rot = Kinematics(rig)(Kinematics(rig).rest_dofs(1))
    np.testing.assert_allclose(pos[0].numpy(), rig.rest_positions(), atol=1e-12)
    np.testing.assert_allclose(rot[0].numpy(), np.tile(np.eye(3), (rig.num_joints, 1, 1)))


def test_dof_axes_give_the_jacobian():
    rig = load_rig("R5")
    kin = Kinematics(rig)
    q = (torch.rand(2, rig.num_dof, dtype=torch.float64) - 0.5)
    local, partials = kin.local_rotations(q, keep_partials=True)
    pos, rot = kin.forward(q, local)
    dofs = torch.nonzero(kin.is_rotation).flatten()
    axes = kin.dof_axes_world(rot, partials, dofs)
    hand = rig.role("right_hand")
    jac = torch.cross(axes, pos[:, hand:hand + 1] - pos[:, kin.dof_joint[dofs]], dim=-1)
    for col, i in enumerate(dofs.tolist()):
        dq = torch.zeros_like(q)
        dq[:, i] = 1e-7
        num = (kin(q + dq)[0][:, hand] - kin(q - dq)[0][:, hand]) / 2e-7
        expect = jac[:, col] if rig.is_ancestor(int(kin.dof_joint[i]), hand) else torch.zeros_like(num)
        np.testing.assert_allclose(num.numpy(), expect.numpy(), atol=1e-6)


def test_root_space_round_trip_and_yaw():
    left, right = torch.tensor([[0.0, 0.9, 0.1]]), torch.tensor([[0.0, 0.9, -0.1]])  # turned: left is +Z
    rp, rr = root_frame(left.double(), right.double())
    np.testing.assert_allclose(rp.numpy(), [[0, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(rr[0, :, 0].numpy(), [0, 0, 1], atol=1e-12)  # root +X = toward left hip
    np.testing.assert_allclose(rr[0, :, 2].numpy(), [-1, 0, 0], atol=1e-12)  # so it faces -X
    pos = torch.randn(1, 5, 3, dtype=torch.float64)
    rot = random_rotations(5)[None]
    p, r = to_root_space(pos, rot, rp, rr)
    p2, r2 = from_root_space(p, r, rp, rr)
    np.testing.assert_allclose(p2.numpy(), pos.numpy(), atol=1e-12)
    np.testing.assert_allclose(r2.numpy(), rot.numpy(), atol=1e-12)


@pytest.mark.parametrize("name", BUILTIN)
def test_hip_hinge_keeps_legs_and_root_fixed(name):
    rig = load_rig(name)
    ik = ReachIK(rig, IKConfig())
    assert ik.hinge is not None
    q = ik.kin.rest_dofs(3)
    q[:, ik.hinge["pitch"]] = torch.tensor([0.3, 0.8, 1.2], dtype=torch.float64)
    ik.couple_hinge(q)
    pos, rot = ik.kin(q)
    rest = torch.tensor(rig.rest_positions())
    legs = [j for j in range(rig.num_joints) if rig.is_ancestor(rig.role("left_thigh"), j)
            or rig.is_ancestor(rig.role("right_thigh"), j)]
    np.testing.assert_allclose(pos[:, legs].numpy(), rest[legs].expand(3, -1, -1).numpy(), atol=1e-12)
    np.testing.assert_allclose(rot[:, legs].numpy(), np.tile(np.eye(3), (3, len(legs), 1, 1)), atol=1e-12)
    # and the torso did bow forward: the head moved to +Z
    assert (pos[:, rig.role("head"), 2] > rest[rig.role("head"), 2] + 0.1).all()


def test_two_bone_ik_reaches_what_the_limb_can_and_keeps_its_lengths():
    """Random limbs and targets (a batch, float64): a reachable target is met exactly, an
    unreachable one along the straight limb; segment lengths are kept; a limb already at its
    target does not move; the bend stays on the elbow's side of the line to the target."""
    from onerig.kinematics import two_bone_ik
    g = torch.Generator().manual_seed(0)
    n = 20_000
    a = torch.randn(n, 3, generator=g, dtype=torch.float64)
    b = a + torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.3
    c = b + torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.3
    t = a + torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.4
    pole = torch.tensor([0.0, -1.0, 0.0])
    q1, q2 = two_bone_ik(a, b, c, t, pole)
    b2 = a + (q1 @ (b - a)[..., None])[..., 0]
    c2 = b2 + (q2 @ q1 @ (c - b)[..., None])[..., 0]
    l1, l2 = (b - a).norm(dim=-1), (c - b).norm(dim=-1)
    torch.testing.assert_close((b2 - a).norm(dim=-1), l1)
    torch.testing.assert_close((c2 - b2).norm(dim=-1), l2)
    d = (t - a).norm(dim=-1)
    ok = (d < 0.999 * (l1 + l2)) & (d > 1.001 * (l1 - l2).abs())
    assert ok.float().mean() > 0.5 and (~ok).any()
    assert (c2 - t)[ok].norm(dim=-1).max() < 1e-9
    far = d >= l1 + l2
    u = torch.nn.functional.normalize(t - a, dim=-1)
    torch.testing.assert_close(c2[far], a[far] + u[far] * (l1 + l2)[far, None], atol=1e-6, rtol=0)
    side = ((b - a) - ((b - a) * u).sum(-1, keepdim=True) * u) * ((b2 - a) - ((b2 - a) * u).sum(-1, keepdim=True) * u)
    assert (side.sum(-1)[ok] >= -1e-12).all()  # the elbow does not flip across the line
    q1, q2 = two_bone_ik(a, b, c, c, pole)
    eye = torch.eye(3, dtype=torch.float64).expand(n, 3, 3)
    torch.testing.assert_close(q1, eye, atol=1e-6, rtol=0)
    torch.testing.assert_close(q2, eye, atol=1e-6, rtol=0)
    # a straight limb aimed along its own line bends toward the pole
    a0, b0, c0 = torch.zeros(3, dtype=torch.float64), torch.tensor([0.0, 0, 0.3]), torch.tensor([0.0, 0, 0.6])
    q1, _ = two_bone_ik(a0, b0.double(), c0.double(), torch.tensor([0.0, 0, 0.4], dtype=torch.float64), pole)
    assert (q1 @ b0.double())[1] < -0.1


@pytest.mark.parametrize("name", BUILTIN)
def test_limbs_bend_each_limb_alone(name):
    """Limbs.reach moves only the limbs' segments, keeps the hands' and feet's rotations and
    every bone length, and leaves a consistent pose (ends already reached) as it is."""
    from onerig.kinematics import LIMB_ROLES, Limbs
    rig = load_rig(name)
    limbs = Limbs(rig)
    g = torch.Generator().manual_seed(1)
    j = rig.num_joints
    rot = rotvec_to_matrix(torch.randn(8, j, 3, generator=g, dtype=torch.float64) * 0.3)
    root = torch.randn(8, 3, generator=g, dtype=torch.float64)
    pos = limbs.skeleton(rot, root)
    same_rot, same_pos = limbs.reach(rot, root, pos[:, limbs.ends])
    torch.testing.assert_close(same_pos, pos)
    torch.testing.assert_close(same_rot, rot)
    ends = pos[:, limbs.ends] + torch.randn(8, 4, 3, generator=g, dtype=torch.float64) * 0.05
    new_rot, new_pos = limbs.reach(rot, root, ends)
    tops = [a.replace("upper_arm", "shoulder") if rig.has_role(a.replace("upper_arm", "shoulder")) else a
            for a, _, _ in LIMB_ROLES]  # an arm's clavicle swings too
    moved = {rig.index(n) for n in rig.joint_names if any(
        rig.is_ancestor(rig.role(a), rig.index(n)) and not rig.is_ancestor(rig.role(c), rig.index(n))
        for a, (_, _, c) in zip(tops, LIMB_ROLES))}
    fixed = [i for i in range(j) if i not in moved]
    torch.testing.assert_close(new_rot[:, fixed], rot[:, fixed])  # spine, head, hands, feet, fingers, toes
    par = torch.tensor(rig.parents)
    child = torch.nonzero(par >= 0)[:, 0]
    lengths = (new_pos[:, child] - new_pos[:, par[child]]).norm(dim=-1)
    torch.testing.assert_close(lengths, torch.tensor(rig.bone_lengths)[None].expand_as(lengths))
    miss = (new_pos[:, limbs.ends] - ends).norm(dim=-1)
    abc = limbs.abc.T  # root, middle, end joint of each limb
    span = (pos[:, abc[1]] - pos[:, abc[0]]).norm(dim=-1) + (pos[:, abc[2]] - pos[:, abc[1]]).norm(dim=-1)
    reachable = (ends - new_pos[:, abc[0]]).norm(dim=-1) < 0.999 * span
    assert reachable.float().mean() > 0.25
    assert miss[reachable].max() < 1e-6


def test_clavicle_swing_is_the_smallest_turn_that_reaches_within_its_cap():
    """Random clavicles, arms and targets (a batch, float64): a target within the arm's span
    leaves the clavicle exactly still; beyond it the shoulder turns about the clavicle joint, in
    the plane of the clavicle and the target, never away from the target, by at most the cap;
    where the cap allows, by the smallest angle that puts the target at the arm's span."""
    from onerig.kinematics import clavicle_swing
    g = torch.Generator().manual_seed(2)
    n = 20_000
    cap = math.radians(25)
    p = torch.randn(n, 3, generator=g, dtype=torch.float64)
    a = p + torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.1
    b = a + torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.2
    c = b + torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.2
    t = a + torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.5
    q0 = clavicle_swing(p, a, b, c, t, cap)
    span = ((b - a).norm(dim=-1) + (c - b).norm(dim=-1)) * (1 - 1e-7)
    before = (t - a).norm(dim=-1)
    inside = before <= span
    assert inside.float().mean() > 0.2 and (~inside).float().mean() > 0.2
    assert torch.equal(q0[inside], torch.eye(3, dtype=torch.float64).expand(int(inside.sum()), 3, 3))
    torch.testing.assert_close(q0.transpose(-1, -2) @ q0, torch.eye(3, dtype=torch.float64).expand(n, 3, 3))
    angle = matrix_to_axis_angle(q0).norm(dim=-1)
    assert angle.max() <= cap + 1e-12
    a2 = p + (q0 @ (a - p)[..., None])[..., 0]
    after = (t - a2).norm(dim=-1)
    assert (after <= before + 1e-12).all()  # never farther
    normal = torch.cross(a - p, t - p, dim=-1)
    assert ((a2 - a) * normal).sum(-1).abs().max() < 1e-12  # in the plane of the clavicle and the target
    # where neither the cap nor the target's side (phi: a turn past it goes away again) stops
    # the turn, the target is at the arm's span, and a smaller turn would not do
    cos_phi = torch.nn.functional.cosine_similarity(a - p, t - p, dim=-1)
    phi = torch.arccos(cos_phi.clamp(-1, 1))
    reached = ~inside & (angle < cap - 1e-9) & (angle < phi - 1e-6)
    assert reached.float().mean() > 0.05
    torch.testing.assert_close(after[reached], span[reached], atol=1e-9, rtol=0)
    axis = torch.nn.functional.normalize(normal, dim=-1)
    less = rotvec_to_matrix(axis * (angle - 1e-4)[:, None])
    short = (t - p - (less @ (a - p)[..., None])[..., 0]).norm(dim=-1)
    assert (short[reached] > span[reached]).all()
    # a turn stopped by the cap still got nearer: the cap binds somewhere
    capped = ~inside & (angle > cap - 1e-9)
    assert capped.any() and (after[capped] < before[capped]).all()


def limbs_without_clavicles(limbs, rot, root, ends):
    """Limbs.reach as it was before the clavicle swing: each limb's two-bone IK from the
    skeleton's own shoulder or hip (the reference the swing must leave untouched)."""
    from onerig.kinematics import two_bone_ik
    pos = limbs.skeleton(rot, root)
    q = torch.eye(3, dtype=rot.dtype).expand(rot.shape).clone()
    for k, ((ia, ib, ic), upper, lower, pole) in enumerate(zip(limbs.abc.tolist(), limbs.upper, limbs.lower,
                                                               limbs.poles)):
        q1, q2 = two_bone_ik(pos[..., ia, :], pos[..., ib, :], pos[..., ic, :], ends[..., k, :], pole)
        q[..., upper, :, :] = q1[..., None, :, :]
        q[..., lower, :, :] = (q2 @ q1)[..., None, :, :]
    rot = q @ rot
    return rot, limbs.skeleton(rot, root)


@pytest.mark.parametrize("name", BUILTIN)
def test_limbs_swing_the_clavicle_only_for_a_hand_out_of_reach(name):
    """On each rig: a pose whose hands are within reach is drawn exactly as without the swing;
    an out-of-reach hand gets nearer its point (and meets it where the cap allows), the
    clavicle turns by at most the cap, bone lengths stay the rig's; a rig without clavicle
    roles (R4) is drawn exactly as before."""
    from onerig.kinematics import CLAVICLE_CAP, Limbs
    rig = load_rig(name)
    limbs = Limbs(rig)
    g = torch.Generator().manual_seed(3)
    n, j = 64, rig.num_joints
    rot = rotvec_to_matrix(torch.randn(n, j, 3, generator=g, dtype=torch.float64) * 0.3)
    root = torch.randn(n, 3, generator=g, dtype=torch.float64)
    pos = limbs.skeleton(rot, root)
    ends = pos[:, limbs.ends] + torch.randn(n, 4, 3, generator=g, dtype=torch.float64) * 0.15
    new_rot, new_pos = limbs.reach(rot, root, ends)
    old_rot, old_pos = limbs_without_clavicles(limbs, rot, root, ends)
    abc = limbs.abc.T
    span = ((pos[:, abc[1]] - pos[:, abc[0]]).norm(dim=-1) + (pos[:, abc[2]] - pos[:, abc[1]]).norm(dim=-1)) * (1 - 1e-7)
    out = (ends - pos[:, abc[0]]).norm(dim=-1) > span  # [n, 4] beyond reach of the unswung shoulder
    arms = [k for k, clav in enumerate(limbs.clavicles) if clav is not None]
    still = ~out[:, arms].any(-1) if arms else torch.ones(n, dtype=torch.bool)
    assert still.any() and (~still).any() if arms else True
    assert torch.equal(new_rot[still], old_rot[still]) and torch.equal(new_pos[still], old_pos[still])
    if not arms:  # no clavicle role: nothing changes
        assert name == "R4"
        assert torch.equal(new_rot, old_rot) and torch.equal(new_pos, old_pos)
    miss_new = (new_pos[:, limbs.ends] - ends).norm(dim=-1)
    miss_old = (old_pos[:, limbs.ends] - ends).norm(dim=-1)
    for k in arms:
        clav, _ = limbs.clavicles[k]
        turn = matrix_to_axis_angle(new_rot[:, clav] @ rot[:, clav].transpose(-1, -2)).norm(dim=-1)
        assert turn.max() <= CLAVICLE_CAP + 1e-9
        assert (turn[~out[:, k]] == 0).all()
        o = out[:, k]
        assert (miss_new[o, k] <= miss_old[o, k] + 1e-9).all() and (miss_new[o, k] < miss_old[o, k] - 1e-3).any()
        # met where neither the cap nor the target's side of the clavicle (phi) stopped the turn
        phi = torch.arccos(torch.nn.functional.cosine_similarity(
            pos[:, abc[0, k]] - pos[:, clav], ends[:, k] - pos[:, clav], dim=-1).clamp(-1, 1))
        free = o & (turn < CLAVICLE_CAP - 1e-6) & (turn < phi - 1e-6)
        assert free.any() and (miss_new[free, k] < 1e-6).all()
    par = torch.tensor(rig.parents)
    child = torch.nonzero(par >= 0)[:, 0]
    lengths = (new_pos[:, child] - new_pos[:, par[child]]).norm(dim=-1)
    torch.testing.assert_close(lengths, torch.tensor(rig.bone_lengths)[None].expand_as(lengths), atol=1e-12, rtol=0)
    # without a cap there is no swing: the drawing before it
    rot0, pos0 = Limbs(rig, clavicle_cap=0.0).reach(rot, root, ends)
    assert torch.equal(rot0, old_rot) and torch.equal(pos0, old_pos)
