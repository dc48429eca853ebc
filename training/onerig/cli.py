"""`python -m onerig <command>`: one entry point for every pipeline stage.

Each command lives in the module that owns the concept; this file only parses arguments.
Expected failures (bad files, bad arguments) print one line to stderr and exit 2.
"""
from __future__ import annotations

import argparse
import sys

from onerig.errors import OneRigError


def cmd_rigs(args: argparse.Namespace) -> int:
    from onerig.rigs import BUILTIN, load_rig

    names = args.rig or list(BUILTIN)
    rigs = [load_rig(n) for n in names]  # raises RigError on the first malformed rig
    w = max(6, *(len(r.name) + 2 for r in rigs))
    print(f"{'rig':<{w}}{'joints':>7}{'DOF':>6}{'avg bone (m)':>14}{'height (m)':>12}  description")
    for r in rigs:
        print(f"{r.name:<{w}}{r.num_joints:>7}{r.num_dof:>6}{r.avg_bone_length:>14.3f}{r.height:>12.3f}  {r.description}")
    return 0


def cmd_import_rig(args: argparse.Namespace) -> int:
    from onerig.rigs.importers import import_rig

    rig = import_rig(args.file, roles_file=args.roles, name=args.name, scale=args.scale)
    rig.save(args.out)
    print(f"{args.out}: {rig.name}, {rig.num_joints} joints, {rig.num_dof} DOF, "
          f"avg bone {rig.avg_bone_length:.3f} m")
    return 0


def cmd_adapt(args: argparse.Namespace) -> int:
    from onerig.adapt import adapt_cli

    return adapt_cli(args)


def cmd_data(args: argparse.Namespace) -> int:
    from onerig.data.generate import generate_cli

    return generate_cli(args)


def cmd_figures(args: argparse.Namespace) -> int:
    from onerig.data.figures import figures_cli

    return figures_cli(args)


def cmd_train(args: argparse.Namespace) -> int:
    from onerig.train.config import TrainConfig
    from onerig.train.loop import train

    cfg = TrainConfig(model=args.model, rig=args.rig, experiment=args.experiment, profile=args.profile,
                      data=args.data, runs=args.runs, warm_from=args.warm_from, ae_from=args.ae_from, seed=args.seed,
                      subset=args.subset, epochs=args.epochs or 0, max_clips=args.max_clips, phase_blend=args.phase_blend,
                      lr=args.lr, ae_weight=args.ae_weight, align_weight=args.align, window_fraction=args.window_fraction,
                      lr_step=args.lr_step, ema=args.ema, cost_weight=args.cost_weight, window=args.window,
                      skeleton=args.skeleton, holds=args.holds, precision=args.precision, device=args.device,
                      ar_milestones=tuple(args.ar_milestones or ()), model_overrides={"residual": False} if args.no_residual else {})
    print(f"{train(cfg)}: done")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from onerig.eval import eval_cli

    return eval_cli(args)


def cmd_train_set(args: argparse.Namespace) -> int:
    from onerig.train.demo_set import train_set_cli

    return train_set_cli(args)


def cmd_grid(args: argparse.Namespace) -> int:
    from onerig.train.grid import grid_cli

    return grid_cli(args)


def cmd_results(args: argparse.Namespace) -> int:
    from onerig.eval.results import results_cli

    return results_cli(args)


def cmd_pack(args: argparse.Namespace) -> int:
    from onerig.train.pack import pack_cli

    return pack_cli(args)


def cmd_soak(args: argparse.Namespace) -> int:
    from onerig.eval.soak import soak_cli

    return soak_cli(args)


def cmd_export(args: argparse.Namespace) -> int:
    from onerig.export import export_cli

    return export_cli(args)


def add_precision(s: argparse.ArgumentParser) -> None:
    s.add_argument("--precision", choices=["bf16", "fp32"],
                   help="training arithmetic: bf16 (bf16 matmuls on float32 weights, compiled; float32 where the "
                        "CPU has no bf16 support) or fp32 (default: the profile's; an interrupted run resumes in its own)")


