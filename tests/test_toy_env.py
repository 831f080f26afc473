"""toy_env.py: API, pymunk vs the closed form, the demonstrator, and the gradient checks on the analytical Q."""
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
    assert env.action_space.shape == (2,) and info["stage"] == 0 and info["stage_flags"].shape == (3,)
    o, r, term, trunc, info = env.step(np.array([0.0, 5.0]))        # out of range: clipped to |a| <= 1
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
    a = rng.uniform(-1, 1, (8, 2)) * [1.0, 0.3] + [0.0, 0.5]          # free motion upward, away from walls
    for ak in a:
        env.step(ak)
    closed = toy_env.chunk_end_position(torch.tensor(o[None, :2], dtype=torch.float64), torch.tensor(a[None]))
    np.testing.assert_allclose(env.agent, closed[0].numpy(), atol=1e-9)
    assert env.collisions == 0
    # into the block: the contact stops the agent, so the closed form (which claims free motion only) is off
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
    obs[2:, 2:4] = obs[2:, 0:2]                                      # key held: the bimodal gate stage
    a = torch.rand(4, 8, 2, generator=g, dtype=torch.float64).requires_grad_(True)
    (ga,) = torch.autograd.grad(toy_env.analytic_q(obs, a).sum(), a)
    torch.testing.assert_close(ga, toy_env.analytic_q_grad(obs, a.detach()))
    assert toy_env.stage_from_obs(obs).tolist() == [0, 0, 1, 1]


def test_demonstrator_is_multimodal_with_headroom():
    demos = toy_env.generate_demos(60, seed=1)
    success = np.mean([e["success"] for e in demos])
    assert 0.3 < success < 0.9                                       # imperfect: clear headroom for RL
    side = np.array([np.sign(e["obs"][np.argmax(e["obs"][:, 1] > 0.0), 0]) for e in demos])
    assert 0.25 < np.mean(side > 0) < 0.75                            # both ways around the block
    perfect = toy_env.generate_demos(20, seed=1, cfg=toy_env.DemoConfig(speed_low=1.0, noise_std=0.0))
    assert all(e["success"] for e in perfect)
    assert all(np.all(np.diff(e["stage"]) >= 0) for e in demos)       # stages complete in order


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
        out.append(update_direction_cosine(trained_v, _analytic_q_fn(obs[idx], toy_data["norm"]), s[idx], a[idx],
                                           T=8, cfg=FlowDPGConfig(), x0=x0, t=t))
    return np.array(out)


@pytest.mark.slow
@pytest.mark.parametrize("stage,setting", [(0, "unimodal (key stage)"), (1, "multimodal (gate stage, 2 ways)")])
def test_flowdpg_direction_agrees_with_bptt_dpg(toy_data, trained_v, stage, setting):
    c = _cosines(toy_data, trained_v, stage)
    sem = c.std(ddof=1) / np.sqrt(len(c))
    print(f"\ncos(FlowDPG update, BPTT-DPG gradient), {setting}: mean {c.mean():+.3f} +- {sem:.3f} (s.e.), "
          f"{len(c)} batches")
    assert c.mean() > 3 * sem


@pytest.mark.slow
def test_one_flowdpg_step_raises_analytic_q(toy_data, trained_v):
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
    loss, _ = flowdpg_loss(v, q_fn, s, a, 0.5, FlowDPGConfig(), generator=g)
    opt.zero_grad()
    loss.backward()
    opt.step()
    after = mean_q()
    print(f"\nmean analytic Q of ODE samples: {before:.4f} -> {after:.4f}")
    assert after > before
