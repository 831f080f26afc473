"""The scripted demonstrator of the AirPods env (`airpods_env.py`), and its evaluation tables.

It stands in for the paper's teleoperated demonstrations (Sec. 4), as ACT keeps scripted_policy.py
beside sim_env.py. Datasets, media and the command line are in `airpods_demos.py`.

`demo_script` is a generator of waypoints in the env's action space, closed-loop on privileged
poses, with noise (`DemoNoise`: action noise, per-attempt grasp-point error, per-attempt
slot-position and yaw error) and retries (lift, re-aim, retry; re-grasp a dropped pod). The left arm
lifts the case 3 cm and holds it while the right arm works. `evaluate_policy(make_policy, ...)` runs
the paper's protocol (retries allowed, per-stage "reached" rates) for any policy, with or without a
disturbance; `demo_table`, `disturbance_table` and `clearance_sweep` apply it to the demonstrator.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np

from airpods_env import (
    ACTION_DIM,
    CASE_FLOOR,
    CASE_H,
    DISTURBANCES,
    DPOS_SCALE,
    DYAW_SCALE,
    LID_CLOSED_THRESH,
    LID_OPEN_GOAL,
    LID_OPEN_THRESH,
    OBS_DIM,
    PLACE_POS,
    PROPRIO_DIM,
    STAGE_NAMES,
    AirPodsEnv,
    mat_yaw,
    nearest_mod_pi,
    pod_in_case,
    pod_seated,
    rotz,
    wrap,
)


# --------------------------------------------------------------------------------------------------
# Scripted demonstrator (stands in for GELLO teleoperation)
# --------------------------------------------------------------------------------------------------
@dataclass
class DemoNoise:
    """Imperfection of the scripted demonstrator. Defaults make the insertions the hard part."""
    action_std: float = 0.03
    """additive N(0, std) on the moving arm's normalised motion dims (x, y, z, yaw), every step"""
    grasp_xy_std: float = 0.002
    """m, per-attempt error of the perceived grasp point (GRASP_RADIUS is 12-15 mm)"""
    insert_xy_std: float = 0.0015
    """m, per-attempt error of the perceived slot position (clearance is 1.5 mm per side)"""
    insert_yaw_std: float = 0.05
    """rad, per-attempt error of the perceived slot yaw (tolerance about 0.13 rad)"""
    max_retries: int = 3
    """retries per sub-task (grasp, insertion attempt, lid) before the demonstrator gives up"""
    insert_bias_xy: tuple = (0.0, 0.0)
    """m, systematic slot-position error in the case frame (x, y), for clearance tests and sweeps"""
    insert_bias_yaw: float = 0.0
    """rad, systematic slot-yaw error"""

    @classmethod
    def off(cls, **kw) -> "DemoNoise":
        return cls(**{**dict(action_std=0.0, grasp_xy_std=0.0, insert_xy_std=0.0,
                             insert_yaw_std=0.0), **kw})

    @classmethod
    def scaled(cls, k: float) -> "DemoNoise":
        """The default demonstrator with its four stds times k (k = 1: the default; retries
        unchanged)."""
        d = cls()
        return cls(action_std=k * d.action_std, grasp_xy_std=k * d.grasp_xy_std,
                   insert_xy_std=k * d.insert_xy_std, insert_yaw_std=k * d.insert_yaw_std)


