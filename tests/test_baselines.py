"""Baselines (Sec. 4 "Baselines", baselines.py): every method's step on tiny tensors, where its
gradients go, the RA-BC / AWR weights, RECAP's conditioning and CFG, QAM's lean adjoint, and
Q-ascent on a toy analytic critic."""
import copy

import pytest
import torch
import torch.nn as nn

import baselines as bl
from dit import DiTConfig, VelocityField, euler_integrate
from flowdpg import sq_norm
from iql import IQLConfig, ValueHead

B, S, H, A, T = 8, 5, 4, 2, 4
DCFG = DiTConfig(horizon=H, action_dim=A, state_dim=S, dim=32, depth=1, heads=2)


def perturb(v, scale=0.05):
    """Move every weight off its (partly zero) initialisation so outputs depend on all inputs."""
    with torch.no_grad():
        for p in v.parameters():
            p.add_(scale * torch.randn_like(p))
    return v


def make_batch(seed=0, n=B):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, S, generator=g)
    phi = torch.rand(n, generator=g)
    return {"s": s, "a": torch.rand(n, H, A, generator=g) * 2 - 1, "r": torch.rand(n, generator=g),
            "s_next": torch.randn(n, S, generator=g), "done": torch.zeros(n),
            "phi": phi, "phi_next": phi + 0.1 * torch.rand(n, generator=g) - 0.02}


def make_actor(method):
    return perturb(bl.make_recap_actor(DCFG) if method == "recap" else VelocityField(DCFG))


def snapshot(m):
    return {k: v.clone() for k, v in m.state_dict().items()}


def same(m, snap):
    return all(torch.equal(v, snap[k]) for k, v in m.state_dict().items())


class ToyHead(nn.Module):
    """Analytic critic q(s, a) = -||a - target||^2 (both twins, targets alike), V = 0; its one
    parameter must stay put."""

    def __init__(self, target):
        super().__init__()
        self.target = target
        self.dummy = nn.Parameter(torch.zeros(()))

    def q_both(self, s, a, target=False):
        q = -sq_norm(a.reshape(-1, H, A) - self.target) + 0.0 * self.dummy
        return q, q

    def q_min(self, s, a, target=False):
        return self.q_both(s, a, target)[0]

    def value(self, s):
        return torch.zeros(s.shape[0]) + 0.0 * self.dummy


# ------------------------------------------------- every method: metrics, shapes, gradient routing
@pytest.mark.parametrize("method", bl.METHODS)
def test_update_sample_and_where_gradients_go(method):
    torch.manual_seed(0)
    actor = make_actor(method)
    head = ValueHead(S, H * A, IQLConfig(hidden=32, layers=2))
    # no weight decay: a change means a gradient
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    bcfg = bl.BaselineConfig(hidden=32)
    modules = bl.make_modules(method, actor, S, A, H, bcfg, lr=1e-3)
    own = {k: v for k, v in modules.items() if isinstance(v, nn.Module)}
    actor0, head0, own0 = snapshot(actor), snapshot(head), {k: snapshot(v) for k, v in own.items()}
    b = make_batch()
    for k in range(2):
        m = bl.actor_update(method, actor, opt, modules, head, b, bcfg, k, T, grad_clip=1.0)
    assert {"actor/loss", "actor/grad_norm"} <= set(m) and all(k.startswith("actor/") for k in m)
    assert all(isinstance(v, float) and torch.isfinite(torch.tensor(v)) for v in m.values()), m
    assert m["actor/grad_norm"] > 0
    # critic never touched
    assert same(head, head0) and all(p.grad is None for p in head.parameters())
    if method in bl.FROZEN_BASE:
        # frozen BC base
        assert same(actor, actor0) and all(p.grad is None for p in actor.parameters())
        assert own and all(not same(mod, own0[k]) for k, mod in own.items())  # its own modules move
    else:
        assert not same(actor, actor0)
        assert ("actor/bc" in m) == (method != "qam" or bcfg.qam_train_base)
    if method == "qam":
        # BC flow, its EMA
        assert not same(modules["bc"], own0["bc"]) and not same(modules["base"], own0["base"])
    x = bl.sample_chunk(method, actor, modules, b["s"], torch.randn(B, H, A), T, bcfg)
    assert x.shape == (B, H, A) and torch.isfinite(x).all()


