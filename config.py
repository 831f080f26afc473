"""The configuration of a run: `Config` (defaults: the paper's Table hyperparams), the CPU presets,
the methods, and the command line generated from `Config`'s fields.

Each setting is declared once, as a field: its type, default, one-line meaning and valid range.  The
command line (`python train.py --help`) is built from those fields, every value is checked by
`Config.validate()` before any work, and a bad one is refused in one line with exit code 2.  Where a
setting belongs to one of the concept modules (flowdpg.py, iql.py, sarm.py, baselines.py), its
default is that module's and the module's config is built from a `Config` by `sub_config`.
"""
import argparse
import dataclasses
import json
import math
import os
import sys
from dataclasses import dataclass, field, fields

import torch

import baselines
from baselines import BaselineConfig
from data import ENVS, operator_mix
from flowdpg import FlowDPGConfig
from iql import IQLConfig
from sarm import RewardConfig, SARMConfig

METHODS = ("bc", "flowdpg", "bptt", "adjoint", *baselines.METHODS)
NAMES = {"bc": "BC", "flowdpg": "FlowDPG", "bptt": "BPTT-DPG", "adjoint": "Adjoint-DPG",
         "rabc": "RA-BC", "awr": "AWR", "recap": "RECAP", "dsrl": "DSRL", "pld": "PLD",
         "rlt": "RLT", "qam": "QAM"}  # table rows


def setting(default, meaning, rule=None, choices=None, flag=None, section=None):
    """A Config field: its default, its one-line meaning (the flag's --help), its valid range and
    choices. rule: "> 0", ">= 0", ">= 1" or an interval "(0, 1]"; choices: the allowed values; flag:
    the flag's name where it is not the field's (booleans get --flag and --no-flag); section: a
    --help heading that starts here."""
    return field(default=default, metadata={"help": meaning, "rule": rule, "choices": choices,
                                            "flag": flag, "section": section})


# The run's random streams: seed of stream = a * seed + b.  Each is apart from the others (and from
# evaluation's episodes, rollouts.evaluate), and every method draws the same ones, so methods
# compare paired: FlowDPG with lambda_max = 0 is BC, step for step.
SEED_STREAMS = {
    "batches_offline": (7919, 10),  # offline phase's mini-batches (+ 1,000,003 per torchrun rank)
    "batches_online": (7919, 9),    # online phase's mini-batches (+ 1,000,003 per torchrun rank)
    "rollout_x0": (31, 1),          # x0 of the online phase's in-process rollouts
    "online_episodes": (10_000, 5_000_000),  # online env seeds (+ 50,000,000 per rollout worker)
    "diagnostic": (131, 0),         # toy's cosine check, online L_BC on D_on (+ step): own x0, t
}


def seed_stream(seed, name, offset=0):
    a, b = SEED_STREAMS[name]
    return a * seed + b + offset


