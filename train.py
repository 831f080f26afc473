"""FlowDPG offline-to-online training, Algorithm 1 (alg:main), top to bottom.

    python train.py --env toy                      # BC, FlowDPG (offline), FlowDPG (+online); prints the table
    python train.py --env toy --seeds 0 1 2        # the same for 3 seeds, mean +- std (README numbers)
    python train.py --env toy --method bptt        # one method (bc, flowdpg, bptt, adjoint, a baseline) or a comma list
    python train.py --env toy --resume             # continue an interrupted run in its run folder
    python train.py --eval-only RUN/policy_flowdpg_online.pt   # evaluate a saved policy
    python train.py --env airpods                  # the same pipeline on the MuJoCo task (+ Table q2_disturbance)
    python train.py --summarize runs/airpods-all   # mean +- std of runs/airpods-all/s<seed>/ run separately
    python train.py --summarize runs/bc-s0,runs/fd-s0 runs/bc-s1,runs/fd-s1   # one method per folder, per seed
    python train.py --disturbance-table RUN        # Table q2_disturbance for a finished airpods run
    torchrun --standalone --nproc_per_node 2 train.py --env toy   # data-parallel learner (distributed.py)

Pipeline (Sec. 3.3):
  1. demonstrations D_off from the env's scripted demonstrator, chunked into (o_t, a_{t:t+H}, o_{t+H});
  2. SARM pretrained on an annotated subset (labels from the env's privileged stage detector), frozen, and
     used to label every chunk's reward with Eq. (chunkreward), offline data and online rollouts alike;
  3. offline phase: actor v_theta, twin critics and V trained together for N_off steps (``update``);
  4. online phase: rollouts of the deployed policy are appended to D_on, mini-batches are drawn 1:1 from
     D_off and D_on (--online-ratio), and the deployed policy is synced every N_sync steps.  The rollouts come
     from the learner's process between updates (default: reproducible under a seed) or, with
     --async-rollouts, from a RolloutWorker process that runs alongside the learner;
  5. evaluation on fresh seeds: per-stage success (stage reached, retries allowed), Overall, Avg, return
     (Table main_airpods' layout); on airpods also the recovery rate of the offline and +online policies
     under each disturbance family (Table q2_disturbance) and a GIF of one rollout.
Policies are sampled by the Euler ODE solve and the first `execute` actions of each chunk are run before
re-planning (receding horizon; execute 0 runs the whole chunk, as the toy does).

Methods: bc = lambda 0, no critic in the actor loss; flowdpg = Eqs. (project)-(cons); bptt / adjoint =
vanilla DPG through the ODE (App. A), blended like FlowDPG: (1 - lam) L_BC + mu L_cons + lam L_DPG / mean|Q|
(the TD3+BC normalisation, since raw -Q has no natural scale next to L_BC); rabc, awr, recap, dsrl, pld,
rlt, qam = the baselines of Table main_airpods (baselines.py; tables.py prints the tables).

A run folder holds config.json, metrics.jsonl, checkpoints (ckpt_<phase>.pt, resumable), the policies
(policy_<phase>.pt), results.{md,csv,json} and plots (curves.png, stage_coverage.png, rollout_values.png; for
the toy also toy_rollouts.png; for airpods also policy_rollout.gif and disturbance.{md,csv,json}).

This file is the algorithm; beside it: config.py (Config, presets, the command line), data.py (env specs, normaliser, chunks, rewards, buffers), rollouts.py
(the deployed policy, rollouts, evaluation, the rollout worker), reports.py (plots and tables), checkpoints.py,
distributed.py (under torchrun: what each rank does; a plain `python train.py` is world size 1).
"""
import copy
import dataclasses
import math
import os
import random
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

import baselines
import distributed
from checkpoints import (Logger, load_ckpt, open_run_dir, rng_state, save_ckpt, save_policy, saved_evaluation,
                         set_rng_state)
