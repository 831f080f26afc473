"""FlowDPG actor objective (Sec. 3.2) and the vanilla DPG reference it approximates
(Eq. vanilla_dpg, App. A).

Flow time: noise at t = 0 (see dit.py).  x_t = (1 - t) x0 + t x1, u_t = x1 - x0.
Shapes: s (B, S); action chunks x0, x1, x_t, v (B, H, A) in normalised action space; t (B,).
``q_fn(s, a)`` is any differentiable chunk critic (B, S), (B, H, A) -> (B,): in training the
twin-critic minimum min_i Q_phi_i (iql.py), in the checks the toy's analytical Q (toy_env.py).
Norms ||.|| are taken per sample over the whole chunk (H * A numbers); losses are per-sample sums of
squares, averaged over B.

FlowDPG, one actor update (Algorithm alg:main, lines 5-12):
    Eq. (project)     a_hat = x_t + (1 - t) v_theta(x_t, t, s)          computed without a graph
    Eq. (qgrad)       g = grad_a_hat min_i Q_phi_i(s, a_hat)              no gradient into phi
    Eq. (adaptive)    Delta = alpha ||u_t|| / (||g|| + eps) * g           (ablation: raw alpha g)
    Eq. (target)      a* = a_hat + Delta,  u*_t = a* - x0
    Eq. (flowdpgloss) L = lam ||v - u*_t||^2 + (1 - lam) ||v - u_t||^2,
                      lam = lam_max min(k / N_warmup, 1)
    Eq. (cons)        L_cons = ||a_hat - x1||^2 = (1 - t)^2 ||v - u_t||^2
                      (weight mu_cons; ablation: off)
With v exact (v = u_t), d/dtheta of L is -2 lam alpha ||u_t|| g / (||g|| + eps) . dv/dtheta
(Eq. flowdpg_grad_recap, eps -> 0 gives g_hat).

Vanilla DPG on the ODE actor (App. A): L_DPG = -Q(s, x1(x0; theta)), grad = -g^T dx1/dtheta.
    ``dpg_bptt_loss``   discrete form: autograd through the T Euler steps (memory O(T)).
    ``dpg_adjoint_grad`` adjoint form: integrate lambda backward, lambda_T = g,
                         lambda_i = lambda_{i+1} + (1/T) (dv/dx)^T lambda_{i+1}, accumulating
                         -(1/T) lambda_{i+1}^T dv/dtheta at each step (one step's graph at a time).
The two give the same gradient (the adjoint recursion is the exact transpose of the Euler step).
"""
from dataclasses import dataclass

import torch

from dit import euler_integrate


@dataclass
class FlowDPGConfig:
    alpha: float = 0.5          # guidance scale alpha (Table hyperparams)
    eps: float = 1e-6           # numerical stabiliser epsilon
    lambda_max: float = 0.5     # lambda_max
    n_warmup: int = 2000        # N_warmup, steps of the linear lambda warm-up
    mu_cons: float = 1.0        # consistency weight mu_cons
    use_cons: bool = True       # ablation switch: False drops Eq. (cons)
    adaptive: bool = True       # ablation switch: False uses the raw shift alpha * g


def check_chunk_shapes(s, *chunks):
    """Clear one-line errors for mismatched inputs to the losses."""
    if s.dim() != 2:
        raise ValueError(f"state embedding s must be (B, S), got shape {tuple(s.shape)}")
    for x in chunks:
        if x.dim() != 3 or x.shape[0] != s.shape[0]:
            raise ValueError(f"action chunks must be (B, H, A) with B = {s.shape[0]} like s, "
                             f"got {tuple(x.shape)}")
        if x.shape != chunks[0].shape:
            raise ValueError(f"action chunks disagree in shape: {tuple(chunks[0].shape)} vs "
                             f"{tuple(x.shape)}")


def sq_norm(x):
    """Per-sample ||x||^2 over the chunk: (B, H, A) -> (B,)."""
    return x.pow(2).flatten(1).sum(-1)


def per_chunk(t):
    return t.view(-1, 1, 1)


def lambda_schedule(step, lambda_max, n_warmup):
    """lam_k = lam_max * min(k / N_warmup, 1)  (Algorithm alg:main, line 11)."""
    return lambda_max if n_warmup <= 0 else lambda_max * min(step / n_warmup, 1.0)


def interpolate(x0, x1, t):
    """x_t = (1 - t) x0 + t x1 and u_t = x1 - x0 (flow matching, noise at t = 0)."""
    return (1 - per_chunk(t)) * x0 + per_chunk(t) * x1, x1 - x0