# ============================================================================ config
@dataclass
class Config:
    """A run's settings. Defaults are the paper's Table hyperparams where they apply; PRESETS below
    hold the CPU presets, and `--preset` (default: the env's) is applied before the flags."""
    env: str = setting("toy", "environment", choices=tuple(ENVS), section="the run")
    method: str = setting("all", "all (= bc, flowdpg), one method, or a comma list of: "
                          + ", ".join(METHODS))
    seed: int = setting(0, "seed of the data, the initial weights, the mini-batches and the "
                        "evaluation")
    device: str = setting("cpu", "torch device: cpu, cuda or cuda:N")
    threads: int = setting(0, "torch CPU threads (0: torch's default)", ">= 0")
    run_dir: str = setting("", "run folder (default runs/<env>-<method>-s<seed>)")
    data_dir: str = setting("data", "where AirPods dataset files are read from, or generated into")
    resume: bool = setting(False, "continue the run in --run-dir from its last checkpoint")
    plots: bool = setting(True, "write the run's figures and GIF (tables, metrics and policies are "
                          "written always)")
    task: str = setting("standard", "AirPods task difficulty: easy or standard (airpods_env.TASKS)",
                        section="environment and data")
    obs: str = setting("state", "AirPods observation: state (48-D) or relative (+ object-relative "
                       "features)", choices=("state", "relative"))
    obs_clip: float = setting(0.0, "clip the observation z-scores to [-obs_clip, obs_clip] "
                              "(0: off)", ">= 0")
    std_floor: float = setting(1e-2, "the floor of the observation stds the z-scores divide by (a "
                               "dimension the demonstrations barely move)", "> 0")
    demo_noise: float = setting(1.0, "AirPods: the scripted demonstrator's noise stds times this",
                                "> 0")
    demo_disturbed: int = setting(0, "AirPods: this many more demonstrations, each under one "
                                  "disturbance, recovered", ">= 0")
    demonstrators: str = setting("expert", "AirPods: expert (one proficient demonstrator) or mixed "
                                 "(operators better, okay, worse: airpods_scripted.OPERATORS)",
                                 choices=("expert", "mixed"))
    operator_mix: str = setting("1,1,1", "AirPods, --demonstrators mixed: the weights of the "
                                "better, okay and worse operators, comma-separated")
    max_steps: int = setting(0, "AirPods: time limit of evaluation and online episodes "
                             "(0: the env's 600 steps)", ">= 0")
    n_demos: int = setting(200, "demonstrations in D_off", ">= 1")
    horizon: int = setting(30, "H, the action chunk's length", ">= 1",
                           section="flow policy (dit.py)")
    ode_steps: int = setting(12, "T, Euler steps of the ODE solve", ">= 1")
    execute: int = setting(0, "actions of each chunk executed before re-planning (0: all H)",
                           ">= 0")
    x0_zero: bool = setting(False, "deployment starts the ODE solve at x0 = 0 "
                            "(the mode of N(0, I)), not a draw")
    online_execute: int = setting(-1, "actions of each chunk executed in online data collection "
                                  "(-1: --execute's; 0: the whole chunk, and D_on keeps only the "
                                  "executed chunks, one flow sample each, as Q-chunking "
                                  "does)", ">= -1")
    explore_x0: bool = setting(True, "online data collection draws x0 ~ N(0, sigma^2 I) "
                               "(--explore-sigma); off: the deployment's own rule")
    online_stop_z: float = setting(0.0, "online data collection: an episode is stopped as a "
                                   "failure (terminal, r_fail) at its first observation with a "
                                   "z-score beyond this, as an operator stops a robot that leaves "
                                   "the demonstrated workspace (0: off; not in the paper)", ">= 0")
    explore_sigma: float = setting(1.0, "with --explore-x0: sigma of the online collection's x0 "
                                   "(0: x0 = 0)", ">= 0")
    dit_dim: int = setting(1024, "DiT width", ">= 1")
    dit_depth: int = setting(14, "DiT blocks", ">= 1")
    dit_heads: int = setting(16, "DiT attention heads", ">= 1")
    alpha: float = setting(FlowDPGConfig.alpha, "alpha, the guidance scale of Eq. (adaptive)",
                           ">= 0", section="FlowDPG (flowdpg.py)")
    eps: float = setting(FlowDPGConfig.eps, "epsilon, the stabiliser of Eq. (adaptive)", "> 0")
    lambda_max: float = setting(FlowDPGConfig.lambda_max, "lambda_max, the distillation weight "
                                "after warm-up", "[0, 1]")
    n_warmup: int = setting(FlowDPGConfig.n_warmup, "N_warmup, steps of the linear lambda warm-up",
                            ">= 0")
    mu_cons: float = setting(FlowDPGConfig.mu_cons, "mu_cons, the weight of Eq. (cons)", ">= 0")
    use_cons: bool = setting(FlowDPGConfig.use_cons, "ablation: keep Eq. (cons)", flag="cons")
    adaptive: bool = setting(FlowDPGConfig.adaptive, "ablation: Eq. (adaptive); off: the raw "
                             "shift alpha g")
    dsrl_noise_scale: float = setting(BaselineConfig.dsrl_noise_scale,
                                      "DSRL: bound of the noise actor, pi_w(s) = scale "
                                      "tanh(MLP(s))", "> 0",
                                      section="the baselines' own settings (baselines.py)")
    pld_scale: float = setting(BaselineConfig.pld_scale, "PLD: residual bound xi, a = clip(a_base "
                               "+ xi tanh(d))", "> 0")
    rlt_beta: float = setting(BaselineConfig.rlt_beta, "RLT: anchor weight beta of -Q + beta "
                              "||a - a_ref||^2", ">= 0")
    tau: float = setting(IQLConfig.tau, "tau, the expectile of Eq. (vloss)", "(0, 1)",
                         section="IQL (iql.py)")
    gamma: float = setting(IQLConfig.gamma, "gamma, the discount per env step (a chunk bootstraps "
                           "with gamma^H)", "(0, 1]")
    rho: float = setting(IQLConfig.rho, "rho, the EMA rate of the target critics", "(0, 1]")
    critic_hidden: int = setting(IQLConfig.hidden, "width of V and the twin critics", ">= 1")
    critic_layers: int = setting(IQLConfig.layers, "hidden layers of V and the twin critics",
                                 ">= 1")
    critic_layer_norm: bool = setting(IQLConfig.layer_norm, "a LayerNorm in each hidden layer of V "
                                      "and the critics (not in the paper)")
    critic_ensemble: int = setting(IQLConfig.n_critics, "critics in the ensemble (2: the paper's "
                                   "twin critics; more: min over a random pair, as REDQ and WSRL; "
                                   "not in the paper)", ">= 2")
    critic_dropout: float = setting(IQLConfig.dropout, "Dropout in the critics' hidden layers, in "
                                    "their own losses only (not in the paper)", "[0, 1)")
    critic_action_noise: float = setting(IQLConfig.action_noise, "std of the noise added to the "
                                         "chunk at which Eq. (qloss) regresses Q (normalised "
                                         "units; not in the paper)", ">= 0")
    beta_stage: float = setting(RewardConfig.beta_stage, "beta_stage, the stage term's weight in "
                                "Eq. (chunkreward)", ">= 0", section="reward (sarm.py)")
    r_success: float = setting(RewardConfig.r_success, "r_term on success, Eq. (chunkreward)")
    r_fail: float = setting(RewardConfig.r_fail, "r_term on failure, Eq. (chunkreward)")
    use_progress: bool = setting(RewardConfig.use_progress, "reward ablation: the progress term",
                                 flag="progress")
    use_stage: bool = setting(RewardConfig.use_stage, "reward ablation: the stage term",
                              flag="stage")
    use_terminal: bool = setting(RewardConfig.use_terminal, "reward ablation: the terminal term",
                                 flag="terminal")
    oracle_reward: bool = setting(False, "reward from the env's privileged stage and progress, not "
                                  "SARM")
    oracle_reward_on: bool = setting(False, "online phase: D_on's rewards from the env's "
                                     "privileged stage and progress, D_off's from SARM as "
                                     "trained (a diagnostic of SARM's labels on the policy's own "
                                     "states; not in the paper)")
    sarm_steps: int = setting(SARMConfig.steps, "SARM's training steps", ">= 1")
    sarm_disturbed: int = setting(0, "AirPods: SARM's annotated set also takes this many more "
                                  "demonstrations under a disturbance each, recovered: states "
                                  "that D_off's demonstrations do not show (they stay out of "
                                  "D_off; not in the paper)", ">= 0")
    lr_actor: float = setting(1e-4, "actor learning rate", "> 0", section="optimisation")
    lr_critic: float = setting(1e-4, "critics' learning rate", "> 0")
    weight_decay: float = setting(1e-4, "AdamW weight decay", ">= 0")
    grad_clip: float = setting(1.0, "max global gradient norm, actor and critics alike", "> 0")
    batch_size: int = setting(256, "mini-batch size (under torchrun: the global batch)", ">= 2")
    lr_schedule: str = setting("constant", "constant, or cosine: both learning rates decayed to 0 "
                               "over each phase", choices=("constant", "cosine"))
    ema_decay: float = setting(0.0, "EMA of the actor's weights (0: off); the EMA copy is "
                               "evaluated and deployed", "[0, 1)")
    online_lr_scale: float = setting(1.0, "online phase: both learning rates times this", "> 0")
    online_alpha_scale: float = setting(
        1.0, "online phase: alpha times this (0: no critic shift online, so the actor imitates its "
        "L_BC rows alone; with --online-bc-rows d_off+success, success-filtered BC, a critic-free "
        "reference; not in the paper)", ">= 0")
    online_ratio: float = setting(0.5, "online phase: share of each mini-batch drawn from D_on "
                                  "(the paper's 1:1)", "[0, 1]")
    online_bc_rows: str = setting(
        "all", "online phase: the rows of each batch that the actor's L_BC and L_cons average "
        "over: all (Algorithm 1's 1:1 batch), d_off (the demonstrations'), or d_off+success (and "
        "the rows of successful online episodes); L_distill and the critics use every row (not in "
        "the paper)", choices=("all", "d_off", "d_off+success"))
    online_x1: str = setting(
        "data", "online phase, with --online-bc-rows d_off or d_off+success: the x1 of L_distill "
        "on the other rows of D_on: data (the stored chunk, so L_distill also pulls toward it) or "
        "policy (the policy's own chunk at that state, its deployed weights and x0 rule: the "
        "critic's shift starts from what the policy does; not in the paper)",
        choices=("data", "policy"))
    critic_warmup_on: int = setting(0, "online phase: the first steps update the critics only",
                                    ">= 0")
    critic_steps_on: int = setting(1, "online phase: critic updates per learner step; the extra "
                                   "ones on fresh batches, without the actor (a higher update-to-"
                                   "data ratio for the critics, as in RLPD and WSRL; not in the "
                                   "paper)", ">= 1")
    freeze_state_embed_online: bool = setting(False, "online phase: keep the DiT's state MLP fixed "
                                              "(Algorithm 1's frozen backbone)")
    n_off: int = setting(10_000, "N_off, offline steps", ">= 1", section="Algorithm 1")
    n_on: int = setting(6_000, "N_on, online steps (0: no online phase)", ">= 0")
    online_episodes: int = setting(0, "online phase: an episode budget in place of N_on; the phase "
                                   "ends when D_on holds this many episodes and each has had its "
                                   "updates (0: N_on steps)", ">= 0")
    updates_per_chunk: float = setting(0.25, "with --online-episodes: learner updates per executed "
                                       "chunk collected (the phase's update-to-data ratio)", "> 0")
    n_sync: int = setting(2_000, "N_sync, steps between syncs of the deployed policy", ">= 1")
    rollout_every: int = setting(100, "online: learner steps between rollout batches", ">= 1")
    rollout_episodes: int = setting(8, "online: episodes per rollout batch", ">= 1")
    async_rollouts: bool = setting(False, "online rollouts in a worker process beside the learner "
                                   "(not reproducible bit for bit; the worker ends with the "
                                   "learner)")
    rollout_workers: int = setting(1, "with --async-rollouts: worker processes, each its own seed "
                                   "stream", ">= 1")
    eval_episodes: int = setting(50, "evaluation episodes per policy", ">= 1")
    eval_every: int = setting(0, "online phase: the learning curve, an evaluation of the policy "
                              "each time D_on has this many more episodes, and at the phase's "
                              "start and end (0: off)", ">= 0")
    curve_episodes: int = setting(20, "episodes of each learning-curve evaluation (seeds apart "
                                  "from the final evaluation's)", ">= 1")
    disturbance_trials: int = setting(50, "AirPods: Table q2_disturbance's trials per family "
                                      "(0: skip)", ">= 0")
    log_every: int = setting(50, "steps between metric lines", ">= 1", section="logging")
    diag_every: int = setting(100, "toy: steps between cos(FlowDPG update, BPTT-DPG gradient) "
                              "checks", ">= 1")
    ckpt_every: int = setting(500, "steps between checkpoints", ">= 1")

    def validate(self):
        """Every field in its range, then the rules that tie fields together.  Raises ValueError
        naming the flag; nothing has been written when it does."""
        for f in fields(self):
            v, meta, name = getattr(self, f.name), f.metadata, flag_of(f)
            if meta["choices"] and v not in meta["choices"]:
                raise ValueError(f"{name} must be one of {', '.join(meta['choices'])}; got {v!r}")
            if f.type is float and not (math.isfinite(v) and in_range(meta["rule"], v)):
                raise ValueError(f"{name} must be finite"
                                 + (f", {rule_text(meta['rule'], f.name)}" if meta["rule"] else "")
                                 + f"; got {v}")
            if f.type is int and not in_range(meta["rule"], v):
                raise ValueError(f"{name} must be "
                                 f"{'positive' if meta['rule'] == '>= 1' else meta['rule']}"
                                 f", got {v}")
        method_list(self.method)
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"--device {self.device} requested but CUDA is not available here")
        if self.dit_dim % self.dit_heads:
            raise ValueError(f"--dit-dim {self.dit_dim} must be divisible by --dit-heads "
                             f"{self.dit_heads}")
        operator_mix(self)
        if self.online_episodes and self.lr_schedule != "constant":
            raise ValueError("--online-episodes needs --lr-schedule constant: the phase's length "
                             "in steps is known only when D_on is full, so a cosine over it cannot "
                             "be laid out in advance")
        if self.online_x1 == "policy" and self.online_bc_rows == "all":
            raise ValueError("--online-x1 policy needs --online-bc-rows d_off or d_off+success: "
                             "with all, L_BC would imitate the policy's own chunks")
        if self.online_execute > self.horizon:
            raise ValueError(f"--online-execute {self.online_execute} is longer than the chunk "
                             f"(horizon {self.horizon})")
        if self.execute > self.horizon:
            raise ValueError(f"--execute {self.execute} is longer than the chunk (horizon "
                             f"{self.horizon})")
        if self.env == "airpods":
            import airpods_env  # MuJoCo: only the AirPods task needs it
            if self.task not in airpods_env.TASKS:
                raise ValueError(f"--task must be one of {', '.join(airpods_env.TASKS)}; got "
                                 f"{self.task!r}")
            return self
        for flag, value, default in (
                ("--task", self.task, "standard"), ("--obs", self.obs, "state"),
                ("--max-steps", self.max_steps, 0), ("--demo-noise", self.demo_noise, 1.0),
                ("--demo-disturbed", self.demo_disturbed, 0),
                ("--sarm-disturbed", self.sarm_disturbed, 0),
                ("--demonstrators", self.demonstrators, "expert")):
            if value != default:
                raise ValueError(f"{flag} is for --env airpods (the toy has one difficulty, one "
                                 f"observation, a time limit that its observation holds, one "
                                 f"demonstrator and no disturbances)")
        return self