def test_frozen_base_methods_start_at_the_base_policy():
    """pld / rlt heads start at zero (a = clip(a_base) / a_ref), so before training they deploy the
    BC policy."""
    torch.manual_seed(1)
    actor, bcfg = perturb(VelocityField(DCFG)), bl.BaselineConfig(hidden=32)
    s, x0 = torch.randn(B, S), torch.randn(B, H, A)
    base = euler_integrate(actor, s, x0, T).detach()
    for method in ("pld", "rlt"):
        modules = bl.make_modules(method, actor, S, A, H, bcfg, lr=1e-3)
        x = bl.sample_chunk(method, actor, modules, s, x0, T, bcfg)
        torch.testing.assert_close(x, base.clamp(-1, 1) if method == "pld" else base)


# ---------------------------------------------------------------- value-conditioning weights
def test_awr_weights_grow_with_advantage_and_clip():
    adv = torch.tensor([-1.0, 0.2, 0.4, 50.0])
    w = bl.awr_weights(adv, beta=1 / 3, w_max=100.0)
    assert w[2] > w[1] > w[0]  # doubling A raises the weight
    torch.testing.assert_close(w[:3], torch.exp(3 * adv[:3]))
    assert w[3].item() == pytest.approx(100.0) and w.max() <= 100.0 + 1e-4  # clipped, not inf


def test_awr_update_uses_the_critic_advantage():
    """Lowering the critic's Q (hence A) lowers AWR's weights in the update itself."""
    torch.manual_seed(0)
    actor, b, bcfg = make_actor("awr"), make_batch(), bl.BaselineConfig(hidden=32)
    target = b["a"][0].clone()
    head = ToyHead(target)                                      # sample 0 has A = 0, the rest A < 0

    def one_step():
        a2 = copy.deepcopy(actor)
        return bl.actor_update("awr", a2, torch.optim.Adam(a2.parameters()), {}, head, b, bcfg,
                               0, T, 1.0)
    m_hi = one_step()
    head.target = target + 3.0                                  # every A drops below -8
    m_lo = one_step()
    assert (m_hi["actor/adv_mean"] > m_lo["actor/adv_mean"]
            and m_hi["actor/w_mean"] > m_lo["actor/w_mean"])


@pytest.mark.parametrize("mu_cons", [0.0, 0.5])
def test_awr_loss_is_the_advantage_weighted_flow_matching_loss(monkeypatch, mu_cons):
    """With x0 and t fixed, AWR's loss is mean_i w_i l_i by hand: w_i = min(exp(A_i / beta), w_max),
    A_i = min_j Q_j(s_i, a_i) - V(s_i) from two different critics,
    l_i = ||v_theta(x_t, t, s) - u_t||^2 (+ mu_cons Eq. cons)."""
    import flowdpg
    torch.manual_seed(0)
    actor, b = make_actor("awr"), make_batch(n=16)
    head = ValueHead(S, H * A, IQLConfig(hidden=32, layers=2))
    with torch.no_grad():                                  # spread the advantages over a few units
        for net, k in ((head.q1, 30.0), (head.q2, 30.0), (head.v, 5.0)):
            net[-1].weight.mul_(k)
    g = torch.Generator().manual_seed(1)
    x0, t = torch.randn(16, H, A, generator=g), torch.rand(16, generator=g)
    monkeypatch.setattr(bl, "flow_terms", lambda v, s, x1: flowdpg.flow_terms(v, s, x1, x0=x0, t=t))
    bcfg = bl.BaselineConfig(hidden=32, mu_cons=mu_cons, awr_beta=0.5, awr_w_max=4.0)
    with torch.no_grad():
        q1, q2 = head.q_both(b["s"], b["a"])
        adv = torch.where(q1 < q2, q1, q2) - head.value(b["s"])
        w = torch.exp(adv / 0.5).clamp(max=4.0)
        x_t = (1 - t.view(-1, 1, 1)) * x0 + t.view(-1, 1, 1) * b["a"]
        vt = actor(x_t, t, b["s"])
        fm = (vt - (b["a"] - x0)).pow(2).flatten(1).sum(-1)
        cons = (x_t + (1 - t.view(-1, 1, 1)) * vt - b["a"]).pow(2).flatten(1).sum(-1)
        per = fm + mu_cons * cons
    assert (q1 < q2).any() and (q2 < q1).any()   # the twin minimum switches in the batch
    assert (w == 4.0).any() and (w < 1.0).any()  # clipped and down-weighted samples
    m = bl.actor_update("awr", actor, torch.optim.Adam(actor.parameters()), {}, head, b, bcfg,
                        0, T, 1.0)
    assert m["actor/loss"] == pytest.approx((w * per).mean().item(), rel=1e-5)
    assert m["actor/loss"] != pytest.approx(per.mean().item(), rel=1e-2)  # unweighted would differ
    assert m["actor/bc"] == pytest.approx(fm.mean().item(), rel=1e-5)
    assert m["actor/adv_mean"] == pytest.approx(adv.mean().item(), rel=1e-5, abs=1e-6)
    assert m["actor/w_mean"] == pytest.approx(w.mean().item(), rel=1e-5)