@dataclass(frozen=True)
class Operator:
    """A teleoperator's proficiency, as robomimic's multi-human datasets have operators rated
    "better", "okay" and "worse". One is drawn per episode (`draw_operator`); within the episode it
    varies where the critic can see it, so that similar states are followed by better and worse
    chunks:
      - a speed factor re-drawn at every sub-task (each grasp, lid sweep, insertion attempt and the
        placing) from `speed`, which scales the commanded motion (and the steps allowed to reach a
        waypoint);
      - hesitations: at any step, with probability `hesitate_p`, the moving arm slows to
        `hesitate_pace` of its pace for a number of steps drawn from `hesitate_steps`.  It slows and
        does not stop: a pause in the data (a zero chunk at a state where others move on) teaches a
        policy that has no memory to stay, and staying keeps it at that state (BC stalled in 80-90 %
        of its steps on data with pauses: docs/experiments.md);
      - approach precision: DemoNoise's perception errors (grasp point, slot position and yaw) times
        `precision`;
      - misaligned approaches: with probability `misalign_p` per insertion attempt the slot is aimed
        `misalign_m` off in a random direction (more than the pocket's clearance), so that the pod
        catches the rim, is backed off and retried.
    The env's time limit applies, so a slow, hesitant operator can run out of time."""
    name: str
    speed: tuple = (1.0, 1.0)
    hesitate_p: float = 0.0
    hesitate_steps: tuple = (4, 12)
    hesitate_pace: float = 0.15
    precision: float = 1.0
    misalign_p: float = 0.0
    misalign_m: float = 0.012


# the three proficiencies of the mixed demonstrations (docs/experiments.md: how they were chosen)
OPERATORS = {
    "better": Operator("better", speed=(0.75, 1.0), hesitate_p=0.005, precision=0.5,
                       misalign_p=0.05),
    "okay": Operator("okay", speed=(0.35, 0.75), hesitate_p=0.015, precision=1.0, misalign_p=0.2),
    "worse": Operator("worse", speed=(0.32, 0.7), hesitate_p=0.03, precision=1.5, misalign_p=0.4),
}
# expert: one proficient operator (DemoNoise alone); mixed: OPERATORS
DEMONSTRATORS = ("expert", "mixed")


def draw_operator(seed: int, mix: tuple = (1.0, 1.0, 1.0)) -> Operator:
    """The operator of the episode from reset(seed=seed): OPERATORS drawn with weights `mix`
    (better, okay, worse)."""
    w = np.asarray(mix, float)
    if w.shape != (len(OPERATORS),) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"the operator mix must be {len(OPERATORS)} weights >= 0, not all 0, "
                         f"got {mix}")
    k = np.random.default_rng([seed, 777]).choice(len(OPERATORS), p=w / w.sum())
    return list(OPERATORS.values())[k]


