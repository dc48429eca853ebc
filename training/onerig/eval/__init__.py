"""Closed-loop evaluation of OMG checkpoints and of the ground-truth data (thesis 4.4.1).

`python -m onerig eval RUN_OR_CHECKPOINT [--data data] [--split test] [--out metrics.json]` takes a
run folder, a run's checkpoint or a packed checkpoint (training/checkpoints/*.pt, what the page
runs); `python -m onerig eval --ground-truth R1` evaluates the data itself with the same metric code
(its contact accuracy is the ceiling a model can reach).

Closed loop: only a clip's first frame and its targets are given; each later input is the
model's own phase and decoded pose, with the cost features recomputed from that pose and the
clip's targets (as the browser runs it). Two target schedules: the clip's own (`closed_loop`: a
target is up exactly when it was in the data, so it despawns 5 frames after the data's hand
touched it), and the reactive one (`reactive_loop`: the same targets in the same order, spawned
and despawned by the thesis's rule on the model's own hand; like the browser, where a target
stays up until the hand has reached it or the next one replaces it).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from onerig.data.dataset import dataset_path, generator_config, load_dataset, split_indices
from onerig.data.features import (K, N_COST, N_TARGETS, groups, input_layout, joint_positions, joint_rotations,
                                  layout)
from onerig.data.reaching import ReachConfig, ReachingGenerator, TargetSchedule, rig_scale
from onerig.data.report import FOOT_SKATE_H
from onerig.eval.aim import AimIntegral, ModelAim
from onerig.kinematics import Limbs, matrix_to_6d, sixd_to_matrix
from onerig.models.omg import OMG
from onerig.rigs import Rig, parse_rig

EVAL_VERSION = 4  # bumped when a metric is added or changes (4: the drawn pose swings its clavicles): cached evaluations are redone
LEFT_AFTER = (10, 20, 30)  # frames after a spawn at which the distance still to go is reported


@torch.no_grad()
def closed_loop(model: OMG, x: torch.Tensor, aim: ModelAim | None = None) -> torch.Tensor:
    """x [N, T, F] ground-truth clips -> the model's own clips [N, T, F] (frame 0 copied).

    Only the first phase and pose and each frame's targets are read from x; the costs are
    recomputed from the model's pose every frame, the first included, as the browser does.
    aim: the hands' aim integral to step with (loop_aim: the model's, in its rig's reach volume;
    None: none)."""
    model.eval()
    sl = model.sl
    pushed = (lambda v, p: aim.targets(v, p)) if aim else (lambda v, p: v)
    phase, pose = x[:, 0, sl["P"]], x[:, 0, sl["S"]]
    control = model.control_for(pose, pushed(x[:, 0, sl["V"]], pose))
    out_x = x.clone()
    state = None
    for t in range(1, x.shape[1]):
        out = model.step(phase, pose, control, state)
        state, phase, pose = out["state"], out["phase"], out["pose"]
        control = model.control_for(pose, pushed(x[:, t, sl["V"]], pose))
        out_x[:, t, sl["P"]], out_x[:, t, sl["S"]], out_x[:, t, sl["V"]] = phase, pose, control
    return out_x


class DrawnPose:
    """The pose the page draws from a pose [..., 12J] (web/core/pose.ts, PoseToBones): the
    rig's skeleton under its rotations from its root joint, its limbs then bent by two-bone IK
    so the hands and feet are where the pose's positions put them (kinematics.Limbs). A model's
    decoded positions and rotations disagree (unless it was trained with the skeleton pose,
    OMGConfig.skeleton); plain forward kinematics (reach=False) then draws a hand up to tens of
    centimetres from the one the model placed. The drawn pose's bone lengths are the rig's, and
    its ends are the model's wherever the limb can reach them. Positions and the rotations of
    the limbs' segments change; velocities stay the model's."""

    def __init__(self, rig: Rig, reach: bool = True):
        self.j, self.reach = rig.num_joints, reach
        self.limbs = Limbs(rig)
        lay = input_layout(self.j)["pose"]
        self.pos, self.rot = slice(*lay["pos"]), slice(*lay["rot"])

    def __call__(self, pose):
        t = torch.as_tensor(pose)
        rot = sixd_to_matrix(joint_rotations(t, self.j).double())
        model_pos = joint_positions(t, self.j).double()
        if self.reach:
            rot, pos = self.limbs.reach(rot, model_pos[..., 0, :], model_pos[..., self.limbs.ends, :])
        else:
            pos = self.limbs.skeleton(rot, model_pos[..., 0, :])
        out = t.clone()
        out[..., self.pos] = pos.flatten(-2).to(t.dtype)
        out[..., self.rot] = matrix_to_6d(rot).flatten(-2).to(t.dtype)
        return out.numpy() if isinstance(pose, np.ndarray) else out

    def clips(self, x: np.ndarray) -> np.ndarray:
        """Clips [N, T, F]: their pose blocks drawn."""
        out = x.copy()
        sl = groups(self.j)["S"]
        out[..., sl] = self(x[..., sl])
        return out


def hand_target_columns(rig: Rig) -> np.ndarray:
    """Feature columns of each hand's target [2, 9]: its position (3), then its rotation (6D)."""
    lay = layout(rig)
    (tp, _), (tr, _) = lay["target_pos"], lay["target_rot"]
    return np.array([np.r_[tp + 3 * h:tp + 3 * h + 3, tr + 6 * h:tr + 6 * h + 6] for h in range(2)])


