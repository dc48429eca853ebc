"""Loader fuzzing, fast profile: a few dozen Hypothesis inputs per loader (derandomized, so CI
sees the same ones), every input a bug once found kept as a regression case, the CLI's exit 2
with one line and no output file, and pickled code refused. The long profile and the contract
are in fuzz_loaders.py."""
from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fuzz_loaders as F
from onerig import cli
from onerig.rigs import RIG_DIR, RigError, load_rig
from onerig.rigs.exporters import export_bvh
from onerig.rigs.importers import import_rig
from onerig.models.omg import OMGConfig
from onerig.train.checkpoint import CONFIG_RULES, CheckpointError, load_checkpoint, load_model, read_packed

FAST = settings(max_examples=30, deadline=None, database=None, derandomize=True,
                suppress_health_check=list(HealthCheck))
ONERIG = Path(F.__file__).resolve().parents[1] / "onerig"


@pytest.fixture(scope="module")
def loaders(tmp_path_factory):
    """Each loader with a folder of its own for its base files and inputs."""
    return {k: make(tmp_path_factory.mktemp(k)) for k, make in F.LOADERS.items()}


@pytest.mark.parametrize("key", list(F.LOADERS))
def test_fuzz_fast(loaders, key):
    loader, seen = loaders[key], []

    @FAST
    @given(loader.strategy)
    def fuzz(inp):
        seen.append(loader.run(inp))  # raises Failure on anything but a valid result or the one-line error

    fuzz()
    assert len(seen) >= 30 and set(seen) <= {"accepted", "rejected"}
    assert "rejected" in seen  # the mutations do reach the loader's checks


# ---- the CLI: exit 2, one line on stderr, no output file ----------------------------------------
@pytest.fixture(scope="module")
def cli_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cli")


def _import_rig_cli(path: Path, capsys) -> None:
    """`import-rig` in-process: exit 2 with one line naming the file and nothing written, or
    exit 0 with a rig file that loads back as a valid rig."""
    out = path.with_name("out.json")
    rc = cli.main(["import-rig", str(path), "--out", str(out)])
    err = capsys.readouterr().err
    written = sorted(p.name for p in path.parent.glob("out.json*"))
    if rc == 2:
        assert len(err.splitlines()) == 1 and err.startswith("error: ") and path.name in err, err
        assert written == [], written
    else:
        assert rc == 0 and written == ["out.json"], (rc, err, written)
        F.check_rig(load_rig(out))
        out.unlink()


def test_fuzz_cli_import_rig(loaders, cli_dir, capsys):
    """Fuzzed BVH, glTF and GLB files through `python -m onerig import-rig` (in-process)."""
    strategies = {".bvh": loaders["bvh"].strategy, ".glb": loaders["glb"].strategy,
                  ".gltf": loaders["gltf"].strategy.map(lambda inp: inp[0])}  # RiggedFigure without its .bin

    @settings(FAST, max_examples=20)
    @given(st.sampled_from(sorted(strategies)).flatmap(lambda ext: st.tuples(st.just(ext), strategies[ext])))
    def fuzz(inp):
        ext, data = inp
        path = cli_dir / f"input{ext}"
        path.write_bytes(data)
        with F.time_limit():
            _import_rig_cli(path, capsys)

    fuzz()


def test_fuzz_cli_rigs(loaders, cli_dir, capsys):
    """Fuzzed rig JSON through `python -m onerig rigs FILE` (in-process)."""
    @settings(FAST, max_examples=20)
    @given(loaders["rig"].strategy)
    def fuzz(data):
        path = cli_dir / "input.json"
        path.write_bytes(data)
        with F.time_limit():
            rc = cli.main(["rigs", str(path)])
        out, err = capsys.readouterr()
        if rc == 2:
            assert len(err.splitlines()) == 1 and err.startswith("error: ") and path.name in err, err
        else:
            assert rc == 0 and err == "" and len(out.splitlines()) == 2, (rc, err, out)  # header + the rig

    fuzz()


