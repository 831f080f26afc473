"""The paper's comparison tables from one command (Sec. 4): every method trained on the same data, seeds run
one after the other, mean +- sample std in the layout of each table.

    python tables.py --table main --env toy --seeds 0 1 2        # Table main_airpods: BC, the 7 baselines, FlowDPG
    python tables.py --table ablation --env toy --seeds 0 1 2    # FlowDPG: full, w/o L_cons, w/o adaptive shift, both
    python tables.py --table reward --env toy --seeds 0 1 2      # Eq. (chunkreward): full, w/o progress, stage, terminal
    python tables.py --table main --env airpods --seeds 0 ...    # any train.py flag passes through (--n-off, --resume)
    python tables.py --table main --env toy --seeds 0 1 2 --jobs 2   # two seeds at a time, one process per core

Each (seed, variant) is one train.py run in <run-dir>/<variant>/s<seed>/ (default run-dir
runs/<env>-table-<table>), resumable with --resume like any run; the table is written as
<run-dir>/table_<table>.{md,csv,json}.  With --jobs N the seeds run in N processes at a time, each printing
into <run-dir>/s<seed>.log; a process that loses its parent (tables.py killed) exits too.

Rows.  main: "BC (base)" is the BC policy every frozen-base baseline adapts; each baseline is trained offline
then online (the same split as FlowDPG) and its row is its final policy; FlowDPG has its offline and +online
rows, as in the paper.  ablation and reward: the FlowDPG (+online) policy of each variant (offline if --n-on 0).
"""
import argparse
import dataclasses
import multiprocessing
import os
import queue
import re
import sys
import threading

import baselines
import distributed
import train
from data import env_spec
from reports import summarize_seeds
from rollouts import exit_with_parent

MAIN = ["bc", *baselines.METHODS, "flowdpg"]
VARIANTS = {   # table -> {row: train.py flags of that variant}
    "ablation": {"FlowDPG (full)": [], "w/o L_cons": ["--no-cons"], "w/o adaptive shift": ["--no-adaptive"],
                 "w/o both": ["--no-cons", "--no-adaptive"]},
    "reward": {"full reward": [], "w/o progress": ["--no-progress"], "w/o stage": ["--no-stage"],
               "w/o terminal": ["--no-terminal"]},
}
FAMILY_TITLES = {"value-conditioning": "Value-conditioning", "auxiliary-module": "Auxiliary-module adaptation",
                 "critic-gradient": "Critic-gradient"}


def final_row(results, name):
    """A method's final policy in a run's results: its +online row if it has one."""
    return results.get(f"{name} (+online)", results.get(f"{name} (offline)", results.get(name)))


def main_table_rows(res):
    rows = {"BC (base)": res["BC"]}
    rows.update({train.NAMES[m]: final_row(res, train.NAMES[m]) for m in baselines.METHODS})
    rows.update({k: res[k] for k in ("FlowDPG (offline)", "FlowDPG (+online)") if k in res})
    return rows


def seed_rows(table, rest, seed, base, log=None):
    """Every variant of one table for one seed, each a train.py run -> {row: eval results}.  log: print
    into that file instead of stdout (a --jobs worker process)."""
    if log:
        sys.stdout = open(log, "a", buffering=1)
        threading.Thread(target=exit_with_parent, args=(os.getppid(),), daemon=True).start()
    variants = {"all methods": []} if table == "main" else VARIANTS[table]
    rows = {}
    for vname, flags in variants.items():
        vdir = "methods" if table == "main" else re.sub(r"[^A-Za-z0-9]+", "_", vname).strip("_")
        vcfg, _ = train.parse_args(rest + flags)
        vcfg = dataclasses.replace(vcfg, seed=seed, run_dir=os.path.join(base, vdir, f"s{seed}"),
                                   method=",".join(MAIN) if table == "main" else "flowdpg")
        print(f"\n[table {table}] seed {seed}: {vname} -> {vcfg.run_dir}")
        res = train.run_one(vcfg)
        if distributed.WORLD.rank:                     # under torchrun rank 0 alone evaluates and reports
            continue
        rows.update(main_table_rows(res) if table == "main" else {vname: final_row(res, "FlowDPG")})
    return rows


