"""The trial loop's speed-ups change no number (issue 15).

The fast path (the muscle-free physics model, ``mj_inverseSkip`` after ``mj_step1``, the
recorder's preallocated buffers) is run against the previous one (the physics model with its
disabled muscles, the full ``mj_inverse``) on short trials: the logs, the static-optimisation
activations and the EMG must be bitwise the same. The human's 1 kHz computed torque on
precomputed reference states and work buffers, in compiled kernels, is run against the per-tick
numpy one (a copy of the previous code below) from the same state at every tick: they agree to
rounding.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest
from scipy.linalg.lapack import dposv

from exolift.experiments.biomechanics import muscles as muscles_mod
from exolift.experiments.trial import engine, human_drive, kernels, recorder, scenario
from exolift.experiments.trial.engine import Trial
from exolift.experiments.trial.run import run_trial
from exolift.experiments.trial.spec import TrialSpec
from exolift.sim.human import muscle_names
from exolift.sim.motion import SAMPLE_HZ, MotionParams, coords_to_state, minimum_jerk

SHORT = MotionParams(cycles=1, duration_s=8.0)


class _FullInverse:
    """``mujoco`` as human_drive sees it, with the full ``mj_inverse`` for the skip variant."""

    def __getattr__(self, name):
        return getattr(mujoco, name)

    @staticmethod
    def mj_inverseSkip(m, d, skipstage, skipsensor):  # noqa: N802  (MuJoCo's name)
        mujoco.mj_inverse(m, d)


@pytest.fixture
def previous_path(monkeypatch):
    """Switch the loop to the previous path: muscles in the physics, the full inverse."""

    def use():
        monkeypatch.setattr(
            scenario, "compile_scene", functools.partial(scenario.compile_scene, muscles=True)
        )
        monkeypatch.setattr(human_drive, "mujoco", _FullInverse())

    return use


def _arrays(run) -> dict[str, np.ndarray]:
    r = run["result"]
    out = {f"ts/{k}": np.asarray(v) for k, v in run["timeseries"].items()}
    out.update({f"log/{k}": np.asarray(v) for k, v in r.log.items()})
    out.update({"qpos": r.qpos, "qvel": r.qvel, "qacc": r.qacc})
    out.update({f"tau/{k}": v for k, v in r.joint_torques.items()})
    out["gains"] = run["muscles"].gains
    return out


@pytest.mark.parametrize("condition", ["strong", "no_exo"])
def test_fast_loop_is_bitwise_the_previous_one(condition, previous_path):
    spec = TrialSpec(protocol="baseline", condition=condition, payload_kg=10.0, motion=SHORT)
    fast = run_trial(spec)
    assert fast["result"].model.nu > Trial(spec).model.nu  # the physics had no muscles
    previous_path()
    slow = run_trial(spec)
    a, b = _arrays(fast), _arrays(slow)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert np.array_equal(a[k], b[k], equal_nan=True), k


def test_inverse_skip_matches_full_inverse_in_the_loop(monkeypatch):
    """After mj_step1, mj_inverseSkip(mjSTAGE_VEL) leaves the data as mj_inverse does (the
    constraint islands, which mj_inverse does not compute, cleared as it leaves them)."""
    spec = TrialSpec(protocol="baseline", condition="strong", payload_kg=10.0, motion=SHORT)
    trial = Trial(spec)
    trial.start(preroll_s=0.05)
    m = trial.model
    checked = []

    def inverse_skip(mm, d, skipstage, skipsensor):
        full = mujoco.MjData(mm)
        mujoco.mj_copyData(full, mm, d)
        mujoco.mj_inverse(mm, full)
        mujoco.mj_inverseSkip(mm, d, skipstage, skipsensor)
        d.nisland = 0
        for f in ("qfrc_inverse", "qacc", "efc_force", "qfrc_constraint", "efc_J", "qLD"):
            assert np.array_equal(getattr(d, f), getattr(full, f)), f
        assert full.nisland == 0
        checked.append(d.time)

    shim = _FullInverse()
    shim.mj_inverseSkip = inverse_skip
    monkeypatch.setattr(human_drive, "mujoco", shim)
    for _ in range(400):
        trial.step()
    # one inverse per update of the human's computed torque (every step at its default 1 kHz)
    assert len(checked) == 400 // trial._control_every and m.na == 0


def test_muscle_free_physics_model_and_its_muscled_twin():
    spec = TrialSpec(protocol="baseline", condition="strong", payload_kg=10.0, motion=SHORT)
    trial = Trial(spec)
    phys, twin = trial.model, trial.scene.muscle_model
    names = muscle_names()
    # no muscle actuators or tendons in the physics; everything else numbered the same
    assert phys.na == 0 and twin.na == len(names)
    assert phys.nu == twin.nu - len(names) and phys.ntendon == twin.ntendon - len(names)
    for a in range(phys.nu):
        assert twin.actuator(phys.actuator(a).name).id >= 0
    for f in ("nq", "nv", "nbody", "njnt", "ngeom", "nsite", "neq"):
        assert getattr(phys, f) == getattr(twin, f), f
    for f in ("body_mass", "body_inertia", "body_ipos", "dof_armature", "dof_damping", "qpos0"):
        assert np.array_equal(getattr(phys, f), getattr(twin, f)), f
    # the moment arms (and muscle states) come from the twin, bitwise as from a fresh compile
    rng = np.random.default_rng(0)
    trial.scene.initial_state()
    qpos = np.repeat(trial.data.qpos[None], 3, axis=0)
    qpos[:, trial.scene.j_qadr] += rng.uniform(-0.2, 0.2, (3, len(trial.scene.j_qadr)))
    qvel = rng.normal(0.0, 0.3, (3, phys.nv))
    fresh = scenario.compile_scene(spec, trial.placements, muscles=True)
    g1, p1 = muscles_mod.muscle_gains(phys, qpos, qvel)
    g2, p2 = muscles_mod.muscle_gains(fresh, qpos, qvel)
    assert np.array_equal(g1, g2) and np.array_equal(p1, p2)
    assert muscles_mod.with_muscles(phys) is twin and muscles_mod.with_muscles(twin) is twin


# -- the human's computed torque at 1 kHz: precomputed reference, buffers, views (issue 15) --


def _numpy_control(h, k, held, log_now):
    """The human's control as numpy code at every tick (the path before the precomputed
    reference states, the work buffers and the compiled kernels): ``coords_to_state`` at the
    tick, fancy-index gathers, fresh arrays, BLAS products and LAPACK ``dposv``."""
    s = h.scene
    m, d = s.model, s.data
    passive = h.lumbar.apply(d)
    vh, jv = s.human_v, s.j_vadr
    q_ref, v_ref, acc_ref = coords_to_state(h.c[k], h._cd[k], h._cdd[k])
    r = s.root_qadr
    e = np.empty(6 + len(jv))
    e[:3] = q_ref[:3] - d.qpos[r : r + 3]
    quat_err = np.zeros(3)
    mujoco.mju_subQuat(quat_err, q_ref[3:7], d.qpos[r + 3 : r + 7])
    e[3:6] = quat_err
    e[6:] = q_ref[7:] - d.qpos[s.j_qadr]
    ed = v_ref - d.qvel[vh]
    a_full = h.a_full
    a_full[:] = h.qacc_prev
    a_full[vh] = acc_ref + h.kp * e + h.kd * ed
    _numpy_followers(h, a_full, held)
    d.qacc[:] = a_full
    mujoco.mj_inverseSkip(m, d, human_drive._SKIP_STAGE, 0)
    d.nisland = 0
    tau = d.qfrc_inverse.copy()
    rv = slice(s.root_vadr, s.root_vadr + 6)
    if not h.guide_all[k]:
        _numpy_ground_wrench(h, tau, rv)
    tj = tau[jv]
    tj[h._l5_j] += passive
    tj = np.clip(tj, -s.reserve_lim, s.reserve_lim)
    d.ctrl[s.reserve] = tj
    res = tau[rv].copy()
    d.qfrc_applied[rv] = res
    h.residual[:] = res
    return (res, float(np.sqrt(np.mean(e[6:] ** 2)))) if log_now else None


def _numpy_ground_wrench(h, tau, rv):
    """The root's wrench onto the planted soles (weighted least norm, LAPACK dposv)."""
    s = h.scene
    h.sole_jacobians()
    jac = h._jfeet
    a = jac[:, rv].T * h._wscale  # 6 x 12, full row rank
    _, y, info = dposv(a @ a.T, tau[rv])
    assert info == 0
    w = (a.T @ y) * h._wscale
    tau[s.human_v] -= jac[:, s.human_v].T @ w


