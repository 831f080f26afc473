"""Deployment: the policy wrapper (an Euler ODE solve per chunk, no critic at inference), rollouts,
the paper's evaluation protocol (Sec. 4: per-stage success, Overall, Avg), the disturbance
evaluation of Table q2_disturbance, saved-policy evaluation, and the asynchronous RolloutWorker of
the online phase.

A config here is any object with the trainer's Config fields (config.Config, or a namespace of a
saved run's config.json); nothing in this file imports the trainer.
"""
import dataclasses
import os
import queue
import signal
import threading
import time
from types import SimpleNamespace

import numpy as np
import torch

from checkpoints import load_policy
from data import Normalizer, env_spec
from dit import DiTConfig, VelocityField, sample_actions
from reports import progress_bar, write_disturbance_table, write_table


# ===================================================================== policy, rollouts, evaluation
def make_policy(actor, norm, cfg, gen, sampler=None, explore=False):
    """obs (n, O) raw -> action chunk (n, H, A) raw, by the Euler ODE solve of actor (no critic at
    inference), or by sampler(s, x0) where given (a baseline's policy, baselines.chunk_sampler);
    only the chunk's first cfg.execute actions are returned (receding horizon; 0 = the whole chunk).
    cfg.x0_zero starts every solve at x0 = 0 at deployment; explore=True (the online phase's data
    collection) draws x0 ~ N(0, sigma^2 I), sigma = cfg.explore_sigma, unless cfg.explore_x0 is
    False, which keeps the deployment's rule, and executes cfg.online_execute actions where it is
    not -1."""
    n_exec = cfg.execute
    if explore and getattr(cfg, "online_execute", -1) >= 0:  # a saved run older than the option: -1
        n_exec = cfg.online_execute
    sampler = sampler or (lambda s, x0: sample_actions(actor, s, cfg.ode_steps, x0=x0))

    def act(obs):
        s = torch.as_tensor(norm.obs(obs), dtype=torch.float32, device=cfg.device)
        x0 = torch.randn(len(obs), cfg.horizon, actor.cfg.action_dim, generator=gen).to(cfg.device)
        # still a pure ODE solve, from the noise's mean
        if cfg.x0_zero and not (explore and cfg.explore_x0):
            x0 = torch.zeros_like(x0)
        elif explore and cfg.explore_x0:  # x0 ~ N(0, sigma^2 I); an older run: sigma 1
            x0 = getattr(cfg, "explore_sigma", 1.0) * x0
        return norm.unact(sampler(s, x0).cpu().numpy())[:, :n_exec or cfg.horizon]
    return act


def progress_of(info, spec):
    """Privileged progress (only the oracle-reward option uses it); stage / K where the env gives
    none."""
    return info.get("progress", info["stage"] / len(spec["stage_names"]))


def reached_of(info):
    return np.array(info.get("stage_reached", info["stage_flags"]))


def operator_stop(cfg, norm):
    """The online collection's stop (--online-stop-z C): obs -> True where some z-score of the
    normaliser is beyond C (None where C is 0: no stop)."""
    c = getattr(cfg, "online_stop_z", 0.0)     # a saved run older than the option: no stop
    return (lambda o: bool(np.abs(norm.z(o)).max() > c)) if c > 0 else None


def rollout(spec, policy, seeds, desc=None, stop=None):
    """Run one episode per seed, all envs stepped together chunk by chunk (each chunk executed
    open-loop); the stored actions are the executed ones, clipped to the env's action box, and
    "plan_starts" the steps at which a chunk was sampled.  stop (operator_stop): an episode whose
    observation after a step it flags ends there as a failure, marked "stopped"."""
    envs = [spec["make"]() for _ in seeds]
    episodes = []
    for env, sd in zip(envs, seeds):
        o, info = env.reset(seed=int(sd))
        episodes.append({"obs": [o], "actions": [], "stage": [info["stage"]],
                         "progress": [progress_of(info, spec)], "success": False, "return": 0.0,
                         "flags": reached_of(info), "unstable": False, "seed": int(sd),
                         "plan_starts": []})
    active, bar = list(range(len(envs))), (progress_bar(len(seeds), desc, unit="episode")
                                           if desc else None)
    while active:
        chunks = policy(np.stack([episodes[i]["obs"][-1] for i in active]))
        still = []
        for j, i in enumerate(active):
            space = getattr(envs[i], "action_space", None)
            episodes[i]["plan_starts"].append(len(episodes[i]["actions"]))
            for a in chunks[j]:
                if space is not None:  # store what is executed: both envs clip to their box
                    a = np.clip(a, space.low, space.high)
                o, r, term, trunc, info = envs[i].step(a)
                e = episodes[i]
                e["obs"].append(o)
                e["actions"].append(a)
                e["stage"].append(info["stage"])
                e["progress"].append(progress_of(info, spec))
                e["return"] += r
                e["flags"] = reached_of(info)
                stopped = not (term or trunc) and stop is not None and stop(o)
                if term or trunc or stopped:
                    e["stopped"], e["success"] = stopped, bool(info["success"]) and not stopped
                    e["unstable"] = bool(info.get("unstable", False))
                    e["disturbed"] = bool(info.get("disturbance_fired", False))
                    e["disturb_step"] = int(info.get("disturbance_step", -1))
                    break
            else:
                still.append(i)
        if bar is not None:
            bar.update(len(active) - len(still))
        active = still
    if bar is not None:
        bar.close()
    for e in episodes:
        for k in ("obs", "actions", "stage", "progress"):
            e[k] = np.asarray(e[k], np.float32 if k in ("obs", "actions", "progress") else np.int64)
    return episodes


