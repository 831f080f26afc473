"""Evaluate what train.py saved: a policy again (other episodes, a disturbance, x0 = 0),
Table q2_disturbance of a finished AirPods run, and the mean +- std tables of runs made separately
(one per seed, or one method per folder).  Nothing here trains; inference is the policy's
ODE solve alone.

    python evaluate.py policy runs/toy-all-s0/policy_flowdpg_online.pt     # 50 episodes, as trained
    python evaluate.py policy RUN/policy_flowdpg_online.pt --episodes 20 --x0-zero
    python evaluate.py policy RUN/policy_flowdpg_online.pt --disturbance regrasp
                                                                           # AirPods: one family
    python evaluate.py disturbances runs/airpods-all-s0
                                                       # Table q2_disturbance for every saved policy
    python evaluate.py summarize runs/airpods-all      # mean +- std of runs/airpods-all/s<seed>/
    python evaluate.py summarize runs/bc-s0,runs/fd-s0 runs/bc-s1,runs/fd-s1 --out runs/summary
                                                                           # RUN,RUN per seed
        [--paired-from "FlowDPG (offline)"]      # and the paired differences from that row
        [--rename "FlowDPG (+online) [online_ratio=0.0]" "D_off only"]    # a row by another name
"""
import argparse
import os

from config import one_line_parser
from reports import summarize_dir, summarize_runs
from rollouts import disturbance_table_of_run, eval_only
from train import run_cli


def parse_args(argv=None):
    p = one_line_parser("evaluate.py",
                        "Evaluate saved policies and summarize finished runs (no training)")
    sub = p.add_subparsers(dest="what", required=True)
    pol = sub.add_parser("policy", help="evaluate one saved policy_<phase>.pt; writes "
                         "eval_<phase>.* beside it")
    pol.add_argument("path", metavar="POLICY")
    pol.add_argument("--episodes", type=int, default=None,
                     help="episodes (default: the run's eval_episodes)")
    pol.add_argument("--seed", type=int, default=0, help="seed of the episodes and the x0 draws")
    pol.add_argument("--disturbance", default=None,
                     help="AirPods: one disturbance family (airpods_env.DISTURBANCES)")
    pol.add_argument("--x0-zero", action=argparse.BooleanOptionalAction, default=None,
                     help="start every ODE solve at x0 = 0 / draw x0 ~ N(0, I) "
                     "(default: as the run did)")
    dis = sub.add_parser("disturbances",
                         help="Table q2_disturbance for every policy a finished AirPods run saved")
    dis.add_argument("run", metavar="RUN")
    dis.add_argument("--trials", type=int, default=None,
                     help="trials per family (default: the run's)")
    summ = sub.add_parser("summarize", help="mean +- std table of finished runs")
    summ.add_argument("runs", nargs="+", metavar="DIR",
                      help="a folder of runs s<seed>/, or one RUN[,RUN ...] per seed "
                      "(one method per folder)")
    summ.add_argument("--out", default=os.path.join("runs", "summary"),
                      help="where RUN,RUN tables are written")
    summ.add_argument("--paired-from", action="append", default=[], metavar="ROW",
                      help="also the paired differences from this row, with their "
                      "intervals (e.g. 'FlowDPG (offline)'); repeatable")
    summ.add_argument("--rename", nargs=2, action="append", default=[], metavar=("ROW", "NAME"),
                      help="show the row ROW as NAME (e.g. a variant named by its config "
                      "fields); --paired-from takes the new name; repeatable")
    for sp in (pol, dis, summ):
        sp.error = p.error
    args = p.parse_args(argv)
    for name in ("episodes", "trials"):
        if getattr(args, name, None) is not None and getattr(args, name) < 1:
            p.error(f"--{name} must be positive, got {getattr(args, name)}")
    if args.what == "policy" and not os.path.isfile(args.path):
        p.error(f"{args.path} not found: pass a saved policy_<phase>.pt of a finished run")
    if args.what == "disturbances" and not os.path.isdir(args.run):
        p.error(f"{args.run} is not a run folder")
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.what == "policy":
        return eval_only(args.path, args.episodes, args.seed, args.disturbance, args.x0_zero)
    if args.what == "disturbances":
        return disturbance_table_of_run(args.run, args.trials)
    one = args.runs[0]
    if (len(args.runs) == 1 and "," not in one
            and not os.path.exists(os.path.join(one, "results.json"))):
        return summarize_dir(one, args.paired_from, args.rename)
    return summarize_runs(args.runs, args.out, args.paired_from, args.rename)


if __name__ == "__main__":
    run_cli(main)
