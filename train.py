"""FlowDPG offline-to-online training, Algorithm 1 (alg:main), top to bottom.

    python train.py --env toy                      # BC, FlowDPG (offline), FlowDPG (+online); prints the table
    python train.py --env toy --seeds 0 1 2        # the same for 3 seeds, mean +- std (README numbers)
    python train.py --env toy --method bptt        # one method: bc | flowdpg | bptt | adjoint
    python train.py --env toy --resume             # continue an interrupted run in its run folder
    python train.py --eval-only RUN/policy_flowdpg_online.pt   # evaluate a saved policy
    python train.py --env airpods                  # the same pipeline on the MuJoCo task (+ Table q2_disturbance)
    python train.py --summarize runs/airpods-all   # mean +- std of runs/airpods-all/s<seed>/ run separately
    python train.py --disturbance-table RUN        # Table q2_disturbance for a finished airpods run

Pipeline (Sec. 3.3):
  1. demonstrations D_off from the env's scripted demonstrator, chunked into (o_t, a_{t:t+H}, o_{t+H});
  2. SARM pretrained on an annotated subset (labels from the env's privileged stage detector), frozen, and
     used to label every chunk's reward with Eq. (chunkreward), offline data and online rollouts alike;
  3. offline phase: actor v_theta, twin critics and V trained together for N_off steps (``update``);
  4. online phase: rollouts of the deployed policy are appended to D_on, mini-batches are drawn 1:1 from
     D_off and D_on, and the deployed policy is synced every N_sync steps.  The rollouts come from the
     learner's process between updates (default: reproducible under a seed) or, with --async-rollouts, from
     a RolloutWorker process that runs alongside the learner;
  5. evaluation on fresh seeds: per-stage success (stage reached, retries allowed), Overall, Avg, return
     (Table main_airpods' layout); on airpods also the recovery rate of the offline and +online policies
     under each disturbance family (Table q2_disturbance) and a GIF of one rollout.
Policies are sampled by the Euler ODE solve and the first `execute` actions of each chunk are run before
re-planning (receding horizon; execute 0 runs the whole chunk, as the toy does).

Methods: bc = lambda 0, no critic in the actor loss; flowdpg = Eqs. (project)-(cons); bptt / adjoint =
vanilla DPG through the ODE (App. A), blended like FlowDPG: (1 - lam) L_BC + mu L_cons + lam L_DPG / mean|Q|
(the TD3+BC normalisation, since raw -Q has no natural scale next to L_BC).

A run folder holds config.json, metrics.jsonl, checkpoints (ckpt_<phase>.pt, resumable), the policies
(policy_<phase>.pt), results.{md,csv,json} and plots (curves.png, stage_coverage.png, rollout_values.png; for
the toy also toy_rollouts.png; for airpods also policy_rollout.gif and disturbance.{md,csv,json}).
"""
import argparse
import copy
import csv
import dataclasses
import json
import os
import random
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

import airpods_env  # before anything imports mujoco: it sets MUJOCO_GL=egl
import toy_env
from dit import DiTConfig, VelocityField, sample_actions
from flowdpg import (FlowDPGConfig, add_grads, dpg_adjoint_grad, dpg_bptt_loss, flowdpg_loss, lambda_schedule,
                     update_direction_cosine)
from iql import IQLConfig, ValueHead, critic_loss, update_targets, value_loss
from sarm import RewardConfig, SARMConfig, chunk_reward, train_sarm

METHODS = ("bc", "flowdpg", "bptt", "adjoint")


# ============================================================================ config
@dataclass
class Config:
    """Defaults are the paper's Table hyperparams where they apply; PRESETS["toy"] is the CPU preset."""
    env: str = "toy"              # toy (airpods: separate issue)
    method: str = "all"           # bc | flowdpg | bptt | adjoint | all (= bc, flowdpg offline, flowdpg +online)
    seed: int = 0
    device: str = "cpu"           # cpu | cuda
    threads: int = 0              # torch CPU threads (0: torch's default)
    run_dir: str = ""             # default runs/<env>-<method>-s<seed>
    data_dir: str = "data"        # where dataset files are read from / generated into (airpods)
    task: str = "standard"        # airpods difficulty, airpods_env.TASKS (the airpods preset: "easy")
    # flow policy (dit.py)
    horizon: int = 30             # H
    ode_steps: int = 12           # T, Euler steps at inference
    execute: int = 0              # actions of each sampled chunk executed before re-planning (0: all H)
    dit_dim: int = 1024
    dit_depth: int = 14
    dit_heads: int = 16
    # FlowDPG (flowdpg.py)
    alpha: float = 0.5
    eps: float = 1e-6
    lambda_max: float = 0.5
    n_warmup: int = 2000
    mu_cons: float = 1.0
    use_cons: bool = True
    adaptive: bool = True
    # IQL (iql.py)
    tau: float = 0.7
    gamma: float = 0.99
    rho: float = 0.005
    critic_hidden: int = 512
    critic_layers: int = 3
    # reward (sarm.py); oracle_reward uses the env's own reward instead of SARM
    beta_stage: float = 1.0
    r_success: float = 5.0
    r_fail: float = -1.0
    oracle_reward: bool = False
    sarm_steps: int = 1500
    # optimisation
    lr_actor: float = 1e-4
    lr_critic: float = 1e-4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    batch_size: int = 256
    # pipeline
    n_off: int = 10_000           # N_off
    n_on: int = 6_000             # N_on
    n_sync: int = 2_000           # N_sync
    rollout_every: int = 100      # online: learner steps between rollout batches
    rollout_episodes: int = 8     # online: episodes per rollout batch
    async_rollouts: bool = False  # online: collect rollouts in a separate worker process (RolloutWorker)
    n_demos: int = 200
    eval_episodes: int = 50
    disturbance_trials: int = 50  # Table q2_disturbance: trials per disturbance family (airpods; 0 = skip)
    # logging
    log_every: int = 50
    diag_every: int = 100         # cosine(FlowDPG direction, BPTT-DPG gradient), toy only
    ckpt_every: int = 500
    resume: bool = False


PRESETS = {
    "paper": {},
    # CPU preset for the 2D toy: a tiny DiT, short chunks, fewer steps, one CPU thread (the models are too
    # small to gain from more, and extra threads stall badly on a shared 2-core machine); everything else as in
    # the paper except the learning rates, warm-up and batch, scaled to the shorter run, and alpha (see README).
    "toy": dict(threads=1, horizon=8, ode_steps=8, dit_dim=64, dit_depth=2, dit_heads=4, critic_hidden=256, batch_size=128, alpha=0.25,
                lr_actor=1e-3, lr_critic=1e-3, n_warmup=300, n_off=1500, n_on=1000, n_sync=500,
                rollout_every=50, rollout_episodes=8, sarm_steps=1500),
    # CPU preset for AirPods (issue 4), on the easy task (airpods_env.TASKS): the toy's networks, H = 10 steps
    # (1 s at 10 Hz) of which the first 5 are executed before re-planning (open-loop chunks of 10 roughly halved
    # the grasp rate), 12,000 offline steps for BC and for FlowDPG (4,000 left BC at a third of the case grasps;
    # 12,000 doubled that), alpha 0.1 (at the toy's 0.25 the shift, ~1.2 alpha per normalised action dimension,
    # is a few mm per step, and FlowDPG lost most pod grasps that BC made; see the README)
    "airpods": dict(threads=1, horizon=10, execute=5, ode_steps=8, dit_dim=64, dit_depth=2, dit_heads=4,
                    critic_hidden=256, batch_size=128, alpha=0.1, lr_actor=1e-3, lr_critic=1e-3, n_warmup=300,
                    n_off=12_000, n_on=3000, n_sync=500, rollout_every=100, rollout_episodes=4, n_demos=100,
                    eval_episodes=25, sarm_steps=1500, async_rollouts=True, task="easy"),
}


