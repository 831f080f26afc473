"""The paper's comparison tables from one command (Sec. 4): every method trained on the same data, seeds run
one after the other, mean +- sample std in the layout of each table.

    python tables.py --table main --env toy --seeds 0 1 2        # Table main_airpods: BC, the 7 baselines, FlowDPG
    python tables.py --table ablation --env toy --seeds 0 1 2    # FlowDPG: full, w/o L_cons, w/o adaptive shift, both
    python tables.py --table reward --env toy --seeds 0 1 2      # Eq. (chunkreward): full, w/o progress, stage, terminal
    python tables.py --table main --env airpods --seeds 0 ...    # any train.py flag passes through (--n-off, --resume)

Each (seed, variant) is one train.py run in <run-dir>/<variant>/s<seed>/ (default run-dir
runs/<env>-table-<table>), resumable with --resume like any run; the table is written as
<run-dir>/table_<table>.{md,csv,json}.

Rows.  main: "BC (base)" is the BC policy every frozen-base baseline adapts; each baseline is trained offline
then online (the same split as FlowDPG) and its row is its final policy; FlowDPG has its offline and +online
rows, as in the paper.  ablation and reward: the FlowDPG (+online) policy of each variant (offline if --n-on 0).
"""
import argparse
import dataclasses
import os
import re

import baselines
import distributed
import train
from data import ENVS
from reports import summarize_seeds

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


def main(argv=None):
    p = argparse.ArgumentParser(description="Table main_airpods, the ablation and the reward ablation, over seeds",
                                epilog="Other flags go to train.py (python train.py --help).")
    p.add_argument("--table", choices=("main", *VARIANTS), required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    a, rest = p.parse_known_args(argv)
    if "--seed" in rest or "--method" in rest or "--seeds" in rest:
        p.error("--table sets the methods and --seeds the seeds: drop --seed/--method")
    cfg, _ = train.parse_args(rest)                        # every other flag checked before any work
    base = cfg.run_dir or os.path.join("runs", f"{cfg.env}-table-{a.table}")
    variants = {"all methods": []} if a.table == "main" else VARIANTS[a.table]
    per_seed = []
    for seed in a.seeds:
        rows = {}
        for vname, flags in variants.items():
            vdir = "methods" if a.table == "main" else re.sub(r"[^A-Za-z0-9]+", "_", vname).strip("_")
            vcfg, _ = train.parse_args(rest + flags)
            vcfg = dataclasses.replace(vcfg, seed=seed, run_dir=os.path.join(base, vdir, f"s{seed}"),
                                       method=",".join(MAIN) if a.table == "main" else "flowdpg")
            print(f"\n[table {a.table}] seed {seed}: {vname} -> {vcfg.run_dir}")
            res = train.run_one(vcfg)
            if distributed.WORLD.rank:                     # under torchrun rank 0 alone evaluates and reports
                continue
            rows.update(main_table_rows(res) if a.table == "main" else {vname: final_row(res, "FlowDPG")})
        per_seed.append(rows)
    if distributed.WORLD.rank:
        return None
    groups = {train.NAMES[m]: FAMILY_TITLES[baselines.FAMILY[m]] for m in baselines.METHODS}
    groups.update({"FlowDPG (offline)": FAMILY_TITLES["critic-gradient"], "FlowDPG (+online)": FAMILY_TITLES["critic-gradient"]})
    title = {"main": "Table main_airpods", "ablation": "Ablation (Sec. q3)", "reward": "Reward ablation (Sec. q4)"}[a.table]
    return summarize_seeds(per_seed, ENVS[cfg.env](cfg.task), base, a.seeds, cfg.eval_episodes,
                           stem=f"table_{a.table}", groups=groups if a.table == "main" else None,
                           title=f"{title}, {cfg.env}")


if __name__ == "__main__":
    train.run_cli(main)