def _numpy_followers(h, a_full, held):
    s = h.scene
    m, d = s.model, s.data
    plan = h._plan(held)
    if plan.other.size == 0:
        return
    h.constrained(held)  # raises unless the rows are the expected equality rows
    h.ne_checks.append(plan.n_rows == 0 or d.ne == plan.n_rows)
    other, nr = plan.other, plan.n_rows
    mask = np.zeros(m.nv, dtype=bool)
    mask[other] = True
    rhs, sol = np.zeros_like(plan.rhs), np.zeros_like(plan.sol)
    tau_o = rhs[0]
    tau_o[other] = d.qfrc_passive[other] - d.qfrc_bias[other]
    if plan.act.size:
        tau_o[plan.act_dof] += plan.act_gear * d.ctrl[plan.act]
    if nr == 0:
        mujoco.mj_solveM(m, d, sol[:1], rhs[:1])
        a_full[other] = sol[0, other]
        return
    jac = d.efc_J[: d.nefc * m.nv].reshape(d.nefc, m.nv)[:nr]
    np.multiply(jac, mask, out=rhs[1:])
    mujoco.mj_solveM(m, d, sol, rhs)
    sol[:, ~mask] = 0.0
    minv_tau = sol[0, other]
    jo, minv_jt = rhs[1:, other], sol[1:, other]
    a_mat = jo @ minv_jt.T
    a_mat.flat[:: nr + 1] += d.efc_R[:nr]
    b = d.efc_aref[:nr] - jac[:, s.human_v] @ a_full[s.human_v] - jo @ minv_tau
    _, f, info = dposv(a_mat, b, overwrite_a=1, overwrite_b=1)
    assert info == 0
    a_full[other] = minv_tau + minv_jt.T @ f


