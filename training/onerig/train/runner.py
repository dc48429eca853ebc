"""Many runs on Ray: the one scheduler of `python -m onerig grid` and `python -m onerig train-set`.

Each run is a Ray task asking for `cpus_per_run` CPUs (one by default: the training step runs
single-threaded, and two such runs use this machine's two cores better than one run on both);
the runs it starts from (the E0 of its autoencoder, the R1 E1 it warm-starts from) are passed
as Ray object refs, so Ray starts it only once they have trained. `grid` follows each run with
an evaluation task (eval.results.run_metrics on its rig's test clips, cached in the run folder).

Ray runs on an embedded local instance by default (`address="local"`: a new one, never a
cluster that happens to be running; no dashboard, a 100 MB object store, the CPUs asked for),
or on the cluster at `address`. A local instance's processes share the command's fate: a
`kill -9` of the command ends its raylet, and with it every worker training a run, within
seconds (Ray's own fate sharing; the killed-runs test checks it).

Run folders are the unit of resume: a run that finished with today's config and sources is
skipped (`finished`), an interrupted one resumes from its last whole checkpoint, and
loop.run_lock keeps a run folder to one trainer at a time. A run that fails (an error, or its
worker killed) is answered with the tail of its log (`<run folder>/run.log`, where its task
writes everything it prints); the runs that need it are skipped, the rest go on. Ray does not
retry a task: a retry would hide the failure, and running the command again is the retry.
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import sys
import threading
import time
import traceback
from pathlib import Path

from onerig.errors import OneRigError
from onerig.train.config import TrainConfig

LOG = "run.log"  # in a run folder: what its task printed, and its traceback if it failed
LOG_TAIL = 20  # lines of a failed run's log that are printed
OBJECT_STORE_BYTES = 100 * 2 ** 20  # the tasks pass only configs and metrics dicts
DIED = "its worker died"  # how a run whose process ended without an answer is reported


def folder(cfg: TrainConfig) -> str:
    """The run folder of cfg (under cfg.runs)."""
    return str(Path(cfg.runs) / cfg.resolved().run_name())


def finished(cfg: TrainConfig) -> bool:
    """Whether cfg's run has finished; TrainError if it finished with another config or from
    sources retrained since (it would not be the run asked for)."""
    from onerig.train.checkpoint import run_config, run_summary
    from onerig.train.loop import TrainError, changed_sources, config_differences, source_digests
    resolved = cfg.resolved()
    run = Path(cfg.runs) / resolved.run_name()
    done = run_summary(run)
    if done is None:
        return False
    # a finished run counts only if it was trained with today's profile and options, from
    # the sources there are today
    diff = config_differences(run_config(run), resolved)
    if diff:
        raise TrainError(f"{run}: trained with a different config ({diff}); "
                         "move it away to retrain it, or use another --runs folder")
    changed = changed_sources(done["sources"], source_digests(resolved))
    if changed:
        raise TrainError(f"{run}: its {' and '.join(changed)} run was retrained since; "
                         "move it away to retrain it, or use another --runs folder")
    return True


@dataclasses.dataclass(frozen=True)
class Job:
    """One run: its config and the names of the runs it starts from."""
    cfg: TrainConfig
    needs: tuple = ()

    @property
    def name(self) -> str:
        return self.cfg.resolved().run_name()


# ---- what runs inside a Ray worker -----------------------------------------------------------
_watching: list = []  # the watch below, once started in this worker


def end_with_raylet() -> None:
    """A worker's watch on the raylet that started it: once that is gone (with its command, on a
    local instance, by Ray's fate sharing), the worker ends within 0.05 s instead of training
    on until Ray's own check notices (a second or more, enough for a short run to finish beside
    the command started again)."""
    if _watching:
        return
    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(0.05)
        os._exit(1)
    _watching.append(threading.Thread(target=watch, daemon=True))
    _watching[0].start()


def log_tail(path: Path, lines: int = LOG_TAIL) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def train_task(cfg: TrainConfig, cwd: str, threads: int, *needs: dict) -> dict:
    """Train (or resume) one run in a worker -> {"run", "status": trained | failed | skipped,
    "seconds" | "log" and "why" | "why"}. needs: the answers of the runs it starts from (Ray
    passes them once those tasks end). Its output goes to the run folder's log; an error is
    answered, not raised, so the other runs go on."""
    from onerig.train.loop import train
    end_with_raylet()
    os.chdir(cwd)  # the config's relative paths are the driver's
    name = cfg.resolved().run_name()
    missing = [n["run"] for n in needs if n["status"] != "trained"]
    if missing:
        return {"run": name, "status": "skipped", "why": f"needs {', '.join(missing)}"}
    run = Path(cfg.runs) / name
    run.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with open(run / LOG, "a") as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
        print(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} pid {os.getpid()}", flush=True)
        try:
            train(cfg, progress=False, threads=threads)
        except Exception as e:  # answered with the log: a failed run does not stop the others
            traceback.print_exc()
            f.flush()
            why = str(e) if isinstance(e, OneRigError) else f"{type(e).__name__}: {e}"
            return {"run": name, "status": "failed", "why": why.splitlines()[0] if why else type(e).__name__,
                    "log": log_tail(run / LOG)}
    return {"run": name, "status": "trained", "seconds": round(time.monotonic() - t0, 1)}


def eval_task(trained: dict, runs: str, data: str, cwd: str, max_clips: int | None) -> dict:
    """A trained run's metrics on its first max_clips test clips (eval.results.run_metrics,
    cached in its folder), or its training answer unchanged when it did not train."""
    if trained["status"] != "trained":
        return trained
    import torch
    from onerig.eval.results import run_metrics
    end_with_raylet()
    os.chdir(cwd)
    torch.set_num_threads(1)
    t0 = time.monotonic()
    try:
        metrics = run_metrics(Path(runs) / trained["run"], data, max_clips)
        return {**trained, "metrics": metrics, "eval_seconds": round(time.monotonic() - t0, 1)}
    except Exception as e:
        return {"run": trained["run"], "status": "failed", "why": f"evaluation: {type(e).__name__}: {e}".splitlines()[0],
                "log": traceback.format_exc(limit=4)}


# ---- the driver ------------------------------------------------------------------------------
def start_ray(address: str | None, cpus: int | None, what: str = "grid", gpus: bool = False) -> None:
    """A new embedded local Ray instance (cpus: its CPUs, default the machine's; the GPUs Ray
    finds), or the cluster at address; quiet, no dashboard. Nothing happens when this process
    is connected already. gpus: runs will ask for a GPU (--device cuda); a local instance
    without one is an error (its tasks would wait forever), a cluster without one now is told
    so (an autoscaling cluster adds GPU nodes when tasks ask)."""
    import ray
    if ray.is_initialized():
        return
    kw = {"num_cpus": cpus or os.cpu_count(), "object_store_memory": OBJECT_STORE_BYTES} if not address else {}
    try:
        ray.init(address=address or "local", include_dashboard=False, logging_level=logging.WARNING,
                 log_to_driver=False, configure_logging=True, **kw)
    except ConnectionError as e:
        raise OneRigError(f"{what}: no Ray cluster at {address} ({e}); one started with token authentication "
                          "(Ray's default) also needs RAY_AUTH_MODE=token here and its token in ~/.ray/auth_token "
                          "or RAY_AUTH_TOKEN") from None
    if gpus and not ray.cluster_resources().get("GPU", 0):
        if not address:
            ray.shutdown()
            raise OneRigError(f"{what}: --device cuda, but Ray finds no GPU on this machine; train on the CPU "
                              "(--device cpu) or give --address of a cluster with GPU nodes")
        print(f"{what}: --device cuda, but the cluster at {address} has no GPU now; the runs wait until a GPU "
              "node joins", file=sys.stderr)


def stop_ray() -> None:
    """Disconnect (and stop the local instance this process started); nothing when Ray was
    never imported."""
    ray = sys.modules.get("ray")
    if ray is not None:
        ray.shutdown()


def run_jobs(jobs: list[Job], done: set, runs: str, data: str | None = None, results: str | None = None,
             cpus_per_run: int = 1, evaluate: bool = True, gpus_per_run: float = 1.0) -> dict:
    """Run jobs on the Ray instance this process is connected to -> {run name: answer}; the runs
    named in `done` are not trained again (only evaluated, with evaluate). A run on CUDA
    (cfg.device) asks Ray for gpus_per_run GPUs as well (a fraction: that many runs share one;
    evaluation stays on the CPU). One line per finished run, a bar with ETA; with evaluate and
    results, the grid's tables rewritten as evaluations land."""
    import ray
    from ray.exceptions import RayError
    from tqdm import tqdm

    from onerig.train.config import PROFILE_EVAL_CLIPS

    cwd = os.getcwd()
    train_r = ray.remote(num_cpus=cpus_per_run, max_retries=0)(train_task)
    eval_r = ray.remote(num_cpus=1, max_retries=0)(eval_task)
    refs, pending = {}, {}  # run name -> its training's ref; last ref of a run -> its job
    for j in jobs:
        if j.name in done:
            refs[j.name] = ray.put({"run": j.name, "status": "trained", "seconds": 0, "already": True})
        else:  # Ray starts it once the refs of its needs are ready
            task = train_r.options(num_gpus=gpus_per_run) if j.cfg.device == "cuda" else train_r
            refs[j.name] = task.remote(j.cfg, cwd, cpus_per_run, *[refs[n] for n in j.needs])
        last = refs[j.name]
        if evaluate and j.cfg.experiment != "E0":  # an autoencoder has no closed loop to evaluate
            last = eval_r.remote(last, runs, data, cwd, PROFILE_EVAL_CLIPS.get(j.cfg.profile))
        pending[last] = j
    answers, crashed = {}, []  # crashed: (job, error) whose needs have not all answered yet
    with tqdm(total=len(jobs), desc="runs", unit="run", file=sys.stderr, dynamic_ncols=True) as bar:
        def answer(j: Job, ans: dict) -> None:
            answers[j.name] = ans
            bar.update(1)
            tqdm.write(f"[{len(answers)}/{len(jobs)}] {line(ans)}", file=sys.stderr)
            if results and "metrics" in ans:
                from onerig.eval.grid import write_grid
                write_grid([a["metrics"] for a in answers.values() if "metrics" in a], Path(results), plots=False)

        while pending or crashed:
            if pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                j = pending.pop(ready[0])
                try:
                    answer(j, ray.get(ready[0]))
                except RayError as e:  # a worker died (killed, out of memory): no answer came back
                    crashed.append((j, e))
            # a crash reaches the runs that need the crashed one as the same error: they were
            # skipped, and are told so once the run they need has answered
            for j, e in list(crashed):
                if any(n not in answers for n in j.needs) and pending:
                    continue
                crashed.remove((j, e))
                missing = [n for n in j.needs if answers.get(n, {}).get("status") != "trained"]
                cause = type(getattr(e, "cause", None) or e).__name__
                answer(j, {"run": j.name, "status": "skipped", "why": f"needs {', '.join(missing)}"} if missing else
                       {"run": j.name, "status": "failed", "why": f"{DIED} ({cause}: killed, out of memory or crashed)",
                        "log": f"{DIED} ({cause}); the run's log ends:\n" + log_tail(Path(runs) / j.name / LOG)})
    return answers


def line(ans: dict) -> str:
    """One line of a finished run."""
    s = ans["status"]
    if s == "failed":
        return f"{ans['run']}: FAILED: " + "\n".join("    " + x for x in ans["log"].splitlines()).lstrip()
    if s == "skipped":
        return f"{ans['run']}: skipped ({ans['why']})"
    how = "already trained" if ans.get("already") else f"trained in {ans['seconds']:.0f} s"
    m = ans.get("metrics")
    if m:
        how += (f", evaluated in {ans['eval_seconds']:.0f} s; test contact {m['closed_loop']['contact_accuracy']:.3f}, reactive "
                f"{m['reactive']['contact_accuracy']:.3f}, reconstruction {m['closed_loop']['reconstruction']:.4f}")
    return f"{ans['run']}: {how}"
