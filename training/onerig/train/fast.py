"""The fast training path (TrainConfig.precision "bf16"): the same rollout as
loop.rollout_window, in mixed precision and compiled into a few fused kernels per frame.

- bf16 matmuls (AMX where the CPU has it) under torch.autocast, with float32 master weights:
  the optimiser, its state, the checkpoint and everything that evaluates or exports stay
  float32. The losses and what the rollout feeds back stay float32 too: the decoded pose, the
  phase, the LSTM state between frames and the costs recomputed from the pose (arccos: its
  clamp at 1 - 1e-6 rounds to 1 in bf16, where the gradient is infinite).
- The weights are cast (and ExpertLinear's laid out as one [in, E*out] matrix) once per batch,
  not once per frame; their gradients from the window's frames are summed inside one graph.
- The window's frames are one torch.compile graph (one autograd node for the whole window
  instead of some 300 per frame). The frame is marked as a nested compile region, so it is
  compiled once and stamped out per frame: compile time is about one frame's, not twelve.
  The compiled code is cached on disk, so later runs of the same model and batch shape skip
  most of it; a new batch shape (a smaller last batch) compiles once more.

bf16 needs CPU support (AMX or AVX512-BF16, checked through torch); without it, or with the
environment variable ONERIG_NO_BF16=1 (what a CPU without it does, for tests), training
falls back to float32, today's path, unchanged.
"""
from __future__ import annotations

import contextlib
import os
import warnings

import torch
from torch import nn
from torch.nn import functional as F

from onerig.models.layers import ExpertLinear
from onerig.models.omg import OMG

# features.layout is an lru_cache of a pure function of the joint count: tracing through the
# cache (what dynamo does, and warns about) computes the same slices
warnings.filterwarnings("ignore", message="Dynamo detected a call to a `functools.lru_cache`")

PRECISIONS = ("bf16", "fp32")
NO_BF16_ENV = "ONERIG_NO_BF16"