PRESETS = {
    "paper": {},
    # the 2D toy on a CPU: a tiny DiT, short chunks, fewer steps, one thread (the models are too
    # small to gain from more); learning rates, warm-up and batch scaled to the shorter run; alpha:
    # docs/experiments.md
    "toy": dict(threads=1, horizon=8, ode_steps=8, dit_dim=64, dit_depth=2, dit_heads=4,
                critic_hidden=256, batch_size=128, alpha=0.25, lr_actor=1e-3, lr_critic=1e-3,
                n_warmup=300, n_off=1500, n_on=1000, n_sync=500, rollout_every=50,
                rollout_episodes=8, sarm_steps=1500),
    # AirPods on a CPU, easy task: the toy's networks, 1 s chunks of which half is executed, EMA,
    # x0 = 0 at deployment, alpha and lambda_max that let BC and FlowDPG learn it; 36,000 offline
    # steps (both methods still climb from 24,000 to 36,000); online, 200 episodes at half an
    # update per chunk collected, in process so that a seed reproduces, L_BC and L_cons on D_off's
    # rows and collection from x0 ~ N(0, 0.3^2 I), the online screen's best rule (Algorithm 1's is
    # --online-bc-rows all --explore-sigma 1): docs/experiments.md
    "airpods": dict(threads=1, horizon=10, execute=5, ode_steps=8, dit_dim=64, dit_depth=2,
                    dit_heads=4, critic_hidden=256, batch_size=128, lr_actor=1e-3, lr_critic=1e-3,
                    n_warmup=300, n_off=36_000, online_episodes=200, updates_per_chunk=0.5,
                    online_bc_rows="d_off", explore_sigma=0.3, n_sync=500, rollout_every=100,
                    rollout_episodes=4, n_demos=100, eval_episodes=100, eval_every=50,
                    curve_episodes=20, sarm_steps=1500, task="easy", ema_decay=0.999, x0_zero=True,
                    alpha=0.01, lambda_max=0.2),
}
# the comparison tables on the toy (tables.py): the toy's with T = 4, batch 64 and about half the
# steps, so that the three tables over several seeds fit a two-core CPU (the cost:
# tools/bench_tables.py, docs/experiments.md)
PRESETS["toy-table"] = dict(PRESETS["toy"], ode_steps=4, batch_size=64, n_off=800, n_on=400,
                            n_warmup=200, n_sync=200, rollout_every=25)


