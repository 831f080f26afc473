"""SARM's stage accuracy on the online phase's own states, with and without recoveries in its
annotated set: the cheap screen of --sarm-disturbed, before any run trains on it.

    python -m tools.sarm_check runs/RUN [--phase flowdpg_offline] [--disturbed 40]
                               [--episodes 16] [--seed 0]

A finished AirPods run's policy (the phase's EMA actor) is rolled out as the online phase collects
(x0 ~ N(0, sigma^2 I), the run's --explore-sigma).  SARM is trained as train.py trains it, from the
run's seed, once on the run's annotated set and once with --disturbed more demonstrations, each
under one disturbance and recovered (train.py's --sarm-disturbed).  Each SARM labels the rollouts'
states and the demonstrations SARM did not see; the table gives the share whose stage it names
right (the env's privileged stage), over all states, over the failed episodes' states, and over
states whose true stage is 0 (the case not held: where the policy's failures mostly sit).
"""
import argparse
import sys
from types import SimpleNamespace

import numpy as np
import torch

import airpods_env  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from checkpoints import load_run
from config import sub_config
from data import env_spec, offline_demos, sarm_extra_demos
from rollouts import make_policy, rollout
from sarm import SARMConfig, train_sarm


def stage_accuracy(sarm, episodes, keep=lambda e, z: np.ones(len(z), bool)):
    """The share of the episodes' states (those keep(episode, true stages) selects) whose stage SARM
    names right; nan where none is selected."""
    picks = [(np.asarray(e["obs"]), np.asarray(e["stage"])) for e in episodes]
    picks = [(o[keep(e, z)], z[keep(e, z)]) for e, (o, z) in zip(episodes, picks)]
    obs, true = np.concatenate([o for o, _ in picks]), np.concatenate([z for _, z in picks])
    if not len(true):
        return float("nan")
    z_hat, _ = sarm.predict(torch.as_tensor(obs, dtype=torch.float32))
    return float((z_hat.numpy() == true).mean())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run")
    p.add_argument("--phase", default="flowdpg_offline")
    p.add_argument("--disturbed", type=int, default=40,
                   help="recovered demonstrations added to SARM's annotated set")
    p.add_argument("--episodes", type=int, default=16, help="exploratory rollouts")
    p.add_argument("--seed", type=int, default=0, help="seed of the rollouts' episodes and x0")
    args = p.parse_args(argv)
    if args.episodes <= 0 or args.disturbed <= 0:
        p.error("--episodes and --disturbed must be positive")
    try:
        cfg, norm, ema, _, _ = load_run(args.run, args.phase)
    except ValueError as e:
        print(f"sarm_check: error: {e}", file=sys.stderr)
        sys.exit(2)
    spec = env_spec(cfg)
    demos = offline_demos(cfg)
    n_ann = max(1, int(SARMConfig.annotated_fraction * len(demos)))
    held_out = demos[n_ann:]
    pol = make_policy(ema, norm, cfg, torch.Generator().manual_seed(args.seed), explore=True)
    episodes = rollout(spec, pol, [8_000_000 + args.seed * 1000 + i for i in range(args.episodes)])
    failed = [e for e in episodes if not e["success"]]
    print(f"[rollouts] {len(episodes)} episodes, x0 ~ N(0, {cfg.explore_sigma:g}^2 I), success "
          f"{1 - len(failed) / len(episodes):.0%}", flush=True)
    stage0 = lambda e, z: z == 0
    rows = []
    for n in (0, args.disturbed):
        extra = sarm_extra_demos(SimpleNamespace(**{**vars(cfg), "sarm_disturbed": n}))
        annotated = demos[:n_ann] + extra
        sarm, _ = train_sarm(*(np.concatenate([e[key] for e in annotated])
                               for key in ("obs", "stage", "progress")),
                             len(spec["stage_names"]),
                             sub_config(SARMConfig, cfg, steps="sarm_steps"), seed=cfg.seed,
                             log=lambda *a, **k: None)
        states = sum(len(e["stage"]) for e in annotated)
        rows.append((f"{n_ann} demonstrations" + (f" + {n} recovered" if n else "")
                     + f" ({states} states)",
                     stage_accuracy(sarm, held_out), stage_accuracy(sarm, episodes),
                     stage_accuracy(sarm, failed), stage_accuracy(sarm, episodes, stage0)))
    print(f"\n{args.run} ({args.phase}): SARM's stage accuracy (share of states whose stage it "
          f"names right)\n")
    print("| SARM's annotated set | held-out demonstrations | rollouts | failed rollouts | "
          "rollout states of true stage 0 |\n|---|---|---|---|---|")
    for name, *acc in rows:
        print(f"| {name} | " + " | ".join(f"{a:.3f}" for a in acc) + " |")
    return rows


if __name__ == "__main__":
    main()
