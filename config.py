"""The configuration of a run: Config (defaults: the paper's Table hyperparams), the CPU presets, the methods,
and the command line that builds a Config, every value checked before any work (one line, exit code 2).
train.py is the algorithm that reads it (Algorithm alg:main); `python train.py --help` lists the flags.
"""
import argparse
import dataclasses
import math
import sys
from dataclasses import dataclass

import torch

import airpods_env  # before anything imports mujoco: it sets MUJOCO_GL=egl
import baselines
from data import ENVS

METHODS = ("bc", "flowdpg", "bptt", "adjoint", *baselines.METHODS)
NAMES = {"bc": "BC", "flowdpg": "FlowDPG", "bptt": "BPTT-DPG", "adjoint": "Adjoint-DPG", "rabc": "RA-BC", "awr": "AWR",
         "recap": "RECAP", "dsrl": "DSRL", "pld": "PLD", "rlt": "RLT", "qam": "QAM"}       # table rows


# ============================================================================ config
@dataclass
class Config:
    """Defaults are the paper's Table hyperparams where they apply; PRESETS["toy"] is the CPU preset."""
    env: str = "toy"              # toy (airpods: separate issue)
    method: str = "all"           # one of METHODS, a comma list of them, or all (= bc, flowdpg offline, +online)
    seed: int = 0
    device: str = "cpu"           # cpu | cuda
    threads: int = 0              # torch CPU threads (0: torch's default)
    run_dir: str = ""             # default runs/<env>-<method>-s<seed>
    data_dir: str = "data"        # where dataset files are read from / generated into (airpods)
    task: str = "standard"        # airpods difficulty, airpods_env.TASKS (the airpods preset: "easy")
    obs: str = "state"            # airpods observation: state (48-D) | relative (+ airpods_env.relative_features)
    obs_clip: float = 0.0         # clip the observation z-scores to [-obs_clip, obs_clip] (0: off; data.Normalizer)
    demo_noise: float = 1.0       # airpods: the scripted demonstrator's noise stds times this (DemoNoise.scaled)
    demo_disturbed: int = 0       # airpods: this many more demonstrations, each under one disturbance family in
                                  # turn (airpods_env.DISTURBANCES), which the demonstrator recovers from
    max_steps: int = 0            # airpods: time limit of evaluation, online and disturbance episodes (0: the
                                  # env's 60 s = 600 steps); shorter for quick checks and the tests
    # flow policy (dit.py)
    horizon: int = 30             # H
    ode_steps: int = 12           # T, Euler steps at inference
    execute: int = 0              # actions of each sampled chunk executed before re-planning (0: all H)
    x0_zero: bool = False         # deployment: start the ODE solve at x0 = 0 (the mode of N(0, I)), not a draw
    explore_x0: bool = True       # online data collection draws x0 ~ N(0, I); False: the deployment's own rule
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
    # DSRL's noise actor (baselines.py): pi_w(s) = dsrl_noise_scale * tanh(MLP(s)), in std of x0.  The
    # deterministic actor saturates tanh (dsrl_check.py), so it deploys from the box's corners; at 1 their norm
    # is that of a draw x0 ~ N(0, I), at 2 (the bound before session 16) twice that, where the frozen flow
    # fails (AIRPODS_NOTES, "DSRL's noise bound")
    dsrl_noise_scale: float = 1.0
    # PLD's residual bound xi (a = clip(a_base + xi tanh(delta), -1, 1)) and RLT's anchor weight beta
    # (-Q(s, a) + beta ||a - a_ref||^2), baselines.BaselineConfig.  On AirPods both adapters leave the data at
    # these defaults, and at xi 0.02 or beta 1 they still complete no episode (AIRPODS_NOTES, session 17,
    # "Two levers on the adapters")
    pld_scale: float = 0.1
    rlt_beta: float = 0.1
    # IQL (iql.py)
    tau: float = 0.7
    gamma: float = 0.99
    rho: float = 0.005
    critic_hidden: int = 512
    critic_layers: int = 3
    critic_layer_norm: bool = False   # LayerNorm in the hidden layers of V and the critics (not in the paper)
    critic_dropout: float = 0.0   # Dropout in the critics' hidden layers, in their own losses only (not in the paper)
    # reward (sarm.py); oracle_reward uses the env's own reward instead of SARM
    beta_stage: float = 1.0
    r_success: float = 5.0
    r_fail: float = -1.0
    use_progress: bool = True     # reward ablation switches of Eq. (chunkreward): progress, stage, terminal terms
    use_stage: bool = True
    use_terminal: bool = True
    oracle_reward: bool = False
    sarm_steps: int = 1500
    # optimisation
    lr_actor: float = 1e-4
    lr_critic: float = 1e-4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0        # max global grad norm, actor and critics alike
    batch_size: int = 256
    lr_schedule: str = "constant" # constant | cosine (actor and critic lr decayed to 0 over each phase's steps)
    ema_decay: float = 0.0        # EMA of the actor's weights (0: off); the EMA copy is evaluated, saved, deployed
    online_lr_scale: float = 1.0  # online phase: both learning rates times this
    online_ratio: float = 0.5     # online phase: share of each mini-batch drawn from D_on (the paper's 1:1 = 0.5)
    critic_warmup_on: int = 0     # online phase: the first steps update the critics only (D_on fills first)
    freeze_state_embed_online: bool = False  # online phase: the DiT's state MLP s_embed is not updated (our
                                  # stand-in for Algorithm 1's frozen backbone: this DiT reads the state directly)
    # pipeline
    n_off: int = 10_000           # N_off
    n_on: int = 6_000             # N_on
    n_sync: int = 2_000           # N_sync
    rollout_every: int = 100      # online: learner steps between rollout batches
    rollout_episodes: int = 8     # online: episodes per rollout batch
    async_rollouts: bool = False  # online: collect rollouts in a separate worker process (RolloutWorker)
    rollout_workers: int = 1      # online, with async_rollouts: that many worker processes, each its own seed stream
    n_demos: int = 200
    eval_episodes: int = 50
    disturbance_trials: int = 50  # Table q2_disturbance: trials per disturbance family (airpods; 0 = skip)
    # logging
    log_every: int = 50
    diag_every: int = 100         # cosine(FlowDPG direction, BPTT-DPG gradient), toy only
    ckpt_every: int = 500
    resume: bool = False
    plots: bool = True            # the run's figures and GIF (reports.write_run_plots); --no-plots skips them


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
    # the grasp rate), 24,000 offline steps for BC and for FlowDPG (4,000 left BC at a third of the case grasps;
    # 12,000 doubled that; issue 9: 24,000 took BC from 50.0 +- 12.5 % to 66.0 +- 8.0 % Overall over 3 seeds,
    # level with the MSE regressor's 66 %), 50 evaluation episodes (25 left a standard error of 10 points);
    # alpha, lambda_max: below (issue 4 set alpha 0.1: at the toy's 0.25 the shift,
    # ~1.2 alpha per normalised action dimension, is a few mm per step and FlowDPG lost most pod grasps)
    "airpods": dict(threads=1, horizon=10, execute=5, ode_steps=8, dit_dim=64, dit_depth=2, dit_heads=4,
                    critic_hidden=256, batch_size=128, lr_actor=1e-3, lr_critic=1e-3, n_warmup=300,
                    n_off=24_000, n_on=3000, n_sync=500, rollout_every=100, rollout_episodes=4, n_demos=100,
                    eval_episodes=50, sarm_steps=1500, async_rollouts=True, task="easy",
                    # issue 9: EMA 0.999 of the actor's weights took BC from 0 % to 28 % Overall, and x0 = 0 at
                    # deployment to 48 / 68 / 48 % over seeds 0-2; FlowDPG offline (seed 0, x0 = 0) made 0 % at
                    # alpha 0.1, 28 % at 0.01 and 36 % at 0.01 with lambda_max 0.2 (AIRPODS_NOTES.md, "Issue 9")
                    ema_decay=0.999, x0_zero=True, alpha=0.01, lambda_max=0.2),
}
# The comparison tables' toy preset (tables.py uses it on the toy; issue 11): the toy's, with T = 4 and batch
# 64 (bench_tables.py: 39 % of the toy preset's training time per seed), about half the steps (800 offline, 400
# online; the warm-up and N_sync scaled alike) and a rollout batch every 25 steps, so that D_on holds about as
# many episodes as under the toy preset (128 against 160).  Its cost, and its tables against the toy preset's:
# README, "The paper's comparison on the toy".
PRESETS["toy-table"] = dict(PRESETS["toy"], ode_steps=4, batch_size=64, n_off=800, n_on=400, n_warmup=200, n_sync=200,
                            rollout_every=25)