from config import NAMES, Config, method_list, parse_args
from data import Normalizer, add_episodes, cat_buffers, chunk_episodes, env_spec, label_rewards, sample, to_tensors
from dit import DiTConfig, VelocityField
from distributed import WORLD
from flowdpg import (FlowDPGConfig, add_grads, dpg_adjoint_grad, dpg_bptt_loss, flowdpg_loss, lambda_schedule,
                     update_direction_cosine)
from iql import CriticObjective, IQLConfig, ValueHead, update_targets
from reports import summarize_dir, summarize_runs, summarize_seeds, write_run_plots, write_table
from rollouts import (RolloutWorker, disturbance_table, disturbance_table_of_run, eval_only, evaluate, make_policy,
                      rollout)
from sarm import RewardConfig, SARMConfig, train_sarm

# ============================================================================ models and the update
@dataclass
class Agent:
    actor: VelocityField
    head: ValueHead
    opt_actor: torch.optim.Optimizer
    opt_critic: torch.optim.Optimizer
    method: str
    ema: VelocityField = None     # EMA of the actor's weights (cfg.ema_decay > 0), else None
    extra: dict = None            # a baseline's own modules and optimisers (baselines.make_extra), else {}
    bcfg: baselines.BaselineConfig = None
    critic_obj: CriticObjective = None    # Eqs. (vloss) + (qloss) of head as one module
    actor_fwd: torch.nn.Module = None     # inside a phase under torchrun: DDP(actor) and DDP(critic_obj), which
    critic_fwd: torch.nn.Module = None    # the losses call so that backward averages over ranks (distributed.py)

    @property
    def policy(self):
        """The weights that are evaluated, saved and deployed: the EMA copy where there is one."""
        return self.actor if self.ema is None else self.ema


def make_agent(cfg, obs_dim, act_dim, method, base=None):
    """Actor v_theta, value head and optimisers; a baseline's own modules in extra.  Baselines that adapt a
    frozen BC policy (baselines.FROZEN_BASE) start from a copy of base, the trained BC actor."""
    dcfg = DiTConfig(horizon=cfg.horizon, action_dim=act_dim, state_dim=obs_dim, dim=cfg.dit_dim,
                     depth=cfg.dit_depth, heads=cfg.dit_heads)
    if method in baselines.FROZEN_BASE:
        actor = copy.deepcopy(base).train()
    else:
        actor = (baselines.make_recap_actor(dcfg) if method == "recap" else VelocityField(dcfg)).to(cfg.device)
    head = ValueHead(obs_dim, cfg.horizon * act_dim, iql_cfg(cfg)).to(cfg.device).eval()  # train mode: update()
    opt_a = torch.optim.AdamW(actor.parameters(), lr=cfg.lr_actor, weight_decay=cfg.weight_decay, fused=True)
    critic_params = [*head.v.parameters(), *head.q1.parameters(), *head.q2.parameters()]
    opt_c = torch.optim.AdamW(critic_params, lr=cfg.lr_critic, weight_decay=cfg.weight_decay, fused=True)
    ema = copy.deepcopy(actor).requires_grad_(False) if cfg.ema_decay > 0 else None
    bcfg = baselines.BaselineConfig(mu_cons=cfg.mu_cons if cfg.use_cons else 0.0,     # the same L_BC as BC's
                                    dsrl_noise_scale=cfg.dsrl_noise_scale, pld_scale=cfg.pld_scale,
                                    rlt_beta=cfg.rlt_beta)
    extra = baselines.make_extra(method, actor, obs_dim, act_dim, cfg.horizon, bcfg, cfg.lr_actor, cfg.device) \
        if method in baselines.METHODS else {}
    return Agent(actor, head, opt_a, opt_c, method, ema, extra, bcfg, CriticObjective(head, cfg.tau, cfg.gamma, cfg.horizon))


