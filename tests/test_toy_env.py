"""toy_env.py: API, pymunk vs the closed form, the demonstrator, and the gradient checks on the
analytical Q."""
import copy

import numpy as np
import pytest
import torch

import toy_env
from conftest import torch_unact
from dit import sample_actions
from flowdpg import FlowDPGConfig, flowdpg_loss, update_direction_cosine


def test_reset_is_seeded_and_api_shapes():
    env = toy_env.ToyEnv()
    o1, info = env.reset(seed=5)
    o2, _ = toy_env.ToyEnv().reset(seed=5)
    o3, _ = env.reset(seed=6)
    np.testing.assert_array_equal(o1, o2)
    assert not np.array_equal(o1, o3)
    assert o1.shape == env.observation_space.shape == (5,)
    assert (env.action_space.shape == (2,) and info["stage"] == 0
            and info["stage_flags"].shape == (3,))
    o, r, term, trunc, info = env.step(np.array([0.0, 5.0]))  # out of range: clipped to |a| <= 1
    np.testing.assert_allclose(o[:2], o3[:2] + [0.0, toy_env.STEP], atol=1e-7)


def test_bad_actions_raise_clear_errors():
    env = toy_env.ToyEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))


def test_pymunk_agrees_with_closed_form_in_free_motion_only():
    rng = np.random.default_rng(0)
    env = toy_env.ToyEnv()
    o, _ = env.reset(seed=1)
    a = rng.uniform(-1, 1, (8, 2)) * [1.0, 0.3] + [0.0, 0.5]  # free motion upward, away from walls
    for ak in a:
        env.step(ak)
    closed = toy_env.chunk_end_position(torch.tensor(o[None, :2], dtype=torch.float64),
                                        torch.tensor(a[None]))
    np.testing.assert_allclose(env.agent, closed[0].numpy(), atol=1e-9)
    assert env.collisions == 0
    # into the block: the contact stops the agent,
    # so the closed form (which claims free motion only) is off
    env.reset(seed=1)
    env.body.position = (0.0, -0.2)
    p0 = env.agent.copy()
    for _ in range(6):
        env.step(np.array([0.0, 1.0]))
    assert env.collisions > 0
    assert env.agent[1] < p0[1] + 6 * toy_env.STEP - 0.1


def test_analytic_gradient_is_closed_form():
    g = torch.Generator().manual_seed(0)
    obs = torch.tensor(toy_env.ToyEnv().reset(seed=2)[0], dtype=torch.float64).repeat(4, 1)
    obs[2:, 2:4] = obs[2:, 0:2]  # key held: the bimodal gate stage
    a = torch.rand(4, 8, 2, generator=g, dtype=torch.float64).requires_grad_(True)
    (ga,) = torch.autograd.grad(toy_env.analytic_q(obs, a).sum(), a)
    torch.testing.assert_close(ga, toy_env.analytic_q_grad(obs, a.detach()))
    assert toy_env.stage_from_obs(obs).tolist() == [0, 0, 1, 1]


def test_demonstrator_is_multimodal_with_headroom():
    demos = toy_env.generate_demos(60, seed=1)
    success = np.mean([e["success"] for e in demos])
    assert 0.3 < success < 0.9                                   # imperfect: clear headroom for RL
    side = np.array([np.sign(e["obs"][np.argmax(e["obs"][:, 1] > 0.0), 0]) for e in demos])
    assert 0.25 < np.mean(side > 0) < 0.75                       # both ways around the block
    perfect = toy_env.generate_demos(20, seed=1,
                                     cfg=toy_env.DemoConfig(speed_low=1.0, noise_std=0.0))
    assert all(e["success"] for e in perfect)
    assert all(np.all(np.diff(e["stage"]) >= 0) for e in demos)  # stages complete in order


def _analytic_q_fn(obs, norm):
    return lambda s, a: toy_env.analytic_q(obs, torch_unact(norm, a))


