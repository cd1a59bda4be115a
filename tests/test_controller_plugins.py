"""Bring your own controller: the interface, loading by import path, the safety layer around
user output, a controller file outside the package through ``exolift trial``, learned
policies, controller conditions in campaigns, and the examples."""

from __future__ import annotations

import json
import math
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

from exolift.controllers import interface as itf
from exolift.controllers.cascade import ExoController, SeaTorqueLoop
from exolift.controllers.law import LawParams, PaperLaw, PayloadGains, StaticPolicy
from exolift.controllers.safety import OVER_TORQUE_FACTOR, SS1_TORQUE_RATE_FRACTION, SafetyLimits
from exolift.experiments.campaign import design as cd
from exolift.experiments.campaign import runner as cr
from exolift.experiments.cli.main import main
from exolift.experiments.trial.options import TrialOptions, load_config
from exolift.experiments.trial.run import run_trial
from exolift.experiments.trial.spec import TrialSpec
from exolift.sim.anthropometry import Subject
from exolift.sim.motion import MotionParams

SUBJECT = Subject(height_m=1.76, mass_kg=72.0)
ONE = MotionParams(cycles=1, duration_s=8.0)
LIMITS = SafetyLimits()

PLUGIN = '''
import math


class SquareTorque:
    """A whole cascade that commands +-``peak_nm`` in a square wave (period ``period_s``)."""

    def __init__(self, peak_nm=100.0, period_s=1.0, low_nm=0.0):
        self.peak_nm, self.period_s, self.low_nm = peak_nm, period_s, low_nm
        self.calls = 0

    def torque_reference_nm(self, obs):
        self.calls += 1
        up = math.fmod(obs.time_s + 10.0, self.period_s) < 0.5 * self.period_s
        return self.peak_nm if up else self.low_nm

    def reset(self):
        self.calls = 0

    def parameters(self):
        return {"peak_nm": self.peak_nm, "period_s": self.period_s, "low_nm": self.low_nm}


class HugeCurrent:
    """A torque loop that asks for a million amperes."""

    def motor_current_a(self, tau_ref_nm, tau_spring_nm, motor_speed_rad_s):
        return 1.0e6

    def reset(self, tau0_nm=0.0):
        pass

    def parameters(self):
        return {"current_a": 1.0e6}


class HalfLaw:
    """Half the gravity term: tau = 0.5 * k * theta."""

    def __init__(self, k=20.0):
        self.k = k

    def assistance_torque_nm(self, theta_rad, dtheta_rad_s, ddtheta_rad_s2):
        return 0.5 * self.k * theta_rad

    def parameters(self):
        return {"k": self.k}

    def reset(self):
        pass


class NoReset:
    def assistance_torque_nm(self, theta_rad, dtheta_rad_s, ddtheta_rad_s2):
        return 0.0

    def parameters(self):
        return {}


def make_nothing():
    return object()
'''


@pytest.fixture(scope="module")
def plugin(tmp_path_factory):
    """A controller module in a folder outside the package, importable as ``mylab_ctl``."""
    d = tmp_path_factory.mktemp("mylab")
    (d / "mylab_ctl.py").write_text(textwrap.dedent(PLUGIN))
    sys.path.insert(0, str(d))
    yield d
    sys.path.remove(str(d))
    sys.modules.pop("mylab_ctl", None)


def _run(opts: TrialOptions, condition="strong", protocol="baseline", motion=ONE):
    spec = TrialSpec(
        protocol=protocol,
        condition=condition,
        payload_kg=10.0,
        subject=SUBJECT,
        seed=1,
        motion=motion,
    )
    return run_trial(spec, opts)


# ------------------------------------------------------------------------------ interface


def test_each_level_is_recognised_by_its_own_methods():
    from exolift.controllers.learned import PolicyController

    assert itf.controller_level(PaperLaw()) == "law"
    assert itf.controller_level(StaticPolicy(PayloadGains(), "light")) == "policy"
    assert itf.controller_level(SeaTorqueLoop(dt_s=0.001)) == "torque_loop"
    assert itf.controller_level(PolicyController(policy=lambda o: [0.0])) == "cascade"
    assert itf.controller_level(object()) is None
    assert itf.controller_level(PaperLaw) is None  # a class is a factory, not a controller
    assert isinstance(PaperLaw(), itf.AssistanceLaw)
    assert not isinstance(PaperLaw(), itf.TorqueLoop)