def stage_recovered(e):
    """Stage-level recovery of a disturbed episode: after the disturbance (fired in env step d),
    does the episode get back to the stage it held just before, stage[d - 1]?  A disturbance that
    does not lower the stage (adapt_grasp reshuffles the tray) must be followed by one more
    stage."""
    d, stage = e["disturb_step"], e["stage"]
    before = stage[d - 1]
    return bool(stage[d:].max() >= (before if stage[d] < before else before + 1))


# the two evaluation sets' env seeds, kept apart
EVAL_SEED_BASE = {"final": 10_000_000, "curve": 20_000_000}


def evaluate(spec, policy, n, seed, kind="final"):
    """The paper's protocol (Sec. 4): per-stage success (stage reached, retries allowed), Avg
    (unweighted mean over stages), Overall (end-to-end success), and the mean env return, over n
    fresh seeded episodes (kind "curve": the online learning curve's own set, EVAL_SEED_BASE).
    Under a disturbance also: recovery (success among the episodes in which it fired) and the
    stage-level recovery of `stage_recovered`."""
    episodes = rollout(spec, policy, [EVAL_SEED_BASE[kind] + 1000 * seed + i for i in range(n)],
                       desc=f"[{kind} eval]" if kind != "final" else "[eval]")
    flags = np.array([e["flags"] for e in episodes], float)
    res = {f"stage/{name}": flags[:, j].mean() for j, name in enumerate(spec["stage_names"])}
    res.update({"avg": float(flags.mean()),
                "success": float(np.mean([e["success"] for e in episodes])),
                "return": float(np.mean([e["return"] for e in episodes]))})
    fired = [e for e in episodes if e.get("disturbed")]
    if fired:  # disturbance runs: recovery = success among disturbed episodes
        ok, back = [e["success"] for e in fired], [stage_recovered(e) for e in fired]
        res.update({"disturbance_fired": len(fired) / len(episodes), "recovery": float(np.mean(ok)),
                    "n_fired": len(fired), "n_recovered": int(sum(ok)),
                    "n_stage_recovered": int(sum(back))})
    return res, episodes


def eval_only(path, n_episodes, seed, disturbance=None, x0_zero=None):
    """Evaluate a saved policy (policy_<phase>.pt) without training; writes
    eval_<phase>[_<disturbance>][_x0zero].* next to it.  n_episodes None: the saved run's
    eval_episodes; x0_zero True / False: sample every chunk from x0 = 0 / from x0 ~ N(0, I);
    None: as the saved run did."""
    cfg, norm, actor = load_policy(path)
    cfg.x0_zero = cfg.x0_zero if x0_zero is None else x0_zero
    n_episodes = n_episodes or cfg.eval_episodes
    spec = env_spec(cfg)
    if disturbance:
        if "make_disturbed" not in spec:
            raise ValueError(f"--disturbance needs an env with disturbances (airpods), "
                             f"not {cfg.env}")
        from airpods_env import DISTURBANCES
        if disturbance not in DISTURBANCES:
            raise ValueError(f"--disturbance must be one of {', '.join(DISTURBANCES)}; "
                             f"got {disturbance!r}")
        spec = dict(spec, make=lambda: spec["make_disturbed"](disturbance))
    res, _ = evaluate(spec, make_policy(actor, norm, cfg, torch.Generator().manual_seed(seed)),
                      n_episodes, seed)
    stem = ("eval_" + os.path.basename(path)[len("policy_"):-len(".pt")]
            + (f"_{disturbance}" if disturbance else "") + ("_x0zero" if cfg.x0_zero else ""))
    name = stem[len("eval_"):]
    write_table({name: res}, spec, os.path.dirname(path), f"{path}: {n_episodes} episodes, "
                f"seed {seed}" + (f", disturbance {disturbance} (fired in "
                                  f"{100 * res.get('disturbance_fired', 0):.0f}%, recovery "
                                  f"{100 * res.get('recovery', float('nan')):.0f}%)"
                                  if disturbance else ""), stem)
    return {name: res}