def _cosines(toy_data, trained_v, stage, n_batches=32, batch=32, seed=0):
    obs, s, a = toy_data["obs"], toy_data["s"], toy_data["a"]
    pool = torch.nonzero(toy_env.stage_from_obs(obs) == stage).squeeze(1)
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n_batches):
        idx = pool[torch.randint(len(pool), (batch,), generator=g)]
        x0 = torch.randn(batch, 8, 2, generator=g)
        t = torch.rand(batch, generator=g)
        out.append(update_direction_cosine(trained_v, _analytic_q_fn(obs[idx], toy_data["norm"]),
                                           s[idx], a[idx], T=8, cfg=FlowDPGConfig(), x0=x0, t=t))
    return np.array(out)


# docs/experiments.md's measurement (seeded, so reproducible): mean +- s.e. over the 32 batches
CLAIMED_COSINE = {0: (0.791, 0.023), 1: (0.915, 0.012)}


@pytest.mark.slow
@pytest.mark.parametrize("stage,setting", [(0, "unimodal (key stage)"),
                                           (1, "multimodal (gate stage, 2 ways)")])
def test_flowdpg_direction_agrees_with_bptt_dpg(toy_data, trained_v, stage, setting):
    c = _cosines(toy_data, trained_v, stage)
    sem = c.std(ddof=1) / np.sqrt(len(c))
    print(f"\ncos(FlowDPG update, BPTT-DPG gradient), {setting}: mean {c.mean():+.3f} +- {sem:.3f} "
          f"(s.e.), {len(c)} batches")
    claimed, claimed_sem = CLAIMED_COSINE[stage]
    assert c.mean() > 3 * sem
    assert abs(c.mean() - claimed) < 4 * claimed_sem, (c.mean(), claimed, claimed_sem)


class ConstantField(torch.nn.Module):
    """v_theta(x_t, t, s) = theta for every input: the straight flow x1 = x0 + theta is exact for
    it."""

    def __init__(self, theta):
        super().__init__()
        self.theta = torch.nn.Parameter(theta.clone())

    def forward(self, x_t, t, s):
        return self.theta.expand_as(x_t)


