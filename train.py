"""FlowDPG offline-to-online training, Algorithm 1 (alg:main), top to bottom.

    python train.py --env toy      # BC, FlowDPG (offline), FlowDPG (+online); prints the table
    python train.py --env airpods  # the same on the MuJoCo task (+ Table q2_disturbance)
    python train.py --help         # every setting; --print-config shows what a command runs

The pipeline (Sec. 3.3), in run_one: demonstrations D_off; SARM on an annotated subset, frozen,
labelling every chunk with Eq. (chunkreward); for each method an offline phase of N_off updates
(update: the actor, Eqs. (project)-(cons), then the critics, Eqs. (vloss), (qloss)) and an online
phase on ~1:1 batches of D_off and the deployed policy's rollouts D_on (online.py); the evaluation
(rollouts.py) and the tables (reports.py).  Methods: bc (lambda 0), flowdpg, bptt / adjoint (vanilla
DPG through the ODE, App. A, blended like FlowDPG with -Q / mean|Q|), and the baselines of Table
main_airpods (baselines.py).  README.md lists the run folder's files; docs/conventions.md the
shapes, the flow-time convention and where each equation lives.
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
from checkpoints import (
    Logger,
    open_run_dir,
    save_policy,
    saved_evaluation,
)
from config import (
    NAMES,
    Config,
    baseline_cfg,
    default_run_dir,
    explicit_settings,
    flowdpg_cfg,
    iql_cfg,
    method_list,
    parse_args,
    print_config,
    resumed_config,
    sarm_rcfg,
    seed_stream,
    sub_config,
)
from data import (
    Normalizer,
    cat_buffers,
    chunk_episodes,
    env_spec,
    label_rewards,
    offline_demos,
    sample,
    sarm_extra_demos,
    to_tensors,
)
from distributed import WORLD
from dit import DiTConfig, VelocityField
from flowdpg import (
    lambda_schedule,
    update_direction_cosine,
)
from iql import CriticObjective, ValueHead, update_targets
from methods import METHODS, flow_actor
from online import (
    budget_steps,
    collect_rollouts,
    curve_point,
    d_on_bc,
    start_workers,
    sync_deployed,
)
from phase import save_phase, start_phase
from reports import (
    progress_bar,
    report_progress,
    summarize_seeds,
    write_learning_curve,
    write_run_plots,
    write_table,
)
from rollouts import disturbance_table, evaluate, make_policy
from sarm import SARMConfig, train_sarm


# ============================================================================ models and the update
@dataclass
class Agent:
    actor: VelocityField
    critic: ValueHead
    opt_actor: torch.optim.Optimizer
    opt_critic: torch.optim.Optimizer
    method: str
    ema: VelocityField = None     # EMA of the actor's weights (cfg.ema_decay > 0), else None
    # a baseline's own modules and optimisers (baselines.make_modules), else {}
    modules: dict = None
    bcfg: baselines.BaselineConfig = None
    critic_obj: CriticObjective = None    # Eqs. (vloss) + (qloss) of head as one module
    actor_fwd: torch.nn.Module = None     # inside a phase under torchrun: DDP(actor) and
    critic_fwd: torch.nn.Module = None    # DDP(critic_obj), which the losses call so that backward
                                          # averages over ranks (distributed.py)

    @property
    def policy(self):
        """The weights that are evaluated, saved and deployed: the EMA copy where there is one."""
        return self.actor if self.ema is None else self.ema


def make_agent(cfg, obs_dim, act_dim, method, base=None):
    """Actor v_theta, value head and optimisers; a baseline's own modules.  Baselines that
    adapt a frozen BC policy (baselines.FROZEN_BASE) start from a copy of base,
    the trained BC actor."""
    dcfg = DiTConfig(horizon=cfg.horizon, action_dim=act_dim, state_dim=obs_dim, dim=cfg.dit_dim,
                     depth=cfg.dit_depth, heads=cfg.dit_heads)
    entry = baselines.BASELINES.get(method, {})
    if entry.get("frozen_base"):
        actor = copy.deepcopy(base).train()
    else:
        actor = VelocityField(dataclasses.replace(dcfg,
                                                  state_dim=obs_dim + entry.get("state_plus", 0)))
        actor = actor.to(cfg.device)
    # train mode: update()
    critic = ValueHead(obs_dim, cfg.horizon * act_dim, iql_cfg(cfg)).to(cfg.device).eval()
    opt_actor = torch.optim.AdamW(actor.parameters(), lr=cfg.lr_actor,
                                  weight_decay=cfg.weight_decay, fused=True)
    critic_params = [*critic.v.parameters(), *(p for q in critic.q_nets() for p in q.parameters())]
    opt_critic = torch.optim.AdamW(critic_params, lr=cfg.lr_critic, weight_decay=cfg.weight_decay,
                                   fused=True)
    ema = copy.deepcopy(actor).requires_grad_(False) if cfg.ema_decay > 0 else None
    bcfg = baseline_cfg(cfg)
    modules = baselines.make_modules(method, actor, obs_dim, act_dim, cfg.horizon, bcfg,
                                     cfg.lr_actor, cfg.device) if entry else {}
    return Agent(actor, critic, opt_actor, opt_critic, method, ema, modules, bcfg,
                 CriticObjective(critic, cfg.tau, cfg.gamma, cfg.horizon, cfg.critic_action_noise))


def lr_factor(cfg, k, n_steps, online):
    """Learning-rate multiplier at step k (1-based) of a phase of n_steps: 1, or cosine from 1 down
    to 0; times online_lr_scale in the online phase."""
    f = 1.0 if cfg.lr_schedule == "constant" else 0.5 * (1 + math.cos(math.pi * (k - 1) / n_steps))
    return f * (cfg.online_lr_scale if online else 1.0)


def actor_step(agent: Agent, batch, cfg, k, diagnostics=True):
    """The actor half of a learner step: the method's loss and optimiser step,
    then the EMA of the weights."""
    method = METHODS[agent.method]
    lam = lambda_schedule(k, cfg.lambda_max, cfg.n_warmup) if method["critic"] else 0.0
    agent.opt_actor.zero_grad(set_to_none=True)
    metrics = method["actor"](agent, agent.actor_fwd or agent.actor, batch, cfg, k, lam,
                              diagnostics)
    ema_step(agent, cfg)
    return metrics


def ema_step(agent, cfg):
    if agent.ema is not None:  # theta_ema <- d theta_ema + (1 - d) theta; the losses train theta
        with torch.no_grad():
            torch._foreach_lerp_(list(agent.ema.parameters()), list(agent.actor.parameters()),
                                 1 - cfg.ema_decay)


def update(agent: Agent, batch, cfg, k, diagnostics=True, actor=True):
    """One learner step k (Algorithm alg:main, lines 5-14): actor, then critics and V, then EMA
    targets.  diagnostics=False skips the logged-only extras (Q-discrepancy, V and min-Q means);
    actor=False updates the critics only (the online critic warm-up).  A non-finite metric raises
    FloatingPointError naming it; train_phase adds the phase and its step."""
    metrics = actor_step(agent, batch, cfg, k, diagnostics) if actor else {}
    # ---- critics: Eqs. (vloss), (qloss); BC has no critic
    if METHODS[agent.method]["critic"]:
        agent.critic.train()  # --critic-dropout acts in these two losses only (iql.py)
        lv, lq = (agent.critic_fwd or agent.critic_obj)(batch["s"], batch["a"], batch["r"],
                                                        batch["s_next"], batch["done"])
        agent.critic.eval()
        agent.opt_critic.zero_grad(set_to_none=True)
        (lv + lq).backward()
        torch.nn.utils.clip_grad_norm_(agent.opt_critic.param_groups[0]["params"], cfg.grad_clip)
        agent.opt_critic.step()
        update_targets(agent.critic, cfg.rho)
        metrics.update({"critic/v_loss": lv.item(), "critic/q_loss": lq.item()})
        if diagnostics:
            with torch.no_grad():
                metrics.update({
                    "critic/v_mean": agent.critic.value(batch["s"]).mean().item(),
                    "critic/q_min_mean": agent.critic.q_min(batch["s"], batch["a"]).mean().item()})
    for key, val in metrics.items():
        if not np.isfinite(val):
            raise FloatingPointError(f"{key} became {val}")
    return metrics


# ============================================================================ one training phase
def mixed_batch(off_buf, on_buf, n, ratio, gen, bc_rows="all"):
    """Algorithm 1's mini-batch: from D_off alone offline (on_buf None); online, int(n (1 - ratio))
    rows from D_off, then the rest from D_on (ratio 0.5: the paper's ~1:1; --online-ratio).  bc_rows
    other than "all" (--online-bc-rows) adds "bc_mask", the rows the actor's L_BC and L_cons average
    over: D_off's, and with "d_off+success" also D_on's rows of successful episodes."""
    if on_buf is None:
        return sample(off_buf, n, gen)
    n_off = int(n * (1 - ratio))
    batch = cat_buffers(sample(off_buf, n_off, gen), sample(on_buf, n - n_off, gen))
    if bc_rows != "all":
        mask = torch.arange(n, device=batch["s"].device) < n_off
        batch["bc_mask"] = (mask | (batch["ep_success"] > 0.5)
                            if bc_rows == "d_off+success" else mask)
    return batch


def toy_diagnostic(phase, agent, batch, cfg, k):
    """cos(FlowDPG update direction, BPTT-DPG gradient) on up to 64 rows, from its own x0 and t
    draws, so that training's random streams are not touched."""
    n, dg = (min(64, len(batch["s"])),
             torch.Generator().manual_seed(seed_stream(cfg.seed, "diagnostic", k)))
    x0 = torch.randn(batch["a"][:n].shape, generator=dg).to(batch["a"].device)
    t = torch.rand(n, generator=dg).to(batch["a"].device)
    c = update_direction_cosine(agent.actor, lambda s, a: agent.critic.q_min(s, a), batch["s"][:n],
                                batch["a"][:n], cfg.ode_steps, flowdpg_cfg(cfg), x0, t)
    phase.cos_history.append(c)
    return c


def train_phase(agent, name, cfg, n_steps, off_buf, run, logger, spec=None, norm=None, sarm=None,
                deployed=None):
    """The offline phase (deployed None: batches from D_off) or the online phase (rollouts of
    deployed, a copy of the policy, into D_on; batches from D_off and D_on; deployed synced every
    N_sync).  Returns (agent, done before): done before is True when --resume found the phase
    finished in its checkpoint (nothing trained)."""
    phase = start_phase(agent, name, cfg, n_steps, run, logger, deployed)
    if phase.done:
        return agent, True
    online = phase.online
    if online:
        start_workers(phase, agent, cfg, norm)
    # the learner's settings: online, Eq. (adaptive)'s alpha times --online-alpha-scale
    ucfg = dataclasses.replace(cfg, alpha=cfg.alpha * cfg.online_alpha_scale) if online else cfg
    # Algorithm 1's "backbone frozen" online (--freeze-state-embed-online)
    for prm in agent.actor.s_embed.parameters():
        prm.requires_grad_(not (online and cfg.freeze_state_embed_online))
    agent.actor_fwd, agent.critic_fwd = (distributed.wrap(agent.actor),
                                         distributed.wrap(agent.critic_obj))
    rank_batch = cfg.batch_size // WORLD.size                       # this rank's part of the batch
    diagnose = cfg.env == "toy" and METHODS[agent.method]["dpg"] and WORLD.rank == 0
    curve = online and cfg.eval_every > 0 and WORLD.rank == 0   # the learning curve (--eval-every)
    due_after = lambda n: (n // cfg.eval_every + 1) * cfg.eval_every  # the next point's D_on size
    next_curve = due_after(phase.n_kept) if curve else 0
    if curve and phase.k0 == 0:
        curve_point(phase, agent, cfg, spec, norm, logger, 0)   # the offline policy: 0 episodes
    budget = online and cfg.online_episodes > 0             # the episode budget (--online-episodes)
    if budget:
        phase.n_steps = 0                                      # known once D_on is full
    steps = (budget_steps(phase, agent, cfg, spec, norm, sarm) if budget
             else range(phase.k0 + 1, n_steps + 1))
    t0, bar = time.time(), progress_bar(None if budget else n_steps, f"[{name}]", phase.k0)
    try:
        for k in steps:
            if online and not budget:
                # D_on <- rollouts of pi_deployed
                collect_rollouts(phase, agent, k, cfg, spec, norm, sarm)
            # logged at step k, after k - 1 updates; once an episode budget's D_on is full the
            # phase's last point (below) stands for its size, so it is not evaluated twice
            if (curve and phase.n_kept >= next_curve
                    and not (budget and phase.n_kept >= cfg.online_episodes)):
                curve_point(phase, agent, cfg, spec, norm, logger, k)
                next_curve = due_after(phase.n_kept)
            batch = mixed_batch(off_buf, phase.on_buf, rank_batch, cfg.online_ratio, phase.gen,
                                cfg.online_bc_rows)  # offline: D_on is None
            for opt, lr in ((agent.opt_actor, cfg.lr_actor), (agent.opt_critic, cfg.lr_critic)):
                opt.param_groups[0]["lr"] = lr * lr_factor(cfg, k, phase.n_steps, online)
            agent.actor.train()
            log_step = k % cfg.log_every == 0 or k == phase.n_steps
            try:                                    # online, lambda goes on at N_off + k
                metrics = update(agent, batch, ucfg, k + (cfg.n_off if online else 0),
                                 diagnostics=log_step,
                                 actor=not (online and k <= cfg.critic_warmup_on))
                for _ in range(cfg.critic_steps_on - 1 if online else 0):   # --critic-steps-on
                    update(agent, mixed_batch(off_buf, phase.on_buf, rank_batch, cfg.online_ratio,
                                              phase.gen), ucfg, k + cfg.n_off, diagnostics=False,
                           actor=False)
            except FloatingPointError as e:
                raise FloatingPointError(f"{e} at {name} step {k}/{phase.n_steps or '?'}; stopping "
                                         f"(last checkpoint kept)") from None
            if log_step:
                # the global batch's losses (no-op in one process)
                metrics = distributed.mean_metrics(metrics)
            metrics["actor/lr"] = agent.opt_actor.param_groups[0]["lr"]
            if online and k % cfg.n_sync == 0:
                sync_deployed(phase, agent)
            if diagnose and k % cfg.diag_every == 0:
                metrics["diag/cos_flowdpg_bptt"] = toy_diagnostic(phase, agent, batch, cfg, k)
            if log_step:
                if (online and phase.on_buf is not None
                        and METHODS[agent.method]["actor"] is flow_actor):
                    metrics["actor/bc_d_on"] = d_on_bc(phase, agent, cfg, k, rank_batch)
                if online:                          # the data count and the update-to-data ratio
                    metrics.update({"online/episodes": phase.n_kept,
                                    "online/success": phase.n_success / max(phase.n_kept, 1),
                                    "online/stopped": phase.n_stopped / max(phase.n_kept, 1),
                                    "online/chunks": phase.n_chunks,
                                    "online/updates_per_chunk": k / max(phase.n_chunks, 1)})
                logger.log(name, k, {**metrics, "time/elapsed_s": time.time() - t0,
                                     **phase.d_on_metrics})
                report_progress(phase, bar, k, metrics, t0)
            if curve and k == phase.n_steps:
                curve_point(phase, agent, cfg, spec, norm, logger, k)  # the phase's last policy
            if k % cfg.ckpt_every == 0 or k == phase.n_steps:
                save_phase(phase, agent, k)
        if WORLD.size > 1:
            distributed.check_in_sync([agent.actor, agent.critic], name)
            print(f"[{name}] actor and critic weights identical on all {WORLD.size} ranks")
    finally:
        bar.close()
        for w in phase.workers:
            w.stop()
        agent.actor_fwd = agent.critic_fwd = None
    return agent, False


# ============================================================================ the whole run
def run_one(cfg):
    """Data -> SARM -> methods (offline, online) -> evaluation table.
    Returns {row name: eval results}."""
    cfg = dataclasses.replace(cfg, device=distributed.init(cfg.device))  # torchrun: join the ranks
    methods = method_list(cfg.method)
    if WORLD.size > 1 and (cfg.batch_size % WORLD.size or set(methods) & set(baselines.BASELINES)):
        raise ValueError(f"under torchrun the batch size must divide by the {WORLD.size} ranks "
                         f"(got {cfg.batch_size}) and the methods must be flow methods "
                         f"(bc, flowdpg, bptt, adjoint): the baselines step their own optimisers "
                         f"and are not data-parallel")
    spec = env_spec(cfg)
    run = default_run_dir(cfg)
    if WORLD.rank == 0:                     # rank 0 alone writes the run folder and the log
        open_run_dir(run, dataclasses.asdict(cfg), dataclasses.asdict(Config()), cfg.resume)
    distributed.barrier()
    logger = Logger(os.path.join(run, "metrics.jsonl") if WORLD.rank == 0 else None)
    print(f"[world] world size {WORLD.size}"
          + (f" ({'nccl' if cfg.device.startswith('cuda') else 'gloo'}): each rank draws "
             f"{cfg.batch_size // WORLD.size} of every {cfg.batch_size}-sample batch; rank 0 logs, "
             f"evaluates, checkpoints and holds the rollout workers" if WORLD.size > 1 else ""))
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t_start = time.time()

    # 1. demonstrations D_off (rank 0 first: it generates the dataset file the other ranks read)
    if WORLD.rank:
        distributed.barrier()
    demos = offline_demos(cfg)
    if WORLD.rank == 0:
        distributed.barrier()
    print(f"[data] {len(demos)} demonstrations, {sum(len(e['actions']) for e in demos)} steps, "
          f"demo success {np.mean([e['success'] for e in demos]):.0%}")
    norm = Normalizer.of_run(demos, cfg)
    chunks = chunk_episodes(demos, cfg.horizon, spec["time_in_obs"])
    obs_dim, act_dim = demos[0]["obs"].shape[1], demos[0]["actions"].shape[1]

    # 2. SARM on the annotated subset, frozen; rewards for every chunk, Eq. (chunkreward)
    annotated = demos[:max(1, int(SARMConfig.annotated_fraction * len(demos)))] + \
        sarm_extra_demos(cfg)               # --sarm-disturbed: recoveries D_off does not show
    sarm, sarm_metrics = train_sarm(*(np.concatenate([e[key] for e in annotated])
                                      for key in ("obs", "stage", "progress")),
                                    len(spec["stage_names"]),
                                    sub_config(SARMConfig, cfg, steps="sarm_steps"), seed=cfg.seed)
    sarm.to("cpu")
    distributed.broadcast_module(sarm)      # every rank labels with rank 0's SARM
    logger.truncate("sarm", -1)             # one SARM line per run, also after --resume
    logger.log("sarm", 0, sarm_metrics)
    off_buf = to_tensors(chunks, label_rewards(chunks, sarm, sarm_rcfg(cfg), cfg.oracle_reward),
                         norm, cfg.device)

    # 3.-4. methods: BC first where it is asked for or is a frozen baseline's base, then each method
    # offline and (n_on > 0 or an episode budget) online
    has_online = cfg.n_on > 0 or cfg.online_episodes > 0
    plan = [("bc", False)] * ("bc" in methods or bool(baselines.FROZEN_BASE & set(methods))) + \
        [(m, online) for m in methods if m != "bc" for online in (False, True)[:1 + has_online]]
    results, episodes, policies, agents, actors = {}, {}, {}, {}, {}
    for method, online in plan:
        phase_name = f"{method}_{'online' if online else 'offline'}"
        if online:
            agent = agents[method]          # continue from the offline agent
            deployed = copy.deepcopy(agent.policy).eval()
            agent, done_before = train_phase(agent, phase_name, cfg, cfg.n_on, off_buf, run, logger,
                                             spec, norm, sarm, deployed)
            row = f"{NAMES[method]} (+online)"
        else:
            torch.manual_seed(cfg.seed)     # every method starts from the same initial weights
            agent = make_agent(cfg, obs_dim, act_dim, method,
                               base=agents["bc"].policy if "bc" in agents else None)
            if WORLD.size > 1:
                # the same initial weights, each rank its own noise
                torch.manual_seed(cfg.seed * 1000 + WORLD.rank)
            agent, done_before = train_phase(agent, phase_name, cfg, cfg.n_off, off_buf, run,
                                             logger)
            agents[method] = copy.deepcopy(agent)
            row = f"{NAMES[method]} (offline)" if METHODS[method]["online"] else NAMES[method]
        if WORLD.rank:                      # rank 0 alone evaluates and reports
            continue
        # 5. evaluation (--resume --no-plots: a phase that had finished reports the evaluation saved
        # with its policy, the same numbers, instead of running the episodes again;
        # the plots need the episodes)
        pol, pol_modules = copy.deepcopy(agent.policy).eval(), copy.deepcopy(agent.modules)
        sampler = baselines.chunk_sampler(agent.method, pol, pol_modules, cfg, agent.bcfg)
        saved = os.path.join(run, f"policy_{phase_name}.pt")
        if done_before and not cfg.plots and os.path.exists(saved):
            res, row_episodes, how = saved_evaluation(saved), None, f" (saved evaluation, {saved})"
        else:
            policy = make_policy(pol, norm, cfg, torch.Generator().manual_seed(cfg.seed), sampler)
            res, row_episodes, how = *evaluate(spec, policy, cfg.eval_episodes, cfg.seed), ""
            save_policy(saved, agent, norm, cfg, res)
        policies[row] = make_policy(pol, norm, cfg, torch.Generator().manual_seed(cfg.seed + 1),
                                    sampler)
        results[row], episodes[row], actors[row] = res, row_episodes, pol
        print(f"[eval] {row}: success {res['success']:.0%}, return {res['return']:.2f}{how}")

    # 6. reports: the table, the plots, a GIF (airpods), Table q2_disturbance (airpods)
    if WORLD.rank:
        return results
    write_table(results, spec, run, f"{cfg.eval_episodes} episodes, seed {cfg.seed}")
    if cfg.eval_every:                      # the learning curve (--eval-every), from metrics.jsonl
        write_learning_curve(run)
    if cfg.plots:
        write_run_plots(run, cfg, spec, episodes, policies,
                        {NAMES[m]: a for m, a in agents.items()}, sarm, norm)
    off, on = "FlowDPG (offline)", "FlowDPG (+online)"  # Table q2_disturbance is FlowDPG's
    if "make_disturbed" in spec and cfg.disturbance_trials and off in actors and on in actors:
        disturbance_table(spec, {"Offline": actors[off], "+Online": actors[on]}, norm, cfg,
                          cfg.disturbance_trials, run)
    print(f"[done] {time.time() - t_start:.0f} s; run folder {run}")
    return results


# ============================================================================ command line
def main(argv=None):
    cfg, args = parse_args(argv)
    if args.print_config:
        return print_config(cfg)
    if args.seeds:
        base = cfg.run_dir or os.path.join("runs", f"{cfg.env}-{cfg.method}")
        runs = [os.path.join(base, f"s{s}") for s in args.seeds]
        cfgs = [resumed_config(r, explicit_settings(args)) if cfg.resume
                else dataclasses.replace(cfg, seed=s, run_dir=r) for s, r in zip(args.seeds, runs)]
        all_results = [run_one(c) for c in cfgs]
        summarize_seeds(all_results, env_spec(cfg), base, args.seeds, cfg.eval_episodes)
        return all_results
    return run_one(cfg)


def run_cli(entry):
    """A command-line entry point (train.py, tables.py, evaluate.py): bad input (a ValueError, a
    missing or corrupt file) is one line on stderr and exit code 2, as argparse's own errors; a loss
    that became NaN or Inf is one line and exit code 1; Ctrl-C keeps the last checkpoint."""
    try:
        entry()
        distributed.shutdown()
    except (ValueError, FileNotFoundError) as e:
        # one write: under torchrun the ranks' lines do not interleave
        sys.stderr.write(f"error: {e}\n")
        sys.stderr.flush()
        sys.exit(2)
    except FloatingPointError as e:
        sys.exit(f"error: {e}")
    except KeyboardInterrupt:
        sys.exit("interrupted: the last checkpoint is kept; rerun with --resume to continue")
    except BrokenPipeError:  # stdout closed early (| head): stop quietly, as a shell tool does
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(1)


if __name__ == "__main__":
    run_cli(main)
