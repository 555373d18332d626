"""Run a grid of training runs (a named sweep of a config file x seeds), evaluate each, and collect one
results table across runs.

    python -m experiments.sweep --config experiments/configs/anybimanual.py:small --sweep ablation \
        --data data/demos --out sweeps/ablation [--seeds 0,1] [--tasks all] [--episodes 100] \
        [--init-from runs/uni] [--set train.num_steps=2000] [--devices sequential|per-run] [--dry-run]

  --sweep    a sweep of the config file: `sweeps(variant)` -> {name: [override dict, ...]} or, for
             files with only `sweep(variant)`, the sweep 'default'. `--sweep list` prints them.
  --seeds    comma-separated training seeds (`train.seed`); every override dict runs once per seed.
  --set      extra overrides applied to every run (`key=value`, repeatable; e.g. a shorter schedule).
  --init-from / --freeze-backbone   passed to experiments.train (AnyBimanual / PerAct2 + pretraining).
  --tasks, --lang, --encoder        passed to experiments.train; evaluation uses the run's tasks.
  --episodes, --batch, --max-steps, --videos, --image-size, --compile-workers   passed to experiments.evaluate.
  --devices  'sequential' (default: one run after another in this process) or 'per-run' (one run per
             local GPU at a time, each a subprocess with CUDA_VISIBLE_DEVICES=i; --num-devices, default
             the GPUs `nvidia-smi -L` lists).
  --dry-run  list the runs (name, overrides, seed, state) and exit.

Each grid point runs in SWEEP_DIR/<NN>_<overrides>_seed<S> (a readable name from the override values;
sweep.json maps names to overrides). A run whose latest checkpoint is at train.num_steps is not trained
again, and one already evaluated with the same episodes is not evaluated again, so an interrupted sweep
resumes where it stopped (a partly trained run resumes from its checkpoint).

Outputs in SWEEP_DIR: results.md / results.csv / results.json with one row per run (name, seed,
overrides, step, success % per task, the groups, the average) and, with several seeds, one row per grid
point with the mean and standard deviation over seeds of the average; sweep.json (the plan).
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import os
import re
import shutil
import subprocess
import sys
import time
from typing import NamedTuple, Optional

from anybimanual_jax import fileio
from experiments.configs import common

PLAN_FILE = "sweep.json"


class RunSpec(NamedTuple):
    name: str
    index: int            # grid point (override dict) index
    overrides: dict       # the grid point's overrides (text values), without the seed
    seed: int
    dir: str


# ---------------------------------------------------------------------------------------------------
# The plan
# ---------------------------------------------------------------------------------------------------
def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "-", str(text)).strip("-")


def point_name(overrides: dict, short: bool = True) -> str:
    if not overrides:
        return "base"
    parts = []
    for key, value in overrides.items():
        name = key.split(".")[-1] if short else key
        parts.append(f"{_slug(name)}-{_slug(value)}")
    return "_".join(parts)


def load_sweeps(config_spec: str) -> dict:
    """{name: [override dict, ...]} of a config file (`common.load_sweeps`)."""
    return common.load_sweeps(config_spec)


def load_sweep(config_spec: str, sweep: str) -> list[dict]:
    sweeps = load_sweeps(config_spec)
    if not sweeps:
        raise ValueError(f"--config {config_spec}: the file defines no sweeps(variant) or sweep(variant)")
    if sweep not in sweeps:
        raise ValueError(f"--sweep {sweep!r}: not a sweep of {config_spec.partition(':')[0]}; "
                         f"available: {sorted(sweeps)}")
    points = [{str(k): str(v) for k, v in p.items()} for p in sweeps[sweep]]
    if not points:
        raise ValueError(f"--sweep {sweep!r} is empty")
    return points


def make_plan(points: list[dict], seeds: list[int], out_dir: str) -> list[RunSpec]:
    """One RunSpec per (grid point, seed); names readable and unique."""
    short = [point_name(p) for p in points]
    if len(set(short)) < len(short):
        short = [point_name(p, short=False) for p in points]
    width = max(2, len(str(len(points) - 1)))
    specs = []
    for i, (p, name) in enumerate(zip(points, short)):
        for seed in seeds:
            full = f"{i:0{width}d}_{name}_seed{seed}"
            specs.append(RunSpec(full, i, p, seed, os.path.join(out_dir, full)))
    return specs


def check_overrides(config_spec: str, specs: list[RunSpec], extra: dict) -> None:
    """Builds every run's config (ValueError naming the run and the key) before anything runs."""
    base = common.load_config(config_spec)
    for s in specs:
        try:
            common.apply_overrides(base, {**extra, **s.overrides, "train.seed": str(s.seed)})
        except ValueError as e:
            raise ValueError(f"run {s.name}: {e}") from None