def test_paper_law_object_is_the_paper_law():
    p = LawParams()
    law = PaperLaw(p)
    from exolift.controllers.law import assistance_torque

    for th, thd, thdd in ((0.3, 0.8, -1.0), (1.2, -1.5, 2.0), (0.0, 0.0, 0.0)):
        assert law.assistance_torque_nm(th, thd, thdd) == assistance_torque(th, thd, thdd, p)
    assert PaperLaw(p, velocity_term=False).assistance_torque_nm(0.5, 1.0, 0.0) == p.k_theta * 0.5


def test_load_errors_are_one_line_and_name_what_is_missing(plugin):
    cases = [
        ("not a path", "is not an import path"),
        ("no_such_module_xyz:Law", "cannot import no_such_module_xyz"),
        ("mylab_ctl:Missing", "has no attribute 'Missing'"),
        ("mylab_ctl:NoReset", "reset()"),
        ("mylab_ctl:make_nothing", "none of the controller methods"),
    ]
    for spec, match in cases:
        with pytest.raises(
            itf.ControllerError, match=match.replace("(", r"\(").replace(")", r"\)")
        ) as e:
            itf.load_controller(spec)
        assert "\n" not in str(e.value)
    with pytest.raises(itf.ControllerError, match="unexpected keyword"):
        itf.load_controller("mylab_ctl:HalfLaw", {"nope": 1})
    obj, level = itf.load_controller("mylab_ctl:HalfLaw", {"k": 4.0})
    assert level == "law" and obj.assistance_torque_nm(1.0, 0.0, 0.0) == 2.0


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--controller", "mylab_ctl:Missing"], "has no attribute 'Missing'"),
        (["--controller", "mylab_ctl:make_nothing"], "satisfies no controller protocol"),
        (["--controller", "bad spec"], "is not an import path"),
    ],
)
def test_cli_refuses_a_bad_controller_before_any_work(plugin, tmp_path, capsys, extra, match):
    out = tmp_path / "t"
    argv = ["trial", "--protocol", "baseline", "--condition", "strong", "--out", str(out)]
    assert main(argv + extra) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_no_exo_with_a_controller_is_refused(plugin, tmp_path, capsys):
    argv = ["trial", "--protocol", "baseline", "--condition", "no_exo", "--out", str(tmp_path)]
    assert main([*argv, "--controller", "mylab_ctl:HalfLaw"]) == 2
    assert "no_exo has no controller" in capsys.readouterr().err


# ------------------------------------------------------------------------- safety layer


def test_user_cascade_commanding_100_nm_is_held_to_the_device_limits(plugin):
    """A square wave of 0 / 100 Nm: the reference never leaves +-30 Nm and +-300 Nm/s, the
    torque delivered to the hips stays within the over-torque monitor's bound."""
    run = _run(TrialOptions(controller="mylab_ctl:SquareTorque", controller_kwargs={}))
    ts, s = run["timeseries"], run["summary"]
    ref, t = ts["tau_ref_limited_nm"], ts["time_s"]
    assert np.max(ts["tau_adj_nm"]) == 100.0  # the user's command reached the safety layer
    assert np.max(np.abs(ref)) <= LIMITS.max_torque_nm + 1e-12
    assert np.max(ref) == pytest.approx(LIMITS.max_torque_nm)  # it was clipped, not avoided
    # the log is at 200 Hz: the rate of the reference between rows is at most the limit
    rate = np.abs(np.diff(ref)) / np.diff(t)
    assert np.max(rate) <= LIMITS.max_torque_rate_nm_s * (1 + 1e-9)
    assert np.max(rate) == pytest.approx(LIMITS.max_torque_rate_nm_s, rel=1e-6)
    hip = ts["exo_hip_torque_nm"]
    assert np.max(np.abs(hip)) <= OVER_TORQUE_FACTOR * LIMITS.max_torque_nm
    assert np.max(np.abs(ts["motor_current_a"])) <= 12.0 + 1e-9
    names = {f["cause"] for f in s["faults"] if f["kind"] == "limit"}
    assert {"torque_limit", "torque_rate_limit"} <= names
    c = s["controller"]
    assert c["name"] == "mylab_ctl:SquareTorque" and c["level"] == "cascade"
    assert c["peak_nm"] == 100.0 and c["safety"]["max_torque_nm"] == LIMITS.max_torque_nm
    assert c["k_pyl"] == {"light": 1.0, "medium": 1.0, "heavy": 1.0}
    assert "k_theta" not in c and "calibration" not in c