@torch.no_grad()
def project_clean_action(x_t, t, v_t):
    """Eq. (project): a_hat = x_t + (1 - t) v_theta(x_t, t, s), detached (no graph)."""
    return (x_t + (1 - per_chunk(t)) * v_t).detach()


def q_gradient(q_fn, s, a_hat):
    """Eq. (qgrad): g = grad_a min_i Q(s, a) at a = a_hat.  Only a_hat is differentiated, so the
    critic's parameters receive no gradient; g is returned detached."""
    a = a_hat.detach().requires_grad_(True)
    with torch.enable_grad():
        q = q_fn(s.detach(), a)
        (g,) = torch.autograd.grad(q.sum(), a)
    return g.detach()


def adaptive_shift(g, u_t, alpha, eps, adaptive=True):
    """Eq. (adaptive): Delta = alpha ||u_t|| / (||g|| + eps) * g, norms per sample; raw alpha g if
    not adaptive."""
    if not adaptive:
        return alpha * g
    scale = alpha * sq_norm(u_t).sqrt() / (sq_norm(g).sqrt() + eps)
    return per_chunk(scale) * g


def flow_terms(v, s, x1, x0=None, t=None, generator=None):
    """Shared flow-matching quantities for one mini-batch: x0, t, x_t, u_t,
    v_t = v_theta(x_t, t, s)."""
    check_chunk_shapes(s, x1)
    B = x1.shape[0]
    x0 = (torch.randn(x1.shape, generator=generator, device=x1.device, dtype=x1.dtype) if x0 is None
          else x0)
    t = torch.rand(B, generator=generator, device=x1.device, dtype=x1.dtype) if t is None else t
    check_chunk_shapes(s, x1, x0)
    if t.shape != (B,):
        raise ValueError(f"flow time t must be (B,) = ({B},), got {tuple(t.shape)}")
    x_t, u_t = interpolate(x0, x1, t)
    return {"x0": x0, "t": t, "x_t": x_t, "u_t": u_t, "v_t": v(x_t, t, s)}


def flowdpg_loss(v, q_fn, s, x1, lam, cfg: FlowDPGConfig, x0=None, t=None, generator=None,
                 diagnostics=True, bc_mask=None):
    """Actor loss L_FlowDPG + mu_cons L_cons (Eqs. flowdpgloss, cons) -> (loss, metrics).

    lam = 0 or q_fn = None is plain flow-matching BC (+ the consistency term); the critic is then
    not queried.
    diagnostics=False skips the Q-discrepancy |Q(s, a_hat) - Q(s, x1)| (two extra critic passes).
    bc_mask (B,) bools, an option of the online phase (not in the paper; --online-bc-rows): L_BC and
    L_cons are averaged over those rows only, L_distill over all of them.  None: every row, as
    Algorithm 1.
    """
    f = flow_terms(v, s, x1, x0, t, generator)
    x0, t, x_t, u_t, v_t = f["x0"], f["t"], f["x_t"], f["u_t"], f["v_t"]
    a_hat = project_clean_action(x_t, t, v_t)                               # Eq. (project)
    rows = (lambda x: x.mean()) if bc_mask is None else \
        (lambda x: (x * bc_mask).sum() / bc_mask.sum().clamp_min(1))        # the rows L_BC imitates
    bc = rows(sq_norm(v_t - u_t))                                           # L_BC
    cons = rows(sq_norm(x_t + (1 - per_chunk(t)) * v_t - x1))               # Eq. (cons), with graph
    loss = (1 - lam) * bc + (cfg.mu_cons * cons if cfg.use_cons else 0.0)
    m = {"actor/bc": bc.item(), "actor/cons": cons.item(), "actor/lambda": float(lam),
         "actor/proj_err": sq_norm(a_hat - x1).sqrt().mean().item()}
    if lam > 0 and q_fn is not None:
        g = q_gradient(q_fn, s, a_hat)                                      # Eq. (qgrad)
        delta = adaptive_shift(g, u_t, cfg.alpha, cfg.eps, cfg.adaptive)    # Eq. (adaptive)
        u_star = (a_hat + delta) - x0                                       # Eq. (target)
        distill = sq_norm(v_t - u_star).mean()                              # L_distill
        loss = loss + lam * distill                                         # Eq. (flowdpgloss)
        m.update({"actor/distill": distill.item(), "actor/g_norm": sq_norm(g).sqrt().mean().item()})
        if diagnostics:
            with torch.no_grad():
                m["actor/q_disc"] = (q_fn(s, a_hat) - q_fn(s, x1)).abs().mean().item()
    m["actor/loss"] = loss.item()
    return loss, m


