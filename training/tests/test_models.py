"""OMG models and training (tiny profile): registry, MoE forms, normalisation, freezing, resume."""
import csv
import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from onerig.data.dataset import load_dataset
from onerig.models import REGISTRY, build, parse_name
from onerig.models.layers import MoE
from onerig.rigs import load_rig
from onerig.train.config import TrainConfig
from onerig.train.checkpoint import CHECKPOINT, CheckpointError, load_checkpoint, load_model
from onerig.train.loop import TrainError, kept_windows, train, windows


@pytest.fixture(scope="module")
def data_dir(datasets):
    """Tiny datasets for two rigs, made by the real generator."""
    return datasets(("R1", "R4"), clips=24, frames=40)


@pytest.mark.parametrize("name", REGISTRY)
def test_every_registry_model_runs_forward_and_backward(name):
    rig = load_rig("R3")
    m = build(name, rig.num_joints, rig.selected_joints, rig.key_joints)
    b = 3
    out = m.step(torch.randn(b, 8), torch.randn(b, 12 * rig.num_joints), torch.randn(b, 60))
    assert out["phase"].shape == (b, 8) and out["pose"].shape == (b, 12 * rig.num_joints)
    assert out["cost"].shape == (b, 24)
    loss = out["pose"].square().mean() + out["cost"].square().mean() + sum(out["reg"].values(), torch.zeros(()))
    loss.backward()
    grads = [p.grad for p in m.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert parse_name(name)["mogen"] in name
    # a clustering layer's KL / orthogonality term is a training loss: present while training only
    assert bool(out["reg"]) == (m.cluster is not None)
    with torch.no_grad():
        assert m.eval().step(torch.randn(b, 8), torch.randn(b, 12 * rig.num_joints), torch.randn(b, 60))["reg"] == {}


def test_moe_summed_experts_equal_blended_weights():
    torch.manual_seed(0)
    moe = MoE(8, 384, 288)
    phase, x = torch.randn(16, 8), torch.randn(16, 384)
    y1, a1, _ = moe(phase, x)
    moe.blend_weights = True
    y2, a2, _ = moe(phase, x)
    torch.testing.assert_close(y1, y2, atol=1e-5, rtol=1e-5)
    assert torch.equal(a1, a2) and torch.allclose(a1.sum(-1), torch.ones(16))


def test_normalisation_round_trips_inside_the_model():
    rig = load_rig("R1")
    m = build("fe-moe", rig.num_joints, rig.selected_joints, rig.key_joints)
    f = m.mean.numel()
    mean, std = torch.randn(f), torch.rand(f) + 0.5
    m.set_stats(mean, std)
    x = torch.randn(5, 12 * rig.num_joints)
    torch.testing.assert_close(m.denormalise(m.normalise(x, "S"), "S"), x)
    assert {"mean", "std"} <= set(dict(m.named_buffers())) and not any(
        n in ("mean", "std") for n, _ in m.named_parameters())


def test_phase_update_uses_the_configured_blend():
    rig = load_rig("R1")
    m = build("fe-moe", rig.num_joints, rig.selected_joints, rig.key_joints, phase_blend=1.0)
    phase = torch.randn(2, 8)
    out = m.step(phase, torch.randn(2, 12 * rig.num_joints), torch.randn(2, 60))
    torch.testing.assert_close(out["phase"], phase)  # blend 1: the previous phase only


def _plain_and_set(**setting):
    """R1, an FE-MoE and the same weights with one step setting changed, and random inputs."""
    rig = load_rig("R1")
    j = rig.num_joints
    torch.manual_seed(0)
    m = build("fe-moe", j, rig.selected_joints, rig.key_joints).eval()
    torch.manual_seed(0)
    return rig, j, m, build("fe-moe", j, rig.selected_joints, rig.key_joints, **setting).eval()


def test_position_blend_moves_the_input_positions_by_the_decoded_velocities():
    """blend a: positions = a (input positions + decoded velocities / fps) + (1 - a) decoded
    positions; rotations and velocities are the decoded ones; a = 0 is the plain step."""
    from onerig.data.features import input_layout
    rig, j, m, mb = _plain_and_set(position_blend=0.7)
    phase, pose, control = torch.randn(3, 8), torch.randn(3, 12 * j), torch.randn(3, 60)
    plain, blended = m.step(phase, pose, control)["pose"], mb.step(phase, pose, control)["pose"]
    lay = input_layout(j)["pose"]
    p, v = slice(*lay["pos"]), slice(*lay["vel"])
    want = 0.7 * (pose[:, p] + plain[:, v] / 60.0) + 0.3 * plain[:, p]
    torch.testing.assert_close(blended[:, p], want)
    torch.testing.assert_close(blended[:, p.stop:], plain[:, p.stop:])
    assert (blended[:, p] - plain[:, p]).abs().max() > 0.1


def test_aim_gain_is_the_plain_step_given_each_hand_a_target_moved_out_along_its_error():
    """aim_gain g: the step on a control block equals the plain step on the block whose hand
    targets are hand + g (target - hand), costs recomputed from the pose (control_for); the
    feet's targets and every rotation are unchanged; g = 1 is the plain step."""
    from onerig.data.features import input_layout, joint_positions
    rig, j, m, mg = _plain_and_set(aim_gain=1.5)
    phase, pose, targets = torch.randn(3, 8), torch.randn(3, 12 * j), torch.randn(3, 60)
    control = m.control_for(pose, targets)
    tp = slice(*input_layout(j)["control"]["target_pos"])
    hands = joint_positions(pose, j)[:, rig.key_joints[:2]]  # [3, 2, 3]
    moved = targets.clone()
    t = moved[:, tp].unflatten(-1, (4, 3))
    t[:, :2] = hands + 1.5 * (t[:, :2] - hands)
    moved[:, tp] = t.flatten(-2)
    want, got = m.step(phase, pose, m.control_for(pose, moved)), mg.step(phase, pose, control)
    for k in ("phase", "pose", "cost"):
        torch.testing.assert_close(got[k], want[k])
    assert (mg.aim(control) - control).abs().max() > 0.1  # the block the network sees moved
    assert (got["pose"] - m.step(phase, pose, control)["pose"]).abs().max() > 1e-5
    assert m.aim(control) is control  # g = 1: the block itself


def test_aim_limit_bounds_the_extra_offset_and_keeps_the_hand_where_it_is():
    """aim_limit L: each hand's extra offset (aimed target - target) is (g - 1) (target - hand)
    where that is shorter than L, else L long in the same direction; the hand the block implies
    (target - cost) is unchanged, and so are the feet and the rotations."""
    from onerig.data.features import input_layout
    rig, j, m, mg = _plain_and_set(aim_gain=1.5, aim_limit=0.1)
    lay = input_layout(j)["control"]
    tp, cp = slice(*lay["target_pos"]), slice(*lay["cost_pos"])
    control = torch.randn(64, 60) * torch.logspace(-2, 0, 64)[:, None]  # errors from 1 cm to metres
    aimed = mg.aim(control)
    extra = (aimed[:, tp] - control[:, tp]).unflatten(-1, (4, 3))
    err = control[:, cp].unflatten(-1, (4, 3))
    want = 0.5 * err[:, :2]
    long = want.norm(dim=-1, keepdim=True) > 0.1
    want = torch.where(long, want / want.norm(dim=-1, keepdim=True) * 0.1, want)
    torch.testing.assert_close(extra[:, :2], want)
    assert long.any() and (~long).any()
    torch.testing.assert_close(aimed[:, tp] - aimed[:, cp], control[:, tp] - control[:, cp])  # the hand
    torch.testing.assert_close(extra[:, 2:], torch.zeros_like(extra[:, 2:]))  # the feet
    for block in ("target_rot", "cost_rot"):
        torch.testing.assert_close(aimed[:, slice(*lay[block])], control[:, slice(*lay[block])])


def test_packed_files_take_step_settings_and_load_with_them(data_dir, tmp_path):
    import argparse
    from onerig.train.pack import pack_cli
    run = train(_cfg(data_dir, tmp_path, epochs=1, max_clips=8), progress=False)
    out = tmp_path / "ck"
    out.mkdir()
    from onerig.train.pack import pack_run
    f = pack_run(run, out)
    assert (load_model(f).cfg.position_blend, load_model(f).cfg.aim_gain) == (0.0, 1.0)
    weights = load_checkpoint(f)["state"]

    def cli(**kw):
        pack_cli(argparse.Namespace(**{"packed": [str(f)], "position_blend": None, "aim_gain": None,
                                       "runs": "", "out": "", **kw}))
    cli(position_blend=0.7)
    assert (load_model(f).cfg.position_blend, load_model(f).cfg.aim_gain) == (0.7, 1.0)
    cli(aim_gain=1.5)  # one setting at a time: the others stay
    cli(aim_limit=0.1)
    assert (load_model(f).cfg.position_blend, load_model(f).cfg.aim_gain, load_model(f).cfg.aim_limit) == (0.7, 1.5, 0.1)
    assert all(torch.equal(a, b) for a, b in zip(weights.values(), load_checkpoint(f)["state"].values()))
    with pytest.raises(Exception, match=r"--position-blend must be a number in \[0, 1\), got 1.0"):
        cli(position_blend=1.0)
    with pytest.raises(Exception, match=r"--aim-gain must be a number in \[1, 4\], got 0.5"):
        cli(aim_gain=0.5)
    with pytest.raises(Exception, match="give one"):
        cli()
    assert (load_model(f).cfg.position_blend, load_model(f).cfg.aim_gain) == (0.7, 1.5)
    # a folder of `train` runs (no train-set summary): its trained runs are packed, with the settings
    cli(packed=None, runs=str(tmp_path / "runs"), out=str(tmp_path / "ck2"), position_blend=0.6)
    g = tmp_path / "ck2" / f.name
    assert load_model(g).cfg.position_blend == 0.6
    assert all(torch.equal(a, b) for a, b in zip(weights.values(), load_checkpoint(g)["state"].values()))
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="empty: nothing to pack"):
        cli(packed=None, runs=str(tmp_path / "empty"), out=str(tmp_path / "ck3"))
    assert not (tmp_path / "ck3").exists()


