"""L_FlowDPG + mu_cons L_cons computed by hand, term by term, against flowdpg.flowdpg_loss.

The velocity field is a free table v_theta = P (one (H, A) chunk per sample, whatever x_t, t, s),
and the critic is Q(s, a) = -||a - c||^2, whose gradient -2 (a - c) is known at every a.  With x0
and t fixed, every quantity of Eqs. (project), (qgrad), (adaptive), (target), (flowdpgloss) and
(cons) is written out below with numpy in float64, without the library's helpers, and the loss, its
terms and its gradient in P must match.

test_each_planted_change_is_caught edits flowdpg.py's source one change at a time (a term dropped,
an anchor moved, a norm or a stop-gradient changed, the online BC rows' mask ignored), loads the
edited module and checks that the hand computation refuses it.
"""
import importlib.util
import pathlib

import numpy as np
import pytest
import torch
import torch.nn as nn

import flowdpg
from flowdpg import FlowDPGConfig

B, H, A, S = 5, 3, 2, 4
ROOT = pathlib.Path(__file__).resolve().parents[1]


class TableField(nn.Module):
    """v_theta(x_t, t, s) = P: each sample's velocity is a free parameter."""

    def __init__(self, P):
        super().__init__()
        self.P = nn.Parameter(torch.as_tensor(P).clone())

    def forward(self, x_t, t, s):
        return self.P * 1.0


def draws(seed=0):
    rng = np.random.default_rng(seed)
    return {"x0": rng.normal(size=(B, H, A)), "x1": rng.normal(size=(B, H, A)),
            "P": rng.normal(size=(B, H, A)), "c": rng.normal(size=(B, H, A)),
            "s": rng.normal(size=(B, S)), "t": np.array([0.05, 0.3, 0.5, 0.8, 0.95])}


def by_hand(d, lam, cfg, mask=None):
    """Every term of the actor loss in numpy, and dL/dP (u*_t and a_hat carry no gradient in the
    targets).
    mask (B,) bools: L_BC and L_cons over those rows only (--online-bc-rows), L_distill over all."""
    x0, x1, P, c, t = d["x0"], d["x1"], d["P"], d["c"], d["t"][:, None, None]
    m = np.ones(B) if mask is None else np.asarray(mask, float)
    norm = lambda x: np.sqrt((x ** 2).sum(axis=(1, 2)))[:, None, None]
    x_t, u_t = (1 - t) * x0 + t * x1, x1 - x0
    a_hat = x_t + (1 - t) * P                                      # Eq. (project)
    g = -2.0 * (a_hat - c)                                         # Eq. (qgrad) of Q = -||a - c||^2
    # Eq. (adaptive)
    delta = cfg.alpha * norm(u_t) / (norm(g) + cfg.eps) * g if cfg.adaptive else cfg.alpha * g
    u_star = (a_hat + delta) - x0                                  # Eq. (target)
    sq = lambda x, w=np.ones(B): ((x ** 2).sum(axis=(1, 2)) * w).sum() / w.sum()
    # Eq. (cons): a_hat - x1
    terms = {"distill": sq(P - u_star), "bc": sq(P - u_t, m), "cons": sq(a_hat - x1, m)}
    mu = cfg.mu_cons if cfg.use_cons else 0.0
    # Eq. (flowdpgloss) + cons
    loss = lam * terms["distill"] + (1 - lam) * terms["bc"] + mu * terms["cons"]
    w = (m / m.sum())[:, None, None]
    grad = 2 * lam * (P - u_star) / B + w * (2 * (1 - lam) * (P - u_t)
                                             + mu * 2 * (a_hat - x1) * (1 - t))
    return loss, terms, grad


def library(module, d, lam, cfg, mask=None):
    f = lambda k: torch.tensor(d[k], dtype=torch.float64)
    v, c = TableField(f("P")), f("c")
    q_fn = lambda s, a: -(a - c).pow(2).flatten(1).sum(-1)
    kw = {} if mask is None else {"bc_mask": torch.tensor(mask)}
    loss, metrics = module.flowdpg_loss(v, q_fn, f("s"), f("x1"), lam, cfg, x0=f("x0"), t=f("t"),
                                        **kw)
    (grad,) = torch.autograd.grad(loss, [v.P])
    return loss.item(), metrics, grad.numpy()


def check(module, lam, cfg, seed=0, mask=None):
    """Raises AssertionError where the library's loss, terms or gradient differ from the hand
    computation."""
    d = draws(seed)
    loss, terms, grad = by_hand(d, lam, cfg, mask)
    got_loss, metrics, got_grad = library(module, d, lam, cfg, mask)
    np.testing.assert_allclose(got_loss, loss, rtol=1e-10)
    np.testing.assert_allclose(metrics["actor/bc"], terms["bc"], rtol=1e-10)
    np.testing.assert_allclose(metrics["actor/cons"], terms["cons"], rtol=1e-10)
    if lam > 0:
        np.testing.assert_allclose(metrics["actor/distill"], terms["distill"], rtol=1e-10)
    np.testing.assert_allclose(got_grad, grad, rtol=1e-9, atol=1e-12)


