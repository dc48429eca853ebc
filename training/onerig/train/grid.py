"""The thesis's experiments E0-E5 as one grid of runs on Ray: `python -m onerig grid`.

The grid (thesis 4.4), per seed:
  E0  the autoencoders: R1 on its train split, R2-R5 on their 16 % subsets, each for the
      full-pose encoder (fe-moe's, shared by FE and FC) and for FS's six-joint one
  E1  every registry model (onerig.models.REGISTRY: FE, FC-IN and FC-CAT with each clustering
      layer RBF / VAE / DEC, FS; each with MoGen MoE and LSTM: 16 models) on R1, its
      autoencoder from R1's E0
  E2  the same 16 on R2-R5, cold (autoencoder from the rig's subset E0)
  E3  warm from the model's R1 E1, core frozen; E4 the same, everything trains
  E5  is the FS rows of E1-E4 (the reduced feature set); the tables label them so.
FS's E3/E4 take R1's encoder with the core and train the decoder from scratch, as train-set
does. 10 + 16 x 13 = 218 runs a seed.

Each run is a Ray task asking for `--cpus-per-run` CPUs (one by default: the training step
runs single-threaded); its needs (the E0 it starts from, the R1 E1 it warm-starts from) are
passed as Ray object refs, so Ray starts it only once they have finished. After it trains,
an evaluation task scores it on its rig's test clips (eval.results.run_metrics, cached in the
run folder). Run folders are the unit of resume: a run that finished with today's config and
sources is skipped (the checks train-set makes, demo_set._finished), an interrupted one resumes
from its last checkpoint, and loop.run_lock keeps any run folder to one trainer at a time.
A run that fails (an error, or its worker killed) is reported with the tail of its log
(<run folder>/grid.log) and the grid goes on without it; the runs that need it are skipped.
Results (results/grid.md, .json) are rewritten as each run's evaluation lands; the plots are
`python -m onerig results --grid`'s.
"""
from __future__ import annotations

import contextlib
import dataclasses
import fnmatch
import logging
import os
import sys
import time
import traceback
from pathlib import Path

from onerig.errors import OneRigError
from onerig.models import REGISTRY, parse_name
from onerig.train.config import TrainConfig
from onerig.train.demo_set import TARGET_RIGS, _ae, _finished, _folder

LOG = "grid.log"  # in a run folder: what its grid task printed, and its traceback if it failed
LOG_TAIL = 20  # lines of a failed run's log that the grid prints
OBJECT_STORE_BYTES = 100 * 2 ** 20  # the tasks pass only configs and metrics dicts


@dataclasses.dataclass(frozen=True)
class Job:
    """One run of the grid: its config and the run names it starts from."""
    cfg: TrainConfig
    needs: tuple = ()

    @property
    def name(self) -> str:
        return self.cfg.resolved().run_name()


def ae_model(model: str) -> str:
    """The E0 run whose encoder/decoder `model` starts from: FS's reads six joints, the rest the
    full pose (the autoencoder does not depend on the clustering layer or the MoGen)."""
    return "fs-moe" if parse_name(model)["technique"] == "fs" else "fe-moe"


def plan(base: TrainConfig, seeds: list[int], models=REGISTRY) -> list[Job]:
    """The grid's runs in an order that puts every run after its needs."""
    jobs = []
    for seed in seeds:
        b = dataclasses.replace(base, seed=seed)
        aes = {(rig, m): _ae(b, rig, m) for rig in ("R1", *TARGET_RIGS) for m in sorted({ae_model(x) for x in models})}
        jobs += [Job(c) for c in aes.values()]
        e1 = {}
        for m in models:
            ae = aes[("R1", ae_model(m))]
            e1[m] = Job(dataclasses.replace(b, model=m, rig="R1", experiment="E1", ae_from=_folder(ae)),
                        (ae.resolved().run_name(),))
        jobs += e1.values()
        for rig in TARGET_RIGS:
            for m in models:
                ae = aes[(rig, ae_model(m))]
                ae_need = (ae.resolved().run_name(),)
                jobs.append(Job(dataclasses.replace(b, model=m, rig=rig, experiment="E2", ae_from=_folder(ae)), ae_need))
                fs = ae_model(m) == "fs-moe"  # FS: R1's encoder comes with the warm start
                for e in ("E3", "E4"):
                    cfg = dataclasses.replace(b, model=m, rig=rig, experiment=e, warm_from=_folder(e1[m].cfg),
                                              ae_from=None if fs else _folder(ae))
                    jobs.append(Job(cfg, (e1[m].name,) + (() if fs else ae_need)))
    return jobs


def select(jobs: list[Job], patterns: list[str] | None) -> list[Job]:
    """The jobs whose run name matches one of the shell-style patterns, with every run they need
    (transitively); all of them without patterns."""
    if not patterns:
        return jobs
    by = {j.name: j for j in jobs}
    want = {j.name for j in jobs if any(fnmatch.fnmatchcase(j.name, p) for p in patterns)}
    if not want:
        raise OneRigError(f"grid: --only {' '.join(patterns)} matches no run of the grid")
    todo = list(want)
    while todo:
        for n in by[todo.pop()].needs:
            if n not in want:
                want.add(n)
                todo.append(n)
    return [j for j in jobs if j.name in want]