def _cfg(data_dir, tmp_path, **kw):
    base = dict(rig="R1", profile="tiny", data=str(data_dir), runs=str(tmp_path / "runs"), discriminator=True)
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.parametrize("fraction,ema", [(1.0, 0.0), (0.5, 0.0), (0.5, 0.7)])
def test_resumed_run_continues_exactly(data_dir, tmp_path, fraction, ema):
    straight = train(_cfg(data_dir, tmp_path / "a", epochs=3, window_fraction=fraction, ema=ema), progress=False)
    cut = _cfg(data_dir, tmp_path / "b", epochs=3, window_fraction=fraction, ema=ema)
    train(cut, progress=False, stop_after_epoch=1)
    assert load_checkpoint(tmp_path / "b" / "runs" / cut.run_name() / CHECKPOINT)["epoch"] == 1
    resumed = train(cut, progress=False)
    a, b = load_checkpoint(straight / CHECKPOINT), load_checkpoint(resumed / CHECKPOINT)
    assert ("ema" in a) == bool(ema) and a.get("ema_updates") == b.get("ema_updates")
    for part in ("model", "ema") if ema else ("model",):
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), (part, k)
    rows = (resumed / "loss.csv").read_text().splitlines()
    assert len(rows) == 4  # header + 3 epochs, none repeated or lost
    assert json.loads((resumed / "metrics.json").read_text())["final"]["epoch"] == 3


