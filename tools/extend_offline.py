"""Train a finished run's offline phases on to a larger N_off, as if it had been so from the start.

    python -m tools.extend_offline runs/SRC runs/DST --n-off 36000

It copies SRC's offline checkpoints (ckpt_<method>_offline.pt) and their lines of metrics.jsonl into
DST, marks the checkpoints unfinished, writes SRC's config with the new n_off, and runs train.py
--resume --no-plots in DST.  Each offline phase goes on from SRC's last step with its weights,
optimisers, EMA and batch stream, so DST's offline policies are those of a run trained to the new
N_off from the start (a test checks it; it needs the constant learning-rate schedule, whose rate
does not depend on N_off).  They are evaluated on SRC's evaluation episodes, so BC and FlowDPG are
compared at several N_off on the same batches and episodes.  An online phase, if the config has one,
follows the longer offline phase as usual.
"""
import argparse
import dataclasses
import glob
import json
import os
import sys

import torch

from checkpoints import safe_load
from config import Config
from train import run_one


def extend(src, dst, n_off):
    """Make dst from src's offline checkpoints, to be trained on to n_off; return its Config."""
    path = os.path.join(src, "config.json")
    if not os.path.exists(path):
        raise ValueError(f"{src}: no config.json, not a run folder")
    saved = json.load(open(path))
    fields = {f.name for f in dataclasses.fields(Config)}
    # older runs: the newer fields' defaults
    cfg = Config(**{k: v for k, v in saved.items() if k in fields})
    if cfg.lr_schedule != "constant":
        raise ValueError(f"{src} uses --lr-schedule {cfg.lr_schedule}: its rate depends on N_off, "
                         f"so a longer run is not a continuation of it")
    if n_off <= cfg.n_off:
        raise ValueError(f"--n-off {n_off} must be larger than {src}'s {cfg.n_off}")
    offline = sorted(glob.glob(os.path.join(src, "ckpt_*_offline.pt")))
    states = {p: safe_load(p, "checkpoint") for p in offline}
    finished = [ckpt.get("done") and ckpt["step"] == cfg.n_off for ckpt in states.values()]
    if not offline or not all(finished):
        raise ValueError(f"{src}: its offline phases have not all finished at N_off {cfg.n_off}")
    if os.path.exists(dst) and os.listdir(dst):
        raise ValueError(f"{dst} already exists and is not empty: pass a new folder")
    cfg = dataclasses.replace(cfg, n_off=n_off, run_dir=dst, resume=True, plots=False).validate()
    os.makedirs(dst, exist_ok=True)
    for p, ckpt in states.items():  # unfinished: train_phase goes on from st["step"]
        torch.save({**ckpt, "done": False}, os.path.join(dst, os.path.basename(p)))
    lines = [line for line in open(os.path.join(src, "metrics.jsonl"))
             if line.strip() and json.loads(line)["phase"].endswith("_offline")]
    open(os.path.join(dst, "metrics.jsonl"), "w").writelines(lines)
    json.dump(dataclasses.asdict(cfg), open(os.path.join(dst, "config.json"), "w"), indent=2)
    print(f"[extend] {dst}: {src}'s offline phases "
          f"({', '.join(os.path.basename(p) for p in offline)}) from step "
          f"{states[offline[0]]['step']} on to {n_off}")
    return cfg


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src", help="a run folder whose offline phases have finished")
    p.add_argument("dst", help="the new run folder")
    p.add_argument("--n-off", type=int, required=True,
                   help="the new number of offline steps (> the run's)")
    args = p.parse_args(argv)
    return run_one(extend(args.src, args.dst, args.n_off))


if __name__ == "__main__":
    try:
        main()
    except ValueError as e:
        print(f"extend_offline: error: {e}", file=sys.stderr)
        sys.exit(2)
