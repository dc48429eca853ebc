"""The reaching generator: schedules, natural motion, limits, planted feet, determinism."""
import numpy as np
import pytest
import torch

from onerig.data.reaching import SETTINGS, ReachConfig, ReachingGenerator, clip_specs, spawn_point
from onerig.rigs import load_rig


@pytest.fixture(scope="module")
def run():
    rig = load_rig("R1")
    cfg = ReachConfig(clips=6, frames=300)
    gen = ReachingGenerator(rig, cfg)
    return rig, cfg, gen, gen.generate()


def test_960_clips_cover_the_thesis_settings():
    specs = clip_specs(ReachConfig())
    assert len(specs) == 960 and len(SETTINGS) == 24
    for reps, rot, radius, mode in SETTINGS:
        group = [s for s in specs if (s.reps, s.random_rotation, s.radius, s.mode) == (reps, rot, radius, mode)]
        assert len(group) == 40
        if reps == 1:  # one repetition: every spawn point once
            assert sorted(s.points[0][0] for s in group) == list(range(40))
        for s in group:
            assert len(s.points) == reps
            for a, b in s.points:
                assert a // 8 == b // 8  # same level
                assert (b - a) % 8 == (1 if mode == "adjacent" else 4)


def test_spawn_points_on_scaled_cylinder():
    cfg = ReachConfig()
    centre = np.array([0.0, 1.0, 0.0])
    pts = np.array([spawn_point(cfg, i, 0.7, centre, 0.5) for i in range(40)])
    np.testing.assert_allclose(np.linalg.norm(pts[:, [0, 2]], axis=1), 0.35)
    np.testing.assert_allclose(sorted(set(np.round(pts[:, 1], 6))), 1.0 + 0.5 * np.linspace(-0.35, 0.35, 5))
    np.testing.assert_allclose(pts[0], [0, 1.0 - 0.175, 0.35], atol=1e-12)  # k = 0 is in front (+Z)
    assert pts[2, 0] > 0.34  # k = 2 is on the character's left (+X)


def test_deterministic_by_seed(run):
    rig, cfg, gen, clips = run
    # the same seed and settings: the same clips, bit for bit
    assert np.array_equal(ReachingGenerator(rig, cfg).generate().q, clips.q)
    # a clip does not depend on the others generated with it; a smaller batch may round its
    # batched linear algebra differently on some CPUs (1e-15 rad on AVX2), so to within 1e-12
    again = ReachingGenerator(rig, ReachConfig(clips=2, frames=300)).generate()
    np.testing.assert_allclose(again.q, clips.q[:2], rtol=0, atol=1e-12)


def test_joint_limits_and_planted_feet(run):
    rig, cfg, gen, clips = run
    lo = np.array([d.lo for d in rig.dofs])
    hi = np.array([d.hi for d in rig.dofs])
    assert ((clips.q >= lo - 1e-12) & (clips.q <= hi + 1e-12)).all()
    pos, _ = gen.kin(torch.tensor(clips.q))
    feet = [rig.role("left_foot"), rig.role("right_foot"), rig.role("left_toe"), rig.role("right_toe")]
    drift = (pos[:, :, feet] - torch.tensor(rig.rest_positions()[feet])).abs().max()
    assert drift < 1e-9


def test_reaches_with_bell_shaped_speed_and_no_pops(run):
    rig, cfg, gen, clips = run
    pos, _ = gen.kin(torch.tensor(clips.q))
    hands = pos[:, :, gen.ik.hands].numpy()
    ev = clips.events
    assert (ev[:, 4] >= 0).sum() >= len(ev) // 2  # most targets of these clips get touched
    # clip 0: one repetition, radius 0.7 in front: the first reach's speed rises then falls
    c, h, _, spawn, contact = ev[0][:5]
    assert contact > spawn
    speed = np.linalg.norm(np.diff(hands[c, spawn:contact + 1, h], axis=0), axis=-1) * cfg.fps
    peak = speed.argmax()
    assert 0.2 * len(speed) < peak < 0.9 * len(speed)
    assert speed[0] < 0.3 * speed[peak] and speed.max() < 3.0
    # no pops: hand speed never exceeds a human 3 m/s; joints move < max_speed per frame
    allspeed = np.linalg.norm(np.diff(hands, axis=1), axis=-1) * cfg.fps
    assert allspeed.max() < 3.0
    rot = [i for i, d in enumerate(rig.dofs) if d.is_rotation]
    assert np.abs(np.diff(clips.q[..., rot], axis=1)).max() <= cfg.ik.max_speed / cfg.fps + 1e-9


