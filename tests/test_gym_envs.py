"""Both envs are Gymnasium environments: check_env, the registered ids, render(), seeding, wrappers
on top.
Run: pytest -q tests/test_gym_envs.py"""
import os
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import airpods_env as E  # noqa: E402
import airpods_scripted as S  # noqa: E402
import toy_env  # noqa: E402

INF_BOUND_WARNINGS = [
    "A Box observation space maximum value is infinity. This is probably too high.",
    "A Box observation space minimum value is -infinity. This is probably too low."]


def _messages(caught):
    return sorted(str(w.message).replace("\x1b[33mWARN: ", "").replace("\x1b[0m", "")
                  for w in caught)


# ---------------------------------------------------------------- Gymnasium's own checker
@pytest.mark.parametrize("env_id,kwargs,expected_warnings", [
    ("flowdpg/Toy-v0", {}, []),
    ("flowdpg/AirPods-v0", {}, INF_BOUND_WARNINGS),
    ("flowdpg/AirPodsEasy-v0", {"obs_mode": "pixels", "image_size": 32, "render_size": (60, 80)},
     INF_BOUND_WARNINGS),
])
def test_check_env_passes(env_id, kwargs, expected_warnings):
    """check_env on the unwrapped env (it has a spec, so the render-mode and close checks run too).
    The only warnings allowed are the AirPods state Boxes' infinite bounds: positions and joint
    angles have no hard limit."""
    env = gymnasium.make(env_id, **kwargs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    env.close()
    assert _messages(caught) == expected_warnings


# ---------------------------------------------------------------- registration
def test_make_builds_the_right_env_and_task():
    toy = gymnasium.make("flowdpg/Toy-v0")
    assert (type(toy.unwrapped) is toy_env.ToyEnv
            and toy.unwrapped.max_steps == toy_env.MAX_STEPS == 80)
    std, easy = gymnasium.make("flowdpg/AirPods-v0"), gymnasium.make("flowdpg/AirPodsEasy-v0")
    assert type(std.unwrapped) is E.AirPodsEnv and type(easy.unwrapped) is E.AirPodsEnv
    assert std.unwrapped.task == E.TASKS["standard"] and std.unwrapped.task.clearance == 0.0015
    assert easy.unwrapped.task == E.TASKS["easy"] and easy.unwrapped.task.clearance == 0.005
    assert easy.unwrapped.task.grasp_radius_scale == 2.0
    for env in (toy, std, easy):  # the envs truncate themselves: no second TimeLimit
        assert env.spec.max_episode_steps is None
        assert "TimeLimit" not in str(env)
    # the same seeded scene as a directly built env (the wrappers change nothing)
    np.testing.assert_array_equal(easy.reset(seed=3)[0], E.AirPodsEnv(task="easy").reset(seed=3)[0])
    np.testing.assert_array_equal(toy.reset(seed=3)[0], toy_env.ToyEnv().reset(seed=3)[0])
    # constructor arguments pass through make()
    px = gymnasium.make("flowdpg/AirPods-v0", obs_mode="pixels", image_size=32)
    space = px.observation_space
    assert isinstance(space, gymnasium.spaces.Dict)
    assert set(space.spaces) == {"state", "front", "wrist_left", "wrist_right"}
    assert space["front"].shape == (32, 32, 3) and space["front"].dtype == np.uint8
    assert space["state"].shape == (E.PROPRIO_DIM,) and space["state"].dtype == np.float32
    obs, _ = px.reset(seed=0)
    assert obs in space
    for env in (toy, std, easy, px):
        env.close()


@pytest.mark.slow
def test_registration_is_idempotent():
    """Importing twice and reloading the modules neither warns nor raises, and make() still
    works."""
    code = """if True:
        import importlib, warnings
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            import gymnasium, toy_env, airpods_env
            import toy_env, airpods_env
            importlib.reload(toy_env)
            importlib.reload(airpods_env)
            importlib.reload(airpods_env)
            env = gymnasium.make("flowdpg/AirPodsEasy-v0")
            assert type(env.unwrapped) is airpods_env.AirPodsEnv, type(env.unwrapped)
            assert type(gymnasium.make("flowdpg/Toy-v0").unwrapped) is toy_env.ToyEnv
        print(sorted(k for k in gymnasium.registry if k.startswith("flowdpg/")), len(caught))
        for w in caught:
            print(w.category.__name__, w.message)
    """
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=120, env={**os.environ, "MUJOCO_GL": "egl"})
    assert out.returncode == 0, out.stderr
    assert (out.stdout.strip()
            == "['flowdpg/AirPods-v0', 'flowdpg/AirPodsEasy-v0', 'flowdpg/Toy-v0'] 0")


# ---------------------------------------------------------------- seeding
def test_toy_seeding_is_the_default_rng_stream():
    """reset(seed) draws from Gymnasium's np_random, which is np.random.default_rng(seed)'s stream:
    the start x and the key are its first three draws."""
    obs, _ = gymnasium.make("flowdpg/Toy-v0").reset(seed=5)
    rng = np.random.default_rng(5)
    x0 = rng.uniform(-0.3, 0.3)
    key = (rng.uniform(-0.25, 0.25), rng.uniform(-0.55, -0.45))
    np.testing.assert_array_equal(obs, np.array([x0, -0.85, *key, 0.0], np.float32))
    # an unseeded reset continues the seeded stream (reproducible), it does not restart it
    env = toy_env.ToyEnv()
    o1, o2 = env.reset(seed=5)[0], env.reset()[0]
    env.reset(seed=5)
    np.testing.assert_array_equal(env.reset()[0], o2)
    assert np.abs(o2[:4] - o1[:4]).max() > 1e-3


