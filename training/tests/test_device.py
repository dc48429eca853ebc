"""Training on another device (TrainConfig.device, `--device cuda`): nothing of the step stays
on the CPU, and asking for a GPU where there is none is a one-line error before anything is
written.

Without a GPU here, the step runs on PyTorch's meta device, which checks devices as CUDA
does (a CPU tensor beside a device tensor is an error, a 0-d CPU scalar and CPU index tensors
are not) but computes nothing: a tensor left on the CPU anywhere in the step fails this test
as it would fail on a GPU."""
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from onerig.train.config import TrainConfig
from onerig.train.loop import _disc_step, batch_loss, on_cpu, setup

TRAINING = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(TRAINING)}
no_gpu = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")


@pytest.fixture(scope="module")
def data_dir(datasets):
    return datasets(("R1",), clips=8, frames=30)


@pytest.fixture
def meta_autocast(monkeypatch):
    """torch.autocast has no meta device type: the CPU's autocast stands in for the GPU's (only
    the device checks are under test)."""
    real = torch.autocast

    class Autocast(real):
        def __init__(self, device_type, *a, **k):
            super().__init__("cpu" if device_type == "meta" else device_type, *a, **k)
    monkeypatch.setattr(torch, "autocast", Autocast)


@pytest.mark.parametrize("model,experiment,skeleton", [
    ("fe-moe", "E1", True), ("fe-moe", "E0", False), ("fc-cat-vae-lstm", "E1", False),
    ("fc-in-rbf-moe", "E1", True), ("fs-moe", "E1", False)])
def test_the_training_step_runs_wholly_on_the_run_device(data_dir, tmp_path, meta_autocast, model, experiment,
                                                         skeleton):
    cfg = TrainConfig(model=model, rig="R1", experiment=experiment, profile="tiny", data=str(data_dir),
                      runs=str(tmp_path / "runs"), skeleton=skeleton, cost_weight=1.0, ema=0.99,
                      precision="fp32").resolved()
    r = setup(cfg, None, device="meta")
    assert r.train_x.is_meta and r.val_x.is_meta and all(p.is_meta for p in r.model.parameters())
    poses = r.train_x.reshape(-1, r.train_x.shape[-1])[:, r.model.sl["S"]] if experiment == "E0" else None
    # autoregressive (p 0.5): the model's own pose, phase and recomputed costs are fed back
    loss, recon, reg, w, fakes, _ = batch_loss(r, torch.arange(4), 0.5, poses)
    assert loss.is_meta and recon.is_meta and all(v.is_meta for v in reg.values())
    r.opt.zero_grad(set_to_none=True)
    loss.backward()
    grads = [p.grad for p in r.params]
    assert grads and all(g is not None and g.is_meta for g in grads)
    r.ema.update_parameters(r.model)
    if r.disc is not None:
        d = _disc_step(r.model, r.disc, r.dopt, w, fakes.detach(), r.gen)
        assert d["disc"].is_meta and d["adv"].is_meta


def test_a_checkpoint_is_moved_to_the_cpu_and_a_cpu_one_is_not_copied():
    t = torch.ones(3)
    ck = {"model": {"w": t}, "optim": {"state": {0: {"step": torch.tensor(1.0)}}, "groups": [[0, 1]]}, "epoch": 2}
    out = on_cpu(ck)
    assert out["model"]["w"] is t and out["epoch"] == 2 and out["optim"]["groups"] == [[0, 1]]
    # a tensor on another device is copied to the CPU (torch's meta device has no data to copy,
    # so the copy is seen by the call it makes)
    calls = []

    class Elsewhere(torch.Tensor):
        def cpu(self):
            calls.append(1)
            return torch.zeros(self.shape)
    moved = on_cpu({"a": [torch.ones(2).as_subclass(Elsewhere)]})
    assert calls == [1] and isinstance(moved["a"], list) and torch.equal(moved["a"][0], torch.zeros(2))


@no_gpu
def test_device_cuda_without_a_gpu_is_a_one_line_error_and_writes_nothing(data_dir, tmp_path):
    runs = tmp_path / "runs"
    r = subprocess.run([sys.executable, "-m", "onerig", "train", "--device", "cuda", "--profile", "tiny",
                        "--data", str(data_dir), "--runs", str(runs)], env=ENV, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().count("\n") == 0 and "R1-fe-moe-E1-tiny-s2021: --device cuda" in r.stderr
    assert "Traceback" not in r.stderr and not runs.exists()


@no_gpu
def test_grid_on_cuda_without_a_gpu_stops_before_any_run(data_dir, tmp_path):
    """A local Ray instance without a GPU would hold the runs' tasks forever: refused at once."""
    runs = tmp_path / "runs"
    r = subprocess.run([sys.executable, "-m", "onerig", "grid", "--profile", "tiny", "--device", "cuda",
                        "--gpus-per-run", "0.25", "--only", "R1-fe-moe-E0-*", "--data", str(data_dir), "--runs",
                        str(runs), "--out", "", "--cpus", "1"], env=ENV, capture_output=True, text=True, timeout=180)
    assert r.returncode == 2, r.stderr
    assert "grid: --device cuda, but Ray finds no GPU on this machine" in r.stderr and "Traceback" not in r.stderr
    assert not runs.exists() or not any(runs.iterdir())


def test_the_rotation_helpers_build_their_constants_on_the_input_device():
    """rotvec_to_matrix's, rotation_between's and clavicle_swing's fallback axes are made on
    the device of their inputs (the meta device checks devices as CUDA does)."""
    from onerig import kinematics as k
    v = torch.zeros(4, 3, device="meta")
    assert k.rotvec_to_matrix(v).device.type == "meta"
    assert k.rotation_between(v, v).device.type == "meta"
    assert k.clavicle_swing(v, v, v, v, v, 0.4).device.type == "meta"
