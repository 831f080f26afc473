"""Tests for airpods_env.py (dual-arm AirPods assembly, paper Sec. 4).
Run: pytest -q tests/test_airpods_env.py"""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import airpods_env as E  # noqa: E402
import airpods_scripted as S  # noqa: E402


def _run_until(env, pred, noise=None, seed=0, max_steps=400):
    """Roll the noise-off demonstrator from reset(seed) until pred(info) holds; returns the last
    info."""
    obs, info = env.reset(seed=seed)
    script = S.demo_script(env, noise or S.DemoNoise.off(), np.random.default_rng(seed))
    for _, a in zip(range(max_steps), script):
        obs, r, term, trunc, info = env.step(a)
        if pred(info):
            return info
        if term or trunc:
            break
    raise AssertionError(f"condition not reached; last stage {info['stage']}")


# ---------------------------------------------------------------- API, spaces, determinism
def test_spaces_and_obs_layout(env):
    obs, info = env.reset(seed=3)
    assert obs.shape == env.observation_space.shape == (E.OBS_DIM,) and obs.dtype == np.float32
    assert env.action_space.shape == (10,)
    env.action_space.seed(0)
    a = env.action_space.sample()
    assert env.action_space.contains(a)
    assert (info["stage"] == 0 and info["stage_flags"].shape == (8,)
            and not info["stage_flags"].any())
    lo, hi = E.OBS_LAYOUT["case_pos"]
    np.testing.assert_allclose(obs[lo:hi], env.body_pose("case")[0], atol=1e-6)
    assert abs(obs[E.OBS_LAYOUT["lid_angle"][0]] - env.lid_angle()) < 1e-6
    # randomised within the documented ranges
    cp = obs[lo:hi]
    assert np.all(np.abs(cp[:2] - np.array(E.CASE_INIT)) <= E.CASE_RAND_XY + 1e-3)


def test_seeded_determinism():
    e1, e2 = E.AirPodsEnv(), E.AirPodsEnv()
    traj = []
    for e in (e1, e2):
        obs, _ = e.reset(seed=7)
        rng = np.random.default_rng(1)
        seq = [obs]
        for _ in range(25):
            obs, *_ = e.step(rng.uniform(-1, 1, 10))
            seq.append(obs)
        traj.append(np.stack(seq))
    np.testing.assert_array_equal(traj[0], traj[1])
    o_other, _ = e1.reset(seed=8)
    assert np.abs(o_other - traj[0][0]).max() > 1e-3  # a different seed gives a different scene
    # reset(seed) on a used env (after another episode with grasps) reproduces the same trajectory
    S.run_demo(e1, 3, S.DemoNoise(), record=False)
    o_again, _ = e1.reset(seed=7)
    rng = np.random.default_rng(1)
    seq = [o_again] + [e1.step(rng.uniform(-1, 1, 10))[0] for _ in range(25)]
    np.testing.assert_array_equal(np.stack(seq), traj[0])


# ------------------------------------------------------------- stage detector on hand-built states
def _seat(env, side):
    p, yaw = env.slot_world(side)
    env.set_object_pose(f"pod_{side}", p + np.array([0, 0, 0.0002]), yaw=yaw)


def test_stage_detector_hand_built_states():
    env = E.AirPodsEnv()
    env.reset(seed=0)
    got = []

    def check(expected):
        env.forward()
        si = env.stage_info()
        got.append(si.stage)
        assert si.stage == expected, (expected, si.predicates)
        np.testing.assert_array_equal(si.flags, np.arange(8) < expected)

    check(0)
    env.attach(0, "case")                  # 1 grasp case
    check(1)
    env.set_lid(1.6)                       # 2 open case
    check(2)
    env.attach(1, "pod_R")                 # 3 grasp R pod
    check(3)
    env.detach(1)
    _seat(env, "R")                        # 4 insert R pod
    check(4)
    env.attach(1, "pod_L")                 # 5 grasp L pod
    check(5)
    env.detach(1)
    _seat(env, "L")                        # 6 insert L pod
    check(6)
    env.set_lid(0.0)                       # 7 close case
    check(7)
    env.detach(0)                          # released but not on the pad: 7 needs the case held -> 0
    check(0)
    yaw = E.mat_yaw(env.body_pose("case")[1])
    env.set_object_pose("case", (*E.PLACE_POS, 0.0), yaw=yaw)  # 8 place case (pods move with it)
    env.forward()
    _seat(env, "R")
    _seat(env, "L")
    check(8)
    # negative cases: a pod 3 mm off its pocket axis is not seated;
    # L inserted without R is not progress
    p, yaw = env.slot_world("R")
    # 12 mm proud of the floor
    env.set_object_pose("pod_R", p + np.array([0.0, 0.0, 0.012]), yaw=yaw)
    check(0)
    env.reset(seed=0)
    env.attach(0, "case")
    env.set_lid(1.6)
    env.forward()
    _seat(env, "L")
    check(2)
    assert got == [0, 1, 2, 3, 4, 5, 6, 7, 0, 8, 0, 2]


