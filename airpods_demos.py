"""Demonstration datasets, media and the command line of the AirPods env (`airpods_env.py`).

The scripted demonstrator itself is `airpods_scripted.py`; this file records its episodes (as ACT's
record_sim_episodes.py does), loads and replays them, renders GIFs, and runs a plain-regressor
headroom check (`bc_check`).

Dataset format (`generate_dataset` / `load_dataset`), one .npz (+ a .json copy of the metadata):
    obs (N, 48) float32, actions (N, 10) float32 in [-1, 1], rewards (N,) float32,
    stages (N,) int8 stage at obs, next_stages (N,) int8 stage after the action,
    terminals (N,) bool (success reached),
    timeouts (N,) bool (last step of an unsuccessful episode),
    episode_ids (N,) int32, episode_starts (N,) bool,
    episode_seeds (E,) int64, episode_lengths (E,) int32, episode_success (E,) bool,
    episode_max_stage (E,) int8,
    meta_json () str: {"format": "airpods_demos/v1", obs layout, action scaling, noise, ...}.
  Pixels are not stored: simulation is deterministic, so replaying an episode's actions from its
  seed (`replay_episode`) reproduces it and can be rendered.

CLI:  python airpods_demos.py generate --episodes 100 --out data/airpods_demos.npz
          (about 1 min on 1 core)
      python airpods_demos.py demo-table --seeds 50 --task easy
          per operator: success, duration, attempts
      python airpods_demos.py disturbance-table --seeds 50  demonstrator under each disturbance
      python airpods_demos.py clearance-sweep               insertion vs systematic slot error
      python airpods_demos.py media --out demo.gif          GIF + contact sheet of one demonstration
      python airpods_demos.py bc-check --data data/airpods_demos.npz
          chunked-MLP BC headroom check (torch)
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import zipfile

import numpy as np

# airpods_env first: it sets MUJOCO_GL=egl before mujoco is imported
from airpods_env import (ACTION_DIM, CONTROL_HZ, DISTURBANCES, DPOS_SCALE,  # isort: skip
                         DYAW_SCALE, MAX_STEPS, OBS_DIM, OBS_LAYOUT, PHYSICS_DT, STAGE_NAMES,
                         SUBSTEPS, TASKS, AirPodsEnv, Task)
import mujoco  # noqa: E402

from airpods_scripted import (
    DEMONSTRATORS,
    OPERATORS,
    DemoNoise,
    clearance_sweep,
    demo_table,
    disturbance_table,
    draw_operator,
    format_demo_table,
    run_demo,
)

# --------------------------------------------------------------------------------------------------
# Datasets
# --------------------------------------------------------------------------------------------------
DATASET_FORMAT = "airpods_demos/v1"
_STEP_KEYS = {"obs": (np.float32, (OBS_DIM,)), "actions": (np.float32, (ACTION_DIM,)),
              "rewards": (np.float32, ()), "stages": (np.int8, ()), "next_stages": (np.int8, ()),
              "terminals": (np.bool_, ()), "timeouts": (np.bool_, ()),
              "episode_ids": (np.int32, ()), "episode_starts": (np.bool_, ())}
_EP_KEYS = {"episode_seeds": np.int64, "episode_lengths": np.int32, "episode_success": np.bool_,
            "episode_max_stage": np.int8}


def dataset_metadata(noise: DemoNoise, n_episodes: int, seed0: int, task: Task = Task(),
                     demonstrators="expert", mix=(1.0, 1.0, 1.0)) -> dict:
    return {"format": DATASET_FORMAT, "obs_dim": OBS_DIM, "action_dim": ACTION_DIM,
            "obs_layout": OBS_LAYOUT,
            "action_layout": "per arm [left, right]: dx, dy, dz, dyaw, gripper(>0 close)",
            "dpos_scale_m": DPOS_SCALE, "dyaw_scale_rad": DYAW_SCALE, "control_hz": CONTROL_HZ,
            "substeps": SUBSTEPS, "physics_dt": PHYSICS_DT, "max_steps": MAX_STEPS,
            "clearance_m": task.clearance, "task": dataclasses.asdict(task),
            "stage_names": list(STAGE_NAMES), "noise": dataclasses.asdict(noise),
            "n_episodes": n_episodes, "demonstrators": demonstrators,
            "operators": {k: dataclasses.asdict(o) for k, o in OPERATORS.items()}
                         if demonstrators == "mixed" else {},
            "operator_mix": list(mix) if demonstrators == "mixed" else [], "seed0": seed0,
            "mujoco_version": mujoco.__version__}


def generate_dataset(out: str, episodes: int = 100, seed0: int = 0, noise: DemoNoise | None = None,
                     verbose: bool = True, task="standard", disturbed: int = 0,
                     demonstrators: str = "expert", mix=(1.0, 1.0, 1.0)) -> dict:
    """Roll out `episodes` scripted demonstrations (seeds seed0 .. seed0+episodes-1) and write `out`
    (.npz) plus `out` with .json suffix (metadata). All episodes are kept, failed ones too
    (episode_success). disturbed > 0 appends that many more (seeds continuing), each under one
    disturbance family in turn (DISTURBANCES), from which the demonstrator, which sees the state,
    recovers; the metadata's "episode_disturbances" names each episode's family (None: undisturbed),
    so that replays reproduce it. demonstrators "mixed": each episode by an operator drawn from
    OPERATORS with weights `mix` (better, okay, worse), named per episode in the metadata's
    "episode_operators"; "expert": the one proficient demonstrator."""
    noise = DemoNoise() if noise is None else noise
    if demonstrators not in DEMONSTRATORS:
        raise ValueError(f"demonstrators must be one of {DEMONSTRATORS}, got {demonstrators!r}")
    if episodes <= 0 or disturbed < 0:
        raise ValueError(f"episodes must be positive and disturbed >= 0, got {episodes} and "
                         f"{disturbed}")
    families = [None] * episodes + [DISTURBANCES[i % len(DISTURBANCES)] for i in range(disturbed)]
    # None: the undisturbed env
    envs = {fam: AirPodsEnv(task=task, disturbance=fam) for fam in set(families)}
    cols = {k: [] for k in _STEP_KEYS}
    ep_cols = {k: [] for k in _EP_KEYS}
    from reports import progress_bar  # tqdm on a terminal; in a log, the lines below
    n_fired, t0, ops = 0, time.time(), []
    bar = progress_bar(len(families), "[generate]", unit="episode") if verbose else None
    for e, fam in enumerate(families):
        seed = seed0 + e
        op = draw_operator(seed, mix) if demonstrators == "mixed" else None
        r = run_demo(envs[fam], seed, noise, operator=op)
        ops.append(r["operator"])
        n_fired += r["disturbance_fired"]
        n = len(r["actions"])
        cols["obs"].append(r["obs"])
        cols["actions"].append(r["actions"])
        cols["rewards"].append(r["rewards"])
        cols["stages"].append(r["stages"])
        cols["next_stages"].append(r["next_stages"])
        term = np.zeros(n, bool)
        tout = np.zeros(n, bool)
        (term if r["terminated"] else tout)[-1] = True
        cols["terminals"].append(term)
        cols["timeouts"].append(tout)
        cols["episode_ids"].append(np.full(n, e, np.int32))
        st = np.zeros(n, bool)
        st[0] = True
        cols["episode_starts"].append(st)
        ep_cols["episode_seeds"].append(seed)
        ep_cols["episode_lengths"].append(n)
        ep_cols["episode_success"].append(r["success"])
        ep_cols["episode_max_stage"].append(r["max_stage"])
        if bar is not None:
            bar.update(1)
        if bar is not None and bar.disable and ((e + 1) % 10 == 0 or e + 1 == len(families)):
            sr = np.mean(ep_cols["episode_success"])
            print(f"[generate] {e + 1}/{len(families)} episodes, success so far {sr:.0%}, "
                  f"{time.time() - t0:.0f}s elapsed", flush=True)
    if bar is not None:
        bar.close()
    arrays = {k: np.concatenate(v).astype(_STEP_KEYS[k][0]) for k, v in cols.items()}
    arrays.update({k: np.asarray(v, dtype=_EP_KEYS[k]) for k, v in ep_cols.items()})
    meta = dataset_metadata(noise, len(families), seed0, envs[None].task, demonstrators, mix)
    meta.update(n_steps=int(len(arrays["actions"])),
                success_rate=float(np.mean(arrays["episode_success"])),
                generation_seconds=round(time.time() - t0, 1), n_disturbed=disturbed,
                n_disturbance_fired=int(n_fired), episode_disturbances=families,
                episode_operators=ops)
    arrays["meta_json"] = np.array(json.dumps(meta))
    d = os.path.dirname(os.path.abspath(out))
    os.makedirs(d, exist_ok=True)
    out = out if out.endswith(".npz") else out + ".npz"   # the .npz suffix np.savez would add
    tmp = f"{out}.{os.getpid()}.tmp"           # atomic: a kill mid-write, or two runs
    try:                                       # generating at once, never leave a half-written
        with open(tmp, "wb") as f:             # file where the next run would read it
            np.savez_compressed(f, **arrays)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    with open(os.path.splitext(out)[0] + ".json", "w") as f:
        json.dump(meta, f, indent=1)
    return meta


def load_dataset(path: str) -> dict:
    """Load and validate a dataset written by generate_dataset. Returns a dict of arrays plus "meta"
    (dict). Raises ValueError with a one-line message on a missing, corrupt or inconsistent file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ValueError(f"{path}: no such dataset file") from None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        raise ValueError(f"{path}: not a readable .npz dataset ({type(e).__name__}: {e})") from None
    missing = [k for k in list(_STEP_KEYS) + list(_EP_KEYS) + ["meta_json"] if k not in data]
    if missing:
        raise ValueError(f"{path}: missing arrays {missing}")
    try:
        meta = json.loads(str(data.pop("meta_json")))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: meta_json is not valid JSON ({e})") from None
    if meta.get("format") != DATASET_FORMAT:
        raise ValueError(f"{path}: format {meta.get('format')!r}, expected {DATASET_FORMAT!r}")
    if meta.get("obs_dim") != OBS_DIM or meta.get("action_dim") != ACTION_DIM:
        raise ValueError(f"{path}: obs/action dim {meta.get('obs_dim')}/{meta.get('action_dim')} "
                         f"do not match this env ({OBS_DIM}/{ACTION_DIM})")
    N = len(data["actions"])
    for k, (dt, tail) in _STEP_KEYS.items():
        a = data[k]
        if a.shape != (N,) + tail:
            raise ValueError(f"{path}: {k} has shape {a.shape}, expected {(N,) + tail}")
        if a.dtype != dt:
            raise ValueError(f"{path}: {k} has dtype {a.dtype}, expected {np.dtype(dt)}")
    E = len(data["episode_lengths"])
    for k, dt in _EP_KEYS.items():
        if data[k].shape != (E,) or data[k].dtype != dt:
            raise ValueError(f"{path}: {k} has shape {data[k].shape} dtype {data[k].dtype}, "
                             f"expected ({E},) {np.dtype(dt)}")
    for k in ("obs", "actions", "rewards"):
        if not np.all(np.isfinite(data[k])):
            raise ValueError(f"{path}: {k} contains NaN or inf")
    if np.abs(data["actions"]).max(initial=0) > 1.0:
        raise ValueError(f"{path}: actions outside [-1, 1]")
    if int(data["episode_lengths"].sum()) != N or np.any(data["episode_lengths"] <= 0):
        raise ValueError(f"{path}: episode_lengths sum to {int(data['episode_lengths'].sum())}, "
                         f"expected N={N}")
    ids = np.repeat(np.arange(E, dtype=np.int32), data["episode_lengths"])
    if not np.array_equal(ids, data["episode_ids"]):
        raise ValueError(f"{path}: episode_ids are inconsistent with episode_lengths")
    starts = np.zeros(N, bool)
    starts[np.r_[0, np.cumsum(data['episode_lengths'])[:-1]]] = True
    if not np.array_equal(starts, data["episode_starts"]):
        raise ValueError(f"{path}: episode_starts are inconsistent with episode_lengths")
    if np.any(data["stages"] < 0) or np.any(data["stages"] > 8) or np.any(data["next_stages"] > 8):
        raise ValueError(f"{path}: stage labels outside 0..8")
    fams = meta.get("episode_disturbances", [None] * E)  # files older than --demo-disturbed: none
    if (not isinstance(fams, list) or len(fams) != E
            or any(f is not None and f not in DISTURBANCES for f in fams)):
        raise ValueError(f"{path}: meta episode_disturbances must list {E} entries, each None or "
                         f"one of {DISTURBANCES}")
    data["meta"] = meta
    return data


