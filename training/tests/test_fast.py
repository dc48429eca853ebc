"""The fast (bf16) training path: agreement with float32, exact resume, fallback to float32."""
import json

import pytest
import torch

from onerig.data.dataset import load_dataset
from onerig.models import REGISTRY, build
from onerig.rigs import load_rig
from onerig.train import fast
from onerig.train.config import TrainConfig
from onerig.train.checkpoint import CHECKPOINT, load_checkpoint
from onerig.train.loop import rollout_window, train, windows

# bf16 keeps 8 bits of mantissa (relative rounding 2^-9 = 0.2 %); over a 12-frame rollout the
# losses agree to about 1e-4 and each parameter's gradient to about 1 % (measured: 0.5-0.8 %)
LOSS_RTOL = 1e-3
GRAD_RTOL = 0.03

needs_bf16 = pytest.mark.skipif(not fast.cpu_has_bf16(), reason="this CPU has no bf16 support")


@pytest.fixture(scope="module")
def data_dir(datasets):
    return datasets(("R1",), clips=24, frames=40)


def _cfg(data_dir, tmp_path, **kw):
    base = dict(rig="R1", profile="tiny", data=str(data_dir), runs=str(tmp_path / "runs"), discriminator=True)
    base.update(kw)
    return TrainConfig(**base)


def _loss_and_grads(model, step):
    torch.manual_seed(1)  # the VAE layer's sample
    recon, reg, fakes = step()
    loss = recon + sum(reg.values(), torch.zeros(()))
    model.zero_grad(set_to_none=True)
    loss.backward()
    return recon.item(), {k: v.item() for k, v in reg.items()}, fakes, {
        n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def _skeleton(rig) -> dict:
    return {"skeleton": True, "parents": rig.parents.tolist(), "offsets": rig.offsets.tolist()}


# oneDNN has no bf16 LSTM without the CPU's bf16 support (and train() never asks it there: it
# falls back to float32); the MoE models' bf16 matmuls run emulated, so they are checked anywhere
@pytest.mark.parametrize("name", [pytest.param(n, marks=needs_bf16) if n.endswith("lstm") else n
                                  for n in [*REGISTRY, "fe-moe+skeleton"]])
def test_fast_step_matches_float32_within_bf16_tolerance(data_dir, name):
    """Every registry model: losses and gradients of one training batch (autoregressive, with
    the costs recomputed from the decoded pose) on the fast path against the float32 step. The
    uncompiled fast path computes what the compiled one does (test_bf16_run_resumes_exactly
    runs the compiled one)."""
    d = load_dataset(data_dir / "R1.npz")
    rig = load_rig("R1")
    torch.manual_seed(0)
    name, _, sk = name.partition("+")
    m = build(name, rig.num_joints, rig.selected_joints, rig.key_joints, **(_skeleton(rig) if sk else {}))
    m.set_stats(d["mean"], d["std"])
    w = windows(torch.from_numpy(d["X"][:4]), 13)
    quick = fast.FastRollout(m, ae_weight=1.0, cost_weight=0.5, compile=False)
    a = _loss_and_grads(m, lambda: quick(w, 1.0, torch.Generator().manual_seed(0)))
    b = _loss_and_grads(m, lambda: rollout_window(m, w, 1.0, torch.Generator().manual_seed(0), 1.0, 0.5))
    assert a[0] == pytest.approx(b[0], rel=LOSS_RTOL)
    assert a[1] == pytest.approx(b[1], rel=LOSS_RTOL)
    assert a[2].dtype == torch.float32 and a[2].shape == b[2].shape
    assert a[3].keys() == b[3].keys()
    for k, g in b[3].items():
        assert a[3][k].dtype == torch.float32
        assert float((a[3][k] - g).norm()) <= GRAD_RTOL * float(g.norm()) + 1e-12, k


def test_the_skeleton_pose_stays_float32_under_autocast():
    """The pose fed back on the bf16 path is the skeleton's in float32: its positions are the
    forward kinematics of its own rotations to float32 precision, not bf16's (mm at a metre)."""
    from onerig.data.features import joint_positions, joint_rotations
    from onerig.kinematics import forward_kinematics, local_from_global, sixd_to_matrix
    rig = load_rig("R2")
    torch.manual_seed(0)
    m = build("fe-moe", rig.num_joints, rig.selected_joints, rig.key_joints, **_skeleton(rig))
    x = torch.randn(8, m.mean.numel())
    with torch.no_grad(), fast.autocast("bf16"):
        pose = m.step(x[:, m.sl["P"]], x[:, m.sl["S"]], x[:, m.sl["V"]])["pose"]
    assert pose.dtype == torch.float32
    j, par = rig.num_joints, list(rig.parents)
    pos, rot = joint_positions(pose.double(), j), sixd_to_matrix(joint_rotations(pose.double(), j))
    fk, _ = forward_kinematics(par, torch.tensor(rig.offsets), local_from_global(par, rot), pos[:, 0])
    assert (pos - fk).abs().max() < 1e-5


def test_keep_masks_draw_like_the_float32_rollout():
    w = torch.zeros(5, 13, 1)
    for p in (0.0, 0.5, 1.0):
        g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        keep = fast.FastRollout.keep_masks(w, p, g1)
        ref = [(torch.rand(5, 1, generator=g2) < p).float() for _ in range(11)] if p > 0 else [torch.zeros(5, 1)] * 11
        assert torch.equal(keep, torch.stack(ref + [torch.zeros(5, 1)]))  # nothing fed back after the last frame
        assert torch.equal(g1.get_state(), g2.get_state())  # the generator moved on the same


@needs_bf16
def test_bf16_run_resumes_exactly(data_dir, tmp_path, monkeypatch):
    """The compiled bf16 path, mirroring test_models.test_resumed_run_continues_exactly."""
    monkeypatch.delenv(fast.NO_BF16_ENV, raising=False)
    kw = dict(epochs=3, window_fraction=0.5, ema=0.7, precision="bf16")
    straight = train(_cfg(data_dir, tmp_path / "a", **kw), progress=False)
    cut = _cfg(data_dir, tmp_path / "b", **kw)
    train(cut, progress=False, stop_after_epoch=1)
    assert load_checkpoint(tmp_path / "b" / "runs" / cut.run_name() / CHECKPOINT)["epoch"] == 1
    resumed = train(cut, progress=False)
    a, b = load_checkpoint(straight / CHECKPOINT), load_checkpoint(resumed / CHECKPOINT)
    assert json.loads(a["config"])["precision"] == "bf16"
    assert a["ema_updates"] == b["ema_updates"] == 3
    for part in ("model", "ema"):
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), (part, k)
            if a[part][k].is_floating_point():  # float32 master weights: what evaluates and exports
                assert a[part][k].dtype == torch.float32, k
    for k in ("optim", "gen", "torch_rng"):
        assert repr(a[k]) == repr(b[k])
    rows = (resumed / "loss.csv").read_text().splitlines()
    assert len(rows) == 4
    # and it trained: the same as a float32 run's first steps within bf16's rounding
    ref = load_checkpoint(train(_cfg(data_dir, tmp_path / "c", **{**kw, "precision": "fp32"}), progress=False)
                          / CHECKPOINT)
    h, h32 = json.loads(a["history"]), json.loads(ref["history"])
    assert [r["recon"] for r in h] == pytest.approx([r["recon"] for r in h32], rel=0.05)


