"""A training phase's state (train.train_phase): what it carries from step to step, and its
checkpoint, made fresh, resumed (--resume: every random stream, D_on, the deployed policy) or saved.
"""
import copy
import os
from dataclasses import dataclass, field

import torch

import baselines
import distributed
from checkpoints import load_ckpt, rng_state, save_ckpt, set_rng_state
from config import seed_stream
from distributed import WORLD
from dit import VelocityField


@dataclass
class Phase:
    """What a phase carries from step to step, and what its checkpoint saves besides the agent."""
    name: str
    n_steps: int
    path: str                     # its checkpoint, ckpt_<name>.pt
    gen: torch.Generator          # the mini-batches
    pol_gen: torch.Generator      # x0 of the in-process rollouts
    deployed: VelocityField = None        # online: the policy the rollouts run, synced every N_sync
    deployed_extra: dict = None           # online, a baseline: its modules as deployed
    on_buf: dict = None           # D_on
    n_episodes: int = 0           # online episodes so far (their env seeds follow on)
    n_kept: int = 0               # of them, the episodes in D_on (unstable ones are discarded)
    n_chunks: int = 0             # the executed chunks of the episodes in D_on
    k0: int = 0                   # the last step done (a resumed phase)
    done: bool = False            # --resume found the phase finished
    workers: list = field(default_factory=list)
    d_on_metrics: dict = field(default_factory=dict)
    cos_history: list = field(default_factory=list)

    @property
    def online(self):
        return self.deployed is not None


def start_phase(agent, name, cfg, n_steps, run, logger, deployed):
    """A phase's state: fresh, or (--resume) as its checkpoint left it."""
    online = deployed is not None
    ph = Phase(name, n_steps, os.path.join(run, f"ckpt_{name}.pt"),
               torch.Generator().manual_seed(
                   seed_stream(cfg.seed, "batches_online" if online else "batches_offline",
                               1_000_003 * WORLD.rank)),
               torch.Generator().manual_seed(seed_stream(cfg.seed, "rollout_x0")),
               deployed, copy.deepcopy(agent.extra) if online else None)
    if cfg.resume and os.path.exists(ph.path):
        resume_phase(ph, agent)
        if ph.done:
            return ph
    # lines logged after the checkpoint (all of them where there was none) go again
    if cfg.resume:
        logger.truncate(name, ph.k0 if ph.k0 else -1)
    return ph


def resume_phase(ph, agent):
    st = load_ckpt(ph.path, agent)
    ph.k0, ph.on_buf, ph.n_episodes, ph.done = (st["step"], st.get("on_buf"), st.get("n_eps", 0),
                                                bool(st.get("done")))
    ph.n_kept, ph.n_chunks = st.get("n_kept", ph.n_episodes), st.get("n_chunks", 0)
    if ph.on_buf is not None and "ep_success" not in ph.on_buf:  # a checkpoint older than the field
        ph.on_buf["ep_success"] = torch.zeros_like(ph.on_buf["r"])
    # one per torchrun rank (distributed.py)
    ranks = st.get("rank_states", [st])
    if len(ranks) != WORLD.size:
        raise ValueError(f"{ph.path} was written by {len(ranks)} rank(s); resume it with the same "
                         f"number (torchrun --nproc_per_node {len(ranks)}), not {WORLD.size}")
    ph.gen.set_state(ranks[WORLD.rank]["gen"])
    ph.pol_gen.set_state(ranks[WORLD.rank]["pol_gen"])
    set_rng_state(ranks[WORLD.rank]["rng"])
    if ph.online:
        ph.deployed.load_state_dict(st["deployed"])
        baselines.load_extra_state(ph.deployed_extra, st["deployed_extra"])
    print(f"[{ph.name}] resumed at step {ph.k0}/{ph.n_steps}")


def save_phase(ph, agent, k):
    """The phase's checkpoint at step k: the agent, every random stream, D_on and the deployed
    policy."""
    state = {"gen": ph.gen.get_state(), "pol_gen": ph.pol_gen.get_state(), "on_buf": ph.on_buf,
             "n_eps": ph.n_episodes, "n_kept": ph.n_kept, "n_chunks": ph.n_chunks,
             "done": k == ph.n_steps}
    if ph.online:
        state.update(deployed=ph.deployed.state_dict(),
                     deployed_extra=baselines.extra_state_dict(ph.deployed_extra))
    if WORLD.size > 1:                             # every rank's draws, for --resume under torchrun
        state["rank_states"] = distributed.gather({"gen": ph.gen.get_state(),
                                                   "pol_gen": ph.pol_gen.get_state(),
                                                   "rng": rng_state()})
    if WORLD.rank == 0:
        save_ckpt(ph.path, agent, ph.name, k, state)
