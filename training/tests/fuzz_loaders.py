"""Property-based fuzzing of every Python loader: rig JSON, BVH, glTF, GLB, packed checkpoints.

Inputs are Hypothesis-drawn mutations of real files: the bundled rigs, the BVH/glTF/GLB that the
project's exporters write from them, the public sample rigs in tests/fixtures (a CMU BVH, Khronos'
RiggedFigure .gltf + .bin, and a .glb packed from that pair here), and tiny packed checkpoints
written the way `pack` writes them (the long profile adds two shipped ones). Mutations:
truncations, byte flips and insertions, huge numbers, NaN/Inf, parent cycles, deep nesting, wrong
types, missing and renamed keys, wrong tensor shapes and dtypes, pickled code.

The contract, for every input: the loader returns a valid result (a rig with finite offsets and
rest positions whose parents form a tree listed parents-first, with every role; a model whose
weights are finite), or it raises the project's error for that loader (RigError, CheckpointError)
with one line that names the file. Anything else is a failure: another exception, an input that
runs over TIME_LIMIT seconds, pickled code that ran.

Fast profile: tests/test_fuzz_loaders.py, part of pytest (seconds). Long profile, which prints the
counts per loader and writes nothing else (its inputs live in a temporary folder):
    cd training && PYTHONPATH=$PWD python3 tests/fuzz_loaders.py --inputs 10000
"""
from __future__ import annotations

import argparse
import copy
import io
import json
import math
import shutil
import signal
import struct
import sys
import tempfile
import time
import warnings
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from onerig.rigs import BUILTIN, RIG_DIR, ROT_AXES, TRANS_AXES, RigError, load_rig
from onerig.rigs.exporters import export_bvh, export_gltf
from onerig.rigs.importers import import_rig
from onerig.rigs.roles import missing_roles
from onerig.train.checkpoint import CheckpointError, load_model, read_packed, shared_prefixes, unpack_state
from onerig.models import build
from onerig.models.omg import OMG, OMGConfig
from onerig.train.pack import pack_tensor

FIXTURES = Path(__file__).resolve().parent / "fixtures"
SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints"
# Per input: CPU seconds (what a hang or a blow-up spends; other processes on the machine do not
# count) and wall seconds (a read that blocks spends no CPU). A shipped checkpoint takes 0.3 s.
TIME_LIMIT = 5.0
WALL_LIMIT = 60.0
CKPT_LIMIT = 16_000_000  # bytes: a mutation that would write a bigger checkpoint keeps the base


# ---- outcomes ---------------------------------------------------------------------------------
class Failure(AssertionError):
    """An input broke the contract (the message says how)."""


class InputTimeout(BaseException):
    """Raised by the per-input alarms; a BaseException, so a loader's `except Exception` cannot
    swallow it."""


@contextmanager
def time_limit(cpu: float = TIME_LIMIT, wall: float = WALL_LIMIT):
    """Every input runs under two alarms (main thread only): a hang is a failure, not a stuck run.
    An alarm that fires inside a callback whose exceptions Python ignores (a gc callback) still
    fails the input when the block ends."""
    fired = []

    def on_alarm(signum, _frame):
        fired.append(f"over {cpu} s of CPU" if signum == signal.SIGPROF else f"over {wall} s")
        raise InputTimeout(fired[-1])

    old = {s: signal.signal(s, on_alarm) for s in (signal.SIGPROF, signal.SIGALRM)}
    signal.setitimer(signal.ITIMER_PROF, cpu)
    signal.setitimer(signal.ITIMER_REAL, wall)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_PROF, 0)
        signal.setitimer(signal.ITIMER_REAL, 0)
        for s, handler in old.items():
            signal.signal(s, handler)
    if fired:
        raise InputTimeout(fired[0])


def outcome(call: Callable, check: Callable, error: type, names: tuple[str, ...]) -> str:
    """"accepted" (call() returned and check(result) passed) or "rejected" (it raised `error`
    with one line naming one of `names`); raises Failure otherwise. A warning is a failure too:
    the CLI would print it to stderr beside its one line."""
    try:
        with time_limit(), warnings.catch_warnings(record=True) as warned:
            warnings.simplefilter("always")
            try:
                result = call()
            finally:
                if warned:
                    w = warned[0]
                    raise Failure(f"{w.category.__name__} at {Path(w.filename).name}:{w.lineno}: {w.message}")
    except Failure:
        raise
    except error as e:
        msg = str(e)
        if len(msg.splitlines()) != 1 or not any(n in msg for n in names):
            raise Failure(f"{type(e).__name__} is not one line naming {names}: {msg!r}") from None
        return "rejected"
    except InputTimeout as e:
        raise Failure(f"hang: {e}") from None
    except Exception as e:
        raise Failure(f"{type(e).__name__} instead of {error.__name__}: {e}") from e
    try:
        with time_limit():
            check(result)
    except InputTimeout as e:
        raise Failure(f"checking the result: hang: {e}") from None
    except Failure:
        raise
    except Exception as e:
        raise Failure(f"the result fails its check: {type(e).__name__}: {e}") from e
    return "accepted"


