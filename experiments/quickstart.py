"""Quick start: the whole AnyBimanual pipeline on a small built-in default, one command.

    python -m experiments.quickstart [--variant tiny|small] [--out runs/quickstart]

Stages (each is one of the project's CLIs, called as a function; the equivalent command line is
printed before it runs; every stage resumes or is skipped when --out already holds its result):
  1. language   experiments.encode_language: every task instruction + the 18 skill templates
                -> OUT/lang/minilm.npz (the MiniLM encoder on the CPU)
  2. demos      scripted expert demos (experiments.generate_demos.generate_task) of the bimanual tasks
                -> OUT/demos/<task>/ and of the unimanual pretraining tasks -> OUT/demos_uni/<task>/
  3. scene      the six camera views and the voxel grid of the first demo's first frame
                -> OUT/scene/cameras.png, voxels.png (from the demo on disk: nothing is compiled)
  4. pretrain   experiments.pretrain_unimanual: a unimanual PerAct (configs/peract.py:VARIANT) on the
                unimanual tasks -> OUT/pretrain/ (or --init-from RUN: an existing unimanual run)
  5. transfer   experiments.train --init-from OUT/pretrain (configs/anybimanual.py:VARIANT): both arms
                start from the unimanual PerAct, plus the skill manager and the visual aligner
                -> OUT/anybimanual/ (config.json, checkpoints/, metrics.jsonl, transfer.json)
  6. evaluate   experiments.evaluate: EPISODES episodes per bimanual task with the policy in the loop
                -> OUT/anybimanual/eval/step_N/ (results.md|csv|json, episodes.jsonl, videos/*.gif,
                figures/*_heatmap.png, introspection/*.npz)
  7. plots      experiments.plots -> OUT/anybimanual/plots/ (training curves, skill weights, voxel
                masks, skill clustering, entropy vs success)
Then it prints the success table and where everything went, and writes OUT/quickstart.json (settings,
per-stage status and seconds).

Variants (flags below override them):
  tiny   (default) CPU, 13-18 min on 2 shared cores (mostly compiling): press_buttons + handover_easy, 4
         demos each, 32 x 32 cameras; unimanual pretraining on push_buttons (4 demos, 100 steps);
         AnyBimanual 300 steps; 4 evaluation episodes per task (1 recorded), at most 10 keyframes each
         (the experts need 2 and 5). The tiny models (V=16) rarely succeed: this shows the pipeline,
         not the paper's numbers.
  small  one GPU: the same two tasks, 20 demos each, 64 x 64 cameras; pretraining on push_buttons and
         slide_block (20 demos each, 2000 steps); AnyBimanual 2000 steps (configs' `small`: V=48);
         50 evaluation episodes per task (2 recorded).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shlex
import sys
import time
from typing import Optional

import numpy as np

CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs")
SUMMARY_FILE = "quickstart.json"


@dataclasses.dataclass(frozen=True)
class Variant:
    """The built-in settings of a variant. `size` is the config variant of both training runs."""
    size: str
    tasks: tuple
    uni_tasks: tuple
    demos: int
    uni_demos: int
    image_size: int
    pretrain_steps: int
    steps: int
    episodes: int
    eval_batch: int
    videos: int
    demo_batch: int
    max_steps: Optional[int] = None     # keyframe budget per evaluation episode (None: the task's, 25)


VARIANTS = {
    "tiny": Variant(size="tiny", tasks=("press_buttons", "handover_easy"), uni_tasks=("push_buttons",),
                    demos=4, uni_demos=4, image_size=32, pretrain_steps=100, steps=300, episodes=4,
                    eval_batch=4, videos=1, demo_batch=4, max_steps=10),
    "small": Variant(size="small", tasks=("press_buttons", "handover_easy"),
                     uni_tasks=("push_buttons", "slide_block"), demos=20, uni_demos=20, image_size=64,
                     pretrain_steps=2000, steps=2000, episodes=50, eval_batch=50, videos=2,
                     demo_batch=20),
}


# ---------------------------------------------------------------------------------------------------
# Settings
# ---------------------------------------------------------------------------------------------------
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.splitlines()[1:]))
    p.add_argument("--variant", default="tiny", choices=tuple(VARIANTS))
    p.add_argument("--out", default="runs/quickstart", help="output directory (resumed if it exists)")
    p.add_argument("--tasks", default=None, help="comma-separated bimanual tasks")
    p.add_argument("--uni-tasks", default=None, help="comma-separated unimanual pretraining tasks")
    p.add_argument("--demos", type=int, default=None, help="demos per bimanual task")
    p.add_argument("--uni-demos", type=int, default=None, help="demos per unimanual task")
    p.add_argument("--image-size", type=int, default=None, help="camera size of generated demos")
    p.add_argument("--data", default=None,
                   help="an existing bimanual demo root to use instead of OUT/demos (missing demos are "
                        "generated into it)")
    p.add_argument("--init-from", default=None, metavar="RUN_DIR",
                   help="an existing unimanual PerAct run to transfer (skips pretraining)")
    p.add_argument("--pretrain-steps", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="AnyBimanual training steps")
    p.add_argument("--batch-size", type=int, default=None, help="training batch of both runs")
    p.add_argument("--episodes", type=int, default=None, help="evaluation episodes per task")
    p.add_argument("--eval-batch", type=int, default=None, help="evaluation episodes in parallel")
    p.add_argument("--max-steps", type=int, default=None, help="keyframe budget per episode (default 25)")
    p.add_argument("--videos", type=int, default=None, help="recorded episodes per task")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for both training runs (repeatable), e.g. optim.learning_rate=1e-3")
    args = p.parse_args(argv)
    v = VARIANTS[args.variant]
    args.max_steps = args.max_steps or v.max_steps
    for name in ("demos", "uni_demos", "image_size", "pretrain_steps", "steps", "episodes", "videos"):
        if getattr(args, name) is None:
            setattr(args, name, getattr(v, name))
        if getattr(args, name) < (0 if name == "videos" else 1):
            p.error(f"--{name.replace('_', '-')} must be >= {0 if name == 'videos' else 1}")
    args.eval_batch = min(args.eval_batch or v.eval_batch, args.episodes)
    args.videos = min(args.videos, args.eval_batch)
    args.tasks = _task_list(p, args.tasks, v.tasks, "bimanual")
    args.uni_tasks = _task_list(p, args.uni_tasks, v.uni_tasks, "unimanual")
    for item in args.set:
        if "=" not in item:
            p.error(f"--set {item!r} must look like KEY=VALUE")
    return args


def _task_list(parser, spec: Optional[str], default: tuple, kind: str) -> tuple:
    import envs
    known = envs.ALL_BIMANUAL_TASKS if kind == "bimanual" else envs.ALL_UNIMANUAL_TASKS
    tasks = tuple(t.strip() for t in spec.split(",") if t.strip()) if spec else default
    unknown = [t for t in tasks if t not in known]
    if unknown or not tasks:
        parser.error(f"--{'tasks' if kind == 'bimanual' else 'uni-tasks'}: {unknown or 'none given'} "
                     f"(registered {kind} tasks: {list(known)})")
    return tasks


def schedule_overrides(config_spec: str, steps: int, batch_size: Optional[int], extra) -> list[str]:
    """`--config.*` overrides for a run of `steps` updates: updates per jitted call = gcd of the
    config's and `steps` (so any step count is valid), one checkpoint at the end, ~10 log records."""
    from experiments.configs import common
    upc = math.gcd(steps, common.load_config(config_spec).train.updates_per_call)
    out = {"train.num_steps": steps, "train.updates_per_call": upc, "train.checkpoint_every": steps,
           "train.log_every": max(1, steps // 10)}
    if batch_size:
        out["train.batch_size"] = batch_size
    out.update(dict(item.split("=", 1) for item in extra))
    return [f"--config.{k}={v}" for k, v in out.items()]


def _command(module: str, argv) -> str:
    return f"python -m {module} " + " ".join(shlex.quote(str(a)) for a in argv)


# ---------------------------------------------------------------------------------------------------
# Stages
# ---------------------------------------------------------------------------------------------------
def stage_language(lang_dir: str) -> bool:
    """The language cache of every registered instruction and the skill texts (False: it existed)."""
    from anybimanual_jax import language
    from experiments import encode_language
    if language.cache_path(lang_dir, "minilm").exists():
        return False
    argv = ["--out", lang_dir]
    print(f"$ {_command('experiments.encode_language', argv)}", flush=True)
    encode_language.main(argv)
    return True


def stage_demos(data_dir: str, tasks, episodes: int, image_size: int, batch: int) -> bool:
    """The missing demos of each task (pretrain_unimanual.ensure_demos -> generate_demos.generate_task);
    False if all were on disk."""
    from experiments import pretrain_unimanual
    missing = [t for t in tasks if pretrain_unimanual.demos_on_disk(data_dir, t) < episodes]
    if missing:
        argv = ["--tasks", ",".join(missing), "--episodes", episodes, "--out", data_dir,
                "--image-size", image_size, "--batch-size", min(batch, episodes)]
        print(f"$ {_command('experiments.generate_demos', argv)}", flush=True)
    pretrain_unimanual.ensure_demos(tasks, data_dir, episodes, image_size, batch)
    return bool(missing)


def stage_scene(data_dir: str, task: str, out_dir: str, voxel_size: int = 48) -> list[str]:
    """cameras.png (rgb + depth of the six cameras) and voxels.png (the occupied voxels coloured by
    their mean rgb) of the first frame of `task`'s first demo. Existing pictures are kept."""
    paths = [os.path.join(out_dir, "cameras.png"), os.path.join(out_dir, "voxels.png")]
    if all(os.path.isfile(p) for p in paths):
        return []
    import jax.numpy as jnp
    from anybimanual_jax import geometry
    from anybimanual_jax.training import data as data_lib
    from envs import demos
    (episode, *_), manifest = demos.load_task(os.path.join(data_dir, task), max_episodes=1)
    a = {k: v[0] for k, v in episode.arrays.items()}
    points, valid = data_lib.sample_points(jnp.asarray(a["depth"]), a["camera_pos"], a["camera_mat"],
                                           manifest["camera"]["fovy"])
    grid = geometry.voxelize_cameras(points, jnp.asarray(a["rgb"], jnp.float32), valid,
                                     voxel_size=voxel_size)
    save_pictures(a["rgb"], a["depth"], manifest["camera"]["names"], np.asarray(grid), paths)
    return paths


def save_pictures(rgb, depth, names, grid: np.ndarray, paths) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from anybimanual_jax import fileio

    fig, axes = plt.subplots(2, len(names), figsize=(3 * len(names), 6), squeeze=False)
    for i, name in enumerate(names):
        axes[0, i].imshow(np.asarray(rgb[i], np.uint8))
        axes[0, i].set_title(name, fontsize=9)
        axes[1, i].imshow(np.asarray(depth[i], np.float32), cmap="viridis")
        for ax in axes[:, i]:
            ax.axis("off")
    fig.tight_layout()
    fileio.atomic_write(paths[0], lambda f: fig.savefig(f, dpi=80, format="png"))
    plt.close(fig)

    occ = grid[..., -1] > 0
    colours = np.clip(grid[..., 3:6][occ] / 255.0, 0, 1)
    ijk = np.argwhere(occ)
    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="3d")
    ax.scatter(ijk[:, 0], ijk[:, 1], ijk[:, 2], c=colours, marker="s", s=8, depthshade=False)
    v = grid.shape[0]
    ax.set(xlim=(0, v), ylim=(0, v), zlim=(0, v), xlabel="x", ylabel="y", zlabel="z",
           title=f"{int(occ.sum())} occupied voxels of {v}^3")
    ax.view_init(elev=35, azim=-150)
    fileio.atomic_write(paths[1], lambda f: fig.savefig(f, dpi=80, format="png"))
    plt.close(fig)


def finished(run_dir: str) -> bool:
    """True when the run has its final checkpoint (train.num_steps)."""
    from experiments import sweep
    step, total = sweep.trained_step(run_dir)
    return step is not None and step >= total


def stage_pretrain(args, run_dir: str, lang_dir: str) -> bool:
    """Unimanual PerAct pretraining (resumes a partial run; False when it had finished)."""
    from experiments import pretrain_unimanual
    if finished(run_dir):
        return False
    config = os.path.join(CONFIG_DIR, f"peract.py:{VARIANTS[args.variant].size}")
    argv = ["--config", config, "--data", os.path.join(args.out, "demos_uni"),
            "--tasks", ",".join(args.uni_tasks), "--demos", args.uni_demos,
            "--image-size", args.image_size, "--lang", lang_dir, "--out", run_dir]
    argv = [str(a) for a in argv] + schedule_overrides(config, args.pretrain_steps, args.batch_size,
                                                        args.set)
    print(f"$ {_command('experiments.pretrain_unimanual', argv)}", flush=True)
    pretrain_unimanual.main(argv)
    return True


def stage_transfer(args, run_dir: str, data_dir: str, lang_dir: str, init_from: str) -> bool:
    """AnyBimanual initialised from the unimanual run, trained (False when it had finished)."""
    from experiments import train as train_cli
    if finished(run_dir):
        return False
    config = os.path.join(CONFIG_DIR, f"anybimanual.py:{VARIANTS[args.variant].size}")
    argv = ["--config", config, "--data", data_dir, "--tasks", ",".join(args.tasks),
            "--lang", lang_dir, "--out", run_dir, "--init-from", init_from,
            f"--config.data.max_episodes={args.demos}"]
    argv += schedule_overrides(config, args.steps, args.batch_size, args.set)
    print(f"$ {_command('experiments.train', argv)}", flush=True)
    train_cli.main(argv)
    return True


def stage_evaluate(args, run_dir: str, data_dir: str, lang_dir: str) -> tuple[bool, str]:
    """-> (ran, the evaluation directory of the run's latest checkpoint)."""
    from experiments import evaluate
    from experiments import sweep
    step, _ = sweep.trained_step(run_dir)
    eval_dir = sweep.eval_dir(run_dir, step)
    if sweep.evaluated(run_dir, step, args.episodes):
        return False, eval_dir
    argv = ["--run", run_dir, "--tasks", ",".join(args.tasks), "--episodes", args.episodes,
            "--batch", args.eval_batch, "--videos", args.videos, "--data", data_dir, "--lang", lang_dir]
    if args.max_steps:
        argv += ["--max-steps", args.max_steps]
    argv = [str(a) for a in argv]
    print(f"$ {_command('experiments.evaluate', argv)}", flush=True)
    evaluate.main(argv)
    return True, eval_dir


def stage_plots(run_dir: str, eval_dir: str) -> tuple[bool, list[str]]:
    """experiments.plots into RUN/plots, unless they are newer than the evaluation's results."""
    from experiments import plots
    out = os.path.join(run_dir, "plots")
    curves = os.path.join(out, "training_curves.png")
    results = os.path.join(eval_dir, "results.json")
    if os.path.isfile(curves) and os.path.getmtime(curves) >= os.path.getmtime(results):
        return False, sorted(os.path.join(out, f) for f in os.listdir(out) if f.endswith(".png"))
    argv = ["--run", run_dir, "--eval", eval_dir]
    print(f"$ {_command('experiments.plots', argv)}", flush=True)
    return True, plots.main(argv)


# ---------------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------------
def main(argv=None) -> dict:
    """Runs (or skips) every stage -> the summary written to OUT/quickstart.json."""
    args = parse_args(argv)
    from anybimanual_jax import fileio
    os.makedirs(args.out, exist_ok=True)
    lang_dir = os.path.join(args.out, "lang")
    data_dir = args.data or os.path.join(args.out, "demos")
    pretrain_dir = args.init_from or os.path.join(args.out, "pretrain")
    run_dir = os.path.join(args.out, "anybimanual")
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()}
    summary = {"settings": settings, "stages": {}}
    start = time.perf_counter()

    def stage(name, fn, *fn_args):
        print(f"== {name}", flush=True)
        t0 = time.perf_counter()
        result = fn(*fn_args)
        ran = result[0] if isinstance(result, tuple) else bool(result)
        seconds = time.perf_counter() - t0
        summary["stages"][name] = {"status": "done" if ran else "skipped (already done)",
                                   "seconds": round(seconds, 1)}
        print(f"== {name}: {summary['stages'][name]['status']}, {seconds:.0f} s", flush=True)
        return result

    stage("language", stage_language, lang_dir)
    stage("demos (bimanual)", stage_demos, data_dir, args.tasks, args.demos, args.image_size,
          VARIANTS[args.variant].demo_batch)
    scene = stage("scene", stage_scene, data_dir, args.tasks[0], os.path.join(args.out, "scene"))
    if args.init_from:
        if not finished(args.init_from):
            raise FileNotFoundError(f"--init-from {args.init_from!r}: no finished training run there")
        print(f"== pretrain: using {args.init_from}")
        summary["stages"]["pretrain"] = {"status": f"given (--init-from {args.init_from})", "seconds": 0}
    else:
        stage("pretrain", stage_pretrain, args, pretrain_dir, lang_dir)
    stage("transfer + train", stage_transfer, args, run_dir, data_dir, lang_dir, pretrain_dir)
    _, eval_dir = stage("evaluate", stage_evaluate, args, run_dir, data_dir, lang_dir)
    _, figures = stage("plots", stage_plots, run_dir, eval_dir)

    seconds = time.perf_counter() - start
    summary.update(seconds=round(seconds, 1), pretrain=pretrain_dir, run=run_dir, eval=eval_dir,
                   results=os.path.join(eval_dir, "results.md"), plots=figures,
                   scene=scene or [os.path.join(args.out, "scene", f) for f in ("cameras.png", "voxels.png")],
                   videos=sorted(_files(os.path.join(eval_dir, "videos"))),
                   figures=sorted(_files(os.path.join(eval_dir, "figures"))))
    fileio.atomic_write_text(os.path.join(args.out, SUMMARY_FILE), json.dumps(summary, indent=1) + "\n")
    report(summary)
    return summary


def _files(directory: str) -> list[str]:
    return [os.path.join(directory, f) for f in os.listdir(directory)] if os.path.isdir(directory) else []


def report(summary: dict) -> None:
    with open(summary["results"]) as f:
        table = f.read().strip()
    print("\n" + table + "\n")
    stages = ", ".join(f"{k} {v['seconds']:.0f} s" + ("" if v["status"] == "done" else " (skipped)")
                       for k, v in summary["stages"].items())
    lines = [f"stages: {stages}; total {summary['seconds']:.0f} s",
             f"results:     {summary['results']} (.csv, .json; episodes.jsonl)",
             f"checkpoints: {summary['run']}/checkpoints (unimanual PerAct: {summary['pretrain']})",
             f"videos:      {', '.join(summary['videos']) or '(none: --videos 0)'}",
             f"heatmaps:    {', '.join(summary['figures']) or '(none)'}",
             f"plots:       {', '.join(summary['plots']) or '(none)'}",
             f"scene:       {', '.join(summary['scene'])}"]
    print("\n".join(lines))


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError, KeyError, RuntimeError) as e:
        sys.exit(f"error: {e}")