def gpu_share(text: str) -> float:
    """--gpus-per-run: a share of one GPU (0 < G <= 1) or a whole number of them, as Ray takes."""
    try:
        g = float(text)
    except ValueError:
        g = float("nan")
    if not (0 < g <= 1 or (g > 1 and g.is_integer())):
        raise argparse.ArgumentTypeError(f"{text!r} is not a share of one GPU (0 < G <= 1) or a whole number of GPUs")
    return g


def add_device(s: argparse.ArgumentParser, many: bool = False) -> None:
    s.add_argument("--device", choices=["cpu", "cuda"], default="cpu",
                   help="where the training step runs (cuda: torch's first CUDA device; bf16 where it supports it); "
                        "checkpoints are saved on the CPU, so the run evaluates, exports and resumes anywhere")
    if many:
        s.add_argument("--gpus-per-run", type=gpu_share, default=1.0, metavar="G",
                       help="with --device cuda: the GPUs each run asks Ray for (a fraction such as 0.25 lets four "
                            "runs share one GPU; default 1)")


def add_scale(s: argparse.ArgumentParser) -> None:
    s.add_argument("--scale", type=float, metavar="M",
                   help="metres per file unit (default: guessed from the height for BVH; glTF is metres), "
                        "e.g. to bring a 4 m glTF robot to a person's height")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m onerig", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("rigs", help="validate rigs and print their table")
    s.add_argument("rig", nargs="*", help="rig names or rig JSON files (default: R1..R5)")
    s.set_defaults(func=cmd_rigs)

    s = sub.add_parser("import-rig", help="import a BVH or glTF/GLB skeleton as a rig file")
    s.add_argument("file")
    s.add_argument("--out", required=True, help="rig JSON to write")
    s.add_argument("--roles", help="JSON file mapping role names to joint names (overrides detection)")
    s.add_argument("--name", help="rig name (default: the file's stem)")
    add_scale(s)
    s.set_defaults(func=cmd_import_rig)

    s = sub.add_parser("adapt", help="your own BVH/glTF rig onto R1's shipped core: data, training, "
                                     "evaluation and a model the page loads, in minutes (resumable)")
    s.add_argument("file", help="a BVH, .gltf or .glb file with a humanoid skeleton")
    s.add_argument("--roles", help="JSON file mapping role names to joint names (when detection fails)")
    s.add_argument("--name", help="rig name (default: the file's stem)")
    add_scale(s)
    s.add_argument("--minutes", type=float, default=5.0, help="time budget of the whole command (default 5)")
    s.add_argument("--clips", type=int, default=None,
                   help="reaching clips to generate (default 480; 960 from a 15-minute --minutes)")
    s.add_argument("--frames", type=int, default=300, help="frames per clip (default 300, the bundled rigs')")
    s.add_argument("--hold-max", type=int, default=None, metavar="FRAMES",
                   help="hold each reached target of the rig's data a random 5..FRAMES frames "
                        "(0: the thesis's 5; default 0, and 90 from a 15-minute --minutes)")
    s.add_argument("--spawn", default=None, choices=["grid", "offgrid", "mixed"],
                   help="where the data's targets spawn (see `data --spawn`; default grid, and mixed from a 15-minute --minutes)")
    s.add_argument("--out", default="public/models/user", help="models folder the page reads (default: public/models/user)")
    s.add_argument("--work", default="adapt", help="work folder, one subfolder per rig (default: adapt/)")
    from onerig.adapt import CORE
    s.add_argument("--core", default=str(CORE), help="packed checkpoint whose core drives the rig (default: R1's FE-MoE E1)")
    s.add_argument("--profile", default="cpu", choices=["cpu", "tiny"], help="training budgets (tiny: tests)")
    s.set_defaults(func=cmd_adapt)

    s = sub.add_parser("data", help="generate the IK reaching dataset and its quality report")
    g = s.add_mutually_exclusive_group(required=True)
    g.add_argument("--rig", action="append", help="rig name or rig JSON path (repeatable)")
    g.add_argument("--all", action="store_true", help="all built-in rigs R1..R5")
    s.add_argument("--clips", type=int, default=960, help="clips per rig (default 960)")
    s.add_argument("--seed", type=int, default=2021)
    s.add_argument("--spawn", default="grid", choices=["grid", "offgrid", "mixed"],  # reaching.SPAWNS (torch-free here)
                   help="target spawn points: the thesis's grid; held-out points anywhere in the reach volume and "
                        "near the body (e.g. --spawn offgrid --clips 96 --seed 7 --out data/offgrid); or mixed, "
                        "half the clips of each")
    s.add_argument("--out", default="data", help="output folder (default: data/)")
    s.add_argument("--hold-max", type=int, default=0, metavar="FRAMES",
                   help="hold each reached target a random 5..FRAMES frames instead of the thesis's 5 "
                        "(long holds and the returns after them, as the page holds a target)")
    s.add_argument("--no-report", action="store_true", help="skip the quality report and plots")
    s.add_argument("--workers", type=int, default=0, help="parallel rig processes (default: CPU count)")
    s.add_argument("--force", action="store_true", help="regenerate rigs whose file already exists")
    s.set_defaults(func=cmd_data)

    s = sub.add_parser("train", help="train one OMG run (resumes if its run folder has a checkpoint)")
    s.add_argument("--model", default="fe-moe", help="registry name, e.g. fe-moe, fc-cat-dec-moe, fs-moe")
    s.add_argument("--rig", default="R1")
    s.add_argument("--experiment", default="E1", choices=["E0", "E1", "E2", "E3", "E4"])
    s.add_argument("--profile", default="cpu", choices=["paper", "cpu", "grid", "tiny"])
    s.add_argument("--warm-from", help="E3/E4: the source run folder (R1 E1 of the same model)")
    s.add_argument("--ae-from", help="E1-E4: this rig's E0 run folder to start the autoencoder from")
    s.add_argument("--subset", action="store_true",
                   help="E0/E1: train on the 16 %% subset (the data an E2-E4 run on the rig has; the run is "
                        "named -sub16: the E0 that E2-E4 start from)")
    s.add_argument("--data", default="data")
    s.add_argument("--runs", default="runs")
    s.add_argument("--seed", type=int, default=2021)
    s.add_argument("--epochs", type=int, help="override the profile's epochs")
    s.add_argument("--max-clips", type=int, help="cap the training clips")
    s.add_argument("--phase-blend", type=float, default=0.9, help="weight of the previous phase (eq. 23)")
    s.add_argument("--lr", type=float, help="AdamW learning rate (default: the profile's; thesis 1e-4)")
    s.add_argument("--ar-milestones", type=int, nargs="+", metavar="EPOCH",
                   help="epochs at which the autoregression probability rises by 0.5 (default: the profile's)")
    s.add_argument("--ae-weight", type=float, default=1.0, help="weight of the autoencoder reconstruction loss")
    s.add_argument("--window-fraction", type=float,
                   help="share of each batch's windows that train, drawn at random (default: the profile's; 1: the thesis, all)")
    s.add_argument("--window", type=int, metavar="FRAMES",
                   help="frames per training window (default: the profile's; 13: the thesis)")
    s.add_argument("--lr-step", type=int, metavar="STEPS",
                   help="optimiser steps between x0.9 learning-rate decays (default: the profile's; thesis 80)")
    s.add_argument("--ema", type=float, metavar="DECAY",
                   help="evaluate and ship an exponential moving average of the weights with this decay per "
                        "optimiser step (default: the profile's; 0: none, the thesis)")
    s.add_argument("--cost-weight", type=float, metavar="WEIGHT",
                   help="weight of the costs recomputed from the decoded pose against the data's (0: the thesis; "
                        "default: the profile's)")
    s.add_argument("--skeleton", action=argparse.BooleanOptionalAction, default=None,
                   help="feed back and score the rig's skeleton posed by the decoded rotations (default: the profile's)")
    s.add_argument("--holds", action=argparse.BooleanOptionalAction, default=None,
                   help="train on the rig's long-hold dataset, DATA/holds (`data --hold-max 90 --out DATA/holds`; "
                        "default: the profile's, on for the default view's E4)")
    s.add_argument("--no-residual", action="store_true", help="MoGen predicts the next latent itself")
    add_precision(s)
    add_device(s)
    s.add_argument("--align", type=float, default=0.0, metavar="WEIGHT",
                   help="E3/E4: weight of the latent alignment with the source rig's paired clips (0: the thesis)")
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("train-set", help="retrain every model the demo ships (resumable; re-run to resume)")
    s.add_argument("--profile", default="cpu", choices=["paper", "cpu", "tiny"])
    s.add_argument("--data", default="data")
    s.add_argument("--runs", default="runs")
    s.add_argument("--seed", type=int, default=2021)
    s.add_argument("--workers", type=int, default=2,
                   help="CPUs of the embedded local Ray instance: runs trained at a time, one CPU each (default 2)")
    s.add_argument("--address", help="a running Ray cluster instead (as for grid); data, runs and this checkout "
                                     "at the same paths on every node")
    s.add_argument("--clusters", nargs="+", choices=["rbf", "vae", "dec"],
                   help="clustering layers to train and compare for FC-CAT (default: all three)")
    s.add_argument("--studies", action="store_true",
                   help="also train the latent-alignment study (FE-MoE E3 + alignment on R2-R5; evaluated, not shipped)")
    s.add_argument("--transfer-seeds", type=int, nargs="+", metavar="SEED",
                   help="also train stage 2 (R2-R5) with these seeds, on the same R1 models (evaluated, not shipped)")
    add_precision(s)
    add_device(s, many=True)
    s.set_defaults(func=cmd_train_set)

    s = sub.add_parser("grid", help="the thesis's experiments E0-E5 (every technique x MoGen x clustering layer, "
                                    "218 runs a seed) on Ray, resumable; results/grid.md as runs land")
    s.add_argument("--profile", default="grid", choices=["grid", "cpu", "paper", "tiny"],
                   help="training budgets (grid: about 3 hours on 2 cores; paper: the thesis's, for a cluster)")
    s.add_argument("--address", help="a running Ray cluster (e.g. ray://head:10001 or head:6379; default: an "
                                     "embedded local instance); data, runs and this checkout at the same paths on every node")
    s.add_argument("--only", nargs="+", metavar="PATTERN",
                   help="only the runs whose name matches one of these shell patterns (e.g. 'R1-*-E1-*' "
                        "'R2-fe-*'), with the runs they start from")
    s.add_argument("--seeds", type=int, nargs="+", metavar="SEED", help="the whole grid once per seed (default 2021)")
    s.add_argument("--cpus", type=int, help="CPUs of the local instance (default: the machine's)")
    s.add_argument("--cpus-per-run", type=int, default=1, help="CPUs (torch threads) each run asks for (default 1)")
    s.add_argument("--data", default="data")
    s.add_argument("--runs", default="runs")
    s.add_argument("--out", default="results", help="where results/grid.md goes as runs land ('' for nowhere)")
    add_precision(s)
    add_device(s, many=True)
    s.set_defaults(func=cmd_grid)

    s = sub.add_parser("eval", help="closed-loop evaluation of a run (or of the ground truth) to a metrics JSON")
    s.add_argument("run", nargs="?", help="run folder or checkpoint file")
    s.add_argument("--ground-truth", metavar="RIG", help="evaluate the dataset itself instead")
    s.add_argument("--data", default="data")
    s.add_argument("--split", default="test", choices=["train", "val", "test", "all"],
                   help="clips to evaluate (all: every clip, for a held-out set such as data --spawn offgrid)")
    s.add_argument("--max-clips", type=int)
    s.add_argument("--out", help="metrics JSON (default: in the run folder)")
    s.add_argument("--drawn", action="store_true",
                   help="score the pose the page draws (the skeleton under the predicted rotations, its limbs bent to the "
                        "model's hands and feet), not the model's positions")
    s.add_argument("--onto", metavar="RIG",
                   help="the kinematic baseline: the model drives RIG by retargeting (eval.retarget), scored on RIG's clips")
    s.add_argument("--stability", type=int, metavar="FRAMES",
                   help="also run a closed loop of FRAMES frames with fresh random targets (e.g. 10000)")
    s.set_defaults(func=cmd_eval)

    s = sub.add_parser("export", help="packed checkpoints -> public/models/ (ONNX + manifest) and tests/fixtures/")
    s.add_argument("--checkpoints", default="training/checkpoints")
    s.add_argument("--data", default="data", help="datasets (test clips give the check inputs and fixtures)")
    s.add_argument("--out", default="public/models")
    s.add_argument("--fixtures", default="tests/fixtures")
    s.add_argument("--workers", type=int, default=2, help="packed models evaluated at a time for the headline metrics")
    s.add_argument("--only", nargs="+", metavar="ID", help="export only these models (e.g. R1-fe-moe-E1)")
    s.add_argument("--cache", default="results/packed",
                   help="full evaluations shared with `results --packed`, reused where their key matches ('' for none)")
    s.set_defaults(func=cmd_export)

    s = sub.add_parser("soak", help="long closed loops of every shipped model in onnxruntime, with random and "
                                    "unreachable targets: finite, within reach, hands back home (exit 1 if a bound breaks)")
    s.add_argument("--models", default="public/models", help="folder of the manifest and its ONNX files")
    s.add_argument("--only", nargs="+", metavar="ID", help="soak only these models (e.g. R1-fe-moe-E1)")
    s.add_argument("--frames", type=int, default=100_000, help="frames each character's loop runs (default 100000)")
    s.add_argument("--characters", type=int, default=16, help="characters stepped side by side per model (default 16)")
    s.add_argument("--seed", type=int, default=2021, help="seed of the target schedule")
    s.add_argument("--out", help="JSON of the results (e.g. results/soak.json)")
    s.add_argument("--workers", type=int, default=1, help="models soaked at a time, one process and thread each (default 1)")
    s.set_defaults(func=cmd_soak)

    s = sub.add_parser("pack", help="write compact checkpoints (int8/fp16) of the shipped demo models")
    s.add_argument("--runs", default="runs")
    s.add_argument("--out", default="training/checkpoints")
    s.add_argument("--position-blend", type=float, metavar="A",
                   help="velocity-integrated position blend of the packed models' step (OMGConfig.position_blend, 0 off)")
    s.add_argument("--aim-gain", type=float, metavar="G",
                   help="the hands aim past their targets: the network sees their error times G (OMGConfig.aim_gain, 1 off)")
    s.add_argument("--aim-limit", type=float, metavar="M",
                   help="the aim's extra offset is at most M metres long (OMGConfig.aim_limit, 0 no limit)")
    s.add_argument("--aim-integral", type=float, metavar="K",
                   help="a hand settled short of its target: its target moves on by K of its error a frame (OMGConfig.aim_integral, 0 off)")
    s.add_argument("--packed", nargs="+", metavar="FILE",
                   help="set --position-blend / --aim-gain / --aim-limit / --aim-integral on these packed checkpoints "
                        "instead of packing runs")
    s.set_defaults(func=cmd_pack)

    s = sub.add_parser("results", help="evaluate the demo set and write the transfer table (results/)")
    s.add_argument("--runs", default="runs")
    s.add_argument("--data", default="data")
    s.add_argument("--out", default="results")
    s.add_argument("--workers", type=int, default=2, help="runs evaluated at a time (default 2)")
    s.add_argument("--packed", metavar="DIR",
                   help="tabulate the packed checkpoints in DIR (e.g. training/checkpoints) instead of the runs: "
                        "writes OUT/transfer-shipped.md")
    s.add_argument("--grid", action="store_true",
                   help="tabulate the grid's evaluated runs in RUNS (python -m onerig grid): OUT/grid.md, OUT/grid.json "
                        "and the RQ1/RQ2 plots in --img")
    s.add_argument("--img", default="docs/img", help="with --grid: where the plots go (default docs/img)")
    s.add_argument("--profile", default="grid", help="with --grid: the profile whose runs to tabulate (default grid)")
    s.set_defaults(func=cmd_results)

    s = sub.add_parser("figures", help="render the doc pictures (rigs at rest, a reaching strip) from the data")
    s.add_argument("--data", default="data", help="dataset folder (default: data/)")
    s.add_argument("--rig", default="R1", help="rig whose clip to show (default: R1)")
    s.add_argument("--clip", type=int, help="clip index (default: the first 2-repetition test clip)")
    s.add_argument("--out", default="docs/img")
    s.set_defaults(func=cmd_figures)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except OneRigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
