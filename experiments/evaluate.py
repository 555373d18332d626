"""Evaluate a trained run in the simulator: B episodes in parallel per task, the policy in the loop.

    python -m experiments.evaluate --run runs/peract2_small [--tasks all|a,b] [--episodes 100]
        [--batch 50] [--step latest|N] [--videos 2] [--out DIR] [--data data/demos] [--lang data/lang]

  --run       a training run directory (config.json + checkpoints/, written by experiments.train).
  --tasks     `all` (every registered task of the model's kind: bimanual for bimanual kinds, unimanual
              for 'peract'), a comma-separated list, or (default) the tasks the run was trained on.
  --episodes  episodes per task (seeds evaluation.EVAL_SEED_OFFSET + 0 .. N-1, disjoint from demo seeds).
  --batch     episodes run in parallel (one compiled rollout per task; the last batch is padded).
  --step      which checkpoint: `latest` (default) or a step number.
  --max-steps keyframe budget per episode (default: the task's, 25); episodes stop at success.
  --videos K  record the first K episodes of each task (K <= --batch; K = --batch records the first
              batch itself, a smaller K re-runs those K episodes recorded): six-camera GIFs, a voxel-grid + translation
              heatmap figure of the first frame for both arms, and introspection arrays (skill weights,
              entropies, voxel masks of models that return them) for experiments.plots.
  --data      demo root the run was trained on: the eval cameras then get the demos' image size
              (otherwise --image-size).
  --out       output directory (default RUN/eval/step_N).
  --compile-workers N  tasks whose rollouts compile at once (threads; default 1). Compiling dominates
              a short evaluation (one MJX rollout per task, minutes each on a GPU host), and XLA
              compiles in parallel on a many-core host. The rollouts are compiled from the run's
              config alone (`compile_rollouts`; the parameters are bound after), so a caller can
              compile them while the run trains: experiments.reproduce does.

Everything that can be checked is checked before anything is compiled: the run's config.json, the
checkpoint (present, complete, parameter shapes matching the config, or a `--config` given here), the
tasks and the language embeddings of every instruction (texts missing from the cache are encoded on
the CPU).

Outputs in --out: results.md / results.csv / results.json (per task: successes, episodes, success
rate and 95% Wilson interval; the groups Long / Generalized / Sync and the average over tasks),
episodes.jsonl (task, seed, variation, steps, success per episode), eval_info.json (run, step, kind,
tasks, settings, device, seconds per task), videos/<task>_seed<S>.gif, figures/<task>_heatmap.png,
introspection/<task>.npz (see `record_task`). While it runs, each finished task's episodes are in
tasks/<task>.json: an evaluation cut short (a crash, a device call's time limit) and run again with the
same settings resumes after its last finished task. The folder stays when results.json is written, so
the tasks can also be evaluated in groups (one `--tasks` group per device call, into the same --out):
a later evaluation of more tasks reuses the finished ones and compiles only the rest.
"""
from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
import sys
import time
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

import envs
from anybimanual_jax import compile_pool
from anybimanual_jax import evaluation
from anybimanual_jax import fileio
from anybimanual_jax import language
from anybimanual_jax.models import config as config_lib
from anybimanual_jax.models import peract
from anybimanual_jax.training import data as data_lib
from anybimanual_jax.training import train as train_lib
from envs import demos

RESULTS_FILE = "results.json"
INFO_FILE = "eval_info.json"


# ---------------------------------------------------------------------------------------------------
# The run: config and checkpoint, checked before compiling
# ---------------------------------------------------------------------------------------------------
def parse_step(text) -> Optional[int]:
    if text is None or text == "latest":
        return None
    try:
        step = int(text)
    except (TypeError, ValueError):
        raise ValueError(f"--step must be 'latest' or a step number, got {text!r}") from None
    if step < 0:
        raise ValueError(f"--step must be >= 0, got {step}")
    return step


