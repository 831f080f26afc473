"""data.py (chunking, the time-limit rule) and rollouts.py (stage-level recovery, x0 = 0
deployment), and the training levers of train.py (EMA of the actor, cosine learning rate, the online
critic warm-up)."""
import numpy as np
import pytest
import torch

import train
from data import Normalizer, chunk_episodes
from rollouts import make_policy, stage_recovered


def _episode(L, success):
    return {"obs": np.arange(L + 1, dtype=np.float32)[:, None].repeat(3, 1),
            "actions": np.zeros((L, 2), np.float32), "stage": np.zeros(L + 1, np.int64),
            "progress": np.zeros(L + 1, np.float32), "success": success}


@pytest.mark.parametrize("time_in_obs", [True, False])
def test_time_limit_bootstraps_only_where_time_is_not_observed(time_in_obs):
    ch = chunk_episodes([_episode(10, success=False), _episode(10, success=True)], H=4,
                        time_in_obs=time_in_obs)
    end = np.r_[np.zeros(6, bool), np.ones(4, bool)]  # the last H chunks reach the episode end
    # r_fail marks the timeout
    np.testing.assert_array_equal(ch["failed"], np.r_[end, np.zeros(10, bool)])
    np.testing.assert_array_equal(ch["success"], np.r_[np.zeros(10, bool), end])
    # done (no bootstrap): success always; the time limit only where time is in the observation
    np.testing.assert_array_equal(ch["done"],
                                  np.r_[end if time_in_obs else np.zeros(10, bool), end])
    assert ch["next_obs"][9, 0] == 10.0               # o_{t+H} clipped to the last observation


def test_chunks_pad_with_the_last_action_and_clip_the_next_observation():
    """Distinct actions: chunk t holds a_t .. a_{t+H-1}, the rows past the episode's end repeat its
    last action a_{L-1}, and o_{t+H} is o_min(t+H, L), the last observation once the chunk reaches
    the end."""
    L, H = 7, 4
    e = _episode(L, success=True)
    e["actions"] = np.stack([np.arange(L) + 1.0,
                             -10.0 * (np.arange(L) + 1)], 1).astype(np.float32)
    e["obs"] = np.stack([np.arange(L + 1) * 2.0, np.arange(L + 1) ** 2,
                         -np.arange(L + 1.0)], 1).astype(np.float32)
    e["stage"], e["progress"] = np.arange(L + 1), np.linspace(0, 1, L + 1).astype(np.float32)
    ch = chunk_episodes([e], H)
    assert ch["actions"].shape == (L, H, 2)
    for t in range(L):
        for k in range(H):
            expected = e["actions"][t + k] if t + k < L else e["actions"][L - 1]
            np.testing.assert_array_equal(ch["actions"][t, k], expected)
        np.testing.assert_array_equal(ch["obs"][t], e["obs"][t])
        np.testing.assert_array_equal(ch["next_obs"][t], e["obs"][min(t + H, L)])
        assert (ch["z_next"][t] == min(t + H, L)
                and ch["phi_next"][t] == e["progress"][min(t + H, L)])
    # the last chunk: all padding
    np.testing.assert_array_equal(ch["actions"][L - 1], np.repeat(e["actions"][L - 1:], H, 0))
    np.testing.assert_array_equal(ch["next_obs"][L - H:], np.repeat(e["obs"][L:], H, 0))


class StubSARM:
    """A reward model with known predictions: z(o) = round(o_0) mod 3, phi(o) = sigmoid(o_1) (unlike
    the chunks' privileged labels, which _episode sets to 0)."""

    def predict(self, obs):
        obs = torch.as_tensor(obs)
        return torch.round(obs[:, 0]).long() % 3, torch.sigmoid(obs[:, 1])


def _stub_episode(L, seed, success, unstable=False):
    rng = np.random.default_rng(seed)
    e = _episode(L, success)
    e["obs"] = rng.normal(0, 2, (L + 1, 3)).astype(np.float32)
    e["actions"] = rng.uniform(-2, 3, (L, 2)).astype(np.float32)
    e["unstable"] = unstable
    return e


