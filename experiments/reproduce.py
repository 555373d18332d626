"""Reproduce the paper's Table 1 (methods x demos per task) or Table 2 (the AnyBimanual ablation):
demos -> (unimanual pretraining) -> training -> evaluation, then the table in the paper's layout
beside the paper's numbers.

    python -m experiments.reproduce --table 1 --variant small --out repro/t1_small
    python -m experiments.reproduce --table 2 --variant paper --out repro/t2_paper --episodes 100
    python -m experiments.reproduce --table 1 --variant tiny --out /tmp/t1 --tasks handover_easy \
        --demos 2 --rows peract2          # a CPU smoke run

  --table    1: PerAct2, PerAct-LF, PerAct2 + pretraining, PerAct + AnyBimanual, PerAct-LF + AnyBimanual,
             each at 20 and 100 demos per task (`--demos`); 2: the ablation at 100 demos: PerAct2 and
             AnyBimanual without modules / with the visual aligner / with the skill manager / with both.
  --variant  the config variant of every row (tiny: CPU test sizes and a 4-step schedule, 16 px
             cameras, 2 episodes; small: one GPU; paper: the paper's sizes).
  --rows     comma-separated row ids to run (default all; `--rows list` prints them).
  --tasks    bimanual tasks (default envs.TABLE1_TASKS, the 12); --uni-tasks the unimanual pretraining tasks.
  --demos    demo counts per task (Table 1 default 20,100; Table 2 100; tiny 2).
  --episodes, --batch, --max-steps, --videos, --compile-workers  evaluation settings (experiments.evaluate).
             With --compile-workers > 1, each row's evaluation rollouts compile in a background
             thread (that many tasks at a time) while the row trains, from when its update has
             compiled (their tracing holds the GIL: beside it, loading and tracing starve).
  --demo-batch, --demo-workers  demo generation: expert episodes per compiled batch, and tasks
             generated at once, each in its own process (experiments.generate_demos --workers).
  --set KEY=VALUE  overrides for every training run (repeatable), e.g. train.num_steps=2000.
  --dry-run  print the plan (rows, runs, what is done) and exit.
  --table-only  write the table from the evaluations already under --out (each run's latest step
             evaluated with --episodes) and run nothing: for rows run in separate calls or on other
             machines whose run directories (without checkpoints) were gathered into one --out.

Layout of --out: demos/ (bimanual demos, the largest count; runs with fewer use the first N
episodes, data.max_episodes), demos_uni/ and pretrain/ (the unimanual PerAct, for the rows that
transfer it), lang/ (language cache), runs/<row>_<N>demos/ (each a training run with eval/step_S/),
table<1|2>.md / .csv / .json. Every stage resumes: existing demos are kept, finished runs are not
retrained, evaluated runs not re-evaluated.

Rows that need something this checkout lacks are skipped with the reason in the table: unimanual
pretraining needs experiments/pretrain_unimanual.py; a row whose config does not validate (e.g. an
AnyBimanual backbone that models/anybimanual.py does not offer) is skipped with the config error.

The paper's numbers are the success rates REFERENCE.md records (averages over its 12 tasks, 100 demos,
100 evaluation episodes); cells it does not record are '—'. They are the paper's, measured in
RLBench2 / CoppeliaSim; ours come from this repository's MJX tasks and are not directly comparable.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import csv
import dataclasses
import functools
import importlib.util
import io
import json
import os
import sys
import time
from typing import Optional

import envs
from anybimanual_jax import evaluation
from anybimanual_jax import fileio
from experiments import sweep as sweep_lib
from experiments.configs import common

CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs")


@dataclasses.dataclass(frozen=True)
class Row:
    """One method row. `paper`: the paper's average success % by demo count (REFERENCE.md)."""
    id: str
    label: str
    config: str                       # config file name in experiments/configs
    overrides: tuple = ()             # (key, value) pairs
    pretrained: bool = False          # initialised from the unimanual PerAct (--init-from)
    paper: tuple = ()                 # ((demos, average %), ...)
    note: str = ""