def demo_script(env: AirPodsEnv, noise: DemoNoise, rng: np.random.Generator,
                stats: dict | None = None, operator: Operator | None = None):
    """Generator of actions (10,) for one episode: left arm holds/places the case, right arm does
    the rest. Closed loop on privileged sim state (what a teleoperator sees). Returns when done or
    after giving up. `stats` (optional dict) is filled with attempt counters: grasp_<obj>,
    insert_<side>, insert_<side>_ok, and, with an operator, hesitations and misaligned (insertion
    attempts aimed off on purpose). operator None: the expert, whose actions depend on `noise` alone
    (the same stream as before operators)."""
    L, R = 0, 1
    stats = {} if stats is None else stats
    count = lambda k: stats.__setitem__(k, stats.get(k, 0) + 1)
    grip = [-1.0, -1.0]
    op = operator
    pace = [1.0]                                 # the current sub-task's speed factor

    def new_pace():
        if op is not None:
            pace[0] = float(rng.uniform(*op.speed))

    def perceive(std):                           # a perception std, times the operator's precision
        return std * (op.precision if op is not None else 1.0)

    def base():
        a = np.zeros(ACTION_DIM)
        a[4], a[9] = grip
        return a

    def move(arm, target_fn, speed=0.8, tol=0.003, yaw_tol=0.03, max_steps=60):
        """Drive arm's target toward target_fn() -> (pos, yaw); True when the measured pinch is
        within tol. An operator moves at speed times its pace (with as many more steps allowed) and
        may hesitate."""
        speed, max_steps = speed * pace[0], int(np.ceil(max_steps / pace[0]))
        slow = 0                                 # steps of hesitation left
        for _ in range(max_steps):
            if op is not None and op.hesitate_p > 0 and not slow and rng.random() < op.hesitate_p:
                count("hesitations")
                slow = int(rng.integers(op.hesitate_steps[0], op.hesitate_steps[1] + 1))
            v = speed * (op.hesitate_pace if slow else 1.0)
            slow = max(slow - 1, 0)
            pos, yaw = target_fn()
            a = base()
            o = 5 * arm
            a[o:o + 3] = np.clip((pos - env._p_cmd[arm]) / DPOS_SCALE, -v, v)
            a[o + 3] = np.clip(wrap(yaw - env._yaw_cmd[arm]) / DYAW_SCALE, -1, 1)
            if noise.action_std > 0:
                a[o:o + 4] += rng.normal(0.0, noise.action_std, 4)
            yield np.clip(a, -1.0, 1.0)
            p, y = env.pinch_pose(arm)
            if np.linalg.norm(pos - p) < tol and abs(wrap(yaw - y)) < yaw_tol:
                return True
        return False

    def wait(n):
        for _ in range(n):
            yield base()

    def set_grip(arm, g, n=3):
        grip[arm] = g
        yield from wait(n)

    def cur(arm):
        return env.pinch_pose(arm)

    def grasp(arm, obj, site, lift_to):
        """Top-down grasp of obj at site, then lift the pinch to absolute height lift_to."""
        for _ in range(noise.max_retries + 1):
            count(f"grasp_{obj}")
            new_pace()
            gstd = perceive(noise.grasp_xy_std)
            err = np.r_[rng.normal(0, gstd, 2), 0.0] if gstd else np.zeros(3)
            body = "case" if obj in ("case", "lid") else obj  # finger axis along the body's y axis
            yaw_fn = lambda: nearest_mod_pi(mat_yaw(env.body_pose(body)[1]), env._yaw_cmd[arm])
            yield from set_grip(arm, -1.0, 1)
            p0 = cur(arm)[0]
            above = lambda: env.site_pos(site) + err + np.array([0, 0, 0.06])
            if p0[2] < above()[2] - 0.01:  # first go up
                yield from move(arm, lambda: (np.r_[p0[:2], above()[2]], env._yaw_cmd[arm]),
                                tol=0.01)
            yield from move(arm, lambda: (above(), yaw_fn()), tol=0.006, max_steps=80)
            yield from move(arm, lambda: (env.site_pos(site) + err, yaw_fn()), speed=0.4, tol=0.002,
                            max_steps=40)
            yield from set_grip(arm, 1.0, 4)  # dwell closed before lifting
            if env.held(arm) == obj:
                if lift_to is not None:
                    pl = cur(arm)[0]
                    yield from move(arm, lambda: (np.r_[pl[:2], lift_to], env._yaw_cmd[arm]),
                                    speed=0.6, tol=0.005)
                return True
            yield from set_grip(arm, -1.0, 1)
            pu = cur(arm)[0]
            yield from move(arm, lambda: (pu + np.array([0, 0, 0.04]), env._yaw_cmd[arm]), tol=0.01,
                            max_steps=10)
        return False

    def lid_arc(arm, theta_goal, dtheta=0.1):
        """With the tab held, sweep the lid to theta_goal along its arc."""
        new_pace()
        off = cur(arm)[0] - env.site_pos("lid_tab")
        yaw = env._yaw_cmd[arm]
        th = env.lid_angle()
        n = int(np.ceil(abs(theta_goal - th) / dtheta))
        for k in range(1, n + 1):
            t = th + (theta_goal - th) * k / n
            yield from move(arm, lambda: (env.lid_tab_world(t) + off, yaw), speed=1.0, tol=0.006,
                            max_steps=4)
        yield from move(arm, lambda: (env.lid_tab_world(theta_goal) + off, yaw), tol=0.004,
                        max_steps=10)

    def operate_lid(arm, goal, ok):
        for _ in range(noise.max_retries + 1):
            if (yield from grasp(arm, "lid", "lid_tab", None)):
                yield from lid_arc(arm, goal)
                yield from set_grip(arm, -1.0, 2)
            pu = cur(arm)[0]
            yield from move(arm, lambda: (pu + np.array([0, 0, 0.05]), env._yaw_cmd[arm]), tol=0.01,
                            max_steps=10)
            if ok():
                return True
        return False

    def insert(arm, side):
        """Align the held pod over its slot (with per-attempt perception error), descend,
        release."""
        pod = f"pod_{side}"
        for _ in range(noise.max_retries + 1):
            if env.held(arm) != pod:
                return False
            count(f"insert_{side}")
            new_pace()
            ph, yh = cur(arm)
            pp, Rp = env.body_pose(pod)
            off = rotz(-yh) @ (pp - ph)  # pod centre in the hand-yaw frame
            dyaw = nearest_mod_pi(mat_yaw(env.body_pose("case")[1]), mat_yaw(Rp)) - mat_yaw(Rp)
            xstd, ystd = perceive(noise.insert_xy_std), perceive(noise.insert_yaw_std)
            e_xy = rng.normal(0, xstd, 2) if xstd else np.zeros(2)
            e_xy = e_xy + (rotz(mat_yaw(env.body_pose("case")[1]))[:2, :2]
                           @ np.asarray(noise.insert_bias_xy, float))
            if op is not None and op.misalign_p > 0 and rng.random() < op.misalign_p:
                count("misaligned")
                th = rng.uniform(0, 2 * np.pi)
                e_xy = e_xy + op.misalign_m * np.array([np.cos(th), np.sin(th)])
            e_yaw = (rng.normal(0, ystd) if ystd else 0.0) + noise.insert_bias_yaw
            yaw_t = yh + dyaw + e_yaw

            def tgt(dz):
                sp, _ = env.slot_world(side)
                q = sp + np.r_[e_xy, 0.0] + np.array([0, 0, dz])
                return q - rotz(yaw_t) @ off, yaw_t

            # pod height above its seated pose when its bottom is level with the rim
            rim = CASE_H - CASE_FLOOR
            yield from move(arm, lambda: tgt(rim + 0.04), tol=0.008, max_steps=60)
            yield from move(arm, lambda: tgt(rim + 0.008), speed=0.4, tol=0.001, yaw_tol=0.01,
                            max_steps=40)
            # descend, never commanding the pod more than 4 mm below where it is (do not force a
            # jammed pod)
            for _ in range(15):
                if pod_in_case(env.data, env.ids, side)[2] < rim - 0.008:
                    break
                yield from move(
                    arm, lambda: tgt(max(rim - 0.012,
                                         pod_in_case(env.data, env.ids, side)[2] - 0.004)),
                    speed=0.25, tol=0.0, max_steps=1)
            if pod_in_case(env.data, env.ids, side)[2] < rim - 0.006:  # pod entered the pocket
                count(f"insert_{side}_ok")
                yield from set_grip(arm, -1.0, 4)
                pu = cur(arm)[0]
                yield from move(arm, lambda: (pu + np.array([0, 0, 0.06]), env._yaw_cmd[arm]),
                                tol=0.01, max_steps=12)
                return pod_seated(env.data, env.ids, side, env.task.clearance)
            # back off, re-aim
            yield from move(arm, lambda: tgt(rim + 0.02), speed=0.5, tol=0.004, max_steps=15)
        return False

    # ---- stage 1: left arm grasps the case and lifts it 3 cm
    if not (yield from grasp(L, "case", "case_grasp", CASE_H / 2 + 0.03)):
        return
    # ---- stage 2: right arm opens the lid
    if not (yield from operate_lid(R, LID_OPEN_GOAL, lambda: env.lid_angle() > LID_OPEN_THRESH)):
        return
    # ---- stages 3-6: right arm grasps and inserts R then L pod
    for side in ("R", "L"):
        for _ in range(noise.max_retries + 1):
            if pod_seated(env.data, env.ids, side, env.task.clearance):
                break
            if env.held(R) != f"pod_{side}":
                if not (yield from grasp(R, f"pod_{side}", f"pod_{side}_grasp", 0.17)):
                    continue
            yield from insert(R, side)
        if not pod_seated(env.data, env.ids, side, env.task.clearance):
            return
    # ---- stage 7: right arm closes the lid
    if not (yield from operate_lid(R, 0.0, lambda: env.lid_angle() < LID_CLOSED_THRESH)):
        return
    # ---- stage 8: left arm places the case on the pad and lets go
    new_pace()
    pr = cur(R)[0]
    yield from move(R, lambda: (np.r_[pr[:2] + np.array([0, -0.1]), 0.25], env._yaw_cmd[R]),
                    tol=0.02, max_steps=15)
    cp = env.body_pose("case")[0]
    off = cur(L)[0] - cp
    yield from move(L, lambda: (np.r_[PLACE_POS, 0.03] + off, env._yaw_cmd[L]), tol=0.005,
                    max_steps=60)
    yield from move(L, lambda: (np.r_[PLACE_POS, 0.001] + off, env._yaw_cmd[L]), speed=0.3,
                    tol=0.003, max_steps=20)
    yield from set_grip(L, -1.0, 3)
    pl = cur(L)[0]
    yield from move(L, lambda: (pl + np.array([0, 0, 0.08]), env._yaw_cmd[L]), tol=0.01,
                    max_steps=15)
    yield from wait(3)


