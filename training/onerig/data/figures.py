"""Doc pictures rendered from the data itself: the rigs side by side at rest, and one reaching
clip as a strip of frames. `python -m onerig figures --data data --out docs/img`.

matplotlib draws the skeletons in a fixed three-quarter orthographic view: bones as thick
lines, the hands as dots, the hand targets as stars (orange: left, blue: right).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from onerig.data.dataset import CONTACTED, TEST, dataset_path, event_column, load_dataset
from onerig.rigs import BUILTIN, Rig, load_rig

LEFT, RIGHT, BONE = "#e4572e", "#2e86ab", "#3b3b3b"
def _project(p: np.ndarray, yaw_deg: float = -25.0) -> np.ndarray:
    """[..., 3] world -> [..., 2] screen (x right, y up), seen from in front of the character
    (a camera on +Z looking back, turned by YAW): the character's left (+X) is screen right."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return np.stack([c * p[..., 0] + s * p[..., 2], p[..., 1]], -1)


def _draw(ax, rig: Rig, pos: np.ndarray, dx: float = 0.0, targets=None, alpha=1.0, yaw=-25.0):
    sp = _project(pos, yaw)
    sp[:, 0] += dx
    for j, p in enumerate(rig.parents):
        if p >= 0:
            ax.plot(sp[[p, j], 0], sp[[p, j], 1], color=BONE, lw=3, solid_capstyle="round", alpha=alpha)
    for role, col in (("left_hand", LEFT), ("right_hand", RIGHT)):
        j = rig.role(role)
        ax.plot(*sp[j], "o", color=col, ms=5, alpha=alpha)
    if targets is not None:
        ts = _project(targets, yaw)
        ts[:, 0] += dx
        for t, col in zip(ts, (LEFT, RIGHT)):
            ax.plot(*t, marker="*", color=col, ms=11, mec="k", mew=0.5)
    ax.plot([dx - 0.35, dx + 0.35], [0, 0], color="#999", lw=1)


def rigs_figure(path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rigs = [load_rig(n) for n in BUILTIN]
    fig, ax = plt.subplots(figsize=(11, 3.8))
    for i, rig in enumerate(rigs):
        dx = i * 1.0
        _draw(ax, rig, rig.rest_positions(), dx)
        ax.text(dx, -0.12, f"{rig.name}: {rig.num_joints} joints, {rig.num_dof} DOF\navg bone "
                f"{rig.avg_bone_length:.3f} m", ha="center", va="top", fontsize=8)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_ylim(-0.3, 2.0)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def clip_figure(data_file: Path, path: Path, clip: int | None = None, frames: int = 8) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from onerig.rigs import parse_rig

    d = load_dataset(data_file)
    s = d["schema"]
    rig = parse_rig(s["rig"], str(data_file))
    a, b = s["features"]["pos"]
    ta, tb = s["features"]["target_pos"]
    ev_all = d["events"]
    if clip is None:  # a test clip with one far, low reach in front: it shows leaning and bowing
        col = {c: event_column(ev_all, c) for c in ("clip", "hand", "rep", "outcome", "point")}
        first = (col["rep"] == 0) & (col["hand"] == 0) & (col["outcome"] == CONTACTED)
        good = [int(c) for c, p in zip(col["clip"][first], col["point"][first])
                if d["split"][c] == TEST and d["clip_reps"][c] == 1
                and abs(float(d["clip_radius"][c]) - 0.7) < 1e-6 and p // 8 <= 1 and p % 8 in (0, 1, 7)]
        clip = good[0] if good else 0
    x = d["X"][clip]
    pos = x[:, a:b].reshape(len(x), -1, 3)
    tgt = x[:, ta:tb].reshape(len(x), -1, 3)[:, :2]
    ev = ev_all[event_column(ev_all, "clip") == clip]
    end = int(min(len(x) - 1, max(event_column(ev, "contact_frame").max() + 40, 60))) if len(ev) else len(x) - 1
    picks = np.linspace(0, end, frames).astype(int)
    fig, axes = plt.subplots(1, frames, figsize=(1.6 * frames, 3.4))
    for ax, t in zip(axes, picks):
        _draw(ax, rig, pos[t], 0.0, targets=tgt[t], yaw=-65.0)
        ax.set_title(f"{t / s['fps']:.2f} s", fontsize=8)
        ax.set_aspect("equal")
        ax.set_xlim(-0.7, 0.9)
        ax.set_ylim(-0.05, 1.9)
        ax.axis("off")
    fig.suptitle(f"{rig.name}, clip {clip}: {int(d['clip_reps'][clip])} repetitions, radius "
                 f"{float(d['clip_radius'][clip]):.2f}, {d['clip_mode'][clip]} (stars: targets)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figures_cli(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rigs_figure(out / "rigs-rest.png")
    data_file = dataset_path(args.data, args.rig)
    clip_figure(data_file, out / f"reach-strip-{args.rig}.png", args.clip)
    print(f"wrote {out / 'rigs-rest.png'} and {out / f'reach-strip-{args.rig}.png'}")
    return 0
