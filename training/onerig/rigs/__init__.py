"""The rig format: plain-data skeletons with roles, DOF and limits.

A rig file is JSON (format "onerig.rig", version 1), documented in docs/rig-format.md:
joints listed parents-first, each with a parent index (-1 for the root), a rest offset in
metres in the parent's frame (Y up, character facing +Z, character's left is +X), and its
degrees of freedom: rotation axes "x"/"y"/"z" (limits in degrees, applied in list order,
intrinsic) and, on the root only, translations "tx"/"ty"/"tz" (limits in metres). Rest local
rotations are identity, so at rest every joint frame is aligned with the world axes.

Roles name the joints the product needs on every humanoid. The key joints (K = 4) and the six
"selected" joints of feature selection are defined here, once, for Python; the manifest carries
them to the browser.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from onerig.errors import OneRigError

FORMAT = "onerig.rig"
VERSION = 1
RIG_DIR = Path(__file__).resolve().parent
BUILTIN = ("R1", "R2", "R3", "R4", "R5")
# characters imported from a file (rigs.importers) and shipped with the demo, beside the five
# training rigs: their rig files live here too, and load_rig finds them by name
IMPORTED = ("robot",)

SIDES = ("left", "right")
# Single-joint roles per side; "shoulder" (clavicle) and "toe" are optional.
SIDE_ROLES = ("shoulder", "upper_arm", "forearm", "hand", "thigh", "shin", "foot", "toe")
OPTIONAL_ROLES = {"neck", "left_shoulder", "right_shoulder", "left_toe", "right_toe"}
CENTRE_ROLES = ("hips", "chest", "neck", "head")
ROLE_NAMES = CENTRE_ROLES + tuple(f"{s}_{r}" for s in SIDES for r in SIDE_ROLES)
# Order of the K = 4 key joints in every feature block (hands, then feet).
KEY_ROLES = ("left_hand", "right_hand", "left_foot", "right_foot")
# Feature selection: the key joints, then chest and head.
SELECTED_ROLES = KEY_ROLES + ("chest", "head")
# Chains that must have non-zero length: (ancestor role, descendant role).
CHAINS = (("hips", "head"),) + tuple(
    pair for s in SIDES for pair in ((f"{s}_upper_arm", f"{s}_hand"), (f"{s}_thigh", f"{s}_foot"))
)
ROT_AXES = ("x", "y", "z")
TRANS_AXES = ("tx", "ty", "tz")
# Largest number a rig file may hold (offsets and translation limits in metres, rotation limits
# in degrees): far beyond any body, and small enough that positions summed over any chain and
# squared lengths stay finite in float32 (the browser) and float64. NaN is not within it.
MAX_ABS = 1e6


class RigError(OneRigError):
    """A rig file is malformed; str() is one line naming the file and the problem."""


@dataclass(frozen=True)
class Dof:
    joint: int
    axis: str  # "x" | "y" | "z" (rotation, radians) | "tx" | "ty" | "tz" (root translation, m)
    lo: float
    hi: float

    @property
    def is_rotation(self) -> bool:
        return self.axis in ROT_AXES


@dataclass
class Rig:
    name: str
    joint_names: list[str]
    parents: np.ndarray  # [J] int, -1 for the root, parent index < own index
    offsets: np.ndarray  # [J, 3] float64, rest offset in the parent's frame (m)
    dofs: list[Dof]  # every DOF of the rig, in joint order, then in per-joint order
    roles: dict[str, object]  # role -> joint name; "spine" -> list of joint names
    description: str = ""
    source: dict = field(default_factory=dict)

    # ---- derived, read-only views -------------------------------------------------------
    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_dof(self) -> int:
        return len(self.dofs)

    def index(self, joint_name: str) -> int:
        return self.joint_names.index(joint_name)

    def role(self, role: str) -> int:
        """Joint index of a single-joint role (raises KeyError if the rig lacks it)."""
        return self.index(self.roles[role])

    def has_role(self, role: str) -> bool:
        return role in self.roles

    @property
    def spine(self) -> list[int]:
        return [self.index(n) for n in self.roles["spine"]]

    @property
    def key_joints(self) -> list[int]:
        return [self.role(r) for r in KEY_ROLES]

    @property
    def selected_joints(self) -> list[int]:
        return [self.role(r) for r in SELECTED_ROLES]

    @property
    def bone_lengths(self) -> np.ndarray:
        """[J-1] length of every non-root joint's offset (m)."""
        return np.linalg.norm(self.offsets[self.parents >= 0], axis=1)

    @property
    def avg_bone_length(self) -> float:
        return float(self.bone_lengths.mean())

    def rest_positions(self) -> np.ndarray:
        """[J, 3] world positions at rest (rest rotations are identity, so offsets add up)."""
        pos = np.zeros((self.num_joints, 3))
        for j, p in enumerate(self.parents):
            pos[j] = self.offsets[j] + (pos[p] if p >= 0 else 0.0)
        return pos

    @property
    def height(self) -> float:
        return float(self.rest_positions()[:, 1].max())

    def is_ancestor(self, a: int, b: int) -> bool:
        """True if joint a is b or an ancestor of b."""
        while b >= 0:
            if b == a:
                return True
            b = int(self.parents[b])
        return False

    def to_json(self) -> dict:
        joints = []
        for j, name in enumerate(self.joint_names):
            dof = [
                {"axis": d.axis, "min": _out(d), "max": _out(d, hi=True)}
                for d in self.dofs if d.joint == j
            ]
            joints.append({
                "name": name,
                "parent": int(self.parents[j]),
                "offset": [round(float(v), 6) for v in self.offsets[j]],
                "dof": dof,
            })
        out = {"format": FORMAT, "version": VERSION, "name": self.name}
        if self.description:
            out["description"] = self.description
        out["joints"] = joints
        out["roles"] = self.roles
        if self.source:
            out["source"] = self.source
        return out

    def save(self, path: str | Path) -> None:
        """Write atomically: validate first, then write to a temp file and rename."""
        path = Path(path)
        data = self.to_json()
        parse_rig(data, str(path))  # never write a file we could not read back
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(dumps_rig(data))
        tmp.replace(path)


