"""Tests for airpods_scripted.py (the scripted demonstrator, the evaluation protocol) and
airpods_demos.py (dataset format). Run: pytest -q tests/test_airpods_demos.py"""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import airpods_demos as D  # noqa: E402
import airpods_env as E  # noqa: E402
import airpods_scripted as S  # noqa: E402

pytestmark = pytest.mark.slow  # every test here runs the scripted demonstrator for whole episodes


# ---------------------------------------------------------------- scripted demonstrator
def test_demonstrator_noise_off_completes_all_stages(env):
    res = [S.run_demo(env, 2000 + s, S.DemoNoise.off(), record=True) for s in range(10)]
    ok = [r["success"] for r in res]
    assert sum(ok) >= 9, [r["max_stage"] for r in res]
    r = res[0]
    assert r["actions"].shape == (r["steps"], 10) and np.abs(r["actions"]).max() <= 1.0
    assert r["stages"][0] == 0 and r["next_stages"][-1] == 8
    assert np.all(np.diff(r["stages"].astype(int)) >= 0)  # noise off: stages never undone


def test_default_noise_makes_insertion_retries(env):
    attempts, oks = 0, 0
    for s in range(4):
        r = S.run_demo(env, 3000 + s, S.DemoNoise(), record=False)
        attempts += r["attempts"].get("insert_R", 0) + r["attempts"].get("insert_L", 0)
        oks += r["attempts"].get("insert_R_ok", 0) + r["attempts"].get("insert_L_ok", 0)
    assert attempts > oks, (attempts, oks)  # some insertion attempts fail and are retried


# ---------------------------------------------------------------- dataset format
def test_dataset_roundtrip_and_validation(tmp_path):
    path = str(tmp_path / "demos.npz")
    meta = D.generate_dataset(path, episodes=2, seed0=5, noise=S.DemoNoise.off(), verbose=False)
    data = D.load_dataset(path)
    N = meta["n_steps"]
    assert data["obs"].shape == (N, E.OBS_DIM) and data["actions"].shape == (N, 10)
    assert data["episode_starts"].sum() == 2 and list(data["episode_seeds"]) == [5, 6]
    assert (data["meta"]["clearance_m"] == E.CLEARANCE
            and os.path.exists(str(tmp_path / "demos.json")))
    assert data["episode_success"].all() and data["terminals"].sum() == 2
    # replaying the stored actions from the stored seed reproduces the stored observations
    L0 = int(data["episode_lengths"][0])
    np.testing.assert_allclose(D.replay_episode(data, 0), data["obs"][:L0], atol=1e-5)
    # corrupt file
    bad = tmp_path / "corrupt.npz"
    bad.write_bytes(open(path, "rb").read()[:200])
    with pytest.raises(ValueError, match="corrupt.npz"):
        D.load_dataset(str(bad))
    # mismatched obs dim
    arrays = {k: v for k, v in np.load(path).items()}
    arrays["obs"] = arrays["obs"][:, :47]
    np.savez(tmp_path / "mismatch.npz", **arrays)
    with pytest.raises(ValueError, match="obs has shape"):
        D.load_dataset(str(tmp_path / "mismatch.npz"))
    # inconsistent episode bookkeeping
    arrays = {k: v for k, v in np.load(path).items()}
    arrays["episode_lengths"] = arrays["episode_lengths"] + np.array([1, -1], np.int32)
    np.savez(tmp_path / "lengths.npz", **arrays)
    with pytest.raises(ValueError, match="episode_ids"):
        D.load_dataset(str(tmp_path / "lengths.npz"))
    with pytest.raises(ValueError, match="no such"):
        D.load_dataset(str(tmp_path / "missing.npz"))


def test_interrupted_generation_keeps_the_previous_file(tmp_path, monkeypatch):
    """generate_dataset writes to a temporary file and renames it: a write that dies half-way leaves
    the previous dataset readable and no temporary file behind."""
    path = str(tmp_path / "demos.npz")
    D.generate_dataset(path, episodes=1, seed0=5, noise=S.DemoNoise.off(), verbose=False)
    before = D.load_dataset(path)["obs"]

    def dies_mid_write(f, **arrays):
        (open(f, "wb") if isinstance(f, str) else f).write(b"PK\x03\x04 half a zip")
        raise RuntimeError("killed mid-write")
    monkeypatch.setattr(D.np, "savez_compressed", dies_mid_write)
    with pytest.raises(RuntimeError, match="mid-write"):
        D.generate_dataset(path, episodes=1, seed0=6, noise=S.DemoNoise.off(), verbose=False)
    np.testing.assert_array_equal(D.load_dataset(path)["obs"], before)
    assert sorted(os.listdir(tmp_path)) == ["demos.json", "demos.npz"]