# ---------------------------------------------------------------------------------------------------
# State of a run
# ---------------------------------------------------------------------------------------------------
def trained_step(run_dir: str) -> tuple[Optional[int], Optional[int]]:
    """(latest checkpoint step or None, the run's train.num_steps or None)."""
    from anybimanual_jax.training import train as train_lib
    if not os.path.isfile(os.path.join(run_dir, train_lib.CONFIG_FILE)):
        return None, None
    config = train_lib.read_config(run_dir)
    return train_lib.latest_step(run_dir), config.train.num_steps


def eval_dir(run_dir: str, step: int) -> str:
    return os.path.join(run_dir, "eval", f"step_{step}")


def evaluated(run_dir: str, step: int, episodes: int) -> bool:
    """Whether RUN/eval/step_N holds results of `episodes` episodes on every task the run trained on
    (an evaluation of a `--tasks` group, e.g. one device call's share, is not the run's evaluation)."""
    info = os.path.join(eval_dir(run_dir, step), "eval_info.json")
    results = os.path.join(eval_dir(run_dir, step), "results.json")
    if not (os.path.isfile(info) and os.path.isfile(results)):
        return False
    from anybimanual_jax.training import train as train_lib
    with open(info) as f:
        saved = json.load(f)
    # (results gathered from elsewhere may come without the run's config)
    has_config = os.path.isfile(os.path.join(run_dir, train_lib.CONFIG_FILE))
    trained_on = train_lib.read_config(run_dir).data.tasks if has_config else ()
    return saved.get("episodes") == episodes and set(trained_on) <= set(saved.get("tasks", ()))


def state(spec: RunSpec, episodes: int) -> str:
    step, total = trained_step(spec.dir)
    if step is None:
        return "new" if total is None else "started"
    if step < total:
        return f"trained {step}/{total}"
    return "evaluated" if evaluated(spec.dir, step, episodes) else f"trained {step}/{total}"


# ---------------------------------------------------------------------------------------------------
# Running
# ---------------------------------------------------------------------------------------------------
def train_argv(args, spec: RunSpec) -> list[str]:
    argv = ["--config", args.config, "--data", args.data, "--out", spec.dir, "--lang", args.lang,
            "--encoder", args.encoder]
    if args.tasks:
        argv += ["--tasks", args.tasks]
    if args.init_from:
        argv += ["--init-from", args.init_from]
    if args.freeze_backbone:
        argv += ["--freeze-backbone"]
    overrides = {**parse_set(args.set), **spec.overrides, "train.seed": str(spec.seed)}
    return argv + [f"--config.{k}={v}" for k, v in overrides.items()]


def eval_argv(args, spec: RunSpec) -> list[str]:
    argv = ["--run", spec.dir, "--episodes", str(args.episodes), "--batch", str(args.batch),
            "--videos", str(args.videos), "--data", args.data, "--lang", args.lang,
            "--encoder", args.encoder, "--image-size", str(args.image_size),
            "--compile-workers", str(args.compile_workers)]
    if args.max_steps:
        argv += ["--max-steps", str(args.max_steps)]
    return argv


def run_one(args, spec: RunSpec) -> None:
    """Trains (unless complete) and evaluates (unless done) one run, in this process."""
    from experiments import evaluate
    from experiments import train as train_cli
    step, total = trained_step(spec.dir)
    if step is None or step < total:
        print(f"== {spec.name}: training ({'resuming at ' + str(step) if step else 'new'})", flush=True)
        train_cli.main(train_argv(args, spec))
        step, total = trained_step(spec.dir)
    if evaluated(spec.dir, step, args.episodes):
        print(f"== {spec.name}: already evaluated at step {step}", flush=True)
        return
    print(f"== {spec.name}: evaluating step {step}", flush=True)
    evaluate.main(eval_argv(args, spec))