# ============================================================================ environments
# The trainer only sees this dict: make() -> env with reset/step, demos(n, seed, data_dir) -> episodes,
# stage_names, preset.  An episode is a dict: obs (L+1, O), actions (L, A), stage (L+1,), progress (L+1,),
# success (bool).  Per-stage evaluation reads info["stage_reached"] (stages reached at any time: retries
# allowed) where the env has it, else info["stage_flags"].
def stage_time_progress(stage, n_stages):
    """SARM progress labels from stage labels alone: phi_t = (z_t + time fraction within the current run of
    z_t) / K, so phi rises linearly through each stage segment and is 1 once all K stages are done."""
    stage = np.asarray(stage)
    phi = np.empty(len(stage), np.float32)
    start = 0
    for t in range(1, len(stage) + 1):
        if t == len(stage) or stage[t] != stage[start]:
            seg = np.arange(t - start)
            phi[start:t] = (stage[start] + seg / max(t - start, 1)) / n_stages
            start = t
    return np.clip(np.where(stage >= n_stages, 1.0, phi), 0.0, 1.0)


def airpods_demos(n, seed, data_dir="data", task="standard"):
    """AirPods demonstrations: the dataset file of n episodes (seeds 0 .. n-1, the same for every training
    seed) of the given task difficulty, generated first if absent.  The file stores the observation before each
    action, so an episode's final observation is taken to be its last stored one (its stage label is the final
    stage)."""
    name = "airpods_demos" + ("" if task == "standard" else f"_{task}") + ("" if n == 100 else f"_n{n}")
    path = os.path.join(data_dir, name + ".npz")
    if not os.path.exists(path):
        print(f"[data] {path} not found: generating {n} scripted demonstrations ({task} task)")
        airpods_env.generate_dataset(path, episodes=n, seed0=0, task=task)
    d = airpods_env.load_dataset(path)
    made_for = d["meta"].get("task", dataclasses.asdict(airpods_env.TASKS["standard"]))
    if made_for != dataclasses.asdict(airpods_env.get_task(task)):
        raise ValueError(f"{path} was generated for another task difficulty ({made_for}); delete it or pass "
                         f"another --data-dir")
    eps = []
    for e in range(len(d["episode_lengths"])):
        idx = np.flatnonzero(d["episode_ids"] == e)
        stage = np.concatenate([d["stages"][idx], d["next_stages"][idx[-1:]]]).astype(np.int64)
        eps.append({"obs": np.concatenate([d["obs"][idx], d["obs"][idx[-1:]]]), "actions": d["actions"][idx],
                    "stage": stage, "progress": stage_time_progress(stage, len(airpods_env.STAGE_NAMES)),
                    "success": bool(d["episode_success"][e])})
    return eps


def airpods_rollout_gif(ep, out, label, task):
    """Render an evaluation rollout after the fact: replay its executed actions from its reset seed."""
    rec = airpods_env.FrameRecorder(every=3, label=f"{label}  ")
    info = airpods_env.replay_actions(ep["seed"], ep["actions"], rec, task=task)
    if info["stage"] != ep["stage"][-1]:
        print(f"[media] warning: the replay of seed {ep['seed']} ended in stage {info['stage']}, the rollout in "
              f"{ep['stage'][-1]}")
    return rec.save(out)


def airpods_spec(task):
    A = airpods_env
    return dict(make=lambda: A.AirPodsEnv(task=task), demos=lambda n, seed, data_dir: airpods_demos(n, seed, data_dir, task),
                stage_names=A.STAGE_NAMES, preset="airpods",
                # the env under one disturbance family (Table q2_disturbance); a rollout GIF
                make_disturbed=lambda name: A.AirPodsEnv(disturbance=name, task=task),
                media=lambda ep, out, label: airpods_rollout_gif(ep, out, label, task))


def toy_spec(task):
    if task != "standard":
        raise ValueError(f"the toy has one difficulty; --task {task} is for --env airpods")
    return dict(make=toy_env.ToyEnv, demos=lambda n, seed, data_dir: toy_env.generate_demos(n, seed),
                stage_names=toy_env.STAGE_NAMES, preset="toy")


ENVS = {"toy": toy_spec, "airpods": airpods_spec}    # env name -> spec(task)


# ============================================================================ data
STD_FLOOR = 1e-2


@dataclass
class Normalizer:
    """Observation mean/std and per-dimension action range from the offline data (saved with checkpoints).
    The std has a floor of STD_FLOOR: a dimension that barely moves in the demonstrations (the AirPods case
    stays level, so its quaternion's std is ~4e-4) would otherwise turn a small tilt at deployment into a
    z-score of 100 and push the policy far out of its training distribution."""
    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_low: np.ndarray
    act_high: np.ndarray

    @staticmethod
    def fit(episodes):
        obs = np.concatenate([e["obs"] for e in episodes])
        act = np.concatenate([e["actions"] for e in episodes])
        return Normalizer(obs.mean(0), np.maximum(obs.std(0) + 1e-6, STD_FLOOR), act.min(0), act.max(0))

    def obs(self, o):
        return (o - self.obs_mean) / self.obs_std

    def act(self, a):                       # raw -> [-1, 1]
        return 2 * (a - self.act_low) / np.maximum(self.act_high - self.act_low, 1e-6) - 1

    def unact(self, a):                     # [-1, 1] -> raw
        return (a + 1) / 2 * np.maximum(self.act_high - self.act_low, 1e-6) + self.act_low


def chunk_episodes(episodes, H):
    """Every step t of every episode -> one chunk transition (o_t, a_{t:t+H}, o_{t+H}).  Actions past the
    episode end repeat its last action; o_{t+H} is clipped to the last observation; done marks a chunk in
    which the episode ended (success, or the time limit: time is part of the observation)."""
    out = {k: [] for k in ("obs", "actions", "next_obs", "done", "success", "failed", "z", "z_next", "phi",
                           "phi_next")}
    for e in episodes:
        L = len(e["actions"])
        for t in range(L):
            idx = np.minimum(np.arange(t, t + H), L - 1)
            tn, done = min(t + H, L), t + H >= L
            out["obs"].append(e["obs"][t]); out["actions"].append(e["actions"][idx]); out["next_obs"].append(e["obs"][tn])
            out["done"].append(done); out["success"].append(done and e["success"]); out["failed"].append(done and not e["success"])
            out["z"].append(e["stage"][t]); out["z_next"].append(e["stage"][tn])
            out["phi"].append(e["progress"][t]); out["phi_next"].append(e["progress"][tn])
    return {k: np.asarray(v) for k, v in out.items()}


def label_rewards(chunks, sarm, rcfg, oracle=False):
    """Eq. (chunkreward) with SARM's z, phi (or the privileged ones if oracle)."""
    if oracle:
        z, zn, phi, phin = chunks["z"], chunks["z_next"], chunks["phi"], chunks["phi_next"]
    else:
        z, phi = (x.numpy() for x in sarm.predict(torch.as_tensor(chunks["obs"], dtype=torch.float32)))
        zn, phin = (x.numpy() for x in sarm.predict(torch.as_tensor(chunks["next_obs"], dtype=torch.float32)))
    r, _ = chunk_reward(phi, phin, z, zn, chunks["success"], chunks["failed"], rcfg)
    return r


def to_tensors(chunks, r, norm, device):
    f = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32, device=device)
    return {"s": f(norm.obs(chunks["obs"])), "a": f(norm.act(chunks["actions"])), "r": f(r),
            "s_next": f(norm.obs(chunks["next_obs"])), "done": f(chunks["done"])}


def cat_buffers(a, b):
    return b if a is None else {k: torch.cat([a[k], b[k]]) for k in a}


def sample(buf, n, gen):
    idx = torch.randint(len(buf["s"]), (n,), generator=gen).to(buf["s"].device)
    return {k: v[idx] for k, v in buf.items()}