def test_toy_episode_stays_in_the_spaces():
    env = toy_env.ToyEnv()
    obs, _ = env.reset(seed=1)
    env.action_space.seed(0)
    n, done = 0, False
    while not done:
        assert obs in env.observation_space and obs.dtype == np.float32
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        assert type(r) is float and type(term) is bool and type(trunc) is bool
        done, n = term or trunc, n + 1
    assert obs in env.observation_space and n == toy_env.MAX_STEPS and trunc and not term


# ---------------------------------------------------------------- render()
def _pixel_centroid(frame, colour):
    """(x, y) world position of the pixels of one colour (row 0 = top wall, 100 px per unit)."""
    rows, cols = np.nonzero(np.all(frame == np.array(colour, np.uint8), axis=-1))
    scale = 2 * toy_env.ARENA / toy_env.RENDER_SIZE
    return np.array([(cols.mean() + 0.5) * scale - 1.0,
                     1.0 - (rows.mean() + 0.5) * scale]), len(rows)


def test_toy_render_draws_the_scene_and_follows_the_agent():
    env = gymnasium.make("flowdpg/Toy-v0", render_mode="rgb_array")
    assert (env.render_mode == env.unwrapped.render_mode == "rgb_array"
            and toy_env.ToyEnv().render_mode is None)
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.render()
    env.reset(seed=1)
    f0 = env.render()
    assert f0.shape == (200, 200, 3) and f0.dtype == np.uint8
    C = toy_env.RENDER_COLOURS
    colours = {tuple(c) for c in f0.reshape(-1, 3)}
    # all five, nothing else
    assert colours == {C["background"], C["goal"], C["block"], C["key"], C["agent"]}
    u = env.unwrapped
    p_agent, n_agent = _pixel_centroid(f0, C["agent"])
    p_key, _ = _pixel_centroid(f0, C["key"])
    np.testing.assert_allclose(p_agent, u.agent, atol=0.005)  # within half a pixel
    np.testing.assert_allclose(p_key, u.key_home, atol=0.005)
    assert 20 <= n_agent <= 36                                # disc of radius 3 px
    _, n_block = _pixel_centroid(f0, C["block"])
    assert n_block == 80 * 30                                 # 0.8 x 0.3 units at 100 px/unit
    env.step(np.array([0.0, 1.0]))                            # one free step up: 5 px
    f1 = env.render()
    assert not np.array_equal(f0, f1)
    p1, _ = _pixel_centroid(f1, C["agent"])
    np.testing.assert_allclose(p1 - p_agent, [0.0, toy_env.STEP], atol=0.005)
    # the same frame without a render mode (render() always returns the rgb_array frame)
    plain = toy_env.ToyEnv()
    plain.reset(seed=1)
    np.testing.assert_array_equal(plain.render(), f0)
    with pytest.raises(ValueError, match="render_mode"):
        toy_env.ToyEnv(render_mode="human")


def test_airpods_render_mode_rgb_array_and_none_give_the_front_frame():
    env = gymnasium.make("flowdpg/AirPods-v0", render_mode="rgb_array", render_size=(120, 160))
    assert env.unwrapped.render_mode == "rgb_array"
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8 and frame.std() > 5.0
    legacy = E.AirPodsEnv(render_size=(120, 160))  # no render_mode: existing callers' render()
    legacy.reset(seed=0)
    assert legacy.render_mode is None
    assert np.abs(legacy.render().astype(int) - frame).mean() < 0.5
    assert np.abs(legacy.render("top").astype(int) - frame).mean() > 5.0   # another camera differs
    with pytest.raises(ValueError, match="render_mode"):
        E.AirPodsEnv(render_mode="human")
    env.close()
    legacy.close()


# ---------------------------------------------------------------- Gymnasium wrappers on top
def test_wrappers_time_limit_and_episode_statistics():
    env = gymnasium.wrappers.RecordEpisodeStatistics(
        gymnasium.make("flowdpg/Toy-v0", max_episode_steps=10))
    env.reset(seed=0)
    total, steps = 0.0, 0
    while True:
        _, r, term, trunc, info = env.step(np.array([0.0, 1.0]))
        total, steps = total + r, steps + 1
        if term or trunc:
            break
    assert steps == 10 and trunc and not term  # TimeLimit's 10, before the env's own 80
    assert info["episode"]["l"] == 10 and info["episode"]["r"] == pytest.approx(total)
    # the AirPods scripted demonstration through the wrapped env:
    # return = final stage = 8 (reward = stage change)
    env = gymnasium.wrappers.RecordEpisodeStatistics(gymnasium.make("flowdpg/AirPods-v0"))
    obs, _ = env.reset(seed=0)
    script = S.demo_script(env.unwrapped, S.DemoNoise.off(), np.random.default_rng(0))
    steps = 0
    for a in script:
        obs, r, term, trunc, info = env.step(a)
        steps += 1
        assert obs in env.observation_space and type(r) is float
        if term or trunc:
            break
    assert term and info["success"] and info["stage"] == 8
    assert info["episode"]["r"] == 8.0 and info["episode"]["l"] == steps
    env.close()
