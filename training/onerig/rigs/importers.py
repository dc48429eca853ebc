"""Import a humanoid skeleton from BVH or glTF 2.0 (.gltf/.glb) as a rig.

Every reader returns a `Skeleton` (names, parents, world rest positions in file units and
axes). `skeleton_to_rig` then does the same for every format:

1. roles: detect_roles() from names and structure; a roles file (role -> joint name, "spine" ->
   list) wins over detection. Missing roles -> RigError "FILE: not a humanoid: missing roles ...".
2. prune: keep the hips and everything below it (drops IK/control bones, armature roots, props).
3. axes: up is the axis nearest hips->head; then a rotation about up turns the character so its
   left (left limbs minus right limbs) is +X, hence it faces +Z (snapped to 90 degrees when
   within 10 degrees, since real files are nearly always axis-aligned).
4. units: BVH has none, so the scale is guessed from the skeleton's height (see guess_unit);
   glTF is metres by specification and is only rescaled if implausible.
5. ground: a skeleton whose joints reach below y = 0 (BVH roots usually sit at the origin) is
   lifted so its lowest joint stands on y = 0.
6. rest rotations become identity: offsets are differences of world rest positions.
7. DOF come from roles (default_dofs), and parse_rig() validates the result.

The rig's "source" records how to get back to the file (what the page needs to drive a glTF's
own skinned mesh): rig rest position = metres_per_unit * axes @ file position + [0, lift, 0]
(axes: the row-major rotation of step 3; lift: step 5), and for glTF, "nodes": each joint's
node index in the file (null for a mesh tip, which no node holds).
"""
from __future__ import annotations

import base64
import json
import math
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import torch

from onerig.kinematics import rotation_between
from onerig.rigs import FORMAT, VERSION, Rig, RigError, parse_rig
from onerig.rigs.roles import classify, detect_roles, missing_roles

# (metres per file unit, unit name) in order of preference; "cmu" is the CMU mocap length unit,
# 1/0.45 inch, which the CMU BVH conversions keep.
UNITS = ((1.0, "m"), (0.01, "cm"), (0.0254, "in"), (0.0254 / 0.45, "cmu"), (0.001, "mm"))
HUMAN_HEIGHT = (0.8, 2.5)  # metres: standing heights a file unit is allowed to produce
GLTF_HEIGHT = (0.3, 5.0)  # metres: glTF heights kept as they are (robots and giants are fine)
MAX_JOINTS = 5000  # a rig with a full face and fingers has about 1000
# Largest rest position a file may give a joint, in file units: no unit of UNITS makes a body of
# it, and squares and sums of it stay finite (parse_rig then bounds the rig's metres).
MAX_POSITION = 1e12


@dataclass
class Skeleton:
    """A file's skeleton before roles, pruning, axes and units."""
    names: list[str]
    parents: list[int]  # [J] parent index or -1; parents come first; several roots allowed
    pos: np.ndarray  # [J, 3] world rest positions, file units and axes
    end: list[bool]  # [J] end sites: BVH "End Site", glTF "*_end" leaf nodes, mesh tips
    fmt: str  # "bvh" | "gltf"
    # [J] glTF: the node index of each joint (None: a mesh tip, which no node holds); BVH: None
    nodes: list | None = None


def import_rig(path, roles_file=None, name=None, scale: float | None = None) -> Rig:
    """Read a .bvh/.gltf/.glb skeleton and return a validated Rig (not saved).

    roles_file: JSON role -> joint name ("spine" -> list), applied over detection.
    scale: metres per file unit; None guesses it (BVH) or trusts metres (glTF).
    """
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise RigError(f"{where}: no such file")
    ext = path.suffix.lower()
    if ext not in (".bvh", ".gltf", ".glb"):
        raise RigError(f"{where}: unsupported file type {ext or '(none)'!r} (expected .bvh, .gltf or .glb)")
    # A file's huge or NaN numbers overflow on the way; the result is checked for them
    # (skeleton_to_rig, parse_rig), so numpy's warnings would only add lines to the one error.
    with np.errstate(all="ignore"):
        skel = read_bvh(path) if ext == ".bvh" else read_gltf(path)
        override = read_roles_file(roles_file) if roles_file else {}
        return skeleton_to_rig(skel, where, override, name or path.stem, scale, source_file=path.name)