def dataset_task(d: dict) -> Task:
    """The task difficulty a loaded dataset was generated for (datasets older than Task: the
    standard one)."""
    return Task(**d["meta"]["task"]) if "task" in d["meta"] else TASKS["standard"]


def replay_episode(data: dict, episode: int, env: AirPodsEnv | None = None,
                   frame_cb=None) -> np.ndarray:
    """Re-simulate one stored episode from its seed and actions (the sim is deterministic); returns
    the re-simulated state observations (T, 48). Use env=AirPodsEnv(obs_mode="pixels") or frame_cb
    for pixels; the default env has the dataset's task difficulty and the episode's disturbance
    family."""
    fam = data["meta"].get("episode_disturbances", [None] * len(data["episode_lengths"]))[episode]
    env = env or AirPodsEnv(task=dataset_task(data), disturbance=fam)
    env.disturbance = fam  # a given env replays the episode's disturbance as well
    start = int(np.r_[0, np.cumsum(data["episode_lengths"])][episode])
    acts = data["actions"][start:start + int(data["episode_lengths"][episode])]
    obs, info = env.reset(seed=int(data["episode_seeds"][episode]))
    out = []
    for a in acts:
        out.append(env._state_vector())
        obs, _, te, tr, info = env.step(a)
        if frame_cb:
            frame_cb(env, info)
    return np.asarray(out, np.float32)