def check_run(run_dir: str, step: Optional[int] = None,
              config: Optional[train_lib.ExperimentConfig] = None):
    """Cheap checks of a run directory -> (stored config, step). Raises FileNotFoundError /
    ValueError naming the file or field: no config.json, unreadable config, no checkpoints, the
    step missing, a checkpoint directory without its orbax metadata, or (with `config`) a config
    whose kind / arm / model fields differ from the run's."""
    if not os.path.isdir(run_dir):
        raise FileNotFoundError(f"--run {run_dir!r} is not a directory")
    stored = train_lib.read_config(run_dir)
    if config is not None:
        diff = [d for d in train_lib.config_diff(stored, config, ignore=train_lib.EXECUTION_FIELDS)
                if d[0] in ("kind", "arm") or d[0].startswith("model.")]
        if diff:
            name, have, want = diff[0]
            raise ValueError(f"{os.path.join(run_dir, train_lib.CONFIG_FILE)} has {name}={have!r} but "
                             f"the given config has {name}={want!r}")
    ckpt_dir = os.path.join(run_dir, train_lib.CHECKPOINT_DIR)
    if not os.path.isdir(ckpt_dir):
        raise FileNotFoundError(f"{ckpt_dir}: no checkpoints directory (train the run first)")
    steps = sorted(int(d) for d in os.listdir(ckpt_dir)
                   if d.isdigit() and os.path.isdir(os.path.join(ckpt_dir, d)))
    if not steps:
        raise FileNotFoundError(f"{ckpt_dir}: no complete checkpoint (no step directories)")
    step = steps[-1] if step is None else step
    if step not in steps:
        raise FileNotFoundError(f"{ckpt_dir}: no checkpoint at step {step} (have {steps})")
    step_dir = os.path.join(ckpt_dir, str(step))
    item_dir = os.path.join(step_dir, "default")
    if not os.path.isfile(os.path.join(step_dir, "_CHECKPOINT_METADATA")) or not (
            os.path.isdir(item_dir) and os.listdir(item_dir)):
        raise ValueError(f"{step_dir}: incomplete checkpoint (no _CHECKPOINT_METADATA or empty "
                         f"'default' item); delete it or pick another --step (have {steps})")
    return stored, step


def load_run(run_dir: str, step: Optional[int] = None,
             config: Optional[train_lib.ExperimentConfig] = None):
    """-> (config, step, params); all checks of `check_run`, then the parameter shapes against the
    config (orbax metadata, before restoring), then the restore."""
    stored, step = check_run(run_dir, step, config)
    step_dir = os.path.join(run_dir, train_lib.CHECKPOINT_DIR, str(step))
    try:
        config, params = train_lib.load_checkpoint(run_dir, config, step)
    except ValueError as e:   # parameter shape mismatch (names the parameter)
        raise ValueError(f"{step_dir} does not match {os.path.join(run_dir, train_lib.CONFIG_FILE)}: "
                         f"{e}") from None
    except FileNotFoundError:
        raise
    except Exception as e:    # orbax: missing / truncated array files
        raise ValueError(f"{step_dir}: incomplete or unreadable checkpoint "
                         f"({type(e).__name__}: {str(e)[:300]})") from None
    return config, step, params