# ---- the shared pipeline --------------------------------------------------------------------
def skeleton_to_rig(skel: Skeleton, where: str, override: dict, name: str,
                    scale: float | None = None, source_file: str = "") -> Rig:
    J = len(skel.names)
    if J == 0:
        raise RigError(f"{where}: no joints")
    if J > MAX_JOINTS:
        raise RigError(f"{where}: {J} joints, more than a rig may have ({MAX_JOINTS})")
    if not np.isfinite(skel.pos).all() or np.abs(skel.pos).max() > MAX_POSITION:
        raise RigError(f"{where}: joint positions are not finite numbers within +-{MAX_POSITION:g} "
                       "(NaN, infinite or huge offsets or transforms)")
    par = np.array(skel.parents)
    offsets = skel.pos - np.where(par[:, None] >= 0, skel.pos[np.maximum(par, 0)], 0.0)
    roles = detect_roles(skel.names, skel.parents, offsets)
    roles = _apply_override(roles, override, skel, where)
    missing = missing_roles(roles)
    if missing:
        raise RigError(f"{where}: not a humanoid: missing role{'s' if len(missing) > 1 else ''} "
                       f"{', '.join(missing)} (a --roles file can name them)")
    idx = {n: j for j, n in enumerate(skel.names)}
    hips = idx[roles["hips"]]
    keep = _below(skel.parents, hips)
    kept = set(keep)
    for r, v in roles.items():
        for n in (v if r == "spine" else [v]):
            if idx[n] not in kept:
                raise RigError(f"{where}: role {r} ({n!r}) is not below the hips ({roles['hips']!r})")
    new = {j: k for k, j in enumerate(keep)}
    names = [skel.names[j] for j in keep]
    parents = [new.get(skel.parents[j], -1) for j in keep]
    end = [skel.end[j] for j in keep]
    nodes = [skel.nodes[j] for j in keep] if skel.nodes is not None else None
    pos = skel.pos[keep]
    at = {n: k for k, n in enumerate(names)}
    R, mirrored = _orientation(pos, parents, {r: at[v] for r, v in roles.items() if r != "spine"})
    if mirrored:  # the file names limbs from the viewer's side: roles follow the body
        roles = {_swap_side(r): v for r, v in roles.items()}
    pos = pos @ R.T
    extent = float(np.ptp(pos[:, 1]))
    unit = scale if scale is not None else guess_unit(extent, skel.fmt)
    pos = pos * unit
    lift = 0.0
    if pos[:, 1].min() < -1e-3:  # below the floor: stand the skeleton on y = 0
        lift = -float(pos[:, 1].min())
        pos[:, 1] += lift
    offs = pos - np.array([pos[p] if p >= 0 else np.zeros(3) for p in parents])
    children = [0] * len(names)
    for p in parents:
        if p >= 0:
            children[p] += 1
    joints = []
    arms_out = arms_out_at_rest(pos, {r: at[v] for r, v in roles.items() if r != "spine"})
    for k, n in enumerate(names):
        dof = default_dofs(n, roles, leaf=children[k] == 0, end=end[k],
                           zero=bool(np.linalg.norm(offs[k]) < 1e-9), root=parents[k] < 0,
                           swap_sides=mirrored, arms_out=arms_out)
        joints.append({"name": n, "parent": parents[k], "offset": [round(float(v), 6) for v in offs[k]],
                       "dof": [{"axis": a, "min": lo, "max": hi} for a, lo, hi in dof]})
    data = {"format": FORMAT, "version": VERSION, "name": name,
            "description": f"imported from {source_file or skel.fmt}", "joints": joints,
            "roles": roles,
            "source": {"file": source_file, "format": skel.fmt, "metres_per_unit": unit,
                       "axes": [round(float(v), 9) + 0.0 for v in R.reshape(-1)], "lift": round(lift, 6)}}
    if nodes is not None:
        data["source"]["nodes"] = nodes
    if mirrored:
        data["source"]["side_names_mirrored"] = True
    return parse_rig(data, where)


def arms_out_at_rest(pos: np.ndarray, role: dict) -> frozenset:
    """The sides whose upper arm points more sideways than down at rest (a T-pose), from rest
    positions pos [J, 3] (the rig's axes) and role -> joint index."""
    out = set()
    for s in ("left", "right"):
        d = pos[role[f"{s}_forearm"]] - pos[role[f"{s}_upper_arm"]]
        if abs(d[0]) > abs(d[1]):
            out.add(s)
    return frozenset(out)


def _below(parents: list[int], top: int) -> list[int]:
    """top and the joints below it, in index order."""
    children: list[list[int]] = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)
    out, stack = [], [top]
    while stack:
        j = stack.pop()
        out.append(j)
        stack.extend(children[j])
    return sorted(out)


def _apply_override(roles: dict, override: dict, skel: Skeleton, where: str) -> dict:
    """Roles-file entries replace detected ones; a new hips or chest re-derives the spine."""
    names = set(skel.names)
    for r, v in override.items():
        for n in (v if r == "spine" else [v]):
            if n not in names:
                raise RigError(f"{where}: roles file names joint {n!r} for {r}, which is not in the file")
    roles = {**roles, **override}
    if "spine" not in override and ("hips" in override or "chest" in override) \
            and "hips" in roles and "chest" in roles:
        idx = {n: j for j, n in enumerate(skel.names)}
        h, j, path = idx[roles["hips"]], idx[roles["chest"]], []
        while j >= 0 and j != h:
            path.append(skel.names[j])
            j = skel.parents[j]
        if j == h and path:
            roles["spine"] = path[::-1]
    return roles