# float flags and their valid ranges, checked before any work (the paper's Table hyperparams names them)
FLOAT_FLAGS = {
    "alpha": ("alpha >= 0", lambda x: x >= 0), "eps": ("eps > 0", lambda x: x > 0),
    "lambda_max": ("0 <= lambda_max <= 1", lambda x: 0 <= x <= 1), "mu_cons": ("mu_cons >= 0", lambda x: x >= 0),
    "tau": ("0 < tau < 1", lambda x: 0 < x < 1), "gamma": ("0 < gamma <= 1", lambda x: 0 < x <= 1),
    "rho": ("0 < rho <= 1", lambda x: 0 < x <= 1), "beta_stage": ("beta_stage >= 0", lambda x: x >= 0),
    "r_success": (None, lambda x: True), "r_fail": (None, lambda x: True),
    "lr_actor": ("lr_actor > 0", lambda x: x > 0), "lr_critic": ("lr_critic > 0", lambda x: x > 0),
    "weight_decay": ("weight_decay >= 0", lambda x: x >= 0), "grad_clip": ("grad_clip > 0", lambda x: x > 0),
    "ema_decay": ("0 <= ema_decay < 1", lambda x: 0 <= x < 1),
    "online_lr_scale": ("online_lr_scale > 0", lambda x: x > 0),
    "online_ratio": ("0 <= online_ratio <= 1", lambda x: 0 <= x <= 1),
    "demo_noise": ("demo_noise > 0", lambda x: x > 0),
    "obs_clip": ("obs_clip >= 0 (0: off)", lambda x: x >= 0),
    "critic_dropout": ("0 <= critic_dropout < 1", lambda x: 0 <= x < 1),
    "dsrl_noise_scale": ("dsrl_noise_scale > 0", lambda x: x > 0),
    "pld_scale": ("pld_scale > 0", lambda x: x > 0), "rlt_beta": ("rlt_beta >= 0", lambda x: x >= 0),
}