# ============================================================================ models and the update
@dataclass
class Agent:
    actor: VelocityField
    head: ValueHead
    opt_actor: torch.optim.Optimizer
    opt_critic: torch.optim.Optimizer
    method: str


def make_agent(cfg, obs_dim, act_dim, method):
    dcfg = DiTConfig(horizon=cfg.horizon, action_dim=act_dim, state_dim=obs_dim, dim=cfg.dit_dim,
                     depth=cfg.dit_depth, heads=cfg.dit_heads)
    actor = VelocityField(dcfg).to(cfg.device)
    head = ValueHead(obs_dim, cfg.horizon * act_dim, IQLConfig(cfg.tau, cfg.gamma, cfg.rho, cfg.critic_hidden,
                                                               cfg.critic_layers)).to(cfg.device)
    opt_a = torch.optim.AdamW(actor.parameters(), lr=cfg.lr_actor, weight_decay=cfg.weight_decay, fused=True)
    critic_params = [*head.v.parameters(), *head.q1.parameters(), *head.q2.parameters()]
    opt_c = torch.optim.AdamW(critic_params, lr=cfg.lr_critic, weight_decay=cfg.weight_decay, fused=True)
    return Agent(actor, head, opt_a, opt_c, method)


def flowdpg_cfg(cfg):
    return FlowDPGConfig(cfg.alpha, cfg.eps, cfg.lambda_max, cfg.n_warmup, cfg.mu_cons, cfg.use_cons, cfg.adaptive)


def update(ag: Agent, b, cfg, k, diagnostics=True):
    """One learner step k (Algorithm alg:main, lines 5-14): actor, then critics and V, then EMA targets.
    diagnostics=False skips the logged-only extras (Q-discrepancy, V and min-Q means)."""
    fcfg = flowdpg_cfg(cfg)
    lam = 0.0 if ag.method == "bc" else lambda_schedule(k, cfg.lambda_max, cfg.n_warmup)
    q_fn = lambda s, a: ag.head.q_min(s, a)
    # ---- actor: Eqs. (project), (qgrad), (adaptive), (target), (flowdpgloss), (cons)
    ag.opt_actor.zero_grad(set_to_none=True)
    if ag.method in ("bc", "flowdpg"):
        loss, m = flowdpg_loss(ag.actor, q_fn, b["s"], b["a"], lam, fcfg, diagnostics=diagnostics)
        loss.backward()
    else:                                   # vanilla DPG through the ODE (App. A), blended with L_BC
        loss, m = flowdpg_loss(ag.actor, None, b["s"], b["a"], lam, fcfg)   # (1 - lam) L_BC + mu L_cons
        x0 = torch.randn_like(b["a"])
        if ag.method == "bptt":
            dpg, _, q = dpg_bptt_loss(ag.actor, q_fn, b["s"], x0, cfg.ode_steps)
            scale = lam / (q.abs().mean().item() + 1e-6)
            (loss + scale * dpg).backward()
        else:
            loss.backward()
            grads, _, q = dpg_adjoint_grad(ag.actor, q_fn, b["s"], x0, cfg.ode_steps)
            add_grads(list(ag.actor.parameters()), grads, lam / (q.abs().mean().item() + 1e-6))
        m["actor/q_policy"] = q.mean().item()
    m["actor/grad_norm"] = torch.nn.utils.clip_grad_norm_(ag.actor.parameters(), cfg.grad_clip).item()
    ag.opt_actor.step()
    # ---- critics: Eqs. (vloss), (qloss); BC has no critic
    if ag.method != "bc":
        lv = value_loss(ag.head, b["s"], b["a"], cfg.tau)
        lq = critic_loss(ag.head, b["s"], b["a"], b["r"], b["s_next"], b["done"], cfg.gamma, cfg.horizon)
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


# ============================================================================ rollouts and evaluation
def make_policy(actor, norm, cfg, gen):
    """obs (n, O) raw -> action chunk (n, H, A) raw, by the Euler ODE solve (no critic at inference); only its
    first cfg.execute actions are returned (receding horizon; 0 = the whole chunk)."""
    def act(obs):
        s = torch.as_tensor(norm.obs(obs), dtype=torch.float32, device=cfg.device)
        x0 = torch.randn(len(obs), cfg.horizon, actor.cfg.action_dim, generator=gen).to(cfg.device)
        return norm.unact(sample_actions(actor, s, cfg.ode_steps, x0=x0).cpu().numpy())[:, :cfg.execute or cfg.horizon]
    return act


def progress_of(info, spec):
    """Privileged progress (only the oracle-reward option uses it); stage / K where the env gives none."""
    return info.get("progress", info["stage"] / len(spec["stage_names"]))


def reached_of(info):
    return np.array(info.get("stage_reached", info["stage_flags"]))


def rollout(spec, policy, seeds):
    """Run one episode per seed, all envs stepped together chunk by chunk (each chunk executed open-loop); the
    stored actions are the executed ones, clipped to the env's action box."""
    envs = [spec["make"]() for _ in seeds]
    eps = []
    for env, sd in zip(envs, seeds):
        o, info = env.reset(seed=int(sd))
        eps.append({"obs": [o], "actions": [], "stage": [info["stage"]], "progress": [progress_of(info, spec)],
                    "success": False, "return": 0.0, "flags": reached_of(info), "unstable": False, "seed": int(sd)})
    active = list(range(len(envs)))
    while active:
        chunks = policy(np.stack([eps[i]["obs"][-1] for i in active]))
        still = []
        for j, i in enumerate(active):
            space = getattr(envs[i], "action_space", None)
            for a in chunks[j]:
                if space is not None:               # store what is executed: both envs clip to their box
                    a = np.clip(a, space.low, space.high)
                o, r, term, trunc, info = envs[i].step(a)
                e = eps[i]
                e["obs"].append(o); e["actions"].append(a); e["stage"].append(info["stage"])
                e["progress"].append(progress_of(info, spec)); e["return"] += r; e["flags"] = reached_of(info)
                if term or trunc:
                    e["success"], e["unstable"] = info["success"], bool(info.get("unstable", False))
                    e["disturbed"] = bool(info.get("disturbance_fired", False))
                    break
            else:
                still.append(i)
        active = still
    for e in eps:
        for k in ("obs", "actions", "stage", "progress"):
            e[k] = np.asarray(e[k], np.float32 if k in ("obs", "actions", "progress") else np.int64)
    return eps


def evaluate(spec, policy, n, seed):
    """The paper's protocol (Sec. 4): per-stage success (stage reached, retries allowed), Avg (unweighted mean
    over stages), Overall (end-to-end success), and the mean env return, over n fresh seeded episodes."""
    eps = rollout(spec, policy, [10_000_000 + 1000 * seed + i for i in range(n)])
    flags = np.array([e["flags"] for e in eps], float)
    res = {f"stage/{name}": flags[:, j].mean() for j, name in enumerate(spec["stage_names"])}
    res.update({"avg": float(flags.mean()), "success": float(np.mean([e["success"] for e in eps])),
                "return": float(np.mean([e["return"] for e in eps]))})
    fired = [e["success"] for e in eps if e.get("disturbed")]
    if fired:                                   # disturbance runs: recovery = success among disturbed episodes
        res.update({"disturbance_fired": len(fired) / len(eps), "recovery": float(np.mean(fired)),
                    "n_fired": len(fired), "n_recovered": int(sum(fired))})
    return res, eps


def q2_row(label, cells):
    """One row of Table q2_disturbance: cells = [(recovered, fired)] per policy, then the Δ of the first two."""
    pct = lambda rec, fired: f"{100 * rec / fired:.0f}% ({rec}/{fired})" if fired else "-"
    (ra, fa), (rb, fb) = cells[:2]
    delta = f"{100 * (rb / fb - ra / fa):+.0f}%" if fa and fb else "-"
    return [label, *(pct(*c) for c in cells), delta]


