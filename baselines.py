"""Baselines of Table main_airpods (Sec. 4, "Baselines"): three families that adapt a
flow-matching BC policy.

Every method shares FlowDPG's backbone (the DiT VelocityField, dit.py), chunk horizon H, reward, the
twin-critic IQL value head (iql.py, trained by train.py's shared critic update after each actor
step, exactly as for FlowDPG) and offline/online split; only the policy-extraction step below
differs (App. hyper: "only their policy-extraction objective differs").  Flow time as everywhere
(docs/conventions.md): noise at t = 0, x_t = (1 - t) x0 + t x1, u_t = x1 - x0.  Shapes: s (B, S);
chunks (B, H, A) in normalised action space; the critics take s and the flattened chunk; norms ||.||
are per sample over the whole chunk (flowdpg.sq_norm).

  family
    method  paper                                    trained by actor_update
  value-conditioning
    rabc    RA-BC (Chen et al. 2025, SARM), Eqs 8-9  v_theta: progress-weighted flow matching
    awr     AWR (Peng et al. 2019), IQL's weights    v_theta: exp(A / beta)-weighted flow matching
    recap   RECAP (pi*0.6, 2025)                     v_theta(x, t, [s, I, known]) conditioned on I
  auxiliary-module
    dsrl    DSRL-NA (Wagenmaker et al. 2025)         noise actor pi_w(s), latent critic Q_w(s, w)
    pld     PLD (Xiao et al. 2025)                   residual actor delta(s, a_base)
    rlt     RL token (Xu et al. 2026)                token encoder/decoder and the actor head
  critic-gradient
    qam     QAM (Li et al. 2026)                     v_theta by (lean) adjoint matching

FROZEN_BASE methods start from the trained BC actor, whose weights never change: its ODE runs under
no_grad.  Stop-gradients: every step takes torch.autograd.grad of its loss w.r.t. the parameters of
the optimiser it steps and nothing else, so the critic head (and a frozen base) never receives a
.grad; advantages are computed without a graph.  A method's own hyper-parameters are in
BaselineConfig; the paper gives none, so each default is the cited paper's / reference code's where
one exists, else ours (marked "ours").

Interface (train.py): the table BASELINES (and METHODS, FAMILY, FROZEN_BASE read from it),
BaselineConfig, make_modules, actor_update, sample_chunk; make_recap_actor builds RECAP's
(S + 2)-input actor; modules_state_dict / load_modules_state checkpoint them.
"""
import copy
import math
from dataclasses import dataclass, replace
from typing import Optional

import torch
import torch.nn as nn

from dit import VelocityField, euler_integrate, sample_actions
from flowdpg import check_chunk_shapes, flow_terms, per_chunk, q_gradient, sq_norm
from iql import ema_update, mlp