def sub_config(cls, cfg, **names):
    """A concept module's config (FlowDPGConfig, IQLConfig, ...) from a run's config: each field of
    cls takes cfg's field of the same name, or of the name given in names; a field cfg lacks (a
    saved run older than it) keeps cls's default."""
    return cls(**{f.name: getattr(cfg, names.get(f.name, f.name)) for f in fields(cls)
                  if hasattr(cfg, names.get(f.name, f.name))})


def iql_cfg(cfg):
    """The value head's settings (iql.py) of a run's config."""
    return sub_config(IQLConfig, cfg, hidden="critic_hidden", layers="critic_layers",
                      layer_norm="critic_layer_norm", dropout="critic_dropout",
                      n_critics="critic_ensemble")


def flowdpg_cfg(cfg):
    """Eqs. (project)-(cons)'s settings (flowdpg.py) of a run's config."""
    return sub_config(FlowDPGConfig, cfg)


def sarm_rcfg(cfg):
    """Eq. (chunkreward)'s settings (sarm.py) of a run's config."""
    return sub_config(RewardConfig, cfg)


def baseline_cfg(cfg):
    """The baselines' settings of a run; their L_BC carries Eq. (cons) exactly when BC's does."""
    return BaselineConfig(mu_cons=cfg.mu_cons if cfg.use_cons else 0.0,
                          dsrl_noise_scale=cfg.dsrl_noise_scale, pld_scale=cfg.pld_scale,
                          rlt_beta=cfg.rlt_beta)


