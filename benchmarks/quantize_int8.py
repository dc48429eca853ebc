"""An int8 version of a shipped step graph, to measure what onnxruntime's quantised matmuls buy.

    PYTHONPATH=training python3 benchmarks/quantize_int8.py [MODEL_ID ...] [--out runs-int8]

For each model of public/models/ (default R1-fe-moe-E1): onnxruntime folds the graph's in-graph
dequantisation (ORT_ENABLE_BASIC, saved), each Gemm with a constant weight becomes MatMul + Add
(the dynamic quantiser handles MatMul), then onnxruntime.quantization.quantize_dynamic makes
every MatMul a DynamicQuantizeLinear + MatMulInteger (int8 weights, per tensor; activations
quantised to uint8 at run time). Writes OUT/MODEL-int8.onnx (the out folder is gitignored: runs-*).
The shipped files and the manifest are not touched; benchmarks/bench_int8.ts measures the speed
and the closed-loop quality of the result, benchmarks/bench_browser.mjs --variant its batch curve.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import helper, numpy_helper
from onnxruntime.quantization import QuantType, quantize_dynamic

ROOT = Path(__file__).resolve().parents[1]


def gemm_to_matmul(model: onnx.ModelProto) -> int:
    """Gemm(x, W, b) with transB=1 and a constant W -> MatMul(x, W^T) + b, in place; returns how many."""
    inits = {t.name: t for t in model.graph.initializer}
    nodes, changed = [], 0
    for n in model.graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        plain = attrs.get("transA", 0) == 0 and attrs.get("alpha", 1.0) == 1.0 and attrs.get("beta", 1.0) == 1.0
        if n.op_type != "Gemm" or n.input[1] not in inits or not plain or len(n.input) < 3:
            nodes.append(n)
            continue
        w = numpy_helper.to_array(inits[n.input[1]])
        if attrs.get("transB", 0):
            w = w.T
        wt = numpy_helper.from_array(np.ascontiguousarray(w), f"{n.input[1]}_mm")
        model.graph.initializer.append(wt)
        mid = f"{n.output[0]}_mm"
        nodes.append(helper.make_node("MatMul", [n.input[0], wt.name], [mid], name=f"{n.name}_mm"))
        nodes.append(helper.make_node("Add", [mid, n.input[2]], [n.output[0]], name=f"{n.name}_add"))
        changed += 1
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    used = {i for n in model.graph.node for i in n.input}
    keep = [t for t in model.graph.initializer if t.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep)
    return changed


def quantize(model_id: str, out: Path) -> Path:
    src = ROOT / "public" / "models" / f"{model_id}.onnx"
    if not src.is_file():
        print(f"{src}: no such model file (public/models/ has the shipped step graphs)", file=sys.stderr)
        raise SystemExit(2)
    out.mkdir(parents=True, exist_ok=True)
    dst = out / f"{model_id}-int8.onnx"
    with tempfile.TemporaryDirectory() as tmp:
        folded = Path(tmp) / "folded.onnx"
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC  # folds the int8 -> float dequantisation
        so.optimized_model_filepath = str(folded)
        ort.InferenceSession(str(src), so, providers=["CPUExecutionProvider"])
        model = onnx.load(str(folded))
        n = gemm_to_matmul(model)
        plain = Path(tmp) / "matmul.onnx"
        onnx.save(model, str(plain))
        part = Path(tmp) / "int8.onnx"
        quantize_dynamic(str(plain), str(part), weight_type=QuantType.QInt8, per_channel=False, op_types_to_quantize=["MatMul"])
        part.replace(dst)  # whole or not at all
    print(f"{dst}: {dst.stat().st_size / 1e6:.2f} MB ({n} Gemm as MatMul; every MatMul int8), from {src.name} ({src.stat().st_size / 1e6:.2f} MB)")
    return dst


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="*", default=["R1-fe-moe-E1"])
    p.add_argument("--out", type=Path, default=ROOT / "runs-int8")
    a = p.parse_args(argv)
    for m in a.models:
        quantize(m, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