def run_demo(env: AirPodsEnv, seed: int, noise: DemoNoise | None = None, record: bool = True,
             frame_cb=None, operator: Operator | None = None, before_step=None) -> dict:
    """Roll out the scripted demonstrator (the expert, or `operator`) for one episode from
    reset(seed=seed). Returns dict with arrays obs, actions, rewards, stages, next_stages (if
    record) and summary fields. frame_cb(env, info) is called after reset and after each step;
    before_step(env, a, attempts) before each step, with the script's attempt counters as they stand
    when it chose a."""
    noise = DemoNoise() if noise is None else noise
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng([seed, 12345])
    stats = {}
    script = demo_script(env, noise, rng, stats, operator)
    O, A, Rw, S, S2 = [], [], [], [], []
    terminated = truncated = False
    if frame_cb:
        frame_cb(env, info)
    for a in script:
        a = a.astype(np.float32)  # step exactly what is stored: stored episodes replay bit-for-bit
        if before_step:
            before_step(env, a, stats)
        stage0 = info["stage"]
        obs2, r, terminated, truncated, info = env.step(a)
        if record:
            # "relative": the state part
            O.append(obs["state"] if env.obs_mode == "pixels" else obs[:OBS_DIM])
            A.append(a)
            Rw.append(r)
            S.append(stage0)
            S2.append(info["stage"])
        if frame_cb:
            frame_cb(env, info)
        obs = obs2
        if terminated or truncated:
            break
    out = {"success": bool(info["success"]), "max_stage": int(info["max_stage"]),
           "steps": int(info["t"]), "stage_reached": info["stage_reached"].copy(),
           "unstable": bool(info["unstable"]), "terminated": bool(terminated), "attempts": stats,
           "disturbance_fired": bool(info["disturbance_fired"]),
           "operator": operator.name if operator is not None else "expert"}
    if record:
        out.update(obs=np.asarray(O, np.float32).reshape(-1, PROPRIO_DIM
                                                          if env.obs_mode == "pixels" else OBS_DIM),
                   actions=np.asarray(A, np.float32).reshape(-1, ACTION_DIM),
                   rewards=np.asarray(Rw, np.float32), stages=np.asarray(S, np.int8),
                   next_stages=np.asarray(S2, np.int8))
    return out


