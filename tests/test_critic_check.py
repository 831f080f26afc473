"""tools/airpods_critic_check.steered_sampler, check (e): the deployed chunk shifted along grad_a Q
by Eq. (adaptive); tools/sarm_check's stage accuracy."""
import numpy as np
import torch
import torch.nn as nn

from dit import DiTConfig, VelocityField, sample_actions
from iql import IQLConfig, ValueHead
from tools.airpods_critic_check import steered_sampler

B, H, A, S, T = 4, 3, 10, 6, 4


def test_steered_chunk_moves_along_the_critic_gradient_by_c_times_the_chunk_norm():
    torch.manual_seed(0)
    actor = VelocityField(DiTConfig(horizon=H, action_dim=A, state_dim=S, dim=32, depth=1,
                                    heads=2)).eval()
    with torch.no_grad():  # its zero-initialised output layers give v = 0
        for p in actor.parameters():
            p.add_(0.1 * torch.randn_like(p))
    head = ValueHead(S, H * A, IQLConfig(hidden=8, layers=1))
    head.q1 = head.q2 = nn.Linear(S + H * A, 1)  # linear critic: grad_a Q is its action weights
    w = head.q1.weight[0, S:].detach().view(H, A)
    s, x0 = torch.randn(B, S), torch.randn(B, H, A)
    plain = sample_actions(actor, s, T, x0=x0)
    assert (plain - x0).flatten(1).norm(dim=1).min() > 0.1
    # c = 0: the policy
    torch.testing.assert_close(steered_sampler(actor, head, T, 0.0, 1e-6)(s, x0), plain)
    d = steered_sampler(actor, head, T, 0.1, 1e-6)(s, x0) - plain
    norm = lambda x: x.flatten(1).norm(dim=1)
    torch.testing.assert_close(norm(d), 0.1 * norm(plain - x0), rtol=1e-4, atol=1e-6)
    cos = torch.nn.functional.cosine_similarity(d.flatten(1), w.flatten().expand(B, -1), dim=1)
    torch.testing.assert_close(cos, torch.ones(B), rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        assert (head.q_min(s, plain + d) > head.q_min(s, plain)).all()
    # right arm x, y, z only
    d = steered_sampler(actor, head, T, 0.1, 1e-6, dims=(5, 6, 7))(s, x0) - plain
    assert d[:, :, [0, 1, 2, 3, 4, 8, 9]].abs().max() == 0 and (d[:, :, 5:8].abs() > 0).all()
    torch.testing.assert_close(norm(d), 0.1 * norm(plain - x0), rtol=1e-4, atol=1e-6)


def test_labelled_demos_replay_d_off_and_label_the_attempts(tmp_path):
    """labelled_demos re-runs the run's demonstrator: on D_off's own seeds it gives D_off's episodes
    exactly (data.airpods_demo_episodes), with one label row per step; a dataset it does not
    reproduce is refused."""
    import types

    import numpy as np
    import pytest

    import data
    from tools.airpods_critic_check import KEYS, labelled_demos
    cfg = types.SimpleNamespace(task="easy", demonstrators="mixed", operator_mix="1,1,1",
                                demo_noise=1.0, obs="state")
    own = data.airpods_demo_episodes(2, 0, str(tmp_path), "easy", demonstrators="mixed")
    eps, lab, vec = labelled_demos(cfg, [0, 1], check=own)
    for e, d in zip(eps, own):
        assert e["operator"] == d["operator"] and e["success"] == d["success"]
        for k in ("obs", "actions", "stage", "progress"):
            np.testing.assert_array_equal(e[k], d[k])
    n = sum(len(d["actions"]) for d in own)
    assert lab.shape == (n, 3) and vec.shape == (n, 3)
    assert set(np.unique(lab[:, 0])) <= set(range(-1, len(KEYS))) and (lab[:, 0] >= 0).any()
    # every labelled attempt is one serial number with one outcome;
    # vec is set exactly while a pod is held
    for s in np.unique(lab[lab[:, 0] >= 0, 2]):
        assert len(np.unique(lab[lab[:, 2] == s, 1])) == 1
    assert np.isfinite(vec).all(1).any() and np.isnan(vec).all(1).any()
    bad = [dict(own[0], actions=own[0]["actions"] + 1e-3), own[1]]
    with pytest.raises(ValueError, match="departs from the dataset"):
        labelled_demos(cfg, [0, 1], check=bad)


def test_random_steer_has_the_same_size_in_a_direction_independent_of_the_critic():
    """--steer-random, the control of check (e): the shift keeps c ||a - x0|| but its direction
    comes from the generator, not from grad_a Q: two critics give the same shift, two generator
    seeds different ones."""
    torch.manual_seed(0)
    actor = VelocityField(DiTConfig(horizon=H, action_dim=A, state_dim=S, dim=32, depth=1,
                                    heads=2)).eval()
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.1 * torch.randn_like(p))
    h1, h2 = (ValueHead(S, H * A, IQLConfig(hidden=8, layers=1)) for _ in range(2))
    s, x0 = torch.randn(B, S), torch.randn(B, H, A)
    plain = sample_actions(actor, s, T, x0=x0)
    shift = lambda head, seed: steered_sampler(
        actor, head, T, 0.1, 1e-6, random_gen=torch.Generator().manual_seed(seed))(s, x0) - plain
    norm = lambda x: x.flatten(1).norm(dim=1)
    torch.testing.assert_close(norm(shift(h1, 3)), 0.1 * norm(plain - x0), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(shift(h1, 3), shift(h2, 3))
    assert not torch.allclose(shift(h1, 3), shift(h1, 4))
    grad = steered_sampler(actor, h1, T, 0.1, 1e-6)(s, x0) - plain
    assert not torch.allclose(grad, shift(h1, 3), atol=1e-3)


def test_sarm_check_scores_the_stage_sarm_names_against_the_privileged_one():
    """tools.sarm_check.stage_accuracy: the share of the selected states whose predicted stage is
    the true one (over all states, and over the states of true stage 0 alone)."""
    from tools.sarm_check import stage_accuracy

    class Sarm:                   # names stage 1 wherever the first observation number is positive
        def predict(self, obs):
            return (obs[:, 0] > 0).long(), torch.zeros(len(obs))
    ep = lambda first, stage: {"obs": np.array([[f] for f in first], float),
                               "stage": np.array(stage)}
    eps = [ep([1, 1, -1], [1, 1, 0]), ep([1, -1], [0, 0])]   # right: 1, 1, 0 | wrong, right
    assert stage_accuracy(Sarm(), eps) == 4 / 5
    assert stage_accuracy(Sarm(), eps, lambda e, z: z == 0) == 2 / 3
    assert np.isnan(stage_accuracy(Sarm(), eps, lambda e, z: z == 5))
