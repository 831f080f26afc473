"""The paper's comparison tables from one command (Sec. 4): every method trained on the same data,
seeds run one after the other (or --jobs at a time), mean +- sample std in the layout of each table.

    python tables.py --table all --env toy --seeds 0 1 2 --jobs 2
        # all three tables, two runs at a time
    python tables.py --table main --env toy --seeds 0 1 2
        # Table main_airpods: BC, the 7 baselines, FlowDPG
    python tables.py --table ablation --env toy --seeds 0 1 2
        # FlowDPG: full, w/o L_cons, w/o adaptive shift, both
    python tables.py --table reward --env toy --seeds 0 1 2
        # Eq. (chunkreward): full, w/o progress, stage,
        # terminal
    python tables.py --table main --env airpods --seeds 0 ...
        # any train.py flag passes through (--n-off, --resume)

On the toy the tables use the "toy-table" preset (config.PRESETS: the toy's with T = 4, batch 64 and
fewer steps, so that the three tables over several seeds fit a two-core CPU; their cost:
docs/experiments.md) unless --preset says otherwise.  Each (seed, run) is one train.py run in
<run-dir>/<run>/s<seed>/ (default run-dir runs/<env>-table-<table>): the main table is one run per
family (FAMILY_RUNS), each ablation or reward variant one FlowDPG run.  Every run is resumable with
--resume like any run; the tables are written as <run-dir>/table_<table>.{md,csv,json}.  With
--jobs N, N runs go at a time, each in its own process printing into <run-dir>/<run>/s<seed>.log; a
process that loses its parent (tables.py killed) exits too.

Rows.  main: "BC (base)" is the BC policy every frozen-base baseline adapts; each baseline is
trained offline then online (the same split as FlowDPG) and its row is its final policy; FlowDPG has
its offline and +online rows, as in the paper.  ablation and reward: the FlowDPG (+online) policy of
each variant (offline if --n-on 0).  With --table all, the ablation's "FlowDPG (full)" and the
reward table's "full reward" rows are the main table's FlowDPG run: the same flags and seed make the
same run (tests/test_train.py checks it on the toy), so it is trained once, not three times.
"""
import argparse
import dataclasses
import multiprocessing
import os
import queue
import re
import sys
import threading
import time

import baselines
import distributed
import train
from checkpoints import refuse_to_overwrite
from data import env_spec
from reports import summarize_seeds
from rollouts import exit_with_parent

MAIN = ["bc", *baselines.METHODS, "flowdpg"]
VARIANTS = {   # table -> {row: train.py flags of that variant}
    "ablation": {"FlowDPG (full)": [], "w/o L_cons": ["--no-cons"],
                 "w/o adaptive shift": ["--no-adaptive"],
                 "w/o both": ["--no-cons", "--no-adaptive"]},
    "reward": {"full reward": [], "w/o progress": ["--no-progress"], "w/o stage": ["--no-stage"],
               "w/o terminal": ["--no-terminal"]},
}
FAMILY_RUNS = {   # the main table as one train.py run per family (the costliest first), so that
    # --jobs runs them side by side.  BC goes with the auxiliary modules, whose frozen base it is;
    # value-conditioning and QAM train their own flows from scratch.  A method draws the same data,
    # SARM and batch stream in any run of its seed (tests/test_train.py checks FlowDPG's weights
    # against a FlowDPG-only run).
    "critic-gradient": ["qam", "flowdpg"], "auxiliary-module": ["bc", "dsrl", "pld", "rlt"],
    "value-conditioning": ["rabc", "awr", "recap"]}
assert sorted(sum(FAMILY_RUNS.values(), [])) == sorted(MAIN)
TABLES = ("main", *VARIANTS)
TITLES = {"main": "Table main_airpods", "ablation": "Ablation (Sec. q3)",
          "reward": "Reward ablation (Sec. q4)"}
FAMILY_TITLES = {"value-conditioning": "Value-conditioning",
                 "auxiliary-module": "Auxiliary-module adaptation",
                 "critic-gradient": "Critic-gradient"}


def final_row(results, name):
    """A method's final policy in a run's results: its +online row if it has one."""
    return results.get(f"{name} (+online)", results.get(f"{name} (offline)", results.get(name)))


def main_table_rows(family_results):
    """Table main_airpods' rows, in its order, from the family runs' {row: results} of one seed."""
    res = {k: v for r in family_results for k, v in r.items()}
    rows = {"BC (base)": res["BC"]}
    rows.update({train.NAMES[m]: final_row(res, train.NAMES[m]) for m in baselines.METHODS})
    rows.update({k: res[k] for k in ("FlowDPG (offline)", "FlowDPG (+online)") if k in res})
    return rows


def slug(name):
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_")


def table_runs(tables):
    """The train.py runs of one seed that the tables need, and where each table's rows come from.
    Returns runs {folder: (train.py flags, methods)} (the main table's three family runs first, the
    largest) and sources {ablation or reward: {row: folder}} (main's rows are its family runs',
    main_table_rows).  A "full" variant (no flags) is read from the main table's FlowDPG run when
    the main table is among the tables."""
    runs, sources = {}, {}
    if "main" in tables:
        runs.update({slug(fam): ([], ",".join(ms)) for fam, ms in FAMILY_RUNS.items()})
    for t in tables:
        if t == "main":
            continue
        sources[t] = {}
        for vname, flags in VARIANTS[t].items():
            folder = slug("critic-gradient") if not flags and "main" in tables else slug(vname)
            runs.setdefault(folder, (flags, "flowdpg"))
            sources[t][vname] = folder
    return runs, sources