def read_roles_file(path) -> dict:
    """A roles JSON file: {"left_hand": "joint", ..., "spine": ["joint", ...]}."""
    where = str(path)
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError, RecursionError) as e:  # ValueError: bad UTF-8, bad JSON, a 5000-digit int
        raise RigError(f"{where}: not readable roles JSON ({_one_line(e)})") from None
    if not isinstance(data, dict):
        raise RigError(f"{where}: roles file must be a JSON object of role -> joint name")
    for r, v in data.items():
        ok = (isinstance(v, list) and v and all(isinstance(s, str) for s in v)) if r == "spine" \
            else isinstance(v, str)
        if not ok:
            raise RigError(f"{where}: role {r!r} must be {'a list of joint names' if r == 'spine' else 'a joint name'}")
    return data


def _one_line(e: Exception) -> str:
    return (str(e).splitlines() or [type(e).__name__])[0]


def guess_unit(height: float, fmt: str) -> float:
    """Metres per file unit from the skeleton's vertical extent (feet to head top, file units).

    glTF is metres by specification: kept when the height is plausible for any character
    (GLTF_HEIGHT). Otherwise the first of UNITS (m, cm, inch, CMU unit, mm) that makes a standing
    human (HUMAN_HEIGHT, 0.8-2.5 m) wins, e.g. 24.2 CMU units -> 1.37 m (inches would give
    0.61 m, centimetres 0.24 m). Failing all, the unit nearest 1.7 m (log scale).
    """
    if height <= 0:
        return 1.0
    if fmt == "gltf" and GLTF_HEIGHT[0] <= height <= GLTF_HEIGHT[1]:
        return 1.0
    for s, _ in UNITS:
        if HUMAN_HEIGHT[0] <= height * s <= HUMAN_HEIGHT[1]:
            return s
    return min((s for s, _ in UNITS), key=lambda s: abs(math.log(height * s / 1.7)))


def _orientation(pos: np.ndarray, parents: list[int], role: dict) -> tuple[np.ndarray, bool]:
    """([3, 3] rotation, mirrored): the rotation makes up +Y and the character's left +X, so it
    faces +Z. Left comes from the side names; if the feet then point backwards (toes or foot
    end sites towards -Z) the file named its sides from the viewer's point of view: the
    character is turned round to face +Z and `mirrored` says its left/right roles swap.
    """
    up = pos[role["head"]] - pos[role["hips"]]
    axis = int(np.argmax(np.abs(up)))
    snapped = np.zeros(3)
    snapped[axis] = np.sign(up[axis]) or 1.0
    # snapped is an axis, so the rotation onto +Y is a signed permutation: rounded, it is exact
    R = np.round(rotation_between(torch.from_numpy(snapped), torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)).numpy())
    lr = [pos[role[f"left_{r}"]] - pos[role[f"right_{r}"]] for r in ("thigh", "upper_arm")]
    left = R @ np.sum(lr, axis=0)
    if np.hypot(left[0], left[2]) > 1e-12:
        ang = math.atan2(left[2], left[0])  # angle of "left" from +X towards +Z, about +Y
        quarter = round(ang / (math.pi / 2)) * (math.pi / 2)
        if abs(ang - quarter) < math.radians(10):
            ang = quarter
        R = _yaw(ang) @ R
    toes = np.zeros(3)  # summed foot -> children directions, rotated
    for f in (role["left_foot"], role["right_foot"]):
        kids = [k for k, p in enumerate(parents) if p == f]
        if kids:
            toes += R @ (pos[kids].mean(axis=0) - pos[f])
    if toes[2] < -0.5 * np.hypot(toes[0], toes[2]):
        return _yaw(math.pi) @ R, True
    return R, False


def _yaw(ang: float) -> np.ndarray:
    """[3, 3] rotation about +Y taking (cos ang, 0, sin ang) to +X."""
    c, s = math.cos(ang), math.sin(ang)
    Ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    Ry[np.abs(Ry) < 1e-12] = 0.0
    return Ry


def _swap_side(role: str) -> str:
    for a, b in (("left_", "right_"), ("right_", "left_")):
        if role.startswith(a):
            return b + role[len(a):]
    return role


