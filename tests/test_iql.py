"""iql.py: Eq. (vloss) expectile, Eq. (qloss) bootstrap, EMA targets."""
import copy

import numpy as np
import torch
import torch.nn as nn

import train
from iql import (
    IQLConfig,
    ValueHead,
    bootstrap_target,
    critic_loss,
    ema_update,
    expectile_loss,
    value_loss,
)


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
    # tau = 0.5 is the mean
    assert abs(expectile_by_bisection(x.numpy(), 0.5) - x.mean().item()) < 1e-6
    assert expectile_by_bisection(x.numpy(), 0.7) > x.mean().item() + 0.1


class FixedQ(nn.Module):
    """Q(s, a) = s_0 * 3 + a_0: a known critic, standing in for the EMA targets."""

    def forward(self, sa):
        return (3 * sa[:, 0] + sa[:, 2]).unsqueeze(-1)


def test_value_is_the_tau_expectile_of_q_above_its_mean():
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
        Q = torch.stack([FixedQ()(torch.cat([st.expand(len(acts), 2), acts.unsqueeze(-1)], -1))
                         .squeeze(-1) for st in states])
    # V(s) is the tau-expectile of Q(s, .) over the dataset actions: 3 s_0 + 0.1625 here (by hand:
    # 0.7 * (0.259375 + 0.8375) = 0.3 * (7 * 0.1625 + 1.421875)).  The tolerance is well inside the
    # gaps to the neighbouring expectiles (tau 0.65: -0.048, tau 0.75: +0.056;
    # tau 0.5, the mean: -0.16)
    e = torch.tensor([expectile_by_bisection(q.double().numpy(), 0.7) for q in Q], dtype=V.dtype)
    torch.testing.assert_close(e, 3 * states[:, 0] + 0.1625, rtol=0, atol=1e-6)
    assert (V - e).abs().max() < 1e-3, (V, e)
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
    plain, ln = (ValueHead(3, 4, IQLConfig(hidden=8, layers=2, layer_norm=f))
                 for f in (False, True))
    count = lambda net: sum(isinstance(m, torch.nn.LayerNorm) for m in net)
    assert [count(n) for n in (plain.v, plain.q1, plain.q2)] == [0, 0, 0]
    assert [count(n) for n in (ln.v, ln.q1, ln.q2, ln.q1_target, ln.q2_target)] == [2] * 5
    s, a = torch.randn(5, 3), torch.randn(5, 4)
    assert ln.q_min(s, a).shape == (5,) and ln.value(s).shape == (5,)
    cfg, _ = train.parse_args(["--env", "toy", "--critic-layer-norm"])
    assert (train.iql_cfg(cfg).layer_norm
            and not train.iql_cfg(train.parse_args(["--env", "toy"])[0]).layer_norm)


def test_critic_dropout_acts_in_the_critic_losses_only():
    """--critic-dropout: a Dropout after each hidden Linear of both critics and their targets (none
    in V).  The agent's head stays in eval mode (deterministic Q for the actor's gradient) except
    inside update's critic losses, where the dropout draws: one batch under two seeds gives two
    different critic steps."""
    cfg, _ = train.parse_args(["--env", "toy", "--critic-dropout", "0.5", "--critic-hidden", "16"])
    ag = train.make_agent(cfg, 5, 2, "flowdpg")
    count = lambda net: sum(isinstance(m, torch.nn.Dropout) for m in net)
    assert ([count(n) for n in (ag.critic.v, ag.critic.q1, ag.critic.q2, ag.critic.q1_target)]
            == [0, 3, 3, 3])
    assert not ag.critic.training
    s, a = torch.randn(32, 5), torch.randn(32, cfg.horizon, 2)
    assert torch.equal(ag.critic.q_min(s, a), ag.critic.q_min(s, a))  # eval mode: deterministic
    ag.critic.train()
    # train mode: the dropout draws
    assert not torch.equal(ag.critic.q_min(s, a), ag.critic.q_min(s, a))
    ag.critic.eval()
    b = {"s": s, "a": a, "r": torch.randn(32), "s_next": torch.randn(32, 5),
         "done": torch.zeros(32)}
    twin = copy.deepcopy(ag)
    # one batch, two dropout draws: the critics' steps differ
    for agent, seed in ((ag, 1), (twin, 2)):
        torch.manual_seed(seed)
        train.update(agent, b, cfg, 1, diagnostics=False)
    assert not ag.critic.training  # update leaves it in eval mode
    assert not torch.equal(ag.critic.q1[0].weight, twin.critic.q1[0].weight)
    plain_cfg, _ = train.parse_args(["--env", "toy", "--critic-hidden", "16"])
    plain = train.make_agent(plain_cfg, 5, 2, "flowdpg")
    twin = copy.deepcopy(plain)
    for agent, seed in ((plain, 1), (twin, 2)):    # without dropout the critic's step draws nothing
        torch.manual_seed(seed)
        train.update(agent, b, plain_cfg, 1, diagnostics=False)
    assert torch.equal(plain.critic.q1[0].weight, twin.critic.q1[0].weight)
    assert train.iql_cfg(cfg).dropout == 0.5 and train.iql_cfg(plain_cfg).dropout == 0