def dumps_rig(data: dict) -> str:
    """JSON text with one joint per line, so rig files diff and review well."""
    lines = []
    for k, v in data.items():
        if k == "joints":
            body = ",\n".join("  " + json.dumps(j) for j in v)
            lines.append(f' "joints": [\n{body}\n ]')
        else:
            lines.append(f" {json.dumps(k)}: {json.dumps(v)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def _out(d: Dof, hi: bool = False) -> float:
    v = d.hi if hi else d.lo
    return round(math.degrees(v), 4) if d.is_rotation else round(v, 6)


def _is_num(v) -> bool:
    """A JSON number of at most MAX_ABS in size (booleans are not numbers here, as in the
    TypeScript parser; an integer too large for a float is not one either)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and -MAX_ABS <= v <= MAX_ABS


def _fail(where: str, problem: str) -> RigError:
    return RigError(f"{where}: {problem}")


def parse_rig(data: object, where: str = "<rig>") -> Rig:
    """Pure parse + validation of rig JSON data; raises RigError naming `where`."""
    if not isinstance(data, dict):
        raise _fail(where, "not a JSON object")
    if data.get("format") != FORMAT:
        raise _fail(where, f'"format" must be "{FORMAT}"')
    if not _is_num(data.get("version")) or data["version"] != VERSION:
        raise _fail(where, f"unsupported version {data.get('version')!r} (expected {VERSION})")
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise _fail(where, '"name" must be a non-empty string')
    joints = data.get("joints")
    if not isinstance(joints, list) or not joints:
        raise _fail(where, '"joints" must be a non-empty list')

    names: list[str] = []
    seen_names: set[str] = set()
    parents: list[int] = []
    offsets: list[list[float]] = []
    dofs: list[Dof] = []
    for j, jd in enumerate(joints):
        if not isinstance(jd, dict) or not isinstance(jd.get("name"), str) or not jd["name"]:
            raise _fail(where, f"joint {j} has no name")
        jn = jd["name"]
        if jn in seen_names:
            raise _fail(where, f"duplicate joint name {jn!r}")
        names.append(jn)
        seen_names.add(jn)
        p = jd.get("parent")
        if not isinstance(p, int) or isinstance(p, bool) or p < -1 or p >= len(joints):
            raise _fail(where, f"joint {jn!r} has invalid parent {p!r}")
        parents.append(p)
        off = jd.get("offset")
        if (not isinstance(off, list) or len(off) != 3
                or not all(_is_num(v) for v in off)):
            raise _fail(where, f"joint {jn!r} offset must be 3 finite numbers within +-{MAX_ABS:g}")
        offsets.append([float(v) for v in off])
        seen = set()
        dof_list = jd.get("dof", [])
        if not isinstance(dof_list, list):
            raise _fail(where, f'joint {jn!r} "dof" must be a list')
        for dd in dof_list:
            axis = dd.get("axis") if isinstance(dd, dict) else None
            if axis not in ROT_AXES + TRANS_AXES:
                raise _fail(where, f"joint {jn!r} has unknown DOF axis {axis!r}")
            if axis in seen:
                raise _fail(where, f"joint {jn!r} repeats DOF axis {axis!r}")
            seen.add(axis)
            lo, hi = dd.get("min"), dd.get("max")
            if not all(_is_num(v) for v in (lo, hi)):
                raise _fail(where, f"joint {jn!r} DOF {axis} limits must be finite numbers within +-{MAX_ABS:g}")
            if lo > hi:
                raise _fail(where, f"joint {jn!r} DOF {axis} limits inverted (min {lo} > max {hi})")
            if axis in TRANS_AXES:
                if p != -1:
                    raise _fail(where, f"joint {jn!r}: translation DOF {axis} only allowed on the root")
                dofs.append(Dof(j, axis, float(lo), float(hi)))
            else:
                dofs.append(Dof(j, axis, math.radians(lo), math.radians(hi)))

    roots = [names[j] for j, p in enumerate(parents) if p == -1]
    if len(roots) != 1:
        raise _fail(where, f"expected exactly one root joint, found {len(roots)}")
    rooted = [False] * len(parents)  # cycle check: walk up to the root or a joint known to reach it
    for j in range(len(parents)):
        path, k = [], j
        while k != -1 and not rooted[k]:
            if len(path) > len(parents):
                raise _fail(where, f"parent cycle through joint {names[j]!r}")
            path.append(k)
            k = parents[k]
        for k in path:
            rooted[k] = True
    for j, p in enumerate(parents):
        if p >= j:
            raise _fail(where, f"joint {names[j]!r} listed before its parent {names[p]!r}")

    _check_source(data.get("source", {}), len(names), where)
    rig = Rig(name=name, joint_names=names, parents=np.array(parents, dtype=np.int64),
              offsets=np.array(offsets, dtype=np.float64), dofs=dofs,
              roles={}, description=str(data.get("description", "")),
              source=dict(data.get("source", {})))
    rig.roles = _check_roles(rig, data.get("roles"), where)
    for a, b in CHAINS:
        ia, ib = rig.role(a), rig.role(b)
        if not rig.is_ancestor(ia, ib):
            raise _fail(where, f"role {b} ({names[ib]!r}) does not descend from {a} ({names[ia]!r})")
        length, k = 0.0, ib
        while k != ia:
            length += float(np.linalg.norm(rig.offsets[k]))
            k = int(rig.parents[k])
        if length < 1e-4:
            raise _fail(where, f"zero-length chain from {a} to {b}")
    return rig


def _check_source(source: object, joints: int, where: str) -> None:
    """The importer's record of the file (importers.py, "source"): free-form, except the fields
    the page drives a file's own mesh by: axes (9 numbers, a row-major rotation), lift (metres)
    and nodes (per joint a glTF node index, or null)."""
    if not isinstance(source, dict):
        raise _fail(where, '"source" must be an object')
    axes = source.get("axes")
    if axes is not None:
        if not (isinstance(axes, list) and len(axes) == 9 and all(_is_num(v) and abs(v) <= 1.0 + 1e-6 for v in axes)):
            raise _fail(where, "source.axes must be 9 numbers (a row-major 3x3 rotation)")
        a = np.array(axes, dtype=np.float64).reshape(3, 3)
        if not np.allclose(a @ a.T, np.eye(3), atol=1e-5) or np.linalg.det(a) < 0:
            raise _fail(where, "source.axes is not a rotation (orthonormal, determinant 1)")
    if "lift" in source and not (_is_num(source["lift"]) and abs(source["lift"]) <= MAX_ABS):
        raise _fail(where, "source.lift must be a finite number of metres")
    nodes = source.get("nodes")
    if nodes is not None:
        # an integral number, as TypeScript reads JSON (1.0 is 1 there)
        ok = isinstance(nodes, list) and len(nodes) == joints and all(
            v is None or (_is_num(v) and float(v).is_integer() and v >= 0) for v in nodes)
        if not ok:
            raise _fail(where, f"source.nodes must list a glTF node index (or null) for each of the {joints} joints")
        given = [int(v) for v in nodes if v is not None]
        if len(set(given)) != len(given):
            raise _fail(where, "source.nodes names a glTF node twice")


def _check_roles(rig: Rig, roles: object, where: str) -> dict:
    if not isinstance(roles, dict):
        raise _fail(where, '"roles" must be an object')
    out: dict[str, object] = {}
    spine = roles.get("spine")
    if not isinstance(spine, list) or not spine or not all(isinstance(s, str) for s in spine):
        raise _fail(where, 'missing role "spine" (a list of joint names, hips to chest)')
    known = set(rig.joint_names)
    for s in spine:
        if s not in known:
            raise _fail(where, f"role spine names unknown joint {s!r}")
    out["spine"] = list(spine)
    roles = dict(roles)
    roles.setdefault("chest", spine[-1])
    missing = [r for r in ROLE_NAMES if r not in roles and r not in OPTIONAL_ROLES]
    if missing:
        raise _fail(where, f"missing role{'s' if len(missing) > 1 else ''} {', '.join(missing)}")
    for r, jn in roles.items():
        if r == "spine":
            continue
        if r not in ROLE_NAMES:
            raise _fail(where, f"unknown role {r!r}")
        if not isinstance(jn, str) or jn not in known:
            raise _fail(where, f"role {r} names unknown joint {jn!r}")
        out[r] = jn
    # keep roles in canonical order for stable files
    return {k: out[k] for k in ("spine",) + ROLE_NAMES if k in out}


def load_rig(name_or_path: str | Path) -> Rig:
    """A built-in or bundled imported rig by name (R1..R5, IMPORTED) or a rig JSON file path."""
    p = Path(name_or_path)
    if str(name_or_path) in BUILTIN + IMPORTED:
        p = RIG_DIR / f"{name_or_path}.json"
    elif not p.exists():
        raise RigError(f"{name_or_path}: no such rig file or built-in rig (built-ins: {', '.join(BUILTIN + IMPORTED)})")
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError, RecursionError) as e:  # ValueError: bad UTF-8, bad JSON, a 5000-digit int
        raise RigError(f"{p}: not readable JSON ({_first_line(e)})") from None
    return parse_rig(data, str(p))


def _first_line(e: Exception) -> str:
    return (str(e).splitlines() or [type(e).__name__])[0]


def builtin_rigs() -> list[Rig]:
    return [load_rig(n) for n in BUILTIN]
