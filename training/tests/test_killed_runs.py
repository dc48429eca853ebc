"""Killed runs (tiny profile): `kill -9` of `train` and of `train-set` at seeded random points,
mid-epoch and mid-checkpoint-write; a rerun completes with the final checkpoints an
uninterrupted run has, bit for bit; no run is duplicated or lost; a truncated checkpoint is
detected and the run restarts from the previous good one."""
import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from onerig.train.checkpoint import CHECKPOINT, KILL_MID_WRITE, PREVIOUS, CheckpointError, load_checkpoint
from onerig.train.config import TrainConfig
from onerig import files
from onerig.train import loop
from onerig.train.loop import LOCK, TrainError, run_lock, train

TRAINING = Path(__file__).resolve().parents[1]
# a checkpoint after every epoch (loop.CHECKPOINT_SECONDS), so a run can be killed at a chosen one
ENV = {**os.environ, "PYTHONPATH": str(TRAINING), "ONERIG_CHECKPOINT_SECONDS": "0"}
TIMING = ("seconds", "frames_per_s")  # history fields that measure the machine, not the run


@pytest.fixture(autouse=True)
def every_epoch(monkeypatch):
    """The runs trained in this process checkpoint after every epoch, as ENV makes the others."""
    monkeypatch.setattr(loop, "CHECKPOINT_SECONDS", 0.0)


@pytest.fixture(scope="module")
def data(datasets):
    """Tiny datasets of all five rigs, made by the real generator."""
    return datasets(("R1", "R2", "R3", "R4", "R5"), clips=8, frames=30)


def same(a, b, where=""):
    """Checkpoint contents equal exactly: tensors by torch.equal, containers item by item."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{where}/{i}")
    else:
        assert a == b, where


def assert_same_run(ref: Path, got: Path) -> None:
    """got's final checkpoint is ref's bit for bit (weights, moving average, optimiser,
    scheduler, discriminator, random states, every loss of the history), and its loss.csv has
    each epoch once."""
    a, b = load_checkpoint(ref / CHECKPOINT), load_checkpoint(got / CHECKPOINT)
    # the paths and source digests name the folders (the digests hash files that hold timings)
    skip = ("config", "sources", "history")
    same({k: v for k, v in a.items() if k not in skip}, {k: v for k, v in b.items() if k not in skip}, got.name)
    ha, hb = ([{k: v for k, v in h.items() if k not in TIMING} for h in json.loads(c["history"])] for c in (a, b))
    assert ha == hb and [h["epoch"] for h in hb] == list(range(1, a["epoch"] + 1)), got.name
    rows = (got / "loss.csv").read_text().splitlines()
    assert len(rows) == 1 + a["epoch"], got.name  # header + each epoch once: none repeated or lost
    assert (got / "metrics.json").exists() and not (got / PREVIOUS).exists(), got.name


def wait_for(cond, proc, timeout=600.0):
    """Poll cond() until it holds (True) or proc has exited (False)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.01)
    raise AssertionError("timed out")


def epochs_done(folder: Path) -> int:
    try:
        return len((folder / "loss.csv").read_text().splitlines()) - 1
    except FileNotFoundError:
        return 0


TAG = "ONERIG_TEST_TAG"
# Ray's two idle agents see their raylet die at once but take a minute or two to exit (Ray's
# issue 52385); they train nothing
RAY_AGENTS = ("ray::DashboardAgent", "ray::RuntimeEnvAgent")


def tagged(tag: str) -> list[int]:
    """Live processes whose environment has TAG=tag, Ray's idle agents aside (Linux /proc)."""
    want = f"{TAG}={tag}".encode()
    out = []
    for env in Path("/proc").glob("[0-9]*/environ"):
        try:
            hit = want in env.read_bytes().split(b"\0")
        except OSError:
            continue
        pid = int(env.parent.name)
        if hit and alive(pid) and not command(pid).startswith(RAY_AGENTS):
            out.append(pid)
    return out