def test_without_bf16_support_training_falls_back_to_float32(data_dir, tmp_path, monkeypatch):
    monkeypatch.setenv(fast.NO_BF16_ENV, "1")  # what a CPU without AMX or AVX512-BF16 reports
    assert not fast.bf16_supported() and fast.effective_precision("bf16") == "fp32"
    run = train(_cfg(data_dir, tmp_path / "a", precision="bf16"), progress=False)
    monkeypatch.delenv(fast.NO_BF16_ENV)
    ref = train(_cfg(data_dir, tmp_path / "b", precision="fp32"), progress=False)
    a, b = load_checkpoint(run / CHECKPOINT), load_checkpoint(ref / CHECKPOINT)
    assert json.loads(a["config"])["precision"] == "fp32"  # the run records what it trained in
    assert json.loads((run / "config.json").read_text())["train"]["precision"] == "fp32"
    for k in b["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k  # today's float32 step, bit for bit
    with pytest.raises(ValueError, match="unknown precision"):
        fast.effective_precision("fp16")


def test_an_interrupted_run_resumes_in_its_own_precision(data_dir, tmp_path, monkeypatch):
    # a run started in float32 (as every run before the precision field) goes on in float32
    # when resumed with bf16 asked for, and ends as the uninterrupted float32 run does
    monkeypatch.delenv(fast.NO_BF16_ENV, raising=False)
    straight = train(_cfg(data_dir, tmp_path / "a", epochs=2, precision="fp32"), progress=False)
    cut = _cfg(data_dir, tmp_path / "b", epochs=2, precision="fp32")
    train(cut, progress=False, stop_after_epoch=1)
    ck_path = tmp_path / "b" / "runs" / cut.run_name() / CHECKPOINT
    ck = load_checkpoint(ck_path)
    cfg = json.loads(ck["config"])
    del cfg["precision"]  # written before the field existed
    ck["config"] = json.dumps(cfg)
    torch.save(ck, ck_path)
    resumed = train(_cfg(data_dir, tmp_path / "b", epochs=2, precision="bf16"), progress=False)
    a, b = load_checkpoint(straight / CHECKPOINT), load_checkpoint(resumed / CHECKPOINT)
    assert json.loads(b["config"])["precision"] == "fp32"
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


def test_e0_trains_in_bf16(data_dir, tmp_path, monkeypatch):
    # the autoencoder's pretraining compiles nothing: autocast only, float32 loss and weights
    monkeypatch.delenv(fast.NO_BF16_ENV, raising=False)
    run = train(_cfg(data_dir, tmp_path, experiment="E0", precision="bf16"), progress=False)
    ck = load_checkpoint(run / CHECKPOINT)
    assert json.loads(ck["config"])["precision"] == fast.effective_precision("bf16")
    assert all(v.dtype == torch.float32 for v in ck["model"].values() if v.is_floating_point())
    m = json.loads((run / "metrics.json").read_text())
    assert m["final"]["val_recon"] < 10 and m["final"]["loss"] > 0


def test_precision_defaults_by_profile():
    assert TrainConfig(model="fe-moe").resolved().precision == "bf16"  # the core: 3840 steps
    assert TrainConfig(model="fe-lstm").resolved().precision == "bf16"
    assert TrainConfig(experiment="E0").resolved().precision == "bf16"
    assert TrainConfig(model="fs-moe", experiment="E4").resolved().precision == "fp32"  # 200 steps: compiling would not pay
    assert TrainConfig(experiment="E4").resolved().precision == "bf16"  # FE-MoE E4: 1,000 steps
    assert TrainConfig(model="fs-moe", experiment="E3").resolved().precision == "fp32"
    assert TrainConfig(experiment="E3").resolved().precision == "bf16"  # FE-MoE E3: 1,000 steps
    assert TrainConfig(profile="tiny").resolved().precision == "fp32"
    assert TrainConfig(profile="tiny", precision="bf16").resolved().precision == "bf16"