# ---- what runs inside a Ray worker -----------------------------------------------------------
def log_tail(path: Path, lines: int = LOG_TAIL) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def train_task(cfg: TrainConfig, cwd: str, threads: int, *needs: dict) -> dict:
    """Train (or resume) one run in a worker -> {"run", "status": trained | failed | skipped,
    "seconds", "log"}. needs: the answers of the runs it starts from (Ray passes them once those
    tasks end). Its output goes to the run folder's grid.log; an error is answered, not raised,
    so the grid goes on."""
    from onerig.train.loop import train
    os.chdir(cwd)  # the config's relative paths are the driver's
    name = cfg.resolved().run_name()
    missing = [n["run"] for n in needs if n["status"] != "trained"]
    if missing:
        return {"run": name, "status": "skipped", "why": f"needs {', '.join(missing)}"}
    folder = Path(cfg.runs) / name
    folder.mkdir(parents=True, exist_ok=True)
    os.environ["ONERIG_THREADS"] = str(threads)  # loop._train sets torch's threads from it
    t0 = time.monotonic()
    with open(folder / LOG, "a") as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
        print(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} pid {os.getpid()}", flush=True)
        try:
            train(cfg, progress=False)
        except Exception:  # answered with the log: a failed run does not stop the grid
            traceback.print_exc()
            f.flush()
            return {"run": name, "status": "failed", "log": log_tail(folder / LOG)}
    return {"run": name, "status": "trained", "seconds": round(time.monotonic() - t0, 1)}


def eval_task(trained: dict, runs: str, data: str, cwd: str, max_clips: int | None) -> dict:
    """A trained run's metrics on its first max_clips test clips (eval.results.run_metrics,
    cached in its folder), or its training answer unchanged when it did not train."""
    if trained["status"] != "trained":
        return trained
    import torch
    from onerig.eval.results import run_metrics
    os.chdir(cwd)
    torch.set_num_threads(1)
    t0 = time.monotonic()
    try:
        metrics = run_metrics(Path(runs) / trained["run"], data, max_clips)
        return {**trained, "metrics": metrics, "eval_seconds": round(time.monotonic() - t0, 1)}
    except Exception:
        return {"run": trained["run"], "status": "failed", "log": traceback.format_exc(limit=4)}


# ---- the driver ------------------------------------------------------------------------------
def start_ray(address: str | None, cpus: int | None) -> None:
    """An embedded local Ray instance (cpus: its CPUs, default the machine's), or the cluster at
    address; quiet, no dashboard."""
    import ray
    kw = {} if address else {"num_cpus": cpus or os.cpu_count(), "object_store_memory": OBJECT_STORE_BYTES}
    try:
        ray.init(address=address, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
                 configure_logging=True, **kw)
    except ConnectionError as e:
        raise OneRigError(f"grid: no Ray cluster at {address} ({e}); one started with token authentication "
                          "(Ray's default) also needs RAY_AUTH_MODE=token here and its token in ~/.ray/auth_token "
                          "or RAY_AUTH_TOKEN") from None


def run_grid(jobs: list[Job], finished: set, runs: str, data: str, results: str | None,
             cpus_per_run: int = 1) -> dict:
    """Run jobs on the Ray instance this process is connected to -> {run name: answer}; the runs
    named in `finished` are only evaluated. One line per finished run, a bar with ETA, results
    rewritten as evaluations land."""
    import ray
    from ray.exceptions import RayError
    from tqdm import tqdm

    from onerig.train.config import PROFILE_EVAL_CLIPS

    cwd = os.getcwd()
    train_r = ray.remote(num_cpus=cpus_per_run, max_retries=0)(train_task)
    eval_r = ray.remote(num_cpus=1, max_retries=0)(eval_task)
    refs, pending = {}, {}  # run name -> its training's ref; last ref of a run -> its job
    for j in jobs:
        if j.name in finished:
            refs[j.name] = ray.put({"run": j.name, "status": "trained", "seconds": 0, "already": True})
        else:  # Ray starts it once the refs of its needs are ready
            refs[j.name] = train_r.remote(j.cfg, cwd, cpus_per_run, *[refs[n] for n in j.needs])
        last = refs[j.name]
        if j.cfg.experiment != "E0":  # an autoencoder has no closed loop to evaluate
            last = eval_r.remote(last, runs, data, cwd, PROFILE_EVAL_CLIPS.get(j.cfg.profile))
        pending[last] = j
    answers, crashed = {}, []  # crashed: (job, error) whose needs have not all answered yet
    with tqdm(total=len(jobs), desc="grid", unit="run", file=sys.stderr, dynamic_ncols=True) as bar:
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
                answer(j, {"run": j.name, "status": "skipped", "why": f"needs {', '.join(missing)}"} if missing else
                       {"run": j.name, "status": "failed",
                        "log": f"its worker died ({type(getattr(e, 'cause', None) or e).__name__}); the run's log ends:\n"
                               + log_tail(Path(runs) / j.name / LOG)})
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


def grid_cli(args) -> int:
    base = TrainConfig(profile=args.profile, data=args.data, runs=args.runs, precision=args.precision)
    seeds = list(dict.fromkeys(args.seeds or [2021]))
    jobs = select(plan(base, seeds), args.only)
    # before anything starts: TrainError for a finished run of another config or stale sources
    finished = {j.name for j in jobs if _finished(j.cfg)}
    t0 = time.monotonic()
    start_ray(args.address, args.cpus)
    try:
        answers = run_grid(jobs, finished, args.runs, args.data, args.out, args.cpus_per_run)
    except KeyboardInterrupt:  # the workers stop with the instance; every run resumes
        print("grid: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    finally:
        import ray
        ray.shutdown()
    bad = {s: [n for n, a in answers.items() if a["status"] == s] for s in ("failed", "skipped")}
    print(f"grid: {len(answers) - len(bad['failed']) - len(bad['skipped'])} of {len(jobs)} runs done in "
          f"{time.monotonic() - t0:.0f} s"
          + "".join(f"; {len(v)} {s}: {', '.join(v)}" for s, v in bad.items() if v)
          + ("; run the same command again to resume them" if bad["failed"] else ""), file=sys.stderr)
    return 1 if bad["failed"] or bad["skipped"] else 0