CONFIGS = {"paper": FlowDPGConfig(), "alpha 0.3, mu 0.7": FlowDPGConfig(alpha=0.3, mu_cons=0.7),
           "raw shift": FlowDPGConfig(adaptive=False), "no cons": FlowDPGConfig(use_cons=False)}


@pytest.mark.parametrize("name", CONFIGS)
@pytest.mark.parametrize("lam", [0.0, 0.2, 0.5, 1.0])
def test_flowdpg_loss_equals_the_hand_computation(name, lam):
    check(flowdpg, lam, CONFIGS[name])


MASK = [True, True, False, True, False]     # --online-bc-rows: L_BC and L_cons on rows 0, 1, 3 only


@pytest.mark.parametrize("lam", [0.0, 0.5])
def test_flowdpg_loss_with_bc_rows_equals_the_hand_computation(lam):
    check(flowdpg, lam, FlowDPGConfig(), mask=MASK)
    masked, every_row = (by_hand(draws(), lam, FlowDPGConfig(), m)[0] for m in (MASK, None))
    assert abs(masked - every_row) > 1e-3                # the mask changes the loss


def test_the_hand_computation_is_not_trivial():
    """The terms the mutations below remove are far from zero, and the critic's shift moves the
    loss."""
    d = draws()
    loss, terms, _ = by_hand(d, 0.5, FlowDPGConfig())
    assert min(terms.values()) > 0.1
    assert abs(by_hand(d, 0.5, FlowDPGConfig(alpha=0.0))[0] - loss) > 1e-3


# One change at a time to flowdpg.py: (what it breaks, the source text, its replacement).
MUTATIONS = [
    ("drop L_BC", "loss = (1 - lam) * bc + (", "loss = 0 * bc + ("),
    ("drop L_cons", "(cfg.mu_cons * cons if cfg.use_cons else 0.0)",
     "(0.0 * cons if cfg.use_cons else 0.0)"),
    ("drop L_distill", "loss = loss + lam * distill", "loss = loss + 0 * distill"),
    ("(1 - lam) on L_distill", "loss = loss + lam * distill", "loss = loss + (1 - lam) * distill"),
    ("a* anchored at x1", "u_star = (a_hat + delta) - x0", "u_star = (x1 + delta) - x0"),
    ("a* anchored at x_t", "u_star = (a_hat + delta) - x0", "u_star = (x_t + delta) - x0"),
    ("u* from x_t, not x0", "u_star = (a_hat + delta) - x0", "u_star = (a_hat + delta) - x_t"),
    ("shift dropped from a*", "u_star = (a_hat + delta) - x0", "u_star = a_hat - x0"),
    ("projection with t", "return (x_t + (1 - per_chunk(t)) * v_t).detach()",
     "return (x_t + per_chunk(t) * v_t).detach()"),
    ("cons against x_t", "cons = rows(sq_norm(x_t + (1 - per_chunk(t)) * v_t - x1))",
     "cons = rows(sq_norm(x_t + (1 - per_chunk(t)) * v_t - x_t))"),
    ("cons without its graph", "cons = rows(sq_norm(x_t + (1 - per_chunk(t)) * v_t - x1))",
     "cons = rows(sq_norm(x_t + (1 - per_chunk(t)) * v_t.detach() - x1))"),
    ("the BC rows' mask ignored", "(x * bc_mask).sum() / bc_mask.sum().clamp_min(1)", "x.mean()"),
    ("shift without ||u_t||", "scale = alpha * sq_norm(u_t).sqrt() / (sq_norm(g).sqrt() + eps)",
     "scale = alpha / (sq_norm(g).sqrt() + eps)"),
    ("shift normalised over the batch",
     "scale = alpha * sq_norm(u_t).sqrt() / (sq_norm(g).sqrt() + eps)",
     "scale = alpha * sq_norm(u_t).sqrt() / (sq_norm(g).sqrt().mean() + eps)"),
    ("g with the wrong sign", "return g.detach()", "return -g.detach()"),
    ("u_t reversed", "return (1 - per_chunk(t)) * x0 + per_chunk(t) * x1, x1 - x0",
     "return (1 - per_chunk(t)) * x0 + per_chunk(t) * x1, x0 - x1"),
]


def mutated(old, new):
    src = (ROOT / "flowdpg.py").read_text()
    assert src.count(old) == 1, (f"the planted change {old!r} no longer matches flowdpg.py: "
                                 "update MUTATIONS")
    spec = importlib.util.spec_from_loader("flowdpg_mutant", loader=None)
    module = importlib.util.module_from_spec(spec)
    exec(compile(src.replace(old, new), "flowdpg_mutant.py", "exec"), module.__dict__)
    return module


@pytest.mark.parametrize("what,old,new", MUTATIONS, ids=[m[0] for m in MUTATIONS])
def test_each_planted_change_is_caught(what, old, new):
    module = mutated(old, new)
    caught = []
    for name, cfg in CONFIGS.items():
        for lam in (0.0, 0.2, 1.0):              # 0.5 would hide lam <-> 1 - lam
            for mask in (None, MASK):
                try:
                    check(module, lam, module.FlowDPGConfig(**vars(cfg)), mask=mask)
                except AssertionError:
                    caught.append((name, lam, mask))
    assert caught, (f"{what}: no configuration of the hand computation tells it from the "
                    "paper's loss")