# ---------------------------------------------------------------- physics: clearance and hinge
@pytest.mark.parametrize("bias_xy,bias_yaw_deg,expect", [
    ((0.0, 0.0), 0.0, True),        # aligned: goes in
    ((0.001, 0.0), 0.0, True),      # within the 1.5 mm clearance
    ((0.0025, 0.0), 0.0, False),    # beyond the clearance along the pod's thin axis
    ((0.0, 0.0025), 0.0, False),    # beyond the clearance along the long axis
    ((0.0, 0.0), 12.0, False),      # yaw beyond ~7 deg
])
def test_insertion_clearance(env, bias_xy, bias_yaw_deg, expect):
    noise = S.DemoNoise.off(insert_bias_xy=bias_xy, insert_bias_yaw=np.deg2rad(bias_yaw_deg),
                            max_retries=0)
    r = S.run_demo(env, 0, noise, record=False)
    assert r["stage_reached"][2], "R pod was not grasped"
    assert bool(r["stage_reached"][3]) is expect
    assert bool(E.pod_seated(env.data, env.ids, "R")) is expect


@pytest.mark.parametrize("task,expect", [("standard", False), ("easy", True)])
def test_task_difficulty_sets_the_clearance(task, expect):
    """A 3 mm slot error: beyond the standard task's 1.5 mm clearance, within the easy
    task's 5 mm."""
    e = E.AirPodsEnv(task=task)
    r = S.run_demo(e, 0, S.DemoNoise.off(insert_bias_xy=(0.003, 0.0), max_retries=0), record=False)
    assert r["stage_reached"][2], "R pod was not grasped"
    assert bool(r["stage_reached"][3]) is expect
    assert bool(E.pod_seated(e.data, e.ids, "R", e.task.clearance)) is expect


def test_task_difficulty_sets_grasp_radius_and_randomisation():
    std, easy = E.AirPodsEnv(), E.AirPodsEnv(task="easy")
    cases = {name: np.array([[*env.reset(seed=s)[0][26:28]] for s in range(40)]) for name, env in
             (("standard", std), ("easy", easy))}
    spread = {k: np.abs(v - np.array(E.CASE_INIT)).max() for k, v in cases.items()}
    assert 0.015 < spread["standard"] <= 0.02 + 1e-3 and spread["easy"] <= 0.01 + 1e-3
    for env in (std, easy):  # pinch 20 mm above the case grasp site, gripper shut
        env.reset(seed=0)
        site = env.site_pos("case_grasp")
        yaw = E.nearest_mod_pi(E.mat_yaw(env.body_pose("case")[1]), env._yaw_cmd[0])
        for _ in range(40):  # drive there with actions, gripper open
            a = np.zeros(10)
            a[:3] = np.clip((site + np.array([0, 0, 0.02]) - env._p_cmd[0]) / E.DPOS_SCALE,
                            -0.8, 0.8)
            a[3] = np.clip(E.wrap(yaw - env._yaw_cmd[0]) / E.DYAW_SCALE, -1, 1)
            a[4] = a[9] = -1.0
            env.step(a)
        d = np.linalg.norm(env.pinch_pose(0)[0] - site)
        assert 0.016 < d < 0.024, d
        env.step(np.r_[np.zeros(4), 1.0, np.zeros(4), -1.0])
        for _ in range(3):
            env.step(np.r_[np.zeros(4), 1.0, np.zeros(4), -1.0])
        assert (env.held(0) == "case") is (env is easy)      # capture radius 15 mm vs 30 mm
    with pytest.raises(ValueError, match="task must be one of"):
        E.AirPodsEnv(task="trivial")


def test_lid_hinge_limits_and_hold(env):
    env.reset(seed=0)
    # the left arm holds the case still (weld keeps the current relative pose)
    env.attach(0, "case")
    hold = np.zeros(10)
    hold[4] = 1.0  # keep the left gripper closed
    lid = env.ids.body["lid"]
    lo, hi = E.LID_RANGE
    Rc = env.body_pose("case")[1]
    for sign, bound in ((+1, hi), (-1, lo)):
        # 0.05 N m about the hinge (-x axis opens)
        env.data.xfrc_applied[lid, 3:] = -sign * 0.05 * Rc[:, 0]
        for _ in range(15):
            env.step(hold)
        ang = env.lid_angle()
        assert abs(ang - bound) < 0.03, (sign, ang)
    env.data.xfrc_applied[lid] = 0.0
    # friction holds the lid half-open against gravity
    env.set_lid(0.9)
    env.forward()
    for _ in range(20):
        env.step(hold)
    assert abs(env.lid_angle() - 0.9) < 0.02


