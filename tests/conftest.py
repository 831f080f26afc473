"""Shared fixtures: toy demonstrations, a small velocity field trained on them (BC, 600 steps), and
an AirPods env per test module."""
import os
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import toy_env  # noqa: E402

torch.set_num_threads(1)   # tiny models; extra threads only contend on a shared 2-core machine
from data import Normalizer, chunk_episodes  # noqa: E402
from dit import DiTConfig, VelocityField  # noqa: E402
from flowdpg import FlowDPGConfig, flowdpg_loss  # noqa: E402

H = 8


@pytest.fixture(scope="session")
def toy_data():
    demos = toy_env.generate_demos(120, seed=3)
    norm = Normalizer.fit(demos)
    ch = chunk_episodes(demos, H)
    return {"demos": demos, "norm": norm, "chunks": ch,
            "s": torch.tensor(norm.obs(ch["obs"]), dtype=torch.float32),
            "a": torch.tensor(norm.act(ch["actions"]), dtype=torch.float32),
            "obs": torch.tensor(ch["obs"], dtype=torch.float32)}


@pytest.fixture(scope="session")
def trained_v(toy_data):
    """A tiny DiT fitted to the toy demonstrations by flow-matching BC (lambda = 0)."""
    torch.manual_seed(0)
    v = VelocityField(DiTConfig(horizon=H, action_dim=2, state_dim=5, dim=64, depth=2, heads=4))
    opt = torch.optim.AdamW(v.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    s, a = toy_data["s"], toy_data["a"]
    for _ in range(600):
        idx = torch.randint(len(s), (128,), generator=g)
        loss, _ = flowdpg_loss(v, None, s[idx], a[idx], 0.0, FlowDPGConfig())
        opt.zero_grad()
        loss.backward()
        opt.step()
    return v.eval()


@pytest.fixture(scope="module")
def env():
    """One AirPodsEnv per test module (MuJoCo is imported only where a test asks for it)."""
    import airpods_env
    e = airpods_env.AirPodsEnv()
    yield e
    e.close()


def torch_unact(norm, a):
    """Normalised chunk -> raw toy action units, differentiably (torch)."""
    low = torch.tensor(norm.act_low, dtype=a.dtype)
    rng = torch.tensor(np.maximum(norm.act_high - norm.act_low, 1e-6), dtype=a.dtype)
    return (a + 1) / 2 * rng + low
