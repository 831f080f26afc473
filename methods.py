"""The table of methods: each method's actor step, and what else the training loop asks of it.

train.update calls METHODS[method]["actor"] for the actor half of a learner step (Algorithm
alg:main, lines 5-12, for FlowDPG), then the shared IQL critic update where the table's "critic"
says so.  The flow methods are here; each baseline's own step, modules and deployed chunk are in
baselines.BASELINES.
"""
import torch

import baselines
import config
import distributed
from config import flowdpg_cfg
from dit import euler_integrate
from flowdpg import add_grads, dpg_adjoint_grad, dpg_bptt_loss, flowdpg_loss


# Each method's actor step: its loss, backward pass and optimiser step, -> metrics.  v is the actor
# as the loss calls it (DDP(actor) under torchrun, so that backward averages over the ranks).
def clip_and_step(agent, cfg, metrics):
    metrics["actor/grad_norm"] = torch.nn.utils.clip_grad_norm_(agent.actor.parameters(),
                                                                cfg.grad_clip).item()
    agent.opt_actor.step()
    return metrics


def own_chunks(agent, s, like, cfg):
    """The policy's own chunks at states s: its deployed weights (the EMA where there is one), the
    deployment's x0 rule, T Euler steps, no graph."""
    x0 = torch.zeros_like(like) if cfg.x0_zero else torch.randn_like(like)
    with torch.no_grad():
        return euler_integrate(agent.policy, s, x0, cfg.ode_steps)


def flow_actor(agent, v, batch, cfg, k, lam, diagnostics):
    """bc (lam = 0) and flowdpg:
    Eqs. (project), (qgrad), (adaptive), (target), (flowdpgloss), (cons).  Online, with a bc_mask
    and --online-x1 policy, the rows outside the mask take the policy's own chunk as x1."""
    x1, mask = batch["a"], batch.get("bc_mask")
    if mask is not None and cfg.online_x1 == "policy":
        x1 = x1.clone()
        x1[~mask] = own_chunks(agent, batch["s"][~mask], x1[~mask], cfg)
    loss, metrics = flowdpg_loss(v, agent.critic.q_min, batch["s"], x1, lam, flowdpg_cfg(cfg),
                                 diagnostics=diagnostics, bc_mask=mask)
    loss.backward()
    return clip_and_step(agent, cfg, metrics)


def bptt_actor(agent, v, batch, cfg, k, lam, diagnostics):
    """Vanilla DPG through the T Euler steps by autograd (App. A), TD3+BC-scaled, plus (1 - lam)
    L_BC and mu_cons L_cons."""
    loss, metrics = flowdpg_loss(v, None, batch["s"], batch["a"], lam, flowdpg_cfg(cfg),
                                 bc_mask=batch.get("bc_mask"))
    dpg, _, q = dpg_bptt_loss(v, agent.critic.q_min, batch["s"], torch.randn_like(batch["a"]),
                              cfg.ode_steps)
    scale = lam / (q.abs().mean().item() + 1e-6)
    (loss + scale * dpg).backward()
    metrics["actor/q_policy"] = q.mean().item()
    return clip_and_step(agent, cfg, metrics)


def adjoint_actor(agent, v, batch, cfg, k, lam, diagnostics):
    """The same gradient as bptt_actor by the adjoint recursion,
    one Euler step's graph at a time (App. A)."""
    loss, metrics = flowdpg_loss(v, None, batch["s"], batch["a"], lam, flowdpg_cfg(cfg),
                                 bc_mask=batch.get("bc_mask"))
    loss.backward()
    x0 = torch.randn_like(batch["a"])
    grads, _, q = dpg_adjoint_grad(agent.actor, agent.critic.q_min, batch["s"], x0, cfg.ode_steps)
    grads = [g * (lam / (q.abs().mean().item() + 1e-6)) for g in grads]  # this rank's TD3+BC scale
    # autograd.grad bypasses DDP
    add_grads(list(agent.actor.parameters()), distributed.average_grads(grads))
    metrics["actor/q_policy"] = q.mean().item()
    return clip_and_step(agent, cfg, metrics)


def baseline_actor(agent, v, batch, cfg, k, lam, diagnostics):
    """A baseline of Table main_airpods: its own step and optimisers (baselines.BASELINES)."""
    return baselines.actor_update(agent.method, agent.actor, agent.opt_actor, agent.modules,
                                  agent.critic, batch, agent.bcfg, k, cfg.ode_steps, cfg.grad_clip)


# name: its actor step; critic: it learns the twin critics and V (BC does not, and its lam is 0);
# online: it has an online phase (BC is the offline reference); dpg: it follows grad_a Q, so the toy
# logs the cosine of its update with BPTT-DPG's
METHODS = {
    "bc": dict(actor=flow_actor, critic=False, online=False, dpg=False),
    "flowdpg": dict(actor=flow_actor, critic=True, online=True, dpg=True),
    "bptt": dict(actor=bptt_actor, critic=True, online=True, dpg=True),
    "adjoint": dict(actor=adjoint_actor, critic=True, online=True, dpg=True),
    **{m: dict(actor=baseline_actor, critic=True, online=True, dpg=False)
       for m in baselines.BASELINES},
}
assert tuple(METHODS) == config.METHODS, "config.METHODS names the methods of this table"
