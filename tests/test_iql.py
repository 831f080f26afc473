"""iql.py: Eq. (vloss) expectile, Eq. (qloss) bootstrap, EMA targets."""
import copy

import numpy as np
import torch
import torch.nn as nn

import train
from iql import IQLConfig, ValueHead, bootstrap_target, critic_loss, ema_update, expectile_loss, value_loss


def expectile_by_bisection(x, tau):
    """The tau-expectile e solves tau E[(x - e)+] = (1 - tau) E[(e - x)+]."""
    lo, hi = x.min(), x.max()
    for _ in range(100):
        e = (lo + hi) / 2
        f = tau * np.clip(x - e, 0, None).mean() - (1 - tau) * np.clip(e - x, 0, None).mean()
        lo, hi = (e, hi) if f > 0 else (lo, e)
    return e


def test_expectile_loss_recovers_tau_expectile():
    x = torch.tensor(np.random.default_rng(0).exponential(1.0, 4000), dtype=torch.float64)
    for tau in (0.5, 0.7, 0.9):
        m = torch.zeros((), dtype=torch.float64, requires_grad=True)
        opt = torch.optim.LBFGS([m], max_iter=200, tolerance_grad=1e-12, tolerance_change=1e-14)

        def closure():
            opt.zero_grad()
            loss = expectile_loss(x - m, tau)
            loss.backward()
            return loss
        opt.step(closure)
        assert abs(m.item() - expectile_by_bisection(x.numpy(), tau)) < 1e-6
    assert abs(expectile_by_bisection(x.numpy(), 0.5) - x.mean().item()) < 1e-6   # tau = 0.5 is the mean
    assert expectile_by_bisection(x.numpy(), 0.7) > x.mean().item() + 0.1


class FixedQ(nn.Module):
    """Q(s, a) = s_0 * 3 + a_0: a known critic, standing in for the EMA targets."""

    def forward(self, sa):
        return (3 * sa[:, 0] + sa[:, 2]).unsqueeze(-1)


def test_value_lies_between_mean_and_max_of_q_for_tau_above_half():
    torch.manual_seed(0)
    head = ValueHead(2, 1, IQLConfig(hidden=64, layers=2))
    head.q1_target, head.q2_target = FixedQ(), FixedQ()
    states = torch.tensor([[0.0, 1.0], [1.0, 0.0], [-1.0, 0.5]])
    acts = torch.linspace(-1, 1, 9) ** 3                    # skewed action distribution per state
    s = states.repeat_interleave(len(acts), 0)
    a = acts.repeat(len(states)).unsqueeze(-1)
    opt = torch.optim.Adam(head.v.parameters(), lr=3e-3)
    for _ in range(2000):
        loss = value_loss(head, s, a, tau=0.7)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        V = head.value(states)
        Q = torch.stack([FixedQ()(torch.cat([st.expand(len(acts), 2), acts.unsqueeze(-1)], -1)).squeeze(-1)
                         for st in states])
    assert torch.all(V > Q.mean(1) + 0.05) and torch.all(V < Q.max(1).values)


def test_ema_update():
    src, tgt = nn.Linear(3, 2), nn.Linear(3, 2)
    before = [p.clone() for p in tgt.parameters()]
    ema_update(tgt, src, 0.1)
    for pt, p0, ps in zip(tgt.parameters(), before, src.parameters()):
        torch.testing.assert_close(pt, 0.9 * p0 + 0.1 * ps)


class ConstV(nn.Module):
    def forward(self, s):
        return torch.full((s.shape[0], 1), 2.0)


def test_bootstrap_uses_gamma_power_h_and_terminals():
    head = ValueHead(3, 4, IQLConfig(hidden=8, layers=1))
    head.v = ConstV()
    r = torch.tensor([1.0, 1.0, 0.5])
    done = torch.tensor([0.0, 1.0, 0.0])
    s = torch.zeros(3, 3)
    y = bootstrap_target(head, r, s, done, gamma=0.9, horizon=5)
    torch.testing.assert_close(y, torch.tensor([1 + 0.9 ** 5 * 2, 1.0, 0.5 + 0.9 ** 5 * 2]))
    # the critic loss regresses both Q's on that target
    a = torch.randn(3, 4)
    q1, q2 = head.q_both(s, a)
    expected = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
    torch.testing.assert_close(critic_loss(head, s, a, r, s, done, 0.9, 5), expected)


def test_critic_layer_norm_puts_one_layernorm_in_each_hidden_layer():
    plain, ln = (ValueHead(3, 4, IQLConfig(hidden=8, layers=2, layer_norm=f)) for f in (False, True))
    count = lambda net: sum(isinstance(m, torch.nn.LayerNorm) for m in net)
    assert [count(n) for n in (plain.v, plain.q1, plain.q2)] == [0, 0, 0]
    assert [count(n) for n in (ln.v, ln.q1, ln.q2, ln.q1_target, ln.q2_target)] == [2] * 5
    s, a = torch.randn(5, 3), torch.randn(5, 4)
    assert ln.q_min(s, a).shape == (5,) and ln.value(s).shape == (5,)
    cfg, _ = train.parse_args(["--env", "toy", "--critic-layer-norm"])
    assert train.iql_cfg(cfg).layer_norm and not train.iql_cfg(train.parse_args(["--env", "toy"])[0]).layer_norm


def test_critic_dropout_acts_in_the_critic_losses_only():
    """--critic-dropout: a Dropout after each hidden Linear of both critics and their targets (none in V).  The
    agent's head stays in eval mode (deterministic Q for the actor's gradient) except inside update's critic
    losses, where the dropout draws: one batch under two seeds gives two different critic steps."""
    cfg, _ = train.parse_args(["--env", "toy", "--critic-dropout", "0.5", "--critic-hidden", "16"])
    ag = train.make_agent(cfg, 5, 2, "flowdpg")
    count = lambda net: sum(isinstance(m, torch.nn.Dropout) for m in net)
    assert [count(n) for n in (ag.head.v, ag.head.q1, ag.head.q2, ag.head.q1_target)] == [0, 3, 3, 3]
    assert not ag.head.training
    s, a = torch.randn(32, 5), torch.randn(32, cfg.horizon, 2)
    assert torch.equal(ag.head.q_min(s, a), ag.head.q_min(s, a))               # eval mode: deterministic
    ag.head.train()
    assert not torch.equal(ag.head.q_min(s, a), ag.head.q_min(s, a))           # train mode: the dropout draws
    ag.head.eval()
    b = {"s": s, "a": a, "r": torch.randn(32), "s_next": torch.randn(32, 5), "done": torch.zeros(32)}
    twin = copy.deepcopy(ag)
    for agent, seed in ((ag, 1), (twin, 2)):       # one batch, two dropout draws: the critics' steps differ
        torch.manual_seed(seed)
        train.update(agent, b, cfg, 1, diagnostics=False)
    assert not ag.head.training                                                # update leaves it in eval mode
    assert not torch.equal(ag.head.q1[0].weight, twin.head.q1[0].weight)
    plain_cfg, _ = train.parse_args(["--env", "toy", "--critic-hidden", "16"])
    plain = train.make_agent(plain_cfg, 5, 2, "flowdpg")
    twin = copy.deepcopy(plain)
    for agent, seed in ((plain, 1), (twin, 2)):    # without dropout the critic's step draws nothing
        torch.manual_seed(seed)
        train.update(agent, b, plain_cfg, 1, diagnostics=False)
    assert torch.equal(plain.head.q1[0].weight, twin.head.q1[0].weight)
    assert train.iql_cfg(cfg).dropout == 0.5 and train.iql_cfg(plain_cfg).dropout == 0