def iql_cfg(cfg):
    """The value head's configuration of a run's config (a Config, or a saved run's namespace; one older than
    the layer-norm or dropout field gets its default, off)."""
    return IQLConfig(cfg.tau, cfg.gamma, cfg.rho, cfg.critic_hidden, cfg.critic_layers,
                     getattr(cfg, "critic_layer_norm", False), getattr(cfg, "critic_dropout", 0.0))


def chunk_sampler(ag, pol, extra, cfg):
    """A baseline's deployed policy as a pure function (s, x0) -> chunk (the ODE solve and its own modules);
    None for the flow methods, whose policy is the ODE solve of pol alone (rollouts.make_policy)."""
    if ag.method not in baselines.METHODS:
        return None
    return lambda s, x0: baselines.sample_chunk(ag.method, pol, extra, s, x0, cfg.ode_steps, ag.bcfg)


def lr_factor(cfg, k, n_steps, online):
    """Learning-rate multiplier at step k (1-based) of a phase of n_steps: 1, or cosine from 1 down to 0;
    times online_lr_scale in the online phase."""
    f = 1.0 if cfg.lr_schedule == "constant" else 0.5 * (1 + math.cos(math.pi * (k - 1) / n_steps))
    return f * (cfg.online_lr_scale if online else 1.0)


def flowdpg_cfg(cfg):
    return FlowDPGConfig(cfg.alpha, cfg.eps, cfg.lambda_max, cfg.n_warmup, cfg.mu_cons, cfg.use_cons, cfg.adaptive)


def actor_step(ag: Agent, b, cfg, k, diagnostics=True):
    """The actor half of a learner step: the method's loss, one optimiser step, then the EMA of the weights."""
    fcfg = flowdpg_cfg(cfg)
    lam = 0.0 if ag.method == "bc" else lambda_schedule(k, cfg.lambda_max, cfg.n_warmup)
    q_fn = lambda s, a: ag.head.q_min(s, a)
    # ---- actor: Eqs. (project), (qgrad), (adaptive), (target), (flowdpgloss), (cons)
    ag.opt_actor.zero_grad(set_to_none=True)
    if ag.method in baselines.METHODS:      # the comparison of Table main_airpods (baselines.py)
        m = baselines.actor_update(ag.method, ag.actor, ag.opt_actor, ag.extra, ag.head, b, ag.bcfg, k,
                                   cfg.ode_steps, cfg.grad_clip)
        ema_step(ag, cfg)
        return m
    v = ag.actor_fwd or ag.actor            # DDP(actor) under torchrun: backward averages over the ranks
    if ag.method in ("bc", "flowdpg"):
        loss, m = flowdpg_loss(v, q_fn, b["s"], b["a"], lam, fcfg, diagnostics=diagnostics)
        loss.backward()
    else:                                   # vanilla DPG through the ODE (App. A), blended with L_BC
        loss, m = flowdpg_loss(v, None, b["s"], b["a"], lam, fcfg)   # (1 - lam) L_BC + mu L_cons
        x0 = torch.randn_like(b["a"])
        if ag.method == "bptt":
            dpg, _, q = dpg_bptt_loss(v, q_fn, b["s"], x0, cfg.ode_steps)
            scale = lam / (q.abs().mean().item() + 1e-6)
            (loss + scale * dpg).backward()
        else:
            loss.backward()
            grads, _, q = dpg_adjoint_grad(ag.actor, q_fn, b["s"], x0, cfg.ode_steps)
            grads = [g * (lam / (q.abs().mean().item() + 1e-6)) for g in grads]   # this rank's TD3+BC scale
            add_grads(list(ag.actor.parameters()), distributed.average_grads(grads))  # autograd.grad bypasses DDP
        m["actor/q_policy"] = q.mean().item()
    m["actor/grad_norm"] = torch.nn.utils.clip_grad_norm_(ag.actor.parameters(), cfg.grad_clip).item()
    ag.opt_actor.step()
    ema_step(ag, cfg)
    return m


