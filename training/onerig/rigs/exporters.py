"""Export a rig's rest skeleton as BVH or glTF 2.0 (.gltf with an embedded buffer, or .glb).

Both formats carry names, parents and rest offsets (metres, Y up, facing +Z), which is what
import_rig() reads back. Neither carries roles or DOF limits: importing detects roles again and
assigns default DOF. BVH nests joints, so a round trip returns them in depth-first order.
"""
from __future__ import annotations

import base64
import json
import struct
from pathlib import Path

import numpy as np

from onerig.rigs import Rig


def _children(rig: Rig) -> list[list[int]]:
    kids: list[list[int]] = [[] for _ in range(rig.num_joints)]
    for j, p in enumerate(rig.parents):
        if p >= 0:
            kids[int(p)].append(j)
    return kids


def export_bvh(rig: Rig, path) -> None:
    """HIERARCHY with every joint as ROOT/JOINT (so leaf names survive: an End Site has no name)
    and a zero End Site under each leaf, as BVH readers expect; MOTION is one rest frame.

    The root's OFFSET is its rest position and the frame's root position channels repeat it,
    which suits readers that take those channels as absolute (most do).
    """
    kids = _children(rig)
    lines = ["HIERARCHY"]

    def fmt(v) -> str:
        return " ".join(f"{float(x):.6f}" for x in v)

    def write(j: int, depth: int) -> None:
        pad = "\t" * depth
        kw = "ROOT" if rig.parents[j] < 0 else "JOINT"
        lines.append(f"{pad}{kw} {rig.joint_names[j]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}\tOFFSET {fmt(rig.offsets[j])}")
        chans = "Xposition Yposition Zposition " if kw == "ROOT" else ""
        lines.append(f"{pad}\tCHANNELS {6 if kw == 'ROOT' else 3} {chans}Zrotation Xrotation Yrotation")
        for c in kids[j]:
            write(c, depth + 1)
        if not kids[j]:
            lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET 0.000000 0.000000 0.000000",
                          f"{pad}\t}}"])
        lines.append(f"{pad}}}")

    root = int(np.flatnonzero(rig.parents < 0)[0])
    write(root, 0)
    frame = list(rig.offsets[root]) + [0.0] * (3 * rig.num_joints)
    lines += ["MOTION", "Frames: 1", "Frame Time: 0.033333", fmt(frame)]
    Path(path).write_text("\n".join(lines) + "\n")


def export_gltf(rig: Rig, path) -> None:
    """glTF 2.0: one node per joint (translation = rest offset, no rotation), one skin over all
    of them with inverse bind matrices (the inverse of each joint's rest world transform, a pure
    translation by -position). ".glb" writes the binary container, anything else .gltf JSON with
    the buffer embedded as a data URI.
    """
    path = Path(path)
    kids = _children(rig)
    pos = rig.rest_positions()  # [J, 3]
    ibm = np.tile(np.eye(4, dtype=np.float32), (rig.num_joints, 1, 1))  # [J, 4, 4]
    ibm[:, :3, 3] = -pos
    blob = ibm.transpose(0, 2, 1).astype("<f4").tobytes()  # glTF matrices are column-major
    nodes = []
    for j, name in enumerate(rig.joint_names):
        node = {"name": name, "translation": [float(v) for v in rig.offsets[j]]}
        if kids[j]:
            node["children"] = kids[j]
        nodes.append(node)
    root = int(np.flatnonzero(rig.parents < 0)[0])
    buffer = {"byteLength": len(blob)}
    glb = path.suffix.lower() == ".glb"
    if not glb:
        buffer["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    doc = {
        "asset": {"version": "2.0", "generator": "onerig exporters"},
        "scene": 0,
        "scenes": [{"name": rig.name, "nodes": [root]}],
        "nodes": nodes,
        "skins": [{"name": rig.name, "joints": list(range(rig.num_joints)),
                   "skeleton": root, "inverseBindMatrices": 0}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": rig.num_joints, "type": "MAT4"}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(blob)}],
        "buffers": [buffer],
    }
    if not glb:
        path.write_text(json.dumps(doc, indent=1) + "\n")
        return
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)  # chunks are 4-byte aligned: JSON pads with spaces
    blob += b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, total)
                     + struct.pack("<II", len(text), 0x4E4F534A) + text
                     + struct.pack("<II", len(blob), 0x004E4942) + blob)
