"""Throughput of airpods_env.AirPodsEnv: env steps/s (controller + Python + physics) next to raw
mj_step/s on the same scene, the same states and the same number of substeps.

    OMP_NUM_THREADS=1 python -m tools.bench_airpods_env [--repeats 5] [--seed 0] [--pixels]

Method: one noise-off scripted demonstration (seed) is rolled out once to record its actions and,
just before every physics call, the full simulation state (mj_getState, mjSTATE_INTEGRATION: qpos,
qvel, act, ctrl, eq_active, applied forces, warm start). Then, per repeat:
  env:  reset(seed) and replay the recorded actions through env.step (IK, grasp logic, stage
        detector, observation, SUBSTEPS mj_step calls);
  raw:  for each recorded state, mj_setState (not timed) then mujoco.mj_step(m, d, nstep=SUBSTEPS)
        (timed).
Reported: medians over repeats; overhead = env time per step / raw physics time per step - 1.
"""
import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported

import mujoco
import numpy as np

import airpods_env as E
import airpods_scripted as S


def record(env: E.AirPodsEnv, seed: int):
    """Actions of one noise-off demo, and the sim state right before each env step's physics
    call."""
    r = S.run_demo(env, seed, S.DemoNoise.off(), record=True)
    actions = r["actions"]
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    size = mujoco.mj_stateSize(env.model, spec)
    states = []
    orig = mujoco.mj_step

    def rec(m, d, nstep=1):
        s = np.empty(size)
        mujoco.mj_getState(m, d, s, spec)
        states.append(s)
        orig(m, d, nstep=nstep)

    mujoco.mj_step = rec
    try:
        env.reset(seed=seed)
        states.clear()  # drop reset()'s settling call
        for a in actions:
            env.step(a)
    finally:
        mujoco.mj_step = orig
    return actions, states, spec, r


def time_env(env, seed, actions):
    env.reset(seed=seed)
    env.physics_time = 0.0
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return time.perf_counter() - t0, env.physics_time


def time_raw(env, states, spec):
    m, d = env.model, env.data
    tot = 0.0
    for s in states:
        mujoco.mj_setState(m, d, s, spec)
        t0 = time.perf_counter()
        mujoco.mj_step(m, d, nstep=E.SUBSTEPS)
        tot += time.perf_counter() - t0
    return tot


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pixels", action="store_true",
                   help="also time obs_mode='pixels' (3 cameras, 96x96)")
    args = p.parse_args()
    env = E.AirPodsEnv()
    actions, states, spec, r = record(env, args.seed)
    T = len(actions)
    assert len(states) == T, (len(states), T)
    env_t, phys_in_env, raw_t = [], [], []
    for _ in range(args.repeats):
        te, tp = time_env(env, args.seed, actions)
        env_t.append(te)
        phys_in_env.append(tp)
        raw_t.append(time_raw(env, states, spec))
    te, tp, tr = (float(np.median(x)) for x in (env_t, phys_in_env, raw_t))
    print(f"scene: nq={env.model.nq} nv={env.model.nv} ngeom={env.model.ngeom}; "
          f"dt={E.PHYSICS_DT}s, {E.SUBSTEPS} substeps per env step ({E.CONTROL_HZ} Hz); "
          f"episode: {T} steps, success={r['success']}")
    print(f"medians over {args.repeats} repeats "
          f"(OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}):")
    print(f"  env.step            : {T / te:8.1f} env steps/s   ({1e3 * te / T:.3f} ms/step)")
    print(f"  raw mj_step (nstep={E.SUBSTEPS}): {T / tr:8.1f} steps/s       "
          f"({1e3 * tr / T:.3f} ms/step) = {T * E.SUBSTEPS / tr:.0f} mj_step/s")
    print(f"  physics inside env.step: {1e3 * tp / T:.3f} ms/step")
    print(f"  overhead (controller + Python) vs raw physics: {100 * (te / tr - 1):.1f}%  "
          f"(vs physics measured inside env.step: {100 * (te / tp - 1):.1f}%)")
    print(f"  real-time factor (simulated seconds / wall seconds): {T / E.CONTROL_HZ / te:.1f}x")
    if args.pixels:
        penv = E.AirPodsEnv(obs_mode="pixels", image_size=96)
        ts = []
        for _ in range(max(1, args.repeats // 2)):
            penv.reset(seed=args.seed)
            t0 = time.perf_counter()
            for act in actions[:100]:
                penv.step(act)
            ts.append(time.perf_counter() - t0)
        print(f"  pixels mode (3 x 96x96 RGB, EGL): {100 / float(np.median(ts)):.1f} env steps/s")
        penv.close()


if __name__ == "__main__":
    main()
