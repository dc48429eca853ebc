"""Rotation conversions, forward kinematics and root space against independent references."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from onerig.data.ik import IKConfig, ReachIK
from onerig.kinematics import (Kinematics, from_root_space, matrix_to_6d, matrix_to_axis_angle, matrix_to_quat,
                               quat_to_matrix, root_frame, rotation_between, sixd_to_matrix, to_root_space)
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