def test_easy_dataset_replays_on_its_own_task(tmp_path):
    path = str(tmp_path / "easy.npz")
    D.generate_dataset(path, episodes=1, seed0=3, noise=S.DemoNoise.off(), verbose=False,
                       task="easy")
    data = D.load_dataset(path)
    assert D.dataset_task(data) == E.TASKS["easy"]
    np.testing.assert_allclose(D.replay_episode(data, 0), data["obs"], atol=1e-5)


def test_demo_noise_scales_the_demonstrator_and_is_checked_on_load(tmp_path):
    import data
    k, d = 3.0, S.DemoNoise()
    n3 = S.DemoNoise.scaled(k)
    assert (n3.action_std, n3.grasp_xy_std, n3.insert_xy_std, n3.insert_yaw_std) == \
        (k * d.action_std, k * d.grasp_xy_std, k * d.insert_xy_std, k * d.insert_yaw_std)
    assert n3.max_retries == d.max_retries and S.DemoNoise.scaled(1.0) == d
    eps = data.airpods_demo_episodes(1, 0, str(tmp_path), "easy", noise=k)  # generated, then loaded
    assert os.path.exists(tmp_path / "airpods_demos_easy_n1_noise3.npz") and len(eps) == 1
    meta = D.load_dataset(str(tmp_path / "airpods_demos_easy_n1_noise3.npz"))["meta"]
    assert meta["noise"]["insert_xy_std"] == pytest.approx(k * d.insert_xy_std)
    os.rename(tmp_path / "airpods_demos_easy_n1_noise3.npz", tmp_path / "airpods_demos_easy_n1.npz")
    # a file under the wrong name
    with pytest.raises(ValueError, match="another demonstrator noise"):
        data.airpods_demo_episodes(1, 0, str(tmp_path), "easy")


def test_disturbed_demonstrations_recover_replay_and_are_checked_on_load(tmp_path):
    """--demo-disturbed: the extra episodes each run under one family in turn, the disturbance fires
    and the demonstrator recovers (the stage goes back, then on to the end); a replay reproduces the
    disturbed episode (without its family, it would not); a file of another count is refused."""
    import data
    eps = data.airpods_demo_episodes(1, 0, str(tmp_path), "easy", disturbed=2)
    path = str(tmp_path / "airpods_demos_easy_n1_dist2.npz")
    d = D.load_dataset(path)
    assert d["meta"]["episode_disturbances"] == [None, "regrasp", "reopen"] and len(eps) == 3
    assert d["meta"]["n_disturbance_fired"] == 2 and d["episode_success"].all()
    assert list(d["episode_seeds"]) == [0, 1, 2]
    for e in (1, 2):  # stage undone by the disturbance, then redone
        assert np.any(np.diff(eps[e]["stage"]) < 0) and eps[e]["stage"][-1] == 8
    start, L = int(d["episode_lengths"][0]), int(d["episode_lengths"][2])
    stored = d["obs"][start + int(d["episode_lengths"][1]):][:L]
    np.testing.assert_allclose(D.replay_episode(d, 2), stored, atol=1e-5)
    d_clean = dict(d, meta=dict(d["meta"], episode_disturbances=[None] * 3))
    assert not np.allclose(D.replay_episode(d_clean, 2), stored, atol=1e-3)
    os.rename(path, tmp_path / "airpods_demos_easy_n1_dist1.npz")
    with pytest.raises(ValueError, match="2 of them disturbed, not 1 \\+ 1"):
        data.airpods_demo_episodes(1, 0, str(tmp_path), "easy", disturbed=1)
    arrays = {k: v for k, v in np.load(tmp_path / "airpods_demos_easy_n1_dist1.npz").items()}
    arrays["meta_json"] = np.array(str(arrays["meta_json"]).replace('"reopen"', '"tipover"'))
    np.savez(tmp_path / "badfam.npz", **arrays)
    with pytest.raises(ValueError, match="episode_disturbances"):
        D.load_dataset(str(tmp_path / "badfam.npz"))


def test_evaluate_policy_protocol():
    r = S.evaluate_policy(S.scripted_policy(S.DemoNoise.off()), n_seeds=2, seed0=11,
                          disturbance="reopen")
    assert r["n"] == 2 and r["overall"] == 1.0 and r["disturbance_fired"] == 1.0
    np.testing.assert_array_equal(r["per_stage"], np.ones(8))
    # a policy that does nothing reaches no stage
    r0 = S.evaluate_policy(lambda env, seed: (lambda obs: np.zeros((50, 10))), n_seeds=1, seed0=0)
    assert r0["overall"] == 0.0 and r0["per_stage"].sum() == 0.0 and r0["mean_steps"] == E.MAX_STEPS