def test_user_torque_loop_asking_a_megaamp_is_clipped_and_cut(plugin):
    """On the SEA bench (hips held): the motor's current limit clips the user's 1e6 A, the
    over-torque monitor cuts the current once the spring passes 1.1 x 30 Nm, and the cut holds."""
    import mujoco

    from exolift.controllers.imu import ImuConfig
    from exolift.controllers.testbench import sea_bench

    loop, level = itf.load_controller("mylab_ctl:HugeCurrent")
    assert level == "torque_loop"
    m = sea_bench()
    d = mujoco.MjData(m)
    ctl = ExoController(physics_dt=m.opt.timestep, torque_loop=loop, imu_config=ImuConfig.ideal())
    ctl.bind(m)
    adr = m.sensor_adr[m.sensor("sea_deflection").id]
    spring = []
    for _ in range(2000):
        ctl.step_mujoco(m, d)
        assert abs(d.ctrl[m.actuator("motor").id]) <= ctl.sea.motor.imax
        mujoco.mj_step(m, d)
        spring.append(ctl._k_spring * d.sensordata[adr])
    i = ctl.log_arrays()["motor_current_a"]
    imax = ctl.sea.motor.imax
    assert np.max(np.abs(i)) == pytest.approx(imax)
    causes = [(f["kind"], f["cause"], f["time_s"]) for f in ctl.faults]
    assert ("limit", "current_limit") in {(k, c) for k, c, _ in causes}
    t_cut = min(t for k, c, t in causes if c == "detect:over_torque")
    assert t_cut < 0.05
    # the cut is a Safe Stop 1 (controllers/safety.py): from the cut the current falls
    # monotonically to 0 at the stop's rate, then stays off until the recovery time after
    # the cut has passed (the cut is latched: an intermittent fault cannot pulse the motor)
    t = ctl.log_arrays()["time_s"]
    after = np.abs(i[t >= t_cut])
    t_after = t[t >= t_cut]
    stop = int(np.argmax(after == 0.0))
    assert after[stop] == 0.0 and np.all(np.diff(after[: stop + 1]) <= 1e-12)
    rate_a_s = SS1_TORQUE_RATE_FRACTION * ctl.limits.max_torque_rate_nm_s / ctl.sea.motor.ktn
    dt = 1.0 / ctl.rates.sea_hz
    assert np.max(-np.diff(after[: stop + 1])) <= rate_a_s * dt * (1 + 1e-9)
    back = np.flatnonzero(after[stop:] != 0.0)
    if len(back):
        assert t_after[stop + back[0]] >= t_cut + ctl.limits.recover_after_s - dt
    # the spring can never be wound past the motor's stall torque at the current limit
    assert max(spring) < imax * ctl.sea.motor.ktn
    p = ctl.parameters()
    assert p["level"] == "torque_loop" and "pid" not in p and p["current_a"] == 1.0e6


# ------------------------------------------------------------------ a plug-in through the CLI


