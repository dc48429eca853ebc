"""One model -> one ONNX step graph (opset 17), checked against PyTorch with onnxruntime.

Inputs (raw features, batch dimension dynamic):
  phase [B, 2K], pose [B, 12J], control [B, 15K]   (+ h, c [layers, B, hidden] for LSTM MoGen)
Outputs:
  next_phase [B, 2K], next_pose [B, 12J], next_cost [B, 6K], gating [B, E]   (+ h_next, c_next)
The packed weights go in as they are stored (int8 with fp16 row scales, fp16 elsewhere) and are
dequantised in-graph by the same unpack_tensor as in PyTorch; onnxruntime folds those Cast/Mul
nodes into float32 constants when it loads the session, so runs compute in float32 with
exactly the weights the PyTorch model has. Normalisation is inside (the model's buffers).

Fused, not split into adapter + shared core: with int8 weights all 24 models fit the 60 MB
budget as fused graphs, and a split step would be three session runs per frame instead of
one (benchmarks/bench_runtime.ts prints the session-run overhead a split would add).

Uses the TorchScript-based exporter (torch.onnx.export(dynamo=False)): it needs no extra
dependency, handles nn.LSTM with external state, and gives plain opset-17 graphs.
"""
from __future__ import annotations

import io
import warnings

import numpy as np
import torch
from torch import nn

from onerig.errors import OneRigError
from onerig.models.omg import OMG
from onerig.train.checkpoint import unpack_tensor

OPSET = 17
TOLERANCE = 1e-5  # max abs difference onnxruntime vs PyTorch at export time, raw units


class ExportError(OneRigError):
    """A checkpoint or dataset cannot be exported, or its graph differs from PyTorch."""


def io_names(model: OMG) -> tuple[list[str], list[str]]:
    ins, outs = ["phase", "pose", "control"], ["next_phase", "next_pose", "next_cost", "gating"]
    if model.cfg.mogen == "lstm":
        ins, outs = ins + ["h", "c"], outs + ["h_next", "c_next"]
    return ins, outs


class StepGraph(nn.Module):
    """model.step over packed weights held as buffers (so they export in their stored types)."""

    def __init__(self, model: OMG, state: dict, scales: dict):
        super().__init__()
        self.keys = list(state)
        # the model's parameters and buffers become plain attributes, set from the packed
        # tensors on every forward (torch.func.functional_call does not trace)
        for k in self.keys:
            mod, name = _owner(model, k)
            mod._parameters.pop(name, None)
            mod._buffers.pop(name, None)
        object.__setattr__(self, "model", model)  # not a submodule: its tensors are ours
        for i, k in enumerate(self.keys):
            self.register_buffer(f"w{i}", state[k])
            if k in scales:
                self.register_buffer(f"s{i}", scales[k])

    def forward(self, phase, pose, control, h=None, c=None):
        for i, k in enumerate(self.keys):
            mod, name = _owner(self.model, k)
            setattr(mod, name, unpack_tensor(getattr(self, f"w{i}"), getattr(self, f"s{i}", None)))
        state = None if h is None else (h, c)
        out = self.model(phase, pose, control, state)
        res = out[:4]
        return res + tuple(out[4]) if h is not None else res


def _owner(model: nn.Module, key: str) -> tuple[nn.Module, str]:
    path, _, name = key.rpartition(".")
    return (model.get_submodule(path) if path else model), name


def example_inputs(model: OMG, x: np.ndarray) -> tuple[torch.Tensor, ...]:
    """Feature rows x [B, F] -> the graph's inputs (LSTM state: small random values)."""
    t = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
    sl = model.sl
    ins = (t[:, sl["P"]], t[:, sl["S"]], t[:, sl["V"]])
    if model.cfg.mogen == "lstm":
        g = torch.Generator().manual_seed(len(x))
        shape = (model.cfg.lstm_layers, len(x), model.cfg.hidden)
        ins += (0.1 * torch.randn(shape, generator=g), 0.1 * torch.randn(shape, generator=g))
    return ins


def export_step(model: OMG, state: dict, scales: dict, trace_x: np.ndarray, check_x: np.ndarray) -> bytes:
    """-> the ONNX bytes; raises ExportError if onnxruntime differs from PyTorch by > TOLERANCE
    on check_x (held-out feature rows [B, F], a different batch size than trace_x)."""
    import onnx
    import onnxruntime as ort

    graph = StepGraph(model.eval(), state, scales).eval()
    ins, outs = io_names(model)
    dyn = {n: {0: "batch"} for n in ins[:3] + outs[:4]}
    dyn.update({n: {1: "batch"} for n in ins[3:] + outs[4:]})
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(graph, example_inputs(model, trace_x), buf, input_names=ins, output_names=outs,
                          opset_version=OPSET, dynamic_axes=dyn, do_constant_folding=False, dynamo=False)
    data = buf.getvalue()
    onnx.checker.check_model(onnx.load_from_string(data))
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    feeds = example_inputs(model, check_x)
    with torch.no_grad():
        ref = graph(*feeds)
    got = sess.run(outs, {n: v.numpy() for n, v in zip(ins, feeds)})
    for name, r, g in zip(outs, ref, got):
        err = float(np.abs(r.numpy() - g).max())
        if not err <= TOLERANCE:
            raise ExportError(f"{name}: onnxruntime differs from PyTorch by {err:.2e} (> {TOLERANCE:.0e})")
    return data
