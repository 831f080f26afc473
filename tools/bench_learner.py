"""Benchmark (not a test): the learner's update rate at the toy and airpods presets, and the other
parts of a seed's wall time.

    python -m tools.bench_learner             # both presets, every path, 5 repeats of 20 updates
    python -m tools.bench_learner --presets airpods --repeats 7
    python -m tools.bench_learner --pipeline  # also a 50-episode evaluation, SARM, Table q2 trials

One update is `train.update(agent, batch, cfg, k)` as the phases call it (diagnostics on log steps
only), its batch drawn by `train.mixed_batch` from a buffer of the env's shapes, at the preset's
sizes and threads.
  BC        the actor's L_BC + mu L_cons (no critic)
  FlowDPG   Eqs. (project)-(cons) and the critics' Eqs. (vloss), (qloss) with their EMA targets
  critic    FlowDPG's critic half alone (update(actor=False)): its share of FlowDPG's update
The paths, each the same code:
  eager     as train.py runs it
  compile   torch.compile of v_theta and of the critics' objective (inductor's C++ kernels; compile
            time printed apart)
  twin      the twin critics as one batched network: torch.func.vmap of Q_phi_1's module over both
            critics' stacked weights (the same arithmetic in one batched matmul per layer)
  threads2  eager with 2 torch threads: a run alone on two cores (the presets keep 1, so that two
            seeds share the two cores)
Time: the median over --repeats of the mean of --steps updates, paths and methods interleaved after
a warm-up.
Then where the eager update's time goes (torch.profiler: the share of matrix products, GELU and
attention) and the two rates that bound it: torch's single-thread matmul against numpy's on the
DiT's largest shape, and tanh against an add on its MLP activations.
The last line: `airpods FlowDPG update: X ms fast, Y ms eager, Z x`, fast = the quickest one-thread
path.
"""
import argparse
import statistics
import time
import types

import numpy as np
import torch

import train
from config import PRESETS, Config
from data import Normalizer, env_spec

PATHS = ("eager", "compile", "twin", "threads2")
METHODS = ("bc", "flowdpg", "critic")


def env_dims(cfg):
    env = env_spec(cfg)["make"]()
    return env.observation_space.shape[0], env.action_space.shape[0]


def buffer(n, obs_dim, act_dim, horizon, seed=0):
    """D_off's keys and shapes (data.to_tensors): s (N, S), a (N, H, A) in [-1, 1],
    r, done, phi (N,)."""
    g = torch.Generator().manual_seed(seed)
    f = lambda *shape: torch.randn(*shape, generator=g)
    return {"s": f(n, obs_dim), "a": torch.rand(n, horizon, act_dim, generator=g) * 2 - 1,
            "r": f(n), "s_next": f(n, obs_dim), "done": (torch.rand(n, generator=g) < 0.01).float(),
            "phi": torch.rand(n, generator=g), "phi_next": torch.rand(n, generator=g)}


class Compiled:
    """Where train.update calls agent.actor_fwd / agent.critic_fwd (DDP's hook), a torch.compile'd
    module."""

    def __init__(self, module):
        self.fn = torch.compile(module)

    def __call__(self, *args):
        return self.fn(*args)


def twin_q_both(head, s, a, target=False):
    """(Q_1, Q_2) at (s, a) as ValueHead.q_both, both critics in one vmapped call over their stacked
    weights."""
    n1, n2 = (head.q1_target, head.q2_target) if target else (head.q1, head.q2)
    stacked = {name: torch.stack([p1, p2])
               for (name, p1), (_, p2) in zip(n1.named_parameters(), n2.named_parameters())}
    q = torch.func.vmap(lambda w, x: torch.func.functional_call(n1, w, (x,)),
                        in_dims=(0, None))(stacked, head._sa(s, a))
    return q[0].squeeze(-1), q[1].squeeze(-1)


def agents_for(cfg, obs_dim, act_dim):
    """{(path, method): agent}, every agent from the same initial weights."""
    out = {}
    for path in PATHS:
        for method in METHODS:
            torch.manual_seed(cfg.seed)
            agent = train.make_agent(cfg, obs_dim, act_dim, "bc" if method == "bc" else "flowdpg")
            if path == "compile":
                agent.actor_fwd, agent.critic_fwd = (Compiled(agent.actor),
                                                     Compiled(agent.critic_obj))
            if path == "twin":
                agent.critic.q_both = types.MethodType(twin_q_both, agent.critic)
            out[(path, method)] = agent
    return out


def run_updates(agent, method, buf, cfg, gen, k0, n):
    for k in range(k0, k0 + n):
        batch = train.mixed_batch(buf, None, cfg.batch_size, cfg.online_ratio, gen)
        agent.actor.train()
        train.update(agent, batch, cfg, k, diagnostics=k % cfg.log_every == 0,
                     actor=method != "critic")