def clip_schedule(rig: Rig, x: torch.Tensor, cfg: ReachConfig) -> tuple[TargetSchedule, list]:
    """The clips' targets as a TargetSchedule that restarts them: per hand, the targets the data
    spawned, in order (each its X^V block: position, 6D rotation), its first spawn frame as the
    start delay, and its frame-0 target as home. x [N, T, F] raw. Also returns the data's target
    segments (target_events) in the schedule's order."""
    n = x.shape[0]
    tp = layout(rig)["target_pos"][0]
    cols = torch.from_numpy(hand_target_columns(rig))
    xn = x.numpy()
    ev = target_events(xn[..., tp:tp + 6].reshape(xn.shape[:2] + (2, 3)), xn[0, 0, tp:tp + 6].reshape(2, 3))
    ev.sort(key=lambda e: (e[0], e[1], e[2]))
    reps = torch.zeros((n, 2), dtype=torch.long)
    for c, h, _, _ in ev:
        reps[c, h] += 1
    targets = torch.zeros((n, 2, max(1, int(reps.max())), 9), dtype=x.dtype)
    delay = torch.full((n, 2), 10 ** 9)  # a hand with no target never spawns one
    order, count = [], np.zeros((n, 2), dtype=np.int64)
    for c, h, a, b in ev:  # sorted by clip, hand, spawn frame
        r = int(count[c, h])
        count[c, h] += 1
        targets[c, h, r] = x[c, a, cols[h]]
        delay[c, h] = min(int(delay[c, h]), a)
        order.append((c, h, r, a, b))
    home = x[:, 0][:, cols]  # [n, 2, 9]
    return TargetSchedule(cfg, rig_scale(rig), delay, reps, targets, home), order


def loop_aim(model: OMG, rig: Rig, cfg: ReachConfig) -> ModelAim | None:
    """A fresh aim integral for one closed loop of the model on rig (None: the model has none),
    keeping pushed targets in the reach volume of the rig's data (cfg: its generator config),
    the volume the page's manifest gives the browser's loop."""
    if getattr(getattr(model, "cfg", None), "aim_integral", 0) <= 0:
        return None
    return AimIntegral.of(model.cfg, ReachingGenerator(rig, cfg).reach_volume())