TABLE1 = (
    Row("peract2", "PerAct2", "peract2.py", paper=((100, 14.67),)),
    Row("peract_lf", "PerAct-LF", "peract_lf.py"),
    Row("peract2_pretrained", "PerAct2 + pretraining", "peract2.py", pretrained=True),
    Row("peract_anybimanual", "PerAct + AnyBimanual", "anybimanual.py", pretrained=True,
        paper=((100, 32.00),)),
    Row("peract_lf_anybimanual", "PerAct-LF + AnyBimanual", "anybimanual.py",
        overrides=(("anybimanual.backbone", "peract_lf"),), pretrained=True),
)
_ABL = lambda sm, va: (("anybimanual.use_skill_manager", sm), ("anybimanual.use_visual_aligner", va))
TABLE2 = (
    Row("peract2", "PerAct2", "peract2.py", paper=((100, 14.67),),
        note="paper row 1 (its 14.67 equals PerAct2's Table 1 average)"),
    Row("baseline", "AnyBimanual: no modules", "anybimanual.py", _ABL("false", "false"), True,
        paper=((100, 16.75),), note="paper row 2 (REFERENCE.md does not name it)"),
    Row("visual_aligner", "AnyBimanual: visual aligner only", "anybimanual.py", _ABL("false", "true"), True,
        paper=((100, 19.75),)),
    Row("skill_manager", "AnyBimanual: skill manager only", "anybimanual.py", _ABL("true", "false"), True,
        paper=((100, 25.67),)),
    Row("full", "AnyBimanual: both (full)", "anybimanual.py", _ABL("true", "true"), True,
        paper=((100, 32.00),)),
)
TABLES = {1: TABLE1, 2: TABLE2}

VARIANT_DEFAULTS = {
    "tiny": dict(demos=(2,), uni_demos=2, episodes=2, batch=2, image_size=16, max_steps=3,
                 set={"train.num_steps": "4", "train.updates_per_call": "2",
                      "train.checkpoint_every": "2", "train.log_every": "2",
                      "train.batch_size": "2"}),
    "small": dict(demos=None, uni_demos=100, episodes=100, batch=50, image_size=64, max_steps=None,
                  set={}),
    "paper": dict(demos=None, uni_demos=100, episodes=100, batch=50, image_size=128, max_steps=None,
                  set={}),
}
TABLE_DEMOS = {1: (20, 100), 2: (100,)}


def pretraining_available() -> bool:
    return importlib.util.find_spec("experiments.pretrain_unimanual") is not None


def row_config_error(row: Row, variant: str, extra: dict) -> Optional[str]:
    """The config error of a row (None if its config builds and validates)."""
    path = os.path.join(CONFIG_DIR, row.config)
    if not os.path.isfile(path):
        return f"no config file experiments/configs/{row.config}"
    try:
        common.apply_overrides(common.load_config(f"{path}:{variant}"), {**extra, **dict(row.overrides)})
    except ValueError as e:
        return str(e)
    return None


def plan(table: int, variant: str, demos, rows_filter, extra: dict, out: str) -> list[dict]:
    """[{row, demos, dir, skip}] in table order."""
    rows = TABLES[table]
    if rows_filter:
        unknown = [r for r in rows_filter if r not in {x.id for x in rows}]
        if unknown:
            raise ValueError(f"--rows: unknown rows {unknown}; Table {table} rows: {[r.id for r in rows]}")
        rows = [r for r in rows if r.id in rows_filter]
    entries = []
    for row in rows:
        skip = None
        if row.pretrained and not pretraining_available():
            skip = ("needs unimanual pretraining: experiments/pretrain_unimanual.py is not in this "
                    "checkout")
        skip = skip or row_config_error(row, variant, extra)
        for n in demos:
            entries.append({"row": row, "demos": n, "skip": skip,
                            "dir": os.path.join(out, "runs", f"{row.id}_{n}demos")})
    return entries