def test_cli_process_exits_2_one_line_no_file(tmp_path):
    """The real process on a fuzz-found BVH whose offsets overflow to inf (numpy's overflow
    warnings once came before the error): exit 2, one line on stderr, no file."""
    export_bvh(load_rig("R1"), tmp_path / "r1.bvh")
    path = _write(tmp_path / "bad.bvh", (tmp_path / "r1.bvh").read_text().replace(
        "OFFSET 0.000000 0.099931", "OFFSET 0 1e308", 2))
    out = tmp_path / "out.json"
    r = subprocess.run([sys.executable, "-m", "onerig", "import-rig", str(path), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("error: ") and len(r.stderr.splitlines()) == 1 and "bad.bvh" in r.stderr, r.stderr
    assert not list(tmp_path.glob("out.json*"))


# ---- regressions: inputs the fuzzing found (reduced), each once a traceback, a hang or a bad result
def _expect(load, check, error, path: Path, words: str | None) -> None:
    """load(path) under the per-input time limit: a valid result when words is None, else the
    project's error, one line naming the file and containing words; no warning either way."""
    try:
        with F.time_limit(), warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                result, msg = load(path), None
            except error as e:
                msg = str(e)
    except F.InputTimeout as e:
        pytest.fail(f"hang: {e}")
    if words is None:
        assert msg is None, msg
        check(result)
    else:
        assert msg is not None, f"accepted, expected an error with {words!r}"
        assert words in msg and len(msg.splitlines()) == 1 and path.name in msg, msg


def _write(path: Path, data) -> Path:
    (path.write_bytes if isinstance(data, bytes) else path.write_text)(data)
    return path


def _rig_doc(edit) -> bytes:
    doc = json.loads((RIG_DIR / "R1.json").read_text())
    edit(doc)
    return F.dumps(doc)


def _chain(doc: dict, n: int, name: str = "x") -> None:
    """n more joints in one chain below joint 10."""
    J = len(doc["joints"])
    doc["joints"] += [{"name": f"{name}{k}", "parent": 10 if k == 0 else J + k - 1, "offset": [0, 0.01, 0]}
                      for k in range(n)]


def _renamed_hand(doc: dict) -> None:
    """left_hand on a joint whose name has a newline, outside the left arm."""
    doc["joints"][22]["name"] = "Right\nHand"
    doc["roles"]["left_hand"] = doc["roles"]["right_hand"] = "Right\nHand"


RIG_JSON = {  # name: (file bytes, words of the expected error; None: a valid rig)
    "description nested 3000 deep": (_rig_doc(lambda d: d.update(description=[F.NEST, 3000, 0])), "not readable JSON"),
    "5000-digit offset": (_rig_doc(lambda d: None).replace(b"0.99931", b"9" * 5000, 1), "not readable JSON"),
    "400-digit offset": (_rig_doc(lambda d: d["joints"][3].update(offset=[10**400, 0, 0])), "offset must be 3 finite"),
    "offset 1e300": (_rig_doc(lambda d: d["joints"][3].update(offset=[1e300, 1e300, 0])), "offset must be 3 finite"),
    "version true": (_rig_doc(lambda d: d.update(version=True)), "unsupported version True"),
    "newline in a role's joint name": (_rig_doc(_renamed_hand), "does not descend"),
    "20000-joint chain": (_rig_doc(lambda d: _chain(d, 20000)), None),  # was quadratic: over 5 s
}


@pytest.mark.parametrize("name", list(RIG_JSON))
def test_regression_rig_json(tmp_path, name):
    data, words = RIG_JSON[name]
    _expect(load_rig, F.check_rig, RigError, _write(tmp_path / "rig.json", data), words)


def _bvh(tmp: Path, edit) -> bytes:
    export_bvh(load_rig("R1"), tmp / "r1.bvh")
    return edit((tmp / "r1.bvh").read_text()).encode()


def _nested_bvh(text: str, name: str, n: int) -> str:
    """n joints named name0.. in one chain inside the left forearm."""
    lines = text.split("\n")
    i = next(k for k, ln in enumerate(lines) if "JOINT mixamorig:LeftForeArm" in ln)
    body = [f"JOINT {name}{k}\n{{\nOFFSET 0 0.01 0\nCHANNELS 3 Zrotation Xrotation Yrotation" for k in range(n)]
    return "\n".join(lines[:i] + body + ["End Site", "{", "OFFSET 0 0.01 0", "}"] + ["}"] * n + lines[i:])


BVH = {
    "CHANNELS count \u00b2": (lambda t: t.replace("CHANNELS 3", "CHANNELS \u00b2", 1), "malformed CHANNELS"),
    "5000-digit CHANNELS count": (lambda t: t.replace("CHANNELS 3", "CHANNELS " + "9" * 5000, 1), "malformed CHANNELS"),
    "OFFSET 1e300": (lambda t: t.replace("OFFSET 0.000000 0.099931", "OFFSET 1e300 1e300", 1), "within"),
    "OFFSET 1e308 twice (overflows to inf)": (lambda t: t.replace("OFFSET 0.000000 0.099931", "OFFSET 0 1e308", 2),
                                              "joint positions are not finite"),
    "3000 joints named LeftHand in a chain": (lambda t: _nested_bvh(t, "LeftHand", 3000), None),  # was cubic: over 5 s
    "6000 joints": (lambda t: _nested_bvh(t, "n", 6000), "more than a rig may have"),
}


@pytest.mark.parametrize("name", list(BVH))
def test_regression_bvh(tmp_path, name):
    edit, words = BVH[name]
    path = _write(tmp_path / "input.bvh", _bvh(tmp_path, edit))
    _expect(import_rig, F.check_rig, RigError, path, words)


def _figure(tmp: Path, edit, glb: bool = False) -> Path:
    """RiggedFigure (.gltf beside its .bin, or packed as .glb) with edit(doc) applied."""
    doc = json.loads((F.FIXTURES / "rigged-figure.gltf").read_text())
    binary = (F.FIXTURES / "RiggedFigure0.bin").read_bytes()
    if glb:
        doc["buffers"][0].pop("uri")
    edit(doc)
    if glb:
        return _write(tmp / "input.glb", F.glb_bytes([(F.GLB_JSON, F.dumps(doc)), (F.GLB_BIN, binary)]))
    _write(tmp / "RiggedFigure0.bin", binary)
    return _write(tmp / "input.gltf", F.dumps(doc))


def _set(path: str, value):
    """An edit setting doc[a][b]... (path "a/b/..", integer parts index lists) to value."""
    def edit(doc):
        *head, last = [int(k) if k.lstrip("-").isdigit() else k for k in path.split("/")]
        for k in head:
            doc = doc[k]
        doc[last] = value
    return edit


def _zeros(doc: dict) -> None:
    """The inverse bind matrices as an accessor without data (zeros) of 2**40 values."""
    doc["accessors"][81].pop("bufferView")
    doc["accessors"][81]["count"] = 2**40


GLTF = {  # name: (edit of the document, words or None)
    "children true": (_set("nodes/2/children", True), "children must be a list"),
    "translation of 10**400": (_set("nodes/3/translation", [10**400, 0, 0]), "malformed node transform"),
    # node 2 is the skin's top joint, accessor 81 its inverse bind matrices
    "translation 1e300": (_set("nodes/2/translation", [1e300, 0, 0]), "joint positions are not finite"),
    "rotation NaN": (_set("nodes/2/rotation", [float("nan"), 0, 0, 1]), "joint positions are not finite"),
    "accessor count Infinity": (_set("accessors/81/count", float("inf")), "accessor 81 is malformed"),
    "2**40 zeros": (_zeros, "accessor 81 is malformed"),
    "mesh index -100": (_set("nodes/1/mesh", -100), None),
    "JOINTS_0 SCALAR beside VEC4 weights": (_set("accessors/1/type", "SCALAR"), None),
    "buffer uri /dev/zero": (_set("buffers/0/uri", "/dev/zero"), "not found next to it"),
    "extras nested 3000 deep": (_set("nodes/3/extras", [F.NEST, 3000, 0]), "not a glTF file"),
}


@pytest.mark.parametrize("glb", [False, True], ids=["gltf", "glb"])
@pytest.mark.parametrize("name", list(GLTF))
def test_regression_gltf(tmp_path, name, glb):
    edit, words = GLTF[name]
    path = _figure(tmp_path, edit, glb)
    _expect(import_rig, F.check_rig, RigError, path, words)


# ---- checkpoints --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny():
    return F.tiny_packed("fe-moe")


def _ck_config(**changes):
    def edit(ck):
        cfg = json.loads(ck["model_config"])
        cfg.update(changes)
        ck["model_config"] = json.dumps(cfg)
    return edit


def _ck_tensor(part: str, key: str, change):
    def edit(ck):
        ck[part] = {**ck[part], key: change(ck[part][key])}
    return edit


def _nan_at(v):
    v = v.clone()
    v.view(-1)[0] = float("nan")
    return v


def _skeleton_cycle(ck):
    r = load_rig("R4")
    parents = r.parents.tolist()
    parents[1], parents[2] = 2, 1  # 1 -> 2 -> 1
    _ck_config(skeleton=True, parents=parents, offsets=r.offsets.tolist())(ck)


CHECKPOINTS = {  # name: (edit of the dict, or a whole object, words or None)
    "no core_from": (lambda ck: ck.pop("core_from"), None),
    "core_from a/b": (lambda ck: ck.update(core_from="a/b"), "core_from must name a checkpoint beside it"),
    "core_from with a line break": (lambda ck: ck.update(core_from="src\rx"), "core_from must name a checkpoint beside it"),
    "unknown config field": (_ck_config(colour="red"), "unknown field 'colour'"),
    "config technique a dict": (_ck_config(technique={}), "model_config technique must be"),
    "lstm_layers 100000": (_ck_config(mogen="lstm", lstm_layers=100000), "lstm_layers must be an integer in 1..64"),
    "skeleton parents in a cycle": (_skeleton_cycle, "model_config parents must be"),  # was an endless loop
    "a weight of the wrong shape": (_ck_tensor("state", "enc.l1.bias", lambda v: v[:-1]), "weight 'enc.l1.bias' is"),
    "NaN in a scale": (_ck_tensor("scales", "mogen.layers.0.w", _nan_at), "is not finite"),  # was a NaN model
    "NaN in a weight": (_ck_tensor("state", "enc.l1.bias", _nan_at), "is not finite"),
    "std 0": (_ck_tensor("state", "std", torch.zeros_like), "'std' is not positive"),
    "train_config not JSON": (lambda ck: ck.update(train_config="{"), "train_config is not the JSON text"),
    "a list, not a dict": ([1, 2], "not a checkpoint dict (it holds list)"),
    "an int, not a dict": (7, "not a checkpoint dict (it holds int)"),
}


@pytest.mark.parametrize("name", list(CHECKPOINTS))
def test_regression_checkpoint(tmp_path, tiny, name):
    edit, words = CHECKPOINTS[name]
    if callable(edit):
        ck = {**tiny}
        edit(ck)
    else:
        ck = edit
    path = tmp_path / "input.pt"
    torch.save(ck, path)
    _expect(load_model, F.check_model, CheckpointError, path, words)
    _expect(read_packed, F.check_packed, CheckpointError, path, words)


def test_config_rules_cover_omgconfig():
    """A model_config field without a rule would be refused as unknown: every OMGConfig field has one."""
    assert set(CONFIG_RULES) == {f.name for f in dataclasses.fields(OMGConfig)}


def test_regression_pickle_protocol_byte(tmp_path, tiny):
    """A file whose pickle protocol byte reads 116: torch warns (a line before any error, or
    beside the loaded model), the loaders do not."""
    data = F._save(tiny)
    at = data.index(b"\x80\x02", data.index(b"data.pkl"))  # PROTO 2, the pickle's first opcode
    path = _write(tmp_path / "input.pt", data[:at + 1] + bytes([116]) + data[at + 2:])
    _expect(load_model, F.check_model, CheckpointError, path, None)


def test_pickled_code_is_refused(tmp_path, tiny):
    """A checkpoint holding pickled code: torch.load(weights_only=False) would run it (the payload
    works), the project's loaders refuse the file and nothing runs."""
    marker = tmp_path / "ran"
    path = tmp_path / "input.pt"
    torch.save({**tiny, "commit": F.Payload(marker)}, path)
    torch.load(path, weights_only=False)["commit"].close()
    assert marker.exists()
    marker.unlink()
    for load in (load_checkpoint, load_model, read_packed):
        with pytest.raises(CheckpointError, match="input.pt: not a readable checkpoint"):
            load(path)
    assert not marker.exists()


def test_every_torch_load_is_weights_only():
    """Every torch.load in the package passes weights_only=True (no pickled code from a file)."""
    calls = [(p.name, m.group(0)) for p in ONERIG.rglob("*.py")
             for m in re.finditer(r"torch\.load\([^)]*\)", p.read_text())]
    assert calls, "no torch.load found: the pattern is stale"
    assert all("weights_only=True" in c for _, c in calls), calls