def check_rig(rig) -> None:
    """What a returned Rig promises: a tree listed parents-first, finite geometry, sane DOF,
    every required role on a joint of the rig."""
    J = rig.num_joints
    par, off = rig.parents, rig.offsets
    ok = (J >= 1 and len(set(rig.joint_names)) == J and all(isinstance(n, str) and n for n in rig.joint_names)
          and par.shape == (J,) and par[0] == -1 and all(0 <= par[j] < j for j in range(1, J))
          and off.shape == (J, 3) and np.isfinite(off).all())
    if not ok:
        raise Failure(f"rig {rig.name!r}: parents/offsets are not a finite tree listed parents-first")
    with np.errstate(all="ignore"):
        geometry = np.isfinite(rig.rest_positions()).all() and np.isfinite(rig.bone_lengths).all() \
            and np.isfinite(rig.height) and rig.avg_bone_length > 0
    if not geometry:
        raise Failure(f"rig {rig.name!r}: rest positions or bone lengths are not finite")
    for d in rig.dofs:
        if not (0 <= d.joint < J and d.axis in ROT_AXES + TRANS_AXES and math.isfinite(d.lo)
                and math.isfinite(d.hi) and d.lo <= d.hi and (d.is_rotation or par[d.joint] == -1)):
            raise Failure(f"rig {rig.name!r}: bad DOF {d}")
    if missing_roles(rig.roles):
        raise Failure(f"rig {rig.name!r}: missing roles {missing_roles(rig.roles)}")
    for r, v in rig.roles.items():
        if not all(n in rig.joint_names for n in (v if r == "spine" else [v])):
            raise Failure(f"rig {rig.name!r}: role {r} names no joint of the rig")


def check_model(model) -> None:
    """A loaded model: every weight and buffer finite, the normalisation's std positive."""
    for k, v in list(model.state_dict().items()):
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise Failure(f"model tensor {k} is not finite")
    if not (model.std > 0).all():
        raise Failure("model std is not positive")


def check_packed(result) -> None:
    """read_packed's result builds the model it describes (what export does with it)."""
    cfg, state, scales = result
    model = OMG(OMGConfig(**cfg))
    model.load_state_dict(unpack_state(state, scales))
    check_model(model)


# ---- mutations of bytes and text --------------------------------------------------------------
# Tokens that break parsers: non-finite and huge numbers (the last ones are over Python's 4300
# digit limit for int()), digits int() refuses, structure words, control characters.
NASTY = ["nan", "NaN", "-nan", "inf", "-inf", "Infinity", "-Infinity", "1e400", "-1e400", "1e308",
         "-1e308", "1e-400", "5e-324", "-0", "0", "1", "-1", "9" * 400, "9" * 5000, "-" + "9" * 5000,
         "\u00b2", "\u0663", "1_0", "0x1F", "", " ", "{", "}", "[", "]", '"', ",", ":", "null", "true",
         "ROOT", "JOINT", "End Site", "OFFSET", "CHANNELS", "MOTION", "HIERARCHY", "\x00", "\r", "\n",
         "\u2028", "\x85", "\ufeff", "\u00e9", "\udcff"]
NASTY_BYTES = [t.encode("utf-8", "surrogatepass") for t in NASTY] + [b"\xff\xfe", b"\xc3", b"\x80" * 3]


@st.composite
def mutated_bytes(draw, data: bytes, max_ops: int = 3) -> bytes:
    """1..max_ops of: truncate, overwrite a byte, insert bytes, delete or duplicate a range."""
    for _ in range(draw(st.integers(1, max_ops))):
        op = draw(st.sampled_from(["truncate", "flip", "insert", "delete", "duplicate"]))
        i = draw(st.integers(0, len(data)))
        if op == "truncate":
            data = data[:i]
        elif op == "flip" and i < len(data):
            data = data[:i] + bytes([draw(st.integers(0, 255))]) + data[i + 1:]
        elif op == "insert":
            data = data[:i] + draw(st.one_of(st.sampled_from(NASTY_BYTES), st.binary(max_size=8))) + data[i:]
        else:
            j = draw(st.integers(i, min(len(data), i + 64)))
            data = data[:i] + data[j:] if op == "delete" else data[:j] + data[i:j] + data[j:]
    return data


