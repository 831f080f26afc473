"""Stage-aware reward model (SARM, Sec. 3.1 and App. C) and the composite chunk reward,
Eq. (chunkreward).

SARM reads an observation o and predicts
    z(o)   the stage label: the number of completed stages, 0 .. K (classification, K + 1 classes)
    phi(o) the within-episode progress in [0, 1] (regression through a sigmoid)
It is trained on an annotated subset of the demonstrations (labels from the env's privileged stage
detector and progress), then frozen.

Eq. (chunkreward):
    r_t = [phi(o_{t+H}) - phi(o_t)]                      progress          (switch use_progress)
        + beta_stage * 1[z(o_{t+H}) > z(o_t)]            stage transition  (switch use_stage)
        + r_term_t                                       terminal          (switch use_terminal)
with r_term = r_success (5.0) if the episode succeeds within the chunk, r_fail (-1.0) if it ends
within the chunk without success, else 0.  Defaults are the paper's table.
"""
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from iql import mlp


@dataclass
class RewardConfig:
    beta_stage: float = 1.0     # beta_stage
    r_success: float = 5.0      # r_term on success
    r_fail: float = -1.0        # r_term on failure
    use_progress: bool = True   # reward ablation switches
    use_stage: bool = True
    use_terminal: bool = True


@dataclass
class SARMConfig:
    hidden: int = 256
    layers: int = 3
    steps: int = 1500
    batch: int = 256
    lr: float = 1e-3
    annotated_fraction: float = 0.3   # share of demonstration episodes that carry stage annotations


class SARM(nn.Module):
    def __init__(self, obs_dim, n_stages, cfg: SARMConfig, obs_mean=None, obs_std=None):
        super().__init__()
        self.n_stages = n_stages
        # K + 1 stage logits, 1 progress
        self.net = mlp(obs_dim, cfg.hidden, cfg.layers, out=n_stages + 2)
        self.register_buffer("obs_mean", torch.zeros(obs_dim) if obs_mean is None
                             else torch.as_tensor(obs_mean))
        self.register_buffer("obs_std", torch.ones(obs_dim) if obs_std is None
                             else torch.as_tensor(obs_std))

    def forward(self, obs):
        out = self.net((obs - self.obs_mean) / self.obs_std)
        return out[:, :-1], torch.sigmoid(out[:, -1])

    @torch.no_grad()
    def predict(self, obs):
        """(z (B,) long, phi (B,) float) for raw observations (B, obs_dim)."""
        logits, phi = self(obs)
        return logits.argmax(-1), phi


def train_sarm(obs, z, phi, n_stages, cfg: SARMConfig, seed=0, log=print):
    """Fit SARM on annotated (o, z, phi), hold out 20% for accuracy; returns
    (frozen model, metrics)."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    obs = torch.as_tensor(obs, dtype=torch.float32)
    z, phi = torch.as_tensor(z, dtype=torch.long), torch.as_tensor(phi, dtype=torch.float32)
    if not (len(obs) == len(z) == len(phi)) or len(obs) < 10:
        raise ValueError(f"SARM needs matching annotated obs/z/phi with >= 10 rows, got "
                         f"{len(obs)}/{len(z)}/{len(phi)}")
    perm = torch.randperm(len(obs), generator=g)
    n_val = max(1, len(obs) // 5)
    val, tr = perm[:n_val], perm[n_val:]
    model = SARM(obs.shape[1], n_stages, cfg, obs[tr].mean(0), obs[tr].std(0) + 1e-6)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-4)
    for k in range(cfg.steps):
        idx = tr[torch.randint(len(tr), (cfg.batch,), generator=g)]
        logits, p = model(obs[idx])
        loss = F.cross_entropy(logits, z[idx]) + 10.0 * F.mse_loss(p, phi[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    model.eval().requires_grad_(False)
    zp, pp = model.predict(obs[val])
    metrics = {"sarm/stage_acc": (zp == z[val]).float().mean().item(),
               "sarm/progress_mae": (pp - phi[val]).abs().mean().item(),
               "sarm/n_annotated": len(obs)}
    log(f"SARM: held-out stage accuracy {metrics['sarm/stage_acc']:.3f}, "
        f"progress MAE {metrics['sarm/progress_mae']:.3f}")
    return model, metrics


def chunk_reward(phi_t, phi_tH, z_t, z_tH, success, failed, cfg: RewardConfig):
    """Eq. (chunkreward), term by term -> (r, {"progress", "stage", "terminal"}).  All inputs (B,)
    arrays; success / failed say whether the episode ended inside this chunk with or without
    success."""
    phi_t, phi_tH = np.asarray(phi_t, np.float64), np.asarray(phi_tH, np.float64)
    success, failed = np.asarray(success, bool), np.asarray(failed, bool)
    if not (phi_t.shape == phi_tH.shape == np.shape(z_t) == np.shape(z_tH) == success.shape
            == failed.shape):
        raise ValueError("chunk_reward: all inputs must have the same shape (B,)")
    terms = {
        "progress": (phi_tH - phi_t) if cfg.use_progress else np.zeros_like(phi_t),
        "stage": (cfg.beta_stage * (np.asarray(z_tH) > np.asarray(z_t)) if cfg.use_stage
                  else np.zeros_like(phi_t)),
        "terminal": ((cfg.r_success * success + cfg.r_fail * failed) if cfg.use_terminal
                     else np.zeros_like(phi_t)),
    }
    return (terms["progress"] + terms["stage"] + terms["terminal"]).astype(np.float32), terms