def ema_step(ag, cfg):
    if ag.ema is not None:                  # theta_ema <- d theta_ema + (1 - d) theta; the losses train theta
        with torch.no_grad():
            torch._foreach_lerp_(list(ag.ema.parameters()), list(ag.actor.parameters()), 1 - cfg.ema_decay)


def update(ag: Agent, b, cfg, k, diagnostics=True, actor=True):
    """One learner step k (Algorithm alg:main, lines 5-14): actor, then critics and V, then EMA targets.
    diagnostics=False skips the logged-only extras (Q-discrepancy, V and min-Q means); actor=False updates
    the critics only (the online critic warm-up)."""
    m = actor_step(ag, b, cfg, k, diagnostics) if actor else {}
    # ---- critics: Eqs. (vloss), (qloss); BC has no critic
    if ag.method != "bc":
        ag.head.train()                     # --critic-dropout acts in these two losses only (iql.py)
        lv, lq = (ag.critic_fwd or ag.critic_obj)(b["s"], b["a"], b["r"], b["s_next"], b["done"])
        ag.head.eval()
        ag.opt_critic.zero_grad(set_to_none=True)
        (lv + lq).backward()
        torch.nn.utils.clip_grad_norm_(ag.opt_critic.param_groups[0]["params"], cfg.grad_clip)
        ag.opt_critic.step()
        update_targets(ag.head, cfg.rho)
        m.update({"critic/v_loss": lv.item(), "critic/q_loss": lq.item()})
        if diagnostics:
            with torch.no_grad():
                m.update({"critic/v_mean": ag.head.value(b["s"]).mean().item(),
                          "critic/q_min_mean": ag.head.q_min(b["s"], b["a"]).mean().item()})
    for key, val in m.items():
        if not np.isfinite(val):
            raise FloatingPointError(f"{key} became {val} at {ag.method} step {k}; stopping (last checkpoint kept)")
    return m


# ============================================================================ one training phase
def mixed_batch(off_buf, on_buf, n, ratio, gen):
    """Algorithm 1's mini-batch: from D_off alone offline (on_buf None); online, int(n (1 - ratio)) rows from
    D_off, then the rest from D_on (ratio 0.5: the paper's ~1:1; --online-ratio)."""
    if on_buf is None:
        return sample(off_buf, n, gen)
    n_off = int(n * (1 - ratio))
    return cat_buffers(sample(off_buf, n_off, gen), sample(on_buf, n - n_off, gen))