# the value head's settings: critic_refit trains a fresh critic of other settings, screened by
# tools.airpods_critic_check --refit or started online by tools.branch_online --refit-critic
CRITIC_FIELDS = ("tau", "gamma", "rho", "critic_hidden", "critic_layers", "critic_layer_norm",
                 "critic_dropout", "critic_action_noise", "critic_ensemble", "lr_critic",
                 "weight_decay")


def method_list(method):
    """--method: all (= bc, flowdpg), one of METHODS, or a comma list of them."""
    methods = ["bc", "flowdpg"] if method == "all" else method.split(",")
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"unknown method {bad[0]!r}: choose from {', '.join(METHODS)}, a comma "
                         f"list, or all")
    return methods


# ============================================================================ command line
def in_range(rule, x):
    """x within rule: None (any), "> a", ">= a", or an interval such as "(0, 1]"."""
    if rule is None:
        return True
    if rule[0] in "[(":
        lo, hi = (float(b) for b in rule[1:-1].split(","))
        return (lo <= x if rule[0] == "[" else lo < x) and (x <= hi if rule[-1] == "]" else x < hi)
    op, bound = rule.split()
    return x >= float(bound) if op == ">=" else x > float(bound)


def rule_text(rule, name):
    """The rule as the error messages and --help say it: "0 < tau < 1", "alpha >= 0"."""
    if rule[0] in "[(":
        lo, hi = (b.strip() for b in rule[1:-1].split(","))
        return (f"{lo} {'<=' if rule[0] == '[' else '<'} {name} "
                f"{'<=' if rule[-1] == ']' else '<'} {hi}")
    return f"{name} {rule}"


