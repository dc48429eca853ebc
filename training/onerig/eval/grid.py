"""The grid's tables and plots: `python -m onerig results --grid` (and the grid itself, as its
runs land).

From the test metrics of the grid's runs (eval.results.run_metrics; onerig.train.grid) it writes
results/grid.md and results/grid.json, and with plots docs/img/grid-rq1.png and grid-rq2.png:
  RQ1  per technique, MoE against LSTM on every rig and experiment both have run: closed-loop
       reconstruction, the LSGAN discriminator's adversarial error (its last training epoch's
       mean, the only place the project computes one), reactive contact accuracy, against
       parameters and FLOPs per step (eval.complexity, torch's FLOP counter);
  RQ2  per new rig (R2-R5), E2/E3/E4 of every model, with one-sided Mann-Whitney U p-values
       over test clips (eval.results._p) for "warm beats cold" (E3, E4 against E2); the
       clustering-layer comparison (RBF / VAE / DEC for FC-IN and FC-CAT); E5 (FS) against FE.
Each family of p-values (RQ1, RQ2 warm vs cold, E5) is corrected for multiple comparisons by
Holm's step-down method (holm); a cell is a win when its corrected p < ALPHA.
"""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from onerig.eval.results import _p
from onerig.files import write_atomic, write_text_atomic
from onerig.models import REGISTRY, parse_name

ALPHA = 0.05  # family-wise error rate of each family of tests (after Holm's correction)
RIGS = ("R1", "R2", "R3", "R4", "R5")
EXPERIMENTS = ("E1", "E2", "E3", "E4")


def holm(p: list) -> list:
    """Holm-Bonferroni adjusted p-values of a family (None entries stay None and do not count):
    the i-th smallest of m is multiplied by m - i, then made monotone, capped at 1."""
    idx = sorted((i for i, v in enumerate(p) if v is not None), key=lambda i: p[i])
    out, running = [None] * len(p), 0.0
    for rank, i in enumerate(idx):
        running = max(running, min(1.0, (len(idx) - rank) * p[i]))
        out[i] = running
    return out


def technique(model: str) -> str:
    """A model's technique and clustering layer, without its MoGen: fe, fc-in-rbf, ..., fs."""
    n = parse_name(model)
    return n["technique"] + (f"-{n['cluster']}" if n["cluster"] else "")


def label(experiment: str, model: str) -> str:
    """The thesis's experiment of a run: FS's E1-E4 are E5 (the reduced feature set)."""
    return f"E5/{experiment}" if parse_name(model)["technique"] == "fs" else experiment


def row(m: dict) -> dict:
    """One evaluated run -> the numbers the tables use (and grid.json keeps)."""
    t, cl, re_ = m["train"], m["closed_loop"], m["reactive"]
    return {"run": m["run"], "rig": t["rig"], "model": t["model"], "technique": technique(t["model"]),
            "mogen": parse_name(t["model"])["mogen"], "experiment": t["experiment"],
            "label": label(t["experiment"], t["model"]), "seed": t["seed"], "profile": t["profile"],
            "clips": cl["clips"], "recon": cl["reconstruction"], "position_error_m": cl["position_error_m"],
            "rotation_error_rad": cl["rotation_error_rad"], "contact": cl["contact_accuracy"],
            "contact_reactive": re_["contact_accuracy"], "one_step_recon": m["one_step"]["reconstruction"],
            "adv": (m.get("final") or {}).get("adv"), "parameters": m["parameters"],
            "flops_per_step": m["flops_per_step"],
            "per_clip_recon": cl["per_clip_reconstruction"], "per_clip_contact": re_["per_clip_contact_accuracy"]}


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _pcell(p, adj) -> str:
    return "-" if p is None else f"{p:.2g} ({adj:.2g}){' *' if adj < ALPHA else ''}"