# --------------------------------------------------------------------------------------------------
# The demonstrator under the evaluation protocol
# --------------------------------------------------------------------------------------------------
ATTEMPT_STAGES = (("grasp case", "grasp_case"), ("lid", "grasp_lid"), ("grasp R", "grasp_pod_R"),
                  ("insert R", "insert_R"), ("grasp L", "grasp_pod_L"), ("insert L", "insert_L"))


def demo_table(seeds: int = 50, seed0: int = 1000, noises: dict | None = None, verbose: bool = True,
               task="standard", operators: dict | None = None) -> dict:
    """The scripted demonstrator under the evaluation protocol, one row per noise setting (`noises`)
    or per operator (`operators`, e.g. OPERATORS, each with the default noise): the fraction of
    episodes that reached stage k (retries allowed), the duration in steps, and the attempts per
    sub-task (grasps, lid grasps, insertions) of the episodes that reached it."""
    rows = {name: (noise, None) for name, noise in (noises or {}).items()}
    rows.update({name: (DemoNoise(), op) for name, op in (operators or {}).items()})
    rows = rows or {"default": (DemoNoise(), None), "off": (DemoNoise.off(), None)}
    env = AirPodsEnv(task=task)
    out = {}
    for name, (noise, op) in rows.items():
        reached, steps, att, t0 = [], [], [], time.time()
        for s in range(seeds):
            r = run_demo(env, seed0 + s, noise, record=False, operator=op)
            reached.append(r["stage_reached"])
            steps.append(r["steps"])
            att.append(r["attempts"])
            if verbose and (s + 1) % 10 == 0:
                print(f"[demo-table] {name}: {s + 1}/{seeds} seeds, {time.time() - t0:.0f}s",
                      file=sys.stderr, flush=True)
        reached = np.asarray(reached)
        tries = {label: float(np.mean([a[key] for a in att if a.get(key)] or [np.nan]))
                 for label, key in ATTEMPT_STAGES}
        out[name] = {"per_stage": reached.mean(0), "overall": float(reached[:, 7].mean()),
                     "avg": float(reached.mean()), "mean_steps": float(np.mean(steps)), "n": seeds,
                     "insert_attempts_per_pod": float(np.mean(
                         [a.get("insert_R", 0) + a.get("insert_L", 0) for a in att])) / 2,
                     "attempts": tries,
                     "hesitations": float(np.mean([a.get("hesitations", 0) for a in att])),
                     "misaligned": float(np.mean([a.get("misaligned", 0) for a in att]))}
    return out