def flag_of(f):
    return "--" + (f.metadata["flag"] or f.name).replace("_", "-")


def add_config_flags(p):
    """One flag per Config field, from its type and metadata; unset flags stay None (the preset's
    value)."""
    group = p
    for f in fields(Config):
        meta = f.metadata
        if meta["section"]:
            group = p.add_argument_group(meta["section"])
        rule = (f" [{rule_text(meta['rule'], f.name)}]" if meta["rule"] and f.type is not bool
                else "")
        text = f"{meta['help']}{rule}" + (f" (default {f.default})" if f.default != "" else "")
        if f.type is bool:
            group.add_argument(flag_of(f), dest=f.name, action=argparse.BooleanOptionalAction,
                               default=None, help=text)
        else:
            group.add_argument(flag_of(f), dest=f.name, type=f.type, choices=meta["choices"],
                               default=None, help=text,
                               metavar=f.name.upper() if not meta["choices"] else None)


def one_line_parser(prog, description, usage=None):
    """An ArgumentParser whose errors are one line on stderr and exit code 2: no usage dump, no
    traceback."""
    p = argparse.ArgumentParser(prog=prog, description=description, usage=usage)

    def one_line_error(msg):
        print(f"{prog}: error: {msg} (see python {prog} --help)", file=sys.stderr)
        sys.exit(2)
    p.error = one_line_error
    return p