def test_label_rewards_with_a_sarm_is_eq_chunkreward_of_its_predictions():
    from data import label_rewards
    from sarm import RewardConfig, chunk_reward
    ch = chunk_episodes([_stub_episode(9, 0, True), _stub_episode(6, 1, False)], H=3)
    sarm, rcfg = StubSARM(), RewardConfig()
    z, phi = (x.numpy() for x in sarm.predict(ch["obs"]))
    zn, phin = (x.numpy() for x in sarm.predict(ch["next_obs"]))
    assert (zn > z).any() and (zn <= z).any() and ch["success"].any() and ch["failed"].any()
    lab = label_rewards(ch, sarm, rcfg)
    r, _ = chunk_reward(phi, phin, z, zn, ch["success"], ch["failed"], rcfg)
    np.testing.assert_allclose(lab["r"], r, rtol=1e-6)
    np.testing.assert_allclose(lab["phi"], phi)
    np.testing.assert_allclose(lab["phi_next"], phin)
    # by hand, term by term: progress + beta_stage * 1[z' > z] + r_success / r_fail at episode end
    hand = phin - phi + 1.0 * (zn > z) + 5.0 * ch["success"] - 1.0 * ch["failed"]
    np.testing.assert_allclose(lab["r"], hand, rtol=1e-5, atol=1e-6)
    oracle = label_rewards(ch, sarm, rcfg, oracle=True)          # the privileged labels differ
    assert not np.allclose(oracle["r"], lab["r"])


def test_add_episodes_drops_unstable_rollouts_and_keeps_the_others():
    from data import add_episodes, label_rewards, to_tensors
    from sarm import RewardConfig
    eps = [_stub_episode(5, 0, True), _stub_episode(6, 1, False, unstable=True),
           _stub_episode(4, 2, False)]
    norm = Normalizer.fit(eps)
    sarm, rcfg, spec = StubSARM(), RewardConfig(), {"time_in_obs": True}
    buf, m = add_episodes(None, eps, 3, spec, sarm, rcfg, norm, False, "cpu", "test")
    kept = [eps[0], eps[2]]
    ch = chunk_episodes(kept, 3, True)
    expected = to_tensors(ch, label_rewards(ch, sarm, rcfg), norm, "cpu")
    assert len(buf["s"]) == 5 + 4
    assert set(buf) == set(expected)
    for k in expected:
        torch.testing.assert_close(buf[k], expected[k])
    z_hat = sarm.predict(np.concatenate([e["obs"] for e in kept]))[0].numpy()
    # _episode's stage is 0
    assert m["sarm/don_stage_acc"] == pytest.approx(float((z_hat == 0).mean()))
    # appended
    more, _ = add_episodes(buf, eps[2:], 3, spec, sarm, rcfg, norm, False, "cpu", "test")
    assert len(more["s"]) == 9 + 4 and torch.equal(more["s"][:9], buf["s"])
    # all unstable
    same, m2 = add_episodes(buf, eps[1:2], 3, spec, sarm, rcfg, norm, False, "cpu", "test")
    assert same is buf and m2 == {}


def test_normalizer_round_trip_z_scores_and_std_floor():
    from data import STD_FLOOR
    rng = np.random.default_rng(0)
    eps = []
    for k in range(3):
        e = _stub_episode(20, k, True)
        e["obs"][:, 1] = 0.25                                  # a dimension that never moves
        e["obs"][:, 2] = 5.0 + 1e-4 * rng.standard_normal(21)  # one that barely moves
        eps.append(e)
    norm = Normalizer.fit(eps)
    obs = np.concatenate([e["obs"] for e in eps])
    act = np.concatenate([e["actions"] for e in eps])
    z = norm.obs(obs)
    np.testing.assert_allclose(z[:, 0].mean(), 0.0, atol=1e-5)
    np.testing.assert_allclose(z[:, 0].std(), 1.0, rtol=1e-4)  # std 2: z-scores of mean 0, std 1
    np.testing.assert_allclose(norm.obs_std[1:], STD_FLOOR)    # the floor, not 0 or 1e-4
    np.testing.assert_allclose(z[:, 1], 0.0, atol=1e-6)
    assert np.abs(z[:, 2]).max() < 0.1                         # 1e-4 wobble stays a small z-score
    high = Normalizer.fit(eps, floor=0.5)                       # --std-floor 0.5
    np.testing.assert_allclose(high.obs_std[1:], 0.5)
    np.testing.assert_allclose(high.obs_std[0], norm.obs_std[0])  # std 2 stays above it
    a01 = norm.act(act)
    np.testing.assert_allclose(a01.min(0), -1.0, atol=1e-6)
    np.testing.assert_allclose(a01.max(0), 1.0, atol=1e-6)
    np.testing.assert_allclose(norm.unact(a01), act, atol=1e-5)
    a = rng.uniform(-1, 1, (7, 2))
    np.testing.assert_allclose(norm.act(norm.unact(a)), a, atol=1e-6)


def test_stage_recovered():
    e = lambda stages, d: {"stage": np.array(stages), "disturb_step": d}
    assert stage_recovered(e([0, 1, 2, 3, 2, 2, 3, 3], d=4))  # 3 undone at step 4, reached again
    assert not stage_recovered(e([0, 1, 2, 3, 2, 2, 2], d=4))
    # stage kept (adapt_grasp): needs one more
    assert not stage_recovered(e([0, 1, 2, 2, 2, 2], d=3))
    assert stage_recovered(e([0, 1, 2, 2, 2, 3], d=3))


