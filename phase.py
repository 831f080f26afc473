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
    deployed_modules: dict = None           # online, a baseline: its modules as deployed
    on_buf: dict = None           # D_on
    n_episodes: int = 0           # online episodes so far (their env seeds follow on)
    n_kept: int = 0               # of them, the episodes in D_on (unstable ones are discarded)
    n_chunks: int = 0             # the executed chunks of the episodes in D_on
    n_success: int = 0            # the successful episodes in D_on
    n_stopped: int = 0            # the episodes in D_on that --online-stop-z ended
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
    phase = Phase(name, n_steps, os.path.join(run, f"ckpt_{name}.pt"),
                  torch.Generator().manual_seed(
                   seed_stream(cfg.seed, "batches_online" if online else "batches_offline",
                               1_000_003 * WORLD.rank)),
                  torch.Generator().manual_seed(seed_stream(cfg.seed, "rollout_x0")),
                  deployed, copy.deepcopy(agent.modules) if online else None)
    if cfg.resume and os.path.exists(phase.path):
        resume_phase(phase, agent)
        if phase.done:
            return phase
    # lines logged after the checkpoint (all of them where there was none) go again
    if cfg.resume:
        logger.truncate(name, phase.k0 if phase.k0 else -1)
    return phase


def resume_phase(phase, agent):
    ckpt = load_ckpt(phase.path, agent)
    phase.k0, phase.on_buf, phase.done = ckpt["step"], ckpt.get("on_buf"), bool(ckpt.get("done"))
    phase.n_episodes = ckpt.get("n_eps", 0)
    phase.n_kept, phase.n_chunks = ckpt.get("n_kept", phase.n_episodes), ckpt.get("n_chunks", 0)
    phase.n_success = ckpt.get("n_success", 0)
    phase.n_stopped = ckpt.get("n_stopped", 0)
    if phase.on_buf is not None and "ep_success" not in phase.on_buf:  # older than the field
        phase.on_buf["ep_success"] = torch.zeros_like(phase.on_buf["r"])
    # one per torchrun rank (distributed.py)
    ranks = ckpt.get("rank_states", [ckpt])
    if len(ranks) != WORLD.size:
        raise ValueError(f"{phase.path} was written by {len(ranks)} rank(s); resume it with the "
                         f"same number (torchrun --nproc_per_node {len(ranks)}), not {WORLD.size}")
    phase.gen.set_state(ranks[WORLD.rank]["gen"])
    phase.pol_gen.set_state(ranks[WORLD.rank]["pol_gen"])
    set_rng_state(ranks[WORLD.rank]["rng"])
    if phase.online:
        phase.deployed.load_state_dict(ckpt["deployed"])
        baselines.load_modules_state(phase.deployed_modules, ckpt["deployed_extra"])
    print(f"[{phase.name}] resumed at step {phase.k0}/{phase.n_steps}")


def save_phase(phase, agent, k):
    """The phase's checkpoint at step k: the agent, every random stream, D_on and the deployed
    policy."""
    state = {"gen": phase.gen.get_state(), "pol_gen": phase.pol_gen.get_state(),
             "on_buf": phase.on_buf, "n_eps": phase.n_episodes, "n_kept": phase.n_kept,
             "n_chunks": phase.n_chunks, "n_success": phase.n_success,
             "n_stopped": phase.n_stopped, "done": k == phase.n_steps}
    if phase.online:
        state.update(deployed=phase.deployed.state_dict(),
                     deployed_extra=baselines.modules_state_dict(phase.deployed_modules))
    if WORLD.size > 1:                             # every rank's draws, for --resume under torchrun
        state["rank_states"] = distributed.gather({"gen": phase.gen.get_state(),
                                                   "pol_gen": phase.pol_gen.get_state(),
                                                   "rng": rng_state()})
    if WORLD.rank == 0:
        save_ckpt(phase.path, agent, phase.name, k, state)
