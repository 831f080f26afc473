"""Benchmark (not a test): the time and memory of one learner update, by method and critic.

The actor's update (FlowDPG vs BPTT-DPG vs adjoint-DPG vs BC) and the critics'.

    python -m tools.bench_updates                              # CPU-sized DiT, T = 4, 12, 32
    python -m tools.bench_updates --preset paper --device cuda --steps 12
                                                               # the paper's sizes on a GPU
    python -m tools.bench_updates --preset paper --device cpu --steps 12 --repeats 1 --batch 8
                                                               # the same on CPU,
                                                               # small batch

One actor update = forward, backward and AdamW step of the actor, on the same DiT, critic and batch.
  bc       flow-matching BC (lambda = 0, no critic)
  flowdpg  Eqs. (project)-(cons): one v_theta pass + one critic gradient, independent of T
  bptt     vanilla DPG through T Euler steps (App. A, discrete form) + the BC/cons terms
  adjoint  vanilla DPG by the adjoint recursion (App. A, adjoint form) + the BC/cons terms
  critic   one IQL update of the twin critics and V (Eqs. vloss, qloss), AdamW step and EMA targets;
           it does not depend on T and is the same for every actor method
Time: median over --repeats, the methods interleaved so that machine noise hits them alike.
Memory: on CUDA, peak allocated bytes during the update; on CPU, the peak bytes of tensors autograd
holds for backward at one time (the activation memory that grows with T), since CPU peak RSS is not
attributable to one call.
"""
import argparse
import statistics
import time

import torch

from dit import DiTConfig, VelocityField
from flowdpg import FlowDPGConfig, add_grads, dpg_adjoint_grad, dpg_bptt_loss, flowdpg_loss
from iql import CriticObjective, IQLConfig, ValueHead, update_targets

PRESETS = {"cpu": dict(dim=256, depth=4, heads=8, horizon=16, action_dim=14, state_dim=64,
                       batch=64),
           "paper": dict(dim=1024, depth=14, heads=16, horizon=30, action_dim=14, state_dim=1024,
                         batch=256)}


class Saved:
    """A tensor autograd saved for backward; its bytes leave the count when the graph frees it."""

    def __init__(self, t, counter):
        self.t, self.counter, self.nbytes = t, counter, t.numel() * t.element_size()
        counter.now += self.nbytes
        counter.peak = max(counter.peak, counter.now)

    def __del__(self):
        self.counter.now -= self.nbytes


class SavedBytes:
    """Peak bytes of tensors that autograd holds for backward at one time (a tensor saved twice, or
    a saved view of a parameter, is counted each time): the activation memory that BPTT grows
    with T."""

    def __init__(self):
        self.now = self.peak = 0

    def __enter__(self):
        self.now = self.peak = 0
        self.ctx = torch.autograd.graph.saved_tensors_hooks(lambda t: Saved(t, self), lambda p: p.t)
        self.ctx.__enter__()
        return self

    def __exit__(self, *a):
        self.ctx.__exit__(*a)


def one_update(method, v, opt, head, s, x1, T, cfg, critic=None):
    q_fn = lambda s, a: head.q_min(s, a)
    if method == "critic":  # critic = (CriticObjective, its optimiser, batch)
        obj, opt_c, batch = critic
        opt_c.zero_grad(set_to_none=True)
        lv, lq = obj(s, x1, batch["r"], batch["s_next"], batch["done"])
        (lv + lq).backward()
        opt_c.step()
        update_targets(head, 0.005)
        return
    opt.zero_grad(set_to_none=True)
    if method in ("bc", "flowdpg"):
        loss, _ = flowdpg_loss(v, q_fn if method == "flowdpg" else None, s, x1, 0.5, cfg)
        loss.backward()
    else:
        loss, _ = flowdpg_loss(v, None, s, x1, 0.5, cfg)
        x0 = torch.randn_like(x1)
        if method == "bptt":
            dpg, _, _ = dpg_bptt_loss(v, q_fn, s, x0, T)
            (loss + 0.5 * dpg).backward()
        else:
            loss.backward()
            grads, _, _ = dpg_adjoint_grad(v, q_fn, s, x0, T)
            add_grads(list(v.parameters()), grads, 0.5)
    opt.step()