# ---- DOF defaults ---------------------------------------------------------------------------
# (axis, min, max) in degrees for the left side and the centre, as in the built-in rig R1.
# Right-side joints mirror them: y and z limits are negated and swapped.
ROLE_DOF = {
    "hips": (("x", -30, 30), ("y", -45, 45), ("z", -30, 30)),
    "neck": (("x", -40, 40), ("y", -60, 60), ("z", -30, 30)),
    "head": (("x", -40, 40), ("y", -50, 50), ("z", -30, 30)),
    "shoulder": (("z", -10, 30), ("y", -25, 10)),  # clavicle: 2 DOF
    "upper_arm": (("x", -175, 55), ("z", -35, 170), ("y", -80, 80)),
    "forearm": (("x", -150, 0),),  # elbow hinge: flexion is negative x
    "hand": (("x", -70, 70), ("z", -30, 30), ("y", -20, 20)),
    "thigh": (("x", -120, 30), ("z", -30, 60), ("y", -40, 40)),
    "shin": (("x", 0, 150),),  # knee hinge: flexion is positive x
    "foot": (("x", -45, 30), ("z", -20, 20), ("y", -20, 20)),
    "toe": (("x", -30, 60), ("z", -10, 10)),
}
# Arms held out sideways at rest (a T-pose: the usual glTF and Mixamo bind pose) take the same
# motion about other axes, since rest rotations are identity: for the left arm along +X,
# flexion forward is negative y (the elbow's hinge), abduction is z measured from the
# horizontal (170 up from hanging is 80 up from level, 35 across is 125 down), twist is x.
ROLE_DOF_ARM_OUT = {
    "upper_arm": (("y", -130, 45), ("z", -125, 80), ("x", -80, 80)),
    "forearm": (("y", -150, 0),),  # elbow hinge: flexion is negative y
    "hand": (("y", -70, 70), ("z", -30, 30), ("x", -20, 20)),
}
SPINE_TOTAL = (("x", -30, 100), ("z", -40, 40), ("y", -60, 60))  # shared evenly by the spine
ROOT_TRANSLATION = (("tx", -1.0, 1.0), ("ty", -1.0, 1.0), ("tz", -1.0, 1.0))
TWIST = (("y", -90, 90),)
THUMB = (("x", -40, 40), ("z", -20, 40))
FINGER = (("x", -90, 10), ("z", -15, 15))
OTHER = (("x", -30, 30), ("z", -20, 20))  # jaws, props and other joints without a role


def default_dofs(name: str, roles: dict, leaf: bool, end: bool, zero: bool, root: bool,
                 swap_sides: bool = False, arms_out: frozenset = frozenset()) -> list:
    """[(axis, min, max)] for one joint: by role, else by what its name says it is.

    End sites (leaves named *_End/*End/*_end, BVH End Sites, mesh tips) and zero-length helpers
    in the middle of a chain (CMU LHipJoint: its pivot is its parent's) get no DOF. Right-side
    joints mirror; swap_sides flips a name's side (files named from the viewer's side).
    arms_out: the sides whose arm is held out sideways at rest (arms_out_at_rest): their arm
    joints take ROLE_DOF_ARM_OUT.
    """
    side, kind = classify(name)
    if swap_sides and side:
        side = "left" if side == "right" else "right"
    spine = roles.get("spine", [])
    role = next((r for r, v in roles.items() if r != "spine" and v == name), None)
    if role == "chest" or (role is None and name in spine):
        role = "spine"
    if role is not None and role.startswith(("left_", "right_")):
        side, role = role.split("_", 1)
    if role == "spine":
        dof = tuple((a, round(lo / len(spine), 4), round(hi / len(spine), 4)) for a, lo, hi in SPINE_TOTAL)
    elif role is not None:
        dof = ROLE_DOF_ARM_OUT[role] if role in ROLE_DOF_ARM_OUT and side in arms_out else ROLE_DOF[role]
    elif kind == "twist":
        dof = TWIST
    elif leaf and (end or kind == "end"):
        dof = ()
    elif kind == "finger":
        dof = THUMB if "thumb" in name.lower() else FINGER
    elif zero and not leaf:
        dof = ()
    else:
        dof = OTHER
    if side == "right":
        dof = tuple((a, -hi, -lo) if a in ("y", "z") else (a, lo, hi) for a, lo, hi in dof)
    out = [(a, float(lo), float(hi)) for a, lo, hi in dof]
    return list(ROOT_TRANSLATION) + out if root else out


# ---- BVH ------------------------------------------------------------------------------------
# The HIERARCHY part of BVH is a dozen keywords, so a small parser here beats a dependency: the
# PyPI BVH readers parse MOTION too, and give no line numbers or one-line errors.
_CHANNELS = {"Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"}


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise RigError(f"{path}: not readable ({_one_line(e)})") from None


