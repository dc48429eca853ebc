"""The reaching generator (thesis 3.4.2 / 4.1): target schedules, hand paths, IK tracking.

Per clip: 300 frames at 60 fps. Both hands reach for targets spawned on a cylinder around the
root; on contact (wrist within 0.1 m) the hand stays 5 frames, the target despawns and respawns
at the hand's rest position to guide it home; 1, 2 or 3 repetitions per clip. The 960 default
clips are the thesis's 24 settings (repetitions 1/2/3 x random rotation off/on x radius
0.7/0.35 x spawn mode adjacent/opposite) x 40 spawn choices (every spawn point for one
repetition, random points for more).

Hands follow minimum-jerk (quintic) paths from their current desired position and velocity to
the target, so speed profiles are bell-shaped and durations grow with distance; the IK tracks
the path each frame, warm-started from the last frame, within joint limits and speed and
acceleration limits. A static solve per repetition gives a key pose in which both hands touch
their targets; the posture prior's preferred pose blends toward it with the path's progress,
so the body bows and twists with the reach (and the solve defines which targets are
reachable at all).

Scaling: the thesis's cylinder (height 0.7 m, radii 0.35/0.7 m) is for a human whose hips are
REFERENCE_HIPS_HEIGHT above the ground; for another rig every length of the cylinder is scaled
by hips height / REFERENCE_HIPS_HEIGHT and the cylinder is centred on the hips.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from onerig.data.ik import IKConfig, ReachIK
from onerig.kinematics import matrix_to_axis_angle, root_frame, rotation_between, rotvec_to_matrix, to_root_space
from onerig.rigs import Rig

REFERENCE_HIPS_HEIGHT = 1.0  # m
SETTINGS = [(reps, rot, radius, mode)
            for reps in (1, 2, 3) for rot in (False, True) for radius in (0.7, 0.35) for mode in ("adjacent", "opposite")]
SPAWNS = ("grid", "offgrid", "mixed")
# hand state machine
WAIT, REACH, HOLD, RETURN, HOME, DONE = range(6)


@dataclass
class ReachConfig:
    clips: int = 960
    frames: int = 300
    fps: float = 60.0
    seed: int = 2021
    cylinder_height: float = 0.7
    radii: tuple = (0.7, 0.35)
    levels: int = 5
    points_per_level: int = 8
    contact_radius: float = 0.1
    # where targets spawn: "grid", the thesis's cylinder points (levels x points_per_level on two
    # radii); "offgrid", held-out targets anywhere a user might click: random points of the
    # reach volume (between and on both radii, heights of the cylinder, front +-90 degrees) and,
    # with probability near_body, points 0.25-0.4 (scaled) metres from the resting hand; "mixed",
    # training data for targets anywhere: each clip's targets off the grid with probability
    # mixed_offgrid (a draw of its own per clip), else the thesis's clip settings
    spawn: str = "grid"
    near_body: float = 0.3
    mixed_offgrid: float = 0.5
    hold_frames: int = 5
    # a reached target's hold, per target, uniform in [hold_frames, hold_frames_max] frames when
    # larger (0: hold_frames, the thesis). The page and the soak hold a target 90-150 frames;
    # with the thesis's 5, a long hold at the volume's edge and the return after it are states
    # the model never trained on (docs/hardening.md, "Why a hand does not come home")
    hold_frames_max: int = 0
    start_delay_frames: int = 15  # each hand starts after a random 0..N frame delay
    reach_time: tuple = (0.40, 0.60)  # T = a + b * distance / scale (s), Fitts-like
    reach_time_max: float = 1.3
    give_up_after: float = 1.8  # s past the path's end without contact: count as missed
    random_rotation_deg: float = 50.0  # random target rotations: uniform axis, angle <= this
    reachability_iterations: int = 60
    prior_relaxed: float = 0.3  # posture prior scale for a late hand (guided to the key pose)
    static_prior: float = 0.1  # posture prior scale of the static reachability solve
    relax_time: float = 0.3  # s after the path's end to relax fully
    ik: IKConfig = field(default_factory=IKConfig)

    @classmethod
    def hold_max_problem(cls, frames: int) -> str | None:
        """What is wrong with a --hold-max of `frames` (None: fine; 0 is the thesis's holds)."""
        if frames and frames < cls.hold_frames:
            return f"must be 0 (the thesis's holds) or at least {cls.hold_frames} frames (got {frames})"
        return None

    @property
    def long_holds(self) -> bool:
        """Whether reached targets are held a drawn number of frames (hold_frames_max)."""
        return self.hold_frames_max > self.hold_frames

    @classmethod
    def from_json(cls, d: dict) -> "ReachConfig":
        """The config a dataset's schema stores (its "generator" entry)."""
        return cls(**{**d, "ik": IKConfig(**d["ik"])})


@dataclass
class ClipSpec:
    reps: int
    random_rotation: bool
    radius: float
    mode: str
    points: list  # per repetition: (left point index, right point index), index = level*8 + k


def clip_specs(cfg: ReachConfig) -> list[ClipSpec]:
    """Deterministic clip settings. Clip c uses setting c % 24 and spawn choice (c // 24) % 40,
    so any prefix of clips covers all settings evenly."""
    rng = np.random.default_rng(cfg.seed)
    n_pts = cfg.levels * cfg.points_per_level
    specs = []
    for c in range(cfg.clips):
        reps, rot, radius, mode = SETTINGS[c % len(SETTINGS)]
        choice = (c // len(SETTINGS)) % n_pts
        shift = 1 if mode == "adjacent" else cfg.points_per_level // 2
        firsts = [choice] if reps == 1 else list(rng.integers(0, n_pts, reps))
        pts = []
        for p in firsts:
            level, k = divmod(int(p), cfg.points_per_level)
            other = level * cfg.points_per_level + (k + shift) % cfg.points_per_level
            pts.append((int(p), other))
        specs.append(ClipSpec(reps, rot, radius, mode, pts))
    return specs


def spawn_point(cfg: ReachConfig, index: int, radius: float, centre: np.ndarray, scale: float) -> np.ndarray:
    level, k = divmod(index, cfg.points_per_level)
    phi = 2 * math.pi * k / cfg.points_per_level  # from +Z (forward) toward +X (left)
    y = centre[1] + scale * cfg.cylinder_height * (level / (cfg.levels - 1) - 0.5)
    r = scale * radius
    return np.array([centre[0] + r * math.sin(phi), y, centre[2] + r * math.cos(phi)])


def clamp_to_reach(p, reach: dict) -> np.ndarray:
    """A hand target p [..., 3] (root space, m) as the runtime gives it to the model (clampToReach in
    web/core/autoplay.ts): moved into the volume the page's autoplay and off-grid targets come
    from, the front half (+Z) of the cylinder about the hips of radius max(radii) between the
    two heights (reach: a manifest rig's "reach"). A point inside comes back unchanged. One
    behind the hips' frontal plane is turned about the axis to the nearer side (+X, the left,
    when straight behind), one beyond the radius pulled in along its horizontal
    direction, one above or below brought to the top or bottom. A model given targets far
    beyond any it was trained on, or behind it, wanders off and may not bring its hands home
    (docs/hardening.md, "Soak"); given the point within reach, its hand reaches toward the
    target as far as the volume goes. The target the page draws and measures contacts against
    stays the one set. "Inside" is to 1 nm, so that a point computed on the rim or the plane
    (a spawn point, an off-grid one) is not moved by its rounding."""
    c, r_max = reach["centre"], max(reach["radii"])
    y0, y1 = reach["height"]
    p = np.asarray(p, dtype=np.float64)  # [..., 3]: any number of points at once
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    dx, dz = x - c[0], z - c[2]
    d = np.hypot(dx, dz)
    behind = dz < -1e-9
    out = behind | (d > r_max + 1e-9)  # (inside, to 1 nm: x and z are returned as they came)
    dx = np.where(behind, np.where(dx >= 0, d, -d), dx)  # behind: the same distance from the axis, to the side
    dz = np.where(behind, 0.0, dz)
    s = np.where(d > r_max, r_max / np.maximum(d, 1e-300), 1.0)
    return np.stack([np.where(out, c[0] + dx * s, x), np.clip(y, y0, y1), np.where(out, c[2] + dz * s, z)], -1)


def target_rotation(target: torch.Tensor, shoulder: torch.Tensor, home: torch.Tensor,
                    home_rot: torch.Tensor) -> torch.Tensor:
    """A target's orientation: the home hand rotation turned by the minimal rotation taking the
    rest arm direction (home hand - shoulder) onto shoulder -> target, i.e. the hand as if the
    arm pointed straight at the target with a neutral wrist. [..., 3] x3, [..., 3, 3] -> [..., 3, 3]."""
    return rotation_between((home - shoulder).expand_as(target), target - shoulder) @ home_rot


def random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = math.radians(max_deg) * rng.uniform(0, 1)
    return axis * ang


def rig_scale(rig: Rig) -> float:
    return float(rig.rest_positions()[rig.role("hips"), 1]) / REFERENCE_HIPS_HEIGHT


def min_jerk(tau: torch.Tensor) -> torch.Tensor:
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


def reach_seconds(cfg: ReachConfig, dist: torch.Tensor, scale: float) -> torch.Tensor:
    """Duration of a hand path to a goal `dist` away (Fitts-like, capped)."""
    return (cfg.reach_time[0] + cfg.reach_time[1] * dist / scale).clamp(max=cfg.reach_time_max)


class HandPaths:
    """Each hand's current path, n clips x 2 hands: a min-jerk curve from a start position and
    velocity to a goal, over a start frame and a duration (frames), and a rotation slerped from
    a start to a goal rotation with the same weight."""

    def __init__(self, home_pos: torch.Tensor, home_rot: torch.Tensor):
        n = home_pos.shape[0]
        self.p0, self.v0, self.p1 = home_pos.clone(), torch.zeros(n, 2, 3, dtype=torch.float64), home_pos.clone()
        self.f0, self.dur = torch.zeros((n, 2)), torch.ones((n, 2))
        self.r0, self.r1 = home_rot.clone(), home_rot.clone()

    def start(self, mask: torch.Tensor, frame: int, pos, vel, rot, goal_pos, goal_rot, frames: torch.Tensor) -> None:
        """New paths for the hands in mask [n, 2]: from (pos, vel, rot) to (goal_pos, goal_rot)
        over `frames`, starting at `frame`."""
        m3 = mask[..., None]
        self.p0 = torch.where(m3, pos, self.p0)
        self.v0 = torch.where(m3, vel, self.v0)
        self.p1 = torch.where(m3, goal_pos, self.p1)
        self.f0 = torch.where(mask, torch.full_like(self.f0, frame), self.f0)
        self.dur = torch.where(mask, frames, self.dur)
        self.r0 = torch.where(m3[..., None], rot, self.r0)
        self.r1 = torch.where(m3[..., None], goal_rot, self.r1)

    def at(self, t: int, fps: float):
        """-> (hand positions [n, 2, 3], rotations [n, 2, 3, 3], min-jerk weights [n, 2]) at frame t."""
        tau = ((t - self.f0) / self.dur).clamp(0, 1)
        s = min_jerk(tau)
        hp = self.p0 + (self.p1 - self.p0) * s[..., None]
        # velocity carried into the path: + v0 * T * (tau - 6 tau^3 + 8 tau^4 - 3 tau^5)
        hp = hp + self.v0 * (self.dur / fps)[..., None] * (tau - 6 * tau ** 3 + 8 * tau ** 4 - 3 * tau ** 5)[..., None]
        rel = matrix_to_axis_angle(self.r0.transpose(-1, -2) @ self.r1)
        return hp, self.r0 @ rotvec_to_matrix(rel * s[..., None]), s

    def ended(self, t: int) -> torch.Tensor:
        """[n, 2]: the path's time is over at frame t."""
        return t > self.f0 + self.dur


class TargetSchedule:
    """Each hand's target over time, the rule of thesis 4.1.1, for n clips x 2 hands.

    After its start delay a hand's first target spawns; once the hand is within contact_radius
    it holds for hold_frames, the target despawns and respawns at home; home for hold_frames,
    the next repetition's target spawns. A target not touched within its path time plus
    give_up_after is given up (a miss), and so is a return home that takes as long. The
    generator runs it on the IK's hands and the reactive closed loop (onerig.eval) on a model's
    hands, so targets follow one rule in the data and in evaluation.

    delay [n, 2] frame of the first spawn; reps [n, 2] targets per hand; targets [n, 2, R, D]
    and home [n, 2, D]: per target a vector whose first 3 values are its position (the rest,
    e.g. a rotation, rides along). Records spawn_frame and contact_frame [n, 2, R] (-1: never).
    """

    def __init__(self, cfg: ReachConfig, scale: float, delay: torch.Tensor, reps: torch.Tensor,
                 targets: torch.Tensor, home: torch.Tensor, holds: torch.Tensor | None = None):
        self.cfg, self.scale = cfg, scale
        # [n, 2, R] frames each reached target is held (None: cfg.hold_frames for every one)
        self.holds = holds
        self.delay, self.reps, self.targets, self.home = delay, reps, targets, home
        n, _, r = targets.shape[:3]
        self.state = torch.full((n, 2), WAIT)
        self.rep = torch.zeros((n, 2), dtype=torch.long)
        self.counter = torch.zeros((n, 2), dtype=torch.long)
        self.deadline = torch.full((n, 2), 1e9)
        self.current = home.clone()  # [n, 2, D] each hand's target now
        self.spawn_frame = torch.full((n, 2, r), -1, dtype=torch.long)
        self.contact_frame = torch.full((n, 2, r), -1, dtype=torch.long)
        self._b = torch.arange(n)[:, None].expand(n, 2)
        self._h = torch.arange(2)[None, :].expand(n, 2)

    def _deadline(self, mask, goal, hand, t):
        secs = reach_seconds(self.cfg, (goal[..., :3] - hand).norm(dim=-1), self.scale)
        self.deadline = torch.where(mask, t + (secs + self.cfg.give_up_after) * self.cfg.fps, self.deadline)

    def begin_frame(self, t: int, hand: torch.Tensor):
        """Events at the start of frame t, decided on the state after frame t - 1; hand [n, 2, 3]
        is where the hands were then. Returns (spawn, despawn) masks [n, 2] and the repetition
        index each spawn used [n, 2]."""
        hold = self.cfg.hold_frames
        state, rep, counter = self.state, self.rep, self.counter
        r_i = rep.clamp(max=self.targets.shape[2] - 1)
        spawn = (state == WAIT) & (t >= self.delay)
        spawn |= (state == HOME) & (counter >= hold) & (rep < self.reps)
        if spawn.any():
            goal = self.targets[self._b, self._h, r_i]
            self.current = torch.where(spawn[..., None], goal, self.current)
            self._deadline(spawn, goal, hand, t)
            self.spawn_frame[self._b[spawn], self._h[spawn], r_i[spawn]] = t
            state = torch.where(spawn, REACH, state)
        state = torch.where((state == HOME) & (counter >= hold) & (rep >= self.reps), DONE, state)
        held = hold if self.holds is None else self.holds[self._b, self._h, r_i]
        despawn = ((state == HOLD) & (counter >= held)) | ((state == REACH) & (t > self.deadline))
        if despawn.any():
            self.current = torch.where(despawn[..., None], self.home, self.current)
            self._deadline(despawn, self.home, hand, t)
            rep = rep + despawn.long()
            state = torch.where(despawn, RETURN, state)
        stuck = (state == RETURN) & (t > self.deadline)  # could not get home: rest there anyway
        self.state, self.rep = torch.where(stuck, HOME, state), rep
        self.counter = torch.where(stuck, 0, counter)
        return spawn, despawn, r_i

    def end_frame(self, t: int, hand: torch.Tensor) -> torch.Tensor:
        """Contacts of this frame's hands [n, 2, 3] with their targets -> contact mask [n, 2]."""
        contact = (hand - self.current[..., :3]).norm(dim=-1) < self.cfg.contact_radius
        new_hold = (self.state == REACH) & contact
        if new_hold.any():
            r_i = self.rep.clamp(max=self.targets.shape[2] - 1)
            self.contact_frame[self._b[new_hold], self._h[new_hold], r_i[new_hold]] = t
        arrive = (self.state == RETURN) & contact
        self.state = torch.where(new_hold, HOLD, torch.where(arrive, HOME, self.state))
        self.counter = torch.where(new_hold | arrive, 0, self.counter + 1)
        return contact


@dataclass
class Clips:
    """Generator output for one rig (world space; the root is fixed at the origin)."""
    q: np.ndarray  # [N, T, D] DOF values (the raw joint rotations)
    target_pos: np.ndarray  # [N, T, 2, 3] current hand targets (spawned or home)
    target_rot: np.ndarray  # [N, T, 2, 3, 3]
    hand_contact: np.ndarray  # [N, T, 2] bool: wrist within contact radius of its target
    events: np.ndarray  # [E, 7] int: clip, hand, rep, spawn frame, contact frame (-1), reachable, point
    specs: list


class ReachingGenerator:
    def __init__(self, rig: Rig, cfg: ReachConfig):
        if cfg.spawn not in SPAWNS:
            raise ValueError(f"unknown spawn {cfg.spawn!r}; known: {', '.join(SPAWNS)}")
        self.rig, self.cfg = rig, cfg
        self.ik = ReachIK(rig, cfg.ik)
        self.kin = self.ik.kin
        self.scale = rig_scale(rig)
        rest_pos = rig.rest_positions()
        self.centre = rest_pos[rig.role("hips")]
        # home: the hands in the preferred pose, where clips start and targets respawn
        pref_pos, pref_rot = self.kin(self.ik.q_pref)
        self.pref_pos = pref_pos.numpy()
        self.home = pref_pos[self.ik.hands]  # [2, 3]
        self.home_rot = pref_rot[self.ik.hands]  # [2, 3, 3]
        # gaze when no target is out: ahead and a little down
        self.idle_look = torch.tensor(self.centre + self.scale * np.array([0.0, 0.3, 1.5]))

    def reach_volume(self) -> dict:
        """The volume targets come from, in root space (the model's and the page's frame: the
        generator works in world space with the root fixed, its frame that of the rest hips):
        the cylinder about the hips (centre, radii, heights), its spawn grid, the contact radius
        and reach timing. A manifest rig's "reach"; clamp_to_reach reads it."""
        cfg, rig = self.cfg, self.rig
        rest = torch.tensor(rig.rest_positions())
        rp, rr = root_frame(rest[rig.role("left_thigh")], rest[rig.role("right_thigh")])
        centre, _ = to_root_space(torch.tensor(self.centre)[None], None, rp, rr)
        half = self.scale * cfg.cylinder_height / 2
        return {"centre": centre[0].tolist(), "radii": [self.scale * r for r in cfg.radii],
                "height": [float(centre[0, 1] - half), float(centre[0, 1] + half)],
                "levels": cfg.levels, "points_per_level": cfg.points_per_level,
                "contact_radius": cfg.contact_radius, "reach_time": list(cfg.reach_time)}

    def _targets(self, specs: list[ClipSpec]):
        """Spawned targets per clip, repetition and hand: positions [N, R, 2, 3], rotations."""
        cfg = self.cfg
        rng = np.random.default_rng(cfg.seed + 1)
        n, rmax = len(specs), max(s.reps for s in specs)
        pos = np.zeros((n, rmax, 2, 3))
        rot = np.tile(np.eye(3), (n, rmax, 2, 1, 1))
        point = np.zeros((n, rmax, 2), dtype=np.int64)
        # which clips are off the grid: all ("offgrid"), none ("grid"), or a share ("mixed"),
        # drawn from a generator of their own so that the grid clips' points stay the thesis's
        off = np.full(n, cfg.spawn == "offgrid")
        if cfg.spawn == "mixed":
            off = np.random.default_rng(cfg.seed + 2).uniform(size=n) < cfg.mixed_offgrid
        for c, s in enumerate(specs):
            for r, (a, b) in enumerate(s.points):
                if off[c]:  # index -1: not a grid point
                    (pa, a), (pb, b) = (self._offgrid_point(rng, 0), -1), (self._offgrid_point(rng, 1), -1)
                else:
                    pa = spawn_point(cfg, a, s.radius, self.centre, self.scale)
                    pb = spawn_point(cfg, b, s.radius, self.centre, self.scale)
                # the point further to the character's left (+X) goes to the left hand
                (pl, il), (pr, ir) = ((pa, a), (pb, b)) if pa[0] >= pb[0] else ((pb, b), (pa, a))
                pos[c, r] = pl, pr
                point[c, r] = il, ir
                if s.random_rotation:
                    for h in range(2):
                        rot[c, r, h] = rotvec_to_matrix(
                            torch.tensor(random_rotation(rng, cfg.random_rotation_deg))).numpy()
        # Orientation: the hand as if the arm pointed straight at the target with a neutral
        # wrist (the minimal rotation of the rest arm direction onto shoulder -> target), then,
        # for random-rotation clips, a random rotation of up to random_rotation_deg on top.
        home = self.pref_pos
        sh = home[[self.rig.role("left_upper_arm"), self.rig.role("right_upper_arm")]]
        natural = target_rotation(torch.tensor(pos), torch.tensor(sh), torch.tensor(home[self.ik.hands]), self.home_rot)
        rot = (natural @ torch.tensor(rot)).numpy()
        return pos, rot, point

    def _offgrid_point(self, rng: np.random.Generator, hand: int) -> np.ndarray:
        """A held-out target off the thesis's grid (ReachConfig.spawn "offgrid"), world space."""
        cfg = self.cfg
        if rng.uniform() < cfg.near_body:  # near the resting hand, in front of the body's plane
            d = rng.normal(size=3)
            d[2] = abs(d[2])
            d /= np.linalg.norm(d)
            return self.home[hand].numpy() + self.scale * rng.uniform(0.25, 0.4) * d
        phi = math.radians(rng.uniform(-90.0, 90.0))  # from +Z (forward) toward +X (left)
        r = self.scale * rng.uniform(min(cfg.radii), max(cfg.radii))
        y = self.centre[1] + self.scale * cfg.cylinder_height * rng.uniform(-0.5, 0.5)
        return np.array([self.centre[0] + r * math.sin(phi), y, self.centre[2] + r * math.cos(phi)])

    def reachable(self, pos: np.ndarray, rot: np.ndarray):
        """Static check: can both hands reach these targets at once, given unlimited time?

        pos [M, 2, 3], rot [M, 2, 3, 3] -> [M, 2] bool, and the solved poses [M, D]. Solved
        from the preferred pose with many iterations, no speed limit and no path: the best the
        rig can do, used as the denominator of the reach-success metric, and as the pose a hand
        that is late is guided toward (an animator's key pose).
        """
        m = len(pos)
        q = self.ik.q_pref.expand(m, -1).clone()
        p, r = torch.tensor(pos), torch.tensor(rot)
        look = p.mean(1)
        for _ in range(self.cfg.reachability_iterations // self.cfg.ik.iterations):
            q = self.ik.solve(q, q, p, r, look, self.cfg.fps, speed_limit=False,
                              prior_scale=self.cfg.static_prior)
        wp, _ = self.kin(q)
        d = (wp[:, self.ik.hands] - p).norm(dim=-1)
        return (d < self.cfg.contact_radius).numpy(), q

    def _posture(self, state: torch.Tensor, s: torch.Tensor, key: torch.Tensor) -> torch.Tensor:
        """The posture prior's preferred pose [n, D]: it follows each hand's key pose (key
        [n, 2, D], the static solution of its repetition) with the hand path's own min-jerk
        weight s [n, 2]: toward the key while reaching, back while returning, so the body bows
        and twists with the reach as keyframed animation would. Arm DOFs follow their hand;
        shared DOFs (spine, hip hinge, neck) follow the hands weighted by their progress."""
        w = torch.where((state == REACH) | (state == HOLD), s, torch.where(state == RETURN, 1 - s, 0.0))
        dk = (key - self.ik.q_pref) * w[..., None]  # [n, 2, D]
        shared = (dk * w[..., None]).sum(1) / w.sum(1, keepdim=True).clamp_min(1e-9)
        pref = self.ik.q_pref + shared
        for h, mask in enumerate(self.ik.arm_dofs):
            pref[:, mask] = self.ik.q_pref[mask] + dk[:, h, mask]
        return pref

    def generate(self, progress=None) -> Clips:
        cfg, kin = self.cfg, self.kin
        specs = clip_specs(cfg)
        n, t_len, fps = len(specs), cfg.frames, cfg.fps
        tgt_pos, tgt_rot, point = self._targets(specs)
        reps = torch.tensor([s.reps for s in specs])
        rng = np.random.default_rng(cfg.seed + 2)
        delay = torch.tensor(rng.integers(0, cfg.start_delay_frames + 1, (n, 2)))
        home_rot = self.home_rot.expand(n, 2, 3, 3)
        home_pos = self.home.expand(n, 2, 3)
        b_idx = torch.arange(n)[:, None].expand(n, 2)
        # the schedule's targets: position | rotation matrix, [n, 2, R, 12]
        goals = torch.cat([torch.tensor(tgt_pos), torch.tensor(tgt_rot).flatten(-2)], -1).transpose(1, 2)
        holds = None
        if cfg.long_holds:  # drawn after the delays: a thesis dataset is unchanged
            holds = torch.tensor(rng.integers(cfg.hold_frames, cfg.hold_frames_max + 1, goals.shape[:3]))
        sched = TargetSchedule(cfg, self.scale, delay, reps[:, None].expand(n, 2), goals,
                               torch.cat([home_pos, home_rot.flatten(-2)], -1), holds)

        # static solutions for every repetition (both hands' targets together), up front
        valid = np.arange(tgt_pos.shape[1])[None, :] < np.array([s.reps for s in specs])[:, None]  # [n, R]
        ok_v, q_v = self.reachable(tgt_pos[valid], tgt_rot[valid])
        ok = np.zeros(valid.shape + (2,), dtype=bool)
        ok[valid] = ok_v
        q_star = self.ik.q_pref.expand(valid.shape + (kin.rig.num_dof,)).clone()
        q_star[torch.from_numpy(valid)] = q_v
        q = self.ik.q_pref.expand(n, -1).clone()
        q_last = q.clone()
        guide = torch.zeros((n, 1), dtype=torch.float64)
        key = self.ik.q_pref.expand(n, 2, -1).clone()  # per hand: the key pose it moves toward
        paths = HandPaths(home_pos, home_rot)

        out_q = np.zeros((n, t_len, kin.rig.num_dof), dtype=np.float64)
        out_tp = np.zeros((n, t_len, 2, 3))
        out_tr = np.zeros((n, t_len, 2, 3, 3))
        out_c = np.zeros((n, t_len, 2), dtype=bool)
        hand_now = home_pos.clone()

        # the desired wrist pose of the last frame: new paths start from it (position, velocity,
        # rotation), so the IK objective stays continuous and the pose never jumps
        des_pos, des_prev, des_rot = home_pos.clone(), home_pos.clone(), home_rot.clone()

        for t in range(t_len):
            # ---- events decided on the state at the start of this frame ----------------
            spawn, despawn, r_i = sched.begin_frame(t, hand_now)
            if spawn.any():
                key = torch.where(spawn[..., None], q_star[b_idx, r_i], key)
            if (spawn | despawn).any():  # new paths toward the new targets (spawned or home)
                goal_pos, goal_rot = sched.current[..., :3], sched.current[..., 3:].unflatten(-1, (3, 3))
                secs = reach_seconds(cfg, (goal_pos - hand_now).norm(dim=-1), self.scale)
                paths.start(spawn | despawn, t, des_pos, (des_pos - des_prev) * fps, des_rot, goal_pos, goal_rot,
                            secs * fps)
            state = sched.state

            # ---- desired hand pose on the paths, then IK ---------------------------------
            hp, hr, s = paths.at(t, fps)
            des_prev, des_pos, des_rot = des_pos, hp, hr
            active = (state == REACH) | (state == HOLD)
            look = torch.where(active[..., None], sched.current[..., :3], self.idle_look).mean(1)
            pref = self._posture(state, s, key)
            # a hand still short of its target after its path ended relaxes the prior (within
            # relax_time, rate-limited both ways so the posture never snaps)
            late = (paths.ended(t) & (state == REACH)).any(1, keepdim=True)
            rate = 1.0 / (cfg.relax_time * fps)
            guide = torch.where(late, guide + rate, guide - rate).clamp(0.0, 1.0)
            prior = 1 - (1 - cfg.prior_relaxed) * guide
            q, q_last = self.ik.solve(q, q, hp, hr, look, fps, prior_scale=prior, v_prev=q - q_last,
                                      q_pref=pref), q
            pos, _ = kin(q)
            hand_now = pos[:, self.ik.hands]

            out_tp[:, t] = sched.current[..., :3].numpy()
            out_tr[:, t] = sched.current[..., 3:].unflatten(-1, (3, 3)).numpy()
            # ---- contacts and state updates after this frame's pose ----------------------
            out_c[:, t] = sched.end_frame(t, hand_now).numpy()
            out_q[:, t] = q.numpy()
            if progress is not None:
                progress(t + 1, t_len)

        spawn_frame, contact_frame = sched.spawn_frame.transpose(1, 2), sched.contact_frame.transpose(1, 2)
        events = np.array([[c, h, r, int(spawn_frame[c, r, h]), int(contact_frame[c, r, h]), int(ok[c, r, h]),
                            int(point[c, r, h])] for c in range(n) for r in range(specs[c].reps) for h in range(2)],
                          dtype=np.int64).reshape(-1, 7)
        return Clips(out_q, out_tp, out_tr, out_c, events, specs)