# ---------------------------------------------------------------------------------------------------
# Stages
# ---------------------------------------------------------------------------------------------------
def stage_demos(out_dir: str, tasks, episodes: int, image_size: int, kind: str, batch: int,
                workers: int = 1) -> None:
    from experiments import generate_demos
    generate_demos.main(["--tasks", ",".join(tasks), "--kind", kind, "--episodes", str(episodes),
                         "--out", out_dir, "--image-size", str(image_size),
                         "--batch-size", str(min(batch, episodes)), "--workers", str(workers)])


def stage_pretrain(args, variant: str, extra: dict) -> str:
    """Unimanual demos + PerAct pretraining (experiments.pretrain_unimanual; it generates the demos
    that are missing) -> the pretraining run directory. A finished run is not retrained."""
    from experiments import pretrain_unimanual
    run = os.path.join(args.out, "pretrain")
    step, total = sweep_lib.trained_step(run)
    if step is None or step < total:
        argv = ["--config", os.path.join(CONFIG_DIR, f"peract.py:{variant}"),
                "--data", os.path.join(args.out, "demos_uni"), "--tasks", args.uni_tasks or "all",
                "--demos", str(args.uni_demos), "--image-size", str(args.image_size),
                "--gen-batch-size", str(min(args.demo_batch, args.uni_demos)),
                "--demo-workers", str(args.demo_workers),
                "--lang", os.path.join(args.out, "lang"), "--out", run]
        pretrain_unimanual.main(argv + [f"--config.{k}={v}" for k, v in extra.items()])
    return run


def latest_evaluation(run: str, episodes: int) -> Optional[dict]:
    """{'step', 'rows'} of the run's latest checkpoint step evaluated with `episodes` episodes per
    task (RUN/eval/step_N/), or None."""
    root = os.path.join(run, "eval")
    steps = sorted((int(d[len("step_"):]) for d in (os.listdir(root) if os.path.isdir(root) else ())
                    if d.startswith("step_") and d[len("step_"):].isdigit()), reverse=True)
    for step in steps:
        if sweep_lib.evaluated(run, step, episodes):
            return evaluation_result(run, step)
    return None


def evaluation_result(run: str, step: int) -> dict:
    """{'step', 'rows'}: the run's results table at `step` (RUN/eval/step_N/results.json)."""
    with open(os.path.join(sweep_lib.eval_dir(run, step), "results.json")) as f:
        return {"step": step, "rows": json.load(f)}


def _train_overrides(entry: dict, extra: dict) -> dict:
    return {**extra, **dict(entry["row"].overrides), "data.max_episodes": str(entry["demos"])}


def _config_spec(entry: dict, variant: str) -> str:
    return os.path.join(CONFIG_DIR, f"{entry['row'].config}:{variant}")


def compile_ahead(args, entry: dict, variant: str, extra: dict, data: str, tasks,
                  init_from: Optional[str]):
    """The row's evaluation rollouts compiled from its config alone (experiments.evaluate's
    `compile_rollouts`), to run in a thread while the row (pretrains and) trains; None when its
    evaluation would not use them (already evaluated, or one recorded batch per task)."""
    from experiments import evaluate
    from experiments import train as train_cli
    batch = min(args.batch, args.episodes)
    step, total = sweep_lib.trained_step(entry["dir"])
    if step is not None and step == total and sweep_lib.evaluated(entry["dir"], step, args.episodes):
        return None
    if args.videos >= batch and args.episodes <= batch:
        return None
    overrides = [f"{k}={v}" for k, v in _train_overrides(entry, extra).items()]
    config = train_cli.make_config(_config_spec(entry, variant), overrides, init_from)
    config = config.replace(data=dataclasses.replace(config.data, tasks=tuple(tasks)))
    size = evaluate.image_size(data, tasks, args.image_size)
    if total is not None:   # an evaluation cut short: the tasks it finished are not run again
        settings = evaluate.eval_settings(entry["dir"], total, args.episodes, batch,
                                          args.max_steps, size, min(args.videos, batch))
        done = evaluate.finished_tasks(sweep_lib.eval_dir(entry["dir"], total), settings)
        tasks = [t for t in tasks if t not in done]
        if not tasks:
            return None
    lang, bank = evaluate.task_language(tasks, config, os.path.join(args.out, "lang"))
    print(f"  compiling {len(tasks)} evaluation rollout(s) of {entry['row'].id} ahead, "
          f"{args.compile_workers} at a time", flush=True)
    return evaluate.compile_rollouts(config, tasks, lang, bank, size, args.max_steps, batch,
                                     args.compile_workers)