def gpu_count() -> int:
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return 1
    try:
        out = subprocess.run([exe, "-L"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return 1
    return max(1, sum(1 for line in out.splitlines() if line.startswith("GPU ")))


def child_command(argv: list[str], spec: RunSpec) -> list[str]:
    """This CLI for one run of the sweep, in this process's way (sequential, no collection)."""
    return [sys.executable, "-m", "experiments.sweep", *argv, "--devices", "sequential",
            "--only", spec.name, "--no-collect"]


def run_per_device(args, specs: list[RunSpec], argv: list[str], num_devices: int,
                   command=child_command, poll_s: float = 2.0) -> dict:
    """One subprocess per run (`command(argv, spec)`), at most one per device at a time, each with
    CUDA_VISIBLE_DEVICES set to its device; output to RUN/sweep.log -> {name: exit code}."""
    pending, running, codes = list(specs), {}, {}
    free = list(range(num_devices))
    while pending or running:
        while pending and free:
            spec, device = pending.pop(0), free.pop(0)
            os.makedirs(spec.dir, exist_ok=True)
            log = open(os.path.join(spec.dir, "sweep.log"), "a")
            env = {**os.environ, "CUDA_VISIBLE_DEVICES": str(device)}
            cmd = command(argv, spec)
            print(f"== {spec.name}: started on device {device} (log {log.name})", flush=True)
            running[spec.name] = (subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT),
                                  device, log)
        time.sleep(poll_s)
        for name, (proc, device, log) in list(running.items()):
            if proc.poll() is not None:
                log.close()
                codes[name] = proc.returncode
                print(f"== {name}: finished with exit code {proc.returncode}", flush=True)
                free.append(device)
                del running[name]
    return codes


# ---------------------------------------------------------------------------------------------------
# Collecting
# ---------------------------------------------------------------------------------------------------
def collect(specs: list[RunSpec], out_dir: str, episodes: int) -> list[dict]:
    """One row per run (from its latest evaluation); writes results.md/csv/json into out_dir."""
    rows, tasks, groups = [], [], []
    for spec in specs:
        step, _ = trained_step(spec.dir)
        row = {"name": spec.name, "point": spec.index, "seed": spec.seed,
               "overrides": spec.overrides, "step": step, "success": {}, "groups": {},
               "average": None, "episodes": episodes}
        if step is not None and evaluated(spec.dir, step, episodes):
            with open(os.path.join(eval_dir(spec.dir, step), "results.json")) as f:
                for r in json.load(f):
                    if r["kind"] == "task":
                        row["success"][r["name"]] = r["success"]
                        tasks.append(r["name"])
                    elif r["kind"] == "group":
                        row["groups"][r["name"]] = r["success"]
                        groups.append(r["name"])
                    else:
                        row["average"] = r["success"]
        rows.append(row)
    tasks, groups = list(dict.fromkeys(sorted(tasks))), list(dict.fromkeys(groups))
    points = summarize_points(rows)
    write_tables(out_dir, rows, points, tasks, groups)
    return rows


def summarize_points(rows: list[dict]) -> list[dict]:
    """Mean and (population) standard deviation over seeds of each grid point's average."""
    import numpy as np
    by_point: dict = {}
    for r in rows:
        by_point.setdefault(r["point"], []).append(r)
    out = []
    for point, rs in sorted(by_point.items()):
        values = [r["average"] for r in rs if r["average"] is not None]
        out.append({"point": point, "overrides": rs[0]["overrides"], "seeds": [r["seed"] for r in rs],
                    "evaluated": len(values),
                    "mean": float(np.mean(values)) if values else None,
                    "std": float(np.std(values)) if values else None})
    return out


def _pct(x) -> str:
    return "—" if x is None else f"{100 * x:.1f}"


def _overrides_text(o: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in o.items()) or "(base)"


def write_tables(out_dir: str, rows, points, tasks, groups) -> None:
    head = ["run", "seed", "step"] + tasks + groups + ["Average"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 3 + "---:|" * (len(head) - 3)]
    for r in rows:
        cells = [r["name"], str(r["seed"]), "—" if r["step"] is None else str(r["step"])]
        cells += [_pct(r["success"].get(t)) for t in tasks] + [_pct(r["groups"].get(g)) for g in groups]
        cells.append(_pct(r["average"]))
        lines.append("| " + " | ".join(cells) + " |")
    md = ["# Sweep results (success %, per run)", "", *lines, ""]
    if any(len(p["seeds"]) > 1 for p in points):
        md += ["## Per grid point (average over tasks: mean ± std over seeds)", "",
               "| overrides | seeds | evaluated | average |", "|---|---|---:|---:|"]
        for p in points:
            value = "—" if p["mean"] is None else f"{100 * p['mean']:.1f} ± {100 * p['std']:.1f}"
            md.append(f"| {_overrides_text(p['overrides'])} | {','.join(map(str, p['seeds']))} | "
                      f"{p['evaluated']} | {value} |")
        md.append("")
    md.append("Success is the fraction of evaluation episodes solved; '—' = not evaluated yet.")
    fileio.atomic_write_text(os.path.join(out_dir, "results.md"), "\n".join(md) + "\n")
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["run", "seed", "step", "overrides"] + tasks + groups + ["Average"])
    for r in rows:
        writer.writerow([r["name"], r["seed"], r["step"], _overrides_text(r["overrides"])]
                        + [r["success"].get(t, "") for t in tasks]
                        + [r["groups"].get(g, "") for g in groups]
                        + ["" if r["average"] is None else r["average"]])
    fileio.atomic_write_text(os.path.join(out_dir, "results.csv"), buf.getvalue())
    fileio.atomic_write_text(os.path.join(out_dir, "results.json"),
                             json.dumps({"runs": rows, "points": points}, indent=1) + "\n")