# ---- mutations of JSON trees ------------------------------------------------------------------
SPECIAL_NUMBERS = [0, -1, 1, 2, 3, 2**31, -2**31, 2**63, 2**64, 10**400, -10**400, 1e308, -1e308, 1.7e308,
                   5e-324, 1e-300, 0.5, -0.0, float("nan"), float("inf"), float("-inf"), True, False]
numbers = st.one_of(st.sampled_from(SPECIAL_NUMBERS), st.integers(-3, 64), st.integers(), st.floats())
json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=12), st.sampled_from(NASTY)),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=8)
NEST = "\x00nest\x00"  # a placeholder string that dumps() turns into a deeply nested array


def _paths(doc) -> list[tuple]:
    """[(container, key)] for every value of a JSON tree below its root (a fixed order)."""
    out, stack = [], [doc]
    while stack:
        c = stack.pop()
        items = c.items() if isinstance(c, dict) else enumerate(c) if isinstance(c, list) else ()
        for k, v in items:
            out.append((c, k))
            if isinstance(v, (dict, list)):
                stack.append(v)
    return out


@st.composite
def mutated_tree(draw, base, max_ops: int = 4):
    """A deep copy of a JSON tree with 1..max_ops mutations: delete, replace by any JSON value or a
    special number (small integers make parent/child/index cycles), change type, scale a number
    (overflow), duplicate, rename a key, copy another subtree here, nest deeply."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, max_ops))):
        paths = _paths(doc)
        if not paths or draw(st.integers(0, 40)) == 0:
            doc = draw(st.one_of(json_values, st.just([doc])))  # the root itself
            continue
        c, k = draw(st.sampled_from(paths))
        v = c[k]
        op = draw(st.sampled_from(["delete", "replace", "number", "number", "type", "scale", "duplicate",
                                   "rename", "copy", "nest"]))
        if op == "delete":
            del c[k]
        elif op == "replace":
            c[k] = draw(json_values)
        elif op == "number":
            c[k] = draw(numbers)
        elif op == "type":
            c[k] = draw(st.sampled_from([str(v)[:50], [v], {"v": v}, None, True, len(str(v))]))
        elif op == "scale" and isinstance(v, (int, float)):
            try:
                c[k] = v * draw(st.sampled_from([1e300, 1e12, -1.0, 0.0, 1e-300, 10**300]))
            except OverflowError:
                pass
        elif op == "duplicate" and isinstance(c, list):
            c.insert(k, copy.deepcopy(v))
        elif op == "rename" and isinstance(c, dict):
            new = draw(st.one_of(st.text(max_size=8), st.sampled_from(list(c))))
            c[new] = c.pop(k)
        elif op == "copy":
            oc, ok = draw(st.sampled_from(paths))
            c[k] = copy.deepcopy(oc[ok])
        elif op == "nest":
            c[k] = [NEST, draw(st.integers(1, 3000)), v]
    return doc


def dumps(doc) -> bytes:
    """JSON text of a mutated tree (NaN/Infinity as Python writes them), deep nests expanded."""
    nests = []

    def walk(v):  # a later mutation may have changed a placeholder's depth: then it stays a list
        if isinstance(v, list) and len(v) == 3 and v[0] == NEST and type(v[1]) is int and 1 <= v[1] <= 3000:
            nests.append((v[1], walk(v[2])))
            return f"{NEST}{len(nests) - 1}"
        if isinstance(v, list):
            return [walk(x) for x in v]
        if isinstance(v, dict):
            return {k: walk(x) for k, x in v.items()}
        return v

    text = _json(walk(doc))
    for i, (depth, inner) in reversed(list(enumerate(nests))):
        text = text.replace(json.dumps(f"{NEST}{i}"), "[" * depth + _json(inner) + "]" * depth)
    return text.encode()


def _json(v) -> str:
    try:
        return json.dumps(v)
    except ValueError:  # an integer over the 4300 digit limit (scaled many times): the text has a null
        return "null"


@st.composite
def mutated_json_file(draw, base: dict) -> bytes:
    """A JSON file: a mutated tree, its text mutated as bytes, or both."""
    how = draw(st.sampled_from(["tree", "tree", "bytes", "both"]))
    data = dumps(draw(mutated_tree(base)) if how != "bytes" else base)
    return draw(mutated_bytes(data)) if how != "tree" else data


# ---- BVH ----------------------------------------------------------------------------------------
NEST_NAMES = ["n", "LeftHand", "LeftForeArm", "LeftArm", "Spine", "Head", "Neck", "RightFoot", "LeftUpLeg",
              "Hips", "LeftToe", "RightHandIndex", "HeadTop_End"]
BVH_LINES = ["ROOT r", "JOINT j", "End Site", "{", "}", "OFFSET 0 1 0", "OFFSET 1e308 1e308 1e308",
             "CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 9999999999999999999 Xrotation",
             "CHANNELS \u00b2 Xrotation Yrotation", "MOTION", "HIERARCHY", "JOINT", "OFFSET nan 0 0"]


@st.composite
def mutated_bvh(draw, text: str) -> bytes:
    """A BVH file with 1..4 line or token edits (delete, duplicate, swap, replace a token, insert a
    line, nest thousands of joints, scale every OFFSET), then maybe byte mutations."""
    lines = text.split("\n")
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["delete", "duplicate", "swap", "token", "token", "insert", "nest", "scale"]))
        if op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "token":
            words = lines[i].split()
            if words:
                words[draw(st.integers(0, len(words) - 1))] = draw(st.one_of(st.sampled_from(NASTY), st.text(max_size=8)))
                lines[i] = " ".join(words)
        elif op == "insert":
            lines.insert(i, draw(st.one_of(st.sampled_from(BVH_LINES), st.text(max_size=20))))
        elif op == "nest":  # a chain of n joints (deep nesting, many joints), named as a body part or not
            n = draw(st.integers(1, 3000))
            name = draw(st.sampled_from(NEST_NAMES))
            body = [f"JOINT {name}{k}\n{{\nOFFSET 0 0.01 0\nCHANNELS 3 Zrotation Xrotation Yrotation" for k in range(n)]
            lines[i:i] = body + ["}"] * n
        elif op == "scale":
            f = draw(st.sampled_from(["1e300", "1e-300", "-1", "0", "1e200"]))
            lines = [" ".join([w[0]] + [f"{float(x) * float(f)!r}" for x in w[1:]])
                     if len(w := ln.split()) == 4 and w[0] == "OFFSET" and _floats(w[1:]) else ln for ln in lines]
        if not lines:
            lines = [""]
    data = "\n".join(lines).encode("utf-8", "surrogatepass")
    return draw(mutated_bytes(data)) if draw(st.booleans()) else data


def _floats(words: list[str]) -> bool:
    try:
        [float(w) for w in words]
        return True
    except ValueError:
        return False


# ---- GLB ------------------------------------------------------------------------------------------
GLB_JSON, GLB_BIN = 0x4E4F534A, 0x004E4942


def glb_bytes(chunks: list[tuple[int, bytes]], version: int = 2, magic: bytes = b"glTF",
              lengths: dict | None = None, total: int | None = None) -> bytes:
    """The GLB container: 12-byte header, then (length, type, data padded to 4 bytes) chunks.
    `lengths` {chunk index: declared length} and `total` overwrite the true lengths."""
    body = b""
    for i, (kind, data) in enumerate(chunks):
        pad = b" " if kind == GLB_JSON else b"\0"
        declared = (lengths or {}).get(i, len(data))
        body += struct.pack("<II", declared, kind) + data + pad * (-len(data) % 4)
    return struct.pack("<4sII", magic, version, 12 + len(body) if total is None else total) + body


def glb_parts(data: bytes) -> tuple[dict, bytes]:
    """(JSON document, BIN chunk) of a well-formed GLB."""
    off, doc, binary = 12, None, b""
    while off + 8 <= len(data):
        size, kind = struct.unpack_from("<II", data, off)
        chunk = data[off + 8: off + 8 + size]
        doc, binary = (json.loads(chunk), binary) if kind == GLB_JSON else (doc, chunk)
        off += 8 + ((size + 3) & ~3)
    return doc, binary


@st.composite
def mutated_glb(draw, base: tuple[dict, bytes]) -> bytes:
    """A GLB with its JSON chunk mutated (tree or text), its BIN chunk cut or flipped, chunks
    dropped, swapped, repeated or added, header and chunk lengths lied about, then maybe bytes."""
    doc, binary = base
    text = draw(mutated_json_file(doc)) if draw(st.booleans()) else dumps(doc)
    if draw(st.booleans()):
        binary = draw(mutated_bytes(binary))
    chunks = [(GLB_JSON, text), (GLB_BIN, binary)]
    op = draw(st.sampled_from(["none", "drop", "swap", "repeat", "add"]))
    if op == "drop":
        del chunks[draw(st.integers(0, 1))]
    elif op == "swap":
        chunks.reverse()
    elif op == "repeat":
        chunks.append(chunks[draw(st.integers(0, 1))])
    elif op == "add":
        chunks.insert(draw(st.integers(0, 2)), (draw(st.integers(0, 2**32 - 1)), draw(st.binary(max_size=16))))
    lie = st.one_of(st.sampled_from([0, 1, 2**31, 2**32 - 1]), st.integers(0, 2**32 - 1), st.integers(0, 80000))
    lengths = draw(st.dictionaries(st.integers(0, len(chunks) - 1), lie, max_size=2))
    total = draw(st.one_of(st.none(), lie))
    version = draw(st.sampled_from([2, 2, 2, 1, 3, 0, 2**32 - 1]))
    magic = draw(st.sampled_from([b"glTF"] * 8 + [b"gltf", b"\0\0\0\0"]))
    data = glb_bytes(chunks, version, magic, lengths, total)
    return draw(mutated_bytes(data)) if draw(st.integers(0, 3)) == 0 else data


# ---- packed checkpoints -------------------------------------------------------------------------
class Payload:
    """Pickled code: unpickling it opens (creates) `marker` for writing. Loading a checkpoint
    with weights_only=True must refuse it before it runs."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