def test_controller_file_outside_the_package_runs_in_exolift_trial(plugin, tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[motion]\ncycles = 1\nduration_s = 8.0\n\n[controller]\nk = 30.0\n")
    out = tmp_path / "trial"
    argv = ["trial", "--protocol", "baseline", "--condition", "strong", "--out", str(out)]
    assert main([*argv, "--controller", "mylab_ctl:HalfLaw", "--config", str(cfg)]) == 0
    s = json.loads((out / "summary.json").read_text())
    c = s["controller"]
    assert c["name"] == "mylab_ctl:HalfLaw" and c["level"] == "law" and c["k"] == 30.0
    assert "k_theta" not in c and "pid" in c and "safety" in c
    ts = pd.read_parquet(out / "timeseries.parquet")
    # the law's output is exactly 0.5 * k * theta of the controller's own estimate, k_pyl = 1
    np.testing.assert_allclose(ts["tau_cmd_nm"], 15.0 * ts["theta_est_rad"], rtol=0, atol=1e-12)
    assert np.all(ts["k_pyl"] == 1.0)


def test_config_controller_tables(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[controller]\nk = 1.0\n[controller."a.b:C"]\nx = 2\n')
    c = load_config(cfg)
    assert c.options.controller_kwargs == {"k": 1.0}
    assert c.controllers == {"a.b:C": {"x": 2}}
    with pytest.raises(Exception, match="controller"):
        TrialOptions(controller="nope")


# ------------------------------------------------------------------------------- examples


@pytest.mark.parametrize("name", ["GravityCompensation", "VelocityOnly"])
def test_examples_run_in_a_short_trial(name, monkeypatch):
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))
    run = _run(TrialOptions(controller=f"examples.laws:{name}"))
    ts, c = run["timeseries"], run["summary"]["controller"]
    assert c["name"] == f"examples.laws:{name}"
    th, thd = ts["theta_est_rad"], ts["dtheta_est_rad_s"]
    if name == "GravityCompensation":
        expect = 0.3 * 137.8 * np.sin(th)
    else:
        expect = -5.5 * thd * np.sqrt(thd * thd + 0.01)
    np.testing.assert_allclose(ts["tau_cmd_nm"], expect, rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(ts["tau_ref_limited_nm"])) <= 30.0 + 1e-12
    assert run["summary"]["metrics"]["exo_hip_torque_peak_nm"] > 1.0


# --------------------------------------------------------------------------- learned policies


@pytest.fixture(scope="module")
def env():
    from exolift.controllers.law import calibrate_payload_gains
    from exolift.experiments.envs.lift import LiftEnv

    e = LiftEnv(action="torque", payloads_kg=(10.0,))
    # fixed payload gains (the observation, not the calibration, is under test here)
    e.calibration = calibrate_payload_gains(30.0, 35.0, targets_nm=(10.8, 24.0))
    yield e
    e.close()


def test_env_and_controller_build_the_same_observation(env):
    from exolift.controllers.interface import Observation
    from exolift.controllers.learned import observation_from, trial_context

    o_env, _ = env.reset(seed=3)
    for _ in range(150):
        o_env, *_ = env.step(env.baseline_action())
    c, tr = env.ctl, env.trial
    obs = Observation()
    obs.theta_rad, obs.dtheta_rad_s, obs.ddtheta_rad_s2 = c.theta, c.thd, c.thdd
    obs.tau_spring_nm, obs.tau_cmd_nm, obs.tau_ref_nm = c.tau_spring, c.tau_cmd, c.tau_ref
    obs.payload_class = c.payload_class
    cycles = [(cy.start_s, cy.end_s) for cy in tr.reference.cycles]
    obs.time_fraction, obs.cycle_fraction, obs.phase = trial_context(
        tr.time_s, cycles, tr.reference.duration_s, tr.reference.phase_at
    )
    np.testing.assert_array_equal(observation_from(obs), o_env)
    assert o_env[9] == pytest.approx(tr.time_s / tr.reference.duration_s)
    assert o_env[6 + c.payload_class] == 1.0  # the oracle's one-hot