def measure(method, v, opt, head, s, x1, T, cfg, device, critic):
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        t0 = time.perf_counter()
        one_update(method, v, opt, head, s, x1, T, cfg, critic)
        torch.cuda.synchronize()
        return time.perf_counter() - t0, torch.cuda.max_memory_allocated() - base
    with SavedBytes() as mem:
        t0 = time.perf_counter()
        one_update(method, v, opt, head, s, x1, T, cfg, critic)
        dt = time.perf_counter() - t0
    return dt, mem.peak


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--steps", type=int, nargs="+", default=[4, 12, 32], help="ODE steps T")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--methods", nargs="+", choices=["bc", "flowdpg", "bptt", "adjoint", "critic"],
                   default=["bc", "flowdpg", "bptt", "adjoint", "critic"])
    p.add_argument("--batch", type=int, default=None, help="batch size (default: the preset's)")
    args = p.parse_args()
    if args.repeats < 1 or min(args.steps) < 1 or (args.batch is not None and args.batch < 2):
        p.error("--repeats and every --steps value must be positive, --batch at least 2")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error("CUDA requested but not available")
    dev, P = torch.device(args.device), dict(PRESETS[args.preset],
                                             **({"batch": args.batch} if args.batch else {}))
    torch.manual_seed(0)
    v = VelocityField(DiTConfig(P["horizon"], P["action_dim"], P["state_dim"], P["dim"], P["depth"],
                                P["heads"])).to(dev)
    # the paper's 3x512
    head = ValueHead(P["state_dim"], P["horizon"] * P["action_dim"], IQLConfig()).to(dev)
    opt = torch.optim.AdamW(v.parameters(), lr=1e-4)
    opt_c = torch.optim.AdamW([*head.v.parameters(), *head.q1.parameters(), *head.q2.parameters()],
                              lr=1e-4)
    batch = {"r": torch.randn(P["batch"], device=dev),
             "s_next": torch.randn(P["batch"], P["state_dim"], device=dev),
             "done": torch.zeros(P["batch"], device=dev)}
    critic = (CriticObjective(head, 0.7, 0.99, P["horizon"]), opt_c, batch)
    s = torch.randn(P["batch"], P["state_dim"], device=dev)
    x1 = torch.randn(P["batch"], P["horizon"], P["action_dim"], device=dev)
    cfg = FlowDPGConfig()
    n_par = sum(p.numel() for p in v.parameters())
    n_crit = sum(p.numel() for p in opt_c.param_groups[0]["params"])
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "CPU"
    print(f"device {dev} ({name}), torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"DiT {P['depth']}x{P['heads']}x{P['dim']} ({n_par / 1e6:.1f} M params), "
          f"critics + V {n_crit / 1e6:.1f} M, batch {P['batch']}, H {P['horizon']}, "
          f"A {P['action_dim']}, median of {args.repeats}")
    mem_name = "peak CUDA MB" if dev.type == "cuda" else "saved-for-backward MB"
    print(f"{'T':>3} {'method':>8} {'ms':>9} {'x BC':>6} {mem_name:>22} {'x BC':>6}")
    for T in args.steps:
        for m in args.methods:                               # warm-up
            measure(m, v, opt, head, s, x1, T, cfg, dev, critic)
        times, mems = {m: [] for m in args.methods}, {}
        for _ in range(args.repeats):
            for m in args.methods:
                dt, mb = measure(m, v, opt, head, s, x1, T, cfg, dev, critic)
                times[m].append(dt)
                mems[m] = mb
        med = {m: statistics.median(ts) for m, ts in times.items()}
        ref = "bc" if "bc" in med else args.methods[0]
        if "bptt" in med and "flowdpg" in med:
            print(f"T = {T}: BPTT-DPG / FlowDPG actor update: "
                  f"time x{med['bptt'] / med['flowdpg']:.2f}, "
                  f"memory x{mems['bptt'] / max(mems['flowdpg'], 1):.2f}")
        for m in args.methods:
            print(f"{T:>3} {m:>8} {1e3 * med[m]:>9.1f} {med[m] / med[ref]:>6.2f} "
                  f"{mems[m] / 2**20:>22.1f} {mems[m] / max(mems[ref], 1):>6.2f}")


if __name__ == "__main__":
    main()