def run_setting(path, n, seed, T, ex, sigma, corners=False, with_episodes=False):
    """The saved policy evaluated from x0 = sigma z (corners: sigma sign(z)), z ~ N(0, I) ->
    evaluate's results (with_episodes: and its episodes)."""
    cfg, norm, actor = load_policy(path)  # a fresh copy per setting: nothing carries over
    cfg.ode_steps, cfg.execute, cfg.x0_zero = T, ex, False  # x0 is drawn below and scaled by sigma
    sampler = lambda s, z: sample_actions(actor, s, T, x0=sigma * (torch.sign(z) if corners else z))
    seed = cfg.seed if seed is None else seed
    res, episodes = evaluate(env_spec(cfg), make_policy(actor, norm, cfg,
                                                        torch.Generator().manual_seed(seed),
                                                        sampler), n, seed)
    return (res, episodes) if with_episodes else res


def disturbance_table(spec, actors, norm, cfg, n, run):
    """Table q2_disturbance: for each of the env's disturbance families, n trials of each policy in
    actors ({"Offline": actor, "+Online": actor}); recovery = end-to-end success among the trials in
    which the disturbance fired (a policy that never reaches the trigger stage is never disturbed).
    Writes disturbance.{md,csv,json} in run (reports.write_disturbance_table) and returns
    {family: {policy: results}}."""
    from airpods_env import DISTURBANCES  # only AirPods has disturbance families
    out, t0 = {}, time.time()
    for fam in DISTURBANCES:
        dspec = dict(spec, make=lambda fam=fam: spec["make_disturbed"](fam))
        out[fam] = {}
        for name, actor in actors.items():
            policy = make_policy(actor, norm, cfg, torch.Generator().manual_seed(cfg.seed))
            res, _ = evaluate(dspec, policy, n, cfg.seed)
            out[fam][name] = {"n_fired": 0, "n_recovered": 0, "n_stage_recovered": 0,
                              "recovery": float("nan"), **res}
        print(f"[disturbance] {fam}: "
              + ", ".join(f"{k} recovered {r['n_recovered']}/{r['n_fired']} fired (stage "
                          f"re-reached {r['n_stage_recovered']})" for k, r in out[fam].items())
              + f" ({time.time() - t0:.0f} s)")
    write_disturbance_table(out, cfg.seed, n, run)
    return out


def disturbance_table_of_run(run, n):
    """`evaluate.py disturbances RUN`: Table q2_disturbance for every policy a finished run saved,
    of BC (its own column) and of FlowDPG offline and +online (the paper's two columns and their Δ),
    so that a run of one method (--method bc, or FlowDPG with --n-on 0) gets its table too."""
    names = {"BC": "policy_bc_offline.pt", "Offline": "policy_flowdpg_offline.pt",
             "+Online": "policy_flowdpg_online.pt"}
    paths = {k: os.path.join(run, f) for k, f in names.items()
             if os.path.exists(os.path.join(run, f))}
    if not paths:
        raise FileNotFoundError(f"{run} holds none of {', '.join(names.values())} "
                                f"(needs a finished phase)")
    loaded = {k: load_policy(p) for k, p in paths.items()}
    cfg, norm, _ = next(iter(loaded.values()))
    spec = env_spec(cfg)
    if "make_disturbed" not in spec:
        raise ValueError(f"`evaluate.py disturbances` needs an env with disturbances (airpods), "
                         f"not {cfg.env}")
    return disturbance_table(spec, {k: v[2] for k, v in loaded.items()}, norm, cfg,
                             n or cfg.disturbance_trials, run)


# ============================================================================ asynchronous rollouts
def exit_with_parent(parent_pid, every_s=0.5):
    """Watchdog thread of a child process (the rollout worker; a torchrun rank, distributed.init):
    os._exit(0) as soon as its parent, the learner or torchrun, is gone (SIGKILL included).
    os._exit skips every finaliser, so the child ends whatever its main thread is doing:
    mid-rollout, blocked on a queue or a collective, or in multiprocessing's exit handler waiting on
    a queue's feeder thread that writes into a pipe nobody reads any more (without it, such a worker
    would outlive a killed learner forever)."""
    while os.getppid() == parent_pid:
        time.sleep(every_s)
    os._exit(0)