@dataclass
class Packed:
    """A base checkpoint: its dict, and for an E3 model the (name, dict) of its core's source."""
    name: str
    ck: dict
    source: tuple[str, dict] | None = None


def tiny_packed(kind: str, seed_: int = 0, rig: str = "R4") -> dict:
    """A small random model of `kind`, packed the way `pack` packs a run (int8 + fp16 row scales)."""
    torch.manual_seed(seed_)
    r = load_rig(rig)
    kind, _, opt = kind.partition("+")
    extra = {"skeleton": True, "parents": r.parents.tolist(), "offsets": r.offsets.tolist()} if opt == "skeleton" else {}
    m = build(kind, r.num_joints, r.selected_joints, r.key_joints, latent=64, hidden=64, cost_hidden=16,
              cost_out=16, clusters=8, experts=2, gate_hidden=16, lstm_layers=1, **extra)
    m.std.uniform_(0.5, 2.0)
    state, scales = {}, {}
    for k, v in m.state_dict().items():
        state[k], s = pack_tensor(k, v)
        if s is not None:
            scales[k] = s
    return {"model_config": json.dumps(m.cfg.to_dict()), "train_config": json.dumps({"rig": rig, "experiment": "E1"}),
            "core_from": "", "commit": "", "state": state, "scales": scales}