def test_validating_every_few_epochs_trains_the_same_weights(data_dir, tmp_path, monkeypatch):
    """The validation loss every epoch or every VALIDATE_EVERY-th (and at the last): the same
    weights bit for bit (validation draws no random numbers and changes no state), and
    loss.csv has it exactly at those epochs."""
    from onerig.train import loop
    runs = {}
    for every in (1, 2):
        monkeypatch.setattr(loop, "VALIDATE_EVERY", every)
        runs[every] = train(_cfg(data_dir, tmp_path / str(every), epochs=3), progress=False)
    a, b = (load_checkpoint(r / CHECKPOINT) for r in runs.values())
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for every, epochs in ((1, [1, 2, 3]), (2, [2, 3])):
        with open(runs[every] / "loss.csv") as f:
            assert [int(r["epoch"]) for r in csv.DictReader(f) if r["val_recon"]] == epochs, every
    assert json.loads((runs[2] / "metrics.json").read_text())["final"]["val_recon"] > 0


def test_resume_refuses_a_source_retrained_since(data_dir, tmp_path):
    e0 = train(_cfg(data_dir, tmp_path, experiment="E0", epochs=1), progress=False)
    cut = _cfg(data_dir, tmp_path, epochs=2, ae_from=str(e0))
    run = train(cut, progress=False, stop_after_epoch=1)
    ck = load_checkpoint(e0 / CHECKPOINT)
    ck["model"]["dec.l3.bias"] += 0.1  # the E0 run "retrained"
    torch.save(ck, e0 / CHECKPOINT)
    with pytest.raises(TrainError, match="ae_from run was retrained since this run started"):
        train(cut, progress=False)
    assert load_checkpoint(run / CHECKPOINT)["epoch"] == 1  # nothing was overwritten


def test_window_fraction_trains_a_random_share_of_the_windows():
    clips = torch.arange(3 * 27, dtype=torch.float32).reshape(3, 27, 1)  # 3 clips x 2 windows of 13
    n = len(windows(clips, 13))
    assert n == 6
    assert kept_windows(n, TrainConfig(window_fraction=1.0), torch.Generator()) == slice(None)
    gen = torch.Generator().manual_seed(0)
    half = [kept_windows(n, TrainConfig(window_fraction=0.5), gen) for _ in range(20)]
    assert all(len(k) == 3 and len(set(k.tolist())) == 3 and 0 <= int(k.min()) and int(k.max()) < n for k in half)
    assert len({tuple(k.tolist()) for k in half}) > 1  # drawn anew per batch


def test_cost_weight_adds_the_fed_back_costs_loss(data_dir):
    from onerig.train.loop import rollout_window
    d = load_dataset(data_dir / "R1.npz")
    rig = load_rig("R1")
    torch.manual_seed(0)
    m = build("fe-moe", rig.num_joints, rig.selected_joints, rig.key_joints)
    m.set_stats(d["mean"], d["std"])
    w = windows(torch.from_numpy(d["X"][:2]), 13)
    _, reg0, _ = rollout_window(m, w, 1.0, torch.Generator().manual_seed(0), cost_weight=0.0)
    assert "cost" not in reg0  # the thesis's loss
    _, reg, _ = rollout_window(m, w, 1.0, torch.Generator().manual_seed(0), cost_weight=2.0)
    _, reg1, _ = rollout_window(m, w, 1.0, torch.Generator().manual_seed(0), cost_weight=1.0)
    assert reg["cost"].item() > 0 and reg["cost"].item() == pytest.approx(2 * reg1["cost"].item(), rel=1e-5)
    reg["cost"].backward()  # it reaches the decoder: the loss is on the decoded pose
    assert m.dec.l3.weight.grad is not None and m.dec.l3.weight.grad.abs().sum() > 0