# ------------------------------------------------------------- vanilla DPG through the ODE (App. A)
def dpg_bptt_loss(v, q_fn, s, x0, T):
    """Surrogate whose theta-gradient is the vanilla DPG gradient, by BPTT through T Euler steps.

    x1 = ODE(x0) keeps the graph; g = grad_a Q(s, x1) is computed without touching the critic's
    parameters; loss = -(1/B) sum_b g_b . x1_b, so
    d loss / d theta = -(1/B) sum_b g_b^T dx1_b/dtheta (Eq. app_dpg_chain).
    Returns (loss, x1 detached, Q(s, x1)).
    """
    check_chunk_shapes(s, x0)
    x1 = euler_integrate(v, s, x0, T)
    g = q_gradient(q_fn, s, x1)
    with torch.no_grad():
        q = q_fn(s, x1)
    return -(g * x1).flatten(1).sum(-1).mean(), x1.detach(), q


def dpg_adjoint_grad(v, q_fn, s, x0, T, params=None):
    """Vanilla DPG gradient by the adjoint method (App. A, adjoint form), memory O(1) in T.

    Forward: Euler without a graph, storing x_0 .. x_T.  Backward: lambda_T = g (per sample), then
    for i = T-1 .. 0: one vector-Jacobian product of v at (x_i, t_i) with lambda_{i+1} gives
    (dv/dx)^T lambda and (dv/dtheta)^T lambda;
    lambda_i = lambda_{i+1} + (1/T)(dv/dx)^T lambda_{i+1}, and
    grad_theta -= (1/T)(dv/dtheta)^T lambda_{i+1} / B.  Returns (list of grads aligned with params,
    x1, Q).
    """
    check_chunk_shapes(s, x0)
    params = [p for p in v.parameters() if p.requires_grad] if params is None else list(params)
    B, dt = x0.shape[0], 1.0 / T
    xs = [x0]
    with torch.no_grad():
        for i in range(T):
            ti = torch.full((B,), i * dt, device=x0.device, dtype=x0.dtype)
            xs.append(xs[-1] + dt * v(xs[-1], ti, s))
    lam = q_gradient(q_fn, s, xs[-1])                                        # lambda(1) = g
    grads = [torch.zeros_like(p) for p in params]
    for i in reversed(range(T)):
        xi = xs[i].detach().requires_grad_(True)
        ti = torch.full((B,), i * dt, device=x0.device, dtype=x0.dtype)
        with torch.enable_grad():
            vi = v(xi, ti, s)
            vjp = torch.autograd.grad(vi, [xi, *params], grad_outputs=lam, allow_unused=True)
        for k, gp in enumerate(vjp[1:]):
            if gp is not None:
                grads[k] -= dt * gp / B
        lam = lam + dt * vjp[0]                                      # backward Euler step of lambda
    with torch.no_grad():
        q = q_fn(s, xs[-1])
    return grads, xs[-1], q


def add_grads(params, grads, scale=1.0):
    """p.grad += scale * grad (used to apply the adjoint gradient as an actor update)."""
    for p, gp in zip(params, grads):
        p.grad = scale * gp if p.grad is None else p.grad + scale * gp


def flat(grads, params):
    """Concatenate a list of per-parameter gradients (None = zero) into one vector."""
    return torch.cat([(g if g is not None else torch.zeros_like(p)).flatten()
                      for g, p in zip(grads, params)])


def update_direction_cosine(v, q_fn, s, x1, T, cfg: FlowDPGConfig, x0=None, t=None):
    """Cosine, in parameter space, between the FlowDPG critic-driven update and the BPTT-DPG
    gradient.

    FlowDPG: the g-dependent part of d L_FlowDPG / d theta, i.e. -2 lam Delta^T dv/dtheta
    (Eq. flowdpg_grad_recap; lam only scales it).  BPTT-DPG: -g(x1)^T dx1/dtheta from the same x0
    and s.  Both are gradients of losses (descent directions are their negatives).  Leaves v's
    .grad untouched.
    """
    params = [p for p in v.parameters() if p.requires_grad]
    f = flow_terms(v, s, x1, x0, t)
    a_hat = project_clean_action(f["x_t"], f["t"], f["v_t"])
    delta = adaptive_shift(q_gradient(q_fn, s, a_hat), f["u_t"], cfg.alpha, cfg.eps, cfg.adaptive)
    d_flow = torch.autograd.grad(-(delta * f["v_t"]).flatten(1).sum(-1).mean(), params,
                                 allow_unused=True)
    loss_bptt, _, _ = dpg_bptt_loss(v, q_fn, s, f["x0"], T)
    d_bptt = torch.autograd.grad(loss_bptt, params, allow_unused=True)
    return torch.nn.functional.cosine_similarity(flat(d_flow, params), flat(d_bptt, params),
                                                 dim=0).item()