def rq1(rows: list[dict]) -> tuple[list[str], list[dict]]:
    """MoE against LSTM, per (seed, rig, experiment, technique) where both ran."""
    by = {(r["seed"], r["rig"], r["experiment"], r["technique"], r["mogen"]): r for r in rows}
    cells = sorted({k[:4] for k in by if (*k[:4], "moe") in by and (*k[:4], "lstm") in by},
                   key=lambda k: (k[0], RIGS.index(k[1]), k[2], k[3]))
    tests = []
    for k in cells:
        moe, lstm = by[(*k, "moe")], by[(*k, "lstm")]
        tests.append((_p(moe["per_clip_recon"], lstm["per_clip_recon"], False),
                      _p(moe["per_clip_contact"], lstm["per_clip_contact"], True)))
    adj = holm([p for t in tests for p in t])
    lines = ["## RQ1: MoE against LSTM", "",
             "Per technique, the same run with MoGen MoE and with LSTM (same data, epochs and windows). recon: "
             "closed-loop reconstruction error on test clips (normalised MSE); adv: the LSGAN discriminator's "
             "adversarial error on the model's pose windows, mean of the last training epoch; contact: reactive "
             "closed-loop contact accuracy; params and MFLOPs per step for one character (torch's FLOP counter). "
             "p: one-sided Mann-Whitney U over test clips for MoE better (recon lower / contact higher), Holm-adjusted "
             f"over the whole table in brackets, * where the adjusted p < {ALPHA}.", "",
             "| seed | rig | exp | technique | recon MoE | recon LSTM | p recon | adv MoE | adv LSTM | contact MoE "
             "| contact LSTM | p contact | params MoE | params LSTM | MFLOPs MoE | MFLOPs LSTM |",
             "|---" * 16 + "|"]
    out = []
    for i, (k, (pr, pc)) in enumerate(zip(cells, tests)):
        moe, lstm = by[(*k, "moe")], by[(*k, "lstm")]
        lines.append(f"| {k[0]} | {k[1]} | {label(k[2], moe['model'])} | {k[3]} | {moe['recon']:.4f} | "
                     f"{lstm['recon']:.4f} | {_pcell(pr, adj[2 * i])} | {_fmt(moe['adv'], '.3f')} | "
                     f"{_fmt(lstm['adv'], '.3f')} | {moe['contact_reactive']:.3f} | {lstm['contact_reactive']:.3f} | "
                     f"{_pcell(pc, adj[2 * i + 1])} | {moe['parameters']:,} | {lstm['parameters']:,} | "
                     f"{moe['flops_per_step'] / 1e6:.2f} | {lstm['flops_per_step'] / 1e6:.2f} |")
        out.append({"seed": k[0], "rig": k[1], "experiment": k[2], "technique": k[3], "p_recon": pr,
                    "p_recon_holm": adj[2 * i], "p_contact": pc, "p_contact_holm": adj[2 * i + 1]})
    wins = [sum(t[key] is not None and t[key] < ALPHA for t in out) for key in ("p_recon_holm", "p_contact_holm")]
    lines = lines if out else lines[:-2]  # no table without rows
    lines += ["", f"MoE beats LSTM after Holm's correction on reconstruction in {wins[0]} and on contact in {wins[1]} "
                  f"of {len(out)} pairs." if out else "No technique has both a MoE and an LSTM run evaluated yet."]
    return lines, out


def rq2(rows: list[dict]) -> tuple[list[str], list[dict]]:
    """Per new rig and model: E2 (cold) against E3, E4 (warm), one-sided over test clips."""
    by = {(r["seed"], r["rig"], r["model"], r["experiment"]): r for r in rows}
    keys = sorted({(s, rig, m) for s, rig, m, e in by if rig != "R1" and e == "E2"},
                  key=lambda k: (k[0], k[1], REGISTRY.index(k[2])))
    tests = []
    for k in keys:
        cold = by[(*k, "E2")]
        for e in ("E3", "E4"):
            w = by.get((*k, e))
            tests.append(None if w is None else (_p(w["per_clip_contact"], cold["per_clip_contact"], True),
                                                 _p(w["per_clip_recon"], cold["per_clip_recon"], False)))
    adj = holm([p for t in tests if t for p in t])
    it = iter(adj)
    adj_t = [None if t is None else (next(it), next(it)) for t in tests]
    lines = ["## RQ2: transfer to the new rigs (E2 cold, E3 warm with the core frozen, E4 warm, all trained)", "",
             "Reactive closed-loop contact accuracy and closed-loop reconstruction error on test clips, per new rig and "
             "model (FS rows are E5: E2-E4 on the reduced feature set). p: one-sided Mann-Whitney U over test clips for "
             "warm beats cold (contact higher / reconstruction lower than the same model's E2); in brackets "
             f"Holm-adjusted over every p of this table, * where < {ALPHA}.", "",
             "| seed | rig | model | E2 contact, recon | E3 contact, recon | p E3 contact / recon | E4 contact, recon "
             "| p E4 contact / recon |", "|---" * 8 + "|"]
    out = []
    for i, k in enumerate(keys):
        cells = []
        for j, e in enumerate(("E2", "E3", "E4")):
            r = by.get((*k, e))
            cells.append("-" if r is None else f"{r['contact_reactive']:.3f}, {r['recon']:.4f}")
            if e != "E2":
                t, a = tests[2 * i + j - 1], adj_t[2 * i + j - 1]
                cells.append("-" if t is None else f"{_pcell(t[0], a[0])} / {_pcell(t[1], a[1])}")
                if t is not None:
                    out.append({"seed": k[0], "rig": k[1], "model": k[2], "experiment": e, "p_contact": t[0],
                                "p_contact_holm": a[0], "p_recon": t[1], "p_recon_holm": a[1]})
        lines.append(f"| {k[0]} | {k[1]} | {k[2]} | " + " | ".join(cells) + " |")
    wins = [sum(t[key] is not None and t[key] < ALPHA for t in out) for key in ("p_contact_holm", "p_recon_holm")]
    lines = lines if keys else lines[:-2]
    lines += ["", f"Warm beats cold after Holm's correction on contact in {wins[0]} and on reconstruction in {wins[1]} "
                  f"of {len(out)} warm runs." if out else "No new rig has a cold and a warm run evaluated yet."]
    return lines, out


