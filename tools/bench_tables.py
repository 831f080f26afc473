"""Benchmark (not a test): the time of one learner step (train.update: the method's actor update,
then the critics, V and the EMA targets) of every method of the comparison tables, at a preset's
network sizes, for several ODE step counts T and batch sizes.  It says where the tables' training
time goes and what a cheaper table preset would save.

    OMP_NUM_THREADS=1 python -m tools.bench_tables  # the toy preset; T 8 and 4; batch 128 and 64
    OMP_NUM_THREADS=1 python -m tools.bench_tables --env airpods --steps 8 --batches 128

The batches are synthetic, with the env's observation and action sizes (the time does not depend on
the values).  In every repeat the methods run one after the other, so that machine noise hits them
alike; the figures are medians over --repeats.  "training s / seed" multiplies each step by the
preset's step counts, n_off + n_on (BC: n_off), and sums what tables.py trains for one seed: the
main table's methods (BC and FlowDPG once each), then the 3 + 3 FlowDPG runs of the ablation and
reward tables (their variants cost a FlowDPG step each; the two "full" rows are the main table's
FlowDPG run, as `tables.py --table all` reads them).  Training only: the online rollouts, SARM and
the evaluations are not in it.
"""
import argparse
import statistics
import time

import torch

import train
from data import env_spec
from tables import MAIN, VARIANTS

# FlowDPG runs per seed besides main's
N_VARIANT_RUNS = sum(bool(f) for v in VARIANTS.values() for f in v.values())


def synthetic_batch(n, obs_dim, act_dim, horizon, gen):
    """A mini-batch with the keys and shapes of data.to_tensors: s (B, S), a (B, H, A) in [-1, 1],
    r, done, phi (B,)."""
    f = lambda *shape: torch.randn(*shape, generator=gen)
    return {"s": f(n, obs_dim), "a": torch.rand(n, horizon, act_dim, generator=gen) * 2 - 1,
            "r": f(n), "s_next": f(n, obs_dim), "done": torch.zeros(n),
            "phi": torch.rand(n, generator=gen), "phi_next": torch.rand(n, generator=gen)}


def step_times(env, T, batch_size, repeats):
    """{method: median seconds of one train.update} at the env preset's sizes with ode_steps T and
    batch_size."""
    cfg, _ = train.parse_args(["--env", env, "--ode-steps", str(T), "--batch-size",
                               str(batch_size)])
    probe = env_spec(cfg)["make"]()
    obs_dim, act_dim = probe.observation_space.shape[0], probe.action_space.shape[0]
    torch.manual_seed(0)
    agents = {"bc": train.make_agent(cfg, obs_dim, act_dim, "bc")}
    for m in MAIN[1:]:
        agents[m] = train.make_agent(cfg, obs_dim, act_dim, m, base=agents["bc"].policy)
    batch = synthetic_batch(batch_size, obs_dim, act_dim, cfg.horizon,
                            torch.Generator().manual_seed(0))
    k = cfg.n_warmup + 1                # lambda at lambda_max, as for most of a run
    times = {m: [] for m in MAIN}
    for rep in range(repeats + 1):      # the first round warms up and is not counted
        for m, agent in agents.items():
            t0 = time.perf_counter()
            train.update(agent, batch, cfg, k, diagnostics=False)
            if rep:
                times[m].append(time.perf_counter() - t0)
    return cfg, {m: statistics.median(v) for m, v in times.items()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", choices=("toy", "airpods"), default="toy")
    p.add_argument("--steps", type=int, nargs="+", default=[8, 4], help="ODE steps T")
    p.add_argument("--batches", type=int, nargs="+", default=[128, 64])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    if args.repeats < 1 or min(args.steps) < 1 or min(args.batches) < 1:
        p.error("--repeats, --steps and --batches must be positive")
    torch.set_num_threads(1)
    print(f"one learner step (train.update), median of {args.repeats}, ms; {args.env} preset, "
          f"1 thread")
    rows = []
    for T in args.steps:
        for B in args.batches:
            cfg, t = step_times(args.env, T, B, args.repeats)
            steps = {m: cfg.n_off + (0 if m == "bc" else cfg.n_on) for m in MAIN}
            per_seed = (sum(t[m] * steps[m] for m in MAIN)
                        + N_VARIANT_RUNS * t["flowdpg"] * steps["flowdpg"])
            qam_share = t["qam"] * steps["qam"] / per_seed
            rows.append((T, B, t, per_seed, qam_share))
    print("| T | batch | " + " | ".join(train.NAMES[m] for m in MAIN)
          + " | training s / seed | QAM's share |")
    print("|---|---|" + "---|" * (len(MAIN) + 2))
    for T, B, t, per_seed, qam_share in rows:
        print(f"| {T} | {B} | " + " | ".join(f"{1000 * t[m]:.1f}" for m in MAIN)
              + f" | {per_seed:.0f} | {100 * qam_share:.0f} % |")
    print("(three seeds of the three tables on two cores: about 1.5 x the per-seed figure, "
          "training alone)")


if __name__ == "__main__":
    main()
