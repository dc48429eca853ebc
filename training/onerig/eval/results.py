"""The transfer results table: `python -m onerig results`.

Evaluates every run of the demo set (runs/demo-set.json) closed-loop on its rig's test clips,
copies each shipped run's metrics JSON to results/runs/ (the studies' numbers are in the
tables only; their JSONs stay in their run folders), and writes results/transfer.md and
results/transfer.json: for R2-R5, FE-MoE E2 (cold) vs E3 (warm, frozen core) vs E4 (warm,
tuned), FC-CAT / FS E3 and the alignment study (FE-MoE E3 + latent alignment) beside them,
with closed-loop contact accuracy (on the clip's target schedule and on the reactive one) and
reconstruction error and the teacher-forced one-step reconstruction, each with one-sided
Mann-Whitney U p-values over test clips (scipy) for "warm beats cold".
"""
from __future__ import annotations

import functools
import json
import multiprocessing as mp
import shutil
from pathlib import Path

import torch
from scipy.stats import mannwhitneyu

from onerig.data.dataset import dataset_path, existing_hash, load_dataset
from onerig.eval import EVAL_VERSION, evaluate
from onerig.train.checkpoint import checkpoint_digest, load_model, run_config, run_summary

COLUMNS = (("fe-moe", "E2"), ("fe-moe", "E3"), ("fe-moe", "E4"), ("fc-cat", "E3"), ("fs-moe", "E3"),
           ("fe-moe", "E3+align"))


def run_metrics(run: Path, data: str, max_clips: int | None = None) -> dict:
    """The run's test metrics (on its first max_clips test clips; None: all), cached as
    eval-test.json in its folder for its checkpoint's content, the clips and the evaluation's
    version (a retrained run, or a changed metric, is evaluated again)."""
    cached = run / "eval-test.json"
    digest = checkpoint_digest(run)
    if cached.exists():
        res = json.loads(cached.read_text())
        if (res.get("checkpoint_sha256") == digest and res.get("eval_version") == EVAL_VERSION
                and res.get("max_clips") == max_clips):
            return res
    cfg = run_config(run)
    res = evaluate(load_model(run), dataset_path(data, cfg["rig"]), "test", max_clips=max_clips, drawn=True)
    res.update(run=run.name, train=cfg, final=run_summary(run)["final"],
               checkpoint_sha256=digest, max_clips=max_clips)
    cached.write_text(json.dumps(res, indent=1) + "\n")
    return res


def _p(warm: list, cold: list, greater: bool) -> float | None:
    w = [v for v in warm if v is not None]
    c = [v for v in cold if v is not None]
    if len(w) < 3 or len(c) < 3:
        return None
    return float(mannwhitneyu(w, c, alternative="greater" if greater else "less").pvalue)


def wins(rows: list[dict], seeds: list[int], alpha: float = 0.01) -> list[str]:
    """Per seed, the warm-vs-cold cells where warm wins at p < alpha; and the cells that win at
    every seed (a win that one seed's initialisation and batches produce does not count there)."""
    def won(seed, key):
        return {(r["rig"], r["model"], r["experiment"]) for r in rows
                if r["seed"] == seed and r[key] is not None and r[key] < alpha}
    lines = []
    for key, what in (("p_contact", "contact accuracy"), ("p_contact_reactive", "reactive contact accuracy"),
                      ("p_recon", "closed-loop reconstruction")):
        per = {s: won(s, key) for s in seeds}
        cells = {s: sum(r["seed"] == s for r in rows) for s in seeds}
        every = set.intersection(*per.values()) if per else set()
        lines.append(f"Warm beats cold on {what} at p < {alpha}: "
                     + ", ".join(f"seed {s} in {len(per[s])} of {cells[s]} cells" for s in seeds)
                     + (f"; at every seed in {len(every)}"
                        + (f" ({', '.join(f'{r} {m} {e}' for r, m, e in sorted(every))})" if every else "")
                        if len(seeds) > 1 else "") + ".")
    return lines