@dataclass
class BaselineConfig:
    # shared
    hidden: int = 256                # width of the methods' small MLPs (noise actor/critic,
                                     # residual, token, head); ours
    layers: int = 2                  # their hidden layers; ours
    weight_decay: float = 1e-4       # AdamW weight decay of the methods' own optimisers
                                     # (Table hyperparams)
    mu_cons: float = 0.0             # Eq. (cons) weight added per sample to the (weighted) flow
                                     # matching of rabc, awr, recap and QAM's BC flow; 0 = the
                                     # papers' plain flow matching (train.py's BC: 1.0)
    # rabc: RA-BC, Eqs. 8-9 of the SARM paper
    rabc_kappa: Optional[float] = None  # kappa: delta > kappa gets weight 1; None = the running
                                        # mean of delta (lerobot's "medium selectivity"; the
                                        # paper's 0.01 is tuned for 30 fps folding)
    rabc_eps: float = 1e-6           # epsilon of Eq. 8 and of the weight normalisation
    # awr
    awr_beta: float = 1.0 / 3.0      # temperature of exp(A / beta) (= IQL's inverse temperature 3)
    awr_w_max: float = 100.0         # weight clip (IQL)
    # recap
    recap_p_drop: float = 0.3        # probability of dropping the indicator at training
                                     # (input [0, 0]); ours
    recap_eps_adv: Optional[float] = None  # I = 1[A > eps_adv]; None = the batch
                                           # (1 - recap_pos_frac) quantile of A
    recap_pos_frac: float = 0.3      # share labelled "good" when recap_eps_adv is None
                                     # (pi*0.6: ~30% positive)
    recap_w: float = 1.0             # CFG weight w at sampling: 1 = "good"-conditioned,
                                     # > 1 extrapolates
    # dsrl
    dsrl_noise_scale: float = 1.0    # pi_w(s) = scale * tanh(MLP(s)), in std of x0
                                     # (DSRL's action_magnitude, a per-task setting there);
                                     # train.py sets it from --dsrl-noise-scale (config.py)
    dsrl_sample_std: float = 0.0     # deployment noise w = pi_w(s) + std * x0
                                     # (0: deterministic; > 0 explores)
    # pld
    pld_scale: float = 0.1           # residual bound xi: a = clip(a_base + xi tanh(delta), -1, 1);
                                     # ours (--pld-scale)
    pld_penalty: float = 0.0         # weight of ||xi tanh(delta)||^2 in the residual loss (0: none)
    # rlt
    rlt_z_dim: int = 32              # size of the RL token z; ours
    rlt_beta: float = 0.1            # anchor weight beta of -Q(s, a) + beta ||a - a_ref||^2; ours
                                     # (--rlt-beta)
    rlt_rec_weight: float = 1.0      # weight of the decoder (reconstruction) loss
    # qam
    qam_inv_temp: float = 0.3        # inverse temperature on grad_a Q (QAM's inv_temp)
    qam_train_base: bool = True      # True: base = EMA of a BC flow trained alongside
                                     # (QAM's slow actor and its target); False: base = frozen
                                     # copy of the actor given to make_modules
    qam_base_ema: float = 0.005      # EMA rate of the base toward that BC flow (QAM: tau 0.005)
    qam_clip_adj: bool = True        # grad_a Q taken through clip(x_1, -1, 1) (QAM's clip_adj)
    qam_target_critic: bool = True   # grad of the EMA-target twin minimum (QAM's use_target_grad);
                                     # False: online

    def __post_init__(self):
        checks = {"hidden": self.hidden > 0, "layers": self.layers > 0,
                  "weight_decay": self.weight_decay >= 0, "mu_cons": self.mu_cons >= 0,
                  "rabc_eps": self.rabc_eps > 0, "awr_beta": self.awr_beta > 0,
                  "awr_w_max": self.awr_w_max > 0, "recap_p_drop": 0 <= self.recap_p_drop < 1,
                  "recap_pos_frac": 0 < self.recap_pos_frac < 1,
                  "dsrl_noise_scale": self.dsrl_noise_scale > 0,
                  "dsrl_sample_std": self.dsrl_sample_std >= 0, "pld_scale": self.pld_scale > 0,
                  "pld_penalty": self.pld_penalty >= 0, "rlt_z_dim": self.rlt_z_dim > 0,
                  "rlt_beta": self.rlt_beta >= 0, "rlt_rec_weight": self.rlt_rec_weight >= 0,
                  "qam_inv_temp": self.qam_inv_temp >= 0,
                  "qam_base_ema": 0 < self.qam_base_ema <= 1}
        for k, ok in checks.items():
            if not ok:
                raise ValueError(f"BaselineConfig.{k} = {getattr(self, k)} is out of range")


# ============================================================================ shared helpers
def check_method(method):
    if method not in METHODS:
        raise ValueError(f"unknown baseline {method!r}; expected one of {METHODS}")


def check_batch(batch, S, H, A, keys=()):
    """One-line errors for a batch whose s / a / per-sample entries disagree with the actor's
    shapes."""
    s, a = batch["s"], batch["a"]
    if s.dim() != 2 or s.shape[1] != S:
        raise ValueError(f"batch s must be (B, {S}), got {tuple(s.shape)}")
    if a.shape != (s.shape[0], H, A):
        raise ValueError(f"batch a must be (B, H, A) = ({s.shape[0]}, {H}, {A}), "
                         f"got {tuple(a.shape)}")
    for k in keys:
        if batch[k].shape != (s.shape[0],):
            raise ValueError(f"batch {k} must be (B,) = ({s.shape[0]},), "
                             f"got {tuple(batch[k].shape)}")


def opt_params(opt):
    return [p for g in opt.param_groups for p in g["params"]]


def apply_grads(opt, params, grads, grad_clip):
    """p.grad = grad for opt's parameters, clip their norm, step -> the pre-clip norm."""
    for p, g in zip(params, grads):
        p.grad = g
    norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    opt.step()
    return norm.item()


def step(opt, loss, grad_clip):
    """Gradient of loss w.r.t. opt's parameters only (nothing else gets a .grad), clip, step
    -> grad norm."""
    params = opt_params(opt)
    return apply_grads(opt, params, torch.autograd.grad(loss, params, allow_unused=True), grad_clip)


def zero_last(net):
    """Zero the last Linear so a residual / refinement head starts as the identity correction
    (outputs 0)."""
    nn.init.zeros_(net[-1].weight)
    nn.init.zeros_(net[-1].bias)
    return net


def weighted_fm_loss(v, s, x1, w=None, mu_cons=0.0):
    """Per-sample flow matching l_i = ||v_theta(x_t, t, s) - u_t||^2 (+ mu_cons * Eq. (cons)),
    averaged with the (detached) weights w_i: mean_i w_i l_i.  Returns (loss, plain L_BC for
    logging)."""
    f = flow_terms(v, s, x1)
    per = sq_norm(f["v_t"] - f["u_t"])
    bc = per.mean()
    if mu_cons > 0:
        per = per + mu_cons * sq_norm(f["x_t"] + (1 - per_chunk(f["t"])) * f["v_t"] - x1)
    loss = per.mean() if w is None else (w.detach() * per).mean()
    return loss, bc


@torch.no_grad()
def advantage(critic, s, a):
    """A(s, a) = min_i Q_phi_i(s, a) - V_psi(s) from the shared IQL head, without a graph."""
    return critic.q_min(s, a) - critic.value(s)