def _toy_agent(argv, method="flowdpg"):
    cfg, _ = train.parse_args(["--env", "toy", "--batch-size", "16", "--n-warmup", "0"] + argv)
    torch.manual_seed(0)
    ag = train.make_agent(cfg, 5, 2, method)
    g = torch.Generator().manual_seed(0)
    b = {"s": torch.randn(16, 5, generator=g), "a": torch.rand(16, 8, 2, generator=g) * 2 - 1,
         "r": torch.randn(16, generator=g), "s_next": torch.randn(16, 5, generator=g),
         "done": torch.zeros(16)}
    return cfg, ag, b


def test_ema_of_the_actor_is_what_is_deployed():
    cfg, ag, b = _toy_agent(["--ema-decay", "0.75"])
    before = [p.clone() for p in ag.actor.parameters()]
    train.update(ag, b, cfg, 1)
    for e, p, p0 in zip(ag.ema.parameters(), ag.actor.parameters(), before):
        # theta_ema <- d theta_ema + (1 - d) theta
        torch.testing.assert_close(e, 0.75 * p0 + 0.25 * p)
    assert ag.policy is ag.ema and not torch.equal(next(ag.ema.parameters()),
                                                   next(ag.actor.parameters()))
    _, ag_plain, _ = _toy_agent([])
    assert ag_plain.ema is None and ag_plain.policy is ag_plain.actor


def test_cosine_learning_rate_and_online_scale():
    cfg, _, _ = _toy_agent(["--lr-schedule", "cosine", "--online-lr-scale", "0.5"])
    f = lambda k, online=False: train.lr_factor(cfg, k, 100, online)
    assert (f(1) == 1.0 and f(51) == pytest.approx(0.5) and f(100) < 1e-3
            and f(51, True) == pytest.approx(0.25))
    const, _, _ = _toy_agent([])
    assert train.lr_factor(const, 77, 100, False) == 1.0


def test_critic_warmup_step_leaves_the_actor_alone():
    cfg, ag, b = _toy_agent([])
    actor0, q0 = ([p.clone() for p in ag.actor.parameters()],
                  [p.clone() for p in ag.critic.q1.parameters()])
    m = train.update(ag, b, cfg, 1, actor=False)
    assert "actor/loss" not in m and "critic/q_loss" in m
    assert all(torch.equal(p, p0) for p, p0 in zip(ag.actor.parameters(), actor0))
    assert any(not torch.equal(p, p0) for p, p0 in zip(ag.critic.q1.parameters(), q0))


def test_x0_zero_deployment_is_deterministic():
    cfg, ag, _ = _toy_agent(["--x0-zero"])
    norm = Normalizer(np.zeros(5, np.float32), np.ones(5, np.float32), -np.ones(2, np.float32),
                      np.ones(2, np.float32))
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
    norm = Normalizer(np.zeros(5, np.float32), np.ones(5, np.float32), -np.ones(2, np.float32),
                      np.ones(2, np.float32))
    obs = np.random.default_rng(0).uniform(-1, 1, (4, 5)).astype(np.float32)
    a1, a2 = (make_policy(ag.actor, norm, cfg, torch.Generator().manual_seed(i), explore=True)(obs)
              for i in (1, 2))
    deployed = make_policy(ag.actor, norm, cfg, torch.Generator().manual_seed(3))(obs)
    # a draw each time, or the deployment's x0 = 0 solve
    assert np.array_equal(a1, a2) == (not explore_x0)
    assert np.array_equal(a1, deployed) == (not explore_x0)


def test_observation_clip_bounds_z_scores_and_is_saved(tmp_path):
    """Normalizer.clip (--obs-clip): 0 leaves the z-scores alone, c > 0 clips them to [-c, c] and
    changes nothing inside; the clip travels with a saved policy."""
    from checkpoints import load_policy, save_policy
    eps = [_episode(5, True)]
    n0, n3 = Normalizer.fit(eps), Normalizer.fit(eps, clip=3.0)
    o = np.array([[2.5, 100.0, -1e4]], np.float32)
    z = n0.obs(o)
    assert z.max() > 3 and z.min() < -3
    np.testing.assert_allclose(n3.obs(o), np.clip(z, -3, 3))
    inside = n0.obs_mean[None] + 0.5 * n0.obs_std[None]
    np.testing.assert_array_equal(n3.obs(inside), n0.obs(inside))
    cfg = train.Config(horizon=2, dit_dim=8, dit_depth=1, dit_heads=2, critic_hidden=8,
                       obs_clip=3.0)
    path = str(tmp_path / "policy_bc_offline.pt")
    save_policy(path, train.make_agent(cfg, 3, 2, "bc"), n3, cfg, {})
    assert load_policy(path)[1].clip == 3.0


