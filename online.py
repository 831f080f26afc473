"""The online phase's data (Algorithm alg:main, lines 15-19): the rollout workers, D_on's
collection, the episode budget (--online-episodes), the learning curve (--eval-every), the deployed
policy's syncs, and L_BC on D_on.  train.train_phase calls these with its Phase; the loop itself,
and the update, stay in train.py.
"""
import copy
import random

import numpy as np
import torch

import baselines
import distributed
from config import sarm_rcfg, seed_stream
from data import add_episodes, sample
from distributed import WORLD
from flowdpg import flow_terms, sq_norm
from rollouts import RolloutWorker, evaluate, make_policy, operator_stop, rollout


def start_workers(phase, agent, cfg, norm):
    """Online, with --async-rollouts: the rollout workers (rank 0 holds them), each its own seed
    stream."""
    chunk = baselines.BASELINES.get(agent.method, {}).get("chunk", baselines.ode_chunk)
    use_worker = cfg.async_rollouts and not agent.modules and chunk is baselines.ode_chunk
    if cfg.async_rollouts and not use_worker:
        print(f"[{phase.name}] in-process rollouts: the rollout worker runs the plain ODE "
              "policies only (no modules of their own)")
    if use_worker and WORLD.rank == 0:
        phase.workers = [RolloutWorker(cfg, norm, phase.deployed,
                                       seed_stream(cfg.seed, "online_episodes",
                                                   phase.n_episodes + 50_000_000 * i))
                         for i in range(cfg.rollout_workers)]


def collect_rollouts(phase, agent, k, cfg, spec, norm, sarm, need=None):
    """D_on <- D_on + episodes of the deployed policy: the workers' (polled; the first call, or
    need, waits for one), or in process every rollout_every steps (need given, under an episode
    budget: exactly when need is True).  Rank 0's episodes go to every rank: one D_on.  Under
    --online-episodes D_on takes no episode past the budget."""
    episodes = []
    due = (phase.on_buf is None or (k - 1) % cfg.rollout_every == 0) if need is None else need
    if phase.workers:
        episodes = [e for i, w in enumerate(phase.workers)
                    for e in w.poll(block=(phase.on_buf is None or bool(need)) and i == 0)]
    elif WORLD.rank == 0 and due:
        sampler = baselines.chunk_sampler(agent.method, phase.deployed, phase.deployed_modules, cfg,
                                          agent.bcfg)
        policy = make_policy(phase.deployed, norm, cfg, phase.pol_gen, sampler, explore=True)
        seeds = [seed_stream(cfg.seed, "online_episodes", phase.n_episodes + i)
                 for i in range(cfg.rollout_episodes)]
        episodes = rollout(spec, policy, seeds, stop=operator_stop(cfg, norm))
    episodes = distributed.share(episodes)
    if episodes:
        phase.n_episodes += len(episodes)       # every episode drawn: the next env seeds follow on
        # add_episodes reports and drops the others
        stable = [e for e in episodes if not e["unstable"]]
        room = cfg.online_episodes - phase.n_kept if cfg.online_episodes else len(stable)
        if len(stable) > room:                  # the budget is met: nothing past it
            episodes = stable = stable[:room]
        phase.n_kept += len(stable)
        phase.n_chunks += sum(len(e["plan_starts"]) for e in stable)
        phase.n_success += sum(bool(e["success"]) for e in stable)
        phase.n_stopped += sum(bool(e.get("stopped")) for e in stable)
        phase.on_buf, phase.d_on_metrics = add_episodes(
            phase.on_buf, episodes, cfg.horizon, spec, sarm, sarm_rcfg(cfg), norm,
            cfg.oracle_reward or cfg.oracle_reward_on, cfg.device, phase.name,
            cfg.online_execute == 0)


def budget_steps(phase, agent, cfg, spec, norm, sarm):
    """The online phase's steps under an episode budget (--online-episodes N): step k runs once
    updates_per_chunk x (executed chunks in D_on) >= k, collecting (or waiting for the worker)
    whenever no update is owed, until D_on holds N episodes and every update they are owed is done.
    So the number of updates per collected chunk is fixed, whatever the speeds of the learner and
    the worker.  phase.n_steps, 0 while unknown, becomes the last step once D_on is full."""
    k = phase.k0
    while True:
        owed = int(cfg.updates_per_chunk * phase.n_chunks)
        full = phase.n_kept >= cfg.online_episodes
        if full:
            phase.n_steps = owed
            if k >= owed:
                return
        elif k >= owed:                                   # nothing owed: more data first
            collect_rollouts(phase, agent, k + 1, cfg, spec, norm, sarm, need=True)
            continue
        elif phase.workers:                               # whatever the worker has sent meanwhile
            collect_rollouts(phase, agent, k + 1, cfg, spec, norm, sarm, need=False)
        k += 1
        yield k


def curve_point(phase, agent, cfg, spec, norm, logger, k):
    """One point of the online learning curve: the policy as it would be deployed now (its EMA
    weights where there is one, the deployment's x0 rule) on the curve's own episodes
    (rollouts.EVAL_SEED_BASE).  The training's random streams are saved and restored around it, so
    the curve changes nothing it measures."""
    streams = (torch.random.get_rng_state(), np.random.get_state(), random.getstate())
    pol = copy.deepcopy(agent.policy).eval()
    policy = make_policy(pol, norm, cfg, torch.Generator().manual_seed(cfg.seed),
                         baselines.chunk_sampler(agent.method, pol, copy.deepcopy(agent.modules),
                                                 cfg, agent.bcfg))
    res, _ = evaluate(spec, policy, cfg.curve_episodes, cfg.seed, kind="curve")
    torch.random.set_rng_state(streams[0])
    np.random.set_state(streams[1])
    random.setstate(streams[2])
    logger.log(phase.name, k, {"curve/episodes": phase.n_kept, "curve/success": res["success"],
                               "curve/avg": res["avg"]})
    print(f"[{phase.name}] learning curve: {phase.n_kept} online episodes, "
          f"success {res['success']:.0%} (Avg {res['avg']:.0%}, {cfg.curve_episodes} episodes)",
          flush=True)


def sync_deployed(phase, agent):
    """pi_deployed <- pi_theta (Algorithm 1, every N_sync steps), in process and in every worker."""
    phase.deployed.load_state_dict(agent.policy.state_dict())
    baselines.load_modules_state(phase.deployed_modules,
                                 baselines.modules_state_dict(agent.modules))
    for w in phase.workers:
        w.sync(phase.deployed)


def d_on_bc(phase, agent, cfg, k, n):
    """L_BC of the actor on n chunks of D_on (logged online: does the policy fit the data it
    collects?), with its own draws (the "diagnostic" stream), so that the training's batches and
    noise are untouched."""
    g = torch.Generator().manual_seed(seed_stream(cfg.seed, "diagnostic", k))
    b = sample(phase.on_buf, n, g)
    x0 = torch.randn(b["a"].shape, generator=g).to(b["a"].device)
    t = torch.rand(len(x0), generator=g).to(b["a"].device)
    with torch.no_grad():
        f = flow_terms(agent.actor, b["s"], b["a"], x0, t)
    return sq_norm(f["v_t"] - f["u_t"]).mean().item()