def stage_train_eval(args, entry: dict, variant: str, extra: dict, data: str, tasks,
                     init_from: Optional[str], start_ahead=None) -> dict:
    """Trains (unless finished) and evaluates (unless done) one row x demos -> its results rows.
    `start_ahead`: called once the row's update has compiled -> a future of `compile_ahead`, used
    for the evaluation if it compiled for the run's config (else the evaluation compiles its own).
    Not before: the rollouts' tracing threads hold the GIL, and beside 12 of them loading the
    buffer took 73 s instead of 2 and the update had not compiled after 370 s (H100, 2026-12-24)."""
    from anybimanual_jax.training import train as train_lib
    from experiments import evaluate
    from experiments import train as train_cli
    run = entry["dir"]
    ahead = []

    def on_compiled():
        ahead.append(start_ahead())

    step, total = sweep_lib.trained_step(run)
    if step is None or step < total:
        argv = ["--config", _config_spec(entry, variant), "--data", data,
                "--tasks", ",".join(tasks), "--lang", os.path.join(args.out, "lang"), "--out", run]
        if init_from:
            argv += ["--init-from", init_from]
        train_cli.main(argv + [f"--config.{k}={v}" for k, v in _train_overrides(entry, extra).items()],
                       on_compiled if start_ahead is not None else None)
        step, total = sweep_lib.trained_step(run)
    if not sweep_lib.evaluated(run, step, args.episodes):
        argv = ["--run", run, "--episodes", str(args.episodes), "--batch", str(args.batch),
                "--compile-workers", str(args.compile_workers),
                "--videos", str(args.videos), "--data", data, "--lang", os.path.join(args.out, "lang"),
                "--image-size", str(args.image_size)]
        if args.max_steps:
            argv += ["--max-steps", str(args.max_steps)]
        compiled = None
        if ahead and ahead[0] is not None:
            try:
                compiled = ahead[0].result()
            except Exception as err:   # an optimisation only: the evaluation compiles its own
                print(f"  compiling ahead failed ({type(err).__name__}: {err}); compiling now")
            stored = train_lib.read_config(run)
            if compiled is not None and compiled.signature != evaluate.eval_signature(stored):
                print("  the rollouts compiled ahead do not match the run's config; compiling now")
                compiled = None
        evaluate.main(argv, compiled)
    return evaluation_result(run, step)


# ---------------------------------------------------------------------------------------------------
# The table
# ---------------------------------------------------------------------------------------------------
def _pct(x) -> str:
    return "—" if x is None else f"{100 * x:.1f}"


def paper_value(row: Row, demos: int) -> Optional[float]:
    return dict(row.paper).get(demos)


def table_rows(entries: list[dict]) -> list[dict]:
    out = []
    for e in entries:
        row, res = e["row"], e.get("result")
        tasks, groups, average = {}, {}, None
        if res:
            for r in res["rows"]:
                if r["kind"] == "task":
                    tasks[r["name"]] = {"success": r["success"], "ci_low": r["ci_low"],
                                        "ci_high": r["ci_high"], "episodes": r["episodes"]}
                elif r["kind"] == "group":
                    groups[r["name"]] = r["success"]
                else:
                    average = r["success"]
        out.append({"row": row.id, "method": row.label, "demos": e["demos"], "run": e["dir"],
                    "step": res["step"] if res else None, "status": e.get("status", "planned"),
                    "tasks": tasks, "groups": groups, "average": average,
                    "paper_average": paper_value(row, e["demos"]), "note": row.note})
    return out


