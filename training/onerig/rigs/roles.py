"""Role detection: which joint of an imported skeleton is the hips, the left hand, ...

Names give hints, structure decides. Every joint name is reduced to a side (left/right/None) and a
body-part "kind" (hand, forearm, generic "arm", ...) by splitting it into words, so that
`mixamorig:LeftForeArm`, `lowerarm_l`, `forearm.L`, `Bip001 L Forearm` and `LeftElbow` all read
as (left, forearm). Roles are then chosen on chains: a limb is the run of same-side limb joints
above its hand (or foot), and the roles inside it are picked by name, falling back to position in
the chain where names are generic (`arm_joint_L_1..3`). The chest is the joint both arms hang
from, the hips is where the legs and the spine meet, the spine is the path between them. Twist
and roll joints, fingers, IK/control helpers and end sites never take a role but stay joints.

`detect_roles(names, parents, offsets)` returns the roles it found (possibly incomplete);
`missing_roles(roles)` lists what a rig still needs.
"""
from __future__ import annotations

import re

import numpy as np

from onerig.rigs import OPTIONAL_ROLES, ROLE_NAMES

REQUIRED = ("spine",) + tuple(r for r in ROLE_NAMES if r not in OPTIONAL_ROLES)

# Words that carry no body-part meaning: rig prefixes (Bip001, DEF-, CC_Base_, ValveBiped) and
# filler ("joint", "bone", "jnt").
_NOISE = {"bip", "def", "org", "cc", "base", "valve", "biped", "mixamorig", "jnt", "joint",
          "bone", "bn", "b", "j", "skel", "sk", "c", "m", "armature"}
_HELPER_WORDS = {"ik", "fk", "ctl", "mch", "aux"}  # whole words only: "ik" is inside other words
_SIDE_WORDS = {"l": "left", "left": "left", "lf": "left", "lft": "left",
               "r": "right", "right": "right", "rt": "right", "rgt": "right"}
# (kind, substrings of the squashed name), tested in order: the first hit wins, so "forearm"
# is tested before "arm", "upleg" before "leg" and "thumb" before "hand".
_KINDS = (
    ("helper", ("control", "ctrl", "target", "pole", "orient", "helper")),
    ("twist", ("twist", "roll")),
    ("finger", ("thumb", "index", "middle", "ring", "pinky", "pinkie", "little", "finger",
                "palm", "metacarpal", "digit")),
    ("toe", ("toe", "ball")),
    ("foot", ("foot", "ankle")),
    ("hand", ("hand", "wrist")),
    ("forearm", ("forearm", "lowerarm", "loarm", "elbow")),
    ("upper_arm", ("upperarm", "uparm", "humerus")),
    ("clavicle", ("clavicle", "collar", "clav")),
    ("shoulder", ("shoulder", "shldr")),  # clavicle (Mixamo, Unity) or upper arm (CMU): see _arm
    ("thigh", ("thigh", "upleg", "upperleg", "femur")),
    ("shin", ("shin", "calf", "knee", "lowerleg", "loleg", "tibia")),
    ("arm", ("arm",)),  # generic: upper arm in Mixamo/CMU "LeftArm", any segment in "arm_1"
    ("leg", ("leg",)),  # generic: shin in Mixamo "LeftLeg", thigh in "leg_1"
    ("hips", ("hips", "hip", "pelvis")),  # with a side, "hip" is a thigh (CMU LeftHip)
    ("neck", ("neck",)),
    ("head", ("head",)),
    ("spine", ("spine", "chest", "torso", "abdomen", "back", "waist", "belly", "stomach",
               "lumbar", "thorax")),
)
_LIMB_WORDS = {w for _, words in _KINDS[2:] for w in words}
_ARM_KINDS = {"clavicle", "shoulder", "upper_arm", "arm", "forearm", "hand"}
_LEG_KINDS = {"thigh", "leg", "shin", "foot"}


