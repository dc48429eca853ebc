"""The hands' aim integral (onerig.eval.aim): the loop's push on a hand stalled short of its target."""
import torch

import numpy as np

from onerig.data.reaching import clamp_to_reach
from onerig.eval.aim import LIMIT, MIN_ERROR, RATIO, SETTLE, STALL_SPEED, AimIntegral

FPS = 60.0


HALF = int(SETTLE * FPS / 2)  # frames a hand is still before any push


def test_a_still_hand_off_its_target_is_pushed_along_its_error_once_settled_up_to_the_limit():
    aim = AimIntegral(0.05, FPS)
    goal = torch.tensor([[[0.3, 1.0, 0.4], [-0.3, 1.0, 0.4]]])
    hand = goal.clone()
    hand[0, 0, 2] -= 0.2  # the left hand 0.2 m short along z, the right one on its target
    pushes = [aim(goal, hand).clone() for _ in range(300)]
    # no push while it may only be pausing (SETTLE / 2), then a growing share of gain * error a
    # frame, along the error (the settling ramp reaches 1 at SETTLE), until it is LIMIT long
    assert all(float(q.abs().max()) == 0 for q in pushes[:HALF])
    w = [(2 * (n + 1) / (2 * HALF) - 1) for n in range(HALF, 2 * HALF)]  # the ramp's share at each frame
    assert torch.allclose(pushes[2 * HALF - 1][0, 0], torch.tensor([0.0, 0.0, 0.05 * 0.2 * sum(w)]), atol=1e-6)
    assert torch.allclose(pushes[2 * HALF + 4][0, 0] - pushes[2 * HALF - 1][0, 0], torch.tensor([0.0, 0.0, 5 * 0.05 * 0.2]),
                          atol=1e-6)
    assert abs(float(pushes[-1][0, 0].norm()) - LIMIT) < 1e-6 and float(pushes[-1][0, 0, 2]) > 0
    assert float(pushes[-1][0, 1].abs().max()) == 0  # on its target: no push


def test_no_push_for_a_moving_hand_a_hand_on_target_and_a_new_target_starts_again():
    aim = AimIntegral(0.05, FPS)
    goal = torch.tensor([[[0.3, 1.0, 0.4], [-0.3, 1.0, 0.4]]])
    hand = goal - torch.tensor([0.0, 0.0, 0.3])
    step = STALL_SPEED / FPS
    for _ in range(3 * HALF):  # both hands moving a little faster than the stall speed: not stalled
        hand = hand + torch.tensor([0.0, 0.0, 1.05 * step])
        p = aim(goal, hand)
        assert float(p.abs().max()) == 0
    near = goal - torch.tensor([0.0, 0.0, 0.9 * MIN_ERROR])  # still, but within MIN_ERROR
    aim = AimIntegral(0.05, FPS)
    for _ in range(3 * HALF):
        assert float(aim(goal, near).abs().max()) == 0
    far = goal - torch.tensor([0.0, 0.0, 0.2])
    for _ in range(3 * HALF):
        p = aim(goal, far)
    assert float(p[0, 0].norm()) > 0
    moved = goal.clone()
    moved[0, 0, 0] += 0.5  # a new target for the left hand: its push and settling start from zero
    for _ in range(HALF):
        p = aim(moved, far)
        assert float(p[0, 0].norm()) == 0 and float(p[0, 1].norm()) > 0.05 * 0.2


def test_a_pushed_target_stays_in_the_reach_volume_and_a_target_outside_keeps_its_push():
    reach = {"centre": [0.0, 1.0, 0.0], "radii": [0.4, 0.6], "height": [0.7, 1.3]}
    aim = AimIntegral(0.05, FPS, reach)
    # left: a target on the rim straight ahead, the hand 0.2 m short of it and 0.1 m below;
    # right: a target below the volume (a low home), the hand 0.2 m short of it
    goal = torch.tensor([[[0.0, 1.2, 0.6], [-0.3, 0.5, 0.2]]])
    hand = goal - torch.tensor([[[0.0, 0.1, 0.2], [0.0, 0.0, 0.2]]])
    for _ in range(300):
        p = aim(goal, hand)
    got = (goal + p)[0].double().numpy()
    assert np.allclose(clamp_to_reach(got[0], reach), got[0], atol=1e-6)  # inside the volume
    assert abs(float(p[0, 0, 2])) < 1e-6 and float(p[0, 0, 1]) > 0  # not out past the rim; up to the top
    assert abs(float(goal[0, 0, 1] + p[0, 0, 1]) - 1.3) < 1e-6
    assert abs(float(p[0, 1].norm()) - LIMIT) < 1e-6 and float(p[0, 1, 2]) > 0  # outside: pushed as without a volume


def test_the_push_brings_a_hand_that_stops_short_onto_its_target():
    """A toy hand that only moves while its given target is more than 0.12 m away (then 2 cm a
    frame toward it) stops 0.12 m short without the integral and comes within MIN_ERROR with it."""
    def run(aim):
        goal = torch.tensor([[[0.5, 1.0, 0.5], [-0.3, 1.0, 0.4]]])
        hand = torch.tensor([[[0.0, 1.0, 0.0], [-0.3, 1.0, 0.4]]])
        for _ in range(600):
            given = goal + (aim(goal, hand) if aim else 0)
            err = given - hand
            d = err.norm(dim=-1, keepdim=True)
            hand = torch.where(d > 0.12, hand + 0.02 * err / d.clamp_min(1e-9), hand)
        return float((goal - hand)[0, 0].norm())
    assert abs(run(None) - 0.12) < 0.021
    assert run(AimIntegral(0.04, FPS)) < MIN_ERROR


def test_the_push_is_at_most_ratio_times_the_error_so_it_fades_on_target():
    """However long a hand sat still far off, once it is near its target the push is at most
    RATIO times its error: a hand that comes in is not flung past by a push it wound up."""
    aim = AimIntegral(0.05, FPS)
    goal = torch.tensor([[[0.3, 1.0, 0.4], [-0.3, 1.0, 0.4]]])
    far = goal - torch.tensor([0.0, 0.0, 0.25])
    for _ in range(300):
        p = aim(goal, far)
    assert abs(float(p[0, 0].norm()) - LIMIT) < 1e-6
    for e in (0.12, 0.08, 0.06, 0.03, 0.0):  # the hand comes in (slowly enough to count as still)
        for _ in range(5):
            p = aim(goal, goal - torch.tensor([0.0, 0.0, e]))
        assert float(p[0, 0].norm()) <= RATIO * e + 1e-6, e