def packed_metrics(job: tuple[Path, dict], data: str, cache: Path) -> dict:
    """A packed checkpoint's test metrics (the drawn pose), cached in `cache` under the
    manifest's key (export.metrics_key: its content and its core's, the dataset, the
    evaluation's version); with its train config as "train". job = (checkpoint, train config)."""
    from onerig.export import metrics_key
    checkpoint, tcfg = job
    data_file = dataset_path(data, tcfg["rig"])
    # the dataset's config hash from its schema alone (a missing or broken file fails with its one-line error)
    config_hash = existing_hash(data_file) or load_dataset(data_file)["schema"]["config_hash"]
    key = metrics_key(checkpoint, {"config_hash": config_hash})
    cached = cache / f"{checkpoint.stem}.json"
    if cached.exists():
        res = json.loads(cached.read_text())
        if res.get("metrics_of") == key:
            return res
    res = evaluate(load_model(checkpoint), data_file, "test", drawn=True)
    res.update(run=checkpoint.stem, train=tcfg, metrics_of=key)
    cached.write_text(json.dumps(res, indent=1) + "\n")
    return res


def results_cli(args) -> int:
    out = Path(args.out)
    if args.grid:
        from onerig.eval.grid import grid_results_cli
        return grid_results_cli(args)
    if args.packed:  # the shipped files themselves: one seed, no runs folder needed
        jobs = [(f, json.loads(torch.load(f, map_location="cpu", weights_only=True)["train_config"]))
                for f in sorted(Path(args.packed).glob("*.pt"))]
        jobs = [j for j in jobs if j[1]["experiment"] in ("E2", "E3", "E4")]  # the transfer runs (R2-R5)
        (out / "packed").mkdir(parents=True, exist_ok=True)
        with mp.get_context("spawn").Pool(max(1, args.workers), initializer=torch.set_num_threads, initargs=(1,)) as pool:
            metrics = pool.map(functools.partial(packed_metrics, data=args.data, cache=out / "packed"), jobs)
        t = metrics[0]["train"]
        clusters = {m["train"]["model"].split("-")[2] for m in metrics if m["train"]["model"].startswith("fc-cat")}
        summary = {"profile": t["profile"], "fc_cat_cluster": "/".join(sorted(clusters)) or "-", "seed": t["seed"],
                   "source": f"the packed checkpoints in {args.packed}"}
        return write_tables(metrics, summary, out, "transfer-shipped")
    runs = Path(args.runs)
    summary = json.loads((runs / "demo-set.json").read_text())
    (out / "runs").mkdir(parents=True, exist_ok=True)
    names = summary["runs"] + summary.get("studies", [])
    # each evaluation is a closed-loop rollout of every test clip on one core: spread the runs
    with mp.get_context("spawn").Pool(max(1, args.workers), initializer=torch.set_num_threads, initargs=(1,)) as pool:
        metrics = pool.map(functools.partial(run_metrics, data=args.data), [runs / n for n in names])
    for stale in (out / "runs").glob("*.json"):  # a run no longer shipped leaves the shipped evidence too
        if stale.stem not in summary["runs"]:
            stale.unlink()
    for name in summary["runs"]:
        shutil.copy(runs / name / "eval-test.json", out / "runs" / f"{name}.json")
    return write_tables(metrics, summary, out, "transfer")