def time_updates(preset, repeats, steps):
    """{(path, method): median ms per update}, {path: warm-up s} at a preset's sizes."""
    cfg = Config(env=preset, **PRESETS[preset])
    obs_dim, act_dim = env_dims(cfg)
    buf = buffer(20_000, obs_dim, act_dim, cfg.horizon)
    agents, gen = agents_for(cfg, obs_dim, act_dim), torch.Generator().manual_seed(0)
    k0 = cfg.n_warmup + 1                           # lambda at lambda_max, as for most of a run
    warm = {}
    for (path, method), agent in agents.items():   # warm-up: compiles, allocator, caches
        torch.set_num_threads(2 if path == "threads2" else cfg.threads)
        t0 = time.perf_counter()
        run_updates(agent, method, buf, cfg, gen, k0, 3)
        warm[path] = warm.get(path, 0.0) + time.perf_counter() - t0
    times = {key: [] for key in agents}
    for rep in range(repeats):
        for (path, method), agent in agents.items():
            torch.set_num_threads(2 if path == "threads2" else cfg.threads)
            t0 = time.perf_counter()
            run_updates(agent, method, buf, cfg, gen, k0 + 3 + rep * steps, steps)
            times[(path, method)].append(1000 * (time.perf_counter() - t0) / steps)
    torch.set_num_threads(cfg.threads)
    return cfg, {key: statistics.median(v) for key, v in times.items()}, warm


def time_pipeline(preset, episodes, q2_trials):
    """Seconds of an evaluation of `episodes` episodes (an untrained policy: no episode ends early,
    the longest case), of SARM's training at the preset's steps, and of q2_trials trials per family
    of Table q2."""
    from rollouts import disturbance_table, evaluate, make_policy
    from sarm import SARMConfig, train_sarm
    cfg = Config(env=preset, **PRESETS[preset], run_dir="")
    torch.set_num_threads(cfg.threads)
    spec, (obs_dim, act_dim) = env_spec(cfg), env_dims(cfg)
    torch.manual_seed(0)
    agent = train.make_agent(cfg, obs_dim, act_dim, "bc")
    norm = Normalizer(np.zeros(obs_dim), np.ones(obs_dim), -np.ones(act_dim), np.ones(act_dim))
    out = {}
    t0 = time.perf_counter()
    evaluate(spec, make_policy(agent.policy.eval(), norm, cfg, torch.Generator().manual_seed(0)),
             episodes, 0)
    out[f"evaluation, {episodes} episodes"] = time.perf_counter() - t0
    # about the annotated share of the preset's D_off
    n_rows = 60_000 if preset == "airpods" else 4_000
    g = np.random.default_rng(0)
    z = g.integers(0, len(spec["stage_names"]) + 1, n_rows)
    t0 = time.perf_counter()
    train_sarm(g.normal(size=(n_rows, obs_dim)), z, g.random(n_rows), len(spec["stage_names"]),
               SARMConfig(steps=cfg.sarm_steps), log=lambda *a: None)
    out[f"SARM, {cfg.sarm_steps} steps"] = time.perf_counter() - t0
    if "make_disturbed" in spec and q2_trials:
        import tempfile
        pol = agent.policy.eval()
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as run:
            disturbance_table(spec, {"Offline": pol, "+Online": pol}, norm, cfg, q2_trials, run)
        s = time.perf_counter() - t0
        out[f"Table q2, {q2_trials} trials per family and policy"] = s
        out[f"Table q2 at {cfg.disturbance_trials} trials (projected)"] = (
            s * cfg.disturbance_trials / q2_trials)
    return out


def profile_shares(preset, method, n=10):
    """{kernel group: share of self CPU time} over n eager updates of method at a preset's sizes."""
    from torch.profiler import ProfilerActivity, profile
    cfg = Config(env=preset, **PRESETS[preset])
    torch.set_num_threads(cfg.threads)
    obs_dim, act_dim = env_dims(cfg)
    buf, gen = buffer(5_000, obs_dim, act_dim, cfg.horizon), torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    agent = train.make_agent(cfg, obs_dim, act_dim, method)
    run_updates(agent, method, buf, cfg, gen, cfg.n_warmup + 1, 3)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run_updates(agent, method, buf, cfg, gen, cfg.n_warmup + 4, n)
    rows = [(e.key, e.self_cpu_time_total) for e in prof.key_averages()]
    total = sum(t for _, t in rows)
    groups = {"matrix products": ("aten::mm", "aten::addmm", "aten::bmm"), "GELU": ("aten::gelu",),
              "attention": ("aten::_scaled_dot_product",)}
    out = {g: sum(t for k, t in rows if k.startswith(pre)) / total for g, pre in groups.items()}
    out["the rest"] = 1 - sum(out.values())
    return out