class LinearQ(nn.Module):
    """Q(s, a) = [s, a] . w + b with fixed w, b: a known critic whose action gradient is w's action
    part."""

    def __init__(self, w, b=0.0):
        super().__init__()
        self.register_buffer("w", w)
        self.b = b

    def forward(self, sa):
        return (sa @ self.w + self.b).unsqueeze(-1)


class MinQ(nn.Module):
    """min(Q_a, Q_b) as one network: a head with this as both twins has the same min_i Q_i as
    (Q_a, Q_b)."""

    def __init__(self, qa, qb):
        super().__init__()
        self.qa, self.qb = qa, qb

    def forward(self, sa):
        return torch.minimum(self.qa(sa), self.qb(sa))


def _twin_head(S, C, seed):
    """A value head whose online twins and target twins are four different linear critics, each pair
    crossing inside the batch (so the per-sample minimum takes each twin somewhere)."""
    g = torch.Generator().manual_seed(seed)
    head = ValueHead(S, C, IQLConfig(hidden=16, layers=2))
    w = [torch.randn(S + C, generator=g) for _ in range(4)]
    head.q1, head.q2 = LinearQ(w[0], 0.3), LinearQ(w[1], -0.2)
    head.q1_target, head.q2_target = LinearQ(w[2], 0.1), LinearQ(w[3])
    return head, w


def test_twin_minimum_is_per_sample_in_q_min_value_loss_and_the_actor_gradient():
    """Two different critics: q_min, the target minimum in Eq. (vloss) and g = grad_a min_i Q_i
    (Eq. qgrad) each take, sample by sample, the smaller twin; a max, or Q_1 alone, fails."""
    from flowdpg import q_gradient
    S, C, Bt = 3, 4, 32
    head, w = _twin_head(S, C, seed=0)
    g = torch.Generator().manual_seed(1)
    s, a = torch.randn(Bt, S, generator=g), torch.randn(Bt, C, generator=g)
    sa = torch.cat([s, a], -1)
    q1, q2, q1t, q2t = sa @ w[0] + 0.3, sa @ w[1] - 0.2, sa @ w[2] + 0.1, sa @ w[3]
    first, first_t = q1 < q2, q1t < q2t
    assert 0 < first.sum() < Bt and 0 < first_t.sum() < Bt  # the minimum switches twins
    torch.testing.assert_close(head.q_min(s, a), torch.where(first, q1, q2))
    torch.testing.assert_close(head.q_min(s, a, target=True), torch.where(first_t, q1t, q2t))
    # Eq. (vloss): expectile regression on the target twins' minimum
    u = torch.where(first_t, q1t, q2t) - head.value(s)
    expected = (torch.abs(0.7 - (u < 0).float()) * u ** 2).mean()
    torch.testing.assert_close(value_loss(head, s, a, 0.7), expected)
    # Eq. (qgrad) through q_fn = head.q_min:
    # each sample's gradient is its smaller twin's action weights
    grad = q_gradient(lambda s_, a_: head.q_min(s_, a_), s, a.view(Bt, 2, 2))
    torch.testing.assert_close(grad.flatten(1),
                               torch.where(first[:, None], w[0][S:], w[1][S:]).expand(Bt, C))


def test_actor_step_uses_the_twin_minimum():
    """train.actor_step's g comes from min_i Q_i: an agent with twins (Q_a, Q_b) takes the same step
    as one whose twins are both min(Q_a, Q_b), and not the step of one whose twins are both Q_a."""
    cfg, _ = train.parse_args(["--env", "toy", "--n-warmup", "0", "--critic-hidden", "16",
                               "--batch-size", "16"])
    torch.manual_seed(0)
    base = train.make_agent(cfg, 5, 2, "flowdpg")
    head, _ = _twin_head(5, cfg.horizon * 2, seed=2)
    g = torch.Generator().manual_seed(3)
    b = {"s": torch.randn(16, 5, generator=g),
         "a": torch.rand(16, cfg.horizon, 2, generator=g) * 2 - 1}
    with torch.no_grad():
        for p in base.actor.parameters():  # off the zero init, so a_hat spreads and g matters
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    sa = torch.cat([b["s"], b["a"].flatten(1)], -1)
    first = head.q1(sa) < head.q2(sa)
    assert 0 < first.sum() < 16

    def step(q1, q2):
        agent = copy.deepcopy(base)
        agent.critic.q1, agent.critic.q2 = copy.deepcopy(q1), copy.deepcopy(q2)
        torch.manual_seed(4)
        train.actor_step(agent, b, cfg, 1, diagnostics=False)
        return torch.cat([p.detach().flatten() for p in agent.actor.parameters()])

    twins = step(head.q1, head.q2)
    m = MinQ(head.q1, head.q2)
    torch.testing.assert_close(twins, step(m, m))
    assert not torch.allclose(twins, step(head.q1, head.q1))
    assert not torch.allclose(twins, step(head.q2, head.q2))