def cpu_has_bf16() -> bool:
    """Whether this CPU runs bf16 matmuls natively (AMX tiles or AVX512-BF16), per torch."""
    cpu = torch.cpu
    native = any(getattr(cpu, f, lambda: False)() for f in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"))
    return native and torch.backends.mkldnn.is_available()


def bf16_supported() -> bool:
    """cpu_has_bf16(), unless ONERIG_NO_BF16 is set (to 1: treat this CPU as one without)."""
    return os.environ.get(NO_BF16_ENV, "0") in ("", "0") and cpu_has_bf16()


def effective_precision(precision: str, device: str = "cpu") -> str:
    """The precision a run asking for `precision` trains in here: bf16 falls back to fp32 on
    CPUs without bf16 support (and on CUDA devices without it: before Ampere)."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; known: {', '.join(PRECISIONS)}")
    if device == "cuda":
        return "bf16" if precision == "bf16" and torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if precision == "bf16" and bf16_supported() else "fp32"


def autocast(precision: str, device: str = "cpu"):
    """The autocast context of a precision on a device type (bf16: matmuls in bf16; fp32: none)."""
    if precision != "bf16":
        return contextlib.nullcontext()
    return torch.autocast(device, dtype=torch.bfloat16)


def prepared_weights(model: nn.Module) -> dict[str, torch.Tensor]:
    """The model's matmul weights in bf16, ExpertLinear's as the [in, E*out] matrix its forward
    multiplies by (the saved parameter keeps its [E, in, out] layout). Differentiable: the
    gradients reach the float32 parameters. Biases and the clustering layers' centres stay
    float32 (autocast casts a bias where a matmul adds it)."""
    out = {}
    for name, p in model.named_parameters():
        owner = model.get_submodule(name.rpartition(".")[0])
        if isinstance(owner, ExpertLinear) and name.endswith(".w"):
            e, i, o = p.shape
            out[name] = p.permute(1, 0, 2).reshape(i, e * o).to(torch.bfloat16)
        elif p.dim() == 2 and not name.startswith("cluster."):
            out[name] = p.to(torch.bfloat16)
    return out


class _Frame(nn.Module):
    """What one frame of loop.rollout_window feeds the next: the step and the fed-back inputs,
    as a module over the model so that torch.func.functional_call can run it with
    prepared_weights. The losses are not here: nothing of them feeds back, so FastRollout
    computes them once over the whole window (the same means), and the autoencoder's decode of
    every frame's latent is one [L*W, latent] batch instead of L small ones (a bf16 matmul of
    184 rows pays a fixed cost of some 25 us per call, and its weight gradient is a K = 184
    product; with all frames' rows it is one K = 2,208 product)."""

    def __init__(self, model: OMG):
        super().__init__()
        self.model = model

    def forward(self, phase, pose, control, state, tgt, keep):
        m, sl = self.model, self.model.sl
        with autocast("bf16", pose.device.type):
            out = m.step(phase, pose, control, state)
        # float32 from here on (the pose, phase and cost come out of denormalise in float32)
        p_out, pose_out, cost_out = out["phase"].float(), out["pose"].float(), out["cost"].float()
        reg = {k: v.float() for k, v in out["reg"].items()}
        ctrl = tgt[:, sl["V"]]
        fed = m.control_for(pose_out, ctrl)
        # the next frame's input: the model's own output where keep is 1, the data's where 0
        nxt = (keep * p_out + (1 - keep) * tgt[:, sl["P"]], keep * pose_out + (1 - keep) * tgt[:, sl["S"]],
               keep * fed + (1 - keep) * ctrl)
        state = out["state"]
        if state is not None:  # the LSTM's state goes on in float32
            state = tuple(s.float() for s in state)
        return (p_out, pose_out, cost_out, fed, out["z"]), reg, nxt, state


class FastRollout:
    """rollout_window(model, w, p_ar, gen, ae_weight, cost_weight) on the fast path, for one
    run's model (compiled on the first call; again for each new batch shape)."""

    def __init__(self, model: OMG, ae_weight: float = 0.0, cost_weight: float = 0.0, compile: bool = True):
        # drop what earlier runs in this process compiled: the graphs hold their models, and
        # torch.compile stops compiling a function after a few (recompile_limit) versions
        torch._dynamo.reset()
        self.model, self.ae_weight, self.cost_weight = model, ae_weight, cost_weight
        self.frame = _Frame(model)
        self.compiled = compile
        # fallback_random: random numbers (the VAE layer's sample) from torch's own generator, as
        # the float32 path draws them, instead of inductor's
        self._window_fn = (torch.compile(self._window, dynamic=False, fullgraph=True, options={"fallback_random": True})
                           if compile else self._window)
        frame = self.frame

        def run_frame(weights, phase, pose, control, state, tgt, keep):
            return torch.func.functional_call(frame, weights, (phase, pose, control, state, tgt, keep), strict=False)
        # the frame is compiled once and reused for every frame of the window; outside
        # torch.compile (compile=False) this is a plain call
        self._frame_fn = torch.compiler.nested_compile_region(run_frame)

    def _window(self, weights: dict, w: torch.Tensor, keep: torch.Tensor):
        m, sl = self.model, self.model.sl
        # copies: the frame's inputs must not be views of one another (a nested region's rule)
        phase, pose, control = w[:, 0, sl["P"]].clone(), w[:, 0, sl["S"]].clone(), w[:, 0, sl["V"]].clone()
        state = None
        if m.cfg.mogen == "lstm":
            state = m.mogen.initial_state(len(w), w)
        steps = w.shape[1] - 1
        reg, outs, poses_in = {}, [], []
        for t in range(steps):
            poses_in.append(pose)
            o, g, (phase, pose, control), state = self._frame_fn(weights, phase, pose, control, state,
                                                                 w[:, t + 1].clone(), keep[t])
            outs.append(o)
            for k, v in g.items():
                reg[k] = reg.get(k, 0.0) + v
        reg = {k: v / steps for k, v in reg.items()}
        # the losses over all frames at once: [W, L-1, ...], the means of rollout_window's
        # per-frame means (every frame has W rows)
        p_out, pose_out, cost_out, fed, z = (torch.stack(x, 1) for x in zip(*outs))
        tgt = w[:, 1:]
        recon = (F.mse_loss(m.normalise(p_out, "P"), m.normalise(tgt[..., sl["P"]], "P"))
                 + F.mse_loss(m.normalise(pose_out, "S"), m.normalise(tgt[..., sl["S"]], "S"))
                 + F.mse_loss(m.normalise(cost_out, "cost"), m.normalise(tgt[..., sl["cost"]], "cost"))) / 3
        if self.ae_weight:
            with autocast("bf16", z.device.type):
                ae = m.dec(z.flatten(0, 1))
            target = m.normalise(torch.stack(poses_in, 1), "S").flatten(0, 1)
            reg["ae"] = self.ae_weight * F.mse_loss(ae.float(), target)
        if self.cost_weight:
            c = sl["cost"].start - sl["V"].start  # the costs' offset inside X^V
            reg["cost"] = self.cost_weight * F.mse_loss(m.normalise(fed[..., c:], "cost"),
                                                        m.normalise(tgt[..., sl["cost"]], "cost"))
        return recon, reg, pose_out

    @staticmethod
    def keep_masks(w: torch.Tensor, p_ar: float, gen: torch.Generator | None) -> torch.Tensor:
        """[L-1, W, 1]: 1 where frame t+1's input is the model's own output. Drawn from gen as
        rollout_window draws them (one draw per fed-back frame, only when p_ar > 0), so a run's
        generator moves on the same on either path."""
        steps = w.shape[1] - 1
        keep = torch.zeros(steps, len(w), 1, dtype=w.dtype)
        if p_ar > 0:
            for t in range(steps - 1):  # nothing is fed back after the window's last frame
                keep[t] = (torch.rand(len(w), 1, generator=gen) < p_ar).to(w.dtype)
        return keep.to(w.device)  # drawn on the CPU's generator whatever the device: the same draws

    def __call__(self, w: torch.Tensor, p_ar: float, gen: torch.Generator | None):
        """-> (recon loss, reg losses, fake poses), as rollout_window."""
        keep = self.keep_masks(w, p_ar, gen)
        weights = {f"model.{k}": v for k, v in prepared_weights(self.model).items()}
        try:
            with torch._dynamo.config.patch(allow_rnn=True):  # trace nn.LSTM's ops instead of breaking the graph
                return self._window_fn(weights, w, keep)
        except Exception as e:  # noqa: BLE001 - e.g. no C++ compiler for inductor here
            if not self.compiled:
                raise
            warnings.warn(f"torch.compile failed ({type(e).__name__}: {e}); the fast path runs uncompiled")
            self.compiled, self._window_fn = False, self._window
            return self._window_fn(weights, w, keep)