def evaluate_policy(make_policy, n_seeds: int = 25, seed0: int = 5000,
                    disturbance: str | None = None, obs_mode: str = "state",
                    verbose: bool = False) -> dict:
    """Evaluate a policy with the paper's protocol (Sec. 4: retries allowed, per-stage success =
    stage reached). make_policy(env, seed) -> act, a callable act(obs) -> action (10,) or a chunk
    (k, 10) executed in full, or None to stop early. Returns {"per_stage" (8,), "overall", "avg",
    "mean_steps", "n", "disturbance_fired" (fraction), "success_given_fired"}."""
    env = AirPodsEnv(obs_mode=obs_mode, disturbance=disturbance)
    reached, steps, fired, succ = [], [], [], []
    for s in range(n_seeds):
        obs, info = env.reset(seed=seed0 + s)
        act = make_policy(env, seed0 + s)
        done = False
        while not done:
            a = act(obs)
            if a is None:
                break
            for ai in np.asarray(a, np.float32).reshape(-1, ACTION_DIM):
                obs, _, term, trunc, info = env.step(np.clip(ai, -1.0, 1.0))
                done = term or trunc
                if done:
                    break
        reached.append(info["stage_reached"])
        steps.append(info["t"])
        fired.append(info["disturbance_fired"])
        succ.append(info["success"])
        if verbose:
            print(f"[evaluate] seed {seed0 + s}: max stage {info['max_stage']}, success "
                  f"{info['success']}, disturbed {info['disturbance_fired']}", file=sys.stderr,
                  flush=True)
    env.close()
    reached, fired, succ = np.asarray(reached), np.asarray(fired), np.asarray(succ)
    return {"per_stage": reached.mean(0), "overall": float(reached[:, 7].mean()),
            "avg": float(reached.mean()), "mean_steps": float(np.mean(steps)), "n": n_seeds,
            "insert_attempts_per_pod": float("nan"), "disturbance_fired": float(fired.mean()),
            "success_given_fired": float(succ[fired].mean()) if fired.any() else float("nan")}


