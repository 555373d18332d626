"""Training-step speed and memory: the full jitted update (sample from the on-device buffer, SE(3)
augmentation, voxelisation, forward/backward, LAMB) of a model kind at a variant, per batch size and
precision.

    python -m benchmarks.train_speed                          # GPU: PerAct2 paper, batch 4 and 16, fp32 + bf16
    python -m benchmarks.train_speed --variant tiny --steps 20  # the CPU fallback (the default off GPU)
    python -m benchmarks.train_speed --kind peract --batch 4 --precision bfloat16 --out results.json

Each configuration (kind x variant x batch x precision) runs in its own subprocess, so peak memory
(`device.memory_stats()`, 'peak_bytes_in_use') is that configuration's alone and an out-of-memory batch
is reported, not fatal. `--kind` and `--variant` take comma-separated lists (one variant per kind, or one
for all), so a model and its baseline are timed in the same run:

    python -m benchmarks.train_speed --kind peract2,anybimanual --variant paper,paper+official \
        --batch 4 --precision bfloat16 --compile-together

`--compile-together` starts every configuration's subprocess at once (GPU memory allocated on demand,
not preallocated) so their compiles overlap (minutes each for the paper models), then lets them run
their timed steps one at a time in the order given, the others waiting idle. On a GPU, XLA's autotuning
(kernel timings taken while compiling) then runs beside the other compiles, which may steer it to other
kernels than a compile alone would: a same-run pair, not a replacement for the one-by-one figures.
Reported per configuration: the median step time over `--steps` timed steps after `--warmup` steps
(one update per jitted call, each call waited for), samples/s, peak device memory, the FLOPs of one
step from XLA's cost analysis of the compiled update (`compiled.cost_analysis()['flops']`: one
device's program, times the devices), the achieved FLOP/s and, on GPUs, its fraction of the devices'
`--peak-tflops` (H100 SXM dense bf16 ~ 800 TFLOP/s as measured here; DESIGN.md). The data are
synthetic demo samples with the real layout (6 cameras of `--image` pixels, uint8 rgb, float16
depth): the cost of a step does not depend on the pixel values.
Targets (issue 5): <= 0.1 s per step at batch 4 in bf16 and <= 20 GB (PerAct2 paper config, H100).

Data-parallel scaling (issue 11): `--devices 1,2,4,8` times every configuration on the first N local
devices (`train.num_devices`: the batch sharded over a 1-D mesh, the state replicated), with `--batch`
then the batch per device (global batch = batch x N), and prints a second table: samples/s, scaling
efficiency (samples/s over N x the samples/s on the fewest devices timed) and device 0's peak memory.
On a CPU, `XLA_FLAGS=--xla_force_host_platform_device_count=N` fakes the devices (a correctness run:
fake devices share the host's cores, so their "scaling" is not a speed-up).

    python -m benchmarks.train_speed --kind peract2,anybimanual --variant paper --batch 4 \
        --precision bfloat16 --devices 1,2
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from types import SimpleNamespace

import numpy as np

from anybimanual_jax import fileio

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG_DIR = os.path.join(REPO, "experiments", "configs")


def synthetic_datasets(num_samples: int, image: int, seed: int = 0) -> dict:
    """One task of `num_samples` one-keyframe episodes: cameras 2 m up looking down at the table."""
    rng = np.random.default_rng(seed)
    names = ["front", "overhead", "over_shoulder_left", "over_shoulder_right", "wrist_left",
             "wrist_right"]
    episodes = []
    for i in range(num_samples):
        depth = rng.uniform(1.0, 1.3, (2, 6, image, image)).astype(np.float16)
        pos = np.tile(np.array([0.2, 0.0, 2.0], np.float32), (2, 6, 1))
        actions = np.zeros((1, 2, 9), np.float32)
        actions[..., :3] = rng.uniform([-0.2, -0.4, 0.8], [0.6, 0.4, 1.2], (1, 2, 3))
        actions[..., 3] = 1.0
        arrays = dict(rgb=rng.integers(0, 256, (2, 6, image, image, 3), dtype=np.uint8), depth=depth,
                      camera_pos=pos, camera_mat=np.tile(np.eye(3, dtype=np.float32), (2, 6, 1, 1)),
                      proprio=rng.uniform(-1, 1, (2, 2, 4)).astype(np.float32), actions=actions)
        episodes.append(SimpleNamespace(arrays=arrays, instruction="benchmark instruction"))
    manifest = {"camera": {"names": names, "height": image, "width": image, "fovy": [60.0] * 6}}
    return {"benchmark": (episodes, manifest)}


def _fake_cache(width: int, max_len: int, texts=("benchmark instruction",)):
    """Random token embeddings (10 tokens each) for `texts`."""
    from anybimanual_jax import language
    texts = tuple(texts)
    mask = np.tile(np.arange(max_len)[None] < 10, (len(texts), 1))
    tokens = np.random.default_rng(0).normal(size=(len(texts), max_len, width)).astype(np.float32)
    return language.EmbeddingCache("benchmark", width, max_len, texts, tokens * mask[..., None], mask,
                                   np.zeros((len(texts), width), np.float32))


def _flops(compiled) -> float:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):      # older jax: one dict per computation
        cost = cost[0] if cost else {}
    return float((cost or {}).get("flops", float("nan")))


def run_one(kind: str, variant: str, batch: int, precision: str, steps: int, warmup: int,
            image: int, samples: int, before_timing=None, num_devices: int = 0) -> dict:
    """Compiles and times one configuration in this process -> a result dict. `batch` is the global
    batch; `num_devices` the devices of the data-parallel mesh (0: the config's). `before_timing`:
    called between the compile and the first step (e.g. to wait for the device to be free)."""
    import jax
    from anybimanual_jax.training import data as data_lib
    from anybimanual_jax.training import train as train_lib
    from experiments.configs import common

    config = common.apply_overrides(common.load_config(f"{CONFIG_DIR}/{kind}.py:{variant}"), [
        f"train.batch_size={batch}", f"model.dtype={precision}", "train.updates_per_call=1",
        f"train.num_steps={steps + warmup}", f"train.checkpoint_every={steps + warmup}"]
        + ([f"train.num_devices={num_devices}"] if num_devices else []))
    skills = train_lib.skill_texts(config)
    cache = _fake_cache(config.model.lang_dim, config.model.lang_len,
                        ("benchmark instruction",) + tuple(skills or ()))
    buffer = data_lib.build_buffer(synthetic_datasets(samples, image), cache, skill_texts=skills)
    mesh = train_lib.make_mesh(config.train.num_devices)
    train_lib.check_setup(config, buffer, mesh)
    buffer = jax.device_put(buffer, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    state = train_lib.create_state(config, buffer, mesh)
    jax.block_until_ready(state)
    fn = train_lib.update_fn(config, mesh, buffer)
    t0 = time.perf_counter()
    compiled = fn.lower(state, buffer).compile()
    compile_s = time.perf_counter() - t0
    flops = _flops(compiled) * mesh.size    # the cost analysis is of one device's (SPMD) program
    compiled_at = time.time()
    if before_timing is not None:
        before_timing()
    timed_from = time.time()
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        state, metrics = compiled(state, buffer)
        jax.block_until_ready((state, metrics))
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    loss = float(np.asarray(metrics["loss"])[-1])
    device = jax.local_devices()[0]
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    peak = (stats or {}).get("peak_bytes_in_use")
    step = statistics.median(times)
    return dict(kind=kind, variant=variant, batch=batch, precision=precision, image=image,
                devices=mesh.size, device=device.device_kind, platform=device.platform,
                step_s=step, step_s_min=min(times), step_s_max=max(times), steps_timed=len(times),
                samples_per_s=batch / step, peak_bytes=peak, flops_per_step=flops,
                achieved_flops=flops / step, compile_s=compile_s, final_loss=loss,
                compiled_at=compiled_at, timed_from=timed_from, timed_to=time.time(),
                params=int(sum(x.size for x in jax.tree_util.tree_leaves(state.params))))


COMPILED = "COMPILED"   # a --wait worker's line once it has compiled; it then waits for one on stdin


def _wait_for_turn() -> None:
    print(COMPILED, flush=True)
    sys.stdin.readline()


def _worker(args) -> None:
    try:
        result = run_one(args.kind, args.variant, int(args.batch), args.precision, args.steps,
                         args.warmup, args.image, args.samples,
                         _wait_for_turn if args.wait else None, args.worker_devices)
    except Exception as e:  # report OOM and friends as a result, not a crash of the sweep
        result = dict(kind=args.kind, variant=args.variant, batch=int(args.batch),
                      precision=args.precision, devices=args.worker_devices or None,
                      error=f"{type(e).__name__}: {str(e)[:500]}")
    print("RESULT " + json.dumps(result), flush=True)


def _table(results, peak_tflops: float) -> str:
    lines = ["| kind | variant | batch | precision | step (s, median) | samples/s | peak mem (GB) | "
             "GFLOP/step | TFLOP/s | of peak | compile (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        if "error" in r:
            lines.append(f"| {r['kind']} | {r['variant']} | {r['batch']} | {r['precision']} | "
                         f"failed: {r['error'][:80]} | | | | | | |")
            continue
        peak = "n/a" if r["peak_bytes"] is None else f"{r['peak_bytes'] / 1e9:.2f}"
        peak_flops = peak_tflops * 1e12 * r.get("devices", 1)
        frac = f"{100 * r['achieved_flops'] / peak_flops:.1f}%" if r["platform"] == "gpu" else "n/a"
        lines.append(f"| {r['kind']} | {r['variant']} | {r['batch']} | {r['precision']} | "
                     f"{r['step_s']:.4f} | {r['samples_per_s']:.1f} | {peak} | "
                     f"{r['flops_per_step'] / 1e9:.4g} | {r['achieved_flops'] / 1e12:.4g} | {frac} | "
                     f"{r['compile_s']:.1f} |")
    return "\n".join(lines)


def _scaling_table(results) -> str:
    """Samples/s and scaling efficiency per configuration over its device counts (issue 11)."""
    lines = ["| kind | variant | precision | batch / device | devices | global batch | samples/s | "
             "scaling efficiency | peak mem, device 0 (GB) | final loss |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    ok = [r for r in results if "error" not in r]
    for r in results:
        if "error" in r:
            lines.append(f"| {r['kind']} | {r['variant']} | {r['precision']} | | {r.get('devices')} | "
                         f"{r['batch']} | failed: {r['error'][:80]} | | | |")
            continue
        per_device = r["batch"] // r["devices"]
        same = [o for o in ok if (o["kind"], o["variant"], o["precision"], o["batch"] // o["devices"])
                == (r["kind"], r["variant"], r["precision"], per_device)]
        base = min(same, key=lambda o: o["devices"])
        eff = r["samples_per_s"] / (r["devices"] / base["devices"] * base["samples_per_s"])
        peak = "n/a" if r["peak_bytes"] is None else f"{r['peak_bytes'] / 1e9:.2f}"
        lines.append(f"| {r['kind']} | {r['variant']} | {r['precision']} | {per_device} | {r['devices']} | "
                     f"{r['batch']} | {r['samples_per_s']:.1f} | {100 * eff:.0f}% | {peak} | "
                     f"{r['final_loss']:.4g} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kind", default="peract2", help="comma-separated model kinds: config files of "
                        "experiments/configs (peract, peract2, peract_lf, anybimanual)")
    parser.add_argument("--variant", default=None, help="comma-separated config variants, one per kind "
                        "or one for all (default: paper on GPU, tiny elsewhere)")
    parser.add_argument("--compile-together", action="store_true",
                        help="compile every configuration at once, then time them one at a time")
    parser.add_argument("--batch", default="4,16", help="comma-separated global batch sizes (per "
                        "device with --devices)")
    parser.add_argument("--devices", default=None, help="comma-separated device counts for data-"
                        "parallel scaling runs (default: the config's train.num_devices, all devices)")
    parser.add_argument("--worker-devices", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--precision", default="float32,bfloat16", help="comma-separated model.dtype values")
    parser.add_argument("--steps", type=int, default=20, help="timed steps (median reported)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps after compiling")
    parser.add_argument("--image", type=int, default=None, help="camera image size (default 128; tiny 16)")
    parser.add_argument("--samples", type=int, default=64, help="samples in the synthetic buffer")
    parser.add_argument("--peak-tflops", type=float, default=800.0, help="device peak for the fraction")
    parser.add_argument("--out", default=None, help="also write the results as JSON here")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--wait", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--table", default=None, help="only print the table of a results JSON file")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.warmup < 0:
        parser.error("--steps must be >= 1 and --warmup >= 0")
    try:
        device_counts = [int(n) for n in args.devices.split(",")] if args.devices else [0]
    except ValueError:
        parser.error(f"--devices: comma-separated device counts, got {args.devices!r}")
    if args.devices and min(device_counts) < 1:
        parser.error(f"--devices: counts must be >= 1, got {args.devices!r}")

    if args.table:
        with open(args.table) as f:
            return print(_table(json.load(f), args.peak_tflops))
    import jax
    if args.variant is None:
        args.variant = "paper" if jax.default_backend() == "gpu" else "tiny"
    kinds, variants = args.kind.split(","), args.variant.split(",")
    if len(variants) not in (1, len(kinds)):
        parser.error(f"--variant: give one variant or one per kind ({len(kinds)}), got {len(variants)}")
    variants = variants * len(kinds) if len(variants) == 1 else variants
    if args.image is None:
        args.image = 16 if all(v == "tiny" for v in variants) else 128
    if args.worker:
        return _worker(args)
    if args.devices and max(device_counts) > jax.device_count():
        parser.error(f"--devices {args.devices}: only {jax.device_count()} devices exist")
    # (kind, variant, global batch, precision, devices; 0 = the config's)
    configs = [(k, v, int(b) * max(n, 1), p, n) for k, v in zip(kinds, variants)
               for b in args.batch.split(",") for p in args.precision.split(",") for n in device_counts]
    print(f"{args.kind}/{args.variant} on {jax.devices()[0].device_kind} x {jax.device_count()} "
          f"({jax.default_backend()}), images 6 x {args.image}^2, {args.steps} timed steps"
          + (", compiled together" if args.compile_together else ""))
    results = []

    def record(result):
        results.append(result)
        print(json.dumps(result), flush=True)
        if args.out:  # after every configuration: a sweep cut short keeps what it measured
            fileio.atomic_write_text(args.out, json.dumps(results, indent=1))

    runs = _run_together if args.compile_together else _run_one_by_one
    runs(configs, args, record)
    print(_table(results, args.peak_tflops))
    if args.devices:
        print("\n" + _scaling_table(results))


def _worker_command(config, args) -> list:
    kind, variant, batch, precision, devices = config
    return [sys.executable, "-m", "benchmarks.train_speed", "--worker", "--kind", kind,
            "--variant", variant, "--batch", str(batch), "--precision", precision,
            "--worker-devices", str(devices),
            "--steps", str(args.steps), "--warmup", str(args.warmup), "--image", str(args.image),
            "--samples", str(args.samples)]


def _parse_result(config, stdout: str, returncode, stderr: str) -> dict:
    """The worker's RESULT line, or an error record with the last line of its stderr."""
    kind, variant, batch, precision, devices = config
    found = [l for l in stdout.splitlines() if l.startswith("RESULT ")]
    return json.loads(found[-1][7:]) if found else dict(
        kind=kind, variant=variant, batch=batch, precision=precision, devices=devices or None,
        error=f"worker exited {returncode}: {stderr.strip().splitlines()[-1:]}")


def _run_one_by_one(configs, args, record) -> None:
    for config in configs:
        proc = subprocess.run(_worker_command(config, args), capture_output=True, text=True, cwd=REPO)
        record(_parse_result(config, proc.stdout, proc.returncode, proc.stderr))


def _run_together(configs, args, record) -> None:
    env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}   # the workers share the device
    with tempfile.TemporaryDirectory() as tmp:
        procs = []
        for i, config in enumerate(configs):
            stderr = open(os.path.join(tmp, f"stderr{i}"), "w+")
            procs.append((config, stderr, subprocess.Popen(
                _worker_command(config, args) + ["--wait"], cwd=REPO, env=env, text=True,
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=stderr)))
        before = []     # each worker's output up to COMPILED (all of it when it failed before)
        for _, _, proc in procs:       # every compile done (or the worker gone) before any timing
            lines = []
            for line in proc.stdout:
                if line.strip() == COMPILED:
                    break
                lines.append(line)
            before.append("".join(lines))
        for (config, stderr, proc), head in zip(procs, before):
            try:
                proc.stdin.write("go\n")
                proc.stdin.flush()
            except BrokenPipeError:    # it has exited (its RESULT says why)
                pass
            stdout, _ = proc.communicate()
            stdout = head + stdout
            stderr.seek(0)
            record(_parse_result(config, stdout, proc.returncode, stderr.read()))
            stderr.close()


if __name__ == "__main__":
    main()