# ---------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------
def parse_set(items) -> dict:
    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r} must look like key=value")
        out[key.removeprefix("--config.").removeprefix("config.")] = value
    return out


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--seeds must be comma-separated ints, got {text!r}") from None
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds must be distinct ints >= 0, got {text!r}")
    return seeds


def build_parser() -> argparse.ArgumentParser:
    from anybimanual_jax import language
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.splitlines()[1:]))
    p.add_argument("--config", required=True, help="path.py:variant")
    p.add_argument("--sweep", required=True, help="sweep name ('list' prints the available ones)")
    p.add_argument("--data", default="data/demos")
    p.add_argument("--out", default=None, help="sweep directory")
    p.add_argument("--seeds", default="0")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--tasks", default=None)
    p.add_argument("--lang", default=language.DEFAULT_CACHE_DIR)
    p.add_argument("--encoder", default="minilm")
    p.add_argument("--init-from", default=None)
    p.add_argument("--freeze-backbone", action="store_true")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--videos", type=int, default=0)
    p.add_argument("--compile-workers", type=int, default=1, help="evaluation: tasks compiled at once")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--devices", default="sequential", choices=("sequential", "per-run"))
    p.add_argument("--num-devices", type=int, default=0, help="per-run: devices (0 = nvidia-smi)")
    p.add_argument("--dry-run", action="store_true")
    p.add_argument("--only", default=None, help=argparse.SUPPRESS)       # per-run children
    p.add_argument("--no-collect", action="store_true", help=argparse.SUPPRESS)
    return p


def main(argv=None) -> list[dict]:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.sweep == "list":
        for name, points in load_sweeps(args.config).items():
            print(f"{name}: {len(points)} point(s)")
            for p in points:
                print(f"  {_overrides_text(p)}")
        return []
    if not args.out:
        raise ValueError("--out SWEEP_DIR is required")
    seeds = parse_seeds(args.seeds)
    specs = make_plan(load_sweep(args.config, args.sweep), seeds, args.out)
    check_overrides(args.config, specs, parse_set(args.set))
    if args.only:
        specs = [s for s in specs if s.name == args.only]
        if not specs:
            raise ValueError(f"--only {args.only!r}: no such run in the sweep")
    if args.dry_run:
        print(f"{len(specs)} run(s) of sweep {args.sweep!r} ({args.config}) in {args.out}:")
        for s in specs:
            print(f"  {s.name:48s} {_overrides_text(s.overrides)} seed={s.seed} "
                  f"[{state(s, args.episodes)}]")
        return [{"name": s.name, "overrides": s.overrides, "seed": s.seed, "dir": s.dir,
                 "state": state(s, args.episodes)} for s in specs]
    os.makedirs(args.out, exist_ok=True)
    if not args.only:
        plan = {"config": args.config, "sweep": args.sweep, "seeds": seeds, "set": parse_set(args.set),
                "init_from": args.init_from, "runs": [s._asdict() for s in specs]}
        fileio.atomic_write_text(os.path.join(args.out, PLAN_FILE), json.dumps(plan, indent=1) + "\n")
    failed = {}
    if args.devices == "per-run" and not args.only:
        n = args.num_devices or gpu_count()
        child = [a for a in argv if a not in ("--dry-run",)]
        failed = {k: f"exit code {v}" for k, v in run_per_device(args, specs, child, n).items() if v}
    else:
        for spec in specs:
            try:
                run_one(args, spec)
            except (ValueError, FileNotFoundError, FloatingPointError) as e:
                failed[spec.name] = f"{type(e).__name__}: {e}"
                print(f"== {spec.name}: FAILED: {failed[spec.name]}", flush=True)
    rows = [] if args.no_collect else collect(specs, args.out, args.episodes)
    if rows:
        print(open(os.path.join(args.out, "results.md")).read())
    if failed:
        raise RuntimeError(f"{len(failed)} run(s) failed: {failed}")
    return rows


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        sys.exit(f"error: {e}")