class FrameRecorder:
    """frame_cb for run_demo / replay_actions: every `every`-th step, one tile (front | left wrist
    over right wrist) with the time and stage written on it. save(out) writes an animated GIF (if
    out ends in .gif) and always a 12-frame contact-sheet PNG next to it."""

    def __init__(self, every: int = 2, size=(240, 320), label: str = ""):
        self.every, self.size, self.label, self.frames, self.step = every, tuple(size), label, [], 0

    def __call__(self, env: "AirPodsEnv", info: dict):
        from PIL import Image, ImageDraw

        if self.step % self.every == 0 or info["success"] or info.get("unstable"):
            h, w = self.size
            f = env.render_camera("front", h, w)
            wl = env.render_camera("left_wrist", h // 2, w // 2)
            wr = env.render_camera("right_wrist", h // 2, w // 2)
            im = Image.fromarray(np.concatenate([f, np.concatenate([wl, wr], 0)], 1))
            ImageDraw.Draw(im).text((4, 4), f"{self.label}t={info['t'] / CONTROL_HZ:4.1f}s stage "
                                    f"{info['stage']}/8", fill=(255, 255, 0))
            self.frames.append(im)
        self.step += 1

    def save(self, out: str) -> dict:
        from PIL import Image

        if not self.frames:
            raise ValueError("FrameRecorder.save: no frames were recorded")
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        gif = out if out.lower().endswith(".gif") else None
        if gif:
            self.frames[0].save(out, save_all=True, append_images=self.frames[1:],
                                duration=int(1000 * self.every / CONTROL_HZ), loop=0)
        idx = np.linspace(0, len(self.frames) - 1, 12).round().astype(int)
        w, h = self.frames[0].size
        sheet = Image.new("RGB", (4 * w, 3 * h))
        for k, i in enumerate(idx):
            sheet.paste(self.frames[i], ((k % 4) * w, (k // 4) * h))
        sheet_path = os.path.splitext(out)[0] + "_sheet.png"
        sheet.save(sheet_path)
        return {"frames": len(self.frames), "gif": gif, "sheet": sheet_path}


def make_media(out: str, seed: int = 0, noise: DemoNoise | None = None, every: int = 2,
               size=(240, 320)) -> dict:
    """Render one full scripted demonstration: an animated GIF (front | left wrist | right wrist)
    when `out` ends in .gif, and always a contact-sheet PNG next to it (out with _sheet.png)."""
    env = AirPodsEnv()
    rec = FrameRecorder(every, size)
    r = run_demo(env, seed, noise, record=False, frame_cb=rec)
    env.close()
    return {**rec.save(out), "success": r["success"], "max_stage": r["max_stage"],
            "steps": r["steps"]}


def replay_actions(seed: int, actions, frame_cb=None, disturbance: str | None = None,
                   task="standard") -> dict:
    """Re-simulate a policy rollout from its reset seed and the actions it executed (the sim is
    deterministic), calling frame_cb(env, info) after every step; used to render a trained policy's
    rollout after the fact. Returns the final info."""
    env = AirPodsEnv(disturbance=disturbance, task=task)
    obs, info = env.reset(seed=int(seed))
    for a in np.asarray(actions, np.float32):
        obs, _, term, trunc, info = env.step(a)
        if frame_cb:
            frame_cb(env, info)
        if term or trunc:
            break
    env.close()
    return info


def rollout_gif(ep: dict, out: str, label: str, task="standard") -> dict:
    """Render a policy's rollout after the fact (train.py's policy_rollout.gif): replay its executed
    actions from its reset seed. ep: a rollout dict with seed, actions (L, 10) and stage (L+1,)."""
    rec = FrameRecorder(every=3, label=f"{label}  ")
    info = replay_actions(ep["seed"], ep["actions"], rec, task=task)
    if info["stage"] != ep["stage"][-1]:
        print(f"[media] warning: the replay of seed {ep['seed']} ended in stage {info['stage']}, "
              f"the rollout in {ep['stage'][-1]}")
    return rec.save(out)


def bc_check(data_path: str, eval_seeds: int = 20, seed0: int = 5000, train_steps: int = 15000,
             horizon: int = 8, execute: int = 4, verbose: bool = True) -> dict:
    """Headroom check: a plain MLP behaviour-cloning policy (obs -> chunk of `horizon` actions, MSE,
    2 x 512 hidden, receding horizon: execute the first `execute` actions, then re-plan), trained on
    a dataset and evaluated on unseen seeds of the dataset's task difficulty; per-stage 'reached'
    rates. A weak stand-in for the flow policy of dit.py. Needs torch (imported lazily)."""
    import torch

    torch.manual_seed(0)
    torch.set_num_threads(1)
    d = load_dataset(data_path)
    N = len(d["obs"])
    last = (np.cumsum(d["episode_lengths"]) - 1)[d["episode_ids"]]
    # pad with the last action
    idx = np.minimum(np.arange(N)[:, None] + np.arange(horizon)[None], last[:, None])
    X = torch.tensor(d["obs"])
    Y = torch.tensor(d["actions"][idx].reshape(N, -1))
    mu, sd = X.mean(0), X.std(0) + 1e-3
    net = torch.nn.Sequential(torch.nn.Linear(OBS_DIM, 512), torch.nn.ReLU(),
                              torch.nn.Linear(512, 512), torch.nn.ReLU(),
                              torch.nn.Linear(512, ACTION_DIM * horizon))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, train_steps)
    g = torch.Generator().manual_seed(0)
    t0 = time.time()
    for it in range(train_steps):
        i = torch.randint(0, N, (256,), generator=g)
        loss = torch.nn.functional.mse_loss(net((X[i] - mu) / sd), Y[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if verbose and (it + 1) % 5000 == 0:
            print(f"[bc-check] step {it + 1}/{train_steps} loss {loss.item():.4f} "
                  f"{time.time() - t0:.0f}s", file=sys.stderr, flush=True)
    env = AirPodsEnv(task=dataset_task(d))       # evaluated on the task the data was made for
    reached = []
    for s in range(eval_seeds):
        obs, info = env.reset(seed=seed0 + s)
        done = False
        while not done:
            with torch.no_grad():
                chunk = net((torch.tensor(obs) - mu) / sd).numpy().reshape(horizon, ACTION_DIM)
            for a in chunk[:execute]:
                obs, _, term, trunc, info = env.step(np.clip(a, -1, 1))
                done = term or trunc
                if done:
                    break
        reached.append(info["stage_reached"])
        if verbose:
            print(f"[bc-check] eval seed {seed0 + s}: max stage {info['max_stage']}, success "
                  f"{info['success']}", file=sys.stderr, flush=True)
    reached = np.asarray(reached)
    return {"bc-mlp-chunk": {"per_stage": reached.mean(0), "overall": float(reached[:, 7].mean()),
                             "avg": float(reached.mean()), "mean_steps": float("nan"),
                             "n": eval_seeds, "insert_attempts_per_pod": float("nan")}}


def _noise_from_args(args) -> DemoNoise:
    return DemoNoise.off() if args.noise == "off" else DemoNoise()


def main(argv=None):
    p = argparse.ArgumentParser(description="Dual-arm AirPods assembly env (flowdpg, Sec. 4).")
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="write a scripted-demonstration dataset (.npz + .json)")
    g.add_argument("--episodes", type=int, default=100)
    g.add_argument("--out", default="data/airpods_demos.npz")
    g.add_argument("--seed0", type=int, default=0)
    g.add_argument("--noise", choices=["default", "off"], default="default")
    g.add_argument("--task", choices=list(TASKS), default="standard", help="difficulty (Task)")
    g.add_argument("--disturbed", type=int, default=0,
                   help="this many more episodes, each under one disturbance family in turn, "
                        "recovered by the demonstrator")
    g.add_argument("--demonstrators", choices=DEMONSTRATORS, default="expert",
                   help="expert: one proficient demonstrator; mixed: operators of three "
                        "proficiencies")
    g.add_argument("--mix", type=float, nargs=3, default=(1.0, 1.0, 1.0),
                   metavar=("BETTER", "OKAY", "WORSE"),
                   help="with --demonstrators mixed: the operators' weights")
    t = sub.add_parser("demo-table",
                       help="per-stage success, duration and attempts of the scripted demonstrator")
    t.add_argument("--seeds", type=int, default=50)
    t.add_argument("--seed0", type=int, default=1000)
    t.add_argument("--task", choices=list(TASKS), default="standard", help="difficulty (Task)")
    t.add_argument("--demonstrators", choices=DEMONSTRATORS, default="mixed",
                   help="mixed: one row per operator (OPERATORS); expert: the expert with its "
                        "noise and without")
    me = sub.add_parser("media", help="GIF + contact sheet of one full demonstration")
    me.add_argument("--out", default="demo.gif")
    me.add_argument("--seed", type=int, default=0)
    me.add_argument("--noise", choices=["default", "off"], default="default")
    dt = sub.add_parser("disturbance-table", help="scripted demonstrator under each disturbance")
    dt.add_argument("--seeds", type=int, default=50)
    dt.add_argument("--seed0", type=int, default=1000)
    dt.add_argument("--noise", choices=["default", "off"], default="default")
    cs = sub.add_parser("clearance-sweep", help="one insertion attempt per systematic slot error")
    cs.add_argument("--seed", type=int, default=0)
    bc = sub.add_parser("bc-check", help="train a plain MLP BC policy on a dataset and report "
                        "per-stage success")
    bc.add_argument("--data", default="data/airpods_demos.npz")
    bc.add_argument("--seeds", type=int, default=20)
    bc.add_argument("--steps", type=int, default=15000)
    args = p.parse_args(argv)
    if args.cmd == "generate":
        t0 = time.time()
        meta = generate_dataset(args.out, args.episodes, args.seed0, _noise_from_args(args),
                                task=args.task, disturbed=args.disturbed,
                                demonstrators=args.demonstrators, mix=tuple(args.mix))
        print(f"wrote {args.out}: {meta['n_steps']} steps, {meta['n_episodes']} episodes "
              f"({args.disturbed} disturbed, {meta['n_disturbance_fired']} fired), success "
              f"{meta['success_rate']:.0%}, {time.time() - t0:.1f}s")
    elif args.cmd == "demo-table":
        ops = OPERATORS if args.demonstrators == "mixed" else None
        print(format_demo_table(demo_table(args.seeds, args.seed0, task=args.task, operators=ops)))
    elif args.cmd == "disturbance-table":
        print(disturbance_table(args.seeds, args.seed0, _noise_from_args(args)))
    elif args.cmd == "clearance-sweep":
        print(clearance_sweep(args.seed))
    elif args.cmd == "bc-check":
        print(format_demo_table(bc_check(args.data, args.seeds, train_steps=args.steps)))
    elif args.cmd == "media":
        t0 = time.time()
        r = make_media(args.out, args.seed, _noise_from_args(args))
        print(f"wrote {r['gif'] or ''} {r['sheet']}: {r['frames']} frames, demo "
              f"success={r['success']} (stage {r['max_stage']}/8, {r['steps']} steps), "
              f"{time.time() - t0:.1f}s")


if __name__ == "__main__":
    main()
