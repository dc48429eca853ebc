"""Data-quality report of a dataset file: JSON metrics and a few PNG plots next to the data.

Everything is measured from the stored arrays (features and raw DOF values), not from the
generator's internals, so the same code checks any dataset file.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from onerig.data.dataset import CONTACTED, MISSED, NOT_SPAWNED, OUTCOMES, SPLITS, event_column, load_dataset
from onerig.rigs import parse_rig

FOOT_SKATE_H = 0.03  # m, height scale of the foot-skating weight (2 - 2^(h/H))


def _block(x: np.ndarray, schema: dict, name: str, width: int) -> np.ndarray:
    a, b = schema["features"][name]
    return x[..., a:b].reshape(x.shape[:-1] + ((b - a) // width, width))


def quality_metrics(data: dict) -> dict:
    schema = data["schema"]
    rig = parse_rig(schema["rig"], "dataset rig")
    fps = schema["fps"]
    x = data["X"]
    pos = _block(x, schema, "pos", 3).astype(np.float64)  # [N, T, J, 3] root space
    n, t = x.shape[:2]

    # targets: success over reachable targets whose attempt was resolved inside the clip
    ev = data["events"]
    outcome = event_column(ev, "outcome")
    reachable = event_column(ev, "reachable") == 1
    resolved = (outcome == CONTACTED) | (outcome == MISSED)
    denom = int((reachable & resolved).sum())
    contacted = int((outcome == CONTACTED).sum())
    targets = {k: int((outcome == i).sum()) for i, k in enumerate(OUTCOMES)}
    targets.update({
        "spawned": int((outcome != NOT_SPAWNED).sum()),
        "reachable_resolved": denom,
        "unreachable": int((~reachable & resolved).sum()),
        "contact_rate_of_reachable": contacted / denom if denom else None,
        "contact_rate_of_spawned": contacted / max(1, int((outcome != NOT_SPAWNED).sum())),
    })

    # joint limits on the raw DOF values
    q = data["q"].astype(np.float64)
    lo = np.array([d.lo for d in rig.dofs])
    hi = np.array([d.hi for d in rig.dofs])
    viol = (q < lo - 1e-6) | (q > hi + 1e-6)

    # bone lengths of the stored (decoded-from-features) positions vs the rig
    par = rig.parents
    child = np.nonzero(par >= 0)[0]
    bl = np.linalg.norm(pos[:, :, child] - pos[:, :, par[child]], axis=-1)
    bone_err = np.abs(bl - rig.bone_lengths[None, None])

    # feet: horizontal path length while in contact, per clip (feet are always in contact)
    feet = [rig.role("left_foot"), rig.role("right_foot")]
    fp = pos[:, :, feet]
    step = np.linalg.norm(np.diff(fp[..., [0, 2]], axis=1), axis=-1)  # [N, T-1, 2]
    slide = step.sum(1).max(-1)  # worst foot per clip, m
    h = fp[:, 1:, :, 1] - fp[:, :1, :, 1].min(1, keepdims=True)
    skate = (step * np.clip(2 - 2 ** (h / FOOT_SKATE_H), 0, None)).mean()

    # hands: speed and jerk from positions
    hands = [rig.role("left_hand"), rig.role("right_hand")]
    hp = pos[:, :, hands]
    vel = np.diff(hp, axis=1) * fps
    speed = np.linalg.norm(vel, axis=-1)
    jerk = np.linalg.norm(np.diff(hp, n=3, axis=1) * fps ** 3, axis=-1)
    # pops: largest per-frame change of any DOF (rad)
    dq = np.abs(np.diff(q[..., [i for i, d in enumerate(rig.dofs) if d.is_rotation]], axis=1))
    return {
        "rig": rig.name, "clips": n, "frames_per_clip": t, "frames": n * t, "fps": fps,
        "generation_seconds": schema.get("generation_seconds"),
        "targets": targets,
        "joint_limit_violations": int(viol.sum()),
        "bone_length_error_max_m": float(bone_err.max()),
        "foot_slide_max_mm_per_clip": float(slide.max() * 1000),
        "foot_skating_mean_m_per_frame": float(skate),
        "hand_speed_peak_mean_m_s": float(speed.max(1).mean()),
        "hand_jerk_mean_m_s3": float(jerk.mean()),
        "max_dof_change_per_frame_deg": float(np.degrees(dq.max())),
        "split_clips": {k: int((data["split"] == i).sum()) for i, k in enumerate(SPLITS)},
        "subset16_clips": int(data["subset16"].sum()),
    }


def write_report(path: str | Path, data: dict | None = None) -> dict:
    """Write <rig>.report.json and <rig>.report/*.png next to the dataset file."""
    path = Path(path)
    data = data if data is not None else load_dataset(path)
    if isinstance(data["schema"], np.ndarray):
        data = dict(data, schema=json.loads(str(data["schema"])))
    m = quality_metrics(data)
    stem = path.with_suffix("")
    (stem.parent / f"{stem.name}.report.json").write_text(json.dumps(m, indent=1) + "\n")
    _plots(data, Path(f"{stem}.report"))
    return m


def _plots(data: dict, folder: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    schema = data["schema"]
    rig = parse_rig(schema["rig"], "dataset rig")
    fps = schema["fps"]
    pos = _block(data["X"], schema, "pos", 3)
    hands = [rig.role("left_hand"), rig.role("right_hand")]
    n = pos.shape[0]

    fig, axes = plt.subplots(2, 2, figsize=(9, 5), sharex=True)
    for ax, c in zip(axes.flat, np.linspace(0, n - 1, 4).astype(int)):
        sp = np.linalg.norm(np.diff(pos[c][:, hands], axis=0), axis=-1) * fps
        tt = np.arange(1, pos.shape[1]) / fps
        ax.plot(tt, sp[:, 0], label="left hand")
        ax.plot(tt, sp[:, 1], label="right hand")
        ax.set_title(f"clip {c}: {int(data['clip_reps'][c])} rep, r={float(data['clip_radius'][c]):.2f}, "
                     f"{data['clip_mode'][c]}", fontsize=8)
        ax.set_ylabel("m/s")
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].set_xlabel("s")
    axes[1, 1].set_xlabel("s")
    fig.suptitle(f"{rig.name}: hand speed profiles")
    fig.tight_layout()
    fig.savefig(folder / "hand_speed.png", dpi=90)
    plt.close(fig)

    ev = data["events"]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for ax, radius in zip(axes, (0.7, 0.35)):
        outcome = event_column(ev, "outcome")
        sel = ((data["clip_radius"][event_column(ev, "clip")].round(2) == radius)
               & np.isin(outcome, (CONTACTED, MISSED)))
        grid = np.full((5, 8), np.nan)
        for p in range(40):
            e = sel & (event_column(ev, "point") == p)
            if e.any():
                grid[p // 8, p % 8] = (outcome[e] == CONTACTED).mean()
        im = ax.imshow(grid, origin="lower", vmin=0, vmax=1, cmap="viridis")
        ax.set_title(f"contact rate, radius {radius}", fontsize=9)
        ax.set_xlabel("spawn angle (0 = front, 2 = left, 4 = back)")
        ax.set_ylabel("level (0 = lowest)")
    fig.colorbar(im, ax=axes, shrink=0.8)
    fig.suptitle(f"{rig.name}: reach success by spawn point")
    fig.savefig(folder / "reach_success.png", dpi=90)
    plt.close(fig)

    q = data["q"]
    rot = [i for i, d in enumerate(rig.dofs) if d.is_rotation and d.hi > d.lo]
    lo = np.array([rig.dofs[i].lo for i in rot])
    hi = np.array([rig.dofs[i].hi for i in rot])
    moving = np.abs(q[..., rot]).max((0, 1)) > 1e-6
    u = ((q[..., rot][..., moving] - lo[moving]) / (hi - lo)[moving]).reshape(-1)
    par = rig.parents
    child = np.nonzero(par >= 0)[0]
    bl = np.linalg.norm(pos[:, :, child] - pos[:, :, par[child]], axis=-1) - rig.bone_lengths
    feet = [rig.role("left_foot"), rig.role("right_foot")]
    slide = np.linalg.norm(np.diff(pos[:, :, feet][..., [0, 2]], axis=1), axis=-1).sum(1).max(-1) * 1000
    fig, axes = plt.subplots(1, 3, figsize=(11, 3))
    axes[0].hist(u, bins=50, range=(-0.05, 1.05))
    axes[0].axvline(0, color="r")
    axes[0].axvline(1, color="r")
    axes[0].set_title("joint values within limits (0 = min, 1 = max)", fontsize=8)
    axes[1].hist(bl.reshape(-1) * 1000, bins=50)
    axes[1].set_title("bone length error (mm)", fontsize=8)
    axes[2].hist(slide, bins=30)
    axes[2].set_title("foot slide per clip (mm, worst foot)", fontsize=8)
    fig.suptitle(f"{rig.name}: joint limits, bone lengths, foot slide")
    fig.tight_layout()
    fig.savefig(folder / "limits_bones_feet.png", dpi=90)
    plt.close(fig)