def clusters(rows: list[dict]) -> list[str]:
    """RBF / VAE / DEC for FC-IN and FC-CAT: mean over the rigs (and seeds) each experiment ran on."""
    lines = ["## The clustering layer", "",
             "Mean reactive contact accuracy and closed-loop reconstruction over the rigs and seeds each run has; "
             "n: runs averaged.", "", "| technique | MoGen | exp | RBF | VAE | DEC |", "|---" * 6 + "|"]
    any_ = False
    for tech in ("fc-in", "fc-cat"):
        for mg in ("moe", "lstm"):
            for e in EXPERIMENTS:
                cells = []
                for c in ("rbf", "vae", "dec"):
                    rs = [r for r in rows if r["model"] == f"{tech}-{c}-{mg}" and r["experiment"] == e]
                    cells.append("-" if not rs else f"{np.mean([r['contact_reactive'] for r in rs]):.3f}, "
                                                    f"{np.mean([r['recon'] for r in rs]):.4f} (n {len(rs)})")
                if any(c != "-" for c in cells):
                    any_ = True
                    lines.append(f"| {tech} | {mg} | {e} | " + " | ".join(cells) + " |")
    return lines if any_ else lines[:-2] + ["No FC run evaluated yet."]


def e5(rows: list[dict]) -> list[str]:
    """FS (E5) against FE, the same MoGen, rig, experiment and seed: one-sided for FS better."""
    by = {(r["seed"], r["rig"], r["experiment"], r["technique"], r["mogen"]): r for r in rows}
    keys = sorted({(s, rig, e, mg) for s, rig, e, t, mg in by if t == "fs" and (s, rig, e, "fe", mg) in by},
                  key=lambda k: (k[0], RIGS.index(k[1]), k[2], k[3]))
    tests = [(_p(by[(s, r, e, "fs", mg)]["per_clip_contact"], by[(s, r, e, "fe", mg)]["per_clip_contact"], True),
              _p(by[(s, r, e, "fs", mg)]["per_clip_recon"], by[(s, r, e, "fe", mg)]["per_clip_recon"], False))
             for s, r, e, mg in keys]
    adj = holm([p for t in tests for p in t])
    lines = ["## E5: the reduced feature set (FS) against feature encoding (FE)", "",
             "The same MoGen, rig, experiment and seed; reactive contact accuracy and reconstruction; p: one-sided "
             f"Mann-Whitney U for FS better, Holm-adjusted over this table in brackets, * where < {ALPHA}.", "",
             "| seed | rig | exp | MoGen | FS contact, recon | FE contact, recon | p contact | p recon |",
             "|---" * 8 + "|"]
    for i, ((s, r, e, mg), (pc, pr)) in enumerate(zip(keys, tests)):
        fs, fe = by[(s, r, e, "fs", mg)], by[(s, r, e, "fe", mg)]
        lines.append(f"| {s} | {r} | E5/{e} | {mg} | {fs['contact_reactive']:.3f}, {fs['recon']:.4f} | "
                     f"{fe['contact_reactive']:.3f}, {fe['recon']:.4f} | {_pcell(pc, adj[2 * i])} | "
                     f"{_pcell(pr, adj[2 * i + 1])} |")
    return lines if keys else lines[:-2] + ["No FS run has its FE counterpart evaluated yet."]


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=90)
    plt.close(fig)
    write_atomic(path, png.getvalue())