def test_contact_holds_then_target_returns_home(run):
    rig, cfg, gen, clips = run
    c, h, _, spawn, contact = clips.events[0][:5]
    home = gen.home.numpy()[h]
    tp = clips.target_pos[c, :, h]
    assert not np.allclose(tp[contact], home)
    # the target stays for the 5-frame hold, then respawns at the hand's rest position
    assert np.allclose(tp[contact:contact + cfg.hold_frames], tp[contact])
    assert np.allclose(tp[contact + cfg.hold_frames + 1], home)


def test_target_schedule_follows_the_thesis_rule():
    """A scripted hand against the schedule, frames worked out by hand from the rule."""
    from onerig.data.reaching import HOME, REACH, RETURN, TargetSchedule
    cfg = ReachConfig()  # hold 5 frames, 60 fps, path 0.4 s + 0.6 s per m (scale 1), give up 1.8 s later
    targets = torch.zeros(1, 2, 2, 3, dtype=torch.float64)
    targets[0, 0, 0] = torch.tensor([0.5, 0, 0])  # left: two targets
    targets[0, 0, 1] = torch.tensor([0, 0.5, 0])
    targets[0, 1, 0] = torch.tensor([1.0, 0, 0])  # right: one, never reached
    sched = TargetSchedule(cfg, 1.0, torch.tensor([[2, 0]]), torch.tensor([[2, 1]]), targets,
                           torch.zeros(1, 2, 3, dtype=torch.float64))
    hand = torch.zeros(1, 2, 3, dtype=torch.float64)
    states = {}
    for t in range(200):
        sched.begin_frame(t, hand)
        if t == 10:
            hand[0, 0] = targets[0, 0, 0]  # the left hand arrives
        if t == 20:
            hand[0, 0] = 0  # and goes home
        sched.end_frame(t, hand)
        states[t] = int(sched.state[0, 0]), int(sched.state[0, 1])
    assert sched.spawn_frame[0, 0].tolist() == [2, 26]  # home at 20, held 5 frames, next at 26
    assert sched.contact_frame[0, 0].tolist() == [10, -1]
    assert states[15][0] != RETURN and states[16][0] == RETURN  # held 5 frames (11-15) after contact
    assert states[20][0] == HOME and states[26][0] == REACH
    # never touched: given up after its path (0.4 + 0.3 s from home) + 1.8 s, at 26 + 150 frames
    assert states[176][0] == REACH and states[177][0] == HOME  # given up; the hand is home already
    # the right hand's 1 m target: path 1.0 s, given up after 2.8 s = frame 168
    assert sched.spawn_frame[0, 1].tolist() == [0, -1] and sched.contact_frame[0, 1].tolist() == [-1, -1]
    assert states[168][1] == REACH and states[169][1] == HOME  # despawned; its hand never left home


def test_a_target_is_held_as_long_as_its_own_hold_says():
    """Per-target holds (ReachConfig.hold_frames_max): the scripted left hand of the thesis rule's
    test, its first target held 40 frames instead of 5, the home rest still 5."""
    from onerig.data.reaching import HOME, REACH, RETURN, TargetSchedule
    cfg = ReachConfig()
    targets = torch.zeros(1, 2, 2, 3, dtype=torch.float64)
    targets[0, 0, 0] = torch.tensor([0.5, 0, 0])
    targets[0, 0, 1] = torch.tensor([0, 0.5, 0])
    holds = torch.tensor([[[40, 5], [5, 5]]])
    sched = TargetSchedule(cfg, 1.0, torch.tensor([[2, 10 ** 9]]), torch.tensor([[2, 0]]), targets,
                           torch.zeros(1, 2, 3, dtype=torch.float64), holds)
    hand = torch.zeros(1, 2, 3, dtype=torch.float64)
    states = {}
    for t in range(120):
        sched.begin_frame(t, hand)
        if t == 10:
            hand[0, 0] = targets[0, 0, 0]
        if t == 60:
            hand[0, 0] = 0
        sched.end_frame(t, hand)
        states[t] = int(sched.state[0, 0])
    assert states[50] != RETURN and states[51] == RETURN  # held 40 frames (11-50) after contact
    assert states[60] == HOME and sched.spawn_frame[0, 0].tolist() == [2, 66]  # home 5 frames, as before
    assert states[66] == REACH


def test_long_holds_are_a_setting_of_the_dataset_and_off_leaves_its_hash():
    from onerig.data.dataset import config_hash
    rig = load_rig("R2")
    thesis = config_hash(rig, ReachConfig())
    assert config_hash(rig, ReachConfig(hold_frames_max=5)) == thesis  # nothing drawn: the same data
    assert config_hash(rig, ReachConfig(hold_frames_max=90)) not in (thesis, config_hash(rig, ReachConfig(hold_frames_max=60)))