# ---------------------------------------------------------------- operators of mixed proficiency
def test_draw_operator_follows_the_mix_and_rejects_a_bad_one():
    assert {S.draw_operator(s, (0, 0, 1)).name for s in range(20)} == {"worse"}
    names = [S.draw_operator(s).name for s in range(300)]
    assert names == [S.draw_operator(s).name for s in range(300)]  # a function of the seed
    assert all(abs(names.count(n) / 300 - 1 / 3) < 0.1 for n in S.OPERATORS)
    for bad in ((1, 1), (1, -1, 1), (0, 0, 0)):
        with pytest.raises(ValueError, match="operator mix"):
            S.draw_operator(0, bad)


def test_operators_differ_in_pace_hesitation_and_precision():
    """On the same seeds the worse operator takes longer, hesitates and misaligns more than the
    better one; the expert (operator None) is the noise-only demonstrator, action for action."""
    env = E.AirPodsEnv(task="easy")
    runs = {n: [S.run_demo(env, 4000 + s, operator=op) for s in range(3)]
            for n, op in S.OPERATORS.items()}
    steps = {n: np.mean([r["steps"] for r in rs]) for n, rs in runs.items()}
    assert steps["better"] < steps["okay"] < steps["worse"], steps
    hes = {n: sum(r["attempts"].get("hesitations", 0) for r in rs) for n, rs in runs.items()}
    assert hes["worse"] > hes["better"], hes
    assert all(r["operator"] == n for n, rs in runs.items() for r in rs)
    expert = S.run_demo(env, 4000, S.DemoNoise(), operator=None)
    again = S.run_demo(env, 4000, S.DemoNoise())
    assert expert["operator"] == "expert" and np.array_equal(expert["actions"], again["actions"])
    assert "hesitations" not in expert["attempts"] and "misaligned" not in expert["attempts"]


def test_misaligned_insertions_are_backed_off_and_retried():
    """An operator that always misaligns (by more than the clearance) fails its first insertion
    attempts and retries them: more insertion attempts than successful ones."""
    env = E.AirPodsEnv(task="easy")
    op = S.Operator("always", misalign_p=1.0, misalign_m=0.012)
    r = S.run_demo(env, 4100, operator=op)
    tries = r["attempts"].get("insert_R", 0)
    assert r["attempts"]["misaligned"] == tries + r["attempts"].get("insert_L", 0) and tries > 1
    assert r["attempts"].get("insert_R_ok", 0) == 0 and not r["success"]


def test_mixed_dataset_names_its_operators_and_is_checked_on_load(tmp_path):
    import data
    eps = data.airpods_demo_episodes(3, 0, str(tmp_path), "easy", demonstrators="mixed",
                                     mix=(1, 0, 1))
    path = tmp_path / "airpods_demos_easy_n3_mixed_1-0-1.npz"
    meta = D.load_dataset(str(path))["meta"]
    assert meta["demonstrators"] == "mixed" and meta["operator_mix"] == [1, 0, 1]
    assert [e["operator"] for e in eps] == meta["episode_operators"] == [
        S.draw_operator(s, (1, 0, 1)).name for s in range(3)]
    assert set(meta["episode_operators"]) <= {"better", "worse"}
    os.rename(path, tmp_path / "airpods_demos_easy_n3.npz")  # a file under the wrong name
    with pytest.raises(ValueError, match="other demonstrators"):
        data.airpods_demo_episodes(3, 0, str(tmp_path), "easy")


def test_sarm_disturbed_adds_recoveries_to_sarm_s_set_that_d_off_does_not_hold(tmp_path):
    """--sarm-disturbed N: N more disturbed, recovered episodes for SARM alone; they follow D_off's
    episodes (its --demo-disturbed ones too) in the dataset, so none of them is in D_off."""
    from types import SimpleNamespace

    import data
    cfg = SimpleNamespace(env="airpods", task="easy", obs="state", max_steps=0, n_demos=1, seed=0,
                          data_dir=str(tmp_path), demo_noise=1.0, demo_disturbed=1,
                          sarm_disturbed=2, demonstrators="expert", operator_mix="1,1,1")
    d_off, extra = data.offline_demos(cfg), data.sarm_extra_demos(cfg)
    assert len(d_off) == 2 and len(extra) == 2
    d = D.load_dataset(str(tmp_path / "airpods_demos_easy_n1_dist3.npz"))
    assert d["meta"]["episode_disturbances"] == [None, "regrasp", "reopen", "reinsert"]
    same = lambda a, b: a["obs"].shape == b["obs"].shape and np.allclose(a["obs"], b["obs"])
    full = data.offline_demos(SimpleNamespace(**{**vars(cfg), "demo_disturbed": 3}))
    assert same(full[1], d_off[1]) and same(full[2], extra[0]) and same(full[3], extra[1])
    assert not any(same(e, x) for e in d_off for x in extra)
    for e in extra:                              # each undoes a stage and then finishes the task
        assert np.any(np.diff(e["stage"]) < 0) and e["stage"][-1] == 8
    assert data.sarm_extra_demos(SimpleNamespace(**{**vars(cfg), "sarm_disturbed": 0})) == []
