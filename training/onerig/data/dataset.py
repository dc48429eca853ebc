"""The per-rig dataset file: generation, schema, split, normalisation statistics.

One compressed file per rig, `<out>/<rig>.npz`, schema "onerig.dataset" version 1 (documented in
docs/data.md). Arrays:
  X             float32 [N, T, F]   features, layout in schema["features"] (see features.py)
  q             float32 [N, T, D]   raw DOF values (joint rotations, root translation)
  target_pos    float32 [N, T, 2, 3] hand targets, world
  target_quat   float32 [N, T, 2, 4] hand target rotations (x, y, z, w), world
  contacts      uint8   [N, T, K]   contact block function G per key joint
  split         int8    [N]         0 train, 1 val, 2 test (clip level, seed 2021, 80/10/10)
  subset16      bool    [N]         the thesis's 16% limited-data subset (20% of train)
  mean, std     float32 [F]         normalisation statistics of the train split
  events        int32   [E, 8]      per spawned target: see EVENT_COLUMNS
  clip_reps, clip_random_rotation, clip_radius, clip_mode   per-clip settings
  schema        str                 JSON: version, rig (full rig file), fps, feature layout
                                    and column names, generator config, key/selected joints
Files are written to a temporary name and renamed, so a file that exists is complete; an
existing file generated with the same settings is kept (generation resumes rig by rig).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import zipfile
from pathlib import Path

import numpy as np
import torch

from onerig.data.features import BLOCKS, compute_features, layout
from onerig.data.reaching import ReachConfig, ReachingGenerator
from onerig.kinematics import matrix_to_quat
from onerig.errors import OneRigError
from onerig.rigs import KEY_ROLES, SELECTED_ROLES, Rig

SCHEMA = "onerig.dataset"
SCHEMA_VERSION = 1
SPLIT_SEED = 2021
GENERATOR_VERSION = 6  # bump when the generator's output changes, so old files are regenerated
EVENT_COLUMNS = ("clip", "hand", "rep", "spawn_frame", "contact_frame", "reachable", "point", "outcome")
OUTCOMES = ("contacted", "missed", "cut_off", "not_spawned")  # outcome column codes 0..3
CONTACTED, MISSED, CUT_OFF, NOT_SPAWNED = range(len(OUTCOMES))
SPLITS = ("train", "val", "test")  # split column codes 0..2
TRAIN, VAL, TEST = range(len(SPLITS))


class DatasetError(OneRigError):
    """A file is not a readable dataset of this schema."""


def dataset_path(data: str | Path, rig: str) -> Path:
    """The dataset file of a rig (by name) in a data folder: <data>/<rig>.npz."""
    return Path(data) / f"{rig}.npz"


def split_indices(d: dict, split: str) -> np.ndarray:
    """Clip indices of one split ("train", "val" or "test") of a loaded dataset, or of all its
    clips ("all": for a held-out set such as the off-grid targets, every clip is a test clip)."""
    if split == "all":
        return np.arange(len(d["split"]))
    return np.nonzero(d["split"] == SPLITS.index(split))[0]


def generator_config(d: dict) -> ReachConfig:
    """The generator settings a loaded dataset was made with (contact radius, cylinder, ...)."""
    return ReachConfig.from_json(d["schema"]["generator"])


def event_column(events: np.ndarray, name: str) -> np.ndarray:
    """One column of the events array [E, 8] by its name in EVENT_COLUMNS."""
    return events[:, EVENT_COLUMNS.index(name)]


def column_names(rig: Rig) -> list[str]:
    """One name per feature column, e.g. "pos/LeftHand/x", "phase/left_hand/dsin"."""
    comps = {2: ("dsin", "dcos"), 3: ("x", "y", "z"), 6: ("fx", "fy", "fz", "ux", "uy", "uz")}
    names = []
    for name, _, width, per in BLOCKS:
        items = rig.joint_names if per == "joint" else KEY_ROLES
        if name == "cost_rot":
            cs = ("right", "up", "forward")
        else:
            cs = comps[width]
        names += [f"{name}/{it}/{c}" for it in items for c in cs]
    return names


def split_clips(n: int, seed: int = SPLIT_SEED):
    """Clip-level split: [N] int8 (0 train, 1 val, 2 test) and the 16% subset mask."""
    perm = np.random.default_rng(seed).permutation(n)
    n_train, n_val = int(round(0.8 * n)), int(round(0.1 * n))
    split = np.full(n, TEST, dtype=np.int8)
    split[perm[:n_train]] = TRAIN
    split[perm[n_train:n_train + n_val]] = VAL
    subset = np.zeros(n, dtype=bool)
    subset[perm[:int(round(0.2 * n_train))]] = True
    return split, subset


def train_stats(x: np.ndarray, split: np.ndarray):
    """Mean and std [F] over all frames of the train clips; near-constant columns get std 1."""
    tr = x[split == TRAIN].reshape(-1, x.shape[-1]).astype(np.float64)
    mean, std = tr.mean(0), tr.std(0)
    std = np.where(std < 1e-5, 1.0, std)
    return mean.astype(np.float32), std.astype(np.float32)


def config_hash(rig: Rig, cfg: ReachConfig) -> str:
    settings = dataclasses.asdict(cfg)
    if not cfg.long_holds:  # off (the thesis): hashed as before the
        del settings["hold_frames_max"]  # setting existed, so a thesis dataset's file stays current
    blob = json.dumps([rig.to_json(), settings, SCHEMA_VERSION, GENERATOR_VERSION],
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def event_outcomes(events: np.ndarray, frames: int, fps: float, cfg: ReachConfig) -> np.ndarray:
    """Outcome code per event: contacted, missed (gave up), cut off by the clip end, not spawned."""
    spawn, contact = event_column(events, "spawn_frame"), event_column(events, "contact_frame")
    out = np.full(len(events), MISSED)
    out[contact >= 0] = CONTACTED
    # an uncontacted target spawned too late to give up before the clip ended was cut off
    late = spawn + (cfg.reach_time_max + cfg.give_up_after) * fps >= frames
    out[(contact < 0) & late] = CUT_OFF
    out[spawn < 0] = NOT_SPAWNED
    return out


# The long-hold datasets that the default view's transfer trains on (TrainConfig.holds): every
# rig's data again, each reached target held 5-LONG_HOLD frames (ReachConfig.hold_frames_max),
# in this folder of the data folder: `python -m onerig data --all --hold-max 90 --out data/holds`
HOLDS_FOLDER = "holds"
LONG_HOLD = 90


def generate_rig(rig: Rig, cfg: ReachConfig, progress=None) -> dict:
    """Generate one rig's clips and features; returns the arrays of the dataset file."""
    t0 = time.time()
    gen = ReachingGenerator(rig, cfg)
    clips = gen.generate(progress)
    gen_seconds = time.time() - t0
    # round raw values to their stored precision first, so stored features are reproducible
    q = clips.q.astype(np.float32)
    tpos = clips.target_pos.astype(np.float32)
    tquat = matrix_to_quat(torch.tensor(clips.target_rot)).numpy().astype(np.float32)
    contacts = np.concatenate([clips.hand_contact, np.ones(clips.hand_contact.shape[:2] + (2,), bool)], -1)
    contacts = contacts.astype(np.uint8)  # feet: always on their (rest) targets
    x = np.concatenate([compute_features(rig, q[i:i + 64], tpos[i:i + 64], tquat[i:i + 64], contacts[i:i + 64],
                                         cfg.fps, gen.kin) for i in range(0, len(q), 64)])
    split, subset = split_clips(len(q))
    mean, std = train_stats(x, split)
    ev = clips.events
    events = np.concatenate([ev, event_outcomes(ev, cfg.frames, cfg.fps, cfg)[:, None]], 1).astype(np.int32)
    # a target the dynamic run touched is reachable whatever the static check said
    events[event_column(events, "outcome") == CONTACTED, EVENT_COLUMNS.index("reachable")] = 1
    lay = layout(rig)
    schema = {
        "schema": SCHEMA, "version": SCHEMA_VERSION, "rig": rig.to_json(), "fps": cfg.fps,
        "frames": cfg.frames, "clips": cfg.clips, "seed": cfg.seed, "split_seed": SPLIT_SEED,
        "features": {k: list(v) for k, v in lay.items()},
        "feature_order": [b[0] for b in BLOCKS],
        "columns": column_names(rig),
        "key_roles": list(KEY_ROLES), "key_joints": rig.key_joints,
        "selected_roles": list(SELECTED_ROLES), "selected_joints": rig.selected_joints,
        "dof_names": [f"{rig.joint_names[d.joint]}/{d.axis}" for d in rig.dofs],
        "event_columns": list(EVENT_COLUMNS), "outcomes": list(OUTCOMES),
        "generator": dataclasses.asdict(cfg), "config_hash": config_hash(rig, cfg),
        "generation_seconds": round(gen_seconds, 2),
    }
    specs = clips.specs
    return {
        "X": x, "q": q, "target_pos": tpos, "target_quat": tquat, "contacts": contacts,
        "split": split, "subset16": subset, "mean": mean, "std": std, "events": events,
        "clip_reps": np.array([s.reps for s in specs], np.int8),
        "clip_random_rotation": np.array([s.random_rotation for s in specs]),
        "clip_radius": np.array([s.radius for s in specs], np.float32),
        "clip_mode": np.array([s.mode for s in specs]),
        "schema": np.array(json.dumps(schema)),
    }


def save_dataset(path: Path, arrays: dict) -> None:
    """An .npz (np.load reads it) written with fast deflate: np.savez_compressed's fixed level
    spends ~4x longer for ~10% smaller files on this data."""
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, arr in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
    os.replace(tmp, path)


def load_dataset(path: str | Path) -> dict:
    """Load a dataset file; raises DatasetError (one line, naming the file) if it is not one."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise DatasetError(f"{path}: not a readable dataset file ({str(e).splitlines()[0]})") from None
    if "schema" not in data:
        raise DatasetError(f"{path}: no schema (not a {SCHEMA} file)")
    schema = json.loads(str(data["schema"]))
    if schema.get("schema") != SCHEMA or schema.get("version") != SCHEMA_VERSION:
        raise DatasetError(f"{path}: schema {schema.get('schema')} v{schema.get('version')}, "
                           f"expected {SCHEMA} v{SCHEMA_VERSION}")
    data["schema"] = schema
    return data


def existing_hash(path: Path) -> str | None:
    """The config hash of an existing dataset file, reading only its schema member."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["schema"])).get("config_hash")
    except (OSError, ValueError, KeyError, EOFError):
        return None
