"""data.py (chunking, the time-limit rule) and rollouts.py (stage-level recovery, x0 = 0 deployment), and the
training levers of train.py (EMA of the actor, cosine learning rate, the online critic warm-up)."""
import numpy as np
import pytest
import torch

import train
from data import Normalizer, chunk_episodes
from rollouts import make_policy, stage_recovered


def _episode(L, success):
    return {"obs": np.arange(L + 1, dtype=np.float32)[:, None].repeat(3, 1), "actions": np.zeros((L, 2), np.float32),
            "stage": np.zeros(L + 1, np.int64), "progress": np.zeros(L + 1, np.float32), "success": success}


@pytest.mark.parametrize("time_in_obs", [True, False])
def test_time_limit_bootstraps_only_where_time_is_not_observed(time_in_obs):
    ch = chunk_episodes([_episode(10, success=False), _episode(10, success=True)], H=4, time_in_obs=time_in_obs)
    end = np.r_[np.zeros(6, bool), np.ones(4, bool)]                  # the last H chunks reach the episode end
    np.testing.assert_array_equal(ch["failed"], np.r_[end, np.zeros(10, bool)])     # r_fail marks the timeout
    np.testing.assert_array_equal(ch["success"], np.r_[np.zeros(10, bool), end])
    # done (no bootstrap): success always; the time limit only where time is in the observation
    np.testing.assert_array_equal(ch["done"], np.r_[end if time_in_obs else np.zeros(10, bool), end])
    assert ch["next_obs"][9, 0] == 10.0                                # o_{t+H} clipped to the last observation


def test_stage_recovered():
    e = lambda stages, d: {"stage": np.array(stages), "disturb_step": d}
    assert stage_recovered(e([0, 1, 2, 3, 2, 2, 3, 3], d=4))          # 3 undone at step 4, reached again
    assert not stage_recovered(e([0, 1, 2, 3, 2, 2, 2], d=4))
    assert not stage_recovered(e([0, 1, 2, 2, 2, 2], d=3))            # stage kept (adapt_grasp): needs one more
    assert stage_recovered(e([0, 1, 2, 2, 2, 3], d=3))


def _toy_agent(argv, method="flowdpg"):
    cfg, _ = train.parse_args(["--env", "toy", "--batch-size", "16", "--n-warmup", "0"] + argv)
    torch.manual_seed(0)
    ag = train.make_agent(cfg, 5, 2, method)
    g = torch.Generator().manual_seed(0)
    b = {"s": torch.randn(16, 5, generator=g), "a": torch.rand(16, 8, 2, generator=g) * 2 - 1,
         "r": torch.randn(16, generator=g), "s_next": torch.randn(16, 5, generator=g), "done": torch.zeros(16)}
    return cfg, ag, b


def test_ema_of_the_actor_is_what_is_deployed():
    cfg, ag, b = _toy_agent(["--ema-decay", "0.75"])
    before = [p.clone() for p in ag.actor.parameters()]
    train.update(ag, b, cfg, 1)
    for e, p, p0 in zip(ag.ema.parameters(), ag.actor.parameters(), before):
        torch.testing.assert_close(e, 0.75 * p0 + 0.25 * p)          # theta_ema <- d theta_ema + (1 - d) theta
    assert ag.policy is ag.ema and not torch.equal(next(ag.ema.parameters()), next(ag.actor.parameters()))
    _, ag_plain, _ = _toy_agent([])
    assert ag_plain.ema is None and ag_plain.policy is ag_plain.actor


def test_cosine_learning_rate_and_online_scale():
    cfg, _, _ = _toy_agent(["--lr-schedule", "cosine", "--online-lr-scale", "0.5"])
    f = lambda k, online=False: train.lr_factor(cfg, k, 100, online)
    assert f(1) == 1.0 and f(51) == pytest.approx(0.5) and f(100) < 1e-3 and f(51, True) == pytest.approx(0.25)
    const, _, _ = _toy_agent([])
    assert train.lr_factor(const, 77, 100, False) == 1.0


def test_critic_warmup_step_leaves_the_actor_alone():
    cfg, ag, b = _toy_agent([])
    actor0, q0 = [p.clone() for p in ag.actor.parameters()], [p.clone() for p in ag.head.q1.parameters()]
    m = train.update(ag, b, cfg, 1, actor=False)
    assert "actor/loss" not in m and "critic/q_loss" in m
    assert all(torch.equal(p, p0) for p, p0 in zip(ag.actor.parameters(), actor0))
    assert any(not torch.equal(p, p0) for p, p0 in zip(ag.head.q1.parameters(), q0))