@torch.no_grad()
def reactive_loop(model: OMG, rig: Rig, x: torch.Tensor, sched: TargetSchedule, drawn: bool = False,
                  aim: ModelAim | None = None) -> torch.Tensor:
    """Closed loop whose targets react to the model's hands: x [N, T, F] ground-truth clips ->
    the model's clips [N, T, F] (their X^V holds the targets it saw). The clip gives only its
    first frame and its targets (`sched`, from clip_schedule); spawns, holds, despawns and
    give-ups follow the schedule's rule on the decoded hands, and it records when each target
    spawned and was touched. drawn: the hands that touch are those of the drawn pose (DrawnPose).
    aim: the hands' aim integral to step with (loop_aim; None: none)."""
    model.eval()
    sl, j = model.sl, rig.num_joints
    hands = [rig.role("left_hand"), rig.role("right_hand")]
    seen = DrawnPose(rig) if drawn else (lambda p: p)
    cols = hand_target_columns(rig) - sl["V"].start  # within X^V
    phase, pose, targets = x[:, 0, sl["P"]], x[:, 0, sl["S"]], x[:, 0, sl["V"]].clone()
    out_x, state = x.clone(), None
    hand = joint_positions(pose, j)[:, hands]
    for t in range(x.shape[1]):
        if t:
            out = model.step(phase, pose, control, state)
            state, phase, pose = out["state"], out["phase"], out["pose"]
        sched.begin_frame(t, hand)  # events on the hands of the frame before
        hand = joint_positions(seen(pose), j)[:, hands]
        sched.end_frame(t, hand)
        for h in range(2):
            targets[:, cols[h]] = sched.current[:, h]
        control = model.control_for(pose, aim.targets(targets, pose) if aim else targets)
        out_x[:, t, sl["P"]], out_x[:, t, sl["S"]], out_x[:, t, sl["V"]] = phase, pose, control
    return out_x


def reactive_metrics(rig: Rig, model: OMG, x: np.ndarray, cfg: ReachConfig, drawn: bool = False) -> dict:
    """Contact accuracy of the reactive closed loop over the targets the data spawned, and how
    many frames after its spawn each target was touched (model and data, where both touched)."""
    sched, order = clip_schedule(rig, torch.from_numpy(x), cfg)
    reactive_loop(model, rig, torch.from_numpy(x), sched, drawn, loop_aim(model, rig, cfg))
    j = rig.num_joints
    hands = [rig.role("left_hand"), rig.role("right_hand")]
    t_pos = joint_positions(x[..., groups(j)["S"]], j)
    tp = layout(rig)["target_pos"][0]
    hit, frames, per_clip = [], [], np.zeros((x.shape[0], 2))
    for c, h, r, a, b in order:
        ok = bool(sched.contact_frame[c, h, r] >= 0)
        hit.append(ok)
        per_clip[c] += (float(ok), 1.0)
        d_true = np.linalg.norm(t_pos[c, a:b, hands[h]] - x[c, a:b, tp + 3 * h:tp + 3 * h + 3], axis=-1)
        if ok and (d_true < cfg.contact_radius).any():
            frames.append((int(sched.contact_frame[c, h, r] - sched.spawn_frame[c, h, r]),
                           int(np.argmax(d_true < cfg.contact_radius))))
    return {
        "contact_accuracy": float(np.mean(hit)) if hit else None,
        "targets": len(hit),
        # of the clip's targets, the share the model's own pace let spawn before the clip ended
        "spawned": float(np.mean([bool(sched.spawn_frame[c, h, r] >= 0) for c, h, r, _, _ in order])) if hit else None,
        # median frames from a target's spawn to the hand's contact: [model, data]
        "frames_to_contact": np.median(np.array(frames), 0).tolist() if frames else None,
        "per_clip_contact_accuracy": [float(a / n) if n else None for a, n in per_clip],
    }


@torch.no_grad()
def one_step(model: OMG, x: torch.Tensor) -> torch.Tensor:
    """Teacher-forced one-step predictions [N, T, F] (frame t+1 predicted from true frame t)."""
    model.eval()
    sl = model.sl
    n, t, f = x.shape
    if model.cfg.mogen == "lstm":  # the LSTM needs its state: roll it along the true clip
        outs, state = [], None
        for i in range(t - 1):
            o = model.step(x[:, i, sl["P"]], x[:, i, sl["S"]], x[:, i, sl["V"]], state)
            state = o["state"]
            outs.append(o)
        phase = torch.stack([o["phase"] for o in outs], 1)
        pose = torch.stack([o["pose"] for o in outs], 1)
        cost = torch.stack([o["cost"] for o in outs], 1)
    else:  # stateless: all frames in one batch
        flat = x[:, :-1].reshape(-1, f)
        out = model.step(flat[:, sl["P"]], flat[:, sl["S"]], flat[:, sl["V"]])
        phase = out["phase"].view(n, t - 1, -1)
        pose = out["pose"].view(n, t - 1, -1)
        cost = out["cost"].view(n, t - 1, -1)
    y = x.clone()
    y[:, 1:, sl["P"]], y[:, 1:, sl["S"]], y[:, 1:, sl["cost"]] = phase, pose, cost
    return y


