"""controllers/learned.py: the checks that mutation testing (docs/mutation.md) found missing.

The observation a learned policy sees (its entries, their order and bounds, cleaning and
clipping), the payload class probabilities (one-hot, the posterior under a confusion model,
uniform when undecided), the trial context, and :class:`PolicyController`'s door checks,
query schedule, action ranges and ``parameters()``, each against a value worked out here.
No training and no trial: the policies are plain callables.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from exolift.controllers import learned as ln
from exolift.controllers.interface import ControllerError, Observation
from exolift.controllers.safety import SafetyLimits
from exolift.controllers.sea import SeaParams
from exolift.sim.motion import PHASES


def names(message: str, *phrases: str) -> None:
    assert "\n" not in message, message
    for p in phrases:
        assert re.search(rf"(?<!\w){re.escape(p)}(?!\w)", message), (p, message)


# ------------------------------------------------------------------ the observation


def test_observation_fields_their_order_and_bounds():
    phases = [f"phase_{p}" for p in PHASES]
    assert ln.OBS_NAMES == (
        "theta_rad",
        "dtheta_rad_s",
        "ddtheta_rad_s2",
        "tau_spring_nm",
        "tau_cmd_nm",
        "tau_ref_nm",
        "p_light",
        "p_medium",
        "p_heavy",
        "time_fraction",
        "cycle_fraction",
        *phases,
    )
    low = dict(zip(ln.OBS_NAMES, ln.OBS_LOW.tolist(), strict=True))
    high = dict(zip(ln.OBS_NAMES, ln.OBS_HIGH.tolist(), strict=True))
    assert ln.OBS_LOW.dtype == np.float32 and ln.OBS_HIGH.dtype == np.float32
    # the reference after the safety layer: +-30 Nm (paper l.150, SafetyLimits)
    lim = SafetyLimits().max_torque_nm
    assert (low["tau_ref_nm"], high["tau_ref_nm"]) == (-lim, lim)
    assert ln.TORQUE_RANGE_NM == (-lim, lim)
    # the spring: K = 300 Nm/rad over +-0.5 rad of deflection
    k = SeaParams().stiffness_nm_rad
    assert (low["tau_spring_nm"], high["tau_spring_nm"]) == (-0.5 * k, 0.5 * k)
    assert low["theta_rad"] == pytest.approx(-math.pi) and high["theta_rad"] == pytest.approx(
        math.pi
    )
    assert (low["dtheta_rad_s"], high["dtheta_rad_s"]) == (-35.0, 35.0)
    assert (low["ddtheta_rad_s2"], high["ddtheta_rad_s2"]) == (-500.0, 500.0)
    assert (low["tau_cmd_nm"], high["tau_cmd_nm"]) == (-200.0, 200.0)
    for n in ("p_light", "p_medium", "p_heavy", "time_fraction", "cycle_fraction", *phases):
        assert (low[n], high[n]) == (0.0, 1.0), n
    assert ln.GAIN_RANGE == (0.0, 1.5) and ln.ACTIONS == ("gain", "torque")


def test_policy_observation_cleans_clips_and_one_hots_the_phase():
    o = ln.policy_observation(
        0.5, -40.0, math.nan, math.inf, -250.0, 12.0, [0.2, 0.3, 0.5], 1.2, -0.1, PHASES["lift"]
    )
    assert o.dtype == np.float32 and o.shape == (len(ln.OBS_FIELDS),)
    phase = [0.0] * len(PHASES)
    phase[PHASES["lift"]] = 1.0
    expected = [0.5, -35.0, 0.0, 0.0, -200.0, 12.0, 0.2, 0.3, 0.5, 1.0, 0.0, *phase]
    np.testing.assert_array_equal(o, np.array(expected, dtype=np.float32))
    o = ln.policy_observation(9.0, 1.0, -600.0, -math.inf, 0.0, -31.0, [1, 0, 0], 0.5, 0.25, 0)
    np.testing.assert_array_equal(
        o[:11], np.array([math.pi, 1, -500, 0, 0, -30, 1, 0, 0, 0.5, 0.25], np.float32)
    )
    assert o[11:].tolist() == [1.0] + [0.0] * (len(PHASES) - 1)


def test_observation_from_takes_each_signal_from_its_own_field():
    obs = Observation()
    obs.theta_rad, obs.dtheta_rad_s, obs.ddtheta_rad_s2 = 0.1, 0.2, 0.3
    obs.tau_spring_nm, obs.tau_cmd_nm, obs.tau_ref_nm = 4.0, 5.0, 6.0
    obs.payload_class, obs.time_fraction, obs.cycle_fraction = 2, 0.7, 0.8
    obs.phase = PHASES["lower"]
    o = ln.observation_from(obs)
    ref = ln.policy_observation(0.1, 0.2, 0.3, 4.0, 5.0, 6.0, [0, 0, 1], 0.7, 0.8, obs.phase)
    np.testing.assert_array_equal(o, ref)
    cm = [[0.8, 0.2, 0.0], [0.1, 0.8, 0.1], [0.0, 0.3, 0.7]]
    o = ln.observation_from(obs, cm)
    np.testing.assert_allclose(o[6:9], [0.0, 0.1 / 0.8, 0.7 / 0.8], rtol=1e-6)


# ------------------------------------------------------------------ class probabilities


def test_class_probabilities_one_hot_posterior_and_uniform():
    for k in (0, 1, 2):
        p = ln.class_probabilities(k)
        assert p.dtype == np.float32 and p.tolist() == [float(i == k) for i in range(3)]
    for k in (-1, 3, -2):
        p = ln.class_probabilities(k, [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
        np.testing.assert_array_equal(p, np.full(3, 1 / 3, np.float32))
        p[0] = 9.0  # a copy: the next call is uniform again
    assert ln.class_probabilities(-1).tolist() == pytest.approx([1 / 3] * 3)
    # Bayes with a uniform prior: P(true j | reported k) = C[j, k] / sum_j C[j, k]
    cm = np.array([[0.7, 0.2, 0.1], [0.2, 0.6, 0.2], [0.1, 0.3, 0.6]])
    for k in range(3):
        p = ln.class_probabilities(k, cm)
        assert p.dtype == np.float32
        np.testing.assert_allclose(p, cm[:, k] / cm[:, k].sum(), rtol=1e-6)


def test_trial_context_fractions_and_phase():
    cycles = [(1.0, 3.0), (5.0, 9.0)]

    def phase_at(t):
        return 4.0 if t > 6 else 2.0

    assert ln.trial_context(0.5, cycles, 10.0, phase_at) == (0.05, 0.0, 2)
    assert ln.trial_context(1.0, cycles, 10.0, phase_at) == (0.1, 0.0, 2)  # a cycle's start
    assert ln.trial_context(2.5, cycles, 10.0, phase_at) == (0.25, 0.75, 2)
    assert ln.trial_context(3.0, cycles, 10.0, phase_at) == (0.3, 1.0, 2)  # its end
    assert ln.trial_context(4.0, cycles, 10.0, phase_at) == (0.4, 0.0, 2)  # between cycles
    f, c, p = ln.trial_context(8.0, cycles, 10.0, phase_at)
    assert (f, c, p) == (0.8, 0.75, 4) and type(p) is int


# ------------------------------------------------------------------ the controller's door


@pytest.mark.parametrize(
    "kw,phrases",
    [
        (dict(), ["PolicyController needs model_path or policy (one of them)"]),
        (dict(model_path="m.zip", policy=abs), ["model_path or policy"]),
        (dict(policy=abs, action="current"), ["'current'", "'gain' or 'torque'"]),
        (dict(policy=abs, period_s=0.0), ["period_s 0.0", "(0, 1]", "0.01"]),
        (dict(policy=abs, period_s=1.5), ["period_s 1.5", "(0, 1]"]),
        (dict(policy=abs, period_s="0.01"), ["period_s '0.01'"]),
        (dict(policy=3), ["policy 3 is not callable"]),
        (dict(policy=abs, confusion_matrix=np.eye(2)), ["confusion_matrix must be 3x3"]),
        (
            dict(policy=abs, confusion_matrix=[[1.2, -0.2, 0], [0, 1, 0], [0, 0, 1]]),
            ["non-negative"],
        ),
        (
            dict(policy=abs, confusion_matrix=[[0.5, 0.4, 0], [0, 1, 0], [0, 0, 1]]),
            ["rows sum to 1"],
        ),
    ],
)
def test_policy_controller_refuses_what_it_cannot_run(kw, phrases):
    with pytest.raises(ControllerError) as e:
        ln.PolicyController(**kw)
    names(str(e.value), *phrases)


def test_a_period_of_one_second_is_allowed():
    assert ln.PolicyController(policy=lambda o: [0.0], period_s=1).period_s == 1.0


def test_missing_model_file_names_the_path_and_the_fix(tmp_path):
    path = tmp_path / "nope.zip"
    with pytest.raises(ControllerError) as e:
        ln.PolicyController(model_path=str(path))
    names(str(e.value), "model_path", repr(str(path)), "the .zip that SB3's save wrote")


def test_unknown_algorithm_and_corrupt_file(tmp_path):
    f = tmp_path / "m.zip"
    f.write_bytes(b"not a zip")
    with pytest.raises(ControllerError) as e:
        ln.load_sb3(f, "NoSuchAlgo")
    names(str(e.value), "algorithm 'NoSuchAlgo'", "PPO, SAC")
    with pytest.raises(ControllerError) as e:
        ln.load_sb3(tmp_path / "m", "PPO")  # found with the .zip suffix, then fails to load
    names(str(e.value), repr(str(tmp_path / "m")), "PPO.load failed")


# ------------------------------------------------------------------ queries and actions


def _obs(t, tau_cmd=10.0):
    o = Observation()
    o.time_s, o.tau_cmd_nm = t, tau_cmd
    return o


def test_policy_is_queried_once_per_period_and_held_in_between():
    calls = []

    def policy(o):
        calls.append(o.copy())
        return [float(len(calls))]

    c = ln.PolicyController(policy=policy, period_s=0.01)
    dt = 0.001
    out = [c.torque_reference_nm(_obs(0.25 + k * dt)) for k in range(35)]
    # queried at the first tick and every 10 ticks after, on the trial's clock
    assert out == [1.0] * 10 + [2.0] * 10 + [3.0] * 10 + [4.0] * 5
    assert len(calls) == 4
    np.testing.assert_array_equal(c.last_observation, calls[-1])
    c.reset()
    assert c.torque_reference_nm(_obs(0.0)) == 5.0  # reset: queried again at once


def test_torque_action_is_clipped_to_the_safety_limit_and_gain_scales_tau_cmd():
    for a, expected in ((50.0, 30.0), (-50.0, -30.0), (12.5, 12.5)):
        c = ln.PolicyController(policy=lambda o, a=a: np.array([a]))
        assert c.torque_reference_nm(_obs(0.0)) == expected
    for a, k in ((2.0, 1.5), (-1.0, 0.0), (0.8, 0.8)):
        c = ln.PolicyController(policy=lambda o, a=a: a, action="gain")
        assert c.torque_reference_nm(_obs(0.0, tau_cmd=20.0)) == pytest.approx(20.0 * k)
        assert c.torque_reference_nm(_obs(0.001, tau_cmd=-4.0)) == pytest.approx(-4.0 * k)
    for bad in (math.nan, math.inf, []):
        c = ln.PolicyController(policy=lambda o, b=bad: b)
        assert math.isnan(c.torque_reference_nm(_obs(0.0)))  # the safety layer's to handle


def test_policy_sees_the_env_observation_with_its_confusion_model():
    cm = [[0.8, 0.2, 0.0], [0.1, 0.8, 0.1], [0.0, 0.3, 0.7]]
    seen = []
    c = ln.PolicyController(policy=lambda o: seen.append(o) or [0.0], confusion_matrix=cm)
    obs = _obs(0.0)
    obs.payload_class = 1
    c.torque_reference_nm(obs)
    np.testing.assert_array_equal(seen[0], ln.observation_from(obs, np.array(cm)))


def test_parameters_for_summary():
    cm = np.eye(3)
    c = ln.PolicyController(
        policy=abs, action="gain", period_s=0.02, confusion_matrix=cm, deterministic=0
    )
    assert c.parameters() == {
        "kind": "learned_policy",
        "model_path": None,
        "algorithm": None,
        "action": "gain",
        "period_s": 0.02,
        "deterministic": False,
        "observation": list(ln.OBS_NAMES),
        "confusion_matrix": cm.tolist(),
    }
    assert ln.PolicyController(policy=abs).parameters()["confusion_matrix"] is None


def test_the_query_rate_is_the_period_on_average_when_ticks_do_not_divide_it():
    """period 12.5 ms on a 1 kHz tick: queries on the trial clock's 12.5 ms grid (ticks 0, 13,
    25, 38, 50, ...), 80 in a second, not every 13 ticks (77)."""
    n = []
    c = ln.PolicyController(policy=lambda o: n.append(1) or [0.0], period_s=0.0125)
    ticks = []
    for k in range(1000):
        before = len(n)
        c.torque_reference_nm(_obs(k * 0.001))
        if len(n) > before:
            ticks.append(k)
    assert ticks[:6] == [0, 13, 25, 38, 50, 63] and len(ticks) == 80
    assert c.last_observation is not None


N_OBS = len(ln.OBS_FIELDS)


class _FakeSb3:
    """What PolicyController uses of a Stable-Baselines3 model: ``observation_space.shape``
    and ``predict(obs, deterministic=) -> (action, state)``."""

    def __init__(self, shape=(N_OBS,), action=4.0):
        if shape is not None:  # None: a model without an observation space at all
            self.observation_space = type("Box", (), {"shape": shape})()
        self.action, self.calls = action, []

    def predict(self, obs, deterministic=False):
        self.calls.append((obs, deterministic))
        return np.array([self.action], dtype=np.float32), None


@pytest.fixture()
def fake_sb3(monkeypatch):
    made = {}

    def load(model_path, algorithm="PPO"):
        made["args"] = (model_path, algorithm)
        return made.setdefault("model", _FakeSb3(**made.get("kw", {})))

    monkeypatch.setattr(ln, "load_sb3", load)
    return made


def test_a_model_file_is_loaded_with_its_algorithm_and_queried_deterministically(
    fake_sb3, tmp_path
):
    path = tmp_path / "policy.zip"
    c = ln.PolicyController(model_path=path)
    assert fake_sb3["args"] == (path, "PPO")  # SB3's PPO unless told otherwise
    assert c.last_observation is None
    obs = _obs(0.0)
    assert c.torque_reference_nm(obs) == 4.0
    ((seen, det),) = fake_sb3["model"].calls
    assert det is True
    np.testing.assert_array_equal(seen, ln.observation_from(obs))
    assert c.parameters() | {"observation": None} == {
        "kind": "learned_policy",
        "model_path": str(path),
        "algorithm": "PPO",
        "action": "torque",
        "period_s": 0.01,
        "deterministic": True,
        "observation": None,
        "confusion_matrix": None,
    }
    fake_sb3.pop("model")
    c = ln.PolicyController(model_path=str(path), algorithm="SAC", deterministic=False)
    assert fake_sb3["args"] == (str(path), "SAC") and c.parameters()["algorithm"] == "SAC"
    c.torque_reference_nm(_obs(0.0))
    assert fake_sb3["model"].calls[0][1] is False


def test_a_model_trained_on_another_observation_is_refused(fake_sb3):
    fake_sb3["kw"] = {"shape": (16,)}
    with pytest.raises(ControllerError) as e:
        ln.PolicyController(model_path="m.zip")
    names(
        str(e.value),
        "model m.zip",
        "observation shape (16,)",
        f"({len(ln.OBS_FIELDS)},)",
        "train it in exolift/Lift-v0",
    )
    fake_sb3.pop("model")
    fake_sb3["kw"] = {"shape": None}  # no observation space to check: accepted
    assert ln.PolicyController(model_path="m.zip").torque_reference_nm(_obs(0.0)) == 4.0


@pytest.fixture()
def sb3_load(monkeypatch, tmp_path):
    """stable_baselines3 with PPO.load / SAC.load replaced by a recorder (no model needed)."""
    sb3 = pytest.importorskip("stable_baselines3")
    calls = []

    def fake(name):
        def load(path, **kw):
            calls.append((name, path, kw))
            return f"{name} model"

        return staticmethod(load)

    monkeypatch.setattr(sb3.PPO, "load", fake("PPO"))
    monkeypatch.setattr(sb3.SAC, "load", fake("SAC"))
    f = tmp_path / "policy.zip"
    f.write_bytes(b"zip")
    return sb3, calls, f


def test_load_sb3_uses_the_named_algorithm_on_the_cpu(sb3_load):
    sb3, calls, f = sb3_load
    assert ln.load_sb3(f) == "PPO model"  # PPO unless told otherwise
    assert ln.load_sb3(str(f), "SAC") == "SAC model"
    assert calls == [("PPO", str(f), {"device": "cpu"}), ("SAC", str(f), {"device": "cpu"})]
    # a name in the package that is not an algorithm (a module without load)
    for bad in ("common", "ppo", "NoSuchAlgo"):
        with pytest.raises(ControllerError) as e:
            ln.load_sb3(f, bad)
        names(str(e.value), f"algorithm {bad!r}", "is not a Stable-Baselines3 algorithm")


def test_load_sb3_failure_names_the_file_the_algorithm_and_the_first_line(sb3_load, monkeypatch):
    sb3, _, f = sb3_load

    def boom(path, **kw):
        raise ValueError("unpickling failed\nline two")

    monkeypatch.setattr(sb3.PPO, "load", staticmethod(boom))
    with pytest.raises(ControllerError) as e:
        ln.load_sb3(f, "PPO")
    names(str(e.value), repr(str(f)), "PPO.load failed: ValueError: unpickling failed")
    assert "line two" not in str(e.value)

    def quiet(path, **kw):
        raise KeyError()

    monkeypatch.setattr(sb3.PPO, "load", staticmethod(quiet))
    with pytest.raises(ControllerError) as e:
        ln.load_sb3(f, "PPO")
    assert str(e.value).endswith("PPO.load failed: KeyError: ")


def test_load_sb3_without_the_package_names_the_install(monkeypatch, tmp_path):
    import sys

    f = tmp_path / "policy.zip"
    f.write_bytes(b"zip")
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # import fails
    with pytest.raises(ControllerError) as e:
        ln.load_sb3(f)
    names(str(e.value), "model_path needs stable-baselines3", "pip install stable-baselines3")