class _CheckedHumanDrive(human_drive.HumanDrive):
    """At every tick, the numpy control from the state, then the state put back and the
    compiled one from the same state: their outputs are kept for comparison."""

    def prepare(self, n_steps, sink_m):
        super().prepare(n_steps, sink_m)
        ref = self.scene.reference
        tt = np.minimum(np.arange(n_steps + 1) * self.spec.physics_dt_s, ref.duration_s)
        self._cd, self._cdd = ref._d1(tt), ref._d2(tt)
        self.ne_checks, self.pairs = [], []
        self._saved = mujoco.MjData(self.scene.model)

    def _outputs(self):
        d = self.scene.data
        return np.concatenate([d.ctrl, d.qfrc_applied, d.qacc, d.qfrc_inverse, self.residual])

    def control(self, k, held, log_now):
        m, d = self.scene.model, self.scene.data
        mujoco.mj_copyData(self._saved, m, d)
        a_saved = self.a_full.copy()
        ref = _numpy_control(self, k, held, log_now)
        numpy_out = self._outputs()
        mujoco.mj_copyData(d, m, self._saved)
        self.a_full[:] = a_saved
        out = super().control(k, held, log_now)
        self.pairs.append((k, numpy_out, self._outputs()))
        if log_now:
            assert np.array_equal(out[0], ref[0]) or np.allclose(out[0], ref[0], 1e-9, 1e-9)
            assert out[1] == ref[1]  # the tracking error: the same elementwise arithmetic
        return out