def tiny_e3(source: dict, name: str) -> dict:
    """An E3 checkpoint over `source`: its frozen core is left out and found in `name`.pt."""
    cfg = json.loads(source["model_config"])
    keep = lambda d: {k: v for k, v in d.items() if not k.startswith(shared_prefixes(cfg))}  # noqa: E731
    return {**source, "train_config": json.dumps({"rig": "R4", "experiment": "E3"}), "core_from": name,
            "state": keep(source["state"]), "scales": keep(source["scales"])}


def checkpoint_bases(shipped: bool) -> list[Packed]:
    bases = [Packed(k, tiny_packed(k)) for k in ("fe-moe", "fs-moe", "fc-cat-rbf-moe", "fe-lstm", "fe-moe+skeleton")]
    bases.append(Packed("fe-moe-E3", tiny_e3(bases[0].ck, "tiny-source"), ("tiny-source", bases[0].ck)))
    if shipped:  # an E3 and its source as shipped (0.3 s a load)
        load = lambda n: torch.load(SHIPPED / f"{n}.pt", weights_only=True)  # noqa: E731
        src = "R1-fe-moe-E1-cpu-s2021"
        bases += [Packed(src, load(src)), Packed("R2-fe-moe-E3-cpu-s2021", load("R2-fe-moe-E3-cpu-s2021"), (src, load(src)))]
    return bases