def train_phase(ag, phase, cfg, n_steps, off_buf, run, logger, spec=None, norm=None, sarm=None, deployed=None):
    """Offline phase (online=False: batches from D_off) or online phase (D_off : D_on by mixed_batch, rollouts
    of the deployed policy every rollout_every steps, sync every N_sync).  deployed: a copy of the actor
    (and, for a baseline, dep_extra a copy of its modules) that the rollouts run.  Returns (ag, done before):
    done before is True when --resume found the phase finished in its checkpoint (nothing trained)."""
    online, dep_extra = deployed is not None, copy.deepcopy(ag.extra)
    path = os.path.join(run, f"ckpt_{phase}.pt")
    # mini-batch draws: one stream per phase kind, the same for every method, so that methods compare paired
    # (FlowDPG with lambda_max = 0 is then BC, step for step). 10 and 9 are len("bc_offline") and
    # len("bc_online"): BC's offline stream is the one it drew when streams were seeded by phase name.
    gen = torch.Generator().manual_seed(cfg.seed * 7919 + (9 if online else 10) + 1_000_003 * WORLD.rank)
    pol_gen = torch.Generator().manual_seed(cfg.seed * 31 + 1)                 # x0 of the in-process rollouts
    on_buf, k0, n_eps = None, 0, 0
    if cfg.resume and os.path.exists(path):
        st = load_ckpt(path, ag)
        k0, on_buf, n_eps = st["step"], st.get("on_buf"), st.get("n_eps", 0)
        ranks = st.get("rank_states", [st])                          # one per torchrun rank (distributed.py)
        if len(ranks) != WORLD.size:
            raise ValueError(f"{path} was written by {len(ranks)} rank(s); resume it with the same number "
                             f"(torchrun --nproc_per_node {len(ranks)}), not {WORLD.size}")
        gen.set_state(ranks[WORLD.rank]["gen"]); pol_gen.set_state(ranks[WORLD.rank]["pol_gen"])
        set_rng_state(ranks[WORLD.rank]["rng"])
        if online:
            deployed.load_state_dict(st["deployed"])
            baselines.load_extra_state(dep_extra, st["deployed_extra"])
        print(f"[{phase}] resumed at step {k0}/{n_steps}")
        if st.get("done"):
            return ag, True
    if cfg.resume:              # lines logged after the checkpoint (all of them where there was none) go again
        logger.truncate(phase, k0)
    seed0 = 5_000_000 + 10_000 * cfg.seed
    use_worker = online and cfg.async_rollouts and not ag.extra and ag.method != "recap"
    if online and cfg.async_rollouts and not use_worker:
        print(f"[{phase}] in-process rollouts: the rollout worker runs the flow methods' policies only")
    workers = [RolloutWorker(cfg, norm, deployed, seed0 + n_eps + 50_000_000 * i)   # a seed stream each
               for i in range(cfg.rollout_workers)] if use_worker and WORLD.rank == 0 else []
    for prm in ag.actor.s_embed.parameters():        # Algorithm 1: "backbone frozen" online (--freeze-state-embed-online)
        prm.requires_grad_(not (online and cfg.freeze_state_embed_online))
    ag.actor_fwd, ag.critic_fwd = distributed.wrap(ag.actor), distributed.wrap(ag.critic_obj)  # same modules in one process
    nb = cfg.batch_size // WORLD.size                                             # this rank's part of the batch
    t0, diag_cos, don_diag = time.time(), [], {}
    try:
        for k in range(k0 + 1, n_steps + 1):
            eps = []
            if workers:                                                                 # D_on <- workers' rollouts
                eps = [e for i, w in enumerate(workers) for e in w.poll(block=on_buf is None and i == 0)]
            elif online and WORLD.rank == 0 and (on_buf is None or (k - 1) % cfg.rollout_every == 0):  # in-process
                eps = rollout(spec, make_policy(deployed, norm, cfg, pol_gen, chunk_sampler(ag, deployed, dep_extra, cfg), explore=True),
                              [seed0 + n_eps + i for i in range(cfg.rollout_episodes)])
            if online:
                eps = distributed.share(eps)                    # rank 0's episodes to every rank: one D_on
            if eps:
                n_eps += len(eps)
                on_buf, don_diag = add_episodes(on_buf, eps, cfg.horizon, spec, sarm, sarm_rcfg(cfg), norm,
                                                cfg.oracle_reward, cfg.device, phase)
            b = mixed_batch(off_buf, on_buf if online else None, nb, cfg.online_ratio, gen)
            for opt, lr in ((ag.opt_actor, cfg.lr_actor), (ag.opt_critic, cfg.lr_critic)):
                opt.param_groups[0]["lr"] = lr * lr_factor(cfg, k, n_steps, online)
            ag.actor.train()
            log_step = k % cfg.log_every == 0 or k == n_steps
            m = update(ag, b, cfg, k + (cfg.n_off if online else 0), diagnostics=log_step,
                       actor=not (online and k <= cfg.critic_warmup_on))
            if log_step:
                m = distributed.mean_metrics(m)                 # the global batch's losses (no-op in one process)
            m["actor/lr"] = ag.opt_actor.param_groups[0]["lr"]
            if online and k % cfg.n_sync == 0:                                          # sync pi_theta to deployment
                deployed.load_state_dict(ag.policy.state_dict())
                baselines.load_extra_state(dep_extra, baselines.extra_state_dict(ag.extra))
                for w in workers:
                    w.sync(deployed)
            if cfg.env == "toy" and ag.method in ("flowdpg", "bptt", "adjoint") and k % cfg.diag_every == 0 and WORLD.rank == 0:
                n, dg = min(64, len(b["s"])), torch.Generator().manual_seed(cfg.seed * 131 + k)  # own draws:
                x0 = torch.randn(b["a"][:n].shape, generator=dg).to(b["a"].device)   # the diagnostic leaves
                t = torch.rand(n, generator=dg).to(b["a"].device)                     # training's RNG alone
                c = update_direction_cosine(ag.actor, lambda s, a: ag.head.q_min(s, a), b["s"][:n], b["a"][:n],
                                            cfg.ode_steps, flowdpg_cfg(cfg), x0, t)
                m["diag/cos_flowdpg_bptt"] = c
                diag_cos.append(c)
            if log_step:
                m.update({"time/elapsed_s": time.time() - t0, **don_diag})
                logger.log(phase, k, m)
                cs = f" cos(FlowDPG,BPTT) {np.mean(diag_cos[-5:]):+.2f}" if diag_cos else ""
                qs = f" q_loss {m['critic/q_loss']:.3f}" if "critic/q_loss" in m else ""
                acs = (f" actor {m['actor/loss']:.3f}" if "actor/loss" in m else " critic warm-up") + \
                    "".join(f" {n} {m[key]:.{p}f}" for n, key, p in (("lam", "actor/lambda", 2), ("proj", "actor/proj_err", 3)) if key in m)
                print(f"\r[{phase}] step {k}/{n_steps}{acs}{qs}{cs}" + (f" D_on {len(on_buf['s'])}" if online else ""),
                      end="\n" if k == n_steps else "", flush=True)
            if k % cfg.ckpt_every == 0 or k == n_steps:
                extra = {"gen": gen.get_state(), "pol_gen": pol_gen.get_state(), "on_buf": on_buf, "n_eps": n_eps,
                         "done": k == n_steps}
                if online:
                    extra.update(deployed=deployed.state_dict(), deployed_extra=baselines.extra_state_dict(dep_extra))
                if WORLD.size > 1:                              # every rank's draws, for --resume under torchrun
                    extra["rank_states"] = distributed.gather({"gen": gen.get_state(), "pol_gen": pol_gen.get_state(),
                                                               "rng": rng_state()})
                if WORLD.rank == 0:
                    save_ckpt(path, ag, phase, k, extra)
        if WORLD.size > 1:
            distributed.check_in_sync([ag.actor, ag.head], phase)
            print(f"[{phase}] actor and critic weights identical on all {WORLD.size} ranks")
    finally:
        for w in workers:
            w.stop()
        ag.actor_fwd = ag.critic_fwd = None
    return ag, False


