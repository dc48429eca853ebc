"""Soak: long closed loops of every shipped model, in onnxruntime, batched.

`python -m onerig soak [--models public/models] [--only ID ...] [--frames 100000] [--characters 16]
                      [--seed 2021] [--out results/soak.json]`

Each model of the manifest runs B characters side by side (one session run per frame for all
of them), each for `frames` frames: every character's loop is `frames` steps long, so a model
soaks B x frames character-frames. The loop is the page's (web/core/rollout.ts): the rig's
start frame, then every frame the costs recomputed from the model's own pose and the current
targets (features.costs_from_pose, as OMG.control_for), one step, its outputs fed back
(phase, pose, and the LSTM state).

Targets, per character and seeded (numpy), in periods. An away period (90-150 frames, as long
as the page's autoplay holds a target) gives the hands fresh targets (one hand only, the other
at home, a quarter of the time): each a random point of the rig's reach volume
(web/core/autoplay.ts offgridPoint: front +-90 degrees, a radius between the rig's radii, any
height of its cylinder) or, three times in ten, a point deliberately out of reach (2-4 times
the largest radius from the cylinder's axis, any direction, up to half the cylinder's height
above or below it); the point further to the character's left (+X) goes to the left hand,
orientations by the training data's rule (reaching.target_rotation). After an away period
the targets go home (the manifest's home targets) with probability 1/2, for 240-300 frames
(time to come back from a stretched reach, docs/hardening.md), else another away period
follows; after a home period, away.

Checked (the bounds) and reported per model:
  - finite: phase, pose (and LSTM state) stay finite on every frame;
  - reach: every joint of the model's pose within the skeleton's reach of the root joint (its
    longest bone chain from the root) plus MARGIN, and the root within ROOT_DRIFT of the
    root-space origin horizontally (the bounds of tests/soak.test.ts, for its reason: the
    decoded positions do not keep bone lengths, so the bound catches a model that drifts off
    or explodes). Reported too, not bound: how far any joint got beyond its own chain length
    from the root (a limb the drawn skeleton cannot stretch to);
  - home: at the last frame of every home period, each drawn hand's distance (the pose the
    page draws, eval.DrawnPose) from its home position, p50 / p95 / max, and where the worst
    one was (frame, character, hand: the seeded loop replays it); the max is bound by
    HOME_TOLERANCE;
  - reach to reachable targets (a sanity number, not a bound): the share the drawn hand came
    within the rig's contact radius of, and the median closest approach.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from onerig.data.features import N_COST, N_TARGETS, costs_from_pose, input_layout, joint_positions
from onerig.data.reaching import clamp_to_reach, target_rotation
from onerig.errors import OneRigError
from onerig.eval import DrawnPose
from onerig.eval.aim import AimIntegral
from onerig.kinematics import matrix_to_6d
from onerig.rigs import Rig, parse_rig

MARGIN = 0.75  # m a joint may be beyond the skeleton's reach from the root (tests/soak.test.ts's SLACK)
ROOT_DRIFT = 0.5  # m, the root's largest horizontal distance from the root-space origin
# m, the drawn hands' largest distance from home at the end of a home period: 1.5 contact radii
# (0.1 m on every rig), between the models that come back and those that stay (docs/hardening.md)
HOME_TOLERANCE = 0.15
AWAY = (90, 150)  # frames an away period lasts (uniform, both ends included; the page's autoplay: 96-144)
HOME_PERIOD = (240, 300)  # frames a home period lasts: time to come back from anywhere (docs/hardening.md)
FAR_SHARE = 0.3  # of the away targets, the share out of reach
FAR_RADII = (2.0, 4.0)  # out-of-reach targets: this many times the largest radius from the axis
ONE_HAND_SHARE = 0.25  # of the away periods, the share that moves one hand only
HOME_AFTER_AWAY = 0.5  # probability that the targets go home after an away period
CHUNK = 250  # frames checked at a time (the drawn pose is computed batched over them)
HOME, NEAR, FAR = 0, 1, 2  # a hand's target in a period: home, reachable, out of reach


class SoakError(OneRigError):
    """The manifest or a model file cannot be soaked."""


def read_manifest(models: str | Path) -> dict:
    """The manifest of a models folder, validated against its schema (export.validate_manifest)."""
    from onerig.export import validate_manifest
    path = Path(models) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise SoakError(f"{path}: missing (run `python -m onerig export`)") from None
    except ValueError as e:
        raise SoakError(f"{path}: not JSON ({e})") from None
    validate_manifest(manifest, str(path))
    return manifest


def chain_lengths(rig: Rig) -> np.ndarray:
    """[J] the length of the bone chain from the root joint to each joint (m): the furthest the
    rig's skeleton can put the joint from the root, in any pose."""
    out = np.zeros(rig.num_joints)
    for j, p in enumerate(rig.parents):  # parents first
        if p >= 0:
            out[j] = out[p] + np.linalg.norm(rig.offsets[j])
    return out


