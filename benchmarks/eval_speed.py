"""Evaluation throughput: episodes/minute of the policy-in-the-loop rollout, and the full protocol time.

    python -m benchmarks.eval_speed --config experiments/configs/peract2.py:small [--tasks all]
        [--batch 50] [--image-size 128] [--max-steps 25] [--episodes 100] [--repeats 2]
        [--compile-workers 1] [--compile-only] [--json summary.json]

For each task: the config's model with freshly initialised parameters (the speed does not depend on
the weights) and random instruction embeddings drives `--batch` episodes through one jitted rollout
(envs.rollout: render six cameras -> voxelise -> policy -> env.step, `--max-steps` keyframes; a
`lax.scan` always runs the whole budget, so the time is that of full-length episodes). Reports the
compile time (`--compile-workers` tasks compiled at once), the first call of every task (the
protocol as a user runs it: `wall_s` is the time from the first compile to the last task's first
batch, compiles included), then the best of `--repeats` more calls per batch (the first call when
0), episodes/minute, and the protocol time = sum over tasks of ceil(episodes / batch) batches
(compiles excluded). Prints a Markdown table and one JSON line.

With JAX's persistent compilation cache on (`JAX_COMPILATION_CACHE_DIR=DIR`), a second run loads
the compiled rollouts instead of compiling them; `--compile-only` only fills the cache.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from anybimanual_jax import evaluation
from anybimanual_jax import fileio
from anybimanual_jax.models import skill_manager
from anybimanual_jax import compile_pool
from experiments import evaluate
from experiments.configs import common


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True, help="path.py:variant")
    p.add_argument("--tasks", default="all")
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--episodes", type=int, default=100, help="episodes per task of the protocol")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--max-steps", type=int, default=25)
    p.add_argument("--repeats", type=int, default=2, help="timed calls after the first (0: the first)")
    p.add_argument("--compile-workers", type=int, default=1, help="tasks compiled at once (threads)")
    p.add_argument("--compile-only", action="store_true",
                   help="compile (into the persistent cache, if on) and stop")
    p.add_argument("--json", default=None, help="also write the summary to this JSON file")
    args = p.parse_args(argv)
    config = common.load_config(args.config)
    tasks = evaluate.select_tasks(args.tasks, config)
    m = config.model
    texts = evaluate.skill_texts(config)
    bank = None
    if texts:
        bank = skill_manager.random_skill_bank(jax.random.key(1), len(texts), m.lang_len, m.lang_dim)
    params = evaluate.init_params(config, bank)
    seeds = jnp.asarray(evaluation.evaluation_seeds(args.batch), jnp.int32)

    def compile_task(task):
        env = evaluate.make_env(task, config, (args.image_size, args.image_size), args.max_steps)
        nv = env.num_variations
        tokens = jax.random.normal(jax.random.key(2), (nv, m.lang_len, m.lang_dim))
        mask = jnp.ones((nv, m.lang_len), bool)
        policy = evaluate.model_policy(config, params, tokens, mask, env.acting_arm, bank)
        return evaluation.make_runner(env, policy).compile(args.batch)

    start = time.perf_counter()
    compiled = compile_pool.build_all({t: functools.partial(compile_task, t) for t in tasks},
                                      args.compile_workers)
    compile_wall = time.perf_counter() - start
    print(f"compiled {len(tasks)} task(s) in {compile_wall:.1f} s", flush=True)
    if args.compile_only:
        return {"config": args.config, "tasks": {t: s for t, (_, s) in compiled.items()},
                "compile_wall_s": compile_wall}
    first, keyframes = {}, {}
    for task, (run, _) in compiled.items():   # the protocol as a user runs it: one call per task
        t0 = time.perf_counter()
        keyframes[task] = int(jax.block_until_ready(run(seeds))["keyframes"])
        first[task] = time.perf_counter() - t0
    wall = time.perf_counter() - start
    rows = []
    for task, (run, compile_s) in compiled.items():
        # The batch runs the whole budget unless every episode succeeds.
        best = first[task] if args.repeats <= 0 else float("inf")
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(run(seeds))
            best = min(best, time.perf_counter() - t0)
        batches = math.ceil(args.episodes / args.batch)
        kf = keyframes[task]
        rows.append({"task": task, "compile_s": compile_s, "first_s": first[task], "batch_s": best,
                     "episodes_per_min": 60 * args.batch / best,
                     "keyframes": kf, "keyframes_per_s": args.batch * kf / best,
                     "protocol_s": batches * best})
        print(f"{task}: compile {compile_s:.1f} s, first call {first[task]:.2f} s, {best:.2f} s per "
              f"batch of {args.batch}", flush=True)
    total = sum(r["protocol_s"] for r in rows)
    device = jax.devices()[0].device_kind
    print(f"\n{args.config}, {device}, batch {args.batch}, {args.image_size}px, {args.max_steps} keyframes\n")
    print("| task | compile s | s / batch | episodes / min | keyframes / s |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['task']} | {r['compile_s']:.1f} | {r['batch_s']:.2f} | {r['episodes_per_min']:.0f} | "
              f"{r['keyframes_per_s']:.0f} |")
    print(f"\nprotocol ({len(tasks)} tasks x {args.episodes} episodes x {args.max_steps} keyframes, "
          f"compiles excluded): {total:.0f} s = {total / 60:.1f} min; compiles {compile_wall:.0f} s; "
          f"from the first compile to the last first batch {wall:.0f} s = {wall / 60:.1f} min")
    summary = {"config": args.config, "device": device, "batch": args.batch,
               "image_size": args.image_size, "max_steps": args.max_steps,
               "episodes": args.episodes, "tasks": rows, "protocol_s": total,
               "compile_wall_s": compile_wall, "wall_s": wall,
               "compile_workers": args.compile_workers,
               "compilation_cache": jax.config.jax_compilation_cache_dir,
               "params": int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(params)))}
    print(json.dumps(summary))
    if args.json:
        fileio.atomic_write_text(args.json, json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