def command(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def under_way_by(pid: int) -> bool:
    """Whether process pid holds a run folder's training lock open (it is training a run)."""
    try:
        fds = list(Path(f"/proc/{pid}/fd").iterdir())
    except OSError:
        return False
    for fd in fds:
        with contextlib.suppress(OSError):  # closed meanwhile
            if os.readlink(fd).endswith("/" + LOCK):
                return True
    return False


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def train_cmd(data: Path, runs: Path, epochs: int) -> list[str]:
    return [sys.executable, "-m", "onerig", "train", "--rig", "R1", "--profile", "tiny", "--epochs", str(epochs),
            "--data", str(data), "--runs", str(runs)]


def test_train_killed_mid_epoch_and_mid_checkpoint_write_ends_as_an_uninterrupted_run(data, tmp_path):
    epochs = 4
    cfg = TrainConfig(rig="R1", profile="tiny", epochs=epochs, data=str(data), runs=str(tmp_path / "ref"))
    ref = train(cfg, progress=False)
    runs = tmp_path / "cut"
    folder = runs / cfg.resolved().run_name()
    # kill -9 at a seeded random moment after an epoch's checkpoint: the next epoch is under way
    # (its batches, validation, checkpoint or curves), and whatever it had done is lost
    rng = random.Random(2021)
    k = rng.randint(1, epochs - 2)
    p = subprocess.Popen(train_cmd(data, runs, epochs), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True)
    # within the next epoch: a fraction of the shortest epoch the same run took uninterrupted,
    # so a faster machine does not let the run finish first
    per = min(h["seconds"] for h in json.loads(load_checkpoint(ref / CHECKPOINT)["history"]))
    assert wait_for(lambda: epochs_done(folder) >= k, p), p.communicate()[1][-2000:]
    time.sleep(rng.uniform(0.0, per))
    p.send_signal(signal.SIGKILL)
    p.communicate()
    assert p.returncode == -signal.SIGKILL and not (folder / "metrics.json").exists()
    done = load_checkpoint(folder / CHECKPOINT)["epoch"]
    assert k <= done < epochs
    # mid-checkpoint-write: the process kills itself with half of the next epoch's checkpoint written
    r = subprocess.run(train_cmd(data, runs, epochs), env={**ENV, KILL_MID_WRITE: f"{folder.name}:{done + 1}"},
                       capture_output=True, text=True)
    assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]
    tmp = folder / (CHECKPOINT + ".tmp")
    assert 0 < tmp.stat().st_size < (folder / CHECKPOINT).stat().st_size
    assert load_checkpoint(folder / CHECKPOINT)["epoch"] == done  # the last good one is untouched
    r = subprocess.run(train_cmd(data, runs, epochs), env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert_same_run(ref, folder)
    assert not tmp.exists()  # the half-written file was replaced by a whole one


@pytest.fixture(scope="module")
def ref3(data, tmp_path_factory):
    """An uninterrupted 3-epoch run (R1, tiny) and its config's fields."""
    cfg = dict(rig="R1", profile="tiny", epochs=3, data=str(data))
    return train(TrainConfig(**cfg, runs=str(tmp_path_factory.mktemp("ref"))), progress=False), cfg


def test_truncated_checkpoint_restarts_from_the_previous_good_one(ref3, tmp_path, capfd):
    ref, cfg = ref3
    cut = TrainConfig(**cfg, runs=str(tmp_path))
    folder = train(cut, progress=False, stop_after_epoch=2)
    path = folder / CHECKPOINT
    assert load_checkpoint(folder / PREVIOUS)["epoch"] == 1  # the one before is kept while the run trains
    path.write_bytes(path.read_bytes()[:path.stat().st_size // 2])  # a disk that lost the file's tail
    capfd.readouterr()
    train(cut, progress=False)
    err = capfd.readouterr().err
    assert f"{path}: not a readable checkpoint" in err and "resuming from the previous checkpoint" in err, err
    assert "(epoch 1)" in err
    assert_same_run(ref, folder)


def test_checkpoints_are_written_at_most_every_interval_and_always_at_the_end(ref3, tmp_path, monkeypatch):
    """With epochs shorter than loop.CHECKPOINT_SECONDS a run writes its checkpoint after its last
    epoch and where it stops early, not after every epoch; stopped and resumed, it ends as the
    uninterrupted run, and with the interval at 0 it writes one after every epoch."""
    ref, cfg = ref3
    written = []
    save = loop.save_checkpoint
    monkeypatch.setattr(loop, "save_checkpoint", lambda folder, ck: (written.append(ck["epoch"]), save(folder, ck)))
    monkeypatch.setattr(loop, "CHECKPOINT_SECONDS", 3600.0)
    cut = TrainConfig(**cfg, runs=str(tmp_path / "a"))
    folder = train(cut, progress=False, stop_after_epoch=2)
    assert written == [2] and not (folder / PREVIOUS).exists()  # epoch 1's was skipped
    train(cut, progress=False)
    assert written == [2, 3]
    assert_same_run(ref, folder)
    monkeypatch.setattr(loop, "CHECKPOINT_SECONDS", 0.0)
    written.clear()
    train(TrainConfig(**cfg, runs=str(tmp_path / "b")), progress=False)
    assert written == [1, 2, 3]


def test_the_checkpoint_is_never_missing_while_the_next_one_moves_in(tmp_path, monkeypatch):
    """write_atomic keeps the old checkpoint as previous by a link, not a move: a kill before the
    new one moves in (here the move fails) still finds checkpoint.pt, the old one, whole."""
    path, prev = tmp_path / CHECKPOINT, tmp_path / PREVIOUS
    files.write_atomic(path, b"epoch 1", previous=prev)
    moves = []

    def replace(src, dst):
        moves.append(Path(dst).name)
        if Path(dst) == path:
            raise KeyboardInterrupt  # killed just before the new file moves in
        real(src, dst)

    real = os.replace
    monkeypatch.setattr(files.os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        files.write_atomic(path, b"epoch 2", previous=prev)
    assert moves == [PREVIOUS, CHECKPOINT]
    assert path.read_bytes() == prev.read_bytes() == b"epoch 1"
    assert (tmp_path / (CHECKPOINT + ".tmp")).read_bytes() == b"epoch 2"
    monkeypatch.undo()
    files.write_atomic(path, b"epoch 2", previous=prev)
    assert path.read_bytes() == b"epoch 2" and prev.read_bytes() == b"epoch 1"
    assert sorted(f.name for f in tmp_path.iterdir()) == sorted([CHECKPOINT, PREVIOUS])


def test_a_run_whose_checkpoint_is_gone_resumes_from_the_previous_one(ref3, tmp_path):
    """A checkpoint.pt lost after it was written (deleted, a disk that dropped it) leaves the
    previous one: the run resumes from it."""
    ref, cfg = ref3
    cut = TrainConfig(**cfg, runs=str(tmp_path))
    folder = train(cut, progress=False, stop_after_epoch=2)
    os.replace(folder / CHECKPOINT, folder / PREVIOUS)
    train(cut, progress=False)
    assert_same_run(ref, folder)


def test_no_readable_checkpoint_is_a_one_line_error_that_overwrites_nothing(data, tmp_path):
    cut = TrainConfig(rig="R1", profile="tiny", epochs=3, data=str(data), runs=str(tmp_path))
    folder = train(cut, progress=False, stop_after_epoch=1)
    for name in (CHECKPOINT, PREVIOUS):
        (folder / name).write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=f"{PREVIOUS}: not a readable checkpoint.*move the run folder away"):
        train(cut, progress=False)
    assert (folder / CHECKPOINT).read_bytes() == (folder / PREVIOUS).read_bytes() == b"not a checkpoint"
    r = subprocess.run(train_cmd(data, tmp_path, 3), env=ENV, capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and CHECKPOINT in r.stderr, r.stderr


def test_a_run_is_trained_by_one_process_at_a_time(data, tmp_path):
    cfg = TrainConfig(rig="R1", profile="tiny", epochs=1, data=str(data), runs=str(tmp_path))
    folder = tmp_path / cfg.resolved().run_name()
    folder.mkdir()
    with run_lock(folder):  # as a worker still training the run would hold it
        with pytest.raises(TrainError, match=f"being trained by another process \\(pid {os.getpid()}\\)"):
            train(cfg, progress=False)
    assert not (folder / CHECKPOINT).exists()
    train(cfg, progress=False)  # the lock went with its holder
    assert load_checkpoint(folder / CHECKPOINT)["epoch"] == 1


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("error: ")]


def test_train_set_killed_resumes_with_every_run_once_and_bit_for_bit(data, tmp_path):
    runs = tmp_path / "cut"
    cmd = [sys.executable, "-m", "onerig", "train-set", "--profile", "tiny", "--data", str(data), "--runs", str(runs),
           "--clusters", "rbf", "--workers", "2"]
    # a worker killed mid-checkpoint-write: the command stops, naming the run (a pool would
    # wait for the lost run forever)
    victim = "R1-fe-moe-E1-tiny-s2021"
    r = subprocess.run(cmd, env={**ENV, KILL_MID_WRITE: f"{victim}:2"}, capture_output=True, text=True, timeout=300)
    errors = error_lines(r.stderr)
    assert r.returncode == 2 and len(errors) == 1, r.stderr[-2000:]
    assert f"{victim}: its worker died (WorkerCrashedError: killed" in errors[0] and "run train-set again" in errors[0]
    # the stage's other runs finished all the same (one CPU stayed free)
    assert (runs / "R1-fs-moe-E1-tiny-s2021" / "metrics.json").exists()
    assert load_checkpoint(runs / victim / CHECKPOINT)["epoch"] == 1
    assert (runs / victim / (CHECKPOINT + ".tmp")).exists()  # the half-written one
    interrupted = {victim}
    # kill -9 of the command itself at a seeded random point of stage 2 (its last 20 runs): once
    # k runs have finished, as soon as one under way has written its first epoch's checkpoint;
    # its workers must not train on
    k = random.Random(2021).randint(12, 24)

    def under_way():
        return [d for d in runs.iterdir() if d.is_dir() and not (d / "metrics.json").exists()]

    def due():
        return (len(list(runs.glob("*/metrics.json"))) >= k
                and any((d / CHECKPOINT).exists() for d in under_way() if d.name != victim))
    # every process the command starts (Ray's raylet and GCS, the workers under the raylet)
    # inherits this tag, so they are found after the kill too, when they have no parent left
    tag = f"{os.getpid()}-{time.monotonic_ns()}"
    p = subprocess.Popen(cmd, env={**ENV, TAG: tag}, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    trainers = []  # seen training before the kill: the tag reaches the processes that train

    def due_now():
        if not trainers:
            trainers.extend(w for w in tagged(tag) if under_way_by(w))
        return due()
    assert wait_for(due_now, p), p.communicate()[1][-2000:]
    p.send_signal(signal.SIGKILL)  # at once: a tiny run under way finishes in a fraction of a second
    p.communicate()
    assert p.returncode == -signal.SIGKILL and trainers
    end = time.monotonic() + 10
    while tagged(tag) and time.monotonic() < end:
        time.sleep(0.05)
    assert not tagged(tag), f"processes live on after their command was killed: {tagged(tag)}"
    interrupted |= {d.name for d in under_way()}
    # rerun: completes with every run of the protocol trained once, nothing left half-written
    r = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((runs / "demo-set.json").read_text())
    assert len(summary["runs"]) == 4 + 4 * 5  # R1's four E1 runs (one clustering layer), five per target rig
    folders = sorted(d for d in runs.iterdir() if d.is_dir())
    assert len(folders) == 2 + 4 + 24 and {n for n in summary["runs"]} < {d.name for d in folders}  # + the E0s
    for d in folders:
        epochs = json.loads((d / "config.json").read_text())["train"]["epochs"]
        assert len((d / "loss.csv").read_text().splitlines()) == 1 + epochs, d.name  # no epoch twice or lost
        assert (d / "metrics.json").exists() and not (d / PREVIOUS).exists() and not list(d.glob("*.tmp")), d.name
    # each interrupted run ends as the same run trained without interruption (from the same
    # source runs) does, bit for bit
    assert len(interrupted) >= 2
    for name in sorted(interrupted):
        stored = json.loads((runs / name / "config.json").read_text())["train"]
        ref = train(TrainConfig(**{**stored, "runs": str(tmp_path / "ref")}), progress=False)
        assert_same_run(ref, runs / name)


def test_a_run_that_cannot_start_leaves_no_run_folder(tmp_path):
    cfg = TrainConfig(rig="R1", profile="tiny", data=str(tmp_path / "none"), runs=str(tmp_path / "runs"))
    with pytest.raises(TrainError, match="no dataset"):
        train(cfg, progress=False)
    assert not (tmp_path / "runs").exists()