# ---------------------------------------------------------------- disturbances
def test_disturbance_regrasp():
    env = E.AirPodsEnv(disturbance="regrasp")
    info = _run_until(env, lambda i: i["disturbance_fired"])
    assert env.held(1) is None and info["stage"] == 2
    p = env.body_pose("pod_R")[0]
    spot = np.array([E.TRAY_POS[0], E.TRAY_POS[1] + E.POD_TRAY_DY["R"]])
    assert (np.all(np.abs(p[:2] - spot) <= E.POD_RAND_XY + 1e-3)
            and abs(p[2] - (E.TRAY_TOP + E.POD_HALF[2])) < 2e-3)


def test_disturbance_reopen():
    env = E.AirPodsEnv(disturbance="reopen")
    info = _run_until(env, lambda i: i["disturbance_fired"])
    assert info["stage_reached"][1]  # the lid had been opened ...
    assert env.lid_angle() < E.LID_CLOSED_THRESH and info["stage"] == 1  # ... and is now closed


def test_disturbance_reinsert():
    env = E.AirPodsEnv(disturbance="reinsert")
    info = _run_until(env, lambda i: i["disturbance_fired"])
    assert info["stage_reached"][3] and info["stage"] < 4
    assert not E.pod_seated(env.data, env.ids, "R")
    assert env.body_pose("pod_R")[0][2] < E.POD_HALF[2] + 2e-3  # standing on the table


def test_disturbance_adapt_grasp():
    env = E.AirPodsEnv(disturbance="adapt_grasp")
    before = {}

    def pred(i):
        if not i["disturbance_fired"]:
            before["R"], before["L"] = env.body_pose("pod_R")[0], env.body_pose("pod_L")[0]
        return i["disturbance_fired"]

    info = _run_until(env, pred)
    assert info["stage"] == 2 and env.held(1) is None
    after_R = env.body_pose("pod_R")[0]
    assert np.linalg.norm(after_R[:2] - before["R"][:2]) > 0.03  # pods swapped spots in the tray
    assert np.sign(after_R[1] - E.TRAY_POS[1]) == np.sign(E.POD_TRAY_DY["L"])


def test_bad_disturbance_name():
    with pytest.raises(ValueError, match="disturbance"):
        E.AirPodsEnv(disturbance="shake")


# ---------------------------------------------------------------- bad input, instability
def test_bad_actions(env):
    env.reset(seed=0)
    for bad in (np.full(10, np.nan), np.r_[np.zeros(9), np.inf]):
        with pytest.raises(ValueError, match="NaN or inf"):
            env.step(bad)
    for bad in (np.zeros(9), np.zeros((2, 5)), np.zeros(11)):
        with pytest.raises(ValueError, match="shape"):
            env.step(bad)
    with pytest.raises(ValueError):
        env.step(["a"] * 10)
    # out-of-range entries are clipped, and flagged
    e2 = E.AirPodsEnv()
    env.reset(seed=1)
    e2.reset(seed=1)
    big = np.zeros(10)
    big[0], big[7] = 5.0, -3.0
    o1, _, _, _, i1 = env.step(big)
    o2, _, _, _, i2 = e2.step(np.clip(big, -1, 1))
    assert i1["action_clipped"] and not i2["action_clipped"]
    np.testing.assert_array_equal(o1, o2)


def test_instability_is_detected(env):
    env.reset(seed=0)
    env.data.qvel[env.ids.free_dadr["pod_R"]:env.ids.free_dadr["pod_R"] + 3] = 1e9
    obs, r, term, trunc, info = env.step(np.zeros(10))
    assert info["unstable"] and term and not info["success"]
    with pytest.raises(RuntimeError, match="unstable"):
        env.step(np.zeros(10))
    env.reset(seed=0)
    obs, r, term, trunc, info = env.step(np.zeros(10))
    assert not info["unstable"] and not term


def test_time_limit_truncates():
    env = E.AirPodsEnv(max_steps=3)
    env.reset(seed=0)
    out = [env.step(np.zeros(10)) for _ in range(3)]
    assert [o[3] for o in out] == [False, False, True] and not any(o[2] for o in out)