def test_profile_budgets_resolve_and_options_override():
    e1 = TrainConfig(model="fs-moe").resolved()  # the cpu profile's E1 budget
    assert (e1.epochs, e1.window_fraction, e1.lr_step, e1.ar_milestones) == (40, 0.25, 80, (1, 2))
    core = TrainConfig(model="fe-moe").resolved()  # its own "E1:fe-moe" entry
    assert (core.epochs, core.window_fraction, core.lr_step, core.ema) == (160, 0.25, 160, 0.999)
    assert e1.ema == 0.0 and TrainConfig(model="fe-moe", ema=0.0).resolved().ema == 0.0
    e3 = TrainConfig(model="fs-moe", experiment="E3", lr_step=7, window_fraction=1.0).resolved()
    assert (e3.epochs, e3.window_fraction, e3.lr_step, e3.window, e3.cost_weight) == (40, 1.0, 7, 13, 0.0)
    # the default view's transfer (E4) and the headline E3 have their own "E4:fe-moe" and
    # "E3:fe-moe" entries; E2 of FE-MoE and the other models' E4 keep the group's
    for ex in ("E3", "E4"):
        fe = TrainConfig(experiment=ex).resolved()
        assert (fe.epochs, fe.window_fraction, fe.cost_weight, fe.precision) == (200, 0.5, 1.0, "bf16")
    assert TrainConfig(model="fs-moe", experiment="E4").resolved().epochs == 40
    assert TrainConfig(experiment="E2").resolved().epochs == 40
    assert TrainConfig(experiment="E3", cost_weight=0.0).resolved().cost_weight == 0.0
    assert TrainConfig(experiment="E3", window=31).resolved().window == 31
    assert TrainConfig(profile="paper").resolved().lr == 1e-4


def test_lr_decays_every_lr_step_optimiser_steps(data_dir, tmp_path):
    # tiny: 4 clips, one batch, so one optimiser step per epoch
    rows = {}
    for step in (1, 80):
        run = train(_cfg(data_dir, tmp_path / str(step), epochs=2, lr_step=step), progress=False)
        with open(run / "loss.csv") as f:
            rows[step] = [float(r["lr"]) for r in csv.DictReader(f)]
    assert rows[1] == pytest.approx([1e-3 * 0.9, 1e-3 * 0.81])
    assert rows[80] == pytest.approx([1e-3, 1e-3])


@pytest.mark.parametrize("model", ["fe-moe", "fs-moe", "fc-cat-rbf-moe", "fe-lstm", "fc-in-dec-lstm"])
def test_e3_freezes_the_core_and_e4_trains_it(data_dir, tmp_path, model):
    src = train(_cfg(data_dir, tmp_path, model=model), progress=False)
    source = load_model(src / CHECKPOINT)
    e3 = load_model(train(_cfg(data_dir, tmp_path, model=model, rig="R4", experiment="E3",
                                          warm_from=str(src)), progress=False) / CHECKPOINT)
    e4 = load_model(train(_cfg(data_dir, tmp_path, model=model, rig="R4", experiment="E4",
                                          warm_from=str(src)), progress=False) / CHECKPOINT)
    shared = ["cost_enc", "mogen"] + (["cluster"] if source.cluster is not None else []) + (
        ["enc"] if model.startswith("fs") else [])
    for part in shared:
        for (k, p_src), (_, p_e3), (_, p_e4) in zip(getattr(source, part).state_dict().items(),
                                                     getattr(e3, part).state_dict().items(),
                                                     getattr(e4, part).state_dict().items()):
            assert torch.equal(p_src, p_e3), f"E3 changed {part}.{k}"
        assert any(not torch.equal(a, b) for a, b in zip(getattr(source, part).state_dict().values(),
                                                        getattr(e4, part).state_dict().values())), part
    # the new rig's decoder trained in both
    assert e3.dec.l3.weight.shape[0] == 12 * load_rig("R4").num_joints


