"""Data for Algorithm 1 (alg:main): the env specs the trainer sees, the normaliser, chunking into
(o_t, a_{t:t+H}, o_{t+H}) transitions, reward labelling with Eq. (chunkreward), and the replay
buffers.

Shapes (docs/conventions.md): a buffer is a dict of tensors s (N, O) and s_next (N, O), normalised
observations; a (N, H, A), normalised action chunks in [-1, 1]; r (N,), Eq. (chunkreward); done (N,)
floats; phi, phi_next (N,), the progress at o_t and o_{t+H} that r was computed from.
"""
import dataclasses
import json
import math
import os
from dataclasses import dataclass

import gymnasium
import numpy as np
import torch

import toy_env
from sarm import chunk_reward


# ============================================================================ environment specs
# The trainer only sees this dict (ENVS[name](task, obs, max_steps)): make() -> env with reset/step,
# demos(n, seed, data_dir) -> episodes, stage_names, preset, time_in_obs (is a time-limit truncation
# observable? see chunk_episodes).  An episode is a dict: obs (L+1, O), actions (L, A), stage
# (L+1,), progress (L+1,), success (bool).  Per-stage evaluation reads info["stage_reached"] (stages
# reached at any time: retries allowed) where the env has it, else info["stage_flags"].
def stage_time_progress(stage, n_stages):
    """SARM progress labels from stage labels alone: phi_t = (z_t + time fraction within the current
    run of z_t) / K, so phi rises linearly through each stage segment and is 1 once all K stages are
    done."""
    stage = np.asarray(stage)
    phi = np.empty(len(stage), np.float32)
    start = 0
    for t in range(1, len(stage) + 1):
        if t == len(stage) or stage[t] != stage[start]:
            seg = np.arange(t - start)
            phi[start:t] = (stage[start] + seg / max(t - start, 1)) / n_stages
            start = t
    return np.clip(np.where(stage >= n_stages, 1.0, phi), 0.0, 1.0)


def airpods_demo_episodes(n, seed, data_dir="data", task="standard", noise=1.0, obs="state",
                          disturbed=0, demonstrators="expert", mix=(1.0, 1.0, 1.0)):
    """AirPods demonstrations: the dataset file of n episodes (seeds 0 .. n-1, the same for every
    training seed) of the given task difficulty, by the scripted demonstrator with its noise stds
    times `noise` (airpods_scripted.DemoNoise.scaled), generated first if absent.  The file stores
    the observation before each action, so an episode's final observation is taken to be its last
    stored one (its stage label is the final stage).  obs "relative" appends
    airpods_env.relative_features to every stored state, as the env's obs_mode "relative" does (the
    file itself always holds the 48-D states).  disturbed > 0 (`--demo-disturbed`): that many more
    episodes (seeds n ..), each under one disturbance family in turn, which the demonstrator
    recovers from (airpods_demos.generate_dataset), so that D_off shows recoveries.  demonstrators
    "mixed" (`--demonstrators`): operators of three proficiencies, drawn per episode with weights
    `mix` (airpods_scripted.OPERATORS); each episode then names its "operator"."""
    # MuJoCo is imported by the AirPods task alone; airpods_demos imports airpods_env first, which
    # sets MUJOCO_GL=egl for offscreen rendering
    import airpods_demos
    import airpods_env
    name = "airpods_demos" + ("" if task == "standard" else f"_{task}") + \
        ("" if n == 100 else f"_n{n}") + ("" if noise == 1.0 else f"_noise{noise:g}") + \
        (f"_dist{disturbed}" if disturbed else "") + ("" if demonstrators == "expert" else
            "_mixed" + ("" if tuple(mix) == (1, 1, 1) else "_" + "-".join(f"{w:g}" for w in mix)))
    path = os.path.join(data_dir, name + ".npz")
    want = airpods_demos.DemoNoise.scaled(noise)
    if not os.path.exists(path):
        print(f"[data] {path} not found: generating {n} scripted demonstrations ({task} task, "
              f"noise x{noise:g}"
              + (f", and {disturbed} more under a disturbance each" if disturbed else "")
              + (f", operators {dict(zip(airpods_demos.OPERATORS, mix))})"
                 if demonstrators == "mixed" else ")"))
        airpods_demos.generate_dataset(path, episodes=n, seed0=0, noise=want, task=task,
                                       disturbed=disturbed, demonstrators=demonstrators,
                                       mix=tuple(mix))
    d = airpods_demos.load_dataset(path)
    if d["meta"].get("n_disturbed", 0) != disturbed or len(d["episode_lengths"]) != n + disturbed:
        raise ValueError(f"{path} holds {len(d['episode_lengths'])} episodes, "
                         f"{d['meta'].get('n_disturbed', 0)} of them disturbed, not {n} + "
                         f"{disturbed}; delete it or pass another --data-dir")
    made_for = d["meta"].get("task", dataclasses.asdict(airpods_env.TASKS["standard"]))
    if made_for != dataclasses.asdict(airpods_env.get_task(task)):
        raise ValueError(f"{path} was generated for another task difficulty ({made_for}); delete "
                         f"it or pass another --data-dir")
    # tuples as the file stores them: lists
    want_json = json.loads(json.dumps(dataclasses.asdict(want)))
    if d["meta"].get("noise", want_json) != want_json:
        raise ValueError(f"{path} was generated with another demonstrator noise "
                         f"({d['meta']['noise']}); delete it or pass another --data-dir")
    want_ops = {k: json.loads(json.dumps(dataclasses.asdict(o)))
                for k, o in airpods_demos.OPERATORS.items()}
    made_by = (d["meta"].get("demonstrators", "expert"), d["meta"].get("operator_mix", []),
               d["meta"].get("operators", {}))
    if made_by != ((demonstrators, list(mix), want_ops) if demonstrators == "mixed"
                   else ("expert", [], {})):
        raise ValueError(f"{path} was made by other demonstrators ({made_by[0]}, mix {made_by[1]}, "
                         f"operators of another version); delete it or pass another --data-dir")
    ops = d["meta"].get("episode_operators") or ["expert"] * len(d["episode_lengths"])
    episodes = []
    for e in range(len(d["episode_lengths"])):
        idx = np.flatnonzero(d["episode_ids"] == e)
        episodes.append(airpods_episode(d["obs"][idx], d["actions"][idx], d["stages"][idx],
                                        d["next_stages"][idx], d["episode_success"][e], ops[e],
                                        obs))
    return episodes