def load_policy(path):
    """A saved policy_<phase>.pt -> (its run's Config on the CPU, Normalizer, actor in eval mode)."""
    try:
        st = torch.load(path, map_location="cpu", weights_only=False)
        saved = Config(**{k: v for k, v in st["config"].items() if k in Config.__dataclass_fields__})
        norm = Normalizer(**{k: np.asarray(v) for k, v in st["normalizer"].items()})
    except FileNotFoundError:
        raise
    except Exception as e:
        raise ValueError(f"{path} is not a saved policy ({type(e).__name__}: {e})")
    cfg = dataclasses.replace(saved, device="cpu")
    actor = VelocityField(DiTConfig(horizon=cfg.horizon, action_dim=len(norm.act_low), state_dim=len(norm.obs_mean),
                                    dim=cfg.dit_dim, depth=cfg.dit_depth, heads=cfg.dit_heads))
    actor.load_state_dict(st["actor"])
    return cfg, norm, actor.eval()


def eval_only(path, n_episodes, seed, disturbance=None):
    """Evaluate a saved policy (policy_<phase>.pt) without training; writes eval_<phase>[_<disturbance>].*
    next to it.  n_episodes None: the saved run's eval_episodes."""
    cfg, norm, actor = load_policy(path)
    n_episodes = n_episodes or cfg.eval_episodes
    spec = ENVS[cfg.env](cfg.task)
    if disturbance:
        if "make_disturbed" not in spec:
            raise ValueError(f"--disturbance needs an env with disturbances (airpods), not {cfg.env}")
        spec = dict(spec, make=lambda: spec["make_disturbed"](disturbance))
    res, _ = evaluate(spec, make_policy(actor, norm, cfg, torch.Generator().manual_seed(seed)), n_episodes, seed)
    stem = "eval_" + os.path.basename(path)[len("policy_"):-len(".pt")] + (f"_{disturbance}" if disturbance else "")
    name = stem[len("eval_"):]
    write_table({name: res}, spec, os.path.dirname(path), f"{path}: {n_episodes} episodes, seed {seed}"
                + (f", disturbance {disturbance} (fired in {100 * res.get('disturbance_fired', 0):.0f}%, "
                   f"recovery {100 * res.get('recovery', float('nan')):.0f}%)" if disturbance else ""), stem)
    return {name: res}