def plot_rq1(rows: list[dict], path: Path) -> None:
    """R1 E1 of every model: reconstruction, adversarial error and contact against FLOPs per step."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    r1 = [r for r in rows if r["rig"] == "R1" and r["experiment"] == "E1"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for ax, key, what in zip(axes, ("recon", "adv", "contact_reactive"),
                             ("closed-loop reconstruction", "adversarial error (last epoch)", "reactive contact accuracy")):
        for mg, marker in (("moe", "o"), ("lstm", "s")):
            pts = [r for r in r1 if r["mogen"] == mg and r[key] is not None]
            ax.scatter([r["flops_per_step"] / 1e6 for r in pts], [r[key] for r in pts], marker=marker, label=mg.upper())
            for r in pts:
                ax.annotate(f"{r['technique']} s{r['seed']}", (r["flops_per_step"] / 1e6, r[key]), fontsize=6)
        ax.set_xlabel("MFLOPs per step (one character)")
        ax.set_title(what, fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle(f"RQ1 on R1 (E1, profile {', '.join(sorted({r['profile'] for r in r1})) or '-'}; "
                 f"{len(r1)} of the grid's {len(REGISTRY)} R1 models a seed)", fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def plot_rq2(rows: list[dict], path: Path) -> None:
    """Per new rig: E2/E3/E4 reactive contact accuracy of every model (mean over seeds)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(4, 1, figsize=(12, 11), sharex=True)
    models = [m for m in REGISTRY if any(r["model"] == m and r["rig"] != "R1" for r in rows)]
    x = np.arange(len(models))
    for ax, rig in zip(axes, ("R2", "R3", "R4", "R5")):
        for k, e in enumerate(("E2", "E3", "E4")):
            v = [np.mean([r["contact_reactive"] for r in rows if (r["rig"], r["model"], r["experiment"]) == (rig, m, e)]
                         or [np.nan]) for m in models]
            ax.bar(x + (k - 1) * 0.27, v, 0.27, label=e)
        ax.set_ylabel(f"{rig} contact")
        ax.legend(fontsize=7, ncol=3)
    axes[-1].set_xticks(x, models, rotation=60, ha="right", fontsize=7)
    n = sum(r["rig"] != "R1" for r in rows)
    fig.suptitle(f"RQ2: reactive contact accuracy on the new rigs' test clips (FS = E5; {n} of the grid's "
                 f"{len(REGISTRY) * 12} transfer runs a seed)", fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def write_grid(metrics: list[dict], out: Path, plots: bool = True, img: Path = Path("docs/img"),
               note: str = "") -> None:
    """Evaluated runs (run_metrics answers) -> out/grid.md and out/grid.json (and with plots
    img/grid-rq1.png, img/grid-rq2.png), each written whole (files.write_atomic)."""
    rows = [row(m) for m in metrics]
    profiles = sorted({r["profile"] for r in rows})
    seeds = {r["seed"] for r in rows}
    if len(rows) < len(REGISTRY) * 13 * len(seeds):  # what a reader must know before any number
        note = ("**A slice of the grid, not the whole grid**: the runs missing from it are missing from "
                "every table and count below. " + note).strip()
    head = ["# The experiment grid (E0-E5): RQ1 and RQ2", "",
            f"{len(rows)} evaluated runs (the whole grid has {len(REGISTRY) * 13} a seed: E1 on R1 and E2-E4 on R2-R5 "
            f"of {len(REGISTRY)} models); profile {', '.join(profiles) or '-'}; seeds "
            f"{', '.join(map(str, sorted({r['seed'] for r in rows}))) or '-'}; test clips per run "
            f"{', '.join(map(str, sorted({r['clips'] for r in rows}))) or '-'}; scored on the pose the page draws. "
            "Written by `python -m onerig results --grid` (and by `python -m onerig grid` as runs land)."
            + (f" {note}" if note else ""), ""]
    l1, t1 = rq1(rows)
    l2, t2 = rq2(rows)
    text = head + l1 + [""] + l2 + [""] + clusters(rows) + [""] + e5(rows)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "grid.md", "\n".join(text) + "\n")
    keep = [{k: v for k, v in r.items() if not k.startswith("per_clip")} for r in rows]
    write_text_atomic(out / "grid.json", json.dumps({"runs": keep, "rq1": t1, "rq2": t2}, indent=1) + "\n")
    if plots and rows:
        img.mkdir(parents=True, exist_ok=True)
        plot_rq1(rows, img / "grid-rq1.png")
        plot_rq2(rows, img / "grid-rq2.png")


def grid_results_cli(args) -> int:
    """`results --grid`: every finished, non-E0 run of the profile in RUNS, evaluated (cached)."""
    from onerig.errors import OneRigError
    from onerig.eval.results import run_metrics
    from onerig.train.checkpoint import run_config
    from onerig.train.config import PROFILE_EVAL_CLIPS

    runs = sorted(p.parent for p in Path(args.runs).glob("*/metrics.json"))
    picked = [r for r in runs if (c := run_config(r))["profile"] == args.profile and c["experiment"] != "E0"
              and c["model"] in REGISTRY]
    if not picked:
        raise OneRigError(f"{args.runs}: no finished {args.profile} run to tabulate (run `python -m onerig grid` first)")
    metrics = [run_metrics(r, args.data, PROFILE_EVAL_CLIPS.get(args.profile)) for r in picked]
    write_grid(metrics, Path(args.out), plots=True, img=Path(args.img))
    print(f"{Path(args.out) / 'grid.md'}: {len(metrics)} runs", flush=True)
    return 0