# ---------------------------------------------------------------------------------------------------
# The model as a test-time policy (any registered kind)
# ---------------------------------------------------------------------------------------------------
def voxel_spec(config: train_lib.ExperimentConfig) -> evaluation.VoxelSpec:
    m = config.model
    return evaluation.VoxelSpec(bounds=tuple(config.data.bounds), voxel_size=m.voxel_size,
                                rotation_resolution=360 // m.num_rotation_bins, cameras=None)


def is_bimanual(config) -> bool:
    return train_lib.MODEL_KINDS[config.kind].bimanual


def _test_inputs(obs: config_lib.Observation, config, skill_bank=None):
    """The kind's apply arguments at test time: `kind.inputs` on a batch whose targets are dummies;
    teacher-forced actions (an `Action` argument, e.g. PerAct-LF's leader action) become None so the
    model uses its own prediction."""
    kind = train_lib.MODEL_KINDS[config.kind]
    b = obs.voxels.shape[0]
    if not kind.bimanual:   # the policy passes one arm's proprio; kinds index the [right | left] layout
        low, arm = config.model.low_dim, config_lib.ARM_NAMES.index(config.arm)
        full = jnp.zeros((b, 2 * low), obs.proprio.dtype).at[:, arm * low:(arm + 1) * low].set(
            obs.proprio)
        obs = obs._replace(proprio=full)
    zeros = lambda *s: jnp.zeros(s, jnp.int32)
    dummy = config_lib.Action(zeros(2, b, 3), zeros(2, b, 3), zeros(2, b), zeros(2, b))
    fields = dict(obs=obs, action=dummy, task_id=zeros(b), index=zeros(b))
    if "skill_bank" in data_lib.Batch._fields:
        fields["skill_bank"] = skill_bank
    batch = data_lib.Batch(**fields)
    args, _ = kind.inputs(batch, config)
    return tuple(None if isinstance(a, config_lib.Action) else a for a in args)


def _split_raw(raw, config):
    q, _ = train_lib.MODEL_KINDS[config.kind].outputs(raw, config)
    aux = raw[1] if isinstance(raw, tuple) and len(raw) == 2 and isinstance(raw[1], dict) else {}
    return q, aux


def make_predict(config, skill_bank=None):
    """`(params, Observation) -> QOutputs` ([2, B, ...] bimanual, [B, ...] unimanual), deterministic.
    `skill_bank`: the primitives of kinds with a skill bank (`task_language`)."""
    module = train_lib.build_model(config)

    def predict(params, obs):
        raw = module.apply({"params": params}, *_test_inputs(obs, config, skill_bank),
                           deterministic=True)
        return _split_raw(raw, config)[0]

    return predict


def _is_aligner(module, method_name) -> bool:
    return type(module).__name__ == "VisualAligner" and method_name == "__call__"


def make_introspect(config, skill_bank=None):
    """`(params, Observation) -> (QOutputs, aux dict, masks or None)`: the model's aux outputs (e.g.
    AnyBimanual's skill weights and entropies) and the visual aligner's (m_right, m_left) masks
    [2, B, N, C] captured from the module tree (None for models without one)."""
    module = train_lib.build_model(config)

    def introspect(params, obs):
        raw, state = module.apply({"params": params}, *_test_inputs(obs, config, skill_bank),
                                  deterministic=True, capture_intermediates=_is_aligner,
                                  mutable=["intermediates"])
        q, aux = _split_raw(raw, config)
        masks = None
        for _, value in jax.tree_util.tree_flatten_with_path(
                state.get("intermediates", {}), is_leaf=lambda x: isinstance(x, tuple))[0]:
            if isinstance(value, tuple) and len(value) == 1 and isinstance(value[0], tuple):
                value = value[0]     # flax stores each captured call's output in a 1-tuple
            if isinstance(value, tuple) and len(value) == 2:
                masks = jnp.stack([jnp.asarray(v, jnp.float32) for v in value])
                break
        return q, aux, masks

    return introspect


def model_policy(config, params, lang_tokens, lang_mask, acting_arm: Optional[int] = None,
                 skill_bank=None):
    """The run's model as an `envs.rollout` policy (greedy actions; a unimanual kind drives
    `acting_arm`, by default its config's arm)."""
    if is_bimanual(config):
        acting_arm = None
    elif acting_arm is None:
        acting_arm = config_lib.ARM_NAMES.index(config.arm)
    return evaluation.model_policy(make_predict(config, skill_bank), params, voxel_spec(config),
                                   lang_tokens, lang_mask, acting_arm=acting_arm)


# ---------------------------------------------------------------------------------------------------
# Tasks, envs, language
# ---------------------------------------------------------------------------------------------------
def select_tasks(spec: Optional[str], config) -> list[str]:
    known = envs.ALL_BIMANUAL_TASKS if is_bimanual(config) else envs.ALL_UNIMANUAL_TASKS
    if spec is None:
        tasks = list(config.data.tasks) or list(known)
    elif spec == "all":
        tasks = list(known)
    else:
        tasks = [t.strip() for t in spec.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in known]
    if unknown:
        kind = "bimanual" if is_bimanual(config) else "unimanual"
        raise ValueError(f"--tasks: {unknown} are not registered {kind} tasks (kind "
                         f"{config.kind!r}); known: {list(known)}")
    if not tasks:
        raise ValueError("--tasks: no tasks to evaluate")
    return tasks


def image_size(data_dir: Optional[str], tasks, default: int) -> tuple[int, int]:
    """The demos' image size (the first task with a manifest under data_dir), else (default, default)."""
    if data_dir:
        for task in tasks:
            try:
                cam = demos.read_manifest(os.path.join(data_dir, task))["camera"]
            except (FileNotFoundError, ValueError):
                continue
            return int(cam["height"]), int(cam["width"])
    return default, default


def make_env(task: str, config, size: tuple[int, int], max_steps: Optional[int] = None):
    overrides = dict(camera={"names": tuple(config.data.cameras), "height": size[0],
                             "width": size[1]}, episode_length=max_steps)
    if envs.REGISTRY[task].kind == "unimanual":
        overrides["acting_arm"] = config.arm
    return envs.load(task, **overrides)


def embed_texts(texts, config, lang_dir: str, encoder: str = "minilm") -> dict:
    """{text: (tokens [L, D], mask [L])} from the cache at lang_dir; texts the cache lacks (or all,
    without a cache) are encoded on the CPU (not written back to the cache)."""
    m = config.model
    wanted = list(dict.fromkeys(texts))
    path = language.cache_path(lang_dir, encoder)
    caches, missing = [], wanted
    if path.exists():
        cache = language.EmbeddingCache.load(path)
        if (cache.max_len, cache.width) != (m.lang_len, m.lang_dim):
            raise ValueError(f"language cache {path} has tokens {cache.max_len} x {cache.width} but "
                             f"the run has model.lang_len={m.lang_len}, model.lang_dim={m.lang_dim}")
        caches.append(cache)
        missing = [t for t in wanted if t not in cache.texts]
    if missing:
        print(f"encoding {len(missing)} text(s) missing from {path} ({encoder}, CPU)")
        with jax.default_device(jax.devices("cpu")[0]):
            extra = language.EmbeddingCache.build(language.load_encoder(encoder), missing)
        extra.check(width=m.lang_dim, max_len=m.lang_len)
        caches.append(extra)
    out = {}
    for text in wanted:
        cache = next(c for c in caches if text in c.texts)
        tokens, mask, _ = cache.lookup([text])
        out[text] = (tokens[0], mask[0])
    return out


def skill_texts(config) -> Optional[tuple]:
    """The skill-bank texts the run's kind needs (None for kinds without a skill bank)."""
    fn = getattr(train_lib, "skill_texts", None)
    return None if fn is None else fn(config)


def task_language(tasks, config, lang_dir: str, encoder: str = "minilm"):
    """-> ({task: (tokens [num_variations, L, D], mask [num_variations, L])}, skill bank or None)."""
    texts = {t: list(envs.instructions(t)) for t in tasks}
    skills = skill_texts(config)
    table = embed_texts([x for ts in texts.values() for x in ts] + list(skills or ()), config,
                        lang_dir, encoder)
    stack = lambda ts: (np.stack([table[t][0] for t in ts]), np.stack([table[t][1] for t in ts]))
    bank = None
    if skills:
        from anybimanual_jax.models import skill_manager
        bank = skill_manager.SkillBank(*(jnp.asarray(x) for x in stack(skills)))
    return {task: stack(ts) for task, ts in texts.items()}, bank


# ---------------------------------------------------------------------------------------------------
# Recording chosen episodes: GIFs, heatmap figure, introspection arrays
# ---------------------------------------------------------------------------------------------------
def record_first_batch(env, policy, batch: int, num_episodes: int,
                       seed_offset: int = evaluation.EVAL_SEED_OFFSET):
    """Runs the first batch of evaluation episodes with the observations recorded -> (records, rollout
    dict with obs [T+1, B, ...]). The same seeds and policy as `evaluation.evaluate_task` (so the
    same outcomes); the rest of the episodes then run without recording (`seed_offset + batch`)."""
    from envs import rollout as rollout_lib

    n = min(batch, num_episodes)
    seeds = evaluation.evaluation_seeds(n, seed_offset)
    padded = np.concatenate([seeds, np.full(batch - n, seeds[-1])])
    run = jax.jit(lambda policy, keys, var: rollout_lib.rollout(env, policy, keys, var,
                                                                record_obs=True))
    keys = jax.vmap(jax.random.key)(jnp.asarray(padded, jnp.uint32))
    out = jax.device_get(run(evaluation.as_pytree_policy(policy), keys,
                             jnp.asarray(padded % env.num_variations, jnp.int32)))
    records = [evaluation.EpisodeRecord(env.name, int(s), int(s % env.num_variations),
                                        int(out["steps"][b]), bool(out["success"][b]))
               for b, s in enumerate(seeds)]
    return records, out


def record_task(env, config, params, rollout_out: dict, records, lang, out_dir: str,
                skill_bank=None) -> dict:
    """Writes, for the recorded episodes `records` (the first len(records) of `rollout_out`):
      videos/<task>_seed<S>.gif        six cameras, one frame per keyframe (until success or budget)
      figures/<task>_heatmap.png       voxel grid + each arm's translation heatmap, first frame of the
                                       first episode
      introspection/<task>.npz         seeds, variations, steps, success [K]; greedy translation
                                       index [T+1, A, K, 3]; and when the model returns them
                                       skill_weights [T+1, 2, K, S], entropy [T+1, 2, K],
                                       masks [2, N, C] (float16, first frame of the first episode)
    Returns {'videos': [...], 'figure': path, 'introspection': path}."""
    from anybimanual_jax import visualization

    k = len(records)
    obs = jax.tree_util.tree_map(lambda x: x[:, :k], rollout_out["obs"])
    seeds = np.array([r.seed for r in records])
    variations = np.array([r.variation for r in records])
    steps = np.array([r.steps for r in records])
    success = np.array([r.success for r in records])
    files = {"videos": []}
    for b, seed in enumerate(seeds):
        path = os.path.join(out_dir, "videos", f"{env.name}_seed{int(seed)}.gif")
        files["videos"].append(visualization.camera_video(obs["rgb"][:steps[b] + 1, b], path))

    spec = voxel_spec(config)
    introspect = make_introspect(config, skill_bank)
    tokens, mask = (jnp.asarray(x) for x in lang)
    bimanual = is_bimanual(config)
    arm = config_lib.ARM_NAMES.index(config.arm)

    @jax.jit
    def frame(params, frame_obs, var):
        voxels = jax.vmap(lambda o: evaluation.voxelize_observation(o, spec))(frame_obs)
        proprio = frame_obs["proprio"]
        proprio = proprio.reshape(proprio.shape[0], -1) if bimanual else proprio[:, arm]
        model_obs = config_lib.Observation(voxels, proprio, tokens[var], mask[var])
        q, aux, masks = introspect(params, model_obs)
        if not bimanual:
            q = jax.tree_util.tree_map(lambda x: x[None], q)
        greedy = peract.greedy_action(q)
        keep = {k: aux[k] for k in ("skill_weights", "entropy") if k in aux}
        return voxels[0], q.translation[:, 0], greedy.translation_index, keep, masks

    per_frame = {"translation_index": []}
    first = None
    for t in range(obs["rgb"].shape[0]):
        frame_obs = {k: jnp.asarray(obs[k][t]) for k in ("points", "rgb", "valid", "proprio")}
        voxels, logits, index, keep, masks = jax.device_get(
            frame(params, frame_obs, jnp.asarray(variations, jnp.int32)))
        if t == 0:
            first = (voxels, logits, masks)
        per_frame["translation_index"].append(index)
        for k, v in keep.items():
            per_frame.setdefault(k, []).append(v)
    voxels, logits, masks = first
    names = config_lib.ARM_NAMES if bimanual else (config.arm,)
    files["figure"] = visualization.heatmap_figure(
        voxels, logits, os.path.join(out_dir, "figures", f"{env.name}_heatmap.png"), arm_names=names)
    arrays = dict(seeds=seeds, variations=variations, steps=steps, success=success,
                  arms=np.array(names))
    arrays.update({k: np.stack(v) for k, v in per_frame.items()})
    if masks is not None:
        arrays["masks"] = np.asarray(masks[:, 0], np.float16)
    path = os.path.join(out_dir, "introspection", f"{env.name}.npz")
    files["introspection"] = str(fileio.atomic_write(path, lambda f: np.savez(f, **arrays)))
    return files


# ---------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------
def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[1:]))
    parser.add_argument("--run", required=True, help="training run directory")
    parser.add_argument("--tasks", default=None, help="'all' or comma-separated (default: the run's)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--batch", type=int, default=50)
    parser.add_argument("--step", default="latest")
    parser.add_argument("--max-steps", type=int, default=None, help="keyframe budget (default 25)")
    parser.add_argument("--videos", type=int, default=0, help="episodes per task to record")
    parser.add_argument("--data", default=None, help="demo root (image size of the eval cameras)")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--lang", default=language.DEFAULT_CACHE_DIR)
    parser.add_argument("--encoder", default="minilm")
    parser.add_argument("--config", default=None,
                        help="optional path.py:variant the run must match (kind, arm, model fields)")
    parser.add_argument("--out", default=None, help="output directory (default RUN/eval/step_N)")
    parser.add_argument("--compile-workers", type=int, default=1,
                        help="tasks whose rollouts compile at once (threads)")
    args = parser.parse_args(argv)
    for name in ("episodes", "batch", "image_size", "compile_workers"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.videos < 0 or (args.max_steps is not None and args.max_steps < 1):
        parser.error("--videos must be >= 0 and --max-steps >= 1")
    return args


def default_out(run_dir: str, step: int) -> str:
    return os.path.join(run_dir, "eval", f"step_{step}")


class CompiledRollouts(NamedTuple):
    """Every task's rollout compiled for a config's parameter shapes (`compile_rollouts`)."""
    signature: tuple          # `eval_signature` of the config they were compiled for
    settings: tuple           # (batch, max_steps, image size)
    runners: dict             # {task: evaluation.Runner, its policy's parameters abstract}


def eval_signature(config) -> tuple:
    """What a rollout's program depends on in a run's config (not the training schedule or data)."""
    return (config.kind, config.arm, config.model, config.anybimanual, tuple(config.data.cameras),
            tuple(config.data.bounds))


def init_params(config, skill_bank=None, abstract: bool = False):
    """The config's model parameters freshly initialised (seed 0; jitted), or with `abstract` as
    `jax.ShapeDtypeStruct`s (nothing is computed)."""
    module = train_lib.build_model(config)
    obs = config_lib.observation_spec(config.model, 1, num_arms=2 if is_bimanual(config) else 1)
    obs = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), obs)
    init = lambda o, b: module.init(jax.random.key(0), *_test_inputs(o, config, b),
                                    deterministic=True)["params"]
    if abstract:
        return jax.eval_shape(init, obs, skill_bank)
    return jax.jit(init)(obs, skill_bank)