def target_events(target_pos: np.ndarray, home: np.ndarray):
    """Spawned-target segments per clip and hand: list of (clip, hand, start, stop)."""
    ev = []
    n, t = target_pos.shape[:2]
    for c in range(n):
        for h in range(2):
            away = np.abs(target_pos[c, :, h] - home[h]).max(-1) > 1e-5
            change = np.any(np.abs(np.diff(target_pos[c, :, h], axis=0)) > 1e-6, -1)
            start = None
            for i in range(t):
                new = i == 0 or change[i - 1]
                if start is not None and (new or not away[i]):
                    ev.append((c, h, start, i))
                    start = None
                if away[i] and start is None:
                    start = i
            if start is not None:
                ev.append((c, h, start, t))
    return ev


def reach_metrics(rig: Rig, p_pos: np.ndarray, t_pos: np.ndarray, truth: np.ndarray, contact_radius: float) -> dict:
    """Contact with the clips' own target schedule: p_pos, t_pos [N, T, J, 3] the predicted and
    true joint positions, truth [N, T, F] the clips (their targets)."""
    hands = [rig.role("left_hand"), rig.role("right_hand")]
    tp = truth[..., slice(*layout(rig)["target_pos"])].reshape(truth.shape[:2] + (K, 3))[..., :2, :]  # hand targets
    ev = target_events(tp, tp[0, 0])  # hand targets at frame 0 are home
    hit_p, hit_t, closest, approaching = [], [], [], []
    left = {k: [] for k in LEFT_AFTER}  # (model, data) distance left k frames after a spawn / at the spawn
    for c, h, a, b in ev:
        dist = np.linalg.norm(p_pos[c, a:b, hands[h]] - tp[c, a:b, h], axis=-1)
        d_true = np.linalg.norm(t_pos[c, a:b, hands[h]] - tp[c, a:b, h], axis=-1)
        hit_p.append((dist < contact_radius).any())
        hit_t.append((d_true < contact_radius).any())
        closest.append(dist.min())
        approaching.append(bool(dist.argmin() >= len(dist) - 3))  # closest in the last 3 frames up
        for k in LEFT_AFTER:
            if k < b - a:
                left[k].append((dist[k] / d_true[0], d_true[k] / d_true[0]))
    hits = np.full((truth.shape[0], 2), 0.0)
    for (c, _, _, _), hp in zip(ev, hit_p):
        hits[c] += (float(hp), 1.0)
    return {
        "contact_accuracy": float(np.mean(hit_p)) if ev else None,
        "contact_accuracy_ground_truth": float(np.mean(hit_t)) if ev else None,
        "targets": len(ev),
        # the hand's closest approach to each spawned target while it is up (median, m): unlike
        # contact accuracy, not a cliff at the contact radius and the despawn time
        "closest_approach_m": float(np.median(closest)) if ev else None,
        # median fraction of the distance at a spawn that is left k frames later: [model, data]
        "distance_left_after_frames": {str(k): np.median(np.array(v), 0).tolist() for k, v in left.items() if v},
        # of the targets missed, the fraction the hand was still closing in on when they despawned
        # (too slow rather than elsewhere)
        "missed_while_approaching": (float(np.mean([a for a, hp in zip(approaching, hit_p) if not hp]))
                                     if ev and not all(hit_p) else None),
        "per_clip_contact_accuracy": [float(a / n) if n else None for a, n in hits],
    }