def kernel_rates(repeats=200):
    """(torch GFLOP/s, numpy GFLOP/s) of (1280 x 64) @ (64 x 256), and (tanh us, add us)
    on 1280 x 256, 1 thread."""
    torch.set_num_threads(1)

    def us(f):
        for _ in range(10):
            f()
        t0 = time.perf_counter()
        for _ in range(repeats):
            f()
        return 1e6 * (time.perf_counter() - t0) / repeats
    a, b, x = torch.randn(1280, 64), torch.randn(64, 256), torch.randn(1280, 256)
    an, bn, out = a.numpy(), b.numpy(), torch.empty_like(x)
    flop = 2 * 1280 * 64 * 256
    return (flop / us(lambda: a @ b) / 1e3, flop / us(lambda: an @ bn) / 1e3,
            us(lambda: torch.tanh(x, out=out)), us(lambda: torch.add(x, x, out=out)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", nargs="+", choices=("toy", "airpods"), default=["toy", "airpods"])
    p.add_argument("--repeats", type=int, default=5,
                   help="timed rounds per path and method (median; >= 5)")
    p.add_argument("--steps", type=int, default=20, help="updates per round")
    p.add_argument("--pipeline", action="store_true",
                   help="also time an evaluation, SARM and Table q2")
    p.add_argument("--episodes", type=int, default=50, help="--pipeline: evaluation episodes")
    p.add_argument("--q2-trials", type=int, default=2,
                   help="--pipeline: Table q2 trials per family and policy")
    args = p.parse_args(argv)
    if args.repeats < 5 or args.steps < 1 or args.episodes < 1 or args.q2_trials < 0:
        p.error("--repeats must be >= 5, --steps and --episodes >= 1, --q2-trials >= 0")
    ratio_line = None
    for preset in args.presets:
        cfg, ms, warm = time_updates(preset, args.repeats, args.steps)
        print(f"\n{preset} preset: batch {cfg.batch_size}, H {cfg.horizon}, "
              f"DiT {cfg.dit_depth} x {cfg.dit_dim}, critics {cfg.critic_layers} x "
              f"{cfg.critic_hidden}; median of {args.repeats} x {args.steps} updates")
        print("| path | threads | warm-up s | BC ms | BC upd/s | FlowDPG ms | FlowDPG upd/s | "
              "critic ms (share) |")
        print("|---|---|---|---|---|---|---|---|")
        for path in PATHS:
            b, f, c = (ms[(path, m)] for m in METHODS)
            print(f"| {path} | {2 if path == 'threads2' else cfg.threads} | {warm[path]:.1f} | "
                  f"{b:.1f} | {1000 / b:.1f} | {f:.1f} | {1000 / f:.1f} | "
                  f"{c:.1f} ({100 * c / f:.0f} %) |")
        fast = min((p_ for p_ in PATHS if p_ != "threads2"), key=lambda p_: ms[(p_, "flowdpg")])
        for m in ("bc", "flowdpg"):
            print(f"{preset} {m}: {ms[('eager', m)] / ms[(fast, m)]:.2f} x eager on the {fast} "
                  f"path; {ms[('eager', m)] / ms[('threads2', m)]:.2f} x with 2 threads")
        e, f_ = ms[("eager", "flowdpg")], ms[(fast, "flowdpg")]
        ratio_line = (f"{preset} FlowDPG update: {f_:.1f} ms fast ({fast}), {e:.1f} ms eager, "
                      f"{e / f_:.2f} x")
        for m in ("bc", "flowdpg"):
            shares = profile_shares(preset, m)
            print(f"{preset} {m}, eager, share of the update's CPU time: "
                  + ", ".join(f"{k} {100 * v:.0f} %" for k, v in shares.items()))
        if args.pipeline:
            for what, s in time_pipeline(preset, args.episodes, args.q2_trials).items():
                print(f"{preset} {what}: {s:.1f} s")
    mm_torch, mm_numpy, tanh_us, add_us = kernel_rates()
    blas = "MKL" if "USE_MKL=ON" in torch.__config__.show() else "its BLAS"
    print(f"\n1 thread: (1280 x 64) @ (64 x 256) at {mm_torch:.0f} GFLOP/s in torch ({blas}), "
          f"{mm_numpy:.0f} GFLOP/s in numpy; tanh of 1280 x 256 takes {tanh_us:.0f} us, "
          f"an add {add_us:.0f} us")
    print(ratio_line)


if __name__ == "__main__":
    main()