def _seed_job(out, table, rest, seed, base, log):
    try:
        out.put((seed, seed_rows(table, rest, seed, base, log), None))
    except BaseException as e:                      # the parent reports it, with the log to read
        out.put((seed, None, f"{type(e).__name__}: {e}"))


def parallel_seeds(table, rest, seeds, base, jobs):
    """seed_rows for every seed, `jobs` processes at a time (not daemonic: a run may start rollout workers)."""
    os.makedirs(base, exist_ok=True)
    logs = {seed: os.path.join(base, f"s{seed}.log") for seed in seeds}
    print(f"[table {table}] seeds {seeds}, {jobs} at a time; progress in {', '.join(logs.values())}")
    ctx = multiprocessing.get_context("spawn")
    out, pending, running, rows = ctx.Queue(), list(seeds), {}, {}
    try:
        while pending or running:
            while pending and len(running) < jobs:
                seed = pending.pop(0)
                running[seed] = ctx.Process(target=_seed_job, args=(out, table, rest, seed, base, logs[seed]))
                running[seed].start()
            try:
                seed, r, err = out.get(timeout=5)
            except queue.Empty:
                dead = [sd for sd, pr in running.items() if not pr.is_alive()]
                if dead:
                    raise ValueError(f"the process of seed {dead[0]} died without a result; see {logs[dead[0]]}")
                continue
            running.pop(seed).join()
            if err:
                raise ValueError(f"seed {seed} failed ({err}); see {logs[seed]}")
            rows[seed] = r
            print(f"[table {table}] seed {seed} done")
    finally:
        for pr in running.values():
            pr.terminate()
    return [rows[seed] for seed in seeds]


def main(argv=None):
    p = argparse.ArgumentParser(description="Table main_airpods, the ablation and the reward ablation, over seeds",
                                epilog="Other flags go to train.py (python train.py --help).")
    p.add_argument("--table", choices=("main", *VARIANTS), required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--jobs", type=int, default=1, help="seeds run in this many processes at a time (one per core)")
    a, rest = p.parse_known_args(argv)
    if "--seed" in rest or "--method" in rest or "--seeds" in rest:
        p.error("--table sets the methods and --seeds the seeds: drop --seed/--method")
    if a.jobs < 1:
        p.error(f"--jobs must be positive, got {a.jobs}")
    cfg, _ = train.parse_args(rest)                        # every other flag checked before any work
    base = cfg.run_dir or os.path.join("runs", f"{cfg.env}-table-{a.table}")
    if a.jobs == 1 or len(a.seeds) == 1:
        per_seed = [seed_rows(a.table, rest, seed, base) for seed in a.seeds]
    else:
        per_seed = parallel_seeds(a.table, rest, a.seeds, base, a.jobs)
    if distributed.WORLD.rank:
        return None
    groups = {train.NAMES[m]: FAMILY_TITLES[baselines.FAMILY[m]] for m in baselines.METHODS}
    groups.update({"FlowDPG (offline)": FAMILY_TITLES["critic-gradient"], "FlowDPG (+online)": FAMILY_TITLES["critic-gradient"]})
    title = {"main": "Table main_airpods", "ablation": "Ablation (Sec. q3)", "reward": "Reward ablation (Sec. q4)"}[a.table]
    return summarize_seeds(per_seed, env_spec(cfg), base, a.seeds, cfg.eval_episodes,
                           stem=f"table_{a.table}", groups=groups if a.table == "main" else None,
                           title=f"{title}, {cfg.env}")


if __name__ == "__main__":
    train.run_cli(main)