def disturbance_table(spec, actors, norm, cfg, n, run):
    """Table q2_disturbance: for each of the env's disturbance families, n trials of each policy in
    actors ({"Offline": actor, "+Online": actor}); recovery = end-to-end success among the trials in which
    the disturbance fired (a policy that never reaches the trigger stage is never disturbed).  Writes
    disturbance.{md,csv,json} in run and returns {family: {policy: eval results}}."""
    out, t0 = {}, time.time()
    for fam in airpods_env.DISTURBANCES:
        dspec = dict(spec, make=lambda fam=fam: spec["make_disturbed"](fam))
        out[fam] = {}
        for name, actor in actors.items():
            res, _ = evaluate(dspec, make_policy(actor, norm, cfg, torch.Generator().manual_seed(cfg.seed)), n, cfg.seed)
            out[fam][name] = {"n_fired": 0, "n_recovered": 0, "recovery": float("nan"), **res}
        print(f"[disturbance] {fam}: " + ", ".join(f"{k} recovered {r['n_recovered']}/{r['n_fired']} fired"
                                                    for k, r in out[fam].items()) + f" ({time.time() - t0:.0f} s)")
    names = list(actors)
    rows = [q2_row(airpods_env.DISTURBANCE_LABELS[fam], [(res[k]["n_recovered"], res[k]["n_fired"]) for k in names])
            + [" / ".join(f"{100 * res[k]['success']:.0f}%" for k in names)] for fam, res in out.items()]
    head = ["Disturbance", *names, "Δ", f"success over all {n} trials ({' / '.join(names)})"]
    text = (f"Recovery rates (Table q2_disturbance layout): success among the trials in which the disturbance "
            f"fired (recovered/fired), {n} trials per family, seed {cfg.seed}\n\n{markdown_table(head, rows)}")
    print(f"\n{text}\n")
    open(os.path.join(run, "disturbance.md"), "w").write(text + "\n")
    cols = ("recovery", "n_recovered", "n_fired", "success")
    with open(os.path.join(run, "disturbance.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["disturbance"] + [f"{k} {c}" for k in names for c in cols])
        w.writerows([[fam] + [res[k][c] for k in names for c in cols] for fam, res in out.items()])
    json.dump(out, open(os.path.join(run, "disturbance.json"), "w"), indent=2)
    return out


def disturbance_table_of_run(run, n, method="flowdpg"):
    """--disturbance-table RUN: Table q2_disturbance for a finished run's offline and +online policies."""
    paths = {k: os.path.join(run, f"policy_{method}_{p}.pt") for k, p in (("Offline", "offline"), ("+Online", "online"))}
    missing = [p for p in paths.values() if not os.path.exists(p)]
    if missing:
        raise FileNotFoundError(f"{run} has no {', '.join(os.path.basename(p) for p in missing)} (needs a finished "
                                f"offline and online phase)")
    loaded = {k: load_policy(p) for k, p in paths.items()}
    cfg, norm, _ = loaded["Offline"]
    spec = ENVS[cfg.env](cfg.task)
    if "make_disturbed" not in spec:
        raise ValueError(f"--disturbance-table needs an env with disturbances (airpods), not {cfg.env}")
    return disturbance_table(spec, {k: v[2] for k, v in loaded.items()}, norm, cfg,
                             n or cfg.disturbance_trials, run)


# ============================================================================ checkpoints and logging
def save_ckpt(path, ag, phase, k, extra):
    state = {"phase": phase, "step": k, "actor": ag.actor.state_dict(), "head": ag.head.state_dict(),
             "opt_actor": ag.opt_actor.state_dict(), "opt_critic": ag.opt_critic.state_dict(),
             "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
             **extra}
    torch.save(state, path + ".tmp")
    os.replace(path + ".tmp", path)                   # atomic: a kill mid-save keeps the previous checkpoint


def load_ckpt(path, ag):
    try:
        st = torch.load(path, map_location=ag.actor.pos_embed.device, weights_only=False)
    except Exception as e:
        raise ValueError(f"checkpoint {path} is unreadable ({type(e).__name__}); delete it to restart that phase")
    ag.actor.load_state_dict(st["actor"]); ag.head.load_state_dict(st["head"])
    ag.opt_actor.load_state_dict(st["opt_actor"]); ag.opt_critic.load_state_dict(st["opt_critic"])
    torch.set_rng_state(st["rng"]["torch"]); np.random.set_state(st["rng"]["numpy"]); random.setstate(st["rng"]["python"])
    return st


class Logger:
    def __init__(self, path):
        self.path = path

    def log(self, phase, k, m):
        with open(self.path, "a") as f:
            f.write(json.dumps({"phase": phase, "step": k, **m}) + "\n")

    def truncate(self, phase, k):
        """On resume, drop lines of this phase logged after its checkpoint (they will be logged again)."""
        if not os.path.exists(self.path):
            return
        keep = [l for l in open(self.path) if l.strip() and not (json.loads(l)["phase"] == phase and json.loads(l)["step"] > k)]
        open(self.path, "w").writelines(keep)


# ============================================================================ one training phase
def _rollout_worker(cfg_dict, norm_dict, state, seed0, inbox, outbox):
    """Worker process: roll out the latest synced policy forever, sending each batch of episodes back.
    A None in the inbox stops it."""
    torch.set_num_threads(1)
    cfg = dataclasses.replace(Config(**cfg_dict), device="cpu")
    spec, norm = ENVS[cfg.env](cfg.task), Normalizer(**norm_dict)
    actor = VelocityField(DiTConfig(**state["dit"])).eval()
    gen, n = torch.Generator().manual_seed(seed0), 0
    import multiprocessing as mp
    while True:
        if not mp.parent_process().is_alive():           # the learner was killed: do not linger as an orphan
            return
        while not inbox.empty() or state is None:
            state = inbox.get()
            if state is None:
                return
        actor.load_state_dict(state["weights"])
        eps = rollout(spec, make_policy(actor, norm, cfg, gen), [seed0 + n + i for i in range(cfg.rollout_episodes)])
        n += len(eps)
        outbox.put(eps)


class RolloutWorker:
    """Asynchronous rollout collection (Algorithm alg:main, online phase): a separate process holds the
    deployed policy and appends episodes; ``sync`` sends it new weights; a worker that dies is restarted
    (up to max_restarts times, each reported) and never silently lost."""

    def __init__(self, cfg, norm, actor, seed0, max_restarts=3):
        import multiprocessing as mp
        self.ctx, self.cfg, self.norm, self.seed0 = mp.get_context("spawn"), cfg, norm, seed0
        self.restarts, self.max_restarts, self.received = 0, max_restarts, 0
        self.state = self._state(actor)
        self._start()

    @staticmethod
    def _state(actor):
        return {"dit": dataclasses.asdict(actor.cfg), "weights": {k: v.detach().cpu() for k, v in actor.state_dict().items()}}

    def _start(self):
        self.inbox, self.outbox = self.ctx.Queue(), self.ctx.Queue()
        seed0 = self.seed0 + 100_000 * self.restarts + self.received
        self.proc = self.ctx.Process(target=_rollout_worker, daemon=True,
                                     args=(dataclasses.asdict(self.cfg), dataclasses.asdict(self.norm), self.state,
                                           seed0, self.inbox, self.outbox))
        self.proc.start()

    def ensure_alive(self):
        if self.proc.is_alive():
            return
        if self.restarts >= self.max_restarts:
            raise RuntimeError(f"rollout worker died {self.restarts + 1} times (exit code {self.proc.exitcode}); stopping")
        self.restarts += 1
        print(f"\n[online] rollout worker died (exit code {self.proc.exitcode}); restart {self.restarts}/{self.max_restarts}")
        self._start()

    def sync(self, actor):
        self.state = self._state(actor)
        self.inbox.put(self.state)

    def poll(self, block=False, timeout=600):
        """Episodes sent since the last poll; with block, wait for at least one batch."""
        import queue
        out, t0 = [], time.time()
        while True:
            try:
                out += self.outbox.get(timeout=1.0) if block and not out else self.outbox.get_nowait()
            except queue.Empty:
                self.ensure_alive()
                if out or not block:
                    break
                if time.time() - t0 > timeout:
                    raise RuntimeError(f"rollout worker sent nothing in {timeout} s")
        self.received += len(out)
        return out

    def stop(self):
        self.inbox.put(None)
        self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.terminate()


def train_phase(ag, phase, cfg, n_steps, off_buf, run, logger, spec=None, norm=None, sarm=None, deployed=None):
    """Offline phase (online=False: batches from D_off) or online phase (1:1 from D_off and D_on, rollouts
    of the deployed policy every rollout_every steps, sync every N_sync)."""
    online = deployed is not None
    path = os.path.join(run, f"ckpt_{phase}.pt")
    gen = torch.Generator().manual_seed(cfg.seed * 7919 + len(phase))
    on_buf, k0, n_eps = None, 0, 0
    if cfg.resume and os.path.exists(path):
        st = load_ckpt(path, ag)
        k0, on_buf, n_eps = st["step"], st.get("on_buf"), st.get("n_eps", 0)
        gen.set_state(st["gen"])
        if online:
            deployed.load_state_dict(st["deployed"])
        logger.truncate(phase, k0)
        print(f"[{phase}] resumed at step {k0}/{n_steps}")
        if st.get("done"):
            return ag, on_buf
    pol_gen = torch.Generator().manual_seed(cfg.seed * 31 + 1)
    seed0 = 5_000_000 + 10_000 * cfg.seed
    worker = RolloutWorker(cfg, norm, deployed, seed0 + n_eps) if online and cfg.async_rollouts else None
    t0, diag_cos = time.time(), []
    try:
        for k in range(k0 + 1, n_steps + 1):
            eps = []
            if worker is not None:                                                      # D_on <- worker's rollouts
                eps = worker.poll(block=on_buf is None)
            elif online and (on_buf is None or (k - 1) % cfg.rollout_every == 0):       # D_on <- rollouts, in-process
                eps = rollout(spec, make_policy(deployed, norm, cfg, pol_gen),
                              [seed0 + n_eps + i for i in range(cfg.rollout_episodes)])
            if eps:
                n_eps += len(eps)
                bad = [i for i, e in enumerate(eps) if e["unstable"]]
                if bad:                                        # unstable simulation: reported and discarded
                    print(f"\n[{phase}] discarding {len(bad)} unstable rollout(s) of {len(eps)}")
                    eps = [e for e in eps if not e["unstable"]]
                if eps:
                    ch = chunk_episodes(eps, cfg.horizon)
                    r = label_rewards(ch, sarm, sarm_rcfg(cfg), cfg.oracle_reward)
                    on_buf = cat_buffers(on_buf, to_tensors(ch, r, norm, cfg.device))
            if online and on_buf is not None:                                           # 1:1 mini-batch
                b = cat_buffers(sample(off_buf, cfg.batch_size // 2, gen), sample(on_buf, cfg.batch_size - cfg.batch_size // 2, gen))
            else:
                b = sample(off_buf, cfg.batch_size, gen)
            ag.actor.train()
            m = update(ag, b, cfg, k + (cfg.n_off if online else 0), diagnostics=k % cfg.log_every == 0 or k == n_steps)
            if online and k % cfg.n_sync == 0:                                          # sync pi_theta to deployment
                deployed.load_state_dict(ag.actor.state_dict())
                if worker is not None:
                    worker.sync(deployed)
            if cfg.env == "toy" and ag.method != "bc" and k % cfg.diag_every == 0:
                n = min(64, cfg.batch_size)
                c = update_direction_cosine(ag.actor, lambda s, a: ag.head.q_min(s, a), b["s"][:n], b["a"][:n],
                                            cfg.ode_steps, flowdpg_cfg(cfg))
                m["diag/cos_flowdpg_bptt"] = c
                diag_cos.append(c)
            if k % cfg.log_every == 0 or k == n_steps:
                m["time/elapsed_s"] = time.time() - t0
                logger.log(phase, k, m)
                cs = f" cos(FlowDPG,BPTT) {np.mean(diag_cos[-5:]):+.2f}" if diag_cos else ""
                qs = f" q_loss {m['critic/q_loss']:.3f}" if "critic/q_loss" in m else ""
                print(f"\r[{phase}] step {k}/{n_steps} actor {m['actor/loss']:.3f}{qs} lam {m['actor/lambda']:.2f}"
                      f" proj {m['actor/proj_err']:.3f}{cs}" + (f" D_on {len(on_buf['s'])}" if online else ""),
                      end="\n" if k == n_steps else "", flush=True)
            if k % cfg.ckpt_every == 0 or k == n_steps:
                extra = {"gen": gen.get_state(), "on_buf": on_buf, "n_eps": n_eps, "done": k == n_steps}
                if online:
                    extra["deployed"] = deployed.state_dict()
                save_ckpt(path, ag, phase, k, extra)
    finally:
        if worker is not None:
            worker.stop()
    return ag, on_buf


def sarm_rcfg(cfg):
    return RewardConfig(cfg.beta_stage, cfg.r_success, cfg.r_fail)


# ============================================================================ plots
def pyplot():
    """matplotlib.pyplot on the file-only Agg backend (imported on first use: training needs no matplotlib)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_curves(metrics_path, out):
    plt = pyplot()
    rows = [json.loads(l) for l in open(metrics_path) if l.strip()]
    keys = ["actor/loss", "actor/bc", "critic/q_loss", "critic/v_loss", "actor/lambda", "actor/proj_err",
            "actor/q_disc", "diag/cos_flowdpg_bptt", "critic/v_mean", "critic/q_min_mean"]
    phases = [p for p in dict.fromkeys(r["phase"] for r in rows) if p != "sarm"]
    colors = {p: f"C{i}" for i, p in enumerate(phases)}
    fig, axes = plt.subplots(2, 5, figsize=(20, 6.5))
    for ax, key in zip(axes.flat, keys):
        if not any(key in r for r in rows):
            ax.text(0.5, 0.5, f"{key}\nnot logged in this run", ha="center", va="center", fontsize=9)
            ax.set_axis_off()
            continue
        for phase in phases:
            pts = [(r["step"], r[key]) for r in rows if r["phase"] == phase and key in r]
            if phase.endswith("online"):
                pts = [(s + next((r["step"] for r in rows[::-1] if r["phase"] == phase.replace("online", "offline")), 0), y)
                       for s, y in pts]
            if pts:
                ax.plot(*zip(*pts), label=phase, lw=1, color=colors[phase])
        ax.set_title({"actor/proj_err": "projection error ||a_hat - x1||", "actor/q_disc": "|Q(s,a_hat) - Q(s,x1)|",
                      "diag/cos_flowdpg_bptt": "cos(FlowDPG update, BPTT-DPG grad) (toy only)",
                      "actor/bc": "L_BC (flow matching)", "critic/v_mean": "V_psi(s), batch mean",
                      "critic/q_min_mean": "min_i Q_phi_i(s, a), batch mean"}.get(key, key), fontsize=9)
        ax.set_xlabel("learner step", fontsize=8)
        if key in ("actor/proj_err", "critic/q_loss", "critic/v_loss"):
            ax.set_yscale("log")
    handles = [plt.Line2D([], [], color=colors[p], label=p) for p in phases]
    axes.flat[0].legend(handles=handles, fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_toy_rollouts(results, policies, head, norm, out, v_label):
    """Top: rollout paths of each method over the learned value landscape V_psi (key held, time 0.3).
    Bottom: action samples, 16 chunks drawn by the ODE sampler at each of 6 fixed states, as the paths
    p + STEP * cumsum(a) they would trace in free motion."""
    plt = pyplot()
    xs = np.linspace(-0.97, 0.97, 80)
    X, Y = np.meshgrid(xs, xs)
    obs = np.stack([X.ravel(), Y.ravel(), X.ravel(), Y.ravel(), np.full(X.size, 0.3)], -1).astype(np.float32)
    with torch.no_grad():
        V = head.value(torch.as_tensor(norm.obs(obs), dtype=torch.float32, device=head.v[0].weight.device))
    V = V.cpu().numpy().reshape(X.shape)
    probe = np.array([[0.0, -0.85, 0.0, -0.5, 0.0], [-0.6, -0.3, -0.6, -0.3, 0.3], [0.6, -0.3, 0.6, -0.3, 0.3],
                      [0.0, -0.3, 0.0, -0.3, 0.3], [-0.6, 0.4, -0.6, 0.4, 0.5], [0.6, 0.4, 0.6, 0.4, 0.5]], np.float32)
    n = len(results)
    fig, axes = plt.subplots(2, n, figsize=(5 * n, 10), squeeze=False)
    bx, by = toy_env.BLOCK_HALF
    for col, (name, eps) in enumerate(results.items()):
        for row in (0, 1):
            ax = axes[row, col]
            im = ax.contourf(X, Y, V, levels=30, cmap="viridis")
            ax.add_patch(plt.Rectangle((-bx, -by), 2 * bx, 2 * by, color="k"))
            ax.add_patch(plt.Circle(toy_env.GOAL, toy_env.GOAL_RADIUS, fill=False, color="w", lw=2))
            ax.set_xlim(-1, 1); ax.set_ylim(-1, 1); ax.set_aspect("equal")
        for e in eps[:30]:
            p = e["obs"][:, :2]
            axes[0, col].plot(p[:, 0], p[:, 1], color="tab:orange" if e["success"] else "tab:red", lw=0.8, alpha=0.8)
            axes[0, col].plot(*e["obs"][0, 2:4], "y*", ms=6)
        axes[0, col].set_title(f"{name}\nrollouts, success {np.mean([e['success'] for e in eps]):.0%}", fontsize=10)
        chunks = policies[name](np.repeat(probe, 16, axis=0))                   # (6 * 16, H, 2) raw actions
        for k, c in enumerate(chunks):
            o = probe[k // 16]
            path = o[:2] + toy_env.STEP * np.cumsum(np.clip(c, -1, 1), axis=0)
            axes[1, col].plot(*np.vstack([o[:2], path]).T, color="w", lw=0.7, alpha=0.7)
        axes[1, col].plot(probe[:, 0], probe[:, 1], "ro", ms=4)
        axes[1, col].set_title(f"{name}\n16 sampled action chunks at 6 states", fontsize=10)
    fig.colorbar(im, ax=axes, shrink=0.6, label=v_label)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def plot_stage_coverage(rollouts, stage_names, out):
    """Cumulative stage coverage (as Fig. q4_stage_coverage): share of evaluation episodes reaching each stage."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(1.2 * len(stage_names) + 3, 3.5))
    for name, eps in rollouts.items():
        cov = 100 * np.array([e["flags"] for e in eps], float).mean(0)
        ax.plot(range(len(stage_names)), cov, "o-", label=name)
    ax.set_xticks(range(len(stage_names)), [n.replace("_", " ") for n in stage_names], fontsize=8)
    ax.set_ylabel("episodes reaching stage (%)")
    ax.set_ylim(-3, 103)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_rollout_values(ep, sarm, head, norm, horizon, name, out):
    """Along one evaluation rollout (as App. C, fig:sarm_value): SARM's stage z(o_t) and progress phi(o_t),
    and the learned V_psi(s_t) and min_i Q_phi_i(s_t, a_{t:t+H}) with the chunk the policy executed."""
    plt = pyplot()
    obs = torch.as_tensor(ep["obs"][:-1], dtype=torch.float32)
    z, phi = sarm.predict(obs)
    L = len(ep["actions"])
    idx = np.minimum(np.arange(L)[:, None] + np.arange(horizon)[None], L - 1)
    dev = head.v[0].weight.device
    s = torch.as_tensor(norm.obs(ep["obs"][:-1]), dtype=torch.float32, device=dev)
    a = torch.as_tensor(norm.act(ep["actions"][idx]), dtype=torch.float32, device=dev)
    with torch.no_grad():
        v, q = head.value(s).cpu().numpy(), head.q_min(s, a).cpu().numpy()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    a1.plot(phi.numpy(), label="progress phi(o_t)")
    a1b = a1.twinx()
    a1b.step(range(L), z.numpy(), where="post", color="tab:olive", label="stage z(o_t)")
    a1b.plot(range(L + 1), ep["stage"], ":", color="k", lw=0.8, label="true stage")
    a1.set_ylabel("progress"); a1b.set_ylabel("stage")
    a1.legend(loc="upper left", fontsize=8); a1b.legend(loc="lower right", fontsize=8)
    a2.plot(v, label="V_psi(s_t)")
    a2.plot(q, label="min_i Q_phi_i(s_t, a_t)")
    a2.set_xlabel("env step"); a2.legend(fontsize=8)
    a1.set_title(f"{name}: one evaluation rollout (success {ep['success']})", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


# ============================================================================ the whole run
def run_one(cfg):
    """Data -> SARM -> methods (offline, online) -> evaluation table.  Returns {row name: eval results}."""
    spec = ENVS[cfg.env](cfg.task)
    run = cfg.run_dir or os.path.join("runs", f"{cfg.env}-{cfg.method}-s{cfg.seed}")
    os.makedirs(run, exist_ok=True)
    cfg_path = os.path.join(run, "config.json")
    if cfg.resume and os.path.exists(cfg_path):
        saved = json.load(open(cfg_path))
        defaults = dataclasses.asdict(Config())          # a field newer than the saved run: its default
        diff = {k: (saved.get(k, defaults[k]), v) for k, v in dataclasses.asdict(cfg).items()
                if k not in ("resume", "run_dir", "data_dir", "device") and saved.get(k, defaults[k]) != v}
        if diff:
            raise ValueError(f"--resume with a config that differs from {cfg_path}: {diff}")
    elif os.path.exists(os.path.join(run, "metrics.jsonl")) and not cfg.resume:
        raise ValueError(f"run folder {run} already holds a run; pass --resume to continue it or --run-dir to start anew")
    json.dump(dataclasses.asdict(cfg), open(cfg_path, "w"), indent=2)
    logger = Logger(os.path.join(run, "metrics.jsonl"))
    random.seed(cfg.seed); np.random.seed(cfg.seed); torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t_start = time.time()

    # 1. demonstrations D_off
    demos = spec["demos"](cfg.n_demos, cfg.seed, cfg.data_dir)
    print(f"[data] {len(demos)} demonstrations, {sum(len(e['actions']) for e in demos)} steps, "
          f"demo success {np.mean([e['success'] for e in demos]):.0%}")
    norm = Normalizer.fit(demos)
    chunks = chunk_episodes(demos, cfg.horizon)
    obs_dim, act_dim = demos[0]["obs"].shape[1], demos[0]["actions"].shape[1]

    # 2. SARM on the annotated subset, frozen; rewards for every chunk, Eq. (chunkreward)
    n_ann = max(1, int(SARMConfig.annotated_fraction * len(demos)))
    ann = demos[:n_ann]
    sarm, sm = train_sarm(np.concatenate([e["obs"] for e in ann]), np.concatenate([e["stage"] for e in ann]),
                          np.concatenate([e["progress"] for e in ann]), len(spec["stage_names"]),
                          SARMConfig(steps=cfg.sarm_steps), seed=cfg.seed)
    sarm.to("cpu")
    logger.truncate("sarm", -1)                         # one SARM line per run, also after --resume
    logger.log("sarm", 0, sm)
    off_buf = to_tensors(chunks, label_rewards(chunks, sarm, sarm_rcfg(cfg), cfg.oracle_reward), norm, cfg.device)

    # 3.-4. methods
    base = "flowdpg" if cfg.method == "all" else cfg.method
    plan = ([("bc", False)] if cfg.method in ("all", "bc") else []) + \
           ([(base, False)] + ([(base, True)] if cfg.n_on > 0 else []) if base != "bc" else [])
    names = {"bc": "BC", "flowdpg": "FlowDPG", "bptt": "BPTT-DPG", "adjoint": "Adjoint-DPG"}
    results, rollouts, policies, agents, actors = {}, {}, {}, {}, {}
    for method, online in plan:
        phase = f"{method}_{'online' if online else 'offline'}"
        if online:
            ag = agents[method]                         # continue from the offline agent
            deployed = copy.deepcopy(ag.actor).eval()
            ag, _ = train_phase(ag, phase, cfg, cfg.n_on, off_buf, run, logger, spec, norm, sarm, deployed)
            row = f"{names[method]} (+online)"
        else:
            torch.manual_seed(cfg.seed)                 # every method starts from the same initial weights
            ag = make_agent(cfg, obs_dim, act_dim, method)
            ag, _ = train_phase(ag, phase, cfg, cfg.n_off, off_buf, run, logger)
            agents[method] = copy.deepcopy(ag)
            row = names[method] if method == "bc" else f"{names[method]} (offline)"
        # 5. evaluation
        ag.actor.eval()
        res, eps = evaluate(spec, make_policy(ag.actor, norm, cfg, torch.Generator().manual_seed(cfg.seed)),
                            cfg.eval_episodes, cfg.seed)
        policies[row] = make_policy(copy.deepcopy(ag.actor), norm, cfg, torch.Generator().manual_seed(cfg.seed + 1))
        results[row], rollouts[row], actors[row] = res, eps, copy.deepcopy(ag.actor)
        print(f"[eval] {row}: success {res['success']:.0%}, return {res['return']:.2f}")
        torch.save({"actor": ag.actor.state_dict(), "head": ag.head.state_dict(), "normalizer": dataclasses.asdict(norm),
                    "config": dataclasses.asdict(cfg), "eval": res}, os.path.join(run, f"policy_{phase}.pt"))

    write_table(results, spec, run, f"{cfg.eval_episodes} episodes, seed {cfg.seed}")
    plot_curves(os.path.join(run, "metrics.jsonl"), os.path.join(run, "curves.png"))
    plot_stage_coverage(rollouts, spec["stage_names"], os.path.join(run, "stage_coverage.png"))
    last, critic_of = list(rollouts)[-1], next((m for m in agents if m != "bc"), None)
    if critic_of:
        plot_rollout_values(rollouts[last][0], sarm, agents[critic_of].head, norm, cfg.horizon, last,
                            os.path.join(run, "rollout_values.png"))
    if cfg.env == "toy":                                            # BC trains no critic
        plot_toy_rollouts(rollouts, policies, agents[critic_of or "bc"].head, norm,
                          os.path.join(run, "toy_rollouts.png"),
                          f"V_psi(s), key held ({names[critic_of]} critic)" if critic_of else "V_psi untrained (BC only)")
    if "media" in spec:                             # the last policy's best evaluation rollout, as a GIF
        ep = max(rollouts[last], key=lambda e: (e["success"], int(e["flags"].sum()), -len(e["actions"])))
        t0 = time.time()
        m = spec["media"](ep, os.path.join(run, "policy_rollout.gif"), last)
        print(f"[media] {m['gif']} ({m['frames']} frames, seed {ep['seed']}, {int(ep['flags'].sum())} stages "
              f"reached) and {m['sheet']}, {time.time() - t0:.0f} s")
    off, on = f"{names[base]} (offline)", f"{names[base]} (+online)"
    if "make_disturbed" in spec and cfg.disturbance_trials and off in actors and on in actors:
        disturbance_table(spec, {"Offline": actors[off], "+Online": actors[on]}, norm, cfg, cfg.disturbance_trials, run)
    print(f"[done] {time.time() - t_start:.0f} s; run folder {run}")
    return results


def table_columns(spec):
    """Table main_airpods' layout: one column per stage, then Overall (end-to-end success) and Avg; + return."""
    cols = [f"stage/{n}" for n in spec["stage_names"]] + ["success", "avg", "return"]
    names = {"success": "Overall", "avg": "Avg"}
    return cols, ["method"] + [names.get(c, c.replace("stage/", "").replace("_", " ")) for c in cols]


def markdown_table(head, rows):
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] +
                     ["| " + " | ".join(r) + " |" for r in rows])


def write_table(results, spec, run, caption, stem="results"):
    cols, head = table_columns(spec)
    fmt = lambda c, v: f"{v:.2f}" if c == "return" else f"{100 * v:.0f}%"
    text = markdown_table(head, [[name] + [fmt(c, r[c]) for c in cols] for name, r in results.items()])
    print(f"\n{caption}\n{text}\n")
    if run:
        open(os.path.join(run, f"{stem}.md"), "w").write(f"{caption}\n\n{text}\n")
        with open(os.path.join(run, f"{stem}.csv"), "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(head)
            w.writerows([[name] + [r[c] for c in cols] for name, r in results.items()])
        json.dump(results, open(os.path.join(run, f"{stem}.json"), "w"), indent=2)


def summarize_seeds(all_results, spec, out_dir, seeds, n_eval):
    """Mean +- sample std over seeds, one row per method (the README table); with each seed's
    <out_dir>/s<seed>/disturbance.json present, also Table q2_disturbance pooled over the seeds.
    Writes summary.md and summary.csv (the per-seed values) in out_dir."""
    cols, head = table_columns(spec)
    rows = []
    for name in all_results[0]:
        cells = [name]
        for c in cols:
            x = np.array([r[name][c] for r in all_results]) * (1 if c == "return" else 100)
            sd = x.std(ddof=1) if len(x) > 1 else 0.0
            cells.append(f"{x.mean():.2f} ± {sd:.2f}" if c == "return" else f"{x.mean():.0f} ± {sd:.0f}%")
        rows.append(cells)
    text = f"mean ± sample std over seeds {seeds}, {n_eval} evaluation episodes each\n\n{markdown_table(head, rows)}"
    dist_paths = [os.path.join(out_dir, f"s{sd}", "disturbance.json") for sd in seeds]
    if all(os.path.exists(p) for p in dist_paths):
        dist = [json.load(open(p)) for p in dist_paths]
        names = list(next(iter(dist[0].values())))
        drows = [q2_row(airpods_env.DISTURBANCE_LABELS[fam],
                        [tuple(sum(d[fam][k][c] for d in dist) for c in ("n_recovered", "n_fired")) for k in names])
                 for fam in dist[0]]
        text += (f"\n\nRecovery under disturbance (Table q2_disturbance layout), recovered/fired pooled over seeds "
                 f"{seeds}\n\n{markdown_table(['Disturbance', *names, 'Δ'], drows)}")
    print(f"\n{text}")
    os.makedirs(out_dir, exist_ok=True)
    open(os.path.join(out_dir, "summary.md"), "w").write(text + "\n")
    with open(os.path.join(out_dir, "summary.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed"] + head)
        w.writerows([[sd, name] + [r[name][c] for c in cols] for sd, r in zip(seeds, all_results) for name in r])


def summarize_dir(base):
    """--summarize DIR: the seeds table of finished runs DIR/s<seed>/ (run separately, e.g. in parallel)."""
    runs = sorted(d for d in os.listdir(base) if d.startswith("s") and d[1:].isdigit()
                  and os.path.exists(os.path.join(base, d, "results.json"))) if os.path.isdir(base) else []
    if not runs:
        raise FileNotFoundError(f"{base} has no finished runs s<seed>/results.json")
    cfgs = [json.load(open(os.path.join(base, d, "config.json"))) for d in runs]
    cfg = Config(**{k: v for k, v in cfgs[0].items() if k in Config.__dataclass_fields__})
    all_res = [json.load(open(os.path.join(base, d, "results.json"))) for d in runs]
    summarize_seeds(all_res, ENVS[cfg.env](cfg.task), base, [c["seed"] for c in cfgs], cfg.eval_episodes)
    return all_res


# ============================================================================ command line
def parse_args(argv=None):
    p = argparse.ArgumentParser(description="FlowDPG training (Algorithm alg:main)")

    def one_line_error(msg):                # bad input: one clear line, no usage dump, no traceback
        print(f"train.py: error: {msg} (see python train.py --help)", file=sys.stderr)
        sys.exit(2)
    p.error = one_line_error
    p.add_argument("--env", choices=sorted(ENVS), default="toy")
    p.add_argument("--method", choices=(*METHODS, "all"), default="all")
    p.add_argument("--preset", choices=sorted(PRESETS), default=None, help="default: the env's preset")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="run several seeds and print mean ± std")
    p.add_argument("--device", default="cpu")
    p.add_argument("--run-dir", default="")
    p.add_argument("--data-dir", default="data")
    p.add_argument("--task", choices=sorted(airpods_env.TASKS), default=None,
                   help="airpods task difficulty (default: the preset's; airpods preset: easy, paper preset: standard)")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--eval-only", metavar="POLICY", default=None,
                   help="evaluate a saved run folder's policy_<phase>.pt without training")
    p.add_argument("--disturbance", choices=airpods_env.DISTURBANCES, default=None,
                   help="with --eval-only on airpods: one disturbance family")
    p.add_argument("--summarize", metavar="DIR", default=None,
                   help="mean ± std table of finished runs DIR/s<seed>/ (e.g. seeds run in parallel with --run-dir)")
    p.add_argument("--disturbance-table", metavar="RUN", default=None,
                   help="Table q2_disturbance (all families, offline vs +online) for a finished airpods run folder")
    for name in ("n_off", "n_on", "n_sync", "n_warmup", "n_demos", "eval_episodes", "batch_size", "ode_steps",
                 "horizon", "execute", "log_every", "ckpt_every", "diag_every", "rollout_every", "rollout_episodes",
                 "sarm_steps", "disturbance_trials", "dit_dim", "dit_depth", "dit_heads",
                 "critic_hidden"):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=None)
    for name in ("alpha", "lambda_max", "mu_cons", "lr_actor", "lr_critic"):
        p.add_argument("--" + name.replace("_", "-"), type=float, default=None)
    p.add_argument("--no-cons", action="store_true", help="ablation: drop Eq. (cons)")
    p.add_argument("--no-adaptive", action="store_true", help="ablation: raw alpha*g instead of Eq. (adaptive)")
    p.add_argument("--oracle-reward", action="store_true", help="use the env's privileged stage/progress, not SARM")
    p.add_argument("--async-rollouts", action=argparse.BooleanOptionalAction, default=None,
                   help="online rollouts in a separate worker process (default on for airpods, off for the toy; "
                        "async runs are not reproducible bit for bit)")
    a = p.parse_args(argv)
    cfg = Config(env=a.env, method=a.method, seed=a.seed, device=a.device, run_dir=a.run_dir, data_dir=a.data_dir,
                 resume=a.resume,
                 use_cons=not a.no_cons, adaptive=not a.no_adaptive, oracle_reward=a.oracle_reward)
    cfg = dataclasses.replace(cfg, **PRESETS[a.preset or a.env])
    overrides = {k: v for k, v in vars(a).items() if k in Config.__dataclass_fields__ and v is not None
                 and k not in ("env", "method", "seed", "device", "run_dir", "data_dir", "resume", "oracle_reward")}
    may_be_zero = ("n_on", "n_warmup", "execute", "disturbance_trials")
    for k, v in overrides.items():
        if type(v) is int and v < (0 if k in may_be_zero else 1):
            p.error(f"--{k.replace('_', '-')} must be {'>= 0' if k in may_be_zero else 'positive'}, got {v}")
    cfg = dataclasses.replace(cfg, **overrides)
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        p.error(f"--device {cfg.device} requested but CUDA is not available here")
    if cfg.horizon <= 0 or cfg.batch_size < 2 or cfg.dit_dim % cfg.dit_heads:
        p.error("horizon must be positive, batch size >= 2, and dit_dim divisible by dit_heads")
    if cfg.execute > cfg.horizon:
        p.error(f"--execute {cfg.execute} is longer than the chunk (horizon {cfg.horizon})")
    if a.disturbance and not a.eval_only:
        p.error("--disturbance is an evaluation option: use it with --eval-only POLICY")
    return cfg, a


def main(argv=None):
    cfg, a = parse_args(argv)
    if a.eval_only:
        return eval_only(a.eval_only, a.eval_episodes, cfg.seed, a.disturbance)
    if a.disturbance_table:
        return disturbance_table_of_run(a.disturbance_table, a.disturbance_trials)
    if a.summarize:
        return summarize_dir(a.summarize)
    seeds = a.seeds
    if seeds:
        base = cfg.run_dir or os.path.join("runs", f"{cfg.env}-{cfg.method}")
        all_res = [run_one(dataclasses.replace(cfg, seed=s, run_dir=os.path.join(base, f"s{s}"))) for s in seeds]
        summarize_seeds(all_res, ENVS[cfg.env](cfg.task), base, seeds, cfg.eval_episodes)
        return all_res
    return run_one(cfg)


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FloatingPointError, FileNotFoundError) as e:
        sys.exit(f"error: {e}")
    except KeyboardInterrupt:
        sys.exit("interrupted: the last checkpoint is kept; rerun with --resume to continue")