def test_e3_warm_starts_from_a_packed_checkpoint_and_poses_its_own_skeleton(data_dir, tmp_path):
    """A shipped (packed) core is a warm start's source too, recorded by its file's digest; the
    new rig's side may pose its own skeleton (skeleton=True) under the frozen core."""
    from onerig.train.checkpoint import checkpoint_digest
    from onerig.train.pack import pack_run
    (tmp_path / "ck").mkdir()
    packed = pack_run(train(_cfg(data_dir, tmp_path, discriminator=False), progress=False), tmp_path / "ck")
    run = train(_cfg(data_dir, tmp_path, rig="R4", experiment="E3", warm_from=str(packed), skeleton=True,
                     discriminator=False), progress=False)
    assert json.loads((run / "metrics.json").read_text())["sources"]["warm_from"] == checkpoint_digest(packed)
    e3, core = load_model(run / CHECKPOINT), load_model(packed)
    assert e3.cfg.skeleton and not core.cfg.skeleton
    for a, b in zip(core.mogen.state_dict().values(), e3.mogen.state_dict().values()):
        assert torch.equal(a, b)  # frozen: the packed core's weights, as they ship
    # and it packs beside its core, as the set's E3 runs do
    shipped = load_model(pack_run(run, tmp_path / "ck"))
    assert shipped.cfg.skeleton
    for a, b in zip(core.mogen.state_dict().values(), shipped.mogen.state_dict().values()):
        assert torch.equal(a, b)


def test_config_differences_names_fields_and_fills_new_ones():
    from onerig.train.loop import config_differences
    cfg = TrainConfig(epochs=3, window_fraction=1.0)
    stored = json.loads(json.dumps(cfg.to_dict()))  # as config.json holds it
    assert config_differences(stored, cfg) == ""
    assert config_differences(stored, TrainConfig(epochs=3, window_fraction=0.5)) == "window_fraction 1.0 -> 0.5"
    assert config_differences(stored, TrainConfig(epochs=4, window_fraction=1.0, runs="elsewhere")) == "epochs 3 -> 4"
    del stored["ema"]  # a field added after a run was written takes the dataclass's default
    assert config_differences(stored, TrainConfig(epochs=3, window_fraction=1.0)) == ""
    assert config_differences(stored, TrainConfig(epochs=3, window_fraction=1.0, ema=0.999)) == "ema None -> 0.999"


def test_the_default_views_transfer_trains_on_the_long_hold_data(data_dir, tmp_path):
    """The cpu profile's E4 (the default view's R2-R5) reads <data>/holds; every other run the
    thesis's data; a run written before the field counts as trained on the thesis's data; and a
    missing long-hold dataset is one line naming the file and the command that makes it."""
    from onerig.train.loop import TrainError, config_differences
    e4 = TrainConfig(model="fe-moe", rig="R2", experiment="E4", data="d").resolved()
    assert e4.holds and e4.dataset_folder == str(Path("d") / "holds")
    for other in (dict(experiment="E3"), dict(experiment="E2"), dict(experiment="E4", model="fs-moe"),
                  dict(experiment="E4", profile="tiny"), dict(experiment="E4", holds=False)):
        cfg = TrainConfig(**{"model": "fe-moe", "rig": "R2", "data": "d", **other}).resolved()
        assert not cfg.holds and cfg.dataset_folder == "d", other
    old = {k: v for k, v in e4.to_dict().items() if k != "holds"}
    assert config_differences(old, e4) == "holds False -> True"
    assert config_differences(old, dataclasses.replace(e4, holds=False)) == ""
    cfg = TrainConfig(rig="R1", profile="tiny", holds=True, data=str(data_dir), runs=str(tmp_path / "runs"))
    with pytest.raises(TrainError, match=re.escape(f"{Path(data_dir) / 'holds' / 'R1.npz'}: no dataset (run "
                                                   f"`python -m onerig data --rig R1 --hold-max 90 --out "
                                                   f"{Path(data_dir) / 'holds'}` first)")):
        train(cfg, progress=False)
    assert not (tmp_path / "runs").exists()


def test_ema_follows_the_trained_weights_and_is_what_a_run_ships(data_dir, tmp_path):
    from onerig.train.loop import validate
    # tiny: one optimiser step per epoch. The average starts at the weights after step 1 (p1)
    # and is d * p1 + (1 - d) * p2 after step 2
    d = 0.7
    one = train(_cfg(data_dir, tmp_path / "one", epochs=1), progress=False)
    plain = train(_cfg(data_dir, tmp_path / "plain", epochs=2), progress=False)
    avg = train(_cfg(data_dir, tmp_path / "avg", epochs=2, ema=d), progress=False)
    p1, p2, ck = load_checkpoint(one / CHECKPOINT)["model"], load_checkpoint(plain / CHECKPOINT)["model"], \
        load_checkpoint(avg / CHECKPOINT)
    assert ck["ema_updates"] == 2
    moved = 0
    for k in p2:
        assert torch.equal(ck["model"][k], p2[k]), k  # the average does not change what trains
        if p2[k].is_floating_point():
            torch.testing.assert_close(ck["ema"][k], d * p1[k] + (1 - d) * p2[k], rtol=1e-5, atol=1e-7)
            moved += not torch.equal(p1[k], p2[k])
    assert moved > 10
    shipped = load_model(avg / CHECKPOINT)
    for k, v in shipped.state_dict().items():
        assert torch.equal(v, ck["ema"][k]), k
    # what validates is the average too
    ds = load_dataset(data_dir / "R1.npz")
    val = torch.from_numpy(ds["X"][ds["split"] == 1][:4])  # the run's validation clips (load_clips)
    history = json.loads(ck["history"])
    assert validate(shipped, val, 13) == pytest.approx(history[-1]["val_recon"], rel=1e-6)
    assert validate(load_model(plain / CHECKPOINT), val, 13) != pytest.approx(history[-1]["val_recon"])
    # and what is packed for export: the average, not the trained weights (moved 1 apart here)
    from onerig.train.pack import pack_run
    weights = [k for k, v in ck["ema"].items() if v.is_floating_point() and k not in ("mean", "std")]
    ck["ema"].update({k: ck["ema"][k] + 1 for k in weights})
    torch.save(ck, avg / CHECKPOINT)
    packed = load_model(pack_run(avg, tmp_path)).state_dict()
    assert len(weights) > 10 and all(float((packed[k] - ck["ema"][k]).abs().max()) < 0.05 for k in weights)


