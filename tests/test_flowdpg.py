"""Eqs. (project), (cons), (flowdpg_grad_recap), stop-gradients, and BPTT == adjoint (App. A)."""
import pytest
import torch
import torch.nn as nn

from dit import DiTConfig, VelocityField, euler_integrate
from flowdpg import (
    FlowDPGConfig,
    adaptive_shift,
    dpg_adjoint_grad,
    dpg_bptt_loss,
    flowdpg_loss,
    interpolate,
    lambda_schedule,
    project_clean_action,
    q_gradient,
)
from iql import IQLConfig, ValueHead

B, H, A, S = 6, 4, 3, 5


def test_projection_identity_and_consistency_reduction():
    g = torch.Generator().manual_seed(0)
    x0, x1, v = (torch.randn(B, H, A, generator=g) for _ in range(3))
    t = torch.rand(B, generator=g)
    x_t, u_t = interpolate(x0, x1, t)
    a_hat = project_clean_action(x_t, t, v)
    w = (1 - t).view(-1, 1, 1)
    torch.testing.assert_close(a_hat - x1, w * (v - u_t))  # a_hat - x1 = (1-t)(v - u_t)
    cons = (a_hat - x1).pow(2).flatten(1).sum(-1)
    torch.testing.assert_close(cons, (w ** 2 * (v - u_t).pow(2)).flatten(1).sum(-1))
    assert not a_hat.requires_grad


def test_lambda_warmup_and_adaptive_shift_norms_per_sample():
    assert lambda_schedule(0, 0.5, 2000) == 0.0
    assert lambda_schedule(1000, 0.5, 2000) == pytest.approx(0.25)
    assert lambda_schedule(5000, 0.5, 2000) == 0.5
    g = torch.randn(B, H, A)
    g[0] *= 1000.0  # a sample with a huge gradient
    u = torch.randn(B, H, A)
    d = adaptive_shift(g, u, alpha=0.5, eps=1e-6)
    ratio = d.flatten(1).norm(dim=1) / u.flatten(1).norm(dim=1)
    torch.testing.assert_close(ratio, torch.full((B,), 0.5), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(adaptive_shift(g, u, 0.5, 1e-6, adaptive=False), 0.5 * g)


class ExactField(nn.Module):
    """v(x_t, t, s) = (W s + b - x_t) / (1 - t): the exact flow to the point target x1 = W s + b."""

    def __init__(self):
        super().__init__()
        self.W = nn.Parameter(torch.randn(H * A, S, dtype=torch.float64))
        self.b = nn.Parameter(torch.randn(H * A, dtype=torch.float64))

    def target(self, s):
        return (s @ self.W.T + self.b).view(-1, H, A)

    def forward(self, x_t, t, s):
        return (self.target(s) - x_t) / (1 - t).view(-1, 1, 1)


def test_flowdpg_gradient_matches_recap_when_v_exact():
    torch.manual_seed(0)
    v = ExactField()
    head = ValueHead(S, H * A, IQLConfig(hidden=32, layers=2)).double()
    q_fn = lambda s, a: head.q_min(s, a)
    s = torch.randn(B, S, dtype=torch.float64)
    x1 = v.target(s).detach()                                  # data = the exact flow's target
    x0 = torch.randn(B, H, A, dtype=torch.float64)
    t = 0.9 * torch.rand(B, dtype=torch.float64)
    cfg, lam = FlowDPGConfig(), lambda_schedule(10_000, 0.5, 2000)
    loss, _ = flowdpg_loss(v, q_fn, s, x1, lam, cfg, x0=x0, t=t)
    grads = torch.autograd.grad(loss, list(v.parameters()))
    # Eq. (flowdpg_grad_recap): -2 lam alpha ||u_t|| g / (||g|| + eps) . dv/dtheta, batch mean
    x_t, u_t = interpolate(x0, x1, t)
    g = q_gradient(q_fn, s, x1)                                 # a_hat = x1 when v is exact
    coef = -2 * lam * cfg.alpha * u_t.flatten(1).norm(dim=1) / (g.flatten(1).norm(dim=1) + cfg.eps)
    surrogate = (coef.view(-1, 1, 1) * g * v(x_t, t, s)).flatten(1).sum(-1).mean()
    expected = torch.autograd.grad(surrogate, list(v.parameters()))
    for a, b in zip(grads, expected):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
    assert max(e.abs().max().item() for e in expected) > 1e-3     # the check is not 0 == 0


def test_no_gradient_into_critic_or_through_a_hat_and_g():
    torch.manual_seed(1)
    v = VelocityField(DiTConfig(horizon=H, action_dim=A, state_dim=S, dim=32, depth=1, heads=4))
    head = ValueHead(S, H * A, IQLConfig(hidden=32, layers=2))
    s, x1 = torch.randn(B, S), torch.randn(B, H, A)
    loss, m = flowdpg_loss(v, lambda s, a: head.q_min(s, a), s, x1, 0.5, FlowDPGConfig())
    loss.backward()
    assert all(p.grad is None for p in head.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in v.parameters())
    g = q_gradient(lambda s, a: head.q_min(s, a), s, x1)
    assert not g.requires_grad and g.grad_fn is None
    assert all(p.grad is None for p in head.parameters())
    assert "actor/distill" in m and "actor/q_disc" in m


def test_shape_errors_are_clear():
    v = VelocityField(DiTConfig(horizon=H, action_dim=A, state_dim=S, dim=32, depth=1, heads=4))
    with pytest.raises(ValueError, match="action chunks"):
        flowdpg_loss(v, None, torch.randn(B, S), torch.randn(B + 1, H, A), 0.0, FlowDPGConfig())
    with pytest.raises(ValueError, match=r"s must be \(B, S\)"):
        flowdpg_loss(v, None, torch.randn(B, S, 1), torch.randn(B, H, A), 0.0, FlowDPGConfig())
    with pytest.raises(ValueError, match="flow time"):
        flowdpg_loss(v, None, torch.randn(B, S), torch.randn(B, H, A), 0.0, FlowDPGConfig(),
                     t=torch.rand(B, 1))
    with pytest.raises(ValueError, match="v_theta expects"):
        v(torch.randn(B, H + 1, A), torch.rand(B), torch.randn(B, S))


def test_bptt_equals_adjoint_gradient():
    torch.manual_seed(2)
    v = VelocityField(DiTConfig(horizon=H, action_dim=A, state_dim=S, dim=32, depth=2,
                                heads=4)).double()
    with torch.no_grad():  # leave the zero-init: a non-trivial field
        for p in v.parameters():
            p.add_(0.3 * torch.randn_like(p))
    head = ValueHead(S, H * A, IQLConfig(hidden=32, layers=2)).double()
    q_fn = lambda s, a: head.q_min(s, a)
    s, x0 = torch.randn(B, S, dtype=torch.float64), torch.randn(B, H, A, dtype=torch.float64)
    params = list(v.parameters())
    loss, x1, q = dpg_bptt_loss(v, q_fn, s, x0, T=6)
    g_bptt = torch.autograd.grad(loss, params)
    g_adj, x1_adj, q_adj = dpg_adjoint_grad(v, q_fn, s, x0, T=6)
    torch.testing.assert_close(x1_adj, x1)
    for a, b in zip(g_bptt, g_adj):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)
    assert sum(g.abs().sum() for g in g_bptt) > 1e-3
    # and BPTT really is d(-mean Q(s, x1(theta)))/d theta
    ref = torch.autograd.grad(-q_fn(s, euler_integrate(v, s, x0, 6)).mean(), params)
    for a, b in zip(g_bptt, ref):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)
