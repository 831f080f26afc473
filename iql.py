"""Twin-critic IQL value estimation (Sec. 3.1): Q_phi1, Q_phi2, EMA targets Q_phibar_i, and V_psi.

    Eq. (vloss)  L_V(psi)   = E_D[ rho_tau( min_i Q_phibar_i(s, a) - V_psi(s) ) ],
                 rho_tau(u) = |tau - 1[u < 0]| u^2
    Eq. (qloss)  y_Q        = r_t + gamma^H (1 - done) V_psi(s_{t+H})
                              (chunk-level bootstrap, terminal masked)
                 L_Q(phi_i) = E_D[ (Q_phi_i(s_t, a_t) - y_Q)^2 ]
    EMA          phibar_i  <- (1 - rho) phibar_i + rho phi_i   with rate rho = 0.005.
                 (Algorithm alg:main writes rho phibar + (1 - rho) phi; with the table's rho = 0.005
                 that would make the target a near-copy, so we read rho as the rate, as the table's
                 "EMA rate" says.)

Shapes: s (B, S); the critics take s and the flattened chunk (B, H * A); r, done (B,).
Defaults follow the paper's table: tau 0.7, gamma 0.99, rho 0.005, MLPs of 3 hidden layers of
width 512.
layer_norm (off by default, not in the paper) puts a LayerNorm in each hidden layer of V and both
critics.
dropout (0 by default, not in the paper; with layer_norm it is DroQ's critic, Hiraoka et al. 2022)
puts a Dropout after each hidden Linear of both critics and their targets.  It acts only while the
head is in train mode, which train.update sets for the critic's own losses (Eqs. vloss, qloss)
alone: the actor's gradient, the baselines' weights, the plots and the checks read the head in eval
mode, the deterministic critic.
action_noise (0 by default, not in the paper) adds N(0, action_noise^2) to the chunk that
Eq. (qloss) regresses Q_phi_i(s, a) at (normalised action units; V's chunk in Eq. vloss stays
clean): a smoothing of Q over actions, so that grad_a Q follows how the return changes between
nearby chunks rather than the fit at each data point.
n_critics (2 by default, the paper's twin critics; more is not in the paper) trains an ensemble of
N critics on Eq. (qloss), and min_i Q_i becomes the minimum over a pair drawn at random at each
call, as REDQ (Chen et al. 2021) and WSRL (Zhou et al. 2025) take it: the target's pessimism stays
that of two critics while the ensemble's spread grows with N.
"""
import copy
from dataclasses import dataclass

import torch
import torch.nn as nn


@dataclass
class IQLConfig:
    tau: float = 0.7        # expectile tau
    gamma: float = 0.99     # discount per env step; a chunk bootstraps with gamma^H
    rho: float = 0.005      # EMA rate of the target critics
    hidden: int = 512       # MLP width
    layers: int = 3         # MLP hidden layers
    # LayerNorm after each hidden Linear (not in the paper; --critic-layer-norm)
    layer_norm: bool = False
    # Dropout after each hidden Linear of the critics (not in the paper; --critic-dropout)
    dropout: float = 0.0
    # std of the noise on Eq. (qloss)'s chunk (not in the paper; --critic-action-noise)
    action_noise: float = 0.0
    # critics in the ensemble; > 2: min over a random pair (not in the paper; --critic-ensemble)
    n_critics: int = 2


def mlp(inp, hidden, layers, out=1, layer_norm=False, dropout=0.0):
    """layers x (Linear -> [Dropout] -> [LayerNorm] -> ReLU) -> Linear(out)."""
    mods, d = [], inp
    for _ in range(layers):
        mods += ([nn.Linear(d, hidden)] + ([nn.Dropout(dropout)] if dropout > 0 else [])
                 + ([nn.LayerNorm(hidden)] if layer_norm else []) + [nn.ReLU()])
        d = hidden
    return nn.Sequential(*mods, nn.Linear(d, out))