def sarm_rcfg(cfg):
    return RewardConfig(cfg.beta_stage, cfg.r_success, cfg.r_fail, cfg.use_progress, cfg.use_stage, cfg.use_terminal)


# ============================================================================ the whole run
def run_one(cfg):
    """Data -> SARM -> methods (offline, online) -> evaluation table.  Returns {row name: eval results}."""
    cfg = dataclasses.replace(cfg, device=distributed.init(cfg.device))     # torchrun: join the ranks
    methods = method_list(cfg.method)
    if WORLD.size > 1 and (cfg.batch_size % WORLD.size or set(methods) & set(baselines.METHODS)):
        raise ValueError(f"under torchrun the batch size must divide by the {WORLD.size} ranks (got {cfg.batch_size}) "
                         f"and the methods must be flow methods (bc, flowdpg, bptt, adjoint): the baselines step "
                         f"their own optimisers and are not data-parallel")
    spec = env_spec(cfg)
    run = cfg.run_dir or os.path.join("runs", f"{cfg.env}-{cfg.method}-s{cfg.seed}")
    if WORLD.rank == 0:                                 # rank 0 alone writes the run folder and the log
        open_run_dir(run, dataclasses.asdict(cfg), dataclasses.asdict(Config()), cfg.resume)
    distributed.barrier()
    logger = Logger(os.path.join(run, "metrics.jsonl") if WORLD.rank == 0 else None)
    print(f"[world] world size {WORLD.size}" + (f" ({'nccl' if cfg.device.startswith('cuda') else 'gloo'}): "
          f"each rank draws {cfg.batch_size // WORLD.size} of every {cfg.batch_size}-sample batch; rank 0 logs, "
          f"evaluates, checkpoints and holds the rollout workers" if WORLD.size > 1 else ""))
    random.seed(cfg.seed); np.random.seed(cfg.seed); torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t_start = time.time()

    # 1. demonstrations D_off (rank 0 first: it generates the dataset file that the other ranks then read)
    if WORLD.rank:
        distributed.barrier()
    demos = spec["demos"](cfg.n_demos, cfg.seed, cfg.data_dir, cfg.demo_noise, cfg.demo_disturbed)
    if WORLD.rank == 0:
        distributed.barrier()
    print(f"[data] {len(demos)} demonstrations, {sum(len(e['actions']) for e in demos)} steps, "
          f"demo success {np.mean([e['success'] for e in demos]):.0%}")
    norm = Normalizer.fit(demos, cfg.obs_clip)
    chunks = chunk_episodes(demos, cfg.horizon, spec["time_in_obs"])
    obs_dim, act_dim = demos[0]["obs"].shape[1], demos[0]["actions"].shape[1]

    # 2. SARM on the annotated subset, frozen; rewards for every chunk, Eq. (chunkreward)
    n_ann = max(1, int(SARMConfig.annotated_fraction * len(demos)))
    ann = demos[:n_ann]
    sarm, sm = train_sarm(np.concatenate([e["obs"] for e in ann]), np.concatenate([e["stage"] for e in ann]),
                          np.concatenate([e["progress"] for e in ann]), len(spec["stage_names"]),
                          SARMConfig(steps=cfg.sarm_steps), seed=cfg.seed)
    sarm.to("cpu")
    distributed.broadcast_module(sarm)                  # every rank labels with rank 0's SARM
    logger.truncate("sarm", -1)                         # one SARM line per run, also after --resume
    logger.log("sarm", 0, sm)
    off_buf = to_tensors(chunks, label_rewards(chunks, sarm, sarm_rcfg(cfg), cfg.oracle_reward), norm, cfg.device)

    # 3.-4. methods: BC first where it is asked for or is a frozen baseline's base, then each method offline
    # and (n_on > 0) online
    plan = [("bc", False)] * ("bc" in methods or bool(baselines.FROZEN_BASE & set(methods))) + \
        [(m, online) for m in methods if m != "bc" for online in (False, True)[:1 + (cfg.n_on > 0)]]
    results, rollouts, policies, agents, actors = {}, {}, {}, {}, {}
    for method, online in plan:
        phase = f"{method}_{'online' if online else 'offline'}"
        if online:
            ag = agents[method]                         # continue from the offline agent
            deployed = copy.deepcopy(ag.policy).eval()
            ag, done_before = train_phase(ag, phase, cfg, cfg.n_on, off_buf, run, logger, spec, norm, sarm, deployed)
            row = f"{NAMES[method]} (+online)"
        else:
            torch.manual_seed(cfg.seed)                 # every method starts from the same initial weights
            ag = make_agent(cfg, obs_dim, act_dim, method, base=agents["bc"].policy if "bc" in agents else None)
            if WORLD.size > 1:
                torch.manual_seed(cfg.seed * 1000 + WORLD.rank)  # the same initial weights, each rank its own noise
            ag, done_before = train_phase(ag, phase, cfg, cfg.n_off, off_buf, run, logger)
            agents[method] = copy.deepcopy(ag)
            row = NAMES[method] if method == "bc" else f"{NAMES[method]} (offline)"
        if WORLD.rank:                                  # rank 0 alone evaluates and reports
            continue
        # 5. evaluation (--resume --no-plots: a phase that had finished reports the evaluation saved with its
        # policy, the same numbers, instead of running the episodes again; the plots need the episodes)
        pol, pol_extra = copy.deepcopy(ag.policy).eval(), copy.deepcopy(ag.extra)
        sampler = chunk_sampler(ag, pol, pol_extra, cfg)
        saved = os.path.join(run, f"policy_{phase}.pt")
        if done_before and not cfg.plots and os.path.exists(saved):
            res, eps, how = saved_evaluation(saved), None, f" (saved evaluation, {saved})"
        else:
            res, eps, how = *evaluate(spec, make_policy(pol, norm, cfg, torch.Generator().manual_seed(cfg.seed),
                                                        sampler), cfg.eval_episodes, cfg.seed), ""
            save_policy(saved, ag, norm, cfg, res)
        policies[row] = make_policy(pol, norm, cfg, torch.Generator().manual_seed(cfg.seed + 1), sampler)
        results[row], rollouts[row], actors[row] = res, eps, pol
        print(f"[eval] {row}: success {res['success']:.0%}, return {res['return']:.2f}{how}")

    # 6. reports: the table, the plots, a GIF (airpods), Table q2_disturbance (airpods)
    if WORLD.rank:
        return results
    write_table(results, spec, run, f"{cfg.eval_episodes} episodes, seed {cfg.seed}")
    if cfg.plots:
        write_run_plots(run, cfg, spec, rollouts, policies, {NAMES[m]: ag for m, ag in agents.items()}, sarm, norm)
    off, on = "FlowDPG (offline)", "FlowDPG (+online)"                 # Table q2_disturbance is FlowDPG's
    if "make_disturbed" in spec and cfg.disturbance_trials and off in actors and on in actors:
        disturbance_table(spec, {"Offline": actors[off], "+Online": actors[on]}, norm, cfg, cfg.disturbance_trials, run)
    print(f"[done] {time.time() - t_start:.0f} s; run folder {run}")
    return results


