"""A fresh critic on a run's data: the value head of other settings, trained critic-only.

tools.airpods_critic_check --refit steers a policy with it; tools.branch_online --refit-critic
starts an online phase from it.
"""
import time

import numpy as np
import torch

from config import iql_cfg, sarm_rcfg, sub_config
from data import (
    chunk_episodes,
    env_spec,
    label_rewards,
    offline_demos,
    sarm_extra_demos,
    to_tensors,
)
from sarm import SARMConfig, train_sarm
from train import make_agent, mixed_batch, update


def refit_critic(cfg, norm, n_updates, d_on=None, seed=0):
    """A fresh value head of cfg's critic settings, trained n_updates critic-only steps
    (train.update, Eqs. (vloss)-(qloss)) on D_off rebuilt as train.run_one builds it (the
    demonstrations, SARM trained on the annotated ones, Eq. (chunkreward)) and, given d_on, on
    mixed batches at cfg.online_ratio.  IQL's critic never reads the actor, so with n_updates =
    N_off it is the critic that a run of these settings trains, up to its batch stream.  Returns
    the agent, whose critic and critic optimiser hold it."""
    spec = env_spec(cfg)
    demos = offline_demos(cfg)
    chunks = chunk_episodes(demos, cfg.horizon, spec["time_in_obs"])
    annotated = demos[:max(1, int(SARMConfig.annotated_fraction * len(demos)))] + \
        sarm_extra_demos(cfg)
    sarm, _ = train_sarm(*(np.concatenate([e[key] for e in annotated])
                           for key in ("obs", "stage", "progress")), len(spec["stage_names"]),
                         sub_config(SARMConfig, cfg, steps="sarm_steps"), seed=cfg.seed,
                         log=lambda *a, **k: None)
    off = to_tensors(chunks, label_rewards(chunks, sarm.to("cpu"), sarm_rcfg(cfg),
                                           cfg.oracle_reward), norm, cfg.device)
    torch.manual_seed(seed)
    agent = make_agent(cfg, len(norm.obs_mean), len(norm.act_low), "flowdpg")
    gen = torch.Generator().manual_seed(seed)
    iql = iql_cfg(cfg)                  # the value head's settings, older runs' defaults filled in
    print(f"[refit] {n_updates} critic updates on D_off ({len(off['r'])} chunks)"
          + (f" and D_on ({len(d_on['r'])} chunks) at online_ratio {cfg.online_ratio}"
             if d_on else "") + f": {iql.n_critics} critics"
          + (", LayerNorm" if iql.layer_norm else ""), flush=True)
    t0 = time.time()
    for k in range(1, n_updates + 1):
        m = update(agent, mixed_batch(off, d_on, cfg.batch_size, cfg.online_ratio, gen), cfg, k,
                   diagnostics=False, actor=False)
        if k % max(1, n_updates // 4) == 0:
            print(f"    update {k}, {time.time() - t0:.0f} s: v_loss {m['critic/v_loss']:.4f} "
                  f"q_loss {m['critic/q_loss']:.4f}", flush=True)
    return agent
