"""The objective-driven motion generation network (thesis 4.2, item 8) and its variants.

One step: (phase [B, 2K], pose [B, 12J], control [B, 15K], state) ->
          (next phase [B, 2K], next pose [B, 12J], next cost [B, 6K], gating [B, E], state).
All inputs and outputs are raw features (layout in onerig.data.features); the train split's
mean/std live inside the model as frozen buffers, so export and the browser see raw units.

Split for transfer: the per-rig *adapter* is the autoencoder (Enc, Dec) plus the rig's
normalisation; the shared *core* is CostEnc, the clustering layer and MoGen.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from torch import nn

from onerig.data.features import (BLOCKS, N_COST, N_CONTROL, N_PHASE, costs_from_pose, groups, input_layout,
                                   joint_positions, joint_rotations, pose_width)
from onerig.kinematics import ancestor_matrix, matrix_to_6d, sixd_to_matrix, skeleton_positions
from onerig.models.layers import CLUSTERS, MLP3, LSTMGen, MoE

TECHNIQUES = ("fe", "fc-in", "fc-cat", "fs")


@dataclass
class OMGConfig:
    technique: str = "fe"  # fe | fc-in | fc-cat | fs
    cluster: str | None = None  # rbf | vae | dec (fc-* only)
    mogen: str = "moe"  # moe | lstm
    joints: int = 31  # J of the rig (pose = 12J features)
    selected: list = field(default_factory=list)  # fs: the six selected joint indices
    key: list = field(default_factory=list)  # the K = 4 key joint indices (for recomputed costs)
    latent: int = 256
    hidden: int = 256
    cost_hidden: int = 128
    cost_out: int = 128
    clusters: int = 128
    experts: int = 4
    gate_hidden: int = 128
    lstm_layers: int = 4
    dropout: float = 0.0
    phase_blend: float = 0.9  # next phase = blend * phase + (1 - blend) * update (thesis eq. 23)
    residual: bool = True  # MoGen predicts the change of the latent: z_next = z + MoGen(...)
    dec_alpha: float = 1.0
    # skeleton: the pose a step returns (fed back, scored, drawn) is the rig's skeleton posed by
    # the decoded rotations (OMG.skeleton_pose); parents, offsets [J, 3] and fps of the rig
    skeleton: bool = False
    parents: list = field(default_factory=list)
    offsets: list = field(default_factory=list)
    fps: float = 60.0
    # velocity-integrated position blend (phase networks): the positions a step returns are
    # blend * (input positions + decoded velocities / fps) + (1 - blend) * decoded positions, so
    # joints follow their own predicted velocity and the decoded positions pull them back; 0 off.
    # The data's velocities are exactly the frame differences of the root-space positions.
    position_blend: float = 0.0
    # the hands aim past their targets: the network is given each hand's target moved out along
    # the hand's error, target + (aim_gain - 1) * (target - hand), that extra offset at most
    # aim_limit metres long (0: no limit), so near its target it sees the error times aim_gain
    # (a controller's proportional gain; 1 off). A network that stops a hand short of its target
    # by a share of the distance then stops it nearer, and a hand far from its target is not
    # sent after a point far beyond it. Inference settings, like position_blend: training runs
    # at 1; the feet's targets are left as they are.
    aim_gain: float = 1.0
    aim_limit: float = 0.0
    # the hands' aim integral of the closed loop (eval.aim.AimIntegral): once a hand has settled
    # short of its target, the target it is given moves on along its error by this share of it
    # each frame (at most eval.aim.LIMIT in all, within the reach volume); a loop setting of
    # packed files, 0 off
    aim_integral: float = 0.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def selected_columns(joints: int, selected: list[int]) -> list[int]:
    """Columns of the pose block X^S (pos 3J | rot 6J | vel 3J) that belong to `selected`."""
    cols = []
    for a, b in input_layout(joints)["pose"].values():
        width = (b - a) // joints
        for j in selected:
            cols += range(a + width * j, a + width * (j + 1))
    return cols


class OMG(nn.Module):
    def __init__(self, cfg: OMGConfig):
        super().__init__()
        if cfg.technique not in TECHNIQUES:
            raise ValueError(f"unknown technique {cfg.technique!r}")
        if cfg.technique.startswith("fc") != (cfg.cluster is not None):
            raise ValueError("fc-in/fc-cat need a clustering layer; fe/fs take none")
        self.cfg = cfg
        n_pose = pose_width(cfg.joints)
        n_feat = N_PHASE + n_pose + N_CONTROL
        self.register_buffer("mean", torch.zeros(n_feat))
        self.register_buffer("std", torch.ones(n_feat))
        sel = selected_columns(cfg.joints, cfg.selected) if cfg.technique == "fs" else list(range(n_pose))
        self.register_buffer("enc_cols", torch.tensor(sel, dtype=torch.long), persistent=False)
        self.enc = MLP3(len(sel), cfg.hidden, cfg.latent, cfg.dropout)
        self.dec = MLP3(cfg.latent, cfg.hidden, n_pose, cfg.dropout)
        self.cost_enc = MLP3(N_CONTROL, cfg.cost_hidden, cfg.cost_out, cfg.dropout)
        if cfg.cluster is not None:
            kw = {"alpha": cfg.dec_alpha} if cfg.cluster == "dec" else {}
            self.cluster = CLUSTERS[cfg.cluster](cfg.latent, cfg.clusters, **kw)
        else:
            self.cluster = None
        n_in = {"fe": cfg.latent, "fs": cfg.latent, "fc-in": cfg.clusters,
                "fc-cat": cfg.latent + cfg.clusters}[cfg.technique] + cfg.cost_out
        n_out = N_PHASE + cfg.latent + N_COST
        if cfg.mogen == "moe":
            self.mogen = MoE(N_PHASE, n_in, n_out, cfg.experts, cfg.gate_hidden, cfg.hidden, cfg.dropout)
        elif cfg.mogen == "lstm":
            self.mogen = LSTMGen(N_PHASE, n_in, n_out, cfg.lstm_layers, cfg.hidden, cfg.dropout)
        else:
            raise ValueError(f"unknown MoGen {cfg.mogen!r}")
        self.sl = groups(cfg.joints)
        if cfg.skeleton:
            if len(cfg.parents) != cfg.joints or len(cfg.offsets) != cfg.joints:
                raise ValueError(f"skeleton: {len(cfg.parents)} parents and {len(cfg.offsets)} offsets for {cfg.joints} joints")
            offsets = torch.tensor(cfg.offsets, dtype=torch.float32)
            offsets[torch.tensor(cfg.parents) < 0] = 0.0  # the root has no bone
            self.register_buffer("sk_parents", torch.tensor(cfg.parents).clamp_min(0), persistent=False)
            self.register_buffer("sk_offsets", offsets, persistent=False)
            self.register_buffer("sk_ancestors", ancestor_matrix(cfg.parents).float(), persistent=False)

    # ---- normalisation (frozen buffers, set from the rig's train split) -------------------
    def set_stats(self, mean, std) -> None:
        self.mean.copy_(torch.as_tensor(mean, dtype=self.mean.dtype))
        self.std.copy_(torch.as_tensor(std, dtype=self.std.dtype))

    def normalise(self, x: torch.Tensor, part: str) -> torch.Tensor:
        sl = self.sl[part]
        return (x - self.mean[sl]) / self.std[sl]

    def denormalise(self, x: torch.Tensor, part: str) -> torch.Tensor:
        sl = self.sl[part]
        return x * self.std[sl] + self.mean[sl]

    # ---- parameter groups for transfer ------------------------------------------------------
    def adapter_modules(self) -> list[nn.Module]:
        return [self.enc, self.dec]

    def core_modules(self) -> list[nn.Module]:
        return [m for m in (self.cost_enc, self.cluster, self.mogen) if m is not None]

    def encode(self, pose: torch.Tensor) -> torch.Tensor:
        return self.enc(self.normalise(pose, "S")[..., self.enc_cols])

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.denormalise(self.dec(z), "S")

    def control_for(self, pose: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """X^V for a (decoded) pose: the targets of `control` [B, 15K], with the costs recomputed
        from `pose` [B, 12J]. The closed loop, autoregressive training and the browser all feed
        the model's own pose back through this, which is how a moved target takes effect."""
        return torch.cat([control[..., :-N_COST], costs_from_pose(pose, control, self.cfg.joints, self.cfg.key)], -1)

    def aim(self, control: torch.Tensor) -> torch.Tensor:
        """X^V [..., 15K] as the network is given it (OMGConfig.aim_gain, aim_limit): each hand's
        target position and its cost_pos (target - hand) moved by the same extra offset, so the
        block stays consistent; rotations, their costs and the feet unchanged."""
        g, limit = self.cfg.aim_gain, self.cfg.aim_limit
        if g == 1:
            return control
        lay = input_layout(self.cfg.joints)["control"]
        tp, cp = lay["target_pos"][0], lay["cost_pos"][0]
        err = control[..., cp:cp + 6]  # the two hands' (target - hand), keys 0 and 1
        extra = (g - 1) * err
        if limit > 0:
            e = extra.unflatten(-1, (2, 3))
            e = e * (limit / e.norm(dim=-1, keepdim=True).clamp_min(1e-9)).clamp(max=1.0)
            extra = e.flatten(-2)
        return torch.cat([control[..., :tp], control[..., tp:tp + 6] + extra, control[..., tp + 6:cp],
                          err + extra, control[..., cp + 6:]], -1)

    def blend_positions(self, pose: torch.Tensor, decoded: torch.Tensor) -> torch.Tensor:
        """The decoded pose [B, 12J] with its positions blended toward the input pose's moved on by
        the decoded velocities (OMGConfig.position_blend)."""
        lay = input_layout(self.cfg.joints)["pose"]
        p, v = slice(*lay["pos"]), slice(*lay["vel"])
        a = self.cfg.position_blend
        moved = pose[..., p] + decoded[..., v] / self.cfg.fps
        return torch.cat([a * moved + (1 - a) * decoded[..., p], decoded[..., p.stop:]], -1)

    def skeleton_pose(self, decoded: torch.Tensor) -> torch.Tensor:
        """The rig's skeleton posed by a decoded pose [B, 12J]: rotations orthonormalised (as the
        page decodes them), positions by forward kinematics with the rig's offsets from the
        decoded root joint. What is fed back, scored and drawn is then one pose, with exact bone
        lengths. The velocities stay the decoded ones: velocities taken as the skeleton's
        frame-to-frame differences (x fps) amplify every position error 60-fold into the next
        input, and autoregressive training diverged with them (docs/training.md)."""
        j = self.cfg.joints
        # float32 under autocast too (the bf16 training path): in bf16 the bone chain would put
        # the hand millimetres off (8 bits of mantissa at a metre), and that is fed back
        with torch.autocast(decoded.device.type, enabled=False):
            decoded = decoded.float()
            rot = sixd_to_matrix(joint_rotations(decoded, j))
            pos = skeleton_positions(rot, joint_positions(decoded, j)[..., 0, :], self.sk_parents, self.sk_offsets,
                                     self.sk_ancestors)
            vel = decoded[..., slice(*input_layout(j)["pose"]["vel"])]
            blocks = {"pos": pos.flatten(-2), "rot": matrix_to_6d(rot).flatten(-2), "vel": vel}
            return torch.cat([blocks[b] for b, g, _, _ in BLOCKS if g == "S"], -1)

    def step(self, phase, pose, control, state=None):
        """One frame. Returns dict: phase, pose, cost, gating, state, z, z_next, reg (losses)."""
        z = self.encode(pose)
        c = self.cost_enc(self.normalise(self.aim(control), "V"))
        reg = {}
        if self.cluster is not None:
            psi, reg = self.cluster(z)
            x = torch.cat([psi, c] if self.cfg.technique == "fc-in" else [z, psi, c], -1)
        else:
            x = torch.cat([z, c], -1)
        y, gating, state = self.mogen(self.normalise(phase, "P"), x, state)
        d_phase, z_next, cost = y.split([N_PHASE, self.cfg.latent, N_COST], -1)
        if self.cfg.residual:
            z_next = z + z_next
        b = self.cfg.phase_blend
        next_phase = b * phase + (1 - b) * self.denormalise(d_phase, "P")
        next_pose = self.decode(z_next)
        if self.cfg.position_blend:
            next_pose = self.blend_positions(pose, next_pose)
        if self.cfg.skeleton:
            next_pose = self.skeleton_pose(next_pose)
        return {"phase": next_phase, "pose": next_pose, "cost": self.denormalise(cost, "cost"),
                "gating": gating, "state": state, "z": z, "z_next": z_next, "reg": reg}

    def forward(self, phase, pose, control, state=None):
        out = self.step(phase, pose, control, state)
        return out["phase"], out["pose"], out["cost"], out["gating"], out["state"]