# ============================================================================ command line
def main(argv=None):
    cfg, a = parse_args(argv)
    if a.eval_only:
        return eval_only(a.eval_only, a.eval_episodes, cfg.seed, a.disturbance, a.x0_zero)
    if a.disturbance_table:
        return disturbance_table_of_run(a.disturbance_table, a.disturbance_trials)
    if a.summarize:
        one = a.summarize[0]
        if len(a.summarize) == 1 and "," not in one and not os.path.exists(os.path.join(one, "results.json")):
            return summarize_dir(one)
        return summarize_runs(a.summarize, cfg.run_dir or os.path.join("runs", "summary"))
    seeds = a.seeds
    if seeds:
        base = cfg.run_dir or os.path.join("runs", f"{cfg.env}-{cfg.method}")
        all_res = [run_one(dataclasses.replace(cfg, seed=s, run_dir=os.path.join(base, f"s{s}"))) for s in seeds]
        summarize_seeds(all_res, env_spec(cfg), base, seeds, cfg.eval_episodes)
        return all_res
    return run_one(cfg)


def run_cli(entry):
    """A command-line entry point: errors in one line, Ctrl-C keeps the last checkpoint (train.py, tables.py)."""
    try:
        entry()
        distributed.shutdown()
    except (ValueError, FloatingPointError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
    except KeyboardInterrupt:
        sys.exit("interrupted: the last checkpoint is kept; rerun with --resume to continue")


if __name__ == "__main__":
    run_cli(main)