# ============================================================================ value-conditioning
def rabc_update_stats(stats, delta, eps):
    """Running mean / std of the progress delta over every batch seen (batch-merged Welford); these
    are the dataset-level mu, sigma of Eq. 8, with mu floored at 0 and sigma at eps (as lerobot's
    RABCWeights)."""
    n_b, m_b, v_b = delta.numel(), delta.mean().item(), delta.var(unbiased=False).item()
    n = stats["n"]
    tot, d = n + n_b, m_b - stats["mean"]
    stats["mean"] += d * n_b / tot
    stats["m2"] += v_b * n_b + d * d * n * n_b / tot
    stats["n"] = tot
    return max(stats["mean"], 0.0), max(math.sqrt(stats["m2"] / tot), eps)


def rabc_weights(delta, mu, sigma, kappa, eps=1e-6):
    """RA-BC (SARM paper) Eq. 8: w~ = clip((r - (mu - 2 sigma)) / (4 sigma + eps), 0, 1); Eq. 9:
    w = 1[r > kappa] + 1[0 <= r <= kappa] w~, so negative progress r = phi(o_{t+H}) - phi(o_t) gets
    weight 0."""
    soft = ((delta - (mu - 2 * sigma)) / (4 * sigma + eps)).clamp(0.0, 1.0)
    return torch.where(delta > kappa, torch.ones_like(delta),
                       torch.where(delta >= 0, soft, torch.zeros_like(delta)))


def rabc_update(actor, opt_actor, modules, critic, batch, bcfg, ode_steps, grad_clip):
    """RA-BC (Chen et al. 2025, SARM, Eqs. 8-9): flow-matching BC with per-sample weights from the
    SARM progress delta r = phi_next - phi over the chunk, normalised to mean 1 over the batch
    (lerobot's RABCWeights), i.e. L = sum_i w_i l_i / sum_i w_i.
    Choices (ours where the paper is terse): mu, sigma are running statistics over all batches
    seen (the paper and lerobot use dataset statistics); kappa defaults to the running mean of r
    rather than the paper's 0.01, tuned for 30 fps folding; plain flow matching (mu_cons = 0); the
    critic is not used."""
    delta = (batch["phi_next"] - batch["phi"]).detach()
    mu, sigma = rabc_update_stats(modules["stats"], delta, bcfg.rabc_eps)
    kappa = mu if bcfg.rabc_kappa is None else bcfg.rabc_kappa
    w = rabc_weights(delta, mu, sigma, kappa, bcfg.rabc_eps)
    loss, bc = weighted_fm_loss(actor, batch["s"], batch["a"],
                                w * len(w) / (w.sum() + bcfg.rabc_eps), bcfg.mu_cons)
    gn = step(opt_actor, loss, grad_clip)
    return {"actor/loss": loss.item(), "actor/bc": bc.item(), "actor/grad_norm": gn,
            "actor/w_mean": w.mean().item(), "actor/w_zero_frac": (w == 0).float().mean().item(),
            "actor/delta_mu": mu, "actor/delta_sigma": sigma, "actor/kappa": float(kappa)}


def awr_weights(adv, beta, w_max):
    """AWR's weight (Peng et al. 2019, the policy step of Alg. 1; IQL's clipped form):
    w = min(exp(A / beta), w_max)."""
    return torch.exp((adv / beta).clamp(max=math.log(w_max)))


def awr_update(actor, opt_actor, modules, critic, batch, bcfg, ode_steps, grad_clip):
    """AWR (Peng et al. 2019): the policy step pi <- argmax E_D[log pi(a|s) exp(A(s, a) / beta)]
    (Alg. 1), in IQL's form (Kostrikov et al. 2021, policy extraction: A = Q(s, a) - V(s), weights
    clipped), with the log-likelihood replaced by the flow-matching loss: L = mean_i w_i
    ||v_theta - u_t||^2, w_i = min(exp(A_i / beta), w_max), A = min_i Q_i(s, a) - V(s) from the
    shared IQL head (no gradient into it).
    Choices: beta = 1/3 and w_max = 100 are IQL's (inverse temperature 3, clip 100); weights are
    not batch-normalised (IQL: mean_i w_i l_i); plain flow matching (mu_cons = 0)."""
    adv = advantage(critic, batch["s"], batch["a"])
    w = awr_weights(adv, bcfg.awr_beta, bcfg.awr_w_max)
    loss, bc = weighted_fm_loss(actor, batch["s"], batch["a"], w, bcfg.mu_cons)
    gn = step(opt_actor, loss, grad_clip)
    return {"actor/loss": loss.item(), "actor/bc": bc.item(), "actor/grad_norm": gn,
            "actor/adv_mean": adv.mean().item(), "actor/w_mean": w.mean().item(),
            "actor/w_clip_frac": (w >= bcfg.awr_w_max * (1 - 1e-6)).float().mean().item()}


