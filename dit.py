"""Velocity field v_theta(x_t, t, s): a Diffusion Transformer over the H-step action chunk
(Sec. 3, App. B.1).

Flow-time convention (docs/conventions.md): NOISE AT t = 0.  x0 ~ N(0, I) at t = 0, data x1 at
t = 1, x_t = (1 - t) x0 + t x1, target velocity u_t = x1 - x0.  Several public codebases (and some
diffusion papers) put noise at t = 1; we do not.

Shapes: x_t (B, H, A) normalised actions, one token per chunk step; t (B,) in [0, 1]; s (B, S) state
embedding; output (B, H, A).

Architecture, after DiT (Peebles & Xie, models.py): sinusoidal TimestepEmbedder -> MLP, the state
embedding through an MLP, summed into the conditioning vector c; DiTBlocks with adaLN-Zero (shift,
scale and gate for attention and for the MLP, regressed from c and zero-initialised so every block
starts as the identity); a FinalLayer whose output projection is zero-initialised, so a fresh
network outputs v = 0 exactly.

Inference is a pure ODE solve, no critic: ``sample_actions`` integrates t from 0 to 1 with T Euler
steps, x_{i+1} = x_i + (1/T) v_theta(x_i, t_i, s), t_i = i / T.

Sizes: ``DiTConfig()`` is the paper's (Table hyperparams: 14 layers, 16 heads, dim 1024); train.py's
toy preset and the tests use tiny ones.
"""
import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class DiTConfig:
    horizon: int = 30        # H, action-chunk length (tokens)
    action_dim: int = 14     # A, per-step action dimension
    state_dim: int = 1024    # S, |s|
    dim: int = 1024          # transformer width
    depth: int = 14          # number of DiTBlocks
    heads: int = 16
    mlp_ratio: float = 4.0

    def __post_init__(self):
        for k in ("horizon", "action_dim", "state_dim", "dim", "depth", "heads"):
            if getattr(self, k) <= 0:
                raise ValueError(f"DiTConfig.{k} must be positive, got {getattr(self, k)}")
        if self.dim % self.heads:
            raise ValueError(f"DiTConfig.dim ({self.dim}) must be divisible by heads "
                             f"({self.heads})")


def modulate(x, shift, scale):
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class TimestepEmbedder(nn.Module):
    """t in [0, 1] -> sinusoidal features (frequency 1 .. 1e4, t scaled by 1000 as in DiT) ->
    MLP."""

    def __init__(self, dim, freq_dim=256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t):
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=t.device, dtype=t.dtype)
                          / half)
        args = 1000.0 * t[:, None] * freqs[None]
        return self.mlp(torch.cat([torch.cos(args), torch.sin(args)], dim=-1))


class DiTBlock(nn.Module):
    """Self-attention + MLP, each wrapped in adaLN-Zero:
    x += gate * f(modulate(LN(x), shift, scale))."""

    def __init__(self, dim, heads, mlp_ratio):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"),
                                 nn.Linear(hidden, dim))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        # adaLN-Zero: the block starts as the identity
        nn.init.zeros_(self.adaLN_modulation[-1].weight)
        nn.init.zeros_(self.adaLN_modulation[-1].bias)

    def attention(self, x):
        B, H, D = x.shape
        q, k, v = self.qkv(x).view(B, H, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.proj(y.transpose(1, 2).reshape(B, H, D))

    def forward(self, x, c):
        sh_a, sc_a, g_a, sh_m, sc_m, g_m = self.adaLN_modulation(c).chunk(6, dim=-1)
        x = x + g_a.unsqueeze(1) * self.attention(modulate(self.norm1(x), sh_a, sc_a))
        return x + g_m.unsqueeze(1) * self.mlp(modulate(self.norm2(x), sh_m, sc_m))


class FinalLayer(nn.Module):
    def __init__(self, dim, out_dim):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        self.linear = nn.Linear(dim, out_dim)
        for m in (self.adaLN_modulation[-1], self.linear):   # zero output at initialisation
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    def forward(self, x, c):
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=-1)
        return self.linear(modulate(self.norm(x), shift, scale))


class VelocityField(nn.Module):
    """v_theta(x_t, t, s): (B, H, A), (B,), (B, S) -> (B, H, A)."""

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        self.cfg = cfg
        self.x_embed = nn.Linear(cfg.action_dim, cfg.dim)
        self.pos_embed = nn.Parameter(0.02 * torch.randn(1, cfg.horizon, cfg.dim))
        self.t_embed = TimestepEmbedder(cfg.dim)
        self.s_embed = nn.Sequential(nn.Linear(cfg.state_dim, cfg.dim), nn.SiLU(),
                                     nn.Linear(cfg.dim, cfg.dim))
        self.blocks = nn.ModuleList(DiTBlock(cfg.dim, cfg.heads, cfg.mlp_ratio)
                                    for _ in range(cfg.depth))
        self.final = FinalLayer(cfg.dim, cfg.action_dim)

    def forward(self, x_t, t, s):
        B = x_t.shape[0]
        if (tuple(x_t.shape[1:]) != (self.cfg.horizon, self.cfg.action_dim) or t.shape != (B,)
                or s.shape != (B, self.cfg.state_dim)):
            raise ValueError(f"v_theta expects x_t (B, {self.cfg.horizon}, {self.cfg.action_dim}), "
                             f"t (B,), s (B, {self.cfg.state_dim}); got {tuple(x_t.shape)}, "
                             f"{tuple(t.shape)}, {tuple(s.shape)}")
        c = self.t_embed(t) + self.s_embed(s)
        x = self.x_embed(x_t) + self.pos_embed
        for block in self.blocks:
            x = block(x, c)
        return self.final(x, c)


def sample_noise(s, cfg: DiTConfig, generator=None):
    """x0 ~ N(0, I), shape (B, H, A); pass a torch.Generator for a deterministic draw."""
    return torch.randn(s.shape[0], cfg.horizon, cfg.action_dim, generator=generator,
                       device=s.device, dtype=s.dtype)


def euler_integrate(v, s, x0, T):
    """x_{i+1} = x_i + (1/T) v(x_i, i/T, s), i = 0..T-1 (keeps the autograd graph if one is being
    recorded)."""
    x = x0
    for i in range(T):
        t = torch.full((x0.shape[0],), i / T, device=x0.device, dtype=x0.dtype)
        x = x + v(x, t, s) / T
    return x


@torch.no_grad()
def sample_actions(v, s, T, x0=None, generator=None):
    """Inference: a pure ODE solve from x0 (t = 0) to the action chunk x1 (t = 1), no critic."""
    if T <= 0:
        raise ValueError(f"number of ODE steps T must be positive, got {T}")
    x0 = sample_noise(s, v.cfg, generator) if x0 is None else x0
    return euler_integrate(v, s, x0, T)