def one_run(rest, flags, methods, seed, base, folder, log=None):
    """One train.py run of the tables -> its {row: eval results}.  log: print into that file instead
    of stdout (a --jobs worker process)."""
    if log:
        sys.stdout = open(log, "a", buffering=1)
        threading.Thread(target=exit_with_parent, args=(os.getppid(),), daemon=True).start()
    cfg, _ = train.parse_args(rest + flags, saved_resume=False)
    cfg = dataclasses.replace(cfg, seed=seed, run_dir=os.path.join(base, folder, f"s{seed}"),
                              method=methods)
    print(f"\n[tables] seed {seed}: {folder} ({methods}{', ' + ' '.join(flags) if flags else ''}) "
          f"-> {cfg.run_dir}")
    return train.run_one(cfg)


def _run_job(out, key, args, log):
    try:
        out.put((key, one_run(*args, log=log), None))
    except BaseException as e:                      # the parent reports it, with the log to read
        out.put((key, None, f"{type(e).__name__}: {e}"))


def parallel_runs(work, rest, base, jobs):
    """one_run for every (seed, folder, flags, methods) of work, `jobs` processes at a time, in
    work's order (not daemonic: a run may start rollout workers) -> {(seed, folder): results}."""
    logs = {(s, f): os.path.join(base, f, f"s{s}.log") for s, f, _, _ in work}
    print(f"[tables] {len(work)} runs, {jobs} at a time; each prints into "
          f"<run-dir>/<run>/s<seed>.log")
    ctx = multiprocessing.get_context("spawn")
    out, pending, running, results = ctx.Queue(), list(work), {}, {}
    try:
        while pending or running:
            while pending and len(running) < jobs:
                seed, folder, flags, methods = pending.pop(0)
                os.makedirs(os.path.join(base, folder), exist_ok=True)
                key = (seed, folder)
                running[key] = ctx.Process(target=_run_job, args=(
                    out, key, (rest, flags, methods, seed, base, folder), logs[key]))
                running[key].start()
            try:
                key, r, err = out.get(timeout=5)
            except queue.Empty:
                dead = [k for k, pr in running.items() if not pr.is_alive()]
                if dead:
                    raise ValueError(f"the process of {dead[0][1]} seed {dead[0][0]} died without "
                                     f"a result; see {logs[dead[0]]}")
                continue
            running.pop(key).join()
            if err:
                raise ValueError(f"{key[1]} seed {key[0]} failed ({err}); see {logs[key]}")
            results[key] = r
            print(f"[tables] {key[1]} seed {key[0]} done ({len(results)}/{len(work)})")
    finally:
        for pr in running.values():
            pr.terminate()
    return results


def main(argv=None):
    p = argparse.ArgumentParser(
        description="Table main_airpods, the ablation and the reward ablation, over seeds",
        epilog="Other flags go to train.py (python train.py --help). On the toy the preset is "
               "toy-table (T 4, batch 64, 800 / 400 steps) unless --preset says otherwise.")
    p.add_argument("--table", choices=(*TABLES, "all"), required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--jobs", type=int, default=1,
                   help="runs in this many processes at a time (one per core)")
    args, rest = p.parse_known_args(argv)
    if "--seed" in rest or "--method" in rest or "--seeds" in rest:
        p.error("--table sets the methods and --seeds the seeds: drop --seed/--method")
    if args.jobs < 1:
        p.error(f"--jobs must be positive, got {args.jobs}")
    # every other flag checked before any work
    cfg, train_args = train.parse_args(rest, saved_resume=False)
    if cfg.env == "toy" and train_args.preset is None:
        rest = ["--preset", "toy-table", *rest]
        cfg, _ = train.parse_args(rest, saved_resume=False)
    tables = TABLES if args.table == "all" else (args.table,)
    base = cfg.run_dir or os.path.join("runs", f"{cfg.env}-table-{args.table}")
    runs, sources = table_runs(tables)
    # the main table's runs first: the longest
    work = [(s, f, *runs[f]) for f in runs for s in args.seeds]
    for s, f, _, _ in work:                                      # a finished run is not overwritten
        try:
            refuse_to_overwrite(os.path.join(base, f, f"s{s}"), cfg.resume)
        except ValueError as e:
            p.error(str(e))
    t0 = time.time()
    if args.jobs == 1 or len(work) == 1:
        results = {(s, f): one_run(rest, flags, methods, s, base, f)
                   for s, f, flags, methods in work}
    else:
        results = parallel_runs(work, rest, base, args.jobs)
    if distributed.WORLD.rank:                   # under torchrun rank 0 alone evaluates and reports
        return None
    groups = {train.NAMES[m]: FAMILY_TITLES[baselines.FAMILY[m]] for m in baselines.METHODS}
    groups.update({row: FAMILY_TITLES["critic-gradient"]
                   for row in ("FlowDPG (offline)", "FlowDPG (+online)")})
    texts = []
    for t in tables:
        if t == "main":
            per_seed = [main_table_rows([results[(s, slug(fam))] for fam in FAMILY_RUNS])
                        for s in args.seeds]
        else:
            per_seed = [{row: final_row(results[(s, f)], "FlowDPG")
                         for row, f in sources[t].items()} for s in args.seeds]
        texts.append(summarize_seeds(per_seed, env_spec(cfg), base, args.seeds, cfg.eval_episodes,
                                     stem=f"table_{t}", groups=groups if t == "main" else None,
                                     title=f"{TITLES[t]}, {cfg.env}"))
    print(f"\n[tables] {', '.join(tables)}: {len(work)} runs over seeds {args.seeds}, "
          f"{args.jobs} at a time, {time.time() - t0:.0f} s; tables in {base}")
    return "\n\n".join(texts)


if __name__ == "__main__":
    train.run_cli(main)