def compile_rollouts(config, tasks, lang: dict, skill_bank, size: tuple[int, int],
                     max_steps: Optional[int], batch: int, workers: int = 1) -> CompiledRollouts:
    """Compiles every task's rollout for `batch` episodes, `workers` tasks at a time (threads), from
    the config alone: the parameters come later (`bind`), so this can run while the run trains.
    `lang, skill_bank` as `task_language` returns them."""
    params = init_params(config, skill_bank, abstract=True)

    def build(task):
        env = make_env(task, config, size, max_steps)
        policy = model_policy(config, params, *lang[task], acting_arm=env.acting_arm,
                              skill_bank=skill_bank)
        return evaluation.make_runner(env, policy).compile(batch)

    built = compile_pool.build_all({t: functools.partial(build, t) for t in tasks}, workers)
    for task, (_, seconds) in built.items():
        print(f"  {task}: compiled in {seconds:.1f} s")
    return CompiledRollouts(eval_signature(config), (batch, max_steps, tuple(size)),
                            {task: runner for task, (runner, _) in built.items()})


def bind(compiled: CompiledRollouts, config, params, lang: dict, tasks, batch: int,
         max_steps: Optional[int], size) -> dict:
    """{task: runner with the run's parameters} from rollouts compiled ahead; a config or setting
    they were not compiled for is an error (they would run another program)."""
    if compiled.signature != eval_signature(config):
        raise ValueError("the rollouts compiled ahead were compiled for another config (kind, arm, "
                         "model, anybimanual, data.cameras or data.bounds differ from the run's)")
    if compiled.settings != (batch, max_steps, tuple(size)):
        raise ValueError(f"the rollouts compiled ahead are for (batch, max_steps, image size) "
                         f"{compiled.settings}, this evaluation has {(batch, max_steps, tuple(size))}")
    missing = [t for t in tasks if t not in compiled.runners]
    if missing:
        raise ValueError(f"no rollouts compiled ahead for tasks {missing}")
    return {t: compiled.runners[t].with_policy_arrays(params, *(jnp.asarray(x) for x in lang[t]))
            for t in tasks}


