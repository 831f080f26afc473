"""Branch a finished run's online phase: the same offline phases, another online setting.

    python -m tools.branch_online runs/SRC runs/DST --set online_execute=0
        [--set online_ratio=0 ...]

It copies SRC's offline phases (their checkpoints ckpt_<method>_offline.pt, their policies with
their saved evaluations, and their lines of metrics.jsonl) into DST, writes SRC's config with the
given settings changed, and runs train.py --resume --no-plots in DST.  The offline phases are not
trained again: the table reports their saved evaluations.  SARM is trained again from the run's
seed, which gives the same model.  The online phase then starts from the offline checkpoint, with
its weights, its random state and the new setting, and is evaluated on the run's evaluation seeds.
Only the settings that the offline phases do not read may change (ONLINE_FIELDS), so a lever of the
online phase costs the online phase alone, paired with SRC's offline policy.  Two settings that the
offline phases do read may change too, each as its whole run would have it:

    --set obs_clip=10      the z-score clip, where no state of D_off lies beyond it (or beyond SRC's
                           clip): the offline phases then train on the same inputs, so only their
                           evaluations change, and the branch evaluates them again under the clip.
    --refit-critic N --set critic_ensemble=10 --set critic_layer_norm=true
                           a critic of other settings (CRITIC_FIELDS): a fresh value head trained N
                           critic-only updates on D_off (critic_refit.refit_critic)
                           replaces the offline checkpoints' critic before the online phase.  IQL's
                           critic does not read the actor, so with N = N_off it is the critic such
                           a run trains, up to its batch stream; the offline actor stays SRC's,
                           which trained with SRC's critic.
"""
import argparse
import dataclasses
import glob
import json
import os
import shutil
import sys

import numpy as np
import torch

from baselines import BASELINES
from checkpoints import safe_load
from config import CRITIC_FIELDS, Config, method_list
from critic_refit import refit_critic
from data import Normalizer, offline_demos
from train import run_one

ONLINE_FIELDS = ("n_on", "online_execute", "online_ratio", "explore_x0", "explore_sigma",
                 "online_stop_z",
                 "online_bc_rows", "online_x1", "online_episodes", "updates_per_chunk",
                 "eval_every", "curve_episodes", "n_sync", "rollout_every", "rollout_episodes",
                 "rollout_workers", "async_rollouts", "critic_warmup_on", "critic_steps_on",
                 "online_lr_scale", "online_alpha_scale", "freeze_state_embed_online",
                 "oracle_reward_on",
                 "disturbance_trials")


def parse_value(field, text):
    """A --set value as the Config field's type: bool (true/false/1/0), int, float or str."""
    if field.type is bool:
        if text.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"--set {field.name}: expected true or false, got {text!r}")
        return text.lower() in ("true", "1")
    try:
        return field.type(text)
    except ValueError:
        raise ValueError(f"--set {field.name}: expected {field.type.__name__}, "
                         f"got {text!r}") from None


def d_off_max_z(cfg):
    """The largest |z-score| of D_off's observations under the normaliser train.py fits on them."""
    demos = offline_demos(cfg)
    obs = np.concatenate([e["obs"] for e in demos])
    return float(np.abs(Normalizer.of_run(demos, cfg).z(obs)).max())