def words(name: str) -> list[str]:
    """Lower-case words of a joint name: 'mixamorig:LeftUpLeg' -> ['left', 'up', 'leg']."""
    name = name.rsplit(":", 1)[-1]  # namespaces such as "mixamorig:"
    return [w.lower() for w in re.findall(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+", name)]


def classify(name: str) -> tuple[str | None, str | None]:
    """(side, kind) of a joint name; side is 'left'/'right'/None, kind a _KINDS key, 'end' or None."""
    side, body = None, []
    for w in words(name):
        if w in _SIDE_WORDS:
            side = _SIDE_WORDS[w]
            continue
        for prefix, s in (("left", "left"), ("right", "right"), ("l", "left"), ("r", "right")):
            rest = w[len(prefix):]  # "lhand" (CMU), "leftarm": a side glued to a body word
            if w.startswith(prefix) and any(rest.startswith(k) for k in _LIMB_WORDS):
                side, w = s, rest
                break
        if not w.isdigit() and w not in _NOISE:
            body.append(w)
    squashed = "".join(body)
    if _HELPER_WORDS & set(body):
        return side, "helper"
    if body and (body[-1] in ("end", "nub", "tip", "top") or squashed.endswith("end")):
        return side, "end"
    for kind, keys in _KINDS:
        if any(k in squashed for k in keys):
            if kind == "hips" and side:
                kind = "thigh"
            return side, kind
    return side, None


def _bare(name: str) -> str:
    """The body words of a name squashed together: 'Bip001 Head' -> 'head'."""
    return "".join(w for w in words(name) if w not in _NOISE and w not in _SIDE_WORDS and not w.isdigit())


class _Tree:
    """Parent/child structure and world rest positions of a skeleton, for the chain queries.

    Queries stay near-linear in the joint count (sets, one pass in topological order): a file
    with thousands of joints in one chain must not take minutes.
    """

    def __init__(self, names, parents, offsets):
        self.names = list(names)
        self.parents = [int(p) for p in parents]
        offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 3)
        self.length = np.linalg.norm(offsets, axis=1)  # [J] length of each joint's offset
        self.order = self.topo_order()
        self.pos = np.zeros((len(self.names), 3))  # [J, 3] world rest positions
        self.depth = [0] * len(self.names)  # [J] number of strict ancestors
        for j in self.order:
            p = self.parents[j]
            self.pos[j] = offsets[j] + (self.pos[p] if p >= 0 else 0.0)
            self.depth[j] = self.depth[p] + 1 if p >= 0 else 0
        self.children = [[] for _ in self.names]
        for j in self.order:
            if self.parents[j] >= 0:
                self.children[self.parents[j]].append(j)

    def topo_order(self) -> list[int]:
        seen, out = set(), []
        for j in range(len(self.parents)):
            chain = []
            while j >= 0 and j not in seen:
                chain.append(j)
                seen.add(j)
                j = self.parents[j]
            out.extend(reversed(chain))
        return out

    def ancestors(self, j: int) -> list[int]:
        """Strict ancestors of j, nearest first."""
        out = []
        while self.parents[j] >= 0:
            j = self.parents[j]
            out.append(j)
        return out

    def is_ancestor(self, a: int, b: int) -> bool:
        """True if a is b or an ancestor of b (walks up from b no further than a's depth)."""
        while b >= 0 and self.depth[b] > self.depth[a]:
            b = self.parents[b]
        return a == b

    def subtree(self, top: int) -> set[int]:
        """top and every joint below it."""
        out, stack = set(), [top]
        while stack:
            j = stack.pop()
            out.add(j)
            stack.extend(self.children[j])
        return out

    def lca(self, joints: list[int]) -> int | None:
        common = None
        for j in joints:
            line = [j] + self.ancestors(j)
            on_line = set(line)
            common = line if common is None else [a for a in common if a in on_line]
        return common[0] if common else None

    def path(self, top: int, bottom: int) -> list[int]:
        """Joints from just below `top` down to `bottom` (inclusive), root-first."""
        out = []
        while bottom != top and bottom >= 0:
            out.append(bottom)
            bottom = self.parents[bottom]
        return out[::-1]


def detect_roles(joint_names, parents, offsets) -> dict:
    """Roles found for a skeleton: role -> joint name, "spine" -> list of joint names.

    joint_names [J], parents [J] (-1 for roots; several roots are allowed, e.g. IK helpers next
    to the skeleton), offsets [J, 3] in the parent frame with identity rest rotations (any unit,
    any up axis). Roles that cannot be found are left out; see missing_roles().
    """
    t = _Tree(joint_names, parents, offsets)
    tags = [classify(n) for n in t.names]
    # Limb joints without a side word take it from their position (left is +X in our convention).
    sides = [s if s or k not in _ARM_KINDS | _LEG_KINDS | {"toe"} else
             ("left" if t.pos[j, 0] > 1e-9 else "right" if t.pos[j, 0] < -1e-9 else None)
             for j, (s, k) in enumerate(tags)]
    kinds = [k for _, k in tags]
    roles: dict[str, object] = {}
    for side in ("left", "right"):
        roles.update(_arm(t, kinds, sides, side))
        roles.update(_leg(t, kinds, sides, side))
    _trunk(t, kinds, roles)
    return {r: ([t.names[j] for j in v] if r == "spine" else t.names[v]) for r, v in roles.items()}


def missing_roles(roles: dict) -> list[str]:
    return [r for r in REQUIRED if r not in roles]


def _chain(t: _Tree, kinds, sides, side, allowed, tip_kind) -> tuple[list[int], int | None]:
    """The limb chain of one side: (chain root-first, index of its tip joint or None).

    Candidates are same-side joints of `allowed` kinds. The tip is the shallowest `tip_kind` joint
    that hangs below another candidate (an IK foot bone beside the leg does not count); without
    one, the deepest candidate ends a chain of generic names.
    """
    cand = [j for j in range(len(t.names)) if sides[j] == side and kinds[j] in allowed]
    is_cand = set(cand)
    # per joint: does a non-tip candidate lie above it; how many candidates lie above it
    above_other, above = [False] * len(t.names), [0] * len(t.names)
    for j in t.order:
        p = t.parents[j]
        if p >= 0:
            above_other[j] = above_other[p] or (p in is_cand and kinds[p] != tip_kind)
            above[j] = above[p] + (p in is_cand)
    tips = [j for j in cand if kinds[j] == tip_kind and above_other[j]]
    if tips:
        tip = min(tips, key=lambda j: t.depth[j])
    elif cand:
        tip = max(cand, key=lambda j: (above[j], -j))
    else:
        return [], None
    chain = [a for a in reversed(t.ancestors(tip)) if a in is_cand and kinds[a] != tip_kind] + [tip]
    return chain, (len(chain) - 1 if kinds[tip] == tip_kind else None)


def _last(t: _Tree, chain: list[int], kinds, wanted) -> int | None:
    """The lowest `wanted` joint of a chain, moved up to the start of its run of same-kind
    joints (Rigify splits bones: forearm, forearm.001) and then past zero-length helpers."""
    hits = [i for i, j in enumerate(chain) if kinds[j] in wanted]
    if not hits:
        return None
    i = hits[-1]
    while i > 0 and kinds[chain[i - 1]] == kinds[chain[i]]:
        i -= 1
    while i < hits[-1] and t.length[chain[i]] < 1e-9:  # CMU LHipJoint before LeftHip
        i += 1
    return chain[i]


def _split(t: _Tree, above: list[int], kinds, wanted, generic: bool):
    """Pick the lowest `wanted` joint of `above` (or, in a generic chain, the lowest joint) and
    return (joint, the joints above it); (None, above) when there is none."""
    j = _last(t, above, kinds, wanted)
    if j is None and generic and above:
        j = above[-1]
    return (j, above[:above.index(j)]) if j is not None else (None, above)


def _arm(t, kinds, sides, side) -> dict:
    chain, h = _chain(t, kinds, sides, side, _ARM_KINDS, "hand")
    core = [j for j in chain if kinds[j] not in ("clavicle", "shoulder")]
    generic = bool(core) and all(kinds[j] == "arm" for j in core)
    if h is None and generic and len(core) >= 3:
        h = len(chain) - 1  # generic names ("arm_joint_L_1..3"): the chain ends at the hand
    out = {}
    if h is not None:
        out[f"{side}_hand"] = chain[h]
        chain = chain[:h]
    generic = generic or h is not None  # below a named hand, position decides
    fore, above = _split(t, chain, kinds, {"forearm"}, generic)
    # "shoulder" is the upper arm only where no arm-named joint follows it (CMU LeftShoulder).
    upper, above = _split(t, above, kinds, {"upper_arm", "arm", "shoulder"}, generic and fore is not None)
    for role, j in (("forearm", fore), ("upper_arm", upper)):
        if j is not None:
            out[f"{side}_{role}"] = j
    if upper is not None and above:
        out[f"{side}_shoulder"] = above[-1]
    return out


def _leg(t, kinds, sides, side) -> dict:
    chain, f = _chain(t, kinds, sides, side, _LEG_KINDS, "foot")
    out, toe = {}, None
    if f is None and len(chain) >= 3 and all(kinds[j] == "leg" for j in chain):
        # Generic names ("leg_joint_L_1..5"): thigh, shin, foot and toe from the top, after any
        # zero-length helper at the hip (like CMU's LHipJoint).
        while len(chain) > 3 and t.length[chain[0]] < 1e-9:
            chain = chain[1:]
        out = {f"{side}_thigh": chain[0], f"{side}_shin": chain[1], f"{side}_foot": chain[2]}
        toe = chain[3] if len(chain) > 3 else None
        foot = chain[2]
    else:
        foot = chain[f] if f is not None else None
        above = chain[:f] if f is not None else chain
        shin, above = _split(t, above, kinds, {"shin"}, False)
        if shin is None:
            shin, above = _split(t, above, kinds, {"leg"}, foot is not None)
        thigh, above = _split(t, above, kinds, {"thigh", "leg"}, foot is not None and shin is not None)
        for role, j in (("foot", foot), ("shin", shin), ("thigh", thigh)):
            if j is not None:
                out[f"{side}_{role}"] = j
    if foot is not None and toe is None:
        # The toe is named, or else the foot's only child that is not an end site or helper.
        named = [j for j in sorted(t.subtree(foot)) if kinds[j] == "toe" and j != foot]
        plain = [c for c in t.children[foot] if kinds[c] not in ("end", "helper", "twist", "finger")]
        toe = min(named, key=lambda j: t.depth[j]) if named else (plain[0] if len(plain) == 1 else None)
    if toe is not None:
        out[f"{side}_toe"] = toe
    return out


def _trunk(t: _Tree, kinds, roles: dict) -> None:
    """Chest, hips, spine, neck and head, given the limbs found so far (updates roles)."""
    tops = [roles.get(f"{s}_shoulder", roles.get(f"{s}_upper_arm")) for s in ("left", "right")]
    tops = [j for j in tops if j is not None]
    chest = t.lca([t.parents[j] for j in tops if t.parents[j] >= 0]) if tops else None
    thighs = [roles[f"{s}_thigh"] for s in ("left", "right") if f"{s}_thigh" in roles]
    meet = t.lca(thighs + ([chest] if chest is not None else []))
    if meet is not None:
        # A named hips/pelvis wins when it is above where the legs and spine meet (3ds Max Biped
        # hangs the thighs off the first spine joint); otherwise the meeting joint is the hips.
        named = [a for a in [meet] + t.ancestors(meet) if kinds[a] == "hips"]
        hips = named[0] if named else meet
        roles["hips"] = hips
        if chest is not None and chest != hips and t.is_ancestor(hips, chest):
            roles["chest"] = chest
            roles["spine"] = t.path(hips, chest)
    if "chest" not in roles:
        return
    chest = roles["chest"]
    arms = set().union(*(t.subtree(a) for a in tops))
    above = sorted(t.subtree(chest) - arms - {chest})  # the chest's joints that are not in an arm
    heads = [j for j in above if kinds[j] == "head"]
    if heads:  # exact "head" before "headtracker"-like names, then the shallowest
        head = min(heads, key=lambda j: (_bare(t.names[j]) != "head", t.depth[j]))
    else:
        # Unnamed: follow the longest child chain above the chest to its last non-end joint.
        head, j, in_above = None, chest, set(above)
        reach = np.linalg.norm(t.pos - t.pos[chest], axis=1)  # [J] distance from the chest
        farthest = np.full(len(t.names), -np.inf)  # [J] the largest reach of the above-chest joints
        farthest[above] = reach[above]           # in each joint's subtree (children first)
        for k in reversed(t.order):
            if t.parents[k] >= 0:
                farthest[t.parents[k]] = max(farthest[t.parents[k]], farthest[k])
        while True:
            kids = [c for c in t.children[j] if c in in_above and kinds[c] not in ("end", "helper")]
            if not kids:
                break
            j = max(kids, key=lambda c: farthest[c])
            head = j
    if head is None:
        return
    roles["head"] = head
    between = t.path(chest, head)[:-1]
    necks = [j for j in between if kinds[j] == "neck"]
    neck = next((j for j in necks if t.length[j] > 1e-9), necks[0] if necks else None)
    if neck is None and between:
        neck = between[0]
    if neck is not None:
        roles["neck"] = neck