@pytest.mark.parametrize("ratio,n_on", [(0.5, 4), (0.25, 2), (0.0, 0), (1.0, 8)])
def test_online_batch_ratio(ratio, n_on):
    """train.mixed_batch: offline all rows from D_off; online, the share --online-ratio from D_on
    (0.5 is the paper's 1:1: D_off's half first, then D_on's, from the same generator)."""
    off = {"s": torch.zeros(50, 1)}
    on = {"s": torch.ones(30, 1)}
    b = train.mixed_batch(off, on, 8, ratio, torch.Generator().manual_seed(0))
    assert b["s"].shape == (8, 1) and int(b["s"].sum()) == n_on
    assert int(train.mixed_batch(off, None, 8, ratio,
                                 torch.Generator().manual_seed(0))["s"].sum()) == 0
    if ratio == 0.5:
        g, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        off2 = {"s": torch.arange(50.0)[:, None]}
        on2 = {"s": 100 + torch.arange(30.0)[:, None]}
        expected = torch.cat([off2["s"][torch.randint(50, (4,), generator=g2)],
                              on2["s"][torch.randint(30, (4,), generator=g2)]])
        assert torch.equal(train.mixed_batch(off2, on2, 8, 0.5, g)["s"], expected)


@pytest.mark.parametrize("online_execute", [-1, 0, 2])
def test_online_execute_sets_the_collected_chunk_length(online_execute):
    """--online-execute: the online collection runs that many actions of each chunk
    (0: all H; -1: --execute's), the deployment keeps --execute."""
    cfg, ag, _ = _toy_agent(["--execute", "3", "--online-execute", str(online_execute)])
    norm = Normalizer(np.zeros(5, np.float32), np.ones(5, np.float32), -np.ones(2, np.float32),
                      np.ones(2, np.float32))
    obs = np.zeros((2, 5), np.float32)
    explore = make_policy(ag.actor, norm, cfg, torch.Generator().manual_seed(1), explore=True)(obs)
    deployed = make_policy(ag.actor, norm, cfg, torch.Generator().manual_seed(1))(obs)
    assert (explore.shape[1] == {-1: 3, 0: cfg.horizon, 2: 2}[online_execute]
            and deployed.shape[1] == 3)


def test_plans_only_keeps_one_chunk_per_executed_flow_sample():
    """chunk_episodes(plans_only=True): only the steps at which a chunk was sampled (rollout's
    plan_starts), each chunk its own executed actions; the default keeps every step."""
    L, H = 10, 4
    e = _episode(L, success=False)
    e["actions"] = np.arange(2 * L, dtype=np.float32).reshape(L, 2)
    e["plan_starts"] = [0, 4, 8]
    ch = chunk_episodes([e], H, time_in_obs=False, plans_only=True)
    np.testing.assert_array_equal(ch["obs"][:, 0], [0, 4, 8])
    np.testing.assert_array_equal(ch["actions"][1], e["actions"][4:8])
    np.testing.assert_array_equal(ch["next_obs"][:, 0], [4, 8, 10])
    assert len(chunk_episodes([e], H, time_in_obs=False)["obs"]) == L


def test_rollout_records_its_plan_starts():
    """rollout's plan_starts are the steps at which the policy was called: every `execute` steps."""
    from data import env_spec
    from rollouts import rollout
    cfg, _, _ = _toy_agent([])
    calls = []

    def policy(obs):
        calls.append(len(obs))
        return np.zeros((len(obs), 3, 2), np.float32)

    ep = rollout(env_spec(cfg), policy, [0])[0]
    assert (ep["plan_starts"] == list(range(0, len(ep["actions"]), 3))
            and len(calls) == len(ep["plan_starts"]))


def test_deploy_check_stalls_counts_still_steps_in_the_stage_a_failed_episode_ends_in():
    from tools.deploy_check import STILL, stalls
    moving, still = np.full(10, 0.5, np.float32), np.zeros(10, np.float32)
    # 10 steps of 10 action entries
    a = np.stack([moving] * 4 + [still] * 3 + [moving] + [still] * 2)
    e = {"success": False, "stage": np.array([0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1]), "actions": a}
    ok = dict(e, success=True)
    names = ["first", "second"]
    assert stalls([e, ok], "airpods", names) == {"second": (1, 5 / 7)}  # stage 1: 7 steps, 5 still
    a2 = a.copy()
    a2[:, [3, 4, 8, 9]] = 1.0  # yaw and grippers do not count
    assert stalls([dict(e, actions=a2)], "airpods", names) == {"second": (1, 5 / 7)}
    assert STILL > 0