def read_bvh(path: Path) -> Skeleton:
    where = str(path)
    data = _read(path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")

    def bad(msg: str) -> RigError:
        return RigError(f"{where}: {msg}")

    # (line number, word list) for each statement; braces are statements of their own.
    items = []
    for ln, line in enumerate(text.splitlines(), 1):
        for piece in re.split(r"([{}])", line):
            if piece.strip():
                items.append((ln, piece.split()))
    if not items or items[0][1] != ["HIERARCHY"]:
        raise bad("not a BVH file (no HIERARCHY header)")
    names, parents, offs, ends = [], [], [], []
    taken: set[str] = set()  # the names, for constant-time look-ups
    stack: list[int] = []  # open joints
    pending = None  # joint declared, waiting for its "{"
    for ln, w in items[1:]:
        kw = w[0]
        if kw == "MOTION":
            break
        if pending is not None and kw != "{":
            raise bad(f"line {ln}: expected '{{' after {names[pending]!r}")
        if kw in ("ROOT", "JOINT") or (kw == "End" and w[1:] == ["Site"]):
            if kw == "ROOT" and (stack or names):
                raise bad(f"line {ln}: more than one ROOT (only one skeleton per file is supported)")
            if kw != "ROOT" and not stack:
                raise bad(f"line {ln}: {kw} outside the ROOT joint")
            if kw != "ROOT" and ends[stack[-1]]:
                raise bad(f"line {ln}: {kw} inside an End Site")
            if kw == "End":
                base = f"{names[stack[-1]]}_End"
                name, k = base, 2
                while name in taken:
                    name, k = f"{base}{k}", k + 1
            else:
                name = " ".join(w[1:])
                if not name:
                    raise bad(f"line {ln}: {kw} without a name")
                if name in taken:
                    raise bad(f"line {ln}: duplicate joint name {name!r}")
            names.append(name)
            taken.add(name)
            parents.append(stack[-1] if stack else -1)
            offs.append(None)
            ends.append(kw == "End")
            pending = len(names) - 1
        elif kw == "{":
            if pending is None:
                raise bad(f"line {ln}: '{{' without a joint")
            stack.append(pending)
            pending = None
        elif kw == "}":
            if not stack:
                raise bad(f"line {ln}: unbalanced '}}'")
            j = stack.pop()
            if offs[j] is None:
                raise bad(f"joint {names[j]!r} has no OFFSET")
        elif kw == "OFFSET":
            if not stack or len(w) != 4:
                raise bad(f"line {ln}: OFFSET needs 3 numbers inside a joint")
            try:
                off = [float(v) for v in w[1:]]
            except ValueError:
                raise bad(f"line {ln}: OFFSET values must be numbers") from None
            if not all(math.isfinite(v) for v in off):
                raise bad(f"line {ln}: OFFSET values must be finite")
            offs[stack[-1]] = off
        elif kw == "CHANNELS":
            ok = stack and not ends[stack[-1]] and len(w) >= 2 and w[1].isascii() and w[1].isdigit() \
                and len(w[1]) < 4 and len(w) == 2 + int(w[1]) and set(w[2:]) <= _CHANNELS
            if not ok:
                raise bad(f"line {ln}: malformed CHANNELS line")
        else:
            raise bad(f"line {ln}: unexpected {kw!r}")
    if pending is not None or stack:
        j = pending if pending is not None else stack[-1]
        raise bad(f"file ends inside joint {names[j]!r} (truncated?)")
    if not names:
        raise bad("no ROOT joint in HIERARCHY")
    pos = np.zeros((len(names), 3))
    for j, p in enumerate(parents):  # BVH rest rotations are identity: offsets add up
        pos[j] = np.array(offs[j]) + (pos[p] if p >= 0 else 0.0)
    # A zero-length End Site adds no bone (our exporter writes one under every leaf joint).
    keep = [j for j in range(len(names)) if not (ends[j] and not any(offs[j]))]
    new = {j: k for k, j in enumerate(keep)}
    return Skeleton([names[j] for j in keep], [new.get(parents[j], -1) for j in keep],
                    pos[keep], [ends[j] for j in keep], "bvh")


# ---- glTF 2.0 -------------------------------------------------------------------------------
# glTF is JSON plus binary buffers and we need five fields of it (nodes, skins, accessors,
# bufferViews, buffers), so it is read with json/struct/numpy here: pygltflib would add three
# transitive packages, does not decode accessors, and raises mixed error types on bad input.
_GLB_JSON, _GLB_BIN = 0x4E4F534A, 0x004E4942
_CTYPE = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_MAX_ZEROS = 1 << 22  # values of an accessor without a bufferView (all zeros): beyond, a bad count


class _Gltf:
    """A parsed glTF document with lazy buffer and accessor access; errors name the file."""

    def __init__(self, path: Path):
        self.where, self.folder = str(path), path.parent
        data = _read(path)
        self.glb_bin = None
        try:
            if data[:4] == b"glTF":
                doc = self._glb(data)
            else:
                doc = json.loads(data.decode("utf-8"))
        except RigError:
            raise
        except (ValueError, RecursionError, struct.error) as e:  # bad UTF-8 or JSON, deep nesting
            raise self.bad(f"not a glTF file ({_one_line(e)})") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("asset"), dict):
            raise self.bad("not a glTF file (no \"asset\" object)")
        self.doc = doc
        self._buffers: dict[int, bytes] = {}

    def bad(self, msg: str) -> RigError:
        return RigError(f"{self.where}: {msg}")

    def _glb(self, data: bytes) -> dict:
        _, version, length = struct.unpack_from("<4sII", data, 0)
        if version != 2:
            raise self.bad(f"GLB container version {version} (expected 2)")
        if length > len(data):
            raise self.bad(f"truncated GLB ({len(data)} of {length} bytes)")
        off, doc = 12, None
        while off + 8 <= length:
            size, kind = struct.unpack_from("<II", data, off)
            chunk = data[off + 8: off + 8 + size]
            if len(chunk) < size:
                raise self.bad("truncated GLB chunk")
            if kind == _GLB_JSON and doc is None:
                doc = json.loads(chunk.decode("utf-8"))
            elif kind == _GLB_BIN and self.glb_bin is None:
                self.glb_bin = chunk
            off += 8 + ((size + 3) & ~3)
        if doc is None:
            raise self.bad("GLB without a JSON chunk")
        return doc

    def list(self, key: str) -> list:
        v = self.doc.get(key, [])
        return v if isinstance(v, list) else []

    def buffer(self, i: int) -> bytes:
        if i not in self._buffers:
            try:
                b = self.list("buffers")[i]
                uri = b.get("uri")
                if uri is None:
                    data = self.glb_bin
                elif uri.startswith("data:"):
                    data = base64.b64decode(uri.split(",", 1)[1])
                else:  # a regular file beside it (not a device or a pipe that never ends)
                    file = self.folder / unquote(uri)
                    if not file.is_file():
                        raise FileNotFoundError(uri)
                    data = file.read_bytes()
            except OSError:
                raise self.bad(f"buffer file {uri!r} not found next to it") from None
            except (IndexError, AttributeError, ValueError, TypeError):
                raise self.bad(f"buffer {i} is missing or malformed") from None
            if data is None:
                raise self.bad(f"buffer {i} has no data")
            self._buffers[i] = data
        return self._buffers[i]

    def accessor(self, i: int) -> np.ndarray:
        """[count, components] float64 (normalized integers scaled to 0..1 or -1..1)."""
        try:
            a = self.list("accessors")[i]
            dt, n, count = np.dtype(_CTYPE[a["componentType"]]), _NCOMP[a["type"]], int(a["count"])
            if "bufferView" not in a:
                if not 0 <= count * n <= _MAX_ZEROS:
                    raise ValueError(f"count {count} without a bufferView")
                return np.zeros((count, n))
            bv = self.list("bufferViews")[a["bufferView"]]
            buf = self.buffer(bv["buffer"])
            start = bv.get("byteOffset", 0) + a.get("byteOffset", 0)
            stride = bv.get("byteStride") or dt.itemsize * n
            if count and start + stride * (count - 1) + dt.itemsize * n > len(buf):
                raise ValueError("runs past its buffer")
            out = np.ndarray((count, n), dt, buffer=buf, offset=start, strides=(stride, dt.itemsize))
            out = out.astype(np.float64)
        except RigError:
            raise
        except (IndexError, KeyError, TypeError, ValueError, OverflowError) as e:  # Overflow: a count of inf
            raise self.bad(f"accessor {i} is malformed ({_one_line(e)})") from None
        if a.get("normalized") and dt.kind in "iu":
            out = np.maximum(out / np.iinfo(dt).max, -1.0)
        return out


_MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp", ".ktx2": "image/ktx2"}


def pack_glb(path) -> bytes:
    """A .gltf (or .glb) and the files it refers to as one self-contained GLB: every buffer
    (embedded, a data: URI or a file beside it) concatenated into the binary chunk, each at a
    4-byte boundary with its bufferViews moved along, and every image given by a URI stored in
    the chunk too (a bufferView and its mimeType). What the page loads as a rig's mesh is one
    file with one size and sha256 (the manifest's `mesh` entry); a glTF exported with separate
    files (Blender's "glTF Separate") would otherwise lose its .bin and textures on the way.
    RigError (naming the file) when a buffer or an image is missing or malformed."""
    path = Path(path)
    g = _Gltf(path)
    doc = json.loads(json.dumps(g.doc))  # a copy to rewrite
    blob, starts = bytearray(), []

    def append(data: bytes) -> int:
        blob.extend(b"\0" * (-len(blob) % 4))
        starts.append(len(blob))
        blob.extend(data)
        return starts[-1]
    buffers = g.list("buffers")
    for i in range(len(buffers)):
        append(g.buffer(i))
    views = doc.get("bufferViews", []) if isinstance(doc.get("bufferViews"), list) else []
    for v in views:
        if not isinstance(v, dict) or not isinstance(v.get("buffer"), int) or not 0 <= v["buffer"] < len(buffers):
            raise g.bad("a bufferView without a valid buffer")
        v["byteOffset"] = starts[v["buffer"]] + int(v.get("byteOffset", 0))
        v["buffer"] = 0
    for k, im in enumerate(doc.get("images", []) if isinstance(doc.get("images"), list) else []):
        uri = im.get("uri") if isinstance(im, dict) else None
        if not isinstance(uri, str):
            continue  # already in a bufferView
        if uri.startswith("data:"):
            head, _, body = uri.partition(",")
            try:
                data, mime = base64.b64decode(body), head[5:].split(";")[0]
            except ValueError:
                raise g.bad(f"image {k}: a malformed data: URI") from None
        else:
            file = path.parent / unquote(uri)
            if not file.is_file():
                raise g.bad(f"image file {uri!r} not found next to it")
            data, mime = file.read_bytes(), _MIME.get(file.suffix.lower(), "application/octet-stream")
        views.append({"buffer": 0, "byteOffset": append(data), "byteLength": len(data)})
        im.pop("uri")
        im["bufferView"], im["mimeType"] = len(views) - 1, im.get("mimeType", mime)
    if views:
        doc["bufferViews"] = views
    blob.extend(b"\0" * (-len(blob) % 4))
    doc["buffers"] = [{"byteLength": len(blob)}] if blob else []
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<II", len(text), _GLB_JSON) + text
    if blob:
        chunks += struct.pack("<II", len(blob), _GLB_BIN) + bytes(blob)
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def _local(node: dict) -> np.ndarray:
    """[4, 4] local transform of a glTF node (column-major matrix, or T * R * S)."""
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
    x, y, z, w = node.get("rotation", (0.0, 0.0, 0.0, 1.0))
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = rot * np.array(node.get("scale", (1.0, 1.0, 1.0)), dtype=np.float64)
    m[:3, 3] = node.get("translation", (0.0, 0.0, 0.0))
    return m