def airpods_episode(states, actions, stages, next_stages, success, operator="expert", obs="state"):
    """One demonstration as an episode of D_off, from the arrays the dataset file stores per step
    (the state and stage before each action, and the stage after it; airpods_scripted.run_demo
    records the same).  The final observation is taken to be the last stored one, with the final
    stage as its label."""
    import airpods_env
    stage = np.concatenate([stages, next_stages[-1:]]).astype(np.int64)
    o = np.concatenate([states, states[-1:]])
    if obs == "relative":
        o = np.concatenate([o, airpods_env.relative_features(o)], 1)
    return {"obs": o, "actions": actions, "stage": stage,
            "progress": stage_time_progress(stage, len(airpods_env.STAGE_NAMES)),
            "success": bool(success), "operator": operator}


def airpods_spec(task, obs="state", max_steps=0):
    # airpods_demos imports airpods_env first, which sets MUJOCO_GL before MuJoCo is imported
    import airpods_demos
    import airpods_env as A
    if obs not in ("state", "relative"):
        raise ValueError(f"--obs must be state or relative for airpods, got {obs!r}")
    limit = max_steps or A.MAX_STEPS  # --max-steps: the episodes' time limit (0: the env's own)
    # the envs come from Gymnasium's registry, as a user's
    env_id = {t: i for i, t in A.ENV_IDS.items()}[task]
    make = lambda **kw: gymnasium.make(env_id, obs_mode=obs, max_steps=limit,
                                       disable_env_checker=True, **kw)
    return dict(make=make, gym_id=env_id,
                demos=lambda n, seed, data_dir, noise=1.0, disturbed=0, demonstrators="expert",
                    mix=(1, 1, 1): airpods_demo_episodes(n, seed, data_dir, task, noise, obs,
                                                         disturbed, demonstrators, mix),
                stage_names=A.STAGE_NAMES, preset="airpods", time_in_obs=False,
                # the env under one disturbance family (Table q2_disturbance); a rollout GIF
                make_disturbed=lambda name: make(disturbance=name),
                media=lambda ep, out, label: airpods_demos.rollout_gif(ep, out, label, task))


def toy_spec(task, obs="state", max_steps=0):
    if max_steps:
        raise ValueError("--max-steps is for --env airpods (the toy's observation holds "
                         "t / max_steps)")
    if task != "standard":
        raise ValueError(f"the toy has one difficulty; --task {task} is for --env airpods")
    if obs != "state":
        raise ValueError(f"the toy has one observation; --obs {obs} is for --env airpods")
    return dict(make=lambda: gymnasium.make(toy_env.ENV_ID, disable_env_checker=True),
                gym_id=toy_env.ENV_ID,
                demos=lambda n, seed, data_dir, noise=1.0, disturbed=0, demonstrators="expert",
                    mix=(1, 1, 1): toy_demos(n, seed, noise, disturbed, demonstrators),
                stage_names=toy_env.STAGE_NAMES, preset="toy", time_in_obs=True)


