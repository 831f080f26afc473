"""Config defaults and `--preset paper` against the paper's Table hyperparams (App. hyper of
/work/shared/paper/flowdpg.tex).  The expected values are typed from the table, not read from the
code."""
import pytest
import torch

import config
from dit import DiTConfig
from iql import IQLConfig

# Table hyperparams, row by row: (Config field, value in the table)
PAPER = [
    # flow matching policy
    ("horizon", 30), ("ode_steps", 12), ("dit_depth", 14), ("dit_heads", 16), ("dit_dim", 1024),
    # value estimation
    ("tau", 0.7), ("gamma", 0.99), ("rho", 0.005), ("critic_layers", 3), ("critic_hidden", 512),
    # FlowDPG
    ("alpha", 0.5), ("eps", 1e-6), ("lambda_max", 0.5), ("n_warmup", 2000), ("mu_cons", 1.0),
    # reward, Eq. (chunkreward)
    ("beta_stage", 1.0), ("r_success", 5.0), ("r_fail", -1.0),
    # optimiser and training pipeline
    ("lr_actor", 1e-4), ("lr_critic", 1e-4), ("weight_decay", 1e-4), ("grad_clip", 1.0),
    ("batch_size", 256), ("n_off", 10_000), ("n_on", 6_000), ("online_ratio", 0.5),
    ("n_sync", 2_000),
]


def _paper_config():
    cfg, _ = config.parse_args(["--preset", "paper"])
    return cfg


@pytest.mark.parametrize("which", ["Config()", "--preset paper"])
def test_config_is_table_hyperparams(which):
    cfg = config.Config() if which == "Config()" else _paper_config()
    wrong = {k: (getattr(cfg, k), want) for k, want in PAPER
             if getattr(cfg, k) != pytest.approx(want, rel=1e-12)}
    assert not wrong, f"{which}: field (code, paper): {wrong}"
    # every FlowDPG / reward term is on (the table's method, no ablation switched off)
    assert cfg.use_cons and cfg.adaptive and cfg.use_progress and cfg.use_stage and cfg.use_terminal


def test_paper_preset_changes_nothing_but_the_cpu_presets_do():
    paper, default = _paper_config(), config.Config()
    assert paper == default
    toy, _ = config.parse_args(["--preset", "toy"])
    assert (toy.horizon, toy.dit_dim) != (30, 1024)  # the CPU presets do depart from the table


def test_module_configs_built_from_the_paper_config():
    """The concept modules' configs of the paper run carry the table's values (sub_config's name
    mapping)."""
    cfg = _paper_config()
    f = config.flowdpg_cfg(cfg)
    assert (f.alpha, f.eps, f.lambda_max, f.n_warmup, f.mu_cons) == (0.5, 1e-6, 0.5, 2000, 1.0)
    q = config.iql_cfg(cfg)
    assert (q.tau, q.gamma, q.rho, q.hidden, q.layers) == (0.7, 0.99, 0.005, 512, 3)
    r = config.sarm_rcfg(cfg)
    assert (r.beta_stage, r.r_success, r.r_fail) == (1.0, 5.0, -1.0)
    assert config.baseline_cfg(cfg).weight_decay == 1e-4
    assert IQLConfig() == IQLConfig(tau=0.7, gamma=0.99, rho=0.005, hidden=512, layers=3)
    # the table's DiT: 14 layers, 16 heads, width 1024, chunk H = 30, state embedding |s| = 1024
    d = DiTConfig()
    assert (d.depth, d.heads, d.dim, d.horizon, d.state_dim) == (14, 16, 1024, 30, 1024)


def test_the_optimiser_is_adamw_with_the_table_settings():
    """Optimizer AdamW, lr 1e-4 for actor and critic, weight decay 1e-4 (a small network: the
    table's sizes are checked above and would take seconds to build)."""
    import train
    cfg, _ = config.parse_args(["--preset", "paper", "--dit-dim", "16", "--dit-depth", "1",
                                "--dit-heads", "2", "--critic-hidden", "8", "--horizon", "4"])
    ag = train.make_agent(cfg, 5, 2, "flowdpg")
    for opt in (ag.opt_actor, ag.opt_critic):
        assert isinstance(opt, torch.optim.AdamW)
        assert ([(g["lr"], g["weight_decay"]) for g in opt.param_groups]
                == [(1e-4, 1e-4)] * len(opt.param_groups))
