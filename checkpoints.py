"""The files of a run that hold tensors: resumable checkpoints (ckpt_<phase>.pt: the agent, its
optimisers, the RNG states and the phase's buffers), saved policies (policy_<phase>.pt: the actor,
the value head, the normaliser and the run's config), and the metrics log (metrics.jsonl).

Every file is read with torch.load(weights_only=True): only tensors, plain containers (dict, list,
tuple) and numbers or strings are accepted, so a crafted file cannot run code when it is opened
(full unpickling can).  That is why the numpy parts (the normaliser, numpy's RNG state) are stored
as tensors.  A file that holds anything else, such as one written before this rule, is refused with
one line that says so.
"""
import dataclasses
import json
import os
import pickle
import random
from types import SimpleNamespace

import numpy as np
import torch

from baselines import METHODS as BASELINES
from baselines import load_modules_state, modules_state_dict
from config import RESUME_MAY_CHANGE, Config, iql_cfg, method_list
from data import Normalizer
from dit import DiTConfig, VelocityField
from iql import ValueHead


def safe_load(path, what, map_location="cpu"):
    """torch.load with weights_only=True; anything but a readable file of tensors and plain
    containers is a ValueError of one line (FileNotFoundError passes through)."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except pickle.UnpicklingError as e:
        if "Unsupported global: GLOBAL " not in str(e):
            raise ValueError(f"{path} is not a {what} (unreadable)") from None
        name = str(e).split("Unsupported global: GLOBAL ")[1].split()[0]
        raise ValueError(f"{path} is refused: it holds objects other than tensors and plain "
                         f"containers ({name}), which could run code when unpickled (an unsafe "
                         f"file, or a {what} written before weights-only loading; "
                         f"re-create it)") from None
    except Exception as e:
        raise ValueError(f"{path} is not a {what} (unreadable: {type(e).__name__})") from None


def rng_state():
    """The torch, numpy and python RNG states, as tensors and plain containers."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    return {"torch": torch.get_rng_state(), "python": random.getstate(),
            "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)),
                      "pos": int(pos), "has_gauss": int(has_gauss), "gauss": float(gauss)}}


def set_rng_state(ckpt):
    n = ckpt["numpy"]
    torch.set_rng_state(ckpt["torch"])
    random.setstate(ckpt["python"])
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["gauss"]))


def save_ckpt(path, agent, phase, k, extra):
    state = {"phase": phase, "step": k, "actor": agent.actor.state_dict(),
             "head": agent.critic.state_dict(), "opt_actor": agent.opt_actor.state_dict(),
             "opt_critic": agent.opt_critic.state_dict(), "rng": rng_state(),
             "ema": None if agent.ema is None else agent.ema.state_dict(),
             "agent_extra": modules_state_dict(agent.modules), **extra}
    torch.save(state, path + ".tmp")
    os.replace(path + ".tmp", path)       # atomic: a kill mid-save keeps the previous checkpoint


def load_ckpt(path, agent):
    try:
        ckpt = safe_load(path, "checkpoint", map_location=agent.actor.pos_embed.device)
        agent.actor.load_state_dict(ckpt["actor"])
        agent.critic.load_state_dict(ckpt["head"])
        agent.opt_actor.load_state_dict(ckpt["opt_actor"])
        agent.opt_critic.load_state_dict(ckpt["opt_critic"])
        if agent.ema is not None:
            agent.ema.load_state_dict(ckpt["ema"])
        load_modules_state(agent.modules, ckpt["agent_extra"])
        set_rng_state(ckpt["rng"])
    except (ValueError, KeyError, RuntimeError) as e:
        raise ValueError(f"{str(e).splitlines()[0] if str(e) else type(e).__name__}; delete {path} "
                         f"to restart that phase") from None
    return ckpt


def refuse_to_overwrite(run, resume):
    """A folder that holds a run (its metrics.jsonl) is only written into with resume: ValueError
    otherwise.  open_run_dir checks it, and tables.py for every run of a table before the first
    starts."""
    if not resume and os.path.exists(os.path.join(run, "metrics.jsonl")):
        raise ValueError(f"run folder {run} already holds a run; pass --resume to continue it or "
                         "--run-dir to start anew")


def open_run_dir(run, cfg, defaults, resume):
    """Make the run folder and write config.json.  Refuses to overwrite a run without resume; with
    resume, the config must equal the saved one (a field newer than the saved run counts as its
    default); resume on a folder with no run says so and starts one."""
    refuse_to_overwrite(run, resume)
    os.makedirs(run, exist_ok=True)
    path = os.path.join(run, "config.json")
    if resume and os.path.exists(path):
        saved = json.load(open(path))
        diff = {k: (saved.get(k, defaults[k]), v) for k, v in cfg.items()
                if k not in RESUME_MAY_CHANGE and saved.get(k, defaults[k]) != v}
        if diff:
            raise ValueError(f"--resume with a config that differs from {path}: {diff}")
    elif resume:                          # tables.py --resume: a variant that had not started yet
        print(f"[resume] {run} holds no run yet: starting a new one there")
    json.dump(cfg, open(path, "w"), indent=2)