def read_gltf(path: Path) -> Skeleton:
    g = _Gltf(path)
    nodes = g.list("nodes")
    if not nodes:
        raise g.bad("no nodes (nothing to import)")
    if not all(isinstance(n, dict) for n in nodes):
        raise g.bad("malformed nodes")
    parent = {}
    for i, n in enumerate(nodes):
        if not isinstance(n.get("children", []), list):
            raise g.bad(f"node {i} children must be a list of node indices")
        for c in n.get("children", []):
            if not isinstance(c, int) or not 0 <= c < len(nodes) or c in parent or c == i:
                raise g.bad(f"node {i} has a bad or shared child {c!r}")
            parent[c] = i
    try:
        world = _world_matrices(nodes, parent)
    except (TypeError, ValueError, OverflowError) as e:  # Overflow: a 400-digit integer
        raise g.bad(f"malformed node transform ({_one_line(e)})") from None
    skins = g.list("skins")
    skin = skins[0] if skins and isinstance(skins[0], dict) else None
    if skin is not None:
        joints = skin.get("joints")
        if not isinstance(joints, list) or not joints or not all(
                isinstance(j, int) and 0 <= j < len(nodes) for j in joints):
            raise g.bad("skin 0 has no valid joints")
        joints = list(dict.fromkeys(joints))
    else:  # no skin: every node that is not a mesh, camera or light is a bone candidate
        joints = [i for i, n in enumerate(nodes) if not {"mesh", "camera", "skin"} & n.keys()]
        if not joints:
            raise g.bad("no skin and no skeleton nodes")
    jset = set(joints)

    def joint_parent(i):
        i = parent.get(i)
        while i is not None and i not in jset:
            i = parent.get(i)
        return i

    order = _parents_first(joints, joint_parent)
    bind = _bind_matrices(g, skin, order, world, joint_parent)
    # Leaf nodes hanging off joints with no mesh ("Head_end", "Foot.L_end") are end sites.
    ends = {}
    for j in order:
        for c in nodes[j].get("children", []):
            if c not in jset and not nodes[c].get("children") and not {"mesh", "camera", "skin"} & nodes[c].keys():
                ends.setdefault(j, []).append(c)
    names, parents, mats, is_end, used, node_of = [], [], [], [], set(), []
    at = {}

    def add(name, par, mat, end, node):
        base, k = name, 2
        while name in used:
            name, k = f"{base}.{k}", k + 1
        used.add(name)
        names.append(name)
        parents.append(par)
        mats.append(mat)
        is_end.append(end)
        node_of.append(node)
        return len(names) - 1

    for j in order:
        p = joint_parent(j)
        at[j] = add(str(nodes[j].get("name") or f"node{j}"), at[p] if p is not None else -1, bind[j], False, j)
        for c in ends.get(j, []):
            add(str(nodes[c].get("name") or f"{names[at[j]]}_end"), at[j], bind[j] @ _local(nodes[c]), True, c)
    pos = np.array([m[:3, 3] for m in mats])
    skel = Skeleton(names, parents, pos, is_end, "gltf", node_of)
    if skin is not None:
        _add_mesh_tips(g, skin, skel, {j: at[j] for j in order}, bind.get("_mesh"))
    return skel


def _world_matrices(nodes: list, parent: dict) -> dict:
    world = {}
    for i in range(len(nodes)):
        chain = []
        while i is not None and i not in world:
            if i in chain:
                raise ValueError("node cycle")
            chain.append(i)
            i = parent.get(i)
        base = world[i] if i is not None else np.eye(4)
        for k in reversed(chain):
            base = base @ _local(nodes[k])
            world[k] = base
    return world