def test_rabc_weights_follow_progress_eqs_8_9():
    mu, sigma, kappa = 0.05, 0.02, 0.05
    d = torch.tensor([-0.01, 0.0, 0.01, 0.02, 0.04, 0.06, 0.5])
    w = bl.rabc_weights(d, mu, sigma, kappa)
    assert w[0] == 0 and (w[5:] == 1).all()  # negative progress 0, above kappa 1
    assert w[2] < w[3] < w[4] < 1            # doubling the delta raises the weight
    torch.testing.assert_close(w[3], torch.tensor((0.02 - (mu - 2 * sigma)) / (4 * sigma + 1e-6)))
    assert ((w >= 0) & (w <= 1)).all()


def test_rabc_running_statistics_equal_the_pooled_ones():
    g = torch.Generator().manual_seed(0)
    d1, d2 = torch.randn(50, generator=g) * 0.1 + 0.05, torch.randn(30, generator=g) * 0.2 + 0.02
    stats = {"n": 0, "mean": 0.0, "m2": 0.0}
    bl.rabc_update_stats(stats, d1, 1e-6)
    mu, sigma = bl.rabc_update_stats(stats, d2, 1e-6)
    pooled = torch.cat([d1, d2])
    assert mu == pytest.approx(max(pooled.mean().item(), 0.0), abs=1e-6)
    assert sigma == pytest.approx(pooled.std(unbiased=False).item(), rel=1e-5)


def test_rabc_update_zero_weight_for_negative_progress():
    torch.manual_seed(0)
    actor, b, bcfg = make_actor("rabc"), make_batch(), bl.BaselineConfig(hidden=32, rabc_kappa=0.01)
    b["phi_next"] = b["phi"] - 0.1
    b["phi_next"][:2] = b["phi"][:2] + 0.2                               # only two samples progress
    modules = bl.make_modules("rabc", actor, S, A, H, bcfg, lr=1e-3)
    m = bl.actor_update("rabc", actor, torch.optim.Adam(actor.parameters()), modules, None, b, bcfg,
                        0, T, 1.0)
    assert (m["actor/w_zero_frac"] == pytest.approx(6 / 8)
            and m["actor/w_mean"] == pytest.approx(2 / 8))