def method_list(method):
    """--method: all (= bc, flowdpg), one of METHODS, or a comma list of them."""
    methods = ["bc", "flowdpg"] if method == "all" else method.split(",")
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"unknown method {bad[0]!r}: choose from {', '.join(METHODS)}, a comma list, or all")
    return methods


# ============================================================================ command line
def parse_args(argv=None):
    p = argparse.ArgumentParser(description="FlowDPG training (Algorithm alg:main)")

    def one_line_error(msg):                # bad input: one clear line, no usage dump, no traceback
        print(f"train.py: error: {msg} (see python train.py --help)", file=sys.stderr)
        sys.exit(2)
    p.error = one_line_error
    p.add_argument("--env", choices=sorted(ENVS), default="toy")
    p.add_argument("--method", default="all", help=f"all (bc, flowdpg), or one or a comma list of: {', '.join(METHODS)}")
    p.add_argument("--preset", choices=sorted(PRESETS), default=None, help="default: the env's preset")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="run several seeds and print mean ± std")
    p.add_argument("--device", default="cpu")
    p.add_argument("--run-dir", default="")
    p.add_argument("--data-dir", default="data")
    p.add_argument("--task", choices=sorted(airpods_env.TASKS), default=None,
                   help="airpods task difficulty (default: the preset's; airpods preset: easy, paper preset: standard)")
    p.add_argument("--obs", choices=("state", "relative"), default=None,
                   help="airpods observation: state (48-D, default) or relative (the state and 49 object-relative "
                        "features, airpods_env.relative_features)")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--no-plots", action="store_true",
                   help="skip the run's figures and GIF (the tables, metrics and policies are written as always)")
    p.add_argument("--eval-only", metavar="POLICY", default=None,
                   help="evaluate a saved run folder's policy_<phase>.pt without training")
    p.add_argument("--disturbance", choices=airpods_env.DISTURBANCES, default=None,
                   help="with --eval-only on airpods: one disturbance family")
    p.add_argument("--summarize", metavar="DIR", nargs="+", default=None,
                   help="mean ± std table of finished runs DIR/s<seed>/ (e.g. seeds run in parallel with --run-dir); "
                        "or one RUN[,RUN ...] per seed, each seed's run folders merged (one method per folder), "
                        "the table written to --run-dir (default runs/summary)")
    p.add_argument("--disturbance-table", metavar="RUN", default=None,
                   help="Table q2_disturbance (all families) for every policy a finished airpods run folder saved: "
                        "BC, FlowDPG offline and +online")
    for name in ("n_off", "n_on", "n_sync", "n_warmup", "n_demos", "eval_episodes", "batch_size", "ode_steps",
                 "horizon", "execute", "log_every", "ckpt_every", "diag_every", "rollout_every", "rollout_episodes",
                 "sarm_steps", "disturbance_trials", "dit_dim", "dit_depth", "dit_heads",
                 "critic_hidden", "critic_warmup_on", "rollout_workers", "max_steps", "demo_disturbed"):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=None)
    for name, (rule, _) in FLOAT_FLAGS.items():
        p.add_argument("--" + name.replace("_", "-"), type=float, default=None, help="finite" + (f", {rule}" if rule else ""))
    p.add_argument("--freeze-state-embed-online", action="store_true",
                   help="online phase: keep the DiT's state MLP (s_embed) fixed, as Algorithm 1 keeps the backbone")
    p.add_argument("--critic-layer-norm", action=argparse.BooleanOptionalAction, default=None,
                   help="a LayerNorm in each hidden layer of V and the twin critics (not in the paper; issue 9)")
    p.add_argument("--no-cons", action="store_true", help="ablation: drop Eq. (cons)")
    p.add_argument("--no-adaptive", action="store_true", help="ablation: raw alpha*g instead of Eq. (adaptive)")
    p.add_argument("--no-progress", action="store_true", help="reward ablation: drop the progress term of Eq. (chunkreward)")
    p.add_argument("--no-stage", action="store_true", help="reward ablation: drop the stage term of Eq. (chunkreward)")
    p.add_argument("--no-terminal", action="store_true", help="reward ablation: drop the terminal term of Eq. (chunkreward)")
    p.add_argument("--oracle-reward", action="store_true", help="use the env's privileged stage/progress, not SARM")
    p.add_argument("--lr-schedule", choices=("constant", "cosine"), default=None,
                   help="cosine: actor and critic learning rates decayed to 0 over each phase (default: constant)")
    p.add_argument("--x0-zero", action=argparse.BooleanOptionalAction, default=None,
                   help="deployment: start the ODE solve at x0 = 0 instead of a draw from N(0, I) (default on for "
                        "airpods, off for the toy); online data collection draws x0 unless --no-explore-x0")
    p.add_argument("--explore-x0", action=argparse.BooleanOptionalAction, default=None,
                   help="online data collection draws x0 ~ N(0, I) (default); --no-explore-x0 collects with the "
                        "deployment's rule (x0 = 0 under --x0-zero), so the executed chunks are the policy's own")
    p.add_argument("--async-rollouts", action=argparse.BooleanOptionalAction, default=None,
                   help="online rollouts in a separate worker process (default on for airpods, off for the toy; "
                        "async runs are not reproducible bit for bit). The worker ends with the learner: on Ctrl-C "
                        "both stop (the last checkpoint is kept); if the learner is killed (even SIGKILL), the worker "
                        "notices within a second and exits")
    a = p.parse_args(argv)
    cfg = Config(env=a.env, method=a.method, seed=a.seed, device=a.device, run_dir=a.run_dir, data_dir=a.data_dir,
                 resume=a.resume, plots=not a.no_plots, use_cons=not a.no_cons, adaptive=not a.no_adaptive,
                 oracle_reward=a.oracle_reward, use_progress=not a.no_progress, use_stage=not a.no_stage,
                 use_terminal=not a.no_terminal, freeze_state_embed_online=a.freeze_state_embed_online)
    cfg = dataclasses.replace(cfg, **PRESETS[a.preset or a.env])
    overrides = {k: v for k, v in vars(a).items() if k in Config.__dataclass_fields__ and v is not None
                 and k not in ("env", "method", "seed", "device", "run_dir", "data_dir", "resume", "oracle_reward")}
    may_be_zero = ("n_on", "n_warmup", "execute", "disturbance_trials", "critic_warmup_on", "max_steps", "demo_disturbed")
    for k, v in overrides.items():
        flag = "--" + k.replace("_", "-")
        if type(v) is int and v < (0 if k in may_be_zero else 1):
            p.error(f"{flag} must be {'>= 0' if k in may_be_zero else 'positive'}, got {v}")
        if k in FLOAT_FLAGS and not (math.isfinite(v) and FLOAT_FLAGS[k][1](v)):
            rule = FLOAT_FLAGS[k][0]
            p.error(f"{flag} must be finite" + (f", {rule}" if rule else "") + f"; got {v}")
    cfg = dataclasses.replace(cfg, **overrides)
    try:
        method_list(cfg.method)
    except ValueError as e:
        p.error(str(e))
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        p.error(f"--device {cfg.device} requested but CUDA is not available here")
    if cfg.horizon <= 0 or cfg.batch_size < 2 or cfg.dit_dim % cfg.dit_heads:
        p.error("horizon must be positive, batch size >= 2, and dit_dim divisible by dit_heads")
    if cfg.env == "toy" and cfg.obs != "state":
        p.error("--obs is for --env airpods (the toy has one observation)")
    if cfg.env == "toy" and cfg.max_steps:
        p.error("--max-steps is for --env airpods (the toy's observation holds t / max_steps, so its limit is fixed)")
    if cfg.env == "toy" and cfg.demo_noise != 1.0:
        p.error("--demo-noise is for --env airpods (the toy's demonstrator has one noise level)")
    if cfg.env == "toy" and cfg.demo_disturbed:
        p.error("--demo-disturbed is for --env airpods (the toy has no disturbances)")
    if cfg.execute > cfg.horizon:
        p.error(f"--execute {cfg.execute} is longer than the chunk (horizon {cfg.horizon})")
    if a.disturbance and not a.eval_only:
        p.error("--disturbance is an evaluation option: use it with --eval-only POLICY")
    return cfg, a
