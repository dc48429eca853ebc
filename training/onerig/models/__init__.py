"""Named model registry: `fe-moe`, `fc-cat-dec-moe`, `fc-in-rbf-lstm`, `fs-moe`, ...

A name is technique[-cluster]-mogen; `build(name, joints, selected, key)` returns an OMG.
"""
from __future__ import annotations

from onerig.errors import OneRigError
from onerig.models.layers import CLUSTERS
from onerig.models.omg import OMG, OMGConfig

MOGENS = ("moe", "lstm")


def _names() -> list[str]:
    out = []
    for mg in MOGENS:
        out += [f"fe-{mg}", f"fs-{mg}"]
        out += [f"{t}-{c}-{mg}" for t in ("fc-in", "fc-cat") for c in CLUSTERS]
    return sorted(out)


REGISTRY = _names()


def parse_name(name: str) -> dict:
    if name not in REGISTRY:
        raise OneRigError(f"unknown model {name!r}; known: {', '.join(REGISTRY)}")
    parts = name.split("-")
    mogen = parts[-1]
    if parts[0] == "fc":
        return {"technique": f"fc-{parts[1]}", "cluster": parts[2], "mogen": mogen}
    return {"technique": parts[0], "cluster": None, "mogen": mogen}


def config_for(name: str, joints: int, selected: list[int], key: list[int], **overrides) -> OMGConfig:
    return OMGConfig(**parse_name(name), joints=joints, selected=list(selected), key=list(key), **overrides)


def build(name: str, joints: int, selected: list[int], key: list[int], **overrides) -> OMG:
    return OMG(config_for(name, joints, selected, key, **overrides))