def _parents_first(joints: list[int], joint_parent) -> list[int]:
    """Joint order with every parent before its children, otherwise keeping the file's order."""
    out, seen = [], set()
    for j in joints:
        chain = []
        while j is not None and j not in seen:
            chain.append(j)
            seen.add(j)
            j = joint_parent(j)
        out.extend(reversed(chain))
    return out


def _bind_matrices(g: _Gltf, skin, order, world, joint_parent) -> dict:
    """node -> [4, 4] bind-pose world matrix; key "_mesh" -> [4, 4] mesh-to-world at bind.

    With inverseBindMatrices, the bind pose of joint j in mesh space is inv(IBM_j); M = W_top *
    IBM_top (W = the node's world matrix, top = the first root joint) carries mesh space to the
    world with the file's axes and scale, so bind_j = M * inv(IBM_j). The node pose is used when
    there are no inverse bind matrices (or they are singular).
    """
    if skin is None or "inverseBindMatrices" not in skin:
        return {j: world[j] for j in order}
    ibm = g.accessor(skin["inverseBindMatrices"])
    if ibm.shape != (len(skin["joints"]), 16) or not np.isfinite(ibm).all():
        raise g.bad("skin 0 inverseBindMatrices do not match its joints")
    ibm = ibm.reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major storage
    k_of = {j: k for k, j in reversed(list(enumerate(skin["joints"])))}
    top = next(j for j in order if joint_parent(j) is None)
    try:
        inv = {j: np.linalg.inv(ibm[k_of[j]]) for j in order}
    except np.linalg.LinAlgError:
        return {j: world[j] for j in order}
    M = world[top] @ ibm[k_of[top]]
    out = {j: M @ inv[j] for j in order}
    out["_mesh"] = M
    return out


def _add_mesh_tips(g: _Gltf, skin: dict, skel: Skeleton, index: dict, mesh_to_world) -> None:
    """Give leaf joints with skinned vertices an end site at the far end of those vertices.

    glTF stores no bone tails, so a leaf bone (a robot's forearm with the fist modelled on it,
    a head) has no length; its vertices show where it ends. For a leaf joint at head h with
    dominant vertices V [n, 3]: u = direction of mean(V - h), tip = h + u * max((V - h) . u).
    Updates skel in place, appending "<joint>_end" end sites.
    """
    if mesh_to_world is None:
        mesh_to_world = np.eye(4)
    nodes, meshes = g.list("nodes"), g.list("meshes")
    skin_i = g.list("skins").index(skin)
    verts: dict[int, list] = {}
    for n in nodes:
        m = n.get("mesh")
        if n.get("skin") != skin_i or type(m) is not int or not 0 <= m < len(meshes) or not isinstance(meshes[m], dict):
            continue
        prims = meshes[m].get("primitives", [])
        for prim in prims if isinstance(prims, list) else []:
            att = prim.get("attributes", {}) if isinstance(prim, dict) else None
            if not isinstance(att, dict) or not {"POSITION", "JOINTS_0", "WEIGHTS_0"} <= att.keys():
                continue
            p, jt, wt = (g.accessor(att[k]) for k in ("POSITION", "JOINTS_0", "WEIGHTS_0"))
            if not (len(p) == len(jt) == len(wt) and p.shape[1] >= 3 and jt.shape[1] == wt.shape[1]):
                continue
            p = p[:, :3] @ mesh_to_world[:3, :3].T + mesh_to_world[:3, 3]  # [n, 3] bind world
            best = np.argmax(wt, axis=1)
            dominant = jt[np.arange(len(jt)), best].astype(int)
            strong = wt[np.arange(len(wt)), best] > 0.5
            for k in np.unique(dominant[strong]):
                verts.setdefault(int(k), []).append(p[strong & (dominant == k)])
    has_child = set(skel.parents)
    extent = float(np.ptp(skel.pos[:, 1])) or 1.0
    taken = set(skel.names)
    for k, node in enumerate(skin["joints"]):
        j = index.get(node)
        if j is None or j in has_child or k not in verts:
            continue
        v = np.concatenate(verts[k]) - skel.pos[j]  # [n, 3] relative to the joint
        mean = v.mean(axis=0)
        if len(v) < 4 or np.linalg.norm(mean) < 1e-9:
            continue
        u = mean / np.linalg.norm(mean)
        length = float((v @ u).max())
        if length > 1e-3 * extent:
            skel.names.append(_unique(f"{skel.names[j]}_end", taken))
            taken.add(skel.names[-1])
            skel.parents.append(j)
            skel.pos = np.vstack([skel.pos, skel.pos[j] + u * length])
            skel.end.append(True)
            skel.nodes.append(None)


def _unique(name: str, taken: set[str]) -> str:
    base, k = name, 2
    while name in taken:
        name, k = f"{base}{k}", k + 1
    return name