def motion_metrics(rig: Rig, p_pos: np.ndarray, t_pos: np.ndarray, fps: float) -> dict:
    """Naturalness of predicted joint positions p_pos [N, T, J, 3] (t_pos: the truth's, for the
    ground height): foot skating, hand jerk, bone-length error."""
    hands = [rig.role("left_hand"), rig.role("right_hand")]
    feet = [rig.role("left_foot"), rig.role("right_foot")]
    fp = p_pos[:, :, feet]
    step = np.linalg.norm(np.diff(fp[..., [0, 2]], axis=1), axis=-1)
    h_ = fp[:, 1:, :, 1] - t_pos[:, :1, feet, 1]
    par = rig.parents
    child = np.nonzero(par >= 0)[0]
    bl = np.linalg.norm(p_pos[:, :, child] - p_pos[:, :, par[child]], axis=-1)
    return {
        "foot_skating": float((step * np.clip(2 - 2 ** (h_ / FOOT_SKATE_H), 0, None)).mean()),
        "hand_jerk_m_s3": float(np.linalg.norm(np.diff(p_pos[:, :, hands], n=3, axis=1) * fps ** 3, axis=-1).mean()),
        "bone_length_error_m": float(np.abs(bl - rig.bone_lengths).mean()),
    }


def metrics(rig: Rig, pred: np.ndarray, truth: np.ndarray, fps: float, mean: np.ndarray, std: np.ndarray,
            contact_radius: float) -> dict:
    """Thesis metrics of predicted clips against the ground truth, both [N, T, F] raw."""
    j = rig.num_joints
    sl = groups(j)
    p_pos, t_pos = joint_positions(pred[..., sl["S"]], j), joint_positions(truth[..., sl["S"]], j)
    p_rot = sixd_to_matrix(torch.from_numpy(joint_rotations(pred[..., sl["S"]], j)))
    t_rot = sixd_to_matrix(torch.from_numpy(joint_rotations(truth[..., sl["S"]], j)))
    rel = (p_rot.transpose(-1, -2) @ t_rot).diagonal(dim1=-2, dim2=-1).sum(-1)
    rot_err = torch.arccos(((rel - 1) / 2).clamp(-1, 1)).numpy()  # [N, T, J] rad
    pos_err = np.linalg.norm(p_pos - t_pos, axis=-1)
    cols = np.r_[sl["P"], sl["S"], sl["cost"]]
    recon_clip = (((pred[:, 1:, cols] - truth[:, 1:, cols]) / std[cols]) ** 2).mean((1, 2))
    reach = reach_metrics(rig, p_pos, t_pos, truth, contact_radius)
    cost = pred[..., sl["cost"]]
    return {
        "clips": int(pred.shape[0]), "frames": int(pred.shape[0] * pred.shape[1]),
        "reconstruction": float(recon_clip.mean()),
        "position_error_m": float(pos_err[:, 1:].mean()),
        "rotation_error_rad": float(rot_err[:, 1:].mean()),
        "rotation_error_variance": float(rot_err[:, 1:].var()),
        **{k: v for k, v in reach.items() if k != "per_clip_contact_accuracy"},
        "cost_sum": float(np.abs(cost[..., :3 * K]).sum(-1).mean() + cost[..., 3 * K:].sum(-1).mean()),
        **motion_metrics(rig, p_pos, t_pos, fps),
        "finite": bool(np.isfinite(pred).all()),
        # per clip, for significance tests over test clips (None: the clip had no target)
        "per_clip_reconstruction": [float(r) for r in recon_clip],
        "per_clip_contact_accuracy": reach["per_clip_contact_accuracy"],
    }