def test_x0_zero_deployment_is_deterministic():
    cfg, ag, _ = _toy_agent(["--x0-zero"])
    norm = Normalizer(np.zeros(5, np.float32), np.ones(5, np.float32), -np.ones(2, np.float32), np.ones(2, np.float32))
    obs = np.random.default_rng(0).uniform(-1, 1, (4, 5)).astype(np.float32)
    a1 = make_policy(ag.actor, norm, cfg, torch.Generator().manual_seed(1))(obs)
    a2 = make_policy(ag.actor, norm, cfg, torch.Generator().manual_seed(2))(obs)
    np.testing.assert_array_equal(a1, a2)
    noisy, _ = train.parse_args(["--env", "toy"])
    b1 = make_policy(ag.actor, norm, noisy, torch.Generator().manual_seed(1))(obs)
    b2 = make_policy(ag.actor, norm, noisy, torch.Generator().manual_seed(2))(obs)
    assert not np.array_equal(b1, b2)


@pytest.mark.parametrize("explore_x0", [True, False])
def test_online_collection_draws_x0_unless_no_explore_x0(explore_x0):
    cfg, ag, _ = _toy_agent(["--x0-zero", "--explore-x0" if explore_x0 else "--no-explore-x0"])
    norm = Normalizer(np.zeros(5, np.float32), np.ones(5, np.float32), -np.ones(2, np.float32), np.ones(2, np.float32))
    obs = np.random.default_rng(0).uniform(-1, 1, (4, 5)).astype(np.float32)
    a1, a2 = (make_policy(ag.actor, norm, cfg, torch.Generator().manual_seed(i), explore=True)(obs) for i in (1, 2))
    deployed = make_policy(ag.actor, norm, cfg, torch.Generator().manual_seed(3))(obs)
    assert np.array_equal(a1, a2) == (not explore_x0)      # a draw each time, or the deployment's x0 = 0 solve
    assert np.array_equal(a1, deployed) == (not explore_x0)


def test_observation_clip_bounds_z_scores_and_is_saved(tmp_path):
    """Normalizer.clip (--obs-clip): 0 leaves the z-scores alone, c > 0 clips them to [-c, c] and changes
    nothing inside; the clip travels with a saved policy."""
    from checkpoints import load_policy, save_policy
    eps = [_episode(5, True)]
    n0, n3 = Normalizer.fit(eps), Normalizer.fit(eps, clip=3.0)
    o = np.array([[2.5, 100.0, -1e4]], np.float32)
    z = n0.obs(o)
    assert z.max() > 3 and z.min() < -3
    np.testing.assert_allclose(n3.obs(o), np.clip(z, -3, 3))
    inside = n0.obs_mean[None] + 0.5 * n0.obs_std[None]
    np.testing.assert_array_equal(n3.obs(inside), n0.obs(inside))
    cfg = train.Config(horizon=2, dit_dim=8, dit_depth=1, dit_heads=2, critic_hidden=8, obs_clip=3.0)
    path = str(tmp_path / "policy_bc_offline.pt")
    save_policy(path, train.make_agent(cfg, 3, 2, "bc"), n3, cfg, {})
    assert load_policy(path)[1].clip == 3.0


@pytest.mark.parametrize("ratio,n_on", [(0.5, 4), (0.25, 2), (0.0, 0), (1.0, 8)])
def test_online_batch_ratio(ratio, n_on):
    """train.mixed_batch: offline all rows from D_off; online, the share --online-ratio from D_on (0.5 is the
    paper's 1:1: D_off's half first, then D_on's, from the same generator)."""
    off = {"s": torch.zeros(50, 1)}
    on = {"s": torch.ones(30, 1)}
    b = train.mixed_batch(off, on, 8, ratio, torch.Generator().manual_seed(0))
    assert b["s"].shape == (8, 1) and int(b["s"].sum()) == n_on
    assert int(train.mixed_batch(off, None, 8, ratio, torch.Generator().manual_seed(0))["s"].sum()) == 0
    if ratio == 0.5:
        g, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        off2 = {"s": torch.arange(50.0)[:, None]}
        on2 = {"s": 100 + torch.arange(30.0)[:, None]}
        expected = torch.cat([off2["s"][torch.randint(50, (4,), generator=g2)],
                              on2["s"][torch.randint(30, (4,), generator=g2)]])
        assert torch.equal(train.mixed_batch(off2, on2, 8, 0.5, g)["s"], expected)