def write_table(out_dir: str, table: int, variant: str, rows: list[dict], tasks, episodes: int) -> str:
    name = f"table{table}"
    if table == 1:
        cols = list(tasks)
        head = ["method", "demos"] + cols + ["avg (ours)", "avg (paper)"]
        cell = lambda r: [r["tasks"].get(t, {}).get("success") for t in cols]
    else:
        cols = [g for g in evaluation.GROUPS]
        head = ["method", "demos"] + cols + ["avg (ours)", "avg (paper)"]
        cell = lambda r: [r["groups"].get(g) for g in cols]
    lines = [f"# Table {table} ({'methods x demos' if table == 1 else 'ablation'}), variant "
             f"{variant}: success %", "",
             f"Ours: {episodes} evaluation episodes per task on this repository's MJX tasks "
             f"({', '.join(tasks)}). 'avg (paper)': the paper's average over its 12 RLBench2 tasks "
             "as recorded in REFERENCE.md (100 demos, 100 episodes); '—' = not recorded there / not "
             "run. Not directly comparable (different simulator and task implementations).", "",
             "| " + " | ".join(head) + " |", "|---|---:|" + "---:|" * (len(head) - 2)]
    for r in rows:
        values = [_pct(v) for v in cell(r)] + [_pct(r["average"])]
        paper = "—" if r["paper_average"] is None else f"{r['paper_average']:.2f}"
        lines.append(f"| {r['method']} | {r['demos']} | " + " | ".join(values) + f" | {paper} |")
    notes = [f"- {r['method']} ({r['demos']} demos): {r['status']}" for r in rows
             if r["status"] != "done"]
    notes += [f"- {r['method']}: {r['note']}" for r in rows if r["note"]]
    if notes:
        lines += ["", "Notes:", *dict.fromkeys(notes)]
    fileio.atomic_write_text(os.path.join(out_dir, f"{name}.md"), "\n".join(lines) + "\n")
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["row", "method", "demos", "status"] + cols + ["average", "paper_average"])
    for r in rows:
        w.writerow([r["row"], r["method"], r["demos"], r["status"]]
                   + ["" if v is None else v for v in cell(r)]
                   + ["" if r["average"] is None else r["average"],
                      "" if r["paper_average"] is None else r["paper_average"] / 100])
    fileio.atomic_write_text(os.path.join(out_dir, f"{name}.csv"), buf.getvalue())
    fileio.atomic_write_text(os.path.join(out_dir, f"{name}.json"), json.dumps(
        {"table": table, "variant": variant, "tasks": list(tasks), "episodes": episodes,
         "rows": rows}, indent=1) + "\n")
    return os.path.join(out_dir, f"{name}.md")


