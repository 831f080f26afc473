"""Deployment settings of a saved flow policy: re-evaluate it with other ODE steps T, another
executed length, or another starting noise scale, without retraining.

    python -m tools.deploy_check runs/RUN/policy_bc_offline.pt --episodes 50
        --settings 8:5:0 16:5:0 8:3:0 8:5:0.5
    python -m tools.deploy_check runs/RUN/policy_bc_offline.pt --episodes 50 --stalls
        # where it stops moving

Each setting is T:EXECUTE:SIGMA.  The chunk is still a pure ODE solve (dit.sample_actions, T Euler
steps, no critic) started from x0 = SIGMA * z, z ~ N(0, I): SIGMA 0 is the airpods preset's rule
(--x0-zero), SIGMA 1 the training noise, values in between a lower sampling temperature.  SIGMA with
a trailing c (8:5:2c) starts from x0 = SIGMA * sign(z) instead, a random corner of the box
[-SIGMA, SIGMA]^(H A): where a saturated DSRL noise actor deploys the flow from (dsrl_check.py).
EXECUTE is how many of the chunk's H actions run before re-planning (0 = all H).  The evaluation is
rollouts.evaluate, the paper's protocol, on the episodes the run itself was evaluated on (seed = the
run's training seed unless --seed is given), so setting T:EXECUTE:0 with the run's own T and execute
reproduces its table (for x0-zero runs), and the settings are compared on the same episodes.

--stalls also prints, over the episodes that fail, the stage each ends in and the share of its steps
there in which the policy holds still: a commanded motion under STILL (normalised action units) on
the dimensions that move the arms (AirPods: x, y, z of both arms; the toy: both).  A policy that
imitates pauses in its data can stop at a state and stay there until the time limit.
"""
import argparse
import math
import os
import time

import numpy as np

from checkpoints import load_policy
from rollouts import run_setting

STILL = 0.05
MOTION_DIMS = {"airpods": [0, 1, 2, 5, 6, 7], "toy": [0, 1]}  # action entries that move the arms


def stalls(episodes, env, stage_names):
    """Over the failed episodes: {final stage name: (episodes, median share of its steps there held
    still)}."""
    out = {}
    for e in episodes:
        if e["success"]:
            continue
        z = int(e["stage"][-2])  # the stage of its last step (the stage after it may differ)
        here = e["stage"][:-1] == z
        still = np.linalg.norm(e["actions"][:, MOTION_DIMS[env]], axis=1) < STILL
        out.setdefault(stage_names[min(z, len(stage_names) - 1)], []).append(
            float(still[here].mean()))
    return {k: (len(v), float(np.median(v))) for k, v in out.items()}


def parse_setting(text, horizon):
    """'T:EXECUTE:SIGMA[c]' -> (T, execute, sigma, corners), checked against the policy's chunk
    length."""
    try:
        T, ex, sigma = text.split(":")
        corners = sigma.endswith("c")
        T, ex, sigma = int(T), int(ex), float(sigma[:-1] if corners else sigma)
    except ValueError:
        raise SystemExit(f"deploy_check: setting {text!r} is not T:EXECUTE:SIGMA or "
                         f"T:EXECUTE:SIGMAc (e.g. 8:5:0)")
    if T <= 0 or not 0 <= ex <= horizon or not 0 <= sigma < math.inf:
        raise SystemExit(f"deploy_check: setting {text!r} needs T > 0, "
                         f"0 <= EXECUTE <= H = {horizon}, finite SIGMA >= 0")
    return T, ex, sigma, corners


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("policy", help="a saved policy_<phase>.pt (flow methods)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=None,
                   help="evaluation seed (default: the run's training seed)")
    p.add_argument("--settings", nargs="+", default=["8:5:0"], metavar="T:EXECUTE:SIGMA[c]")
    p.add_argument("--stalls", action="store_true",
                   help="also: where the failed episodes end, and how still")
    args = p.parse_args(argv)
    if args.episodes <= 0:
        p.error("--episodes must be positive")
    if not os.path.isfile(args.policy):
        p.error(f"{args.policy} not found: pass a saved policy_<phase>.pt of a finished run")
    try:
        cfg, _, _ = load_policy(args.policy)  # a corrupt or unsafe file: one line, before any work
    except ValueError as e:
        p.error(str(e))
    settings = [parse_setting(s, cfg.horizon) for s in args.settings]
    print(f"{args.policy}: {cfg.env} ({cfg.task}), trained with T {cfg.ode_steps}, execute "
          f"{cfg.execute} of H {cfg.horizon}, x0_zero {cfg.x0_zero}; {args.episodes} episodes")
    print("  T  execute  sigma  Overall    Avg  per stage")
    for T, ex, sigma, corners in settings:
        t0 = time.time()
        res, episodes = run_setting(args.policy, args.episodes, args.seed, T, ex, sigma, corners,
                                    with_episodes=True)
        stages = " / ".join(f"{100 * res[k]:.0f}" for k in res if k.startswith("stage/"))
        print(f"{T:3d}  {ex:7d}  {sigma:5.2f}{'c' if corners else ' '} "
              f"{100 * res['success']:6.0f}%  {100 * res['avg']:4.0f}%  {stages}  "
              f"({time.time() - t0:.0f} s)", flush=True)
        if args.stalls:
            names = [k[len("stage/"):] for k in res if k.startswith("stage/")]
            print("     failed episodes by the stage they end in (episodes, median share of steps "
                  "held still there): " +
                  ", ".join(f"{k} {n} ({100 * m:.0f} %)"
                            for k, (n, m) in stalls(episodes, cfg.env, names).items()))


if __name__ == "__main__":
    main()
