"""Pretrain the unimanual PerAct on the unimanual tasks (the checkpoint AnyBimanual transfers).

    python -m experiments.pretrain_unimanual --config experiments/configs/peract.py:small --tasks all \
        --out runs/uni [--demos 100 --data data/uni_demos --image-size 128 --lang data/lang]
    python -m experiments.train --config experiments/configs/anybimanual.py:small --data data/demos \
        --tasks all --out runs/ab --init-from runs/uni

Steps: (1) for every task whose directory under --data holds fewer than --demos demos, generate the
missing ones with the scripted expert (experiments.generate_demos.generate_task: --image-size square
cameras, --gen-batch-size episodes per compiled batch, --demo-workers tasks at once in their own
processes; an existing dataset with another camera setup is an error); (2) train the config's kind, which must be 'peract' (the single-arm PerAct, arm
`config.arm`), on those tasks with experiments.train's pipeline; the run directory --out
(config.json, checkpoints/, metrics.jsonl) is what `--init-from` loads.

  --tasks  'all' = envs.ALL_UNIMANUAL_TASKS (the unimanual tasks registered now), or a comma-separated
           list of registered task names.
  --demos  demos per task to have on disk (and to train on: data.max_episodes is set to it unless
           given as an override).
The other flags (--config with `--config.key=value` overrides, --lang, --encoder, --eval) are
experiments.train's.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys

import envs
from envs import demos as demos_lib
from experiments import generate_demos
from experiments import train as train_cli

KIND = "peract"


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[1:]))
    train_cli.add_arguments(parser, data_default="data/uni_demos", transfer=False)
    parser.set_defaults(tasks="all")
    parser.add_argument("--demos", type=int, default=100, help="demos per task (generated if missing)")
    parser.add_argument("--image-size", type=int, default=128, help="camera size of generated demos")
    parser.add_argument("--gen-batch-size", type=int, default=32,
                        help="episodes per compiled batch when generating demos")
    parser.add_argument("--seed-offset", type=int, default=0, help="first expert seed of generated demos")
    parser.add_argument("--demo-workers", type=int, default=1,
                        help="tasks whose demos are generated at once, each in its own process")
    args, rest = parser.parse_known_args(argv)
    overrides = train_cli.split_overrides(parser, rest)
    if min(args.demos, args.image_size, args.gen_batch_size, args.demo_workers) < 1:
        parser.error("--demos, --image-size, --gen-batch-size and --demo-workers must be >= 1")
    return args, overrides


def resolve_tasks(spec: str) -> list[str]:
    """'all' -> envs.ALL_UNIMANUAL_TASKS; else the comma-separated names (each must be registered)."""
    if spec == "all" and not envs.ALL_UNIMANUAL_TASKS:
        raise ValueError("--tasks all: no unimanual tasks are registered (envs/tasks/unimanual/)")
    unknown = [t for t in (spec.split(",") if spec != "all" else []) if t.strip() not in envs.REGISTRY]
    if unknown:
        raise ValueError(f"--tasks: unknown tasks {unknown}; registered unimanual tasks: "
                         f"{list(envs.ALL_UNIMANUAL_TASKS)}")
    return generate_demos.parse_tasks(spec, "unimanual")


def demos_on_disk(data_dir: str, task: str) -> int:
    try:
        return len(demos_lib.read_manifest(f"{data_dir}/{task}")["episodes"])
    except FileNotFoundError:
        return 0


def ensure_demos(tasks, data_dir: str, num_demos: int, image_size: int, batch_size: int,
                 seed_offset: int = 0, log=print, workers: int = 1) -> dict:
    """Generates the missing demos of each task (generate_demos.generate_task; with `workers` > 1,
    that many tasks at once in their own processes, generate_demos.run_workers); -> {task: info} of
    the tasks it generated for (with workers: {'episodes': count on disk})."""
    generated, missing = {}, []
    for task in tasks:
        have = demos_on_disk(data_dir, task)
        if have >= num_demos:
            log(f"{task}: {have} demos in {data_dir}")
        else:
            log(f"{task}: {have} of {num_demos} demos in {data_dir}; generating the rest")
            missing.append(task)
    if workers > 1 and len(missing) > 1:
        generate_demos.run_workers(missing, [
            "--episodes", str(num_demos), "--out", data_dir, "--image-size", str(image_size),
            "--batch-size", str(min(batch_size, num_demos)), "--seed-offset", str(seed_offset)], workers)
        for task in missing:
            have = demos_on_disk(data_dir, task)
            if have < num_demos:
                raise RuntimeError(f"{task}: the expert produced only {have} of {num_demos} demos (its "
                                   f"success rate is in {data_dir}/{task}/manifest.json)")
            generated[task] = {"episodes": have}
        return generated
    for task in missing:
        info = generate_demos.generate_task(task, num_demos, data_dir, image_size,
                                            batch_size=min(batch_size, num_demos),
                                            seed_offset=seed_offset)
        if info["episodes"] < num_demos:
            raise RuntimeError(f"{task}: the expert produced only {info['episodes']} of {num_demos} "
                               f"demos ({100 * info['expert_success']:.0f}% of {info['tried']} seeds)")
        generated[task] = info
    return generated


def main(argv=None):
    """Generates missing demos, then trains -> experiments.train's TrainResult."""
    args, overrides = parse_args(argv)
    config = train_cli.make_config(args.config, overrides)
    if config.kind != KIND:
        raise ValueError(f"--config {args.config}: kind {config.kind!r}; unimanual pretraining trains "
                         f"kind {KIND!r} (experiments/configs/peract.py)")
    if not any(o.split("=", 1)[0].removeprefix("config.") == "data.max_episodes" for o in overrides):
        config = config.replace(data=dataclasses.replace(config.data, max_episodes=args.demos))
    tasks = resolve_tasks(args.tasks)
    ensure_demos(tasks, args.data, args.demos, args.image_size, args.gen_batch_size, args.seed_offset,
                 workers=args.demo_workers)
    args.tasks = ",".join(tasks)
    return train_cli.run(config, args)


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError, KeyError, RuntimeError) as e:
        sys.exit(f"error: {e}")