# ---------------------------------------------------------------- relative observations
def _relative_features_from_mujoco(env, f):
    """The pod, case and yaw features of relative_features, recomputed from MuJoCo's own bodies,
    sites and geoms (not from the observation or the module's constants, except the pod's half
    height): per pod its offset from its seat in the case frame,
    R_case^T (p_pod - p_slot site) - (0, 0, pod half height), and sin/cos of twice its yaw relative
    to the case; the case minus the place pad's centre (z 0); per arm sin/cos of twice the pinch
    site's yaw relative to each pod.  Returns the largest errors against f, one per group."""
    import mujoco
    m, d = env.model, env.data
    body = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
    site = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)
    yaw = lambda xmat: np.arctan2(xmat.reshape(3, 3)[1, 0], xmat.reshape(3, 3)[0, 0])
    sincos2 = lambda a: np.array([np.sin(2 * a), np.cos(2 * a)])
    case = body("case")
    Rc, yc = d.xmat[case].reshape(3, 3), yaw(d.xmat[case])
    err = np.zeros(4)
    for j, k in enumerate(("R", "L")):
        pod = body(f"pod_{k}")
        seat = (Rc.T @ (d.xpos[pod] - d.site_xpos[site(f"slot_{k}")])
                - np.array([0.0, 0.0, E.POD_HALF[2]]))
        err[0] = max(err[0], np.abs(f[24 + 5 * j:27 + 5 * j] - seat).max())
        err[1] = max(err[1],
                     np.abs(f[27 + 5 * j:29 + 5 * j] - sincos2(yaw(d.xmat[pod]) - yc)).max())
    pad = d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "place_pad")]
    err[2] = np.abs(f[34:37] - (d.xpos[case] - np.array([pad[0], pad[1], 0.0]))).max()
    for i, arm in enumerate(E.ARMS):
        hy = yaw(d.site_xmat[site(f"{arm}_pinch")])
        for j, k in enumerate(("R", "L")):
            want = sincos2(hy - yaw(d.xmat[body(f"pod_{k}")]))
            err[3] = max(err[3], np.abs(f[39 + 6 * i + 2 * j:41 + 6 * i + 2 * j] - want).max())
    return err


def test_relative_observations_match_the_sites():
    """obs_mode "relative": the 48 state numbers, then relative_features of them, which agree with
    MuJoCo's own sites along a demonstration (the lid tab within 0.2 mm: the lid angle is read after
    the last substep's integration, the sites before it), and a seated pod sits at its seat; the
    pod-seat, pod-yaw, case-pad and hand-pod-yaw features agree with the same quantities recomputed
    from MuJoCo's bodies, sites and geoms."""
    env = E.AirPodsEnv(obs_mode="relative")
    obs, _ = env.reset(seed=1)
    assert (obs.shape == env.observation_space.shape == (E.OBS_DIM + E.REL_DIM,)
            and obs.dtype == np.float32)
    script = S.demo_script(env, S.DemoNoise.off(), np.random.default_rng(1))
    worst, worst_more = np.zeros(4), np.zeros(4)
    for k, a in zip(range(400), script):
        obs, _, term, trunc, info = env.step(a)
        f = obs[E.OBS_DIM:]
        np.testing.assert_array_equal(f, E.relative_features(obs[:E.OBS_DIM]))
        sites = [env.site_pos(n) for n in ("case_grasp", "lid_tab", "pod_R_grasp", "pod_L_grasp")]
        for i in range(2):
            p, hand_yaw = env.pinch_pose(i)
            for j, q in enumerate(sites):
                worst[j] = max(worst[j], np.abs(p - q - f[12 * i + 3 * j:12 * i + 3 * j + 3]).max())
            d = 2 * (hand_yaw - E.mat_yaw(env.body_pose("case")[1]))
            np.testing.assert_allclose(f[37 + 6 * i:39 + 6 * i], [np.sin(d), np.cos(d)], atol=1e-5)
        worst_more = np.maximum(worst_more, _relative_features_from_mujoco(env, f))
        if info["stage"] >= 4:  # the R pod is seated: its offset from the seat is small
            assert np.abs(f[24:27]).max() < E.CLEARANCE + 0.002 and f[28] > np.cos(np.deg2rad(20))
        if term or trunc:
            break
    assert info["stage"] >= 4
    assert worst[[0, 2, 3]].max() < 1e-5 and worst[1] < 2e-4, worst
    assert worst_more.max() < 1e-5, worst_more
    with pytest.raises(ValueError, match="expects state observations"):
        E.relative_features(np.zeros(E.OBS_DIM + 1))
    with pytest.raises(ValueError, match="obs_mode must be one of"):
        E.AirPodsEnv(obs_mode="rel")


# ---------------------------------------------------------------- pixels
def test_pixel_observations():
    env = E.AirPodsEnv(obs_mode="pixels", image_size=64)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"state", "front", "wrist_left", "wrist_right"}
    assert obs["state"].shape == (E.PROPRIO_DIM,)
    for k in ("front", "wrist_left", "wrist_right"):
        assert obs[k].shape == (64, 64, 3) and obs[k].dtype == np.uint8
        assert obs[k].std() > 5.0  # not a blank image
    assert np.abs(obs["front"].astype(int) - obs["wrist_right"].astype(int)).mean() > 5.0
    frame = env.render()
    assert frame.shape == (480, 640, 3)
    env.close()