def config_from(args):
    """The Config of parsed flags: defaults, then the preset (--preset, or the env's), then the set
    flags."""
    env = args.env or Config.env
    cfg = dataclasses.replace(Config(env=env), **PRESETS[args.preset or env])
    return dataclasses.replace(cfg, **{f.name: getattr(args, f.name) for f in fields(Config)
                                       if getattr(args, f.name) is not None})


# What --resume may change: what the finished phases did not read (where and how the run runs, what
# is evaluated, plotted and logged, the online budget).  Every other setting is the saved run's.
RESUME_MAY_CHANGE = ("resume", "run_dir", "data_dir", "device", "threads", "plots", "eval_episodes",
                     "disturbance_trials", "n_on", "online_episodes", "log_every", "ckpt_every",
                     "diag_every", "eval_every", "curve_episodes")


def default_run_dir(cfg):
    return cfg.run_dir or os.path.join("runs", f"{cfg.env}-{cfg.method}-s{cfg.seed}")


def explicit_settings(args):
    """{field: value} of the Config flags typed on the command line (the others are None: preset or
    default)."""
    return {f.name: getattr(args, f.name) for f in fields(Config)
            if getattr(args, f.name) is not None}


def resumed_config(run, explicit):
    """--resume: the Config saved in run/config.json, with the typed flags `explicit` applied where
    they may change (RESUME_MAY_CHANGE).  A flag that changes another setting is refused, naming it;
    a folder without a saved run is refused.  A field newer than the saved run takes its default."""
    path = os.path.join(run, "config.json")
    if not os.path.isfile(path):
        raise ValueError(f"--resume: {run} holds no run to continue (no config.json); leave out "
                         f"--resume to start one there")
    try:
        saved = json.load(open(path))
        cfg = Config(**{f.name: saved[f.name] for f in fields(Config) if f.name in saved})
    except (OSError, ValueError, TypeError) as e:
        raise ValueError(f"--resume: {path} is not a readable run config "
                         f"({type(e).__name__})") from None
    changed = {k: v for k, v in explicit.items() if getattr(cfg, k) != v}
    for name, value in changed.items():
        if name not in RESUME_MAY_CHANGE:
            raise ValueError(f"--resume: {flag_of(Config.__dataclass_fields__[name])} {value} "
                             f"differs from the run's {getattr(cfg, name)} ({path}); on resume "
                             f"only " + ", ".join(flag_of(Config.__dataclass_fields__[k])
                                                  for k in RESUME_MAY_CHANGE[1:]) + " may change")
    return dataclasses.replace(cfg, **{**changed, "resume": True, "run_dir": run}).validate()


def print_config(cfg):
    """--print-config: every resolved setting, one `--flag value` a line, in --help's order."""
    for f in fields(Config):
        print(f"{flag_of(f)} {getattr(cfg, f.name)}")


def parse_args(argv=None, saved_resume=True):
    """train.py's command line -> (Config, the parsed namespace: .seeds, .preset, .print_config).
    With --resume (and no --seeds) the Config is the run folder's saved one (resumed_config);
    saved_resume=False keeps the typed one (tables.py, whose --resume covers many run folders, each
    checked against its config.json)."""
    p = one_line_parser("train.py", "FlowDPG offline-to-online training (Algorithm alg:main). The "
                        "defaults shown are the paper's (Config); --env applies its CPU preset "
                        "over them, and every flag given applies over that. --print-config shows "
                        "what a command will run. --resume continues a run folder with its saved "
                        "settings.",
                        usage="python train.py [--env {toy,airpods}] [--method M] "
                              "[--seeds S [S ...]] [--preset P] [--print-config] [FLAG ...]")
    p.add_argument("--preset", choices=sorted(PRESETS), default=None,
                   help="the CPU preset (default: the env's)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="several seeds, one after "
                   "the other, and their mean +- std")
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved settings and exit")
    add_config_flags(p)
    args = p.parse_args(argv)
    try:
        cfg = config_from(args).validate()
        if cfg.resume and saved_resume and not args.seeds:
            cfg = resumed_config(default_run_dir(cfg), explicit_settings(args))
        return cfg, args
    except ValueError as e:
        p.error(str(e))