def toy_demos(n, seed, noise=1.0, disturbed=0, demonstrators="expert"):
    if noise != 1.0 or disturbed or demonstrators != "expert":
        raise ValueError("--demo-noise, --demo-disturbed and --demonstrators are for --env airpods "
                         "(the toy's demonstrator has one noise level, one random speed per "
                         "episode and no disturbances)")
    return toy_env.generate_demos(n, seed)


ENVS = {"toy": toy_spec, "airpods": airpods_spec}    # env name -> spec(task, obs, max_steps)


def operator_mix(cfg):
    """--operator-mix of a run's config (or of an older run's saved namespace: 1,1,1) as three
    weights (better, okay, worse); a one-line ValueError unless they are three finite weights >= 0,
    not all 0."""
    text = str(getattr(cfg, "operator_mix", "1,1,1"))
    try:
        mix = tuple(float(w) for w in text.split(","))
    except ValueError:
        mix = ()
    if len(mix) != 3 or not all(math.isfinite(w) and w >= 0 for w in mix) or sum(mix) <= 0:
        raise ValueError(f"--operator-mix must be three weights >= 0, not all 0, such as 2,1,1; "
                         f"got {text!r}")
    return mix


def offline_demos(cfg):
    """D_off's episodes for a run's config (a Config or the saved namespace of an older run, whose
    missing fields take their defaults)."""
    return env_spec(cfg)["demos"](cfg.n_demos, cfg.seed, cfg.data_dir, cfg.demo_noise,
                                  getattr(cfg, "demo_disturbed", 0),
                                  getattr(cfg, "demonstrators", "expert"), operator_mix(cfg))


def sarm_extra_demos(cfg):
    """--sarm-disturbed N: N more demonstrations, each under one disturbance and recovered, for
    SARM's annotated set alone.  They are the episodes after D_off's of the dataset with N more
    disturbed episodes, so none of them is in D_off."""
    if not getattr(cfg, "sarm_disturbed", 0):
        return []
    d_off = cfg.n_demos + getattr(cfg, "demo_disturbed", 0)
    return env_spec(cfg)["demos"](cfg.n_demos, cfg.seed, cfg.data_dir, cfg.demo_noise,
                                  d_off - cfg.n_demos + cfg.sarm_disturbed,
                                  getattr(cfg, "demonstrators", "expert"),
                                  operator_mix(cfg))[d_off:]


def env_spec(cfg):
    """The spec of a run's config (a Config or its saved namespace): its env, task difficulty and
    observation."""
    # a namespace without max_steps: 0
    return ENVS[cfg.env](cfg.task, cfg.obs, getattr(cfg, "max_steps", 0))


# ============================================================================ data
STD_FLOOR = 1e-2


@dataclass
class Normalizer:
    """Observation mean/std and per-dimension action range from the offline data (saved with
    checkpoints).  The std has a floor (STD_FLOOR unless `--std-floor`): a dimension that barely
    moves in the demonstrations (the AirPods case stays level, so its quaternion's std is ~4e-4)
    would otherwise turn a small tilt at deployment into a z-score of 100 and push the policy far
    out of its training distribution.  clip > 0 also clips every z-score to [-clip, clip]
    (`--obs-clip`; 0: off): the floor alone still gives z-scores up to ~90 when a pod tilts, which
    the demonstrations never show (tools/online_data_check.py counts them; docs/experiments.md)."""
    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_low: np.ndarray
    act_high: np.ndarray
    clip: float = 0.0

    @staticmethod
    def fit(episodes, clip=0.0, floor=STD_FLOOR):
        obs = np.concatenate([e["obs"] for e in episodes])
        act = np.concatenate([e["actions"] for e in episodes])
        return Normalizer(obs.mean(0), np.maximum(obs.std(0) + 1e-6, floor), act.min(0),
                          act.max(0), float(clip))

    @staticmethod
    def of_run(episodes, cfg):
        """The normaliser a run fits on D_off: its clip and std floor (train.py, and the tools that
        must see the run's inputs)."""
        return Normalizer.fit(episodes, cfg.obs_clip, cfg.std_floor)

    def z(self, o):                         # the z-scores before the clip
        return (o - self.obs_mean) / self.obs_std

    def obs(self, o):
        z = self.z(o)
        return np.clip(z, -self.clip, self.clip) if self.clip > 0 else z

    def act(self, a):                       # raw -> [-1, 1]
        return 2 * (a - self.act_low) / np.maximum(self.act_high - self.act_low, 1e-6) - 1

    def unact(self, a):                     # [-1, 1] -> raw
        return (a + 1) / 2 * np.maximum(self.act_high - self.act_low, 1e-6) + self.act_low