def test_checkpoint_loads_without_pickle(data_dir, tmp_path):
    run = train(_cfg(data_dir, tmp_path), progress=False)
    ck = torch.load(run / CHECKPOINT, weights_only=True)  # raises on any pickled object
    assert json.loads(ck["config"])["model"] == "fe-moe"
    m = load_model(run / CHECKPOINT)
    assert not m.training
    assert np.isfinite(json.loads((run / "metrics.json").read_text())["final"]["val_recon"])


def test_train_set_command_runs_the_protocol(datasets, tmp_path):
    import subprocess
    import sys
    d2 = datasets(("R1", "R2", "R3", "R4", "R5"), clips=8, frames=30)  # all five rigs, tiny
    r = subprocess.run([sys.executable, "-m", "onerig", "train-set", "--profile", "tiny", "--data", str(d2),
                        "--runs", str(tmp_path / "runs"), "--workers", "2", "--studies", "--transfer-seeds", "2022"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((tmp_path / "runs" / "demo-set.json").read_text())
    assert len(summary["runs"]) == 6 + 4 * 5 and summary["fc_cat_cluster"] in ("rbf", "vae", "dec")
    assert [n.split("-E3")[1] for n in summary["studies"][:4]] == ["-align-tiny-s2021"] * 4
    # the extra transfer seed retrains stage 2 only, on the same R1 models and subset autoencoders
    assert summary["transfer_seeds"] == [2022] and len(summary["studies"]) == 4 + 20
    assert all(n.endswith("-s2022") and n[:2] != "R1" for n in summary["studies"][4:])
    cfg = json.loads((tmp_path / "runs" / "R4-fe-moe-E4-tiny-s2022" / "config.json").read_text())["train"]
    assert cfg["ae_from"].endswith("R4-fe-moe-E0-sub16-tiny-s2021") and cfg["warm_from"].endswith("R1-fe-moe-E1-tiny-s2021")
    for name in summary["runs"] + summary["studies"]:
        assert (tmp_path / "runs" / name / "metrics.json").exists(), name
    # re-running skips everything
    r = subprocess.run([sys.executable, "-m", "onerig", "train-set", "--profile", "tiny", "--data", str(d2),
                        "--runs", str(tmp_path / "runs"), "--workers", "2", "--studies", "--transfer-seeds", "2022"],
                       capture_output=True, text=True)
    assert r.stderr.count("already trained") == 26 + 6 + 4 + 20  # and the six E0s, the studies, the seed
    cfg = json.loads((tmp_path / "runs" / "R3-fe-moe-E3-tiny-s2021" / "config.json").read_text())["train"]
    assert cfg["ae_from"].endswith("R3-fe-moe-E0-sub16-tiny-s2021") and cfg["warm_from"].endswith("R1-fe-moe-E1-tiny-s2021")
    assert (tmp_path / "runs" / "R3-fe-moe-E0-sub16-tiny-s2021" / "metrics.json").exists()
    # a finished run trained with other settings is not taken as done
    stale = tmp_path / "runs" / "R2-fe-moe-E2-tiny-s2021" / "config.json"
    kept = stale.read_text()
    c = json.loads(kept)
    c["train"]["epochs"] = 7
    stale.write_text(json.dumps(c))
    r = subprocess.run([sys.executable, "-m", "onerig", "train-set", "--profile", "tiny", "--data", str(d2),
                        "--runs", str(tmp_path / "runs"), "--workers", "2"], capture_output=True, text=True)
    assert r.returncode != 0 and "R2-fe-moe-E2-tiny-s2021" in r.stderr.strip().splitlines()[-1], r.stderr[-2000:]
    assert "epochs 7 -> 2" in r.stderr
    stale.write_text(kept)
    # nor one whose warm-start source was retrained since
    src = tmp_path / "runs" / "R1-fe-moe-E1-tiny-s2021" / "checkpoint.pt"
    kept_src = src.read_bytes()
    ck = torch.load(src, weights_only=True)
    ck["model"]["dec.l3.bias"] += 0.1
    torch.save(ck, src)
    r = subprocess.run([sys.executable, "-m", "onerig", "train-set", "--profile", "tiny", "--data", str(d2),
                        "--runs", str(tmp_path / "runs"), "--workers", "2"], capture_output=True, text=True)
    last = r.stderr.strip().splitlines()[-1]
    assert r.returncode != 0 and re.search(r"R\d-fe-moe-E[34]-tiny-s2021: its warm_from run was retrained", last), last
    src.write_bytes(kept_src)
    # and the results table over them
    r = subprocess.run([sys.executable, "-m", "onerig", "results", "--runs", str(tmp_path / "runs"), "--data", str(d2),
                        "--out", str(tmp_path / "results")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads((tmp_path / "results" / "transfer.json").read_text())
    assert {(x["rig"], x["model"], x["experiment"]) for x in rows} >= {
        ("R3", "fe-moe", "E3"), ("R5", "fs-moe", "E3"), ("R4", "fe-moe", "E3+align")}
    assert all(x["p_one_step_recon"] is None or 0 <= x["p_one_step_recon"] <= 1 for x in rows)
    assert len(list((tmp_path / "results" / "runs").glob("*.json"))) == 26  # the shipped runs' only
    (tmp_path / "results" / "runs" / "R2-fe-moe-E2-tiny-s1999.json").write_text("{}")  # from a set since changed
    assert {x["seed"] for x in rows} == {2021, 2022} and sum(x["seed"] == 2022 for x in rows) == 16
    md = (tmp_path / "results" / "transfer.md").read_text()
    assert md.count("| R2 | 2021 |") == 3 and md.count("| R2 | 2022 |") == 3 and "Teacher-forced one-step" in md
    assert "reactive closed loop" in md and "Warm beats cold on reactive contact accuracy" in md
    assert "seed 2021 in" in md and "seed 2022 in" in md and "at every seed in" in md
    # without --studies the study runs are neither trained nor listed
    r = subprocess.run([sys.executable, "-m", "onerig", "train-set", "--profile", "tiny", "--data", str(d2),
                        "--runs", str(tmp_path / "runs"), "--workers", "2"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stderr.count("already trained") == 26 + 6, r.stderr[-2000:]
    summary = json.loads((tmp_path / "runs" / "demo-set.json").read_text())
    assert summary["studies"] == [] and summary["transfer_seeds"] == []
    r = subprocess.run([sys.executable, "-m", "onerig", "results", "--runs", str(tmp_path / "runs"), "--data", str(d2),
                        "--out", str(tmp_path / "results")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert len(list((tmp_path / "results" / "runs").glob("*.json"))) == 26  # the stale JSON went
    assert "2022" not in (tmp_path / "results" / "transfer.md").read_text()  # the seed's rows went with it
    # compact checkpoints: fp16, the E3 core stored once, loading gives the trained model back
    r = subprocess.run([sys.executable, "-m", "onerig", "pack", "--runs", str(tmp_path / "runs"),
                        "--out", str(tmp_path / "ck")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    packed = sorted((tmp_path / "ck").glob("*.pt"))
    assert len(packed) == 24  # the two clustering layers not chosen are not shipped
    e3 = next(p for p in packed if p.name.startswith("R4-fe-moe-E3"))
    e1 = tmp_path / "ck" / e3.name.replace("R4-fe-moe-E3", "R1-fe-moe-E1")
    assert e3.stat().st_size < 0.6 * e1.stat().st_size
    full = load_model(tmp_path / "runs" / e3.stem / CHECKPOINT)
    small = load_model(e3)
    x = torch.from_numpy(np.load(d2 / "R4.npz")["X"][:2, 0])
    sl = full.sl
    a = full.step(x[:, sl["P"]], x[:, sl["S"]], x[:, sl["V"]])["pose"]
    b = small.step(x[:, sl["P"]], x[:, sl["S"]], x[:, sl["V"]])["pose"]
    assert (a - b).abs().max() < 2e-2 * (a.abs().max() + 1)
    # the transfer table of the packed files themselves (what ships), cached by their content
    args = [sys.executable, "-m", "onerig", "results", "--packed", str(tmp_path / "ck"), "--data", str(d2),
            "--out", str(tmp_path / "shipped")]
    r = subprocess.run(args, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    md = (tmp_path / "shipped" / "transfer-shipped.md").read_text()
    assert md.count("| R3 | 2021 |") == 3 and "the packed checkpoints in" in md and "page draws" in md
    rows = json.loads((tmp_path / "shipped" / "transfer-shipped.json").read_text())
    assert {(x["rig"], x["model"], x["experiment"]) for x in rows} >= {("R2", "fe-moe", "E3"), ("R5", "fe-moe", "E4")}
    assert len(list((tmp_path / "shipped" / "packed").glob("*.json"))) == 20  # R2-R5 x 5
    r = subprocess.run(args + ["--workers", "1"], capture_output=True, text=True)  # cached: no evaluation
    assert r.returncode == 0 and (tmp_path / "shipped" / "transfer-shipped.md").read_text() == md


def test_e0_trains_only_the_autoencoder_and_e1_starts_from_it(data_dir, tmp_path):
    e0 = train(_cfg(data_dir, tmp_path, experiment="E0", epochs=3), progress=False)
    assert len((e0 / "loss.csv").read_text().splitlines()) == 4
    ae = load_model(e0 / CHECKPOINT)
    torch.manual_seed(2021)  # train() seeds like this before building the model
    init = build("fe-moe", ae.cfg.joints, ae.cfg.selected, ae.cfg.key)

    def same(a, b):
        return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert same(ae.mogen, init.mogen) and same(ae.cost_enc, init.cost_enc)  # the core did not train
    assert not same(ae.enc, init.enc) and not same(ae.dec, init.dec)
    # E1 from E0 (lr 0, so nothing moves): its autoencoder is E0's, its core the fresh one
    e1 = load_model(train(_cfg(data_dir, tmp_path, epochs=1, lr=0.0, ae_from=str(e0),
                                          discriminator=False), progress=False) / CHECKPOINT)
    assert same(e1.enc, ae.enc) and same(e1.dec, ae.dec) and same(e1.mogen, init.mogen)


def test_aligned_e3_pulls_the_latent_to_the_source_and_keeps_the_core(data_dir, tmp_path):
    from onerig.train.loop import align_loss, source_pairs
    src = train(_cfg(data_dir, tmp_path), progress=False)
    kw = dict(rig="R4", experiment="E3", warm_from=str(src), epochs=4, discriminator=False)
    plain = train(_cfg(data_dir, tmp_path, **kw), progress=False)
    cfg = _cfg(data_dir, tmp_path, align_weight=10.0, **kw)
    aligned = train(cfg, progress=False)
    assert aligned.name.endswith("-align-tiny-s2021") and aligned != plain
    assert "align" in (aligned / "loss.csv").read_text().splitlines()[0]
    source, poses = source_pairs(cfg.resolved(), load_dataset(data_dir / "R4.npz"))
    x = torch.from_numpy(np.load(data_dir / "R4.npz")["X"][:4])
    m_plain, m_aligned = load_model(plain / CHECKPOINT), load_model(aligned / CHECKPOINT)
    sl = m_plain.sl
    with torch.no_grad():
        err = [float(align_loss(m, source, x[..., sl["S"]], poses[:4])) for m in (m_plain, m_aligned)]
    assert err[1] < 0.75 * err[0], err  # the same clips on R1 and R4 now meet in one latent
    for a, b in zip(source.mogen.state_dict().values(), m_aligned.mogen.state_dict().values()):
        assert torch.equal(a, b)  # still E3: the core is frozen


def test_skeleton_pose_is_the_rigs_skeleton_under_the_decoded_rotations():
    """OMGConfig.skeleton: the pose a step returns has the positions forward kinematics of its
    own rotations gives (what the page draws), exact bone lengths, orthonormal rotations."""
    from onerig.data.features import joint_positions, joint_rotations
    from onerig.kinematics import forward_kinematics, local_from_global, sixd_to_matrix
    rig = load_rig("R5")
    torch.manual_seed(0)
    m = build("fe-moe", rig.num_joints, rig.selected_joints, rig.key_joints, skeleton=True,
              parents=rig.parents.tolist(), offsets=rig.offsets.tolist()).eval()
    plain = build("fe-moe", rig.num_joints, rig.selected_joints, rig.key_joints).eval()
    plain.load_state_dict(m.state_dict())
    x = torch.randn(6, m.mean.numel())
    with torch.no_grad():
        pose = m.step(x[:, m.sl["P"]], x[:, m.sl["S"]], x[:, m.sl["V"]])["pose"].double()
        raw = plain.step(x[:, m.sl["P"]], x[:, m.sl["S"]], x[:, m.sl["V"]])["pose"].double()
    j, par = rig.num_joints, list(rig.parents)
    pos, rot = joint_positions(pose, j), sixd_to_matrix(joint_rotations(pose, j))
    fk, _ = forward_kinematics(par, torch.tensor(rig.offsets), local_from_global(par, rot), pos[:, 0])
    assert (pos - fk).abs().max() < 1e-5
    child = np.nonzero(rig.parents >= 0)[0]
    bones = (pos[:, child] - pos[:, rig.parents[child]]).norm(dim=-1)
    assert (bones - torch.tensor(rig.bone_lengths)).abs().max() < 1e-5
    # the rotations are the decoded ones, orthonormalised; the root and velocities are the decoded ones
    assert torch.allclose(rot, sixd_to_matrix(joint_rotations(raw, j)), atol=1e-6)
    assert torch.allclose(pos[:, 0], joint_positions(raw, j)[:, 0], atol=1e-6)
    assert (pos - joint_positions(raw, j)).abs().max() > 1e-3  # a random network's own positions are not the skeleton's