def make_recap_actor(dit_cfg):
    """RECAP's actor: the same VelocityField with state_dim S + 2, reading [s, is_good, is_known]
    (dit.py unchanged)."""
    return VelocityField(replace(dit_cfg, state_dim=dit_cfg.state_dim + 2))


def recap_state(s, good, known):
    """Conditioned state [s, is_good * is_known, is_known], good / known (B,) in {0, 1}:
    "good" [1, 1], "bad" [0, 1], indicator dropped (the unconditional model) [0, 0]."""
    good, known = good.to(s.dtype).view(-1, 1), known.to(s.dtype).view(-1, 1)
    return torch.cat([s, good * known, known], dim=-1)


def recap_indicator(adv, eps_adv, pos_frac):
    """I = 1[A > eps_adv] (pi*0.6's improvement indicator); eps_adv None: the batch (1 - pos_frac)
    quantile of A."""
    eps = torch.quantile(adv, 1.0 - pos_frac).item() if eps_adv is None else float(eps_adv)
    return (adv > eps).to(adv.dtype), eps


def recap_training_state(s, indicator, p_drop, generator=None):
    """Training input: the indicator is dropped (is_known = 0, input [0, 0]) with probability p_drop
    per sample."""
    known = (torch.rand(s.shape[0], generator=generator, device=s.device) >= p_drop).to(s.dtype)
    return recap_state(s, indicator, known), known


def recap_velocity(actor, x, t, s, w):
    """Classifier-free guidance toward "good": v = v_uncond + w (v_good - v_uncond), written as
    (1 - w) v_uncond + w v_good so that w = 1 gives v_good and w = 0 gives v_uncond exactly."""
    one, zero = torch.ones(s.shape[0], device=s.device), torch.zeros(s.shape[0], device=s.device)
    v_good = actor(x, t, recap_state(s, one, one))
    if w == 1:
        return v_good
    return (1 - w) * actor(x, t, recap_state(s, zero, zero)) + w * v_good


def recap_update(actor, opt_actor, modules, critic, batch, bcfg, ode_steps, grad_clip):
    """RECAP (pi*0.6, Physical Intelligence 2025): advantage-conditioned policy extraction, the
    objective E_D[log pi(a | I, s) + alpha log pi(a | s)] (alpha set here by p_drop) with the binary
    improvement indicator I = 1[A > eps_adv], here as flow matching of
    v_theta(x_t, t, [s, I, known]) with I dropped at random (p_drop; dropped = the unconditional
    model, input [0, 0]); deployment conditions on "good" with CFG, v = v_u + w (v_good - v_u).
    Choices: the indicator is 2 numbers appended to s ([is_good, is_known]) instead of pi*0.6's
    text token; A = min Q - V from the shared IQL head (pi*0.6 uses its own distributional value
    function and n-step returns); eps_adv defaults to the batch 70% quantile (pi*0.6 sets it per
    task so ~30% is positive); p_drop 0.3 and w = 1 are ours; plain flow matching (mu_cons = 0)."""
    adv = advantage(critic, batch["s"], batch["a"])
    ind, eps = recap_indicator(adv, bcfg.recap_eps_adv, bcfg.recap_pos_frac)
    s_cond, known = recap_training_state(batch["s"], ind, bcfg.recap_p_drop)
    loss, bc = weighted_fm_loss(actor, s_cond, batch["a"], None, bcfg.mu_cons)
    gn = step(opt_actor, loss, grad_clip)
    return {"actor/loss": loss.item(), "actor/bc": bc.item(), "actor/grad_norm": gn,
            "actor/adv_mean": adv.mean().item(), "actor/eps_adv": eps,
            "actor/good_frac": ind.mean().item(), "actor/known_frac": known.mean().item()}


# ============================================================== auxiliary modules (frozen BC base)
def frozen_chunk(actor, s, x0, T):
    """The frozen BC flow's chunk ODE(s, x0): no graph, so no gradient can reach its weights."""
    with torch.no_grad():
        return euler_integrate(actor, s, x0, T)


def dsrl_noise(actor, modules, s, bcfg):
    """pi_w(s) = noise_scale * tanh(MLP(s)) as a (B, H, A) latent noise for the frozen flow."""
    return bcfg.dsrl_noise_scale * torch.tanh(modules["noise_actor"](s)).view(-1, actor.cfg.horizon,
                                                                            actor.cfg.action_dim)


def dsrl_q_w(modules, s, w):
    """Latent-noise critic Q_w(s, w): (B,)."""
    return modules["noise_critic"](torch.cat([s, w.flatten(1)], dim=-1)).squeeze(-1)


