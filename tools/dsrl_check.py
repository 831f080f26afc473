"""Why DSRL's row can collapse: where its noise actor puts the noise, and what the BC flow does.

DSRL (baselines.dsrl_update) deploys the frozen BC flow from x0 = pi_w(s) =
noise_scale * tanh(MLP(s)).  This check reads two things from a finished auxiliary-module run
(tables.py) or any run that trained BC and DSRL:

1. the noise actor's ||pi_w(s)|| over DSRL's training (metrics.jsonl, "actor/noise_norm"), against
   its bound noise_scale * sqrt(H A) (every coordinate at +-noise_scale: tanh saturated) and against
   sqrt(H A), the typical norm of a draw x0 ~ N(0, I) that the flow was trained from;
2. the frozen BC policy (policy_bc_offline.pt) evaluated by deploy_check.run_setting (the run's T,
   execute and evaluation episodes) from x0 = 0 (AirPods' deployment), from x0 ~ N(0, I) (the
   toy's), and from random corners of the actor's box, x0 = c * sign(N(0, I)) for each c of
   --scales: if the corners at c = noise_scale fail where c = 1 does not, a saturated noise actor
   alone takes the success away.

    python -m tools.dsrl_check runs/airpods-table-main/auxiliary_module/s0 --episodes 50
        --scales 1 2
"""
import argparse
import json
import os

import numpy as np

from checkpoints import load_policy
from rollouts import run_setting


def noise_norms(run):
    """{dsrl phase: (median, max, count) of actor/noise_norm over its logged steps} from
    run/metrics.jsonl."""
    out = {}
    for line in open(os.path.join(run, "metrics.jsonl")):
        r = json.loads(line)
        if r["phase"].startswith("dsrl_") and "actor/noise_norm" in r:
            out.setdefault(r["phase"], []).append(r["actor/noise_norm"])
    if not out:
        raise ValueError(f"{run}/metrics.jsonl has no DSRL steps (actor/noise_norm): "
                         f"train dsrl in that run first")
    return {p: (float(np.median(v)), float(np.max(v)), len(v)) for p, v in out.items()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run",
                   help="a run folder with policy_bc_offline.pt and DSRL's steps in metrics.jsonl")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--scales", type=float, nargs="+", default=[1.0, 2.0],
                   help="corner scales c of x0 = c sign(N(0, I))")
    p.add_argument("--seed", type=int, default=None, help="evaluation seed (default: the run's)")
    args = p.parse_args(argv)
    if args.episodes < 1 or any(not np.isfinite(c) or c <= 0 for c in args.scales):
        p.error("--episodes must be positive and every --scales value a positive number")
    pol_path = os.path.join(args.run, "policy_bc_offline.pt")
    if not os.path.exists(pol_path):
        p.error(f"{pol_path} not found: the run must have trained and evaluated BC")
    try:  # no DSRL steps, or a corrupt policy: one line, before any work
        norms = noise_norms(args.run)
        cfg, norm, _ = load_policy(pol_path)
    except ValueError as e:
        p.error(str(e))
    dim = cfg.horizon * len(norm.act_low)
    saved = json.load(open(os.path.join(args.run, "config.json")))
    scale = saved.get("dsrl_noise_scale", 2.0)     # a config.json without the field: bound 2
    print(f"[dsrl] ||pi_w(s)|| (median / max over logged steps); bound noise_scale sqrt(H A) = "
          f"{scale * dim ** 0.5:.2f}, "
          f"E||N(0, I)|| ~ sqrt(H A) = {dim ** 0.5:.2f}")
    for ph, (med, mx, n) in norms.items():
        print(f"  {ph}: {med:.2f} / {mx:.2f} over {n} logged steps "
              f"({med / (scale * dim ** 0.5):.1%} of the bound)")

    seed = cfg.seed if args.seed is None else args.seed
    rules = [("x0 = 0", 0.0, False), ("x0 ~ N(0, I)", 1.0, False),
             *[(f"x0 = {c:g} sign(N(0, I))", c, True) for c in args.scales]]
    print(f"[dsrl] frozen BC ({pol_path}), {args.episodes} episodes each (seed {seed}), "
          f"deploy_check.run_setting:")
    rows = {}
    for name, sigma, corners in rules:
        res = rows[name] = run_setting(pol_path, args.episodes, seed, cfg.ode_steps, cfg.execute,
                                       sigma, corners)
        stages = " / ".join(f"{100 * res[k]:.0f}" for k in res if k.startswith("stage/"))
        own = ("  (the run's deployment)" if name == ("x0 = 0" if cfg.x0_zero else "x0 ~ N(0, I)")
               else "")
        print(f"  {name:24s} Overall {100 * res['success']:3.0f} %  Avg {100 * res['avg']:3.0f} %  "
              f"stages {stages}{own}", flush=True)
    return norms, rows


if __name__ == "__main__":
    main()
