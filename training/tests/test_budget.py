"""Time-budgeted runs (`adapt`): the schedule fitted to the deadline (loop.fit_schedule), trained,
checkpointed and resumed as that schedule."""
import dataclasses
import json
import time

import pytest
from test_killed_runs import assert_same_run

from onerig.train import loop
from onerig.train.checkpoint import CHECKPOINT, CONFIG, load_checkpoint
from onerig.train.config import TrainConfig
from onerig.train.loop import FIT_MARGIN, TrainError, fit_schedule, train


def test_fit_schedule_scales_the_epochs_the_decay_and_the_milestones_still_ahead():
    cfg = TrainConfig(rig="R3", experiment="E4", profile="cpu").resolved()
    assert (cfg.epochs, cfg.lr_step, cfg.ar_milestones) == (200, 80, (1, 2))  # the default view's E4
    assert fit_schedule(cfg, 3, 5.0, 5.0 * 197 * FIT_MARGIN + 1) is cfg  # everything fits: unchanged
    f = fit_schedule(cfg, 3, 5.0, 5.0 * 37 * FIT_MARGIN + 1)  # 37 more epochs fit
    assert (f.epochs, f.lr_step, f.ar_milestones) == (40, 16, (1, 2))
    assert dataclasses.replace(f, epochs=200, lr_step=80) == cfg  # nothing else changes
    later = dataclasses.replace(cfg, ar_milestones=(1, 100, 150))
    assert fit_schedule(later, 3, 5.0, 5.0 * 47 * FIT_MARGIN + 1).ar_milestones == (1, 25, 38)  # 50 of 200
    # no time left: one more epoch (the last, which validates), the decay at its shortest
    none = fit_schedule(cfg, 3, 5.0, -10.0)
    assert (none.epochs, none.lr_step, none.ar_milestones) == (4, 2, (1, 2))


@pytest.fixture(scope="module")
def data(datasets):
    return datasets(("R1",), clips=8, frames=30)


def test_a_run_fitted_to_its_deadline_trains_that_schedule_and_resumes_on_it(data, tmp_path, monkeypatch, capfd):
    # however fast this machine, only the epoch after the fit fits; the deadline itself is far
    monkeypatch.setattr(loop, "FIT_MARGIN", 1e12)
    far = time.monotonic() + 1e6
    cfg = TrainConfig(rig="R1", profile="tiny", epochs=10, data=str(data), runs=str(tmp_path / "fit"))
    run = train(cfg, progress=False, deadline=far, fit=True)
    assert "4 of its 10 epochs fit in the time left" in capfd.readouterr().err
    ck = load_checkpoint(run / CHECKPOINT)
    stored = json.loads(ck["config"])
    assert ck["epoch"] == 4 and (stored["epochs"], stored["lr_step"], stored["ar_milestones"]) == (4, 32, [1])
    assert json.loads((run / CONFIG).read_text())["train"]["epochs"] == 4
    assert [h["epoch"] for h in json.loads(ck["history"])] == [1, 2, 3, 4]

    # bit for bit the run that was given the fitted schedule from its start (weights, optimiser,
    # scheduler, random states, losses)
    assert_same_run(train(dataclasses.replace(cfg, epochs=4, lr_step=32, runs=str(tmp_path / "ref")), progress=False), run)

    # a rerun with fit resumes on the fitted schedule, which is done: nothing trains
    t = (run / CHECKPOINT).stat().st_mtime_ns
    train(cfg, progress=False, deadline=far, fit=True)
    assert (run / CHECKPOINT).stat().st_mtime_ns == t
    # without fit, the profile's schedule is another run's
    with pytest.raises(TrainError, match="different config"):
        train(cfg, progress=False)


def test_a_run_whose_epochs_all_fit_keeps_its_schedule(data, tmp_path):
    cfg = TrainConfig(rig="R1", profile="tiny", epochs=5, data=str(data), runs=str(tmp_path))
    run = train(cfg, progress=False, deadline=time.monotonic() + 1e6, fit=True)
    stored = json.loads(load_checkpoint(run / CHECKPOINT)["config"])
    assert (stored["epochs"], stored["lr_step"]) == (5, 80)


def test_a_budgeted_run_is_refitted_at_half_its_fitted_epochs(data, tmp_path, monkeypatch, capfd):
    # the fit and the refit are given their time left: 7 epochs after epoch 3, then 9 after epoch 5
    calls, real = [], loop.fit_schedule

    def fit(cfg, done, seconds_per_epoch, seconds_left):
        calls.append((done, cfg.epochs, cfg.lr_step))
        return real(cfg, done, 1.0, 7 * FIT_MARGIN if len(calls) == 1 else 9 * FIT_MARGIN)

    monkeypatch.setattr(loop, "fit_schedule", fit)
    cfg = TrainConfig(rig="R1", profile="tiny", epochs=20, data=str(data), runs=str(tmp_path))
    run = train(cfg, progress=False, deadline=time.monotonic() + 1e6, fit=True)
    # both from the profile's schedule (20 epochs, a decay every 80 steps), the refit at half of the 10 first fitted
    assert calls == [(3, 20, 80), (5, 20, 80)]
    err = capfd.readouterr().err
    assert "10 of its 20 epochs fit in the time left; its schedule is fitted" in err
    assert "14 of its 20 epochs fit in the time left; its schedule is refitted" in err
    ck = load_checkpoint(run / CHECKPOINT)
    stored = json.loads(ck["config"])
    assert ck["epoch"] == 14 and (stored["epochs"], stored["lr_step"]) == (14, 56)
    assert [h["epoch"] for h in json.loads(ck["history"])] == list(range(1, 15))
    assert ck["sched"]["step_size"] == 56