# ---------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.splitlines()[1:]))
    p.add_argument("--table", type=int, required=True, choices=(1, 2))
    p.add_argument("--variant", default="small", choices=tuple(VARIANT_DEFAULTS))
    p.add_argument("--out", required=True)
    p.add_argument("--rows", default=None)
    p.add_argument("--tasks", default=None)
    p.add_argument("--uni-tasks", default=None)
    p.add_argument("--demos", default=None, help="comma-separated demos per task")
    p.add_argument("--uni-demos", type=int, default=None)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--videos", type=int, default=0)
    p.add_argument("--compile-workers", type=int, default=1, help="evaluation: tasks compiled at once")
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--demo-batch", type=int, default=32, help="expert episodes per generation batch")
    p.add_argument("--demo-workers", type=int, default=1,
                   help="tasks whose demos are generated at once, each in its own process")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--dry-run", action="store_true")
    p.add_argument("--table-only", action="store_true")
    args = p.parse_args(argv)
    d = VARIANT_DEFAULTS[args.variant]
    for name in ("uni_demos", "episodes", "batch", "image_size", "max_steps"):
        if getattr(args, name) is None:
            setattr(args, name, d[name])
    if args.demos:
        try:
            args.demos = tuple(int(x) for x in args.demos.split(",") if x.strip())
        except ValueError:
            p.error(f"--demos must be comma-separated ints, got {args.demos!r}")
    else:
        args.demos = d["demos"] or TABLE_DEMOS[args.table]
    if not args.demos or min(args.demos) < 1:
        p.error("--demos must be >= 1")
    if args.demo_workers < 1:
        p.error("--demo-workers must be >= 1")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.rows == "list":
        for r in TABLES[args.table]:
            print(f"{r.id:24s} {r.label}")
        return {}
    tasks = args.tasks.split(",") if args.tasks else list(envs.TABLE1_TASKS)
    unknown = [t for t in tasks if t not in envs.ALL_BIMANUAL_TASKS]
    if unknown:
        raise ValueError(f"--tasks: unknown bimanual tasks {unknown}; known: {list(envs.ALL_BIMANUAL_TASKS)}")
    extra = {**VARIANT_DEFAULTS[args.variant]["set"], **sweep_lib.parse_set(args.set)}
    rows_filter = args.rows.split(",") if args.rows else None
    entries = plan(args.table, args.variant, args.demos, rows_filter, extra, args.out)
    print(f"Table {args.table}, variant {args.variant}: {len(entries)} run(s) over {len(tasks)} task(s)")
    for e in entries:
        state = f"skipped: {e['skip']}" if e["skip"] else sweep_lib.state(
            sweep_lib.RunSpec(e["row"].id, 0, {}, 0, e["dir"]), args.episodes)
        print(f"  {e['row'].label:28s} {e['demos']:4d} demos  [{state}]")
    if args.dry_run:
        return {"entries": entries}
    if args.table_only:
        for e in entries:
            found = None if e["skip"] else latest_evaluation(e["dir"], args.episodes)
            e["result"] = found
            e["status"] = (f"skipped: {e['skip']}" if e["skip"] else
                           "done" if found else f"not evaluated ({args.episodes} episodes)")
        rows = table_rows(entries)
        path = write_table(args.out, args.table, args.variant, rows, tasks, args.episodes)
        print(open(path).read())
        return {"entries": entries, "rows": rows, "table": path}
    os.makedirs(args.out, exist_ok=True)
    todo = [e for e in entries if not e["skip"]]
    for e in entries:
        if e["skip"]:
            e["status"] = f"skipped: {e['skip']}"
            print(f"== {e['row'].label}: {e['status']}")
    data = os.path.join(args.out, "demos")
    start = time.perf_counter()
    if todo:
        stage_demos(data, tasks, max(e["demos"] for e in todo), args.image_size, "bimanual",
                    args.demo_batch, args.demo_workers)
    # Each row's evaluation rollouts compile in a thread while the row trains (once its update has
    # compiled): compiling them takes minutes per round of tasks, as long as a short training run.
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)

    def start_ahead(e):
        if args.compile_workers <= 1:
            return None
        init_from = os.path.join(args.out, "pretrain") if e["row"].pretrained else None
        return pool.submit(compile_ahead, args, e, args.variant, extra, data, tasks, init_from)

    pretrained = None
    if any(e["row"].pretrained for e in todo):
        try:
            pretrained = stage_pretrain(args, args.variant, extra)
        except (ValueError, FileNotFoundError, FloatingPointError) as e:
            for entry in todo:
                if entry["row"].pretrained:
                    entry["status"] = f"failed: unimanual pretraining: {e}"
            todo = [x for x in todo if not x["row"].pretrained]
    for e in todo:
        print(f"== {e['row'].label}, {e['demos']} demos -> {e['dir']}", flush=True)
        try:
            e["result"] = stage_train_eval(args, e, args.variant, extra, data, tasks,
                                           pretrained if e["row"].pretrained else None,
                                           functools.partial(start_ahead, e))
            e["status"] = "done"
        except (ValueError, FileNotFoundError, FloatingPointError) as err:
            e["status"] = f"failed: {type(err).__name__}: {err}"
            print(f"== {e['row'].label}: {e['status']}", flush=True)
    pool.shutdown(wait=False, cancel_futures=True)
    rows = table_rows(entries)
    path = write_table(args.out, args.table, args.variant, rows, tasks, args.episodes)
    print(open(path).read())
    print(f"{path} ({time.perf_counter() - start:.0f} s)")
    return {"entries": entries, "rows": rows, "table": path}


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