def branch(src, dst, sets, refit=0):
    """Make dst from src's offline phases with the settings `sets` ({name: text}) changed (and,
    refit > 0, their critic trained afresh that many updates); return its Config."""
    fields = {f.name: f for f in dataclasses.fields(Config)}
    bad = [k for k in sets if k not in ONLINE_FIELDS + ("obs_clip",) + CRITIC_FIELDS * bool(refit)]
    if bad:
        raise ValueError(f"--set {bad[0]}: only the online phase's settings may change "
                         f"({', '.join(ONLINE_FIELDS)}), obs_clip, and with --refit-critic N the "
                         f"critic's ({', '.join(CRITIC_FIELDS)})")
    if refit < 0:
        raise ValueError(f"--refit-critic {refit}: expected a number of updates >= 0")
    path = os.path.join(src, "config.json")
    if not os.path.exists(path):
        raise ValueError(f"{src}: no config.json, not a run folder")
    offline = sorted(glob.glob(os.path.join(src, "ckpt_*_offline.pt")))
    if not offline or not all(os.path.exists(p.replace("ckpt_", "policy_")) for p in offline):
        raise ValueError(f"{src}: its offline phases have not all finished "
                         f"(ckpt_*_offline.pt with its policy)")
    if os.path.exists(dst) and os.listdir(dst):
        raise ValueError(f"{dst} already exists and is not empty: pass a new folder")
    saved = json.load(open(path))
    # older runs: the newer fields' defaults
    cfg = Config(**{k: v for k, v in saved.items() if k in fields})
    cfg = dataclasses.replace(cfg, **{k: parse_value(fields[k], v) for k, v in sets.items()},
                              run_dir=dst, resume=True, plots=False).validate()
    if cfg.n_on == 0 and cfg.online_episodes == 0:
        raise ValueError("the branch has no online phase (n_on 0)")
    if refit and set(method_list(cfg.method)) & set(BASELINES):
        raise ValueError(f"--refit-critic: {src} trains {cfg.method}; only the flow methods' "
                         f"critic (bc, flowdpg, bptt, adjoint) is refit")
    clip_changed = cfg.obs_clip != saved.get("obs_clip", 0.0)
    if clip_changed:            # the offline phases must have trained on the same inputs
        top, clips = d_off_max_z(cfg), [c for c in (cfg.obs_clip, saved.get("obs_clip", 0.0)) if c]
        if top > min(clips):
            raise ValueError(f"obs_clip {min(clips):g} clips D_off (its largest |z| is {top:.2f}): "
                             f"the offline phases would train on other inputs; train a new run")
        print(f"[branch] obs_clip {cfg.obs_clip:g}: D_off's largest |z| is {top:.2f}, so the "
              f"offline phases are the same; their policies are evaluated again under it")
    os.makedirs(dst, exist_ok=True)
    for p in offline:
        shutil.copy2(p, dst)
        if not clip_changed:    # else train.py evaluates the offline policy again and saves it
            shutil.copy2(p.replace("ckpt_", "policy_"), dst)
    if refit:
        demos = offline_demos(cfg)
        agent = refit_critic(cfg, Normalizer.of_run(demos, cfg), refit, None, cfg.seed)
        for p in offline:
            q = os.path.join(dst, os.path.basename(p))
            torch.save({**safe_load(q, "checkpoint"), "head": agent.critic.state_dict(),
                        "opt_critic": agent.opt_critic.state_dict()}, q)
    lines = [line for line in open(os.path.join(src, "metrics.jsonl"))
             if line.strip() and json.loads(line)["phase"].endswith("_offline")]
    open(os.path.join(dst, "metrics.jsonl"), "w").writelines(lines)
    json.dump(dataclasses.asdict(cfg), open(os.path.join(dst, "config.json"), "w"), indent=2)
    print(f"[branch] {dst}: {src}'s offline phases"
          + (f" with a critic refit {refit} updates on D_off" if refit else "") + ", online with "
          + (", ".join(f"{k} = {getattr(cfg, k)}" for k in sets) or "the same settings"))
    return cfg


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src", help="a run folder whose offline phases have finished")
    p.add_argument("dst", help="the new run folder")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="an online-phase setting, by its Config name (e.g. online_execute=0); "
                        "repeatable")
    p.add_argument("--refit-critic", type=int, default=0, metavar="N",
                   help="replace the offline phases' critic by a fresh one of the --set critic "
                        "settings, trained N critic-only updates on D_off")
    args = p.parse_args(argv)
    sets = {}
    for item in args.set:
        name, eq, value = item.partition("=")
        if not eq:
            raise ValueError(f"--set {item!r}: expected NAME=VALUE")
        sets[name.replace("-", "_")] = value
    return run_one(branch(args.src, args.dst, sets, args.refit_critic))


if __name__ == "__main__":
    try:
        main()
    except ValueError as e:
        print(f"branch_online: error: {e}", file=sys.stderr)
        sys.exit(2)