def complexity(model: OMG) -> dict:
    """Learnable parameters, FLOPs of one step for one character (torch's FLOP counter), and
    memory: weights (float32) and the bytes of every tensor the step creates (an upper bound
    on its peak activation memory; counted with a dispatch mode, since torch has no CPU peak
    allocator statistic)."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils.flop_counter import FlopCounterMode

    class Bytes(TorchDispatchMode):
        total = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            for t in (out if isinstance(out, (tuple, list)) else [out]):
                if isinstance(t, torch.Tensor):
                    Bytes.total += t.numel() * t.element_size()
            return out

    f = model.mean.numel()
    x = torch.zeros(1, f)
    sl = model.sl
    # oneDNN's fused LSTM kernel (aten.mkldnn_rnn_layer) has no FLOP formula and would count
    # as 0; without oneDNN the same LSTM maths runs as matmuls the counter sees
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # toggling oneDNN warns about an unrelated TF32 setting
        with FlopCounterMode(display=False) as fc, torch.no_grad(), torch.backends.mkldnn.flags(enabled=False):
            model.step(x[:, sl["P"]], x[:, sl["S"]], x[:, sl["V"]])
    with Bytes(), torch.no_grad():
        model.step(x[:, sl["P"]], x[:, sl["S"]], x[:, sl["V"]])
    params = sum(p.numel() for p in model.parameters())
    return {"parameters": params, "flops_per_step": int(fc.get_total_flops()),
            "weight_bytes": 4 * params, "activation_bytes_per_step": Bytes.total}


LATE_FRAMES = (0, 2, 4, 6, 8, 10, 15)


def delayed(x: np.ndarray, k: int) -> np.ndarray:
    """Clips x [N, T, F] with every feature k frames late (the first frame held): the ground
    truth's motion against the clip's own target schedule. A target despawns a few frames after
    the data's hand touched it, so contact accuracy measures timing as much as reaching; this
    shows how much (reported with the ground truth's metrics)."""
    if k == 0:
        return x
    return np.concatenate([np.repeat(x[:, :1], k, 1), x[:, :-k]], 1)


def evaluate(model: OMG | None, data_file: str | Path, split: str = "test", max_clips: int | None = None,
             drawn: bool = False) -> dict:
    """Metrics of a model's closed loops (or of the data itself) on a split of a dataset file.
    drawn: score the pose the page draws (DrawnPose) instead of the model's positions."""
    d = load_dataset(data_file)
    rig = parse_rig(d["schema"]["rig"], str(data_file))
    x = d["X"][split_indices(d, split)[:max_clips]]
    fps, cfg = d["schema"]["fps"], generator_config(d)

    def score(pred):
        return metrics(rig, pred, x, fps, d["mean"], d["std"], cfg.contact_radius)
    if model is None:  # the ground truth evaluated by the same code
        return {"rig": rig.name, "model": "ground-truth", "split": split, "closed_loop": score(x),
                "contact_accuracy_when_late": {str(k): score(delayed(x, k))["contact_accuracy"] for k in LATE_FRAMES}}
    xt = torch.from_numpy(x)
    seen = DrawnPose(rig).clips if drawn else (lambda c: c)
    return {"rig": rig.name, "split": split, "eval_version": EVAL_VERSION,
            "pose": "drawn" if drawn else "model",
            "closed_loop": score(seen(closed_loop(model, xt, loop_aim(model, rig, cfg)).numpy())),
            "reactive": reactive_metrics(rig, model, x, cfg, drawn),
            "one_step": score(seen(one_step(model, xt).numpy())), **complexity(model)}


@torch.no_grad()
def stability(model: OMG, data_file: str | Path, frames: int = 10_000, seed: int = 0) -> dict:
    """A long closed-loop rollout with fresh random targets: does anything blow up?

    Starts from the first test clip's first frame. Every 60-150 frames the targets change:
    alternately a random spawned target block of the test split (both hands' targets as the
    generator placed them) and the home block. Reports finiteness, the largest joint distance
    from the root, bone-length error, and how many targets the hands touched.
    """
    d = load_dataset(data_file)
    rig = parse_rig(d["schema"]["rig"], str(data_file))
    sl, radius = model.sl, generator_config(d).contact_radius
    test = d["X"][split_indices(d, "test")]
    v = test[..., sl["V"]]  # X^V starts with the targets (target_pos | target_rot, N_TARGETS), then the costs
    home = v[0, 0, :N_TARGETS].copy()
    tp0 = input_layout(rig.num_joints)["control"]["target_pos"][0]
    hand_pos = slice(tp0, tp0 + 3 * 2)  # the hands' target positions (the first two key joints)
    spawned = v[np.abs(v[..., hand_pos] - home[hand_pos]).max(-1) > 1e-4][:, :N_TARGETS]  # a hand target out
    rng = np.random.default_rng(seed)
    x = torch.from_numpy(test[:1, 0])
    phase, pose = x[:, sl["P"]], x[:, sl["S"]]
    model.eval()
    state, switch, out_block, j = None, 0, False, rig.num_joints
    aim = loop_aim(model, rig, generator_config(d))
    hands = [rig.role("left_hand"), rig.role("right_hand")]
    par = rig.parents
    child = np.nonzero(par >= 0)[0]
    worst, bone, touched, blocks, touching = 0.0, 0.0, 0, 0, np.zeros(2, bool)
    for t in range(1, frames + 1):
        if t >= switch:
            out_block = not out_block
            targets = torch.from_numpy(spawned[rng.integers(len(spawned))] if out_block else home)[None]
            switch = t + int(rng.integers(60, 151))
            blocks += out_block
            touching[:] = False
        # costs of the current pose against the current targets, as the browser computes them
        control = torch.cat([targets, torch.zeros(1, N_COST)], -1)
        control = model.control_for(pose, aim.targets(control, pose) if aim else control)
        out = model.step(phase, pose, control, state)
        state, phase, pose = out["state"], out["phase"], out["pose"]
        if not torch.isfinite(pose).all():
            return {"frames": t, "finite": False}
        p = joint_positions(pose[0], j).numpy()
        worst = max(worst, float(np.abs(p).max()))
        bone = max(bone, float(np.abs(np.linalg.norm(p[child] - p[par[child]], axis=-1) - rig.bone_lengths).max()))
        if out_block:
            tp = targets[0, hand_pos].view(2, 3).numpy()
            now = np.linalg.norm(p[hands] - tp, axis=-1) < radius
            touched += int((now & ~touching).sum())
            touching |= now
    return {"frames": frames, "finite": True, "max_abs_position_m": worst, "max_bone_length_error_m": bone,
            "target_blocks": int(blocks), "hand_targets": int(2 * blocks), "hand_targets_touched": touched,
            "rig": rig.name}


def eval_cli(args) -> int:
    """`python -m onerig eval`: a run folder or checkpoint of either form (or --ground-truth RIG)
    evaluated on a split of its rig's dataset, written as a metrics JSON, summarised in one line."""
    import json

    from onerig.errors import OneRigError
    from onerig.train.checkpoint import load_run

    if args.ground_truth:
        res = evaluate(None, dataset_path(args.data, args.ground_truth), args.split, args.max_clips)
        out = Path(args.out or f"{args.data}/{args.ground_truth}.eval-{args.split}.json")
    else:
        if not args.run:
            raise OneRigError("eval: give a run folder or checkpoint, or --ground-truth RIG")
        if args.onto and (args.stability or args.drawn):
            raise OneRigError("eval: --onto scores the carried pose (drawn by construction); it takes no --stability or --drawn")
        model, train_cfg = load_run(args.run)
        data = dataset_path(args.data, train_cfg["rig"])
        if args.onto:
            from onerig.eval.retarget import evaluate_retarget
            res = evaluate_retarget(model, data, dataset_path(args.data, args.onto), args.split, args.max_clips)
        else:
            res = evaluate(model, data, args.split, args.max_clips, drawn=args.drawn)
        src = Path(args.run)
        res["run"] = src.name if src.is_dir() else (src.parent.name if src.name == "checkpoint.pt" else src.stem)
        if args.stability:
            res["stability"] = stability(model, data, args.stability)
            print(f"stability: {res['stability']}")
        onto = f"-onto-{args.onto}" if args.onto else ""
        out = Path(args.out or (src if src.is_dir() else src.parent) / f"eval-{args.split}{onto}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(summary_line(out, res))
    return 0


def summary_line(where, res: dict) -> str:
    """One line of an evaluation's headline numbers."""
    cl = res["closed_loop"]
    late = res.get("contact_accuracy_when_late")
    reactive = res.get("reactive", {}).get("contact_accuracy")
    return (("contact accuracy of the data itself, k frames late: "
             + ", ".join(f"{k}: {v:.3f}" for k, v in late.items()) + "\n" if late else "")
            + f"{where}: contact accuracy {cl['contact_accuracy']:.3f} (ground truth "
            f"{cl['contact_accuracy_ground_truth']:.3f}), reconstruction {cl['reconstruction']:.4f}, position error "
            f"{cl['position_error_m']:.3f} m"
            + (f"; reactive closed loop: contact accuracy {reactive:.3f}" if reactive is not None else ""))