def write_tables(metrics: list[dict], summary: dict, out: Path, stem: str) -> int:
    """The transfer tables of evaluated runs (each with its train config as "train") ->
    out/<stem>.md and out/<stem>.json."""
    by = {}
    for m in metrics:
        t = m["train"]
        fam = "fc-cat" if t["model"].startswith("fc-cat") else t["model"]
        by[(t["rig"], fam, t["experiment"] + ("+align" if t.get("align_weight") else ""), t["seed"])] = m
    seeds = [summary.get("seed", 2021)] + summary.get("transfer_seeds", [])
    rows, table = [], []
    head = ["| rig | seed | " + " | ".join(f"{f} {e}" for f, e in COLUMNS) + " |", "|---" * (len(COLUMNS) + 2) + "|"]
    table += [f"Contact accuracy on test clips (closed loop; ground truth in brackets) and reconstruction "
              f"error; p: one-sided Mann-Whitney U over test clips against FE-MoE E2 (cold start) of the "
              f"same seed; profile {summary['profile']}, FC-CAT layer {summary['fc_cat_cluster']}; seed "
              f"{seeds[0]} is the shipped set, other seeds retrain R2-R5 on the same R1 models; scored on "
              f"the pose the page draws"
              + (f"; from {summary['source']}" if summary.get("source") else "") + ".",
              "", *head]
    reactive = ["", "Contact accuracy on the same test clips in the reactive closed loop (the same targets in the "
                "same order, spawned and despawned by the thesis's rule on the model's own hand, so a target "
                "waits for a late hand; ground truth in brackets: the data's own); p: one-sided Mann-Whitney U against "
                "FE-MoE E2.", "", *head]
    one_step = ["", "Teacher-forced one-step reconstruction error on the same test clips (each frame predicted "
                "from the true previous frame); p: one-sided Mann-Whitney U against FE-MoE E2.", "", *head]
    for rig in ("R2", "R3", "R4", "R5"):
        for seed in seeds:
            cold = by.get((rig, "fe-moe", "E2", seed))
            if cold is None and seed != seeds[0]:
                continue
            cells, cells_r, cells_1 = [], [], []
            for fam, e in COLUMNS:
                m = by.get((rig, fam, e, seed))
                if m is None:
                    cells.append("-")
                    cells_r.append("-")
                    cells_1.append("-")
                    continue
                cl, os_, re_ = m["closed_loop"], m["one_step"], m["reactive"]
                cell = f"{cl['contact_accuracy']:.3f} ({cl['contact_accuracy_ground_truth']:.3f}), {cl['reconstruction']:.3f}"
                cell_1 = f"{os_['reconstruction']:.4f}"
                cell_r = f"{re_['contact_accuracy']:.3f} ({cl['contact_accuracy_ground_truth']:.3f})"
                if cold is not None and (fam, e) != ("fe-moe", "E2"):
                    pc = _p(cl["per_clip_contact_accuracy"], cold["closed_loop"]["per_clip_contact_accuracy"], True)
                    pr = _p(cl["per_clip_reconstruction"], cold["closed_loop"]["per_clip_reconstruction"], False)
                    p1 = _p(os_["per_clip_reconstruction"], cold["one_step"]["per_clip_reconstruction"], False)
                    prc = _p(re_["per_clip_contact_accuracy"], cold["reactive"]["per_clip_contact_accuracy"], True)
                    cell += f"; p {pc:.2g} / {pr:.2g}" if pc is not None and pr is not None else ""
                    cell_1 += f"; p {p1:.2g}" if p1 is not None else ""
                    cell_r += f"; p {prc:.2g}" if prc is not None else ""
                    rows.append({"rig": rig, "seed": seed, "model": fam, "experiment": e, "p_contact": pc,
                                 "p_recon": pr, "p_one_step_recon": p1, "p_contact_reactive": prc,
                                 "contact": cl["contact_accuracy"], "contact_reactive": re_["contact_accuracy"],
                                 "recon": cl["reconstruction"], "one_step_recon": os_["reconstruction"],
                                 "cold_contact": cold["closed_loop"]["contact_accuracy"],
                                 "cold_contact_reactive": cold["reactive"]["contact_accuracy"],
                                 "cold_recon": cold["closed_loop"]["reconstruction"],
                                 "cold_one_step_recon": cold["one_step"]["reconstruction"]})
                cells.append(cell)
                cells_r.append(cell_r)
                cells_1.append(cell_1)
            table.append(f"| {rig} | {seed} | " + " | ".join(cells) + " |")
            reactive.append(f"| {rig} | {seed} | " + " | ".join(cells_r) + " |")
            one_step.append(f"| {rig} | {seed} | " + " | ".join(cells_1) + " |")
    table += reactive + one_step + ["", *wins(rows, seeds)]
    (out / f"{stem}.md").write_text("\n".join(table) + "\n")
    (out / f"{stem}.json").write_text(json.dumps(rows, indent=1) + "\n")
    print("\n".join(table))
    return 0