def dsrl_update(actor, opt_actor, modules, critic, batch, bcfg, ode_steps, grad_clip):
    """DSRL, noise-aliased form (Wagenmaker et al. 2025, DSRL-NA): RL in the latent-noise space of
    the frozen flow.  Q_w(s, w) regresses Q(s, clip(ODE(s, w))) (min of the IQL twins, no gradient
    through the ODE or the critic); the noise actor maximises Q_w(s, pi_w(s)); deployment runs the
    frozen ODE from x0 = pi_w(s).
    Choices: a deterministic tanh-bounded noise actor (bound 1 std, ours) trained by DPG through
    Q_w (DSRL uses SAC with entropy tuning); Q_w is fitted on w ~ N(0, I) for half the batch (as
    DSRL-NA) and on pi_w(s) for the other half (ours, so Q_w is accurate where the actor queries
    it); one Q_w network, not an ensemble."""
    s, B = batch["s"], batch["s"].shape[0]
    with torch.no_grad():
        w_pi = dsrl_noise(actor, modules, s, bcfg)
        rand_half = (torch.arange(B, device=s.device) < B // 2).view(-1, 1, 1)
        w = torch.where(rand_half, torch.randn_like(w_pi), w_pi)
        target = critic.q_min(s, frozen_chunk(actor, s, w, ode_steps).clamp(-1.0, 1.0))
    loss_c = (dsrl_q_w(modules, s, w) - target).pow(2).mean()
    gn_c = step(modules["opt_noise_critic"], loss_c, grad_clip)
    loss = -dsrl_q_w(modules, s, dsrl_noise(actor, modules, s, bcfg)).mean()
    gn = step(modules["opt_noise_actor"], loss, grad_clip)
    return {"actor/loss": loss.item(), "actor/grad_norm": gn,
            "actor/noise_critic_loss": loss_c.item(), "actor/noise_critic_grad_norm": gn_c,
            "actor/q_policy": target[B // 2:].mean().item(),
            "actor/noise_norm": sq_norm(w_pi).sqrt().mean().item()}


def pld_chunk(modules, s, a_base, bcfg):
    """a = clip(a_base + xi tanh(delta_phi(s, a_base)), -1, 1) -> (a, residual xi tanh(delta))."""
    res = bcfg.pld_scale * torch.tanh(modules["residual"](torch.cat([s, a_base.flatten(1)],
                                                                   dim=-1))).view_as(a_base)
    return (a_base + res).clamp(-1.0, 1.0), res


def pld_update(actor, opt_actor, modules, critic, batch, bcfg, ode_steps, grad_clip):
    """PLD (Xiao et al. 2025), the residual-RL stage: a lightweight residual actor on top of the
    frozen flow, a = clip(a_base + xi tanh(delta(s, a_base)), -1, 1), a_base = ODE(s, x0) detached,
    x0 ~ N(0, I); delta is trained off-policy to maximise min_i Q_i(s, a) (DPG through the small MLP
    only) + pld_penalty ||residual||^2.
    Choices: deterministic DPG instead of PLD's SAC residual policy; the residual's last layer
    starts at zero (a = a_base); xi = 0.1 and no penalty by default (ours); the shared IQL critic
    instead of PLD's own TD critic; PLD's later distillation of the residual back into the base
    (SFT) is not part of this baseline."""
    s = batch["s"]
    a_base = frozen_chunk(actor, s, torch.randn_like(batch["a"]), ode_steps)
    a, res = pld_chunk(modules, s, a_base, bcfg)
    q = critic.q_min(s, a)
    loss = -q.mean() + bcfg.pld_penalty * sq_norm(res).mean()
    gn = step(modules["opt_residual"], loss, grad_clip)
    with torch.no_grad():
        q_base = critic.q_min(s, a_base.clamp(-1.0, 1.0))
    return {"actor/loss": loss.item(), "actor/grad_norm": gn, "actor/q_policy": q.mean().item(),
            "actor/q_base": q_base.mean().item(),
            "actor/residual_norm": sq_norm(res).sqrt().mean().item()}


def rlt_token(actor, modules, s):
    """z = enc(e(s)), e = the frozen VelocityField's state embedding s_embed (dit.py), read
    without a graph."""
    with torch.no_grad():
        e = actor.s_embed(s)
    return modules["encoder"](e)


def rlt_chunk(modules, z, a_ref):
    """a = a_ref + delta(z, a_ref) -> (a, delta)."""
    delta = modules["actor_head"](torch.cat([z, a_ref.flatten(1)], dim=-1)).view_as(a_ref)
    return a_ref + delta, delta


def rlt_update(actor, opt_actor, modules, critic, batch, bcfg, ode_steps, grad_clip):
    """RLT (Xu et al. 2026, RL token): the frozen BC policy exposes a compact token z = enc(e(s)),
    trained with a decoder to reconstruct the reference chunk a_ref = ODE(s, x0)
    (loss ||dec(z) - a_ref||^2); a small actor head reads (z, a_ref) and outputs a = a_ref + delta,
    trained with -Q(s, a) + beta ||a - a_ref||^2 (anchored).
    Choices: e(s) is the DiT's state-conditioning embedding s_embed (RLT reads the VLA's internal
    tokens); the token is trained alongside the head rather than in a stage before RL, and the head
    sees z detached; the head's last layer starts at zero (a = a_ref); the chunk is not clipped (the
    env clips); the shared IQL critic (min of twins) instead of RLT's own critic on z; beta = 0.1
    and z of size 32 are ours; no reference-action dropout."""
    s = batch["s"]
    a_ref = frozen_chunk(actor, s, torch.randn_like(batch["a"]), ode_steps)
    z = rlt_token(actor, modules, s)
    rec = sq_norm(modules["decoder"](z).view_as(a_ref) - a_ref).mean()
    gn_tok = step(modules["opt_token"], bcfg.rlt_rec_weight * rec, grad_clip)
    a, delta = rlt_chunk(modules, z.detach(), a_ref)
    q = critic.q_min(s, a)
    loss = -q.mean() + bcfg.rlt_beta * sq_norm(delta).mean()
    gn = step(modules["opt_head"], loss, grad_clip)
    return {"actor/loss": loss.item(), "actor/grad_norm": gn, "actor/rec": rec.item(),
            "actor/token_grad_norm": gn_tok, "actor/q_policy": q.mean().item(),
            "actor/delta_norm": sq_norm(delta).sqrt().mean().item()}


# ============================================================================ critic gradient: QAM
def qam_sigma2(t, h):
    """sigma(t)^2 = 2 (1 - t) / t of the memoryless SDE of the path x_t = (1 - t) x0 + t x1, offset
    by h (QAM)."""
    return 2.0 * (1.0 - t + h) / (t + h)


def qam_trajectory(actor, base, q_fn, s, x0, T, inv_temp, clip_adj=True, generator=None):
    """Forward (no graph): the memoryless SDE of the current flow,
    x_{i+1} = x_i + h (2 v(x_i, t_i) - x_i/(t_i+h)) + sqrt(h) sigma_i eps_i, t_i = i h, h = 1/T, the
    last step the base's ODE (as QAM).  Backward, the lean adjoint (Adjoint Matching, with the base
    drift b(x, t) = 2 v_base(x, t) - x/(t + h)): lambda_T = inv_temp grad_a Q(s, clip(x_T)),
    lambda_i = (d x_{i+1} / d x_i)^T lambda_{i+1} under the base, the exact transpose of the base's
    step (one VJP of v_base per step, as flowdpg.dpg_adjoint_grad).  lambda is the negative of
    Adjoint Matching's a~.  Returns (xs, v_base(x_i, t_i), lambda_i) for i = 0..T-1, and x_T."""
    B, h = x0.shape[0], 1.0 / T
    tt = [torch.full((B,), i * h, device=x0.device, dtype=x0.dtype) for i in range(T)]
    xs, x = [], x0
    with torch.no_grad():
        for i in range(T):
            xs.append(x)
            if i < T - 1:
                eps = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
                x = (x + h * (2 * actor(x, tt[i], s) - x / (i * h + h))
                     + math.sqrt(h * qam_sigma2(i * h, h)) * eps)
            else:
                x = x + h * base(x, tt[i], s)
    q_at = (lambda s_, a: q_fn(s_, a.clamp(-1.0, 1.0))) if clip_adj else q_fn
    lam = inv_temp * q_gradient(q_at, s, x)
    vbs, lams = [None] * T, [None] * T
    for i in reversed(range(T)):
        xi = xs[i].detach().requires_grad_(True)
        with torch.enable_grad():
            vb = base(xi, tt[i], s)
            (jv,) = torch.autograd.grad(vb, xi, grad_outputs=lam)
        lam = lam + h * jv if i == T - 1 else lam + h * (2 * jv - lam / (i * h + h))
        vbs[i], lams[i] = vb.detach(), lam.detach()
    return xs, vbs, lams, x


def qam_update(actor, opt_actor, modules, critic, batch, bcfg, ode_steps, grad_clip):
    """QAM (Li et al. 2026, Q-learning with adjoint matching): the critic gradient becomes step-wise
    supervision of v_theta.  Along a no-grad memoryless-SDE trajectory of the current flow
    (qam_trajectory) the lean adjoint lambda_i is propagated back from inv_temp grad_a Q at the end;
    the adjoint-matching loss ||2 (v_theta - v_base) / sigma_i - sigma_i lambda_i||^2
    = (4 / sigma_i^2) ||v_theta(x_i, t_i, s) - v*_i||^2, v*_i = v_base(x_i, t_i, s)
    + (sigma_i^2 / 2) lambda_i, is averaged over the T steps (the integral over t).  Its minimiser
    tilts the base toward pi_base(a|s) exp(inv_temp Q(s, a)).
    Choices: base = EMA (rate 0.005) of a BC flow trained alongside by flow matching (QAM's slow
    actor and its target; qam_train_base False: a frozen copy of the given actor instead); the
    fine-tuned flow is the actor, non-residual; grad of the target twin minimum at clip(x_1) (QAM's
    defaults); inv_temp 0.3 (QAM's default, not retuned to this reward's scale); steps averaged
    rather than summed (a 1/T rescaling); one gradient per step accumulated (memory O(B), same
    gradient as one batched pass); no best-of-n or FQL/edit heads."""
    s, T, h = batch["s"], ode_steps, 1.0 / ode_steps
    base, metrics = modules["base"], {}
    if "bc" in modules:  # QAM's slow BC flow; its EMA is the base
        loss_bc, bc = weighted_fm_loss(modules["bc"], s, batch["a"], None, bcfg.mu_cons)
        metrics["actor/bc"], metrics["actor/bc_grad_norm"] = bc.item(), step(modules["opt_bc"],
                                                                             loss_bc, grad_clip)
        ema_update(base, modules["bc"], bcfg.qam_base_ema)

    def q_fn(s_, a):
        return critic.q_min(s_, a, target=bcfg.qam_target_critic)
    xs, vbs, lams, x1 = qam_trajectory(actor, base, q_fn, s, torch.randn_like(batch["a"]), T,
                                       bcfg.qam_inv_temp, bcfg.qam_clip_adj)
    params = opt_params(opt_actor)
    grads, total = [torch.zeros_like(p) for p in params], 0.0
    for i in range(T):
        s2 = qam_sigma2(i * h, h)
        ti = torch.full((s.shape[0],), i * h, device=s.device, dtype=s.dtype)
        li = (4.0 / s2) * sq_norm(actor(xs[i], ti, s) - (vbs[i] + 0.5 * s2 * lams[i])).mean() / T
        for g, gi in zip(grads, torch.autograd.grad(li, params, allow_unused=True)):
            if gi is not None:
                g += gi
        total += li.item()
    gn = apply_grads(opt_actor, params, grads, grad_clip)
    with torch.no_grad():
        q = q_fn(s, x1.clamp(-1.0, 1.0))
    metrics.update({"actor/loss": total, "actor/grad_norm": gn, "actor/q_policy": q.mean().item(),
                    "actor/adj_norm": sq_norm(lams[-1]).sqrt().mean().item()})
    return metrics


# ========================================================================== the table of baselines
# Each baseline's own modules and optimisers (AdamW at lr): f(actor, S, C, bcfg, opt, device) ->
# dict, where S is the state size, C = H * A the flattened chunk and opt(*modules) makes an
# optimiser.
def rabc_modules(actor, S, C, bcfg, opt, device):
    return {"stats": {"n": 0, "mean": 0.0, "m2": 0.0}}  # running progress-delta statistics (Eq. 8)


def no_modules(actor, S, C, bcfg, opt, device):
    return {}


def dsrl_modules(actor, S, C, bcfg, opt, device):
    na, nc = (mlp(S, bcfg.hidden, bcfg.layers, out=C).to(device),
              mlp(S + C, bcfg.hidden, bcfg.layers).to(device))
    return {"noise_actor": na, "noise_critic": nc, "opt_noise_actor": opt(na),
            "opt_noise_critic": opt(nc)}


def pld_modules(actor, S, C, bcfg, opt, device):
    res = zero_last(mlp(S + C, bcfg.hidden, bcfg.layers, out=C)).to(device)
    return {"residual": res, "opt_residual": opt(res)}


def rlt_modules(actor, S, C, bcfg, opt, device):
    hid, lay, z = bcfg.hidden, bcfg.layers, bcfg.rlt_z_dim
    enc, dec = mlp(actor.cfg.dim, hid, lay, out=z).to(device), mlp(z, hid, lay, out=C).to(device)
    ah = zero_last(mlp(z + C, hid, lay, out=C)).to(device)
    return {"encoder": enc, "decoder": dec, "actor_head": ah, "opt_token": opt(enc, dec),
            "opt_head": opt(ah)}


def qam_modules(actor, S, C, bcfg, opt, device):
    modules = {"base": copy.deepcopy(actor).requires_grad_(False)}
    if bcfg.qam_train_base:
        bc = copy.deepcopy(actor).requires_grad_(True)
        modules.update(bc=bc, opt_bc=opt(bc))
    return modules


# Each baseline's deployed chunk: f(actor, modules, s, x0, T, bcfg) -> (B, H, A), without a graph.
def ode_chunk(actor, modules, s, x0, T, bcfg):
    return sample_actions(actor, s, T, x0=x0)                       # rabc, awr, qam: the flow's ODE


def recap_chunk(actor, modules, s, x0, T, bcfg):
    return euler_integrate(lambda x, t, s_: recap_velocity(actor, x, t, s_, bcfg.recap_w), s, x0, T)


def dsrl_chunk(actor, modules, s, x0, T, bcfg):
    return sample_actions(actor, s, T,
                          x0=dsrl_noise(actor, modules, s, bcfg) + bcfg.dsrl_sample_std * x0)


def pld_deployed(actor, modules, s, x0, T, bcfg):
    return pld_chunk(modules, s, sample_actions(actor, s, T, x0=x0), bcfg)[0]


def rlt_deployed(actor, modules, s, x0, T, bcfg):
    return rlt_chunk(modules, rlt_token(actor, modules, s), sample_actions(actor, s, T, x0=x0))[0]


# name: its family (Table main_airpods), its own modules, its actor step, its deployed chunk;
# frozen_base: it starts from the trained BC actor, which stays frozen; state_plus: inputs its actor
# reads besides s; batch_keys: what its step reads besides s and a.
BASELINES = {
    "rabc": dict(family="value-conditioning", modules=rabc_modules, update=rabc_update,
                 chunk=ode_chunk, batch_keys=("phi", "phi_next")),
    "awr": dict(family="value-conditioning", modules=no_modules, update=awr_update,
                chunk=ode_chunk),
    "recap": dict(family="value-conditioning", modules=no_modules, update=recap_update,
                  chunk=recap_chunk, state_plus=2),
    "dsrl": dict(family="auxiliary-module", modules=dsrl_modules, update=dsrl_update,
                 chunk=dsrl_chunk, frozen_base=True),
    "pld": dict(family="auxiliary-module", modules=pld_modules, update=pld_update,
                chunk=pld_deployed, frozen_base=True),
    "rlt": dict(family="auxiliary-module", modules=rlt_modules, update=rlt_update,
                chunk=rlt_deployed, frozen_base=True),
    "qam": dict(family="critic-gradient", modules=qam_modules, update=qam_update, chunk=ode_chunk),
}
METHODS = tuple(BASELINES)
FAMILY = {m: b["family"] for m, b in BASELINES.items()}
FROZEN_BASE = {m for m, b in BASELINES.items() if b.get("frozen_base")}


# ============================================================================ interface
def make_modules(method, actor, obs_dim, act_dim, horizon, bcfg, lr, device="cpu"):
    """The method's own modules and optimisers (AdamW at lr), {} when it has none.  For recap,
    `actor` is the (S + 2)-input VelocityField of make_recap_actor; for FROZEN_BASE methods, the
    trained BC actor."""
    check_method(method)
    cfg = actor.cfg
    S = obs_dim + BASELINES[method].get("state_plus", 0)
    if (cfg.state_dim, cfg.horizon, cfg.action_dim) != (S, horizon, act_dim):
        raise ValueError(f"{method}: actor has (state_dim, horizon, action_dim) = ({cfg.state_dim},"
                         f" {cfg.horizon}, {cfg.action_dim}), expected ({S}, {horizon}, {act_dim})"
                         + (" (recap's actor reads [s, is_good, is_known]: use make_recap_actor)"
                            if BASELINES[method].get("state_plus") else ""))

    def opt(*mods):
        return torch.optim.AdamW([p for mod in mods for p in mod.parameters()], lr=lr,
                                 weight_decay=bcfg.weight_decay)

    return BASELINES[method]["modules"](actor, obs_dim, horizon * act_dim, bcfg, opt, device)


def actor_update(method, actor, opt_actor, modules, critic, batch, bcfg, k, ode_steps, grad_clip):
    """One actor-side step of `method` on the mini-batch (the caller then runs the shared IQL critic
    update).  batch: s (B, S), a (B, H, A), r, s_next, done, phi, phi_next (B,).  Frozen-base
    methods leave actor and opt_actor untouched; no method steps or differentiates the critic head.
    k (the learner step) is unused by these methods.  Returns float metrics prefixed "actor/"."""
    check_method(method)
    cfg, entry = actor.cfg, BASELINES[method]
    check_batch(batch, cfg.state_dim - entry.get("state_plus", 0), cfg.horizon, cfg.action_dim,
                entry.get("batch_keys", ()))
    if ode_steps <= 0:
        raise ValueError(f"ode_steps must be positive, got {ode_steps}")
    return entry["update"](actor, opt_actor, modules, critic, batch, bcfg, ode_steps, grad_clip)


@torch.no_grad()
def sample_chunk(method, actor, modules, s, x0, ode_steps, bcfg):
    """Deployment: the method's policy as a pure function of s (B, S) and the noise x0 (B, H, A)
    -> (B, H, A).  rabc / awr / qam: the flow's ODE; recap: CFG toward "good" with weight recap_w;
    dsrl: the frozen ODE from pi_w(s) (+ dsrl_sample_std x0); pld / rlt: the frozen ODE from x0,
    then their refinement."""
    check_method(method)
    check_chunk_shapes(s, x0)
    return BASELINES[method]["chunk"](actor, modules, s, x0, ode_steps, bcfg)


def modules_state_dict(modules):
    """Checkpointable form of make_modules's dict: modules and optimisers by state_dict, other
    entries copied."""
    return {k: v.state_dict() if hasattr(v, "state_dict") else copy.deepcopy(v)
            for k, v in modules.items()}


def load_modules_state(modules, state):
    """Inverse of modules_state_dict, in place."""
    if set(modules) != set(state):
        raise ValueError(f"the modules' state has keys {sorted(state)}, expected {sorted(modules)}")
    for k, v in list(modules.items()):
        if hasattr(v, "load_state_dict"):
            v.load_state_dict(state[k])
        elif isinstance(v, dict):
            v.clear()
            v.update(copy.deepcopy(state[k]))
        else:
            modules[k] = copy.deepcopy(state[k])


def chunk_sampler(method, pol, modules, cfg, bcfg):
    """A baseline's deployed policy as a pure function (s, x0) -> chunk (the ODE solve and its own
    modules); None for the flow methods, whose policy is the ODE solve of pol alone
    (rollouts.make_policy)."""
    if method not in METHODS:
        return None
    return lambda s, x0: sample_chunk(method, pol, modules, s, x0, cfg.ode_steps, bcfg)