# ---------------------------------------------------------------- RECAP: conditioning, dropout, CFG
def test_recap_indicator_dropout_and_cfg():
    torch.manual_seed(0)
    actor = make_actor("recap")
    s, x, t = torch.randn(B, S), torch.randn(B, H, A), torch.rand(B)
    adv = torch.linspace(-1, 1, B)
    ind, eps = bl.recap_indicator(adv, 0.25, 0.3)
    assert eps == 0.25 and torch.equal(ind, (adv > 0.25).float())
    ind_q, _ = bl.recap_indicator(adv, None, 0.25)
    assert ind_q.sum() == 2                                               # the top 25% of the batch
    st, known = bl.recap_training_state(s, torch.ones(B), p_drop=0.5,
                                        generator=torch.Generator().manual_seed(3))
    assert 0 < known.sum() < B and torch.equal(st[:, :S], s)
    # dropped = [0, 0], good = [1, 1]
    assert (st[known == 0, S:] == 0).all() and (st[known == 1, S:] == 1).all()
    assert (bl.recap_state(s, torch.zeros(B), torch.ones(B))[:, S:]
            == torch.tensor([0.0, 1.0])).all()  # bad
    v_unc = actor(x, t, torch.cat([s, torch.zeros(B, 2)], -1))            # the unconditional model
    v_good = actor(x, t, torch.cat([s, torch.ones(B, 2)], -1))
    assert not torch.allclose(v_unc, v_good)
    torch.testing.assert_close(actor(x, t, st)[known == 0], v_unc[known == 0])
    assert torch.equal(bl.recap_velocity(actor, x, t, s, 1.0), v_good)
    assert torch.equal(bl.recap_velocity(actor, x, t, s, 0.0), v_unc)
    torch.testing.assert_close(bl.recap_velocity(actor, x, t, s, 2.0), v_unc + 2 * (v_good - v_unc))
    bcfg = bl.BaselineConfig(recap_w=1.0)
    x0 = torch.randn(B, H, A)
    good = euler_integrate(lambda xx, tt, ss: actor(xx, tt, torch.cat([ss, torch.ones(B, 2)], -1)),
                           s, x0, T)
    torch.testing.assert_close(bl.sample_chunk("recap", actor, {}, s, x0, T, bcfg), good)