def test_critic_action_noise_regresses_q_at_the_noisy_chunk():
    """--critic-action-noise: Eq. (qloss) at a + sigma z, z ~ N(0, I) drawn from torch's generator;
    0 is the clean loss, and the noisy loss equals the clean loss at the same perturbed chunk."""
    torch.manual_seed(0)
    head = ValueHead(3, 8, IQLConfig(hidden=16, layers=2))
    s, a, r, s2, d = (torch.randn(5, 3), torch.randn(5, 4, 2), torch.randn(5), torch.randn(5, 3),
                      torch.zeros(5))
    clean = critic_loss(head, s, a, r, s2, d, 0.99, 4)
    assert critic_loss(head, s, a, r, s2, d, 0.99, 4, action_noise=0.0) == clean
    torch.manual_seed(1)
    noisy = critic_loss(head, s, a, r, s2, d, 0.99, 4, action_noise=0.3)
    torch.manual_seed(1)
    z = torch.randn_like(a)
    assert noisy == critic_loss(head, s, a + 0.3 * z, r, s2, d, 0.99, 4) and noisy != clean


def constant_critics(critic, values):
    """Make critic i output values[i] everywhere (its targets too)."""
    for net, target, c in zip(critic.q_nets(), critic.q_nets(target=True), values):
        for m in (net, target):
            with torch.no_grad():
                m[-1].weight.zero_()
                m[-1].bias.fill_(c)


def test_critic_ensemble_takes_the_min_over_a_random_pair():
    """--critic-ensemble 4: four critics, all trained by Eq. (qloss), all in the critic optimiser,
    all with EMA targets; q_min (V's target and the actor's gradient) is the min of a pair drawn at
    random per call: with critics 1, 2, 3, 4 it is 1, 2 or 3 with probabilities 1/2, 1/3, 1/6.
    The default (2) keeps the twin critics' state_dict, so older checkpoints load."""
    from iql import update_targets
    twin, four = (ValueHead(3, 4, IQLConfig(hidden=8, layers=2, n_critics=n)) for n in (2, 4))
    assert {k.split(".")[0] for k in twin.state_dict()} == {"v", "q1", "q2", "q1_target",
                                                             "q2_target"}
    assert len(four.q_nets()) == len(four.q_nets(target=True)) == 4
    s, a = torch.randn(6, 3), torch.randn(6, 4)
    constant_critics(four, [1.0, 2.0, 3.0, 4.0])
    torch.manual_seed(0)
    seen = [four.q_min(s, a, target=t) for t in (False, True) for _ in range(300)]
    assert all(torch.equal(q, q[:1].expand(6)) for q in seen)          # one pair per call
    freq = {v: np.mean([q[0].item() == v for q in seen]) for v in (1.0, 2.0, 3.0)}
    assert sum(freq.values()) == 1.0
    assert abs(freq[1.0] - 1 / 2) < 0.06 and abs(freq[2.0] - 1 / 3) < 0.06
    assert abs(freq[3.0] - 1 / 6) < 0.05
    # every critic is trained by Eq. (qloss), and every target follows its critic
    four = ValueHead(3, 4, IQLConfig(hidden=8, layers=2, n_critics=4))
    r, done = torch.randn(6), torch.zeros(6)
    critic_loss(four, s, a, r, torch.randn(6, 3), done, 0.99, 2).backward()
    assert all(net[0].weight.grad is not None and net[0].weight.grad.abs().sum() > 0
               for net in four.q_nets())
    before = [copy.deepcopy(t.state_dict()) for t in four.q_nets(target=True)]
    for net in four.q_nets():
        with torch.no_grad():
            net[0].weight.add_(1.0)
    update_targets(four, 0.5)
    assert all(not torch.equal(b["0.weight"], t[0].weight)
               for b, t in zip(before, four.q_nets(target=True)))
    cfg, _ = train.parse_args(["--env", "toy", "--critic-ensemble", "4", "--critic-hidden", "8"])
    agent = train.make_agent(cfg, 3, 2, "flowdpg")
    in_opt = {id(p) for p in agent.opt_critic.param_groups[0]["params"]}
    assert all(id(p) in in_opt for net in agent.critic.q_nets() for p in net.parameters())
    assert len(agent.critic.q_nets()) == 4
