"""sarm.py (stage accuracy, Eq. chunkreward term by term) and dit.py (shapes, zero init, seeded
sampler)."""
import numpy as np
import pytest
import torch

import toy_env
from dit import DiTConfig, VelocityField, euler_integrate, sample_actions
from sarm import RewardConfig, SARMConfig, chunk_reward, train_sarm


@pytest.mark.slow
def test_sarm_learns_toy_stages():
    demos = toy_env.generate_demos(40, seed=11)
    obs = np.concatenate([e["obs"] for e in demos])
    z = np.concatenate([e["stage"] for e in demos])
    phi = np.concatenate([e["progress"] for e in demos])
    model, m = train_sarm(obs, z, phi, 3, SARMConfig(steps=800), seed=0, log=lambda *_: None)
    assert m["sarm/stage_acc"] > 0.95 and m["sarm/progress_mae"] < 0.05
    # on fresh episodes too
    fresh = toy_env.generate_demos(10, seed=12)
    zp, pp = model.predict(torch.tensor(np.concatenate([e["obs"] for e in fresh])))
    assert (zp.numpy() == np.concatenate([e["stage"] for e in fresh])).mean() > 0.95
    assert not any(p.requires_grad for p in model.parameters())        # frozen


def test_chunk_reward_term_by_term_and_switches():
    phi_t, phi_tH = np.array([0.1, 0.5, 0.9]), np.array([0.3, 0.4, 1.0])
    z_t, z_tH = np.array([0, 1, 2]), np.array([1, 1, 3])
    succ, fail = np.array([False, False, True]), np.array([False, True, False])
    cfg = RewardConfig()
    r, t = chunk_reward(phi_t, phi_tH, z_t, z_tH, succ, fail, cfg)
    np.testing.assert_allclose(t["progress"], [0.2, -0.1, 0.1])
    np.testing.assert_allclose(t["stage"], [1.0, 0.0, 1.0])
    np.testing.assert_allclose(t["terminal"], [0.0, -1.0, 5.0])
    np.testing.assert_allclose(r, [1.2, -1.1, 6.1], rtol=1e-6)
    for switch, term in (("use_progress", "progress"), ("use_stage", "stage"),
                         ("use_terminal", "terminal")):
        r2, t2 = chunk_reward(phi_t, phi_tH, z_t, z_tH, succ, fail, RewardConfig(**{switch: False}))
        np.testing.assert_allclose(t2[term], 0.0)
        np.testing.assert_allclose(r2, r - t[term], rtol=1e-6)
    r3, _ = chunk_reward(phi_t, phi_tH, z_t, z_tH, succ, fail,
                         RewardConfig(beta_stage=2.5, r_success=7, r_fail=-3))
    np.testing.assert_allclose(r3, [0.2 + 2.5, -0.1 - 3, 0.1 + 2.5 + 7], rtol=1e-6)
    with pytest.raises(ValueError, match="same shape"):
        chunk_reward(phi_t, phi_tH[:2], z_t, z_tH, succ, fail, cfg)


CFG = DiTConfig(horizon=6, action_dim=3, state_dim=4, dim=32, depth=2, heads=4)


def test_dit_shapes_and_zero_output_at_init():
    v = VelocityField(CFG)
    x, t, s = torch.randn(5, 6, 3), torch.rand(5), torch.randn(5, 4)
    out = v(x, t, s)
    assert out.shape == (5, 6, 3)
    assert torch.count_nonzero(out) == 0
    out.sum().backward()  # the zero-init output layer still gets a gradient
    assert v.final.linear.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="divisible"):
        DiTConfig(dim=30, heads=4)


def test_dit_output_depends_on_t_and_on_s():
    """With the zero-initialised layers (adaLN-Zero and the output projection) moved off zero, v
    changes when t alone changes and when s alone changes, in every sample, through the blocks as
    well as the final layer."""
    torch.manual_seed(3)
    v = VelocityField(CFG)
    zero_init = [*(b.adaLN_modulation[-1] for b in v.blocks), v.final.adaLN_modulation[-1],
                 v.final.linear]
    with torch.no_grad():
        for m in zero_init:
            for p in m.parameters():
                p.normal_(0.0, 0.2)
    g = torch.Generator().manual_seed(0)
    x, s, s2 = (torch.randn(5, 6, 3, generator=g), torch.randn(5, 4, generator=g),
                torch.randn(5, 4, generator=g))
    t, t2 = torch.full((5,), 0.2), torch.full((5,), 0.7)
    with torch.no_grad():
        out = v(x, t, s)
        diff = lambda y: (y - out).flatten(1).abs().max(1).values.tolist()      # per sample
        torch.testing.assert_close(v(x, t, s), out, rtol=0, atol=0)
        for what, y in (("t", v(x, t2, s)), ("s", v(x, t, s2)), ("x_t", v(x + 0.5, t, s))):
            assert min(diff(y)) > 1e-2, f"v does not change with {what} alone: {diff(y)}"
        # per sample: changing sample 0's t or s leaves the others' outputs untouched
        t3, s3 = t.clone(), s.clone()
        t3[0], s3[0] = 0.9, s2[0]
        for what, y in (("t", v(x, t3, s)), ("s", v(x, t, s3))):
            assert diff(y)[0] > 1e-2, f"v_0 does not change with {what}_0: {diff(y)}"
            torch.testing.assert_close(y[1:], out[1:])
        # the conditioning reaches the blocks too, not only the final layer: with the final layer's
        # modulation zeroed again, t and s still change v
        final_mod = v.final.adaLN_modulation[-1]
        final_mod.weight.zero_()
        final_mod.bias.zero_()
        out = v(x, t, s)
        for what, y in (("t", v(x, t2, s)), ("s", v(x, t, s2))):
            assert min(diff(y)) > 1e-2, f"the blocks do not see {what}: {diff(y)}"


def test_sampler_deterministic_under_seed_and_is_euler():
    torch.manual_seed(0)
    v = VelocityField(CFG)
    with torch.no_grad():
        for p in v.parameters():
            p.add_(0.1 * torch.randn_like(p))
    s = torch.randn(5, 4)
    a1 = sample_actions(v, s, 4, generator=torch.Generator().manual_seed(7))
    a2 = sample_actions(v, s, 4, generator=torch.Generator().manual_seed(7))
    a3 = sample_actions(v, s, 4, generator=torch.Generator().manual_seed(8))
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    assert (a1 - a3).abs().max() > 1e-3
    x0 = torch.randn(5, 6, 3, generator=torch.Generator().manual_seed(7))
    x = x0.clone()
    with torch.no_grad():
        for i in range(4):                                  # x_{i+1} = x_i + (1/T) v(x_i, i/T, s)
            x = x + 0.25 * v(x, torch.full((5,), i / 4), s)
    torch.testing.assert_close(a1, x)
    torch.testing.assert_close(euler_integrate(v, s, x0, 4).detach(), x)
    with pytest.raises(ValueError, match="positive"):
        sample_actions(v, s, 0)