def test_sb3_policy_runs_as_a_controller_in_a_trial(env, tmp_path):
    torch = pytest.importorskip("torch")
    sb3 = pytest.importorskip("stable_baselines3")
    torch.set_num_threads(1)
    model = sb3.PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    # a logger with no outputs: SB3's default one makes an empty folder under /tmp per learn()
    model.set_logger(sb3.common.logger.Logger(None, []))
    model.learn(total_timesteps=64)
    path = tmp_path / "ppo_lift.zip"
    model.save(path)
    opts = TrialOptions(
        controller="exolift.controllers.learned:PolicyController",
        controller_kwargs={"model_path": str(path), "algorithm": "PPO", "action": "torque"},
    )
    run = _run(opts, motion=MotionParams(cycles=1, duration_s=8.0))
    c = run["summary"]["controller"]
    assert c["level"] == "cascade" and c["model_path"] == str(path) and c["algorithm"] == "PPO"
    pc = run["result"].drive.ctl.cascade
    o = pc.last_observation
    # the trial's last query: the action the saved model predicts for that observation
    a = float(np.clip(model.predict(o, deterministic=True)[0][0], -30.0, 30.0))
    assert pc._value == pytest.approx(a, abs=1e-6)
    ts = run["timeseries"]
    assert np.all(np.abs(ts["tau_adj_nm"]) <= 30.0 + 1e-9)
    assert np.max(np.abs(ts["tau_ref_limited_nm"])) <= 30.0 + 1e-12
    # queried every 10 ms and held: at most one change per two 5 ms log rows
    changes = np.flatnonzero(np.diff(ts["tau_adj_nm"]) != 0)
    assert len(changes) <= len(ts["tau_adj_nm"]) // 2 + 1


def test_policy_controller_queries_every_period_with_the_shared_observation():
    from exolift.controllers.interface import Observation
    from exolift.controllers.learned import PolicyController, observation_from

    seen = []
    pc = PolicyController(policy=lambda o: (seen.append(o.copy()), [100.0])[1], period_s=0.01)
    obs = Observation()
    obs.payload_class = 2
    outs = []
    for k in range(50):  # 50 SEA ticks of 1 ms
        obs.time_s = k * 0.001
        obs.theta_rad = 0.01 * k
        outs.append(pc.torque_reference_nm(obs))
        if k % 10 == 0:
            np.testing.assert_array_equal(seen[-1], observation_from(obs))
    assert len(seen) == 5 and outs == [30.0] * 50  # clipped to the env's action range
    gain = PolicyController(policy=lambda o: [2.0], action="gain")
    obs.tau_cmd_nm = 10.0
    assert gain.torque_reference_nm(obs) == pytest.approx(15.0)  # k_pyl clipped to 1.5


# ------------------------------------------------------------------------------- campaigns


def test_campaign_design_adds_a_condition_per_controller():
    d = cd.CampaignDesign("validation", subjects=2, controllers=["mylab.laws:EmgLaw"])
    conds = [c for c, _ in cd.conditions(d)]
    assert conds == ["no_exo", "static", "adaptive", "mylab.laws:EmgLaw"]
    tasks = cd.plan(d)
    ids = [t.trial_id for t in tasks]
    assert "validation-s01-mylab.laws-EmgLaw" in ids and len(set(ids)) == len(ids)
    seeds = [t.seed for t in tasks]
    assert len(set(seeds)) == len(seeds)
    assert cd.plan(cd.CampaignDesign.from_dict(json.loads(json.dumps(d.to_dict())))) == tasks
    # a design without controllers keeps its old form (old campaigns resume)
    assert "controllers" not in cd.CampaignDesign("validation").to_dict()
    b = cd.CampaignDesign("baseline", subjects=1, controllers=[{"spec": "a.b:C", "kwargs": {}}])
    assert [(c, kg) for c, kg in cd.conditions(b) if c == "a.b:C"] == [
        ("a.b:C", 5.0),
        ("a.b:C", 10.0),
        ("a.b:C", 15.0),
    ]
    with pytest.raises(itf.ControllerError):
        cd.CampaignDesign("validation", controllers=["not a spec"])


