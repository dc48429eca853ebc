"""Fixtures shared by the test files."""
import shutil

import pytest

from onerig.data.dataset import generate_rig, save_dataset
from onerig.data.reaching import ReachConfig
from onerig.rigs import load_rig


@pytest.fixture(scope="session")
def datasets(tmp_path_factory):
    """datasets(rigs, clips, frames) -> a new folder holding <rig>.npz for each of rigs, made by
    the real generator with those clip settings (the same settings on every rig: train-set's
    alignment study pairs the clips). Each rig's file is generated once per session and copied
    into every folder asked for, so a test may change its own."""
    cache = tmp_path_factory.mktemp("datasets")

    def make(rigs, clips: int, frames: int):
        out = tmp_path_factory.mktemp("data")
        for name in rigs:
            made = cache / f"{name}-{clips}x{frames}.npz"
            if not made.exists():
                save_dataset(made, generate_rig(load_rig(name), ReachConfig(clips=clips, frames=frames)))
            shutil.copyfile(made, out / f"{name}.npz")
        return out
    return make