def session(path: Path):
    """A single-threaded onnxruntime session of one step graph (the soak keeps one core)."""
    import onnxruntime as ort
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    try:
        return ort.InferenceSession(path.read_bytes(), opts, providers=["CPUExecutionProvider"])
    except FileNotFoundError:
        raise SoakError(f"{path}: missing (listed in the manifest)") from None
    except Exception as e:  # onnxruntime raises its own types for a file that is not a graph
        raise SoakError(f"{path}: not a loadable ONNX graph ({str(e).splitlines()[0][:200]})") from None


class Schedule:
    """The targets of B characters (see the module docstring): their control rows' target
    blocks, what each hand's target is (HOME, NEAR, FAR) and the id of the hand's current
    target, and the frame each character's period ends."""

    def __init__(self, entry: dict, batch: int, seed: int):
        self.rng = np.random.default_rng(seed)
        self.reach, home = entry["reach"], entry["home"]
        self.home = np.asarray(home["targets"], np.float32)  # [N_TARGETS] the data's order
        self.hand_pos = torch.tensor(home["hand_pos"], dtype=torch.float64)  # [2, 3]
        self.hand_rot = torch.tensor(home["hand_rot"], dtype=torch.float64).view(2, 3, 3)
        self.shoulder = torch.tensor(home["shoulder"], dtype=torch.float64)
        self.targets = np.tile(self.home, (batch, 1))  # [B, N_TARGETS] as set: drawn and measured
        self.model_targets = self.targets.copy()  # [B, N_TARGETS] as the model is given them (clamp_to_reach)
        self.kind = np.zeros((batch, 2), np.int64)
        self.ids = np.zeros((batch, 2), np.int64)
        self.next_id = 0
        self.ends = np.zeros(batch, np.int64)  # a period ends before this frame
        self.away = np.zeros(batch, bool)  # a character's last period was away

    def max_ids(self, frames: int) -> int:
        return len(self.ends) * 2 * (frames // AWAY[0] + 2)

    def due(self, frame: int) -> np.ndarray:
        return np.nonzero(self.ends == frame)[0]

    def switch(self, b: int, frame: int) -> None:
        """Character b's next period, starting at `frame`."""
        rng = self.rng
        go_home = self.away[b] and rng.uniform() < HOME_AFTER_AWAY
        self.targets[b] = self.model_targets[b] = self.home
        self.kind[b] = HOME
        if not go_home:
            kinds = [FAR if rng.uniform() < FAR_SHARE else NEAR for _ in range(2)]
            points = [self._point(k) for k in kinds]
            order = [0, 1] if points[0][0] >= points[1][0] else [1, 0]  # the left hand takes the larger x
            hands = [0, 1] if rng.uniform() >= ONE_HAND_SHARE else [int(rng.integers(2))]
            for h in hands:
                self._set(b, h, points[order[h]])
                self.kind[b, h] = kinds[order[h]]
        self.away[b] = not go_home
        self.ids[b] = self.next_id, self.next_id + 1
        self.next_id += 2
        lo, hi = HOME_PERIOD if go_home else AWAY
        self.ends[b] = frame + int(rng.integers(lo, hi + 1))

    def _point(self, kind: int) -> np.ndarray:
        """A target, root space: a point of the reach volume (NEAR) or out of it (FAR)."""
        r, rng = self.reach, self.rng
        lo, hi = min(r["radii"]), max(r["radii"])
        (y0, y1), c = r["height"], r["centre"]
        if kind == NEAR:  # web/core/autoplay.ts offgridPoint
            phi, rad = (rng.uniform() - 0.5) * math.pi, lo + rng.uniform() * (hi - lo)
            y = y0 + rng.uniform() * (y1 - y0)
        else:
            phi, rad = rng.uniform(0, 2 * math.pi), hi * rng.uniform(*FAR_RADII)
            y = rng.uniform(y0 - (y1 - y0) / 2, y1 + (y1 - y0) / 2)
        return np.array([c[0] + rad * math.sin(phi), y, c[2] + rad * math.cos(phi)])

    def _set(self, b: int, h: int, p: np.ndarray) -> None:
        """Hand h's target of character b at p, its orientation by the data's rule; the model's
        within reach, as the page's Rollout.setHandTarget gives it."""
        lay = input_layout(0)["control"]  # the target blocks are per key joint: J plays no part
        tp, tr = lay["target_pos"][0], lay["target_rot"][0]
        for row, q in ((self.targets, p), (self.model_targets, clamp_to_reach(p, self.reach))):
            rot = target_rotation(torch.tensor(q), self.shoulder[h], self.hand_pos[h], self.hand_rot[h])
            row[b, tp + 3 * h:tp + 3 * h + 3] = q
            row[b, tr + 6 * h:tr + 6 * h + 6] = matrix_to_6d(rot).numpy()


class Tally:
    """What the checks have seen of one model so far."""

    def __init__(self, rig: Rig, contact_radius: float, max_ids: int):
        self.rig, self.radius = rig, contact_radius
        self.chain = chain_lengths(rig)
        self.bound = float(self.chain.max()) + MARGIN  # m: the skeleton's reach from the root, plus the margin
        self.drawn = DrawnPose(rig)
        self.hands = [rig.role("left_hand"), rig.role("right_hand")]
        self.beyond = -math.inf  # m, the largest (distance from the root - chain length) of any joint
        self.furthest = 0.0  # m, the largest distance of any joint from the root
        self.root = 0.0  # m, the root's largest horizontal distance from the origin
        self.home_errors: list[np.ndarray] = []
        self.worst_home: dict | None = None  # the home return furthest from home: where to replay it
        self.closest = np.full(max_ids, np.inf)  # per hand target id: the drawn hand's closest approach
        self.kind = np.full(max_ids, -1)
        self.first_nonfinite: int | None = None

    def check(self, f0: int, pose: np.ndarray, finite: np.ndarray, targets: np.ndarray, kind: np.ndarray,
              ids: np.ndarray, home_end: np.ndarray) -> None:
        """Frames f0.. of the loop: pose [C, B, 12J] after each step, finite [C] (every output
        finite), the targets [C, B, N_TARGETS] and hand kinds and ids [C, B, 2] that step saw,
        home_end [C, B] (the step ended a home period)."""
        if not finite.all():
            self.first_nonfinite = f0 + int(np.argmin(finite))
            return
        j = self.rig.num_joints
        pos = joint_positions(pose, j)
        d = np.linalg.norm(pos - pos[..., :1, :], axis=-1)
        self.beyond = max(self.beyond, float((d - self.chain).max()))
        self.furthest = max(self.furthest, float(d.max()))
        self.root = max(self.root, float(np.hypot(pos[..., 0, 0], pos[..., 0, 2]).max()))
        # the drawn pose where it is scored: frames with a reachable target up, and home ends
        rows = (kind == NEAR).any(-1) | home_end
        if not rows.any():
            return
        hands = joint_positions(self.drawn(pose[rows]), j)[:, self.hands]  # [R, 2, 3]
        tp = input_layout(j)["control"]["target_pos"][0]
        goal = targets[rows][:, tp:tp + 6].reshape(-1, 2, 3)
        dist = np.linalg.norm(hands - goal, axis=-1)  # [R, 2]
        near = kind[rows] == NEAR
        np.minimum.at(self.closest, ids[rows][near], dist[near])
        self.kind[ids[rows][near]] = NEAR
        far = (kind == FAR)
        self.kind[ids[far]] = FAR
        home = home_end[rows]
        d = dist[home]  # [H, 2] home ends: the targets are home
        self.home_errors.append(d.ravel())
        if d.size:
            i, h = np.unravel_index(int(np.argmax(d)), d.shape)
            if self.worst_home is None or d[i, h] > self.worst_home["m"]:
                c, b = (a[home][i] for a in np.nonzero(rows))
                self.worst_home = {"m": float(d[i, h]), "frame": f0 + int(c), "character": int(b),
                                   "hand": ("left", "right")[h]}

    def summary(self) -> dict:
        home = np.concatenate(self.home_errors) if self.home_errors else np.zeros(0)
        near = self.kind == NEAR
        closest = self.closest[near]
        out = {
            "finite": self.first_nonfinite is None, "first_nonfinite_frame": self.first_nonfinite,
            "furthest_joint_m": self.furthest, "furthest_bound_m": self.bound, "beyond_chain_m": self.beyond,
            "root_drift_m": self.root,
            "home_returns": int(home.size),
            "home_error_m": {q: float(np.percentile(home, p)) for q, p in (("p50", 50), ("p95", 95), ("max", 100))}
            if home.size else None,
            "worst_home": self.worst_home,
            "reachable_targets": int(near.sum()), "unreachable_targets": int((self.kind == FAR).sum()),
            "touched": float((closest < self.radius).mean()) if closest.size else None,
            "closest_approach_m": float(np.median(closest)) if closest.size else None,
        }
        out["broken"] = broken(out)
        return out


def broken(res: dict) -> dict[str, str]:
    """The bounds a model's soak result breaks, {bound: what happened} ({} if none): "finite",
    "reach" (a joint too far from the root), "root" (the root drifted), "home" (a hand not back)."""
    if not res["finite"]:
        return {"finite": f"not finite from frame {res['first_nonfinite_frame']}"}
    out = {}
    if res["furthest_joint_m"] > res["furthest_bound_m"]:
        out["reach"] = f"a joint {res['furthest_joint_m']:.3f} m from the root (bound {res['furthest_bound_m']:.3f} m)"
    if res["root_drift_m"] > ROOT_DRIFT:
        out["root"] = f"the root {res['root_drift_m']:.3f} m from the origin (bound {ROOT_DRIFT} m)"
    if res["home_error_m"] and res["home_error_m"]["max"] > HOME_TOLERANCE:
        w = res.get("worst_home")  # absent in rows written before it was recorded
        at = f", the {w['hand']} hand of character {w['character']} at frame {w['frame']}" if w else ""
        out["home"] = (f"a hand {res['home_error_m']['max']:.3f} m from home after a home period "
                       f"(bound {HOME_TOLERANCE} m{at})")
    return out


def soak_model(models: Path, manifest: dict, entry: dict, frames: int, batch: int, seed: int,
               progress: bool = False, run=None) -> dict:
    """One model's soak -> its result row. run: the step, as onnxruntime's session.run(output
    names, feeds) -> outputs (default: the model's own session)."""
    from tqdm import tqdm

    rig_entry = manifest["rigs"][entry["rig"]]
    rig = parse_rig(rig_entry["rig"], f"{models / 'manifest.json'}: rig {entry['rig']}")
    j = rig.num_joints
    if entry["layout"] != input_layout(j):
        raise SoakError(f"{models / 'manifest.json'}: {entry['id']}'s layout is not the data's")
    if run is None:
        run = session(models / entry["file"]).run
    outs = [o["name"] for o in entry["outputs"]]  # next_phase, next_pose, next_cost, gating (+ h_next, c_next)
    phase = np.tile(np.asarray(rig_entry["start"]["phase"], np.float32), (batch, 1))
    pose = np.tile(np.asarray(rig_entry["start"]["pose"], np.float32), (batch, 1))
    control = np.zeros((batch, N_TARGETS + N_COST), np.float32)
    state = {}
    if entry["state"]:
        s = entry["state"]
        state = {n: np.zeros((s["layers"], batch, s["hidden"]), np.float32) for n in ("h", "c")}
    sched = Schedule(rig_entry, batch, seed)
    tally = Tally(rig, rig_entry["reach"]["contact_radius"], sched.max_ids(frames))
    key = torch.as_tensor(rig.key_joints)
    # the page's push on a stalled hand (eval.aim; the manifest's setting, absent or 0: off)
    aim = AimIntegral.of(SimpleNamespace(aim_integral=entry.get("aim_integral") or 0.0, fps=entry.get("fps", 60.0),
                                         joints=j, key=list(rig.key_joints)), rig_entry["reach"])
    buf = {"pose": np.zeros((CHUNK, batch, pose.shape[1]), np.float32), "finite": np.zeros(CHUNK, bool),
           "targets": np.zeros((CHUNK, batch, N_TARGETS), np.float32), "kind": np.zeros((CHUNK, batch, 2), np.int64),
           "ids": np.zeros((CHUNK, batch, 2), np.int64), "home_end": np.zeros((CHUNK, batch), bool)}
    t0 = time.perf_counter()
    with torch.inference_mode(), tqdm(total=frames, desc=entry["id"], unit="frame", disable=not progress,
                                mininterval=2) as bar:
        for f in range(frames):
            for b in sched.due(f):
                sched.switch(b, f)
            control[:, :N_TARGETS] = sched.model_targets
            if aim:
                control[:] = aim.targets(torch.from_numpy(control), torch.from_numpy(pose)).numpy()
            control[:, N_TARGETS:] = costs_from_pose(torch.from_numpy(pose), torch.from_numpy(control), j, key).numpy()
            out = run(outs, {"phase": phase, "pose": pose, "control": control, **state})
            phase, pose = out[0], out[1]
            if state:
                state = {"h": out[4], "c": out[5]}
            c = f % CHUNK
            buf["pose"][c], buf["targets"][c] = pose, sched.targets
            buf["kind"][c], buf["ids"][c] = sched.kind, sched.ids
            buf["finite"][c] = np.isfinite(phase).all() and np.isfinite(pose).all() and all(
                np.isfinite(v).all() for v in state.values())
            buf["home_end"][c] = (sched.ends == f + 1) & (sched.kind == HOME).all(-1)
            if c == CHUNK - 1 or f == frames - 1:
                tally.check(f - c, *(buf[k][:c + 1] for k in ("pose", "finite", "targets", "kind", "ids", "home_end")))
                bar.update(c + 1)
                if tally.first_nonfinite is not None:
                    break
    return {"id": entry["id"], "rig": entry["rig"], "frames": frames, "characters": batch,
            "character_frames": frames * batch, **tally.summary(), "seconds": round(time.perf_counter() - t0, 1)}


def soak(models: str | Path, only: list[str] | None = None, frames: int = 100_000, batch: int = 16,
         seed: int = 2021, progress: bool = False, workers: int = 1) -> list[dict]:
    """Every shipped model's soak (or those in `only`), each single-threaded: one after another,
    or with workers > 1 that many models at a time in their own processes (a line as each ends
    instead of the bars). The rows in the manifest's order either way."""
    models = Path(models)
    manifest = read_manifest(models)
    entries = [m for m in manifest["models"] if not only or m["id"] in only]
    missing = sorted(set(only or ()) - {m["id"] for m in entries})
    if missing:
        raise SoakError(f"{models / 'manifest.json'}: no model {', '.join(missing)}")
    torch.set_num_threads(1)
    if workers <= 1 or len(entries) <= 1:
        return [soak_model(models, manifest, e, frames, batch, seed, progress) for e in entries]
    import multiprocessing as mp
    import sys
    from concurrent.futures import ProcessPoolExecutor, as_completed
    rows = {}
    with ProcessPoolExecutor(min(workers, len(entries)), mp_context=mp.get_context("spawn"),
                             initializer=torch.set_num_threads, initargs=(1,)) as pool:
        jobs = {pool.submit(soak_model, models, manifest, e, frames, batch, seed): e["id"] for e in entries}
        for k, job in enumerate(as_completed(jobs), 1):
            row = rows[jobs[job]] = job.result()
            if progress:
                print(f"[{k}/{len(entries)}] {row['id']}: {row['seconds']:.0f} s, "
                      f"{'; '.join(row['broken'].values()) or 'every bound held'}", file=sys.stderr, flush=True)
    return [rows[e["id"]] for e in entries]


def soak_table(rows: list[dict]) -> str:
    """The soak results as a markdown table."""
    head = ("| model | frames x characters | finite | furthest joint from the root / bound (m) | root drift (m) | "
            "home returns | home error p50 / p95 / max (m) | bounds | joint beyond its chain (m) | "
            "reachable targets touched | closest approach (m) | far targets | s |")
    lines = [head, "|" + "---|" * head.count(" | ") + "---|"]
    for r in rows:
        h = r["home_error_m"]
        lines.append(
            f"| {r['id']} | {r['frames']:,} x {r['characters']} | {'yes' if r['finite'] else 'no'} | "
            f"{r['furthest_joint_m']:.3f} / {r['furthest_bound_m']:.3f} | {r['root_drift_m']:.3f} | "
            f"{r['home_returns']} | "
            + (f"{h['p50']:.3f} / {h['p95']:.3f} / {h['max']:.3f}" if h else "-") + " | "
            + (f"broken: {', '.join(broken(r))}" if broken(r) else "held")
            + f" | {r['beyond_chain_m']:.3f} | "
            + (f"{r['touched']:.2f} of {r['reachable_targets']}" if r["touched"] is not None else "-") + " | "
            + (f"{r['closest_approach_m']:.3f}" if r["closest_approach_m"] is not None else "-")
            + f" | {r['unreachable_targets']} | {r['seconds']:.0f} |")
    return "\n".join(lines)


def soak_cli(args) -> int:
    rows = soak(args.models, args.only, args.frames, args.characters, args.seed, progress=True,
                workers=getattr(args, "workers", 1))
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"frames": args.frames, "characters": args.characters, "seed": args.seed,
                                   "bounds": {"margin_m": MARGIN, "root_drift_m": ROOT_DRIFT,
                                              "home_tolerance_m": HOME_TOLERANCE},
                                   "models": rows}, indent=1) + "\n")
    print(soak_table(rows))
    bad = [f"{r['id']}: {'; '.join(r['broken'].values())}" for r in rows if r["broken"]]
    for line in bad:
        print(f"bound broken: {line}")
    return 1 if bad else 0