def scripted_policy(noise: DemoNoise | None = None):
    """make_policy for evaluate_policy that runs the scripted demonstrator (closed loop on sim
    state)."""
    noise = DemoNoise() if noise is None else noise

    def make(env, seed):
        gen = demo_script(env, noise, np.random.default_rng([seed, 12345]))
        return lambda obs: next(gen, None)

    return make


def disturbance_table(seeds: int = 50, seed0: int = 1000, noise: DemoNoise | None = None) -> str:
    """Recovery of the scripted demonstrator under each disturbance (paper Table
    tab:q2_disturbance)."""
    lines = ["| disturbance | fired | success (all stages) | success when fired | mean steps |",
             "|---|---|---|---|---|"]
    for dist in (None,) + DISTURBANCES:
        r = evaluate_policy(scripted_policy(noise), seeds, seed0, disturbance=dist)
        sgf = "-" if dist is None else f"{100 * r['success_given_fired']:.0f}%"
        lines.append(f"| {dist or 'none'} | {100 * r['disturbance_fired']:.0f}% | "
                     f"{100 * r['overall']:.0f}% | {sgf} | {r['mean_steps']:.0f} |")
        print(f"[disturbance-table] {dist}: done", file=sys.stderr, flush=True)
    return "\n".join(lines)


def clearance_sweep(seed: int = 0) -> str:
    """One insertion attempt of the R pod (noise off, no retries) with a systematic slot error: goes
    in or not."""
    env = AirPodsEnv()
    lines = ["| slot error | R pod inserted |", "|---|---|"]
    cases = [(f"x {v:.1f} mm", dict(insert_bias_xy=(v / 1000, 0.0)))
             for v in (0.0, 1.0, 1.3, 1.6, 2.0)]
    cases += [(f"y {v:.1f} mm", dict(insert_bias_xy=(0.0, v / 1000))) for v in (1.0, 1.3, 1.6, 2.0)]
    cases += [(f"yaw {v:.0f} deg", dict(insert_bias_yaw=float(np.deg2rad(v))))
              for v in (2, 4, 6, 8, 10, 14)]
    for name, kw in cases:
        r = run_demo(env, seed, DemoNoise.off(max_retries=0, **kw), record=False)
        lines.append(f"| {name} | {'yes' if r['stage_reached'][3] else 'no'} |")
    return "\n".join(lines)


def format_demo_table(tab: dict) -> str:
    """Two markdown tables: per-stage success, and the attempts per sub-task (among the episodes
    that tried)."""
    hdr = (["demonstrator"] + [n.replace("_", " ") for n in STAGE_NAMES]
           + ["overall", "avg", "steps"])
    lines = ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    for name, r in tab.items():
        cells = [f"{name} (n={r['n']})"] + [f"{100 * v:.0f}%" for v in r["per_stage"]]
        cells += [f"{100 * r['overall']:.0f}%", f"{100 * r['avg']:.1f}%", f"{r['mean_steps']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    if not all("attempts" in r for r in tab.values()):
        return "\n".join(lines)
    hdr = (["demonstrator"] + [f"{label} tries" for label, _ in ATTEMPT_STAGES]
           + ["hesitations", "misaligned"])
    lines += ["", "| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    for name, r in tab.items():
        cells = [name] + [f"{v:.2f}" for v in r["attempts"].values()]
        cells += [f"{r['hesitations']:.1f}", f"{r['misaligned']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