def test_long_holds_keep_the_target_where_it_was_reached():
    """A dataset with hold_frames_max: every reached target stays put for its own drawn hold, some
    far longer than the thesis's 5 frames, and then goes home."""
    rig = load_rig("R1")
    cfg = ReachConfig(clips=6, frames=300, hold_frames_max=60)
    gen = ReachingGenerator(rig, cfg)
    clips = gen.generate()
    home = gen.home.numpy()
    held = []
    for c, h, _, spawn, contact in clips.events[:, :5]:
        if contact < 0:
            continue
        tp = clips.target_pos[c, :, h]
        n = 0
        while contact + n < cfg.frames and np.allclose(tp[contact + n], tp[contact]):
            n += 1
        if contact + n < cfg.frames:  # the clip did not end during the hold
            assert cfg.hold_frames + 1 <= n <= cfg.hold_frames_max + 1
            assert np.allclose(tp[contact + n], home[h])
            held.append(n)
    assert len(held) >= 6 and max(held) > 3 * cfg.hold_frames  # long holds, not the thesis's 5


def test_offgrid_targets_are_held_out_points_of_the_reach_volume_and_near_the_body():
    """spawn="offgrid": no thesis grid point; each target is either in the reach volume (between
    the radii, within the cylinder's heights, in front) or 0.25-0.4 (scaled) m from its resting hand."""
    rig = load_rig("R3")
    cfg = ReachConfig(clips=48, frames=300, spawn="offgrid", seed=7)
    gen = ReachingGenerator(rig, cfg)
    specs = clip_specs(cfg)
    pos, _, point = gen._targets(specs)
    valid = np.arange(pos.shape[1])[None, :] < np.array([s.reps for s in specs])[:, None]
    p, idx = pos[valid], point[valid]  # [M, 2, 3], [M, 2]
    assert (idx == -1).all()
    grid = np.array([spawn_point(cfg, i, r, gen.centre, gen.scale) for r in cfg.radii for i in range(40)])
    assert np.min(np.linalg.norm(p.reshape(-1, 1, 3) - grid[None], axis=-1)) > 1e-6  # none on the grid
    rel = p - gen.centre
    radius, s = np.hypot(rel[..., 0], rel[..., 2]), gen.scale
    in_volume = ((radius >= s * min(cfg.radii) - 1e-9) & (radius <= s * max(cfg.radii) + 1e-9)
                 & (np.abs(rel[..., 1]) <= s * cfg.cylinder_height / 2 + 1e-9) & (rel[..., 2] >= -1e-9))
    home = gen.home.numpy()
    d_home = np.minimum(np.linalg.norm(p - home[0], axis=-1), np.linalg.norm(p - home[1], axis=-1))
    near = (d_home >= 0.25 * s - 1e-9) & (d_home <= 0.4 * s + 1e-9)
    assert (in_volume | near).all()
    assert (near & ~in_volume).mean() > 0.05 and (in_volume & ~near).mean() > 0.3  # both kinds occur
    assert (p[:, 0, 0] >= p[:, 1, 0]).all()  # the left hand takes the point further left
    # the grid stays the default and is untouched by the option
    g = ReachingGenerator(rig, ReachConfig(clips=48, frames=300))._targets(clip_specs(ReachConfig(clips=48)))
    assert (g[2][valid] >= 0).all()
    with pytest.raises(ValueError, match="unknown spawn"):
        ReachingGenerator(rig, ReachConfig(spawn="anywhere"))


def test_mixed_targets_put_a_share_of_the_clips_off_the_grid_and_keep_the_others_points():
    """spawn="mixed" (training data for targets anywhere): each clip is either wholly off the
    grid or wholly on it, about mixed_offgrid of them off; a grid clip's points are those the
    same clip has in the thesis's data."""
    rig = load_rig("R3")
    cfg = ReachConfig(clips=96, frames=300, spawn="mixed")
    specs = clip_specs(cfg)
    pos, _, point = ReachingGenerator(rig, cfg)._targets(specs)
    grid_pos, _, grid_point = ReachingGenerator(rig, ReachConfig(clips=96, frames=300))._targets(specs)
    valid = np.arange(pos.shape[1])[None, :] < np.array([s.reps for s in specs])[:, None]
    off = np.array([(point[c][valid[c]] == -1).all() for c in range(len(specs))])
    on = np.array([(point[c][valid[c]] >= 0).all() for c in range(len(specs))])
    assert (off | on).all()  # no clip half on the grid
    assert 0.35 < off.mean() < 0.65
    assert np.array_equal(point[on], grid_point[on]) and np.allclose(pos[on][valid[on]], grid_pos[on][valid[on]])
    assert np.abs(pos[off][valid[off]] - grid_pos[off][valid[off]]).max() > 0.05  # the others moved
    none = ReachingGenerator(rig, ReachConfig(clips=96, frames=300, spawn="mixed", mixed_offgrid=0.0))._targets(specs)
    assert (none[2][valid] >= 0).all()