TASKS_DIR = "tasks"   # per-task results of an evaluation in progress, removed when it completes


def eval_settings(run: str, step: int, episodes: int, batch: int, max_steps: Optional[int],
                  size, videos: int) -> dict:
    """What an evaluation's per-task results depend on, as JSON values: a task finished by an
    interrupted evaluation is reused only under the same settings (the same run and step too, since
    --out may name any folder)."""
    return {"run": os.path.abspath(run), "step": int(step), "episodes": int(episodes),
            "batch": int(batch), "max_steps": None if max_steps is None else int(max_steps),
            "image_size": [int(x) for x in size], "videos": int(videos),
            "seed_offset": int(evaluation.EVAL_SEED_OFFSET)}


def _task_file(out_dir: str, task: str) -> str:
    return os.path.join(out_dir, TASKS_DIR, f"{task}.json")


def finished_tasks(out_dir: str, settings: dict) -> dict:
    """{task: saved} for the tasks that an interrupted evaluation into `out_dir` finished under the
    same `settings` (OUT/tasks/<task>.json, written as each task ends); other files are ignored."""
    folder = os.path.join(out_dir, TASKS_DIR)
    done = {}
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        if not name.endswith(".json"):
            continue
        try:
            with open(os.path.join(folder, name)) as f:
                saved = json.load(f)
        except (OSError, ValueError):
            continue
        if isinstance(saved, dict) and saved.get("settings") == settings and "task" in saved:
            done[saved["task"]] = saved
    return done