class Logger:
    """metrics.jsonl, one line per logged step; path None logs nothing (the ranks other than 0 under
    torchrun)."""

    def __init__(self, path):
        self.path = path

    def log(self, phase, k, metrics):
        if self.path is None:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps({"phase": phase, "step": k, **metrics}) + "\n")

    def truncate(self, phase, k):
        """On resume, drop lines of this phase logged after its checkpoint (they will be logged
        again)."""
        if self.path is None or not os.path.exists(self.path):
            return
        keep = [l for l in open(self.path) if l.strip()
                and not (json.loads(l)["phase"] == phase and json.loads(l)["step"] > k)]
        open(self.path, "w").writelines(keep)


def save_policy(path, agent, norm, cfg, eval_results):
    """policy_<phase>.pt: what `evaluate.py policy` and `evaluate.py disturbances` need (see
    load_policy).  The actor saved is the deployed one, agent.policy (the EMA of the weights where
    there is one)."""
    torch.save({"actor": agent.policy.state_dict(), "head": agent.critic.state_dict(),
                "method": agent.method, "extra": modules_state_dict(agent.modules),
                "normalizer": {k: torch.from_numpy(np.asarray(v))
                               for k, v in dataclasses.asdict(norm).items()},
                "config": dataclasses.asdict(cfg),
                "eval": {k: float(v) for k, v in eval_results.items()}}, path + ".tmp")
    os.replace(path + ".tmp", path)       # atomic, as save_ckpt: --resume may read its evaluation


def saved_evaluation(path):
    """The evaluation a saved policy_<phase>.pt was written with ({metric: float}, evaluate's
    results): what --resume reports for a phase that had finished, instead of evaluating it
    again."""
    res = safe_load(path, "saved policy").get("eval")
    if not isinstance(res, dict) or "success" not in res:
        raise ValueError(f"{path} holds no evaluation; delete it to evaluate that phase again")
    return res


def load_policy(path):
    """A saved policy_<phase>.pt -> (its run's config, as a namespace, on the CPU; Normalizer; actor
    in eval mode)."""
    ckpt = safe_load(path, "saved policy")
    try:
        # a field newer than the saved run counts as its default (the rule of open_run_dir)
        saved = SimpleNamespace(**{**dataclasses.asdict(Config()), **ckpt["config"]})
        norm = Normalizer(**{k: v.numpy() for k, v in ckpt["normalizer"].items()})
    except Exception as e:
        raise ValueError(f"{path} is not a saved policy ({type(e).__name__}: {e})") from None
    cfg = SimpleNamespace(**{**vars(saved), "device": "cpu"})
    if ckpt.get("method", "bc") in BASELINES:
        raise ValueError(f"{path} is a {ckpt['method']} policy: `evaluate.py policy` and "
                         f"`evaluate.py disturbances` evaluate the flow methods' policies (bc, "
                         f"flowdpg, bptt, adjoint); a baseline is evaluated by its run")
    actor = VelocityField(DiTConfig(horizon=cfg.horizon, action_dim=len(norm.act_low),
                                    state_dim=len(norm.obs_mean), dim=cfg.dit_dim,
                                    depth=cfg.dit_depth, heads=cfg.dit_heads))
    actor.load_state_dict(ckpt["actor"])
    return cfg, norm, actor.eval()


def load_run(run, phase):
    """(cfg, norm, EMA actor, raw actor from the checkpoint or None, ValueHead) of a finished
    AirPods run's phase, for the diagnostics in tools/."""
    path = os.path.join(run, f"policy_{phase}.pt")
    if not os.path.exists(path):
        raise ValueError(f"{path} not found: pass a finished run folder and --phase (e.g. "
                         f"bc_offline, flowdpg_offline)")
    cfg, norm, actor = load_policy(path)
    if cfg.env != "airpods":
        raise ValueError(f"{run} is a {cfg.env} run; this check is for airpods runs")
    ckpt = safe_load(path, "saved policy")
    critic = ValueHead(len(norm.obs_mean), cfg.horizon * len(norm.act_low), iql_cfg(cfg))
    critic.load_state_dict(ckpt["head"])
    raw = None
    ck = os.path.join(run, f"ckpt_{phase}.pt")
    if os.path.exists(ck):
        raw = VelocityField(actor.cfg)
        raw.load_state_dict(safe_load(ck, "checkpoint")["actor"])
    return cfg, norm, actor.eval(), raw, critic.eval()


def load_d_on(run, cfg):
    """The D_on buffer (data.py's layout) that a finished run's online phase kept in
    ckpt_<method>_online.pt (its last method's), for the diagnostics in tools/."""
    path = os.path.join(run, f"ckpt_{method_list(cfg.method)[-1]}_online.pt")
    if not os.path.exists(path):
        raise ValueError(f"{run}: no {os.path.basename(path)} (no finished online phase)")
    return safe_load(path, "checkpoint")["on_buf"]