# ---------------------------------------------------------------- QAM
def test_qam_lean_adjoint_is_the_exact_gradient_when_fine_equals_base():
    """With the fine flow equal to the base, lambda_i = inv_temp dQ(s, clip(x_T)) / dx_i through the
    discrete trajectory (noise held fixed), computed here by autograd."""
    torch.manual_seed(0)
    actor = make_actor("qam")
    base = copy.deepcopy(actor)
    head = ToyHead(torch.full((H, A), 0.3))
    s, x0, h = torch.randn(B, S), torch.randn(B, H, A), 1.0 / T
    xs, vbs, lams, x1 = bl.qam_trajectory(actor, base, head.q_min, s, x0, T, 0.7, True,
                                          torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(5)
    x, leaves = x0.clone().requires_grad_(True), []
    for i in range(T):
        leaves.append(x)
        ti = torch.full((B,), i * h)
        if i < T - 1:
            eps = torch.randn(x.shape, generator=g)
            x = (x + h * (2 * base(x, ti, s) - x / (i * h + h))
                 + (h * bl.qam_sigma2(i * h, h)) ** 0.5 * eps)
        else:
            x = x + h * base(x, ti, s)
        x.retain_grad()
    (0.7 * head.q_min(s, x.clamp(-1, 1))).sum().backward()
    torch.testing.assert_close(x1, x.detach())
    for i in range(T):
        torch.testing.assert_close(lams[i], leaves[i].grad, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(vbs[i], base(xs[i], torch.full((B,), i * h), s).detach())


def q_of_policy(method, actor, modules, head, s, x0, bcfg):
    return head.q_min(
        s, bl.sample_chunk(method, actor, modules, s, x0, T, bcfg).clamp(-1, 1)).mean().item()


def toy_run(method, steps, bcfg, lr=1e-3, lr_extra=1e-3, setup=None):
    """Q(s, policy(s, x0)) on fixed s, x0 before and after `steps` actor updates against the toy
    critic."""
    torch.manual_seed(0)
    actor, head = make_actor(method), ToyHead(torch.full((H, A), 0.5))
    b = make_batch(1, n=16)
    x0 = torch.randn(16, H, A, generator=torch.Generator().manual_seed(2))
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    modules = bl.make_modules(method, actor, S, A, H, bcfg, lr=lr_extra)
    if setup:
        setup(modules)
    q0 = q_of_policy(method, actor, modules, head, b["s"], x0, bcfg)
    for k in range(steps):
        bl.actor_update(method, actor, opt, modules, head, b, bcfg, k, T, grad_clip=1.0)
    return q0, q_of_policy(method, actor, modules, head, b["s"], x0, bcfg)


def test_qam_moves_the_flow_up_the_toy_critic():
    q0, q1 = toy_run("qam", 40,
                     bl.BaselineConfig(hidden=32, qam_train_base=False, qam_inv_temp=1.0))
    assert q1 > q0 + 1.0, (q0, q1)


def test_pld_residual_climbs_the_toy_critic():
    q0, q1 = toy_run("pld", 40, bl.BaselineConfig(hidden=32))
    assert q1 > q0 + 0.1, (q0, q1)


def test_rlt_head_climbs_the_toy_critic():
    q0, q1 = toy_run("rlt", 40, bl.BaselineConfig(hidden=32))
    assert q1 > q0 + 0.5, (q0, q1)


def test_dsrl_noise_actor_climbs_the_toy_critic():
    def start_far(modules):  # pi_w(s) = -0.9 * scale everywhere: far below the critic's optimum
        nn.init.zeros_(modules["noise_actor"][-1].weight)
        nn.init.constant_(modules["noise_actor"][-1].bias, -1.5)
    q0, q1 = toy_run("dsrl", 100, bl.BaselineConfig(hidden=32), lr_extra=3e-3, setup=start_far)
    assert q1 > q0 + 2.0, (q0, q1)


# ---------------------------------------------------------------- errors and checkpoints
def test_shape_and_config_errors():
    actor, bcfg = VelocityField(DCFG), bl.BaselineConfig()
    with pytest.raises(ValueError, match="make_recap_actor"):
        bl.make_modules("recap", actor, S, A, H, bcfg, lr=1e-3)
    with pytest.raises(ValueError, match="unknown baseline"):
        bl.make_modules("ppo", actor, S, A, H, bcfg, lr=1e-3)
    b = make_batch()
    b["phi"] = b["phi"][:, None]
    with pytest.raises(ValueError, match="phi"):
        bl.actor_update("rabc", actor, None, {"stats": {"n": 0, "mean": 0.0, "m2": 0.0}},
                        None, b, bcfg, 0, T, 1.0)
    b = make_batch()
    b["a"] = b["a"].flatten(1)
    with pytest.raises(ValueError, match="batch a"):
        bl.actor_update("awr", actor, None, {}, None, b, bcfg, 0, T, 1.0)
    with pytest.raises(ValueError, match="recap_p_drop"):
        bl.BaselineConfig(recap_p_drop=1.0)


def test_extra_state_round_trip():
    torch.manual_seed(0)
    actor, bcfg, b = VelocityField(DCFG), bl.BaselineConfig(hidden=32), make_batch()
    head = ValueHead(S, H * A, IQLConfig(hidden=32, layers=2))
    modules = bl.make_modules("rlt", actor, S, A, H, bcfg, lr=1e-3)
    bl.actor_update("rlt", actor, None, modules, head, b, bcfg, 0, T, 1.0)
    state = bl.modules_state_dict(modules)
    fresh = bl.make_modules("rlt", actor, S, A, H, bcfg, lr=1e-3)
    bl.load_modules_state(fresh, state)
    assert all(same(fresh[k], snapshot(modules[k])) for k in ("encoder", "decoder", "actor_head"))
    assert (fresh["opt_head"].state_dict()["state"].keys()
            == modules["opt_head"].state_dict()["state"].keys())
    stats = bl.make_modules("rabc", actor, S, A, H, bcfg, lr=1e-3)
    bl.load_modules_state(stats, {"stats": {"n": 3, "mean": 0.1, "m2": 0.2}})
    assert stats["stats"] == {"n": 3, "mean": 0.1, "m2": 0.2}