def chunk_episodes(episodes, H, time_in_obs=True, plans_only=False):
    """Every step t of every episode -> one chunk transition (o_t, a_{t:t+H}, o_{t+H}).  Actions
    past the episode end repeat its last action; o_{t+H} is clipped to the last observation.
    success / failed mark the chunk in which the episode ended (for the terminal term of Eq.
    chunkreward).  done (no bootstrap in Eq. qloss) marks success, and the time limit only where
    time is part of the observation (the toy); where it is not (AirPods), a time-limit truncation is
    not a state of the MDP, so its chunk bootstraps through V(o_{t+H}) and only the failure reward
    r_fail marks it.  An episode the operator stopped (rollouts.operator_stop) ends failed: done.
    plans_only: only the steps at which a rollout sampled a chunk (its "plan_starts"), so that each
    stored chunk is one executed flow sample."""
    out = {k: [] for k in ("obs", "actions", "next_obs", "done", "success", "failed", "z", "z_next",
                           "phi", "phi_next", "ep_success")}
    for e in episodes:
        L = len(e["actions"])
        for t in (e["plan_starts"] if plans_only else range(L)):
            idx = np.minimum(np.arange(t, t + H), L - 1)
            tn, done = min(t + H, L), t + H >= L
            out["obs"].append(e["obs"][t])
            out["actions"].append(e["actions"][idx])
            out["next_obs"].append(e["obs"][tn])
            out["done"].append(done and (e["success"] or time_in_obs or e.get("stopped", False)))
            out["success"].append(done and e["success"])
            out["failed"].append(done and not e["success"])
            out["z"].append(e["stage"][t])
            out["z_next"].append(e["stage"][tn])
            out["phi"].append(e["progress"][t])
            out["phi_next"].append(e["progress"][tn])
            out["ep_success"].append(bool(e["success"]))
    return {k: np.asarray(v) for k, v in out.items()}


def label_rewards(chunks, sarm, rcfg, oracle=False):
    """Eq. (chunkreward) with SARM's z, phi (or the privileged ones if oracle) ->
    {"r", "phi", "phi_next"}, (N,) each: the reward and the progress it was computed from (RA-BC
    weights samples by the latter)."""
    if oracle:
        z, zn, phi, phin = chunks["z"], chunks["z_next"], chunks["phi"], chunks["phi_next"]
    else:
        z, phi = (x.numpy()
                  for x in sarm.predict(torch.as_tensor(chunks["obs"], dtype=torch.float32)))
        zn, phin = (x.numpy()
                    for x in sarm.predict(torch.as_tensor(chunks["next_obs"], dtype=torch.float32)))
    r, _ = chunk_reward(phi, phin, z, zn, chunks["success"], chunks["failed"], rcfg)
    return {"r": r, "phi": phi, "phi_next": phin}


def to_tensors(chunks, labels, norm, device):
    """A buffer (module docstring) from chunk_episodes' chunks and label_rewards' labels."""
    f = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32, device=device)
    return {"s": f(norm.obs(chunks["obs"])), "a": f(norm.act(chunks["actions"])),
            "r": f(labels["r"]), "s_next": f(norm.obs(chunks["next_obs"])),
            "done": f(chunks["done"]), "phi": f(labels["phi"]), "phi_next": f(labels["phi_next"]),
            "ep_success": f(chunks["ep_success"])}


def cat_buffers(buf, more):
    """buf with more's rows appended (more itself where buf is None)."""
    return more if buf is None else {k: torch.cat([buf[k], more[k]]) for k in buf}


def sample(buf, n, gen):
    idx = torch.randint(len(buf["s"]), (n,), generator=gen).to(buf["s"].device)
    return {k: v[idx] for k, v in buf.items()}


def add_episodes(on_buf, episodes, H, spec, sarm, rcfg, norm, oracle, device, phase,
                 plans_only=False):
    """D_on <- D_on + the chunks of new rollouts, rewards labelled by SARM (Algorithm alg:main,
    online phase).  plans_only: each executed chunk once (chunk_episodes).  Unstable simulations are
    reported and discarded.  Returns the buffer and SARM's stage accuracy on these episodes against
    the env's privileged stage ({"sarm/don_stage_acc": ...}; {} if none was kept)."""
    bad = [i for i, e in enumerate(episodes) if e["unstable"]]
    if bad:
        print(f"\n[{phase}] discarding {len(bad)} unstable rollout(s) of {len(episodes)}")
        episodes = [e for e in episodes if not e["unstable"]]
    if not episodes:
        return on_buf, {}
    z_hat, _ = sarm.predict(torch.as_tensor(np.concatenate([e["obs"] for e in episodes]),
                                            dtype=torch.float32))
    acc = float((z_hat.numpy() == np.concatenate([e["stage"] for e in episodes])).mean())
    ch = chunk_episodes(episodes, H, spec["time_in_obs"], plans_only)
    return cat_buffers(on_buf, to_tensors(ch, label_rewards(ch, sarm, rcfg, oracle), norm,
                                          device)), {"sarm/don_stage_acc": acc}