def save_task(out_dir: str, task: str, settings: dict, records, seconds: float, files) -> None:
    """One task's episodes, written (atomically) as soon as it is evaluated, so that an evaluation
    cut short resumes after its last finished task."""
    saved = {"task": task, "settings": settings, "seconds": seconds, "files": files,
             "records": [r._asdict() for r in records]}
    fileio.atomic_write_text(_task_file(out_dir, task), json.dumps(saved) + "\n")


def main(argv=None, compiled: Optional[CompiledRollouts] = None) -> dict:
    """`compiled`: the tasks' rollouts compiled ahead (`compile_rollouts`, e.g. while the run
    trained; experiments.reproduce does), used in place of compiling them here."""
    args = parse_args(argv)
    given = None
    if args.config:
        from experiments.configs import common
        given = common.load_config(args.config)
    # -- checks, before anything is compiled --
    config, step, params = load_run(args.run, parse_step(args.step), given)
    tasks = select_tasks(args.tasks, config)
    lang, bank = task_language(tasks, config, args.lang, args.encoder)
    size = image_size(args.data, tasks, args.image_size)
    out_dir = args.out or default_out(args.run, step)
    batch = min(args.batch, args.episodes)
    print(f"evaluating {args.run} ({config.kind}/{config.variant}, step {step}) on {len(tasks)} "
          f"task(s) x {args.episodes} episodes, batch {batch}, cameras {size[0]}x{size[1]} -> {out_dir}")
    records, info = [], {"run": os.path.abspath(args.run), "step": step, "kind": config.kind,
                         "variant": config.variant, "tasks": tasks, "episodes": args.episodes,
                         "batch": batch, "max_steps": args.max_steps, "image_size": list(size),
                         "seed_offset": evaluation.EVAL_SEED_OFFSET,
                         "device": str(jax.devices()[0].device_kind), "jax": jax.__version__,
                         "date": datetime.datetime.now().isoformat(timespec="seconds"),
                         "seconds": {}, "files": {}}
    k = min(args.videos, batch)
    settings = eval_settings(args.run, step, args.episodes, batch, args.max_steps, size, k)
    done = finished_tasks(out_dir, settings)
    todo = [t for t in tasks if t not in done]
    if done:
        print(f"  resuming: {len(tasks) - len(todo)} of {len(tasks)} task(s) already evaluated "
              f"({out_dir}/{TASKS_DIR})")
    task_envs = {t: make_env(t, config, size, args.max_steps) for t in todo}
    policies = {t: model_policy(config, params, *lang[t], acting_arm=task_envs[t].acting_arm,
                                skill_bank=bank) for t in todo}
    # The recorded first batch compiles its own rollout; the plain runner serves every other batch.
    needs_runner = bool(todo) and not (k == batch and args.episodes <= batch)
    runners = {}
    info["compiled_ahead"] = compiled is not None and needs_runner
    if info["compiled_ahead"]:
        runners = bind(compiled, config, params, lang, todo, batch, args.max_steps, size)
    elif args.compile_workers > 1 and needs_runner:
        start = time.perf_counter()
        compiled = compile_rollouts(config, todo, lang, bank, size, args.max_steps, batch,
                                    args.compile_workers)
        runners = bind(compiled, config, params, lang, todo, batch, args.max_steps, size)
        info["compile_seconds"] = time.perf_counter() - start
    for task in tasks:
        if task in done:
            recs = [evaluation.EpisodeRecord(**r) for r in done[task]["records"]]
            records += recs
            info["seconds"][task] = done[task]["seconds"]
            if done[task]["files"]:
                info["files"][task] = done[task]["files"]
            print(f"  {task}: {100 * np.mean([r.success for r in recs]):.1f}% of {len(recs)} "
                  f"(saved by an earlier call)")
            continue
        start = time.perf_counter()
        env, policy, runner = task_envs[task], policies[task], runners.get(task)
        if k and k == batch:   # the first batch runs recorded: one compiled rollout if it is the only one
            recs, out = record_first_batch(env, policy, batch, args.episodes)
            if args.episodes > batch:
                recs += evaluation.evaluate_task(env, policy, args.episodes - batch, batch,
                                                 seed_offset=evaluation.EVAL_SEED_OFFSET + batch,
                                                 runner=runner)
            info["files"][task] = record_task(env, config, params, out, recs[:batch], lang[task],
                                              out_dir, bank)
        elif k:                # a separate recorded rollout of only the first k episodes (less memory)
            recs = evaluation.evaluate_task(env, policy, args.episodes, batch, runner=runner)
            shown, out = record_first_batch(env, policy, k, k)
            info["files"][task] = record_task(env, config, params, out, shown, lang[task], out_dir,
                                              bank)
        else:
            recs = evaluation.evaluate_task(env, policy, args.episodes, batch, runner=runner)
        records += recs
        rate = np.mean([r.success for r in recs])
        info["seconds"][task] = time.perf_counter() - start
        save_task(out_dir, task, settings, recs, info["seconds"][task], info["files"].get(task))
        print(f"  {task}: {100 * rate:.1f}% of {len(recs)} ({info['seconds'][task]:.1f} s)")
    header = (f"# {config.kind}/{config.variant} at step {step}\n\nrun `{args.run}`, {args.episodes} "
              f"episodes per task (seeds from {evaluation.EVAL_SEED_OFFSET}), "
              f"{info['device']}, {info['date']}")
    rows = evaluation.write_results(out_dir, records, header=header)
    fileio.atomic_write_text(os.path.join(out_dir, INFO_FILE), json.dumps(info, indent=1) + "\n")
    print(evaluation.markdown_table(rows))
    print(f"results in {out_dir}")
    return {"rows": rows, "records": records, "out": out_dir, "info": info}


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
