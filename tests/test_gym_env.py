"""The Gymnasium environment ``exolift/Lift-v0`` (experiments/gym_env.py).

Episodes are kept short (a fraction of a second to ~1.5 s of the trial) so the file runs in
the default suite.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import exolift.experiments.envs.lift as ge
from exolift.errors import DivergenceError, ExoliftError


def _make(**kw) -> ge.LiftEnv:
    return gym.make(ge.ENV_ID, **kw).unwrapped


def _rollout(env, seed: int, n: int, action_seed: int = 0):
    obs0, info0 = env.reset(seed=seed)
    space = env.action_space
    space.seed(action_seed)
    obs, rews, infos = [obs0], [], [info0]
    for _ in range(n):
        o, r, term, trunc, info = env.step(space.sample())
        obs.append(o)
        rews.append(r)
        infos.append(info)
        if term or trunc:
            break
    return np.array(obs), np.array(rews), infos


def test_registered_spaces():
    assert ge.ENV_ID in gym.registry
    env = gym.make(ge.ENV_ID)  # lazy: nothing is built before reset
    u = env.unwrapped
    assert isinstance(u, ge.LiftEnv)
    assert u.observation_space.shape == (len(ge.OBS_NAMES),)
    assert u.observation_space.dtype == np.float32
    assert np.all(np.isfinite(u.observation_space.low))
    assert np.all(np.isfinite(u.observation_space.high))
    assert u.action_space.shape == (1,)
    assert (u.action_space.low[0], u.action_space.high[0]) == ge.GAIN_RANGE
    t = _make(action="torque").action_space
    assert (t.low[0], t.high[0]) == ge.TORQUE_RANGE_NM
    env.close()


@pytest.mark.parametrize(
    "kw",
    [
        {"action": "pid"},
        {"effort": "emg"},
        {"perception": "vision"},
        {"payloads_kg": (7.0,)},
        {"payloads_kg": ()},
        {"ablations": ("payload_gain",)},
        {"ablations": ("friction",)},
        {"confusion_matrix": ((1.0, 0.0), (0.0, 1.0))},
        {"max_episode_s": 0.0},
    ],
)
def test_bad_options_fail_clearly(kw):
    with pytest.raises(ExoliftError):
        ge.LiftEnv(**kw)


@pytest.mark.filterwarnings("ignore:.*symmetric and normalized space")
@pytest.mark.parametrize(("action", "payloads"), [("gain", (5.0, 10.0, 15.0)), ("torque", (10.0,))])
def test_check_env_passes(action, payloads):
    env = gym.make(ge.ENV_ID, action=action, payloads_kg=payloads, max_episode_s=0.5)
    check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize(("action", "seconds"), [("gain", 1.4), ("torque", 0.4)])
def test_reward_terms_sum_to_reward(action, seconds):
    env = _make(action=action, max_episode_s=seconds, payloads_kg=(15.0,))
    _, rews, infos = _rollout(env, seed=3, n=400)
    assert len(rews) == round(seconds * 100)  # 10 ms control periods, then truncated
    for r, info in zip(rews, infos[1:], strict=True):
        terms = info["reward_terms"]
        assert set(terms) == {"effort", "interaction", "torque_rate", "divergence"}
        assert r == pytest.approx(math.fsum(terms.values()), rel=1e-12, abs=1e-15)
        assert all(v <= 0.0 for v in terms.values())
        assert terms["divergence"] == 0.0
    effort = np.array([i["reward_terms"]["effort"] for i in infos[1:]])
    inter = np.array([i["reward_terms"]["interaction"] for i in infos[1:]])
    assert np.all(effort < 0) and np.all(inter < 0)
    if seconds > 1.3:
        # the descent towards the box (from 1 s) costs more effort than quiet standing
        assert effort[120:].mean() < 2.0 * effort[:90].mean()


def test_seed_reproduces_trajectories():
    a, b = _make(), _make()
    oa, ra, ia = _rollout(a, seed=11, n=40)
    ob, rb, ib = _rollout(b, seed=11, n=40)
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(ra, rb)
    assert ia == ib
    # the same env again (its scene is reused): the same episode
    oc, rc, ic = _rollout(a, seed=11, n=40)
    np.testing.assert_array_equal(oa, oc)
    np.testing.assert_array_equal(ra, rc)
    # another seed: other IMU noise (and perhaps payload) -> another trajectory
    od, _, _ = _rollout(a, seed=12, n=40)
    assert not np.array_equal(oa[:, 0], od[:, 0])
    # the oracle's class probabilities: one-hot of the drawn payload's class
    k = ia[0]["payload_class"]
    np.testing.assert_array_equal(oa[0, 6:9], np.eye(3)[k])
    assert ia[0]["payload_kg"] in (5.0, 10.0, 15.0)


def test_payload_drawn_per_episode():
    env = _make(payloads_kg=(5.0, 15.0), max_episode_s=0.02)
    drawn = [env.reset(seed=s)[1]["payload_kg"] for s in range(4)]
    assert set(drawn) == {5.0, 15.0}
    _, info = env.reset(seed=0, options={"payload_kg": 15.0})
    assert info["payload_kg"] == 15.0 and info["payload_class"] == 2


def test_truncated_at_end_of_motion_and_time_limit():
    env = _make(payloads_kg=(5.0,))
    env.reset(seed=0)
    env.trial.n_steps = env.trial.k + 25  # the motion "ends" 25 physics steps from now
    flags = []
    for _ in range(5):
        _, _, term, trunc, info = env.step(np.array([0.5], np.float32))
        flags.append((term, trunc))
        if term or trunc:
            break
    assert flags == [(False, False), (False, False), (False, True)]
    with pytest.raises(ExoliftError, match="reset"):
        env.step(np.array([0.5], np.float32))
    env2 = _make(payloads_kg=(5.0,), max_episode_s=0.05)
    _, rews, infos = _rollout(env2, seed=0, n=50)
    assert len(rews) == 5 and infos[-1]["time_s"] == pytest.approx(0.05)


def test_divergence_terminates_with_message():
    env = _make(payloads_kg=(10.0,), max_episode_s=1.0)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        env.step(np.array([1.0], np.float32))

    def boom(t):
        raise DivergenceError(f"t={t:.3f} s: energy blow-up (test)")

    env.trial._check = boom  # the trial's divergence check fires at the next 50-step mark
    for _ in range(10):
        obs, r, term, trunc, info = env.step(np.array([1.0], np.float32))
        if term or trunc:
            break
    assert term and not trunc
    assert "energy blow-up (test)" in info["divergence"]
    assert obs in env.observation_space
    terms = info["reward_terms"]
    # 100 steps in the episode, diverged during step 5 (t = 0.05 s): 95 steps left
    assert terms["divergence"] == pytest.approx(-ge.RewardWeights().divergence * 95)
    assert r == pytest.approx(math.fsum(terms.values()), rel=1e-12)


def test_actions_pass_the_safety_layer():
    env = _make(action="torque", payloads_kg=(5.0,), imu_noise=False)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([100.0], np.float32))  # clipped to the space
    assert info["action"] == 30.0 and info["tau_adj_nm"] == 30.0
    # the 300 Nm/s rate limit: at most 3 Nm after one 10 ms period
    assert 0.0 < info["tau_ref_nm"] <= 3.0 + 1e-9
    for _ in range(15):
        _, _, _, _, info = env.step(np.array([30.0], np.float32))
    assert info["tau_ref_nm"] == pytest.approx(30.0)
    assert abs(info["tau_spring_nm"] - 30.0) < 3.0  # the SEA loop tracks it
    assert abs(info["motor_current_a"]) <= 12.0
    with pytest.raises(ExoliftError):
        env.step(np.array([np.nan], np.float32))

    g = _make(action="gain", payloads_kg=(5.0,), imu_noise=False)
    g.reset(seed=0)
    for _ in range(5):
        _, _, _, _, info = g.step(np.array([0.7], np.float32))
    assert info["k_pyl"] == pytest.approx(0.7)
    assert info["tau_adj_nm"] == pytest.approx(0.7 * g.ctl.tau_cmd)
    # the paper's controller as an action: the calibrated level of the reported class
    base = g.baseline_action()
    assert base[0] == pytest.approx(g.calibration.gains.light, rel=1e-6)


def test_confusion_model_probabilities():
    env = _make(perception="confusion", payloads_kg=(10.0,))
    cm = np.asarray(ge.DEFAULT_CONFUSION)
    reported = []
    for s in range(6):
        obs, info = env.reset(seed=s)
        p = obs[6:9].astype(float)
        assert p.sum() == pytest.approx(1.0, abs=1e-6)
        k = info["reported_class"]
        reported.append(k)
        np.testing.assert_allclose(p, cm[:, k] / cm[:, k].sum(), rtol=1e-6)
        assert env.trial.drive.payload_class_est() == k
    assert 1 in reported


def test_activation_effort_and_record():
    env = _make(effort="activations", record=True, payloads_kg=(10.0,), max_episode_s=0.1)
    _, rews, infos = _rollout(env, seed=0, n=20)
    assert len(rews) == 10
    for r, info in zip(rews, infos[1:], strict=True):
        e = info["reward_terms"]["effort"]
        assert -ge.RewardWeights().effort <= e < 0.0
        assert r == pytest.approx(math.fsum(info["reward_terms"].values()), rel=1e-12)
    res = env.trial_result()
    assert len(res.log["time_s"]) == 20  # 0.1 s at 200 Hz
    assert "k_pyl" in res.log