def test_campaign_worker_rebuilds_the_controller_from_spec_and_kwargs(tmp_path):
    d = cd.CampaignDesign(
        "validation", subjects=1, rounds=1, controllers=[{"spec": "a.b:C", "kwargs": {"k": 2}}]
    )
    task = next(t for t in cd.plan(d) if t.condition == "a.b:C")
    spec, opts = cr.task_spec(task.to_dict(), d.to_dict())
    assert spec.condition == "adaptive" and opts.controller == "a.b:C"
    assert opts.controller_kwargs == {"k": 2}
    seen = {}

    def fake(spec, opts):
        seen["opts"] = opts
        return {"summary": {"condition": spec.condition}}

    import exolift.experiments.trial.outputs as outputs

    orig = outputs.write_trial
    outputs.write_trial = lambda folder, run: seen.setdefault("summary", run["summary"])
    try:
        res = cr.execute_trial(task.to_dict(), d.to_dict(), str(tmp_path), fake)
    finally:
        outputs.write_trial = orig
    assert res["status"] == "done", res["error"]
    assert seen["summary"] == {"condition": "a.b:C", "base_condition": "adaptive"}


def test_campaign_cli_refuses_a_bad_controller_at_the_door(plugin, tmp_path, capsys):
    out = tmp_path / "c"
    argv = ["campaign", "validation", "--subjects", "1", "--out", str(out)]
    assert main([*argv, "--controller", "mylab_ctl:make_nothing"]) == 2
    assert "satisfies no controller protocol" in capsys.readouterr().err
    assert not out.exists()


def test_controller_trial_through_a_spawned_worker(plugin, tmp_path, monkeypatch):
    """A spawned worker rebuilds the user controller from the spec string (PYTHONPATH)."""
    from exolift.experiments.campaign.backends import make_backend

    monkeypatch.setenv("PYTHONPATH", str(plugin))
    d = cd.CampaignDesign(
        "baseline",
        "fractional",
        subjects=1,
        duration_s=8.0,
        cycles=1,
        controllers=[{"spec": "mylab_ctl:HalfLaw", "kwargs": {"k": 10.0}}],
    )
    task = next(t for t in cd.plan(d) if t.condition == "mylab_ctl:HalfLaw")
    with make_backend("local", 1) as backend:
        fut = backend.submit(cr.execute_trial, task.to_dict(), d.to_dict(), str(tmp_path), None)
        res = fut.result()
    assert res["status"] == "done", res["error"]
    s = json.loads((tmp_path / task.trial_id / "summary.json").read_text())
    assert s["condition"] == "mylab_ctl:HalfLaw" and s["base_condition"] == "strong"
    assert s["controller"]["name"] == "mylab_ctl:HalfLaw" and s["controller"]["k"] == 10.0
    assert math.isfinite(s["metrics"]["exo_hip_torque_peak_nm"])


def test_no_user_parameter_can_replace_a_key_exolift_writes():
    """Every key ExoController.parameters() writes beside a user controller's (at each level)
    is reserved, so a user's parameter of that name is refused instead of replacing it."""

    class Proportional:  # a user torque loop
        def motor_current_a(self, tau_ref: float, tau_spring: float, speed: float) -> float:
            return 0.1 * (tau_ref - tau_spring)

        def reset(self, tau0: float) -> None:
            return None

        def parameters(self) -> dict:
            return {"kp_a_per_nm": 0.1}

    class Half:  # a user payload policy
        def gain(self, k: int) -> float:
            return 0.5

        def parameters(self) -> dict:
            return {"g": 0.5}

    for level, kw in (
        ("law", {"law": PaperLaw(LawParams())}),
        ("policy", {"user_policy": Half()}),
        ("torque_loop", {"torque_loop": Proportional()}),
    ):
        c = ExoController(physics_dt=0.001, name=f"mylab:{level}", **kw)
        p = c.parameters()
        own = set(p) - {"name", "level"} - set(itf.controller_parameters(kw[next(iter(kw))]))
        reserved = itf.reserved_parameters(level)
        assert own <= reserved, (level, own - reserved)
    # a user policy's parameter named like the paper's law's (which it runs under) is refused
    clash = type("P", (), {"gain": lambda s, k: 1.0, "parameters": lambda s: {"k_theta": 1}})()
    with pytest.raises(itf.ControllerError, match="k_theta"):
        ExoController(physics_dt=0.001, name="mylab:P", user_policy=clash).parameters()
