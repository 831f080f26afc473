"""The data-parallel learner: `torchrun --nproc_per_node N train.py ...` runs N ranks of
Algorithm alg:main.

    torchrun --standalone --nproc_per_node 2 train.py --env toy                 # 2 CPU ranks (gloo)
    torchrun --standalone --nproc_per_node 8 train.py --env airpods --preset paper --device cuda
                                                                                # 8 GPUs (NCCL)

What each rank does (a plain `python train.py` is world size 1: nothing here is active and the run
is that of a single process):
- PyTorch's DistributedDataParallel wraps the actor v_theta and the critics (the value head's
  Eqs. (vloss) and (qloss) as one module, iql.CriticObjective), so each backward averages the
  gradients over the ranks; the adjoint-DPG gradient, which is computed by torch.autograd.grad
  outside DDP's hooks, is averaged with one all_reduce per tensor (``average_grads``).  Every rank
  steps the same optimiser on the same averaged gradient, so the weights stay identical
  (``check_in_sync`` verifies it at the end of each phase).
- Each rank draws its own batch_size / N samples of every mini-batch from its own generator, so the
  global batch is the configured one.  The flow noise (x0, t) is drawn per rank too.
- Rank 0 alone prints, logs, evaluates, writes the run folder and checkpoints, and holds the rollout
  workers (or collects the in-process rollouts).  It broadcasts each new set of episodes to the
  other ranks, so D_on is the same on every rank and rank 0's checkpoint holds all of it; every
  rank's generator states are gathered into that checkpoint, so `--resume` under torchrun (with the
  same N) continues every rank.  Holding the workers on rank 0 keeps D_on and the checkpoint in one
  place; workers split across ranks would give each rank its own D_on, which a single checkpoint
  could not restore.
- The baselines (baselines.py) step their own optimisers inside their update functions and are not
  data-parallel: under torchrun they are refused before any work starts.
"""
import datetime
import os
import sys
import threading
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from rollouts import exit_with_parent


@dataclass
class World:
    rank: int = 0
    size: int = 1
    local_rank: int = 0


WORLD = World()        # this process's place; init() fills it in (modules import this one object)


def init(device):
    """Join the process group that torchrun describes (WORLD_SIZE, RANK, LOCAL_RANK in the
    environment): gloo on CPU, NCCL on CUDA.  Returns the device this rank uses (cuda:<local rank>
    on CUDA).  World size 1 (no torchrun) does nothing.  Ranks other than 0 print nothing (their
    stdout goes to /dev/null; errors still reach stderr).  Each rank exits if torchrun dies, even by
    SIGKILL (rollouts.exit_with_parent), rather than wait in a collective until the 2-hour
    timeout."""
    if int(os.environ.get("WORLD_SIZE", "1")) == 1:
        return device
    cuda = device.startswith("cuda")
    if not dist.is_initialized():
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        if cuda:
            torch.cuda.set_device(local_rank)
        dist.init_process_group("nccl" if cuda else "gloo", timeout=datetime.timedelta(hours=2))
        WORLD.rank, WORLD.size, WORLD.local_rank = (dist.get_rank(), dist.get_world_size(),
                                                    local_rank)
        # exit if torchrun is killed
        threading.Thread(target=exit_with_parent, args=(os.getppid(),), daemon=True).start()
        if WORLD.rank:
            sys.stdout = open(os.devnull, "w")
    return f"cuda:{WORLD.local_rank}" if cuda else device


def shutdown():
    """Leave the process group (a barrier first: a rank that leaves while another still talks aborts
    gloo)."""
    if dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def barrier():
    if WORLD.size > 1:
        dist.barrier()


def wrap(module):
    """The module DDP-wrapped (world size > 1), or the module itself."""
    if WORLD.size == 1:
        return module
    dev = next(module.parameters()).device
    return DistributedDataParallel(module, device_ids=[dev.index] if dev.type == "cuda" else None)


def comm_device():
    """Where collectives take their tensors: this rank's GPU under NCCL, None (the CPU) under
    gloo."""
    return torch.device("cuda", WORLD.local_rank) if dist.get_backend() == "nccl" else None


def average_grads(grads):
    """Average a list of gradient tensors (None: skipped) over the ranks, in place; returns it."""
    if WORLD.size > 1:
        for g in grads:
            if g is not None:
                dist.all_reduce(g, op=dist.ReduceOp.SUM)
                g.div_(WORLD.size)
    return grads


def mean_metrics(m):
    """The logged scalars averaged over the ranks: the losses of the global batch (one
    all_reduce)."""
    if WORLD.size == 1 or not m:
        return m
    keys = sorted(m)
    x = torch.tensor([float(m[k]) for k in keys], dtype=torch.float64, device=comm_device())
    dist.all_reduce(x, op=dist.ReduceOp.SUM)
    return dict(zip(keys, (x / WORLD.size).tolist()))


def share(obj):
    """Rank 0's object on every rank (the new episodes for D_on); other ranks' arguments are
    ignored."""
    if WORLD.size == 1:
        return obj
    box = [obj if WORLD.rank == 0 else None]
    dist.broadcast_object_list(box, src=0, device=comm_device())
    return box[0]


def gather(obj):
    """Every rank's object, as a list indexed by rank, on every rank (the generator states for
    checkpoints)."""
    if WORLD.size == 1:
        return [obj]
    out = [None] * WORLD.size
    dist.all_gather_object(out, obj)
    return out


def broadcast_module(module):
    """Rank 0's weights in module on every rank (SARM: trained on every rank, made identical)."""
    if WORLD.size > 1:
        dev = comm_device()
        with torch.no_grad():
            for t in module.state_dict().values():
                buf = t if dev is None else t.to(dev)
                dist.broadcast(buf, src=0)
                if buf is not t:
                    t.copy_(buf)


def check_in_sync(modules, what):
    """Raise if the weights of modules differ between ranks; returns the largest difference
    (0.0)."""
    if WORLD.size == 1:
        return 0.0
    flat = torch.cat([p.detach().flatten().double() for m in modules for p in m.parameters()])
    ref = flat.clone()
    dist.broadcast(ref, src=0)
    diff = torch.tensor([(flat - ref).abs().max().item()], dtype=torch.float64, device=flat.device)
    dist.all_reduce(diff, op=dist.ReduceOp.MAX)
    if diff.item() > 0:
        raise RuntimeError(f"{what}: weights differ between ranks "
                           f"(max |difference| {diff.item():.3g})")
    return diff.item()