def _rollout_worker(cfg_dict, norm_dict, state, seed0, inbox, outbox, learner_pid):
    """Worker process: roll out the latest synced policy forever, sending each batch of episodes
    back.  A None in the inbox stops it; so does the learner's death (``exit_with_parent``) and
    Ctrl-C."""
    threading.Thread(target=exit_with_parent, args=(learner_pid,), daemon=True).start()
    # Ctrl-C reaches the whole process group, and the learner stops on it too: leave at once.  A
    # KeyboardInterrupt would not do: raised inside a physics callback (pymunk's collision handlers
    # run through cffi), it is printed with a traceback and swallowed, and the rollout goes on.
    signal.signal(signal.SIGINT, lambda *_: os._exit(0))
    outbox.cancel_join_thread()  # at exit, do not wait for episodes the learner will never read
    torch.set_num_threads(1)
    cfg = SimpleNamespace(**{**cfg_dict, "device": "cpu"})
    spec, norm = env_spec(cfg), Normalizer(**norm_dict)
    actor = VelocityField(DiTConfig(**state["dit"])).eval()
    gen, n = torch.Generator().manual_seed(seed0), 0
    while True:
        while not inbox.empty() or state is None:
            state = inbox.get()
            if state is None:
                return
        actor.load_state_dict({k: torch.from_numpy(v) for k, v in state["weights"].items()})
        episodes = rollout(spec, make_policy(actor, norm, cfg, gen, explore=True),
                           [seed0 + n + i for i in range(cfg.rollout_episodes)],
                           stop=operator_stop(cfg, norm))
        n += len(episodes)
        outbox.put(episodes)


class RolloutWorker:
    """Asynchronous rollout collection (Algorithm alg:main, online phase): a separate process holds
    the deployed policy and appends episodes; ``sync`` sends it new weights; a worker that dies is
    restarted (up to max_restarts times, each reported) and never silently lost."""

    def __init__(self, cfg, norm, actor, seed0, max_restarts=3):
        import multiprocessing as mp
        self.ctx, self.cfg, self.norm, self.seed0 = mp.get_context("spawn"), cfg, norm, seed0
        self.restarts, self.max_restarts, self.received = 0, max_restarts, 0
        self.state = self._state(actor)
        self._start()

    @staticmethod
    def _state(actor):
        """The weights as numpy arrays: pickled by value, where torch tensors would travel as
        shared-memory file descriptors served by a thread of the learner, which prints a traceback
        when Ctrl-C ends the worker in the middle of a transfer."""
        return {"dit": dataclasses.asdict(actor.cfg),
                "weights": {k: v.detach().cpu().numpy().copy()
                            for k, v in actor.state_dict().items()}}

    def _start(self):
        self.inbox, self.outbox = self.ctx.Queue(), self.ctx.Queue()
        seed0 = self.seed0 + 100_000 * self.restarts + self.received
        self.proc = self.ctx.Process(target=_rollout_worker, daemon=True, args=(
            dataclasses.asdict(self.cfg), dataclasses.asdict(self.norm), self.state, seed0,
            self.inbox, self.outbox, os.getpid()))
        self.proc.start()
        print(f"\n[online] rollout worker started (pid {self.proc.pid}; "
              f"it exits with the learner, SIGKILL included)")

    def ensure_alive(self):
        if self.proc.is_alive():
            return
        if self.restarts >= self.max_restarts:
            raise RuntimeError(f"rollout worker died {self.restarts + 1} times "
                               f"(exit code {self.proc.exitcode}); stopping")
        self.restarts += 1
        print(f"\n[online] rollout worker died (exit code {self.proc.exitcode}); "
              f"restart {self.restarts}/{self.max_restarts}")
        self._start()

    def sync(self, actor):
        self.state = self._state(actor)
        self.inbox.put(self.state)

    def poll(self, block=False, timeout=600):
        """Episodes sent since the last poll; with block, wait for at least one batch."""
        out, t0 = [], time.time()
        while True:
            try:
                out += (self.outbox.get(timeout=1.0) if block and not out
                        else self.outbox.get_nowait())
            except queue.Empty:
                self.ensure_alive()
                if out or not block:
                    break
                if time.time() - t0 > timeout:
                    raise RuntimeError(f"rollout worker sent nothing in {timeout} s")
        self.received += len(out)
        return out

    def stop(self):
        self.inbox.put(None)
        self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.terminate()
        for q in (self.inbox, self.outbox):   # exit now, whatever is left in the pipes
            q.close()
            q.cancel_join_thread()