class ValueHead(nn.Module):
    """V_psi(s), twin Q_phi_i(s, a) (q1, q2; cfg.n_critics > 2: q_more holds the others) and their
    EMA targets (targets are never optimised)."""

    def __init__(self, state_dim, chunk_dim, cfg: IQLConfig):
        super().__init__()
        self.state_dim, self.chunk_dim = state_dim, chunk_dim
        self.v = mlp(state_dim, cfg.hidden, cfg.layers, layer_norm=cfg.layer_norm)
        self.q1 = mlp(state_dim + chunk_dim, cfg.hidden, cfg.layers, layer_norm=cfg.layer_norm,
                      dropout=cfg.dropout)
        self.q2 = mlp(state_dim + chunk_dim, cfg.hidden, cfg.layers, layer_norm=cfg.layer_norm,
                      dropout=cfg.dropout)
        self.q_more = nn.ModuleList(
            mlp(state_dim + chunk_dim, cfg.hidden, cfg.layers, layer_norm=cfg.layer_norm,
                dropout=cfg.dropout) for _ in range(cfg.n_critics - 2))
        self.q1_target, self.q2_target = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.q_more_target = copy.deepcopy(self.q_more)
        for p in [*self.q1_target.parameters(), *self.q2_target.parameters(),
                  *self.q_more_target.parameters()]:
            p.requires_grad_(False)

    def _sa(self, s, a):
        a = a.flatten(1)
        if s.dim() != 2 or a.shape != (s.shape[0], self.chunk_dim) or s.shape[1] != self.state_dim:
            raise ValueError(f"critic expects s (B, {self.state_dim}) and a chunk of "
                             f"{self.chunk_dim} numbers per sample, got s {tuple(s.shape)} "
                             f"and a {tuple(a.shape)}")
        return torch.cat([s, a], dim=-1)

    def q_both(self, s, a, target=False):
        """(Q_1, Q_2) at (s, a): each (B,).  a is (B, H, A) or (B, H * A)."""
        sa = self._sa(s, a)
        n1, n2 = (self.q1_target, self.q2_target) if target else (self.q1, self.q2)
        return n1(sa).squeeze(-1), n2(sa).squeeze(-1)

    def q_nets(self, target=False):
        """The critics (or their targets): [Q_1, Q_2, ...]."""
        if target:
            return [self.q1_target, self.q2_target, *self.q_more_target]
        return [self.q1, self.q2, *self.q_more]

    def q_all(self, s, a, target=False):
        """[Q_i(s, a)] for every critic of the ensemble: each (B,)."""
        sa = self._sa(s, a)
        return [net(sa).squeeze(-1) for net in self.q_nets(target)]

    def q_min(self, s, a, target=False):
        """min_i Q_phi_i(s, a): (B,); with more than two critics, the min of a random pair."""
        if not len(self.q_more):
            return torch.minimum(*self.q_both(s, a, target))
        i, j = torch.randperm(2 + len(self.q_more))[:2].tolist()
        nets, sa = self.q_nets(target), self._sa(s, a)
        return torch.minimum(nets[i](sa).squeeze(-1), nets[j](sa).squeeze(-1))

    def value(self, s):
        return self.v(s).squeeze(-1)


def expectile_loss(diff, tau):
    """rho_tau(u) = |tau - 1[u < 0]| u^2, averaged (Eq. vloss)."""
    weight = torch.abs(tau - (diff < 0).to(diff.dtype))
    return (weight * diff.pow(2)).mean()


def value_loss(critic: ValueHead, s, a, tau):
    """Eq. (vloss): expectile regression of V_psi(s) on min_i Q_target_i(s, a) at dataset
    actions."""
    with torch.no_grad():
        q = critic.q_min(s, a, target=True)
    return expectile_loss(q - critic.value(s), tau)


def bootstrap_target(critic: ValueHead, r, s_next, done, gamma, horizon):
    """Eq. (qloss): y_Q = r + gamma^H (1 - done) V_psi(s_{t+H}), no gradient."""
    with torch.no_grad():
        return r + (gamma ** horizon) * (1.0 - done) * critic.value(s_next)


def critic_loss(critic: ValueHead, s, a, r, s_next, done, gamma, horizon, action_noise=0.0):
    """Eq. (qloss) summed over the critics; action_noise > 0 regresses Q at
    a + N(0, action_noise^2)."""
    if r.shape != (s.shape[0],) or done.shape != r.shape or s_next.shape != s.shape:
        raise ValueError(f"critic loss expects r, done (B,) and s_next like s {tuple(s.shape)}; "
                         f"got r {tuple(r.shape)}, done {tuple(done.shape)}, "
                         f"s_next {tuple(s_next.shape)}")
    y = bootstrap_target(critic, r, s_next, done, gamma, horizon)
    if action_noise > 0:
        a = a + action_noise * torch.randn_like(a)
    return sum((q - y).pow(2).mean() for q in critic.q_all(s, a))


class CriticObjective(nn.Module):
    """Eqs. (vloss) + (qloss) as one module call, (L_V, L_Q) = objective(s, a, r, s_next, done).
    The value head is reached through methods (q_both, value), not forward, so this is what
    DistributedDataParallel wraps under torchrun (distributed.py); in one process it is the same two
    function calls."""

    def __init__(self, critic: ValueHead, tau, gamma, horizon, action_noise=0.0):
        super().__init__()
        self.critic, self.tau, self.gamma, self.horizon, self.action_noise = (
            critic, tau, gamma, horizon, action_noise)

    def forward(self, s, a, r, s_next, done):
        return (value_loss(self.critic, s, a, self.tau),
                critic_loss(self.critic, s, a, r, s_next, done, self.gamma, self.horizon,
                            self.action_noise))


@torch.no_grad()
def ema_update(target: nn.Module, source: nn.Module, rho):
    """phibar <- (1 - rho) phibar + rho phi."""
    for pt, ps in zip(target.parameters(), source.parameters()):
        pt.mul_(1.0 - rho).add_(ps, alpha=rho)


def update_targets(critic: ValueHead, rho):
    for target, net in zip(critic.q_nets(target=True), critic.q_nets()):
        ema_update(target, net, rho)