def _trial_arrays(trial) -> dict[str, np.ndarray]:
    r = trial.finish()
    out = {f"log/{k}": np.asarray(v) for k, v in r.log.items()}
    out.update({"qpos": r.qpos, "qvel": r.qvel, "qacc": r.qacc})
    out.update({f"tau/{k}": v for k, v in r.joint_torques.items()})
    out.update({f"res/{k}": np.asarray(v) for k, v in r.residual.items()})
    out["tracking"] = np.asarray(r.tracking_rmse_rad)
    return out


def test_reference_states_are_coords_to_state_of_every_step():
    spec = TrialSpec(protocol="baseline", condition="strong", payload_kg=15.0, motion=SHORT)
    trial = Trial(spec)
    trial.start(preroll_s=0.0)
    h = trial.human
    ref = trial.reference
    tt = np.minimum(np.arange(trial.n_steps + 1) * spec.physics_dt_s, ref.duration_s)
    cd, cdd = ref._d1(tt), ref._d2(tt)
    for k in range(0, trial.n_steps + 1, 3):  # walking, turning, lifting: every third step
        q, v, a = coords_to_state(h.c[k], cd[k], cdd[k])
        assert np.array_equal(q, h.q_ref[k]) and np.array_equal(v, h.v_ref[k]), k
        assert np.array_equal(a, h.acc_ref[k]), k


@pytest.mark.parametrize("condition", ["strong", "no_exo"])
def test_compiled_human_control_is_the_numpy_one(condition, monkeypatch):
    """The 1 kHz computed torque on precomputed states and buffers, in the compiled kernels,
    against the per-tick numpy one (coords_to_state, gathers, fresh arrays, BLAS, LAPACK) from
    the same state at every tick through a lift with a 15 kg box (grasp, couplings, ground
    wrench, walking with the feet off): the controls, the applied root residual, the desired
    accelerations and the inverse dynamics agree to rounding (the kernels' dot products sum
    in index order, BLAS's in blocks); and the constraint rows' count test agrees with the
    efc_type one."""
    spec = TrialSpec(protocol="baseline", condition=condition, payload_kg=15.0, motion=SHORT)
    monkeypatch.setattr(engine, "HumanDrive", _CheckedHumanDrive)
    trial = Trial(spec)
    trial.start()
    while not trial.done:
        trial.step()
    h = trial.human
    assert trial.events.grasp_log  # the box was lifted
    assert h.ne_checks and all(h.ne_checks)
    assert len(h.pairs) > trial.n_steps  # every tick of the run (and the pre-roll's)
    worst = 0.0
    for k, a, b in h.pairs:
        scale = np.maximum(np.abs(a), 1.0)
        err = float(np.max(np.abs(a - b) / scale))
        worst = max(worst, err)
        assert err < 1e-9, (k, err)
    assert worst > 0.0 or condition == "no_exo"  # rounding differs somewhere: a real check


