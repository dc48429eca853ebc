"""The hands' aim integral (onerig.eval.aim): the loop's push on a hand stalled short of its target."""
import torch

from onerig.eval.aim import LIMIT, MIN_ERROR, STALL_SPEED, AimIntegral

FPS = 60.0


def test_a_still_hand_off_its_target_is_pushed_along_its_error_up_to_the_limit():
    aim = AimIntegral(0.05, FPS)
    goal = torch.tensor([[[0.3, 1.0, 0.4], [-0.3, 1.0, 0.4]]])
    hand = goal.clone()
    hand[0, 0, 2] -= 0.2  # the left hand 0.2 m short along z, the right one on its target
    pushes = [aim(goal, hand).clone() for _ in range(200)]
    # each frame the push grows by gain * error, along the error, until it is LIMIT long
    assert torch.allclose(pushes[0][0, 0], torch.tensor([0.0, 0.0, 0.05 * 0.2]))
    assert torch.allclose(pushes[9][0, 0], torch.tensor([0.0, 0.0, 10 * 0.05 * 0.2]))
    assert abs(float(pushes[-1][0, 0].norm()) - LIMIT) < 1e-6 and float(pushes[-1][0, 0, 2]) > 0
    assert float(pushes[-1][0, 1].abs().max()) == 0  # on its target: no push


def test_no_push_for_a_moving_hand_a_hand_on_target_and_a_new_target_starts_again():
    aim = AimIntegral(0.05, FPS)
    goal = torch.tensor([[[0.3, 1.0, 0.4], [-0.3, 1.0, 0.4]]])
    hand = goal - torch.tensor([0.0, 0.0, 0.3])
    first = aim(goal, hand).clone()  # the first step: a hand counts as still
    step = STALL_SPEED / FPS
    for _ in range(20):  # both hands moving a little faster than the stall speed: not stalled
        hand = hand + torch.tensor([0.0, 0.0, 1.05 * step])
        p = aim(goal, hand)
    assert torch.equal(p, first)  # no more push while they move
    near = goal - torch.tensor([0.0, 0.0, 0.9 * MIN_ERROR])  # still, but within MIN_ERROR
    aim = AimIntegral(0.05, FPS)
    assert float(aim(goal, near).abs().max()) == 0
    far = goal - torch.tensor([0.0, 0.0, 0.2])
    aim(goal, far)
    assert float(aim(goal, far)[0, 0].norm()) > 0
    moved = goal.clone()
    moved[0, 0, 0] += 0.5  # a new target for the left hand: its push starts from zero
    p = aim(moved, far)
    assert torch.allclose(p[0, 0], 0.05 * (moved - far)[0, 0]) and float(p[0, 1].norm()) > 0.05 * 0.2


def test_the_push_brings_a_hand_that_stops_short_onto_its_target():
    """A toy hand that only moves while its given target is more than 0.15 m away (then 2 cm a
    frame toward it) stops 0.15 m short without the integral and comes within MIN_ERROR with it."""
    def run(aim):
        goal = torch.tensor([[[0.5, 1.0, 0.5], [-0.3, 1.0, 0.4]]])
        hand = torch.tensor([[[0.0, 1.0, 0.0], [-0.3, 1.0, 0.4]]])
        for _ in range(600):
            given = goal + (aim(goal, hand) if aim else 0)
            err = given - hand
            d = err.norm(dim=-1, keepdim=True)
            hand = torch.where(d > 0.15, hand + 0.02 * err / d.clamp_min(1e-9), hand)
        return float((goal - hand)[0, 0].norm())
    assert abs(run(None) - 0.15) < 0.021
    assert run(AimIntegral(0.04, FPS)) < MIN_ERROR