def _save(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


@st.composite
def mutated_tensor(draw, v):
    """A tensor with the wrong shape or dtype, NaN/Inf/huge values, or not a tensor at all."""
    op = draw(st.sampled_from(["shape", "dtype", "value", "value", "empty", "other"]))
    if op == "shape":
        return draw(st.sampled_from([v.flatten(), v.unsqueeze(0), v[..., :-1] if v.dim() else v, v.T if v.dim() == 2 else v,
                                     torch.cat([v, v]) if v.dim() else v.repeat(2)]))
    if op == "dtype":
        return v.to(draw(st.sampled_from([torch.float64, torch.int64, torch.bool, torch.complex64, torch.uint8,
                                          torch.float16, torch.bfloat16, torch.int8])))
    if op == "empty":
        return v.new_empty((0,))
    if op == "other":
        return draw(json_values)
    v = v.clone()
    if v.numel():
        i = draw(st.integers(0, v.numel() - 1))
        if v.is_floating_point():
            v.view(-1)[i] = draw(st.sampled_from([float("nan"), float("inf"), float("-inf"), 1e38, -1e38, 0.0, 6e4]))
        else:
            info = torch.iinfo(v.dtype) if v.dtype != torch.bool else None
            v.view(-1)[i] = draw(st.integers(info.min, info.max)) if info else draw(st.booleans())
    return v


@st.composite
def mutated_checkpoint_dict(draw, ck: dict, marker: Path):
    """1..3 edits of a packed checkpoint's dict: keys dropped or replaced by wrong types, its
    configs' JSON mutated, core_from pointed elsewhere, state/scales tensors mutated, dropped,
    renamed or added, pickled code, or a top level that is not a dict."""
    ck = {**ck, "state": dict(ck["state"]), "scales": dict(ck["scales"])}
    weird = st.one_of(json_values, st.builds(Payload, st.just(marker)),
                      st.sampled_from([b"bytes", (1, 2), {1, 2}, 1j, torch.zeros(3), torch.tensor(float("nan"))]))
    for _ in range(draw(st.integers(1, 3))):
        if not isinstance(ck, dict):
            break
        op = draw(st.sampled_from(["drop", "replace", "config", "config", "config-text", "core_from", "tensor",
                                   "tensor", "tensor", "keys", "top"]))
        if op == "drop" and ck:
            del ck[draw(st.sampled_from(sorted(ck, key=str)))]
        elif op == "replace" and ck:
            ck[draw(st.sampled_from(sorted(ck, key=str)))] = draw(weird)
        elif op in ("config", "config-text") and isinstance(ck.get("model_config"), str):
            key = draw(st.sampled_from(["model_config", "model_config", "train_config"]))
            if not isinstance(ck.get(key), str):
                continue
            try:
                text = ck[key].encode("utf-8", "surrogatepass") if op == "config-text" else dumps(draw(mutated_tree(json.loads(ck[key]))))
            except (ValueError, RecursionError):  # an earlier edit broke or deeply nested it: edit as text
                text = ck[key].encode("utf-8", "surrogatepass")
                op = "config-text"
            ck[key] = (draw(mutated_bytes(text)) if op == "config-text" else text).decode("utf-8", "replace")
        elif op == "core_from":
            ck["core_from"] = draw(st.one_of(st.sampled_from(["", "tiny-source", "input", "missing", "../tiny-source",
                                                             "a/b", ".", "..", "/", "R1-fe-moe-E1-cpu-s2021"]),
                                             st.text(max_size=12), weird))
        elif op in ("tensor", "keys"):
            part = draw(st.sampled_from(["state", "state", "scales"]))
            d = ck.get(part)
            if not isinstance(d, dict) or not d:
                continue
            d = ck[part] = dict(d)
            k = draw(st.sampled_from(sorted(d, key=str)))
            if op == "tensor" and isinstance(d[k], torch.Tensor):
                d[k] = draw(mutated_tensor(d[k]))
            else:
                how = draw(st.sampled_from(["drop", "rename", "add"]))
                if how == "drop":
                    del d[k]
                elif how == "rename":
                    new = draw(st.one_of(st.text(max_size=12), st.sampled_from(sorted(d, key=str))))
                    d[new] = d.pop(k)
                else:
                    d[draw(st.one_of(st.text(max_size=12), st.sampled_from(sorted(d, key=str))))] = draw(
                        st.one_of(weird, st.just(d[k])))
        elif op == "top":
            ck = draw(weird)
    return ck


@dataclass
class CheckpointInput:
    main: bytes  # the file `input.pt`
    source: tuple[str, bytes] | None  # (name, bytes) of the file `<name>.pt` beside it


@st.composite
def mutated_checkpoint(draw, bases: list[Packed], marker: Path) -> CheckpointInput:
    base = draw(st.sampled_from(bases))
    ck, src = base.ck, base.source[1] if base.source else None
    how = draw(st.sampled_from(["dict", "dict", "dict", "bytes", "both"] + (["source"] if src else [])))
    if how in ("dict", "both"):
        ck = draw(mutated_checkpoint_dict(ck, marker))
    if how == "source":
        src = draw(mutated_checkpoint_dict(src, marker))
    main = _save(ck)
    if len(main) > CKPT_LIMIT:  # copying a tensor into many keys can blow the size up: keep the base
        main = _save(base.ck)
    if how in ("bytes", "both"):
        main = draw(mutated_bytes(main))
    return CheckpointInput(main, (base.source[0], _save(src)) if base.source else None)


# ---- the loaders --------------------------------------------------------------------------------
@dataclass
class Loader:
    """One fuzzed loader: a strategy for its inputs (built from the base files in `work`) and a
    run(input, work) -> "accepted" | "rejected" that raises Failure on anything else."""
    name: str
    strategy: Callable
    run: Callable


def _rig_bases() -> list[dict]:
    return [json.loads((RIG_DIR / f"{n}.json").read_text()) for n in BUILTIN]


def _exported(ext: str, work: Path) -> list[Path]:
    out = []
    for n in BUILTIN:
        p = work / f"base-{n}.{ext}"
        (export_bvh if ext == "bvh" else export_gltf)(load_rig(n), p)
        out.append(p)
    return out


def _figure() -> tuple[dict, bytes]:
    """Khronos' RiggedFigure as (glTF document with its buffer inside the GLB, BIN bytes)."""
    doc = json.loads((FIXTURES / "rigged-figure.gltf").read_text())
    doc["buffers"][0].pop("uri")
    return doc, (FIXTURES / "RiggedFigure0.bin").read_bytes()


def _write(work: Path, name: str, data: bytes) -> Path:
    path = work / name
    path.write_bytes(data)
    return path


def _import(path: Path) -> str:
    return outcome(lambda: import_rig(path), check_rig, RigError, (path.name,))


@st.composite
def grown_rig(draw, base: dict) -> bytes:
    """A rig with a chain of up to 5000 more joints hung from one of its joints (many joints, a
    deep tree), then maybe its bytes mutated."""
    doc = copy.deepcopy(base)
    joints, n = doc["joints"], draw(st.integers(1, 5000))
    at = draw(st.integers(0, len(joints) - 1))
    joints += [{"name": f"extra{k}", "parent": at if k == 0 else len(joints) + k - 1, "offset": [0.0, 0.01, 0.0],
                "dof": [{"axis": "x", "min": -10, "max": 10}]} for k in range(n)]
    return draw(mutated_bytes(dumps(doc))) if draw(st.booleans()) else dumps(doc)


def rig_json_loader(work: Path, shipped: bool = False) -> Loader:
    bases = _rig_bases()
    strategy = st.sampled_from(bases).flatmap(lambda b: st.one_of(mutated_json_file(b), grown_rig(b)))

    def run(data: bytes) -> str:
        path = _write(work, "input.json", data)
        return outcome(lambda: load_rig(path), check_rig, RigError, (path.name,))
    return Loader("rig JSON", strategy, run)


def bvh_loader(work: Path, shipped: bool = False) -> Loader:
    texts = [p.read_text() for p in _exported("bvh", work)]
    texts.append((FIXTURES / "cmu-131_01-hierarchy.bvh").read_bytes().decode())
    strategy = st.sampled_from(texts).flatmap(mutated_bvh)
    return Loader("BVH", strategy, lambda data: _import(_write(work, "input.bvh", data)))


def gltf_loader(work: Path, shipped: bool = False) -> Loader:
    """.gltf JSON: the exported rigs (buffer in a data URI) and RiggedFigure (buffer in a .bin
    file beside it, which is mutated too)."""
    docs = [(json.loads(p.read_text()), None) for p in _exported("gltf", work)]
    figure = json.loads((FIXTURES / "rigged-figure.gltf").read_text())
    docs.append((figure, (FIXTURES / "RiggedFigure0.bin").read_bytes()))

    @st.composite
    def strategy(draw):
        doc, binary = draw(st.sampled_from(docs))
        if binary is not None and draw(st.integers(0, 3)) == 0:
            binary = draw(mutated_bytes(binary))
        return draw(mutated_json_file(doc)), binary

    def run(inp) -> str:
        text, binary = inp
        (work / "RiggedFigure0.bin").unlink(missing_ok=True)
        if binary is not None:
            _write(work, "RiggedFigure0.bin", binary)
        return _import(_write(work, "input.gltf", text))
    return Loader("glTF (.gltf)", strategy(), run)


def glb_loader(work: Path, shipped: bool = False) -> Loader:
    bases = [glb_parts(p.read_bytes()) for p in _exported("glb", work)] + [_figure()]
    strategy = st.sampled_from(bases).flatmap(mutated_glb)
    return Loader("GLB (.glb)", strategy, lambda data: _import(_write(work, "input.glb", data)))


def checkpoint_loader(work: Path, shipped: bool = False) -> Loader:
    """Packed checkpoints through load_model (what eval uses) and read_packed (what export uses)."""
    marker = work / "pickled-code-ran"
    strategy = mutated_checkpoint(checkpoint_bases(shipped), marker)

    def run(inp: CheckpointInput) -> str:
        for old in work.glob("*.pt"):
            old.unlink()
        path = _write(work, "input.pt", inp.main)
        names = (path.name,)
        if inp.source is not None:
            _write(work, f"{inp.source[0]}.pt", inp.source[1])
            names += (f"{inp.source[0]}.pt",)
        a = outcome(lambda: load_model(path), check_model, CheckpointError, names)
        b = outcome(lambda: read_packed(path), check_packed, CheckpointError, names)
        if marker.exists():
            raise Failure("pickled code ran while loading a checkpoint")
        if a != b:
            raise Failure(f"load_model {a} but read_packed {b} the same file")
        return a
    return Loader("packed checkpoint", strategy, run)


LOADERS = {"rig": rig_json_loader, "bvh": bvh_loader, "gltf": gltf_loader, "glb": glb_loader,
           "checkpoint": checkpoint_loader}


# ---- the long profile ---------------------------------------------------------------------------
def long_settings(n: int, stop: bool = False) -> settings:
    """n generated inputs, none replayed from a database; outcomes are counted, or with `stop`
    the first failure is raised and shrunk to a small input."""
    phases = [Phase.explicit, Phase.generate] + ([Phase.shrink] if stop else [])
    return settings(max_examples=n, database=None, deadline=None, phases=phases,
                    suppress_health_check=list(HealthCheck), print_blob=stop)


def run_long(key: str, n: int, seed_: int, work: Path, stop: bool = False) -> tuple[str, Counter, list[str], float]:
    """(loader name, counts: tried/accepted/rejected/other and the slowest input's CPU ms, the
    first failures' messages, seconds)."""
    loader = LOADERS[key](work, shipped=True)
    counts, failures = Counter(), []

    @long_settings(n, stop)
    @seed(seed_)
    @given(loader.strategy)
    def fuzz(inp):
        counts["tried"] += 1
        t = time.process_time()
        try:
            counts[loader.run(inp)] += 1
        except Failure as e:
            if stop:
                raise
            counts["other"] += 1
            if len(failures) < 5:
                failures.append(str(e))
        finally:
            counts["slowest_ms"] = max(counts["slowest_ms"], round(1000 * (time.process_time() - t)))

    t = time.time()
    fuzz()
    return loader.name, counts, failures, time.time() - t


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="long fuzz profile of the Python loaders")
    p.add_argument("--inputs", type=int, default=10_000, help="inputs per loader (default 10000)")
    p.add_argument("--loader", choices=list(LOADERS), action="append", help="only these (repeatable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stop", action="store_true", help="stop at the first failure and show it, shrunk, with its traceback")
    args = p.parse_args(argv)
    bad, t0 = 0, time.time()
    print(f"{'loader':<20}{'tried':>8}{'accepted':>10}{'rejected':>10}{'other':>7}{'seconds':>9}{'slowest CPU s':>15}",
          flush=True)
    for key in args.loader or list(LOADERS):
        work = Path(tempfile.mkdtemp(prefix=f"fuzz-{key}-"))
        try:
            name, c, failures, s = run_long(key, args.inputs, args.seed, work, args.stop)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        bad += c["other"]
        print(f"{name:<20}{c['tried']:>8}{c['accepted']:>10}{c['rejected']:>10}{c['other']:>7}{s:>9.0f}"
              f"{c['slowest_ms'] / 1000:>15.2f}", flush=True)
        for f in failures:
            print(f"  {f}", flush=True)
    print(f"total {time.time() - t0:.0f} s, seed {args.seed}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