def test_recorder_shortcuts_are_the_numpy_calls_they_replace():
    """The identities the recorder's fast path relies on: ``sqrt(v.dot(v))`` is
    ``np.linalg.norm``, the compiled batched solve is ``np.linalg.solve`` of each 6 x 6 system, a
    batched frame product is each contact's, the target lookup is ``Reference.target_at``, and
    the guards' reference error is the one from ``Reference.state_at``."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        v = rng.normal(size=3) * 10.0 ** rng.integers(-3, 4)
        assert recorder._norm(v) == float(np.linalg.norm(v))
    jac = rng.normal(size=(7, 6, 47))
    a = np.stack([j[:, :6].T for j in jac])
    b = rng.normal(size=(7, 6))
    x = np.zeros((7, 6))
    assert kernels.solve_batch(a, b, 7, x)
    for j in range(7):
        want = np.linalg.solve(jac[j][:, :6].T, b[j])
        assert np.allclose(x[j], want, rtol=1e-10, atol=1e-12 * np.abs(want).max())
    frames = rng.normal(size=(12, 9))
    f6 = rng.normal(size=(12, 6))
    fw = np.matmul(frames.reshape(12, 3, 3).transpose(0, 2, 1), f6[:, :3, None])[:, :, 0]
    for c in range(12):
        assert np.array_equal(fw[c], frames[c].reshape(3, 3).T @ f6[c, :3])
    spec = TrialSpec(protocol="baseline", condition="no_exo", payload_kg=15.0, motion=SHORT)
    trial = Trial(spec)
    trial.start(preroll_s=0.0)
    ref = trial.reference
    # the reference's per-step sample lookup (plain min/max) against np.clip's, at and
    # beyond both ends and on the half-samples where round() breaks ties to even
    times = np.concatenate(
        [np.linspace(-0.1, ref.duration_s + 0.1, 997), (np.arange(40) + 0.5) / SAMPLE_HZ]
    )
    for t in times:
        i = int(np.clip(round(float(t) * SAMPLE_HZ), 0, len(ref.targets) - 1))
        assert ref.target_at(float(t)) == ref.targets[i]
        assert ref.phase_at(float(t)) == int(ref.phases[i])
    # the minimum-jerk blend of a float (min/max) is the array path's (np.clip), bitwise
    u = np.concatenate([rng.uniform(-0.5, 1.5, 200), [0.0, 1.0, -0.0, np.nan]])
    blend = minimum_jerk(u)
    for k, x in enumerate(u.tolist()):
        assert np.array_equal(minimum_jerk(x), blend[k], equal_nan=True)
    # the guards' reference error: the spline alone, as state_at's joint coordinates
    d = trial.data
    for t in np.linspace(-0.1, trial.reference.duration_s + 0.1, 61):
        d.time = float(t)
        q, _, _ = trial.reference.state_at(d.time)
        assert np.array_equal(trial.scene.reference_error(), q[7:] - d.qpos[trial.j_qadr])


def _model_arrays(model) -> dict[str, np.ndarray]:
    out = {}
    for name in dir(model):
        if name.startswith("_"):
            continue
        value = getattr(model, name, None)
        if isinstance(value, np.ndarray):
            out[name] = value.copy()
    return out


@pytest.mark.parametrize("protocol", ["baseline", "validation"])
def test_cached_setup_is_bitwise_a_fresh_one(protocol, monkeypatch):
    """A subject's second trial takes its reference motion and compiled model from the
    per-process caches: the same model arrays, reference, boxes and generator state as a
    fresh build, and its own copies (a trial's changes to its model do not leak)."""
    kw = dict(payload_kg=15.0, motion=SHORT) if protocol == "baseline" else {}
    spec = TrialSpec(protocol=protocol, condition="strong", **kw)
    monkeypatch.setattr(scenario, "caching", False)
    fresh_rng = np.random.default_rng(spec.seed)
    fresh = scenario.Scenario(spec, fresh_rng)
    monkeypatch.setattr(scenario, "caching", True)
    scenario.clear_caches()
    first = scenario.Scenario(spec, np.random.default_rng(spec.seed))
    first.model.geom_contype[:] = 0  # what a trial may do to its model
    hit_rng = np.random.default_rng(spec.seed)
    hit = scenario.Scenario(spec, hit_rng)
    assert len(scenario._REFERENCES) == 1 and len(scenario._MODELS) == 1
    assert hit.model is not first.model and hit.reference is not first.reference
    assert hit_rng.bit_generator.state == fresh_rng.bit_generator.state
    assert hit.placements == fresh.placements and hit.box_info == fresh.box_info
    a, b = _model_arrays(fresh.model), _model_arrays(hit.model)
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True), k
    t = np.linspace(0.0, fresh.reference.duration_s, 501)
    for x, y in zip(fresh.reference.coords_at(1.3), hit.reference.coords_at(1.3), strict=True):
        assert np.array_equal(x, y)
    assert np.array_equal(fresh.reference._spline(t), hit.reference._spline(t))
    assert np.array_equal(fresh.reference.phases, hit.reference.phases)
    assert fresh.reference.events == hit.reference.events
    twin_a, twin_b = _model_arrays(fresh.muscle_model), _model_arrays(hit.muscle_model)
    for k in twin_a:
        assert np.array_equal(twin_a[k], twin_b[k], equal_nan=True), k
    scenario.clear_caches()