def test_update_direction_cosine_closed_form_for_a_constant_field():
    """v = theta, x1 = x0 + theta: u_t = v_t = theta, a_hat = x1 = the ODE's output, so with B = 1
    the FlowDPG update -Delta^T dv/dtheta = -c g is a positive multiple of the BPTT-DPG gradient -g
    (cosine 1).  With B > 1 the per-sample scales c_b = alpha ||theta|| / (||g_b|| + eps) differ, so
    the cosine is cos(sum c_b g_b, sum g_b); and for data the field does not fit, the same closed
    form with g at a_hat for FlowDPG."""
    gen = torch.Generator().manual_seed(0)
    H_, A_, S_ = 4, 2, 3
    theta = torch.randn(H_, A_, generator=gen, dtype=torch.float64)
    center = torch.randn(H_, A_, generator=gen, dtype=torch.float64)
    q_fn = lambda s, a: -(a - center).pow(2).flatten(1).sum(-1)            # smooth Q = -||a - c||^2
    v, cfg = ConstantField(theta), FlowDPGConfig()
    for B_ in (1, 6):
        x0 = 1.5 * torch.randn(B_, H_, A_, generator=gen, dtype=torch.float64)
        t = torch.rand(B_, generator=gen, dtype=torch.float64)
        s = torch.randn(B_, S_, generator=gen, dtype=torch.float64)
        cos = update_direction_cosine(v, q_fn, s, x0 + theta, T=5, cfg=cfg, x0=x0, t=t)
        g = -2 * (x0 + theta - center)                                     # grad_a Q at a_hat = x1
        c = cfg.alpha * theta.norm() / (g.flatten(1).norm(dim=1) + cfg.eps)
        expected = torch.nn.functional.cosine_similarity((c.view(-1, 1, 1) * g).sum(0).flatten(),
                                                         g.sum(0).flatten(), dim=0).item()
        if B_ == 1:
            assert cos == pytest.approx(1.0, abs=1e-6)
        else:
            assert cos < 1 - 1e-3                                          # the check can fail
            assert cos == pytest.approx(expected, abs=1e-9)
    # data the field does not fit (x1 != x0 + theta): a_hat = x_t + (1 - t) theta is not x1, and
    # FlowDPG's g is taken at a_hat (Eq. qgrad), BPTT-DPG's at the ODE's output x0 + theta,
    # with c_b = alpha ||x1 - x0|| / ||g_b||
    x0, x1 = (torch.randn(6, H_, A_, generator=gen, dtype=torch.float64),
              torch.randn(6, H_, A_, generator=gen, dtype=torch.float64))
    t, s = (torch.rand(6, generator=gen, dtype=torch.float64),
            torch.randn(6, S_, generator=gen, dtype=torch.float64))
    w = (1 - t).view(-1, 1, 1)
    a_hat = (1 - w) * x1 + w * x0 + w * theta
    g_hat, g_ode = -2 * (a_hat - center), -2 * (x0 + theta - center)
    c = cfg.alpha * (x1 - x0).flatten(1).norm(dim=1) / (g_hat.flatten(1).norm(dim=1) + cfg.eps)
    expected = torch.nn.functional.cosine_similarity((c.view(-1, 1, 1) * g_hat).sum(0).flatten(),
                                                     g_ode.sum(0).flatten(), dim=0).item()
    assert (update_direction_cosine(v, q_fn, s, x1, T=5, cfg=cfg, x0=x0, t=t)
            == pytest.approx(expected, abs=1e-9))
    assert all(p.grad is None for p in v.parameters())


def _one_step_mean_q(toy_data, trained_v, lam, flip=False):
    """Mean analytical Q of ODE samples (fixed x0) before and after one SGD step (lr 0.02) of the
    actor loss at lam on one seeded batch; flip: the critic handed to the loss is -Q (the true Q is
    still what is measured)."""
    v = copy.deepcopy(trained_v)
    g = torch.Generator().manual_seed(1)
    idx = torch.randint(len(toy_data["s"]), (256,), generator=g)
    obs, s, a = toy_data["obs"][idx], toy_data["s"][idx], toy_data["a"][idx]
    q_fn = _analytic_q_fn(obs, toy_data["norm"])
    x0 = torch.randn(256, 8, 2, generator=g)

    def mean_q():
        return q_fn(s, sample_actions(v, s, 8, x0=x0)).mean().item()

    before = mean_q()
    opt = torch.optim.SGD(v.parameters(), lr=0.02)
    loss, _ = flowdpg_loss(v, (lambda s_, a_: -q_fn(s_, a_)) if flip else q_fn, s, a, lam,
                           FlowDPGConfig(), generator=g)
    opt.zero_grad()
    loss.backward()
    opt.step()
    return before, mean_q()


@pytest.mark.slow
def test_one_flowdpg_step_raises_analytic_q(toy_data, trained_v):
    """One SGD step of the FlowDPG loss raises the mean analytical Q more than the same step of BC
    (lam = 0, same batch, x0 and t); handed -Q instead, the step lowers the true Q below BC's
    step."""
    before, after = _one_step_mean_q(toy_data, trained_v, 0.5)
    before_bc, after_bc = _one_step_mean_q(toy_data, trained_v, 0.0)
    _, after_flip = _one_step_mean_q(toy_data, trained_v, 0.5, flip=True)
    print(f"\nmean analytic Q of ODE samples: {before:.4f} -> FlowDPG {after:.4f}, "
          f"BC {after_bc:.4f}, FlowDPG on -Q {after_flip:.4f}")
    assert before_bc == before
    assert after - before > after_bc - before
    assert after_flip < after_bc
