"""controllers/interface.py: the checks that mutation testing (docs/mutation.md) found missing.

The plug-in door without running a trial: which level an object is recognised as, what a
one-line error says is missing (the method, the spec, the module, the attribute, the fix),
which parameter names are exolift's own in ``summary.json``, which ablations a user level
refuses, and how ``package.module:Factory`` is imported and called. Controller modules are
written to a temporary folder outside the package, as a lab's would be.
"""

from __future__ import annotations

import re
import sys
import textwrap

import pytest

from exolift.controllers import interface as itf
from exolift.controllers.interface import ControllerError
from exolift.errors import ExoliftError, InvalidInputError


def names(message: str, *phrases: str) -> None:
    """``message`` (one line) names each phrase as written (case-sensitive, not glued to
    other word characters)."""
    assert "\n" not in message, message
    for p in phrases:
        assert re.search(rf"(?<!\w){re.escape(p)}(?!\w)", message), (p, message)


# ------------------------------------------------------------------ stand-in controllers


class Law:
    def assistance_torque_nm(self, theta_rad, dtheta_rad_s, ddtheta_rad_s2):
        return 2.0 * theta_rad

    def parameters(self):
        return {"k": 2.0}

    def reset(self):
        pass


class Policy:
    def gain(self, payload_class):
        return 1.0


class Loop:
    def motor_current_a(self, tau_ref_nm, tau_spring_nm, motor_speed_rad_s):
        return 0.0

    def reset(self, tau0_nm=0.0):
        pass


class Cascade:
    def torque_reference_nm(self, obs):
        return 0.0

    def reset(self):
        pass


def _obj(**members):
    """An object with exactly these attributes (callables become methods)."""

    def method(self, *args, **kwargs):
        return 0.0

    return type("Thing", (), {m: method if c else 3 for m, c in members.items()})()


# ------------------------------------------------------------------ levels


def test_each_protocol_and_its_members():
    assert list(itf.LEVELS) == ["cascade", "law", "policy", "torque_loop"]
    assert itf.controller_level(Law()) == "law"
    assert itf.controller_level(Policy()) == "policy"
    assert itf.controller_level(Loop()) == "torque_loop"
    assert itf.controller_level(Cascade()) == "cascade"
    assert itf.controller_level(object()) is None
    assert itf.controller_level(Law) is None  # a class is a factory


def test_a_member_that_is_not_callable_does_not_make_a_level():
    """``isinstance`` with a runtime protocol only checks that the names exist."""
    assert itf.controller_level(_obj(gain=False)) is None
    assert itf.controller_level(_obj(torque_reference_nm=True, reset=False)) is None
    assert itf.controller_level(_obj(motor_current_a=True, reset=False)) is None
    assert (
        itf.controller_level(_obj(assistance_torque_nm=True, parameters=True, reset=False)) is None
    )
    assert (
        itf.controller_level(_obj(assistance_torque_nm=True, parameters=False, reset=True)) is None
    )
    assert (
        itf.controller_level(_obj(assistance_torque_nm=True, parameters=True, reset=True)) == "law"
    )


def test_an_object_with_the_methods_of_two_levels_is_refused_naming_both():
    both = _obj(assistance_torque_nm=True, parameters=True, reset=True, gain=True)
    with pytest.raises(ControllerError) as e:
        itf.controller_level(both)
    names(str(e.value), "Thing", "law, policy", "exactly one")
    three = _obj(torque_reference_nm=True, reset=True, motor_current_a=True, gain=True)
    with pytest.raises(ControllerError) as e:
        itf.controller_level(three)
    names(str(e.value), "cascade, policy, torque_loop")


@pytest.mark.parametrize(
    "members,expected",
    [
        # the protocol whose distinctive (first) method is there, then the largest share
        (dict(assistance_torque_nm=True, parameters=True), "the law method(s) reset()"),
        (dict(assistance_torque_nm=True), "the law method(s) parameters(), reset()"),
        (dict(motor_current_a=True, parameters=True), "the torque_loop method(s) reset()"),
        (dict(torque_reference_nm=True), "the cascade method(s) reset()"),
        (dict(parameters=True, reset=True), "the law method(s) assistance_torque_nm()"),
        (dict(parameters=True), "the law method(s) assistance_torque_nm(), reset()"),
        # a distinctive method that is not callable does not count
        (
            dict(motor_current_a=False, parameters=True, reset=True),
            "the law method(s) assistance_torque_nm()",
        ),
    ],
)
def test_missing_members_names_what_the_closest_protocol_lacks(members, expected):
    assert itf.missing_members(_obj(**members)) == expected


def test_the_closest_protocol_is_the_largest_share_of_its_members():
    """Only reset(): half of a cascade's or a torque loop's members, a third of a law's."""
    msg = itf.missing_members(_obj(reset=True))
    assert msg in (
        "the cascade method(s) torque_reference_nm()",
        "the torque_loop method(s) motor_current_a()",
    )


def test_missing_members_of_nothing_lists_every_signature():
    msg = itf.missing_members(object())
    names(
        msg,
        "none of the controller methods",
        "assistance_torque_nm(theta_rad, dtheta_rad_s, ddtheta_rad_s2), parameters() and reset()",
        "gain(payload_class)",
        "motor_current_a(tau_ref_nm, tau_spring_nm, motor_speed_rad_s) and reset(tau0_nm)",
        "torque_reference_nm(obs) and reset()",
    )


# ------------------------------------------------------------------ parameters


def test_controller_parameters_prefers_parameters_then_as_dict():
    assert itf.controller_parameters(Law()) == {"k": 2.0}
    both = type("B", (), {"parameters": lambda s: {"p": 1}, "as_dict": lambda s: {"a": 1}})()
    assert itf.controller_parameters(both) == {"p": 1}
    only = type("A", (), {"as_dict": lambda s: {"a": 1}, "parameters": 5})()
    assert itf.controller_parameters(only) == {"a": 1}
    assert itf.controller_parameters(Policy()) == {}


def test_parameters_that_are_not_a_dict_are_refused_naming_the_type():
    bad = type("Bad", (), {"parameters": lambda s: [1, 2]})()
    with pytest.raises(ControllerError) as e:
        itf.controller_parameters(bad)
    names(str(e.value), "Bad.parameters()", "list", "return a dict of its parameters")
    assert issubclass(ControllerError, InvalidInputError)


def test_exolifts_own_summary_keys_are_reserved():
    """The keys exolift writes into ``summary.json``'s ``controller`` whatever the level
    (cascade.py ExoController.parameters: name, level, safety, rates_hz, ablations, motor,
    imu, output; experiments/trial/run.py: calibration) cannot be a user's parameter."""
    own = {"name", "level", "safety", "rates_hz", "ablations", "motor", "imu", "output"}
    own |= {"calibration"}
    # and the paper's parts kept beside a user's (ExoController.parameters writes them too)
    own |= {"k_pyl", "payload_policy", "pid", "dob", "complementary_alpha", "derivative_tau_s"}
    assert own <= itf.RESERVED_PARAMETERS
    for key in sorted(own):
        obj = type("P", (), {"parameters": lambda s, key=key: {key: 1, "gain_x": 2}})()
        with pytest.raises(ControllerError) as e:
            itf.checked_parameters("mylab:P", obj)
        names(str(e.value), "mylab:P", key, "rename them")
    two = type("P", (), {"parameters": lambda s: {"safety": 1, "imu": 2, "k": 3}})()
    with pytest.raises(ControllerError) as e:
        itf.checked_parameters("P", two)
    names(str(e.value), "imu, safety")
    assert itf.checked_parameters("L", Law()) == {"k": 2.0}


@pytest.mark.parametrize("level", ["policy", "torque_loop"])
def test_under_the_papers_law_its_gains_are_reserved_too(level):
    """A user payload policy or torque loop runs under the paper's law, whose gains
    (``LawParams``' fields) ``summary.json`` lists beside the user's parameters: a user
    parameter of that name is refused at those levels, and only there."""
    import dataclasses

    from exolift.controllers.law import LawParams

    gains = {f.name for f in dataclasses.fields(LawParams)}
    assert gains == {"k_theta", "k_v", "alpha_e", "omega_e", "a_e", "eps"}
    assert itf.reserved_parameters(level) == itf.RESERVED_PARAMETERS | gains
    obj = type("P", (), {"parameters": lambda s: {"k_v": 1.0, "mine": 2.0}})()
    with pytest.raises(ControllerError) as e:
        itf.checked_parameters("mylab:P", obj, level)
    names(str(e.value), "mylab:P", "k_v", "rename them")
    for other in ("law", "cascade", None):  # a law or cascade of one's own: no paper gains
        assert itf.reserved_parameters(other) == itf.RESERVED_PARAMETERS
        assert itf.checked_parameters("mylab:P", obj, other) == {"k_v": 1.0, "mine": 2.0}


def test_ablations_aimed_at_a_replaced_part_are_refused():
    itf.check_ablations("law", ["dob", "sea", "payload"])
    itf.check_ablations("torque_loop", ["velocity_term"])
    itf.check_ablations("cascade", ["velocity_term", "dob"])
    itf.check_ablations("policy", ["velocity_term", "dob", "sea"])
    with pytest.raises(ControllerError) as e:
        itf.check_ablations("law", ("velocity_term",))
    names(str(e.value), "velocity_term", "drop it")
    for abl in (["dob"], ["sea"], ["dob", "sea"]):
        with pytest.raises(ControllerError) as e:
            itf.check_ablations("torque_loop", abl)
        names(str(e.value), "the dob and sea ablations replace the SEA loop", "drop them")


# ------------------------------------------------------------------ the observation


def test_observation_starts_empty_outside_a_trial():
    """Interface docstring: 0 outside a trial, payload class -1 (none yet)."""
    o = itf.Observation()
    d = o.as_dict()
    assert list(d) == list(itf.Observation.__slots__)
    assert d.pop("payload_class") == -1
    assert d.pop("phase") == 0 and isinstance(o.phase, int)
    assert d.pop("imu_gyro_rad_s") == (0.0, 0.0, 0.0)
    assert d.pop("imu_accel_m_s2") == (0.0, 0.0, 0.0)
    assert d == dict.fromkeys(d, 0.0) and len(d) == 10


# ------------------------------------------------------------------ specs and loading


@pytest.mark.parametrize("spec", ["a:B", "pkg.mod:Factory", "_p.m2:Outer.Inner", "a.b.c:d_e"])
def test_check_spec_accepts_dotted_import_paths(spec):
    assert itf.check_spec(spec) == spec


@pytest.mark.parametrize(
    "spec",
    ["a.b", "a:", ":B", "a..b:C", "1a:B", "a:B:C", "a b:C", "a:B()", "a/b:C", "a.:B", "", None, 3],
)
def test_check_spec_refuses_anything_else_naming_the_form(spec):
    with pytest.raises(ControllerError) as e:
        itf.check_spec(spec)
    names(
        str(e.value),
        "--controller",
        repr(spec),
        "package.module:Factory",
        "(e.g. mylab.laws:EmgLaw, with mylab importable)",
    )


MODULE = """
from exolift.errors import InvalidInputError


class Gain:
    def __init__(self, k=1.0):
        self.k = k

    def gain(self, payload_class):
        return self.k


class Outer:
    class Inner:
        def gain(self, payload_class):
            return 7.0


def picky(k=1.0):
    raise InvalidInputError(f"k={k!r} is too picky")


def broken(**kw):
    raise RuntimeError("first line\\nsecond line")


def silent(**kw):
    raise KeyError()


def nothing():
    return object()


class NoReset:
    def assistance_torque_nm(self, theta_rad, dtheta_rad_s, ddtheta_rad_s2):
        return 0.0

    def parameters(self):
        return {}


NOT_CALLABLE = 42
"""


@pytest.fixture()
def lab(tmp_path, monkeypatch):
    """A lab's folder with a controller module ``mut_lab_ctl`` and one that fails to import;
    sys.path and sys.modules are restored afterwards."""
    (tmp_path / "mut_lab_ctl.py").write_text(textwrap.dedent(MODULE))
    (tmp_path / "mut_lab_boom.py").write_text("raise ValueError('boom at import')\n")
    (tmp_path / "mut_lab_pkg").mkdir()
    (tmp_path / "mut_lab_pkg" / "__init__.py").write_text("")
    monkeypatch.setattr(sys, "path", list(sys.path))
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    for m in ("mut_lab_ctl", "mut_lab_boom", "mut_lab_pkg"):
        sys.modules.pop(m, None)


def test_a_module_in_the_current_folder_is_found_at_the_end_of_the_path(lab):
    assert str(lab) not in sys.path
    mod = itf._import("mut_lab_ctl")
    assert mod.__file__ == str(lab / "mut_lab_ctl.py")
    assert sys.path[-1] == str(lab) and str(lab) not in sys.path[:-1]


def test_the_current_folder_is_tried_only_for_a_missing_top_level_module(lab):
    path = list(sys.path)
    # the package exists, its submodule does not: no retry, sys.path untouched
    with pytest.raises(ModuleNotFoundError) as e:
        itf._import("exolift.no_such_module_xyz")
    assert e.value.name == "exolift.no_such_module_xyz" and sys.path == path
    # nowhere at all: tried once more with the folder appended, then the error
    with pytest.raises(ModuleNotFoundError):
        itf._import("mut_lab_nowhere")
    assert sys.path == [*path, str(lab)]
    # the folder already on the path: not added twice
    with pytest.raises(ModuleNotFoundError):
        itf._import("mut_lab_nowhere_either")
    assert sys.path.count(str(lab)) == 1


def test_load_factory_errors_name_the_spec_module_attribute_and_fix(lab):
    assert itf.load_factory("mut_lab_ctl:Outer.Inner")().gain(0) == 7.0
    with pytest.raises(ControllerError) as e:
        itf.load_factory("mut_lab_nowhere.sub:X")
    names(
        str(e.value),
        "--controller mut_lab_nowhere.sub:X",
        "cannot import mut_lab_nowhere.sub",
        "put its folder on PYTHONPATH or install it",
    )
    with pytest.raises(ControllerError) as e:
        itf.load_factory("mut_lab_boom:X")
    names(
        str(e.value),
        "--controller mut_lab_boom:X",
        "importing mut_lab_boom failed",
        "ValueError: boom at import",
    )
    with pytest.raises(ControllerError) as e:
        itf.load_factory("mut_lab_ctl:Outer.Missing")
    names(
        str(e.value),
        "--controller mut_lab_ctl:Outer.Missing",
        "mut_lab_ctl",
        "'Outer.Missing'",
        "name a class or function defined there",
    )
    with pytest.raises(ControllerError, match="not an import path"):
        itf.load_factory("mut_lab_ctl")


def test_load_controller_calls_the_factory_with_the_table_and_checks_the_result(lab):
    obj, level = itf.load_controller("mut_lab_ctl:Gain", {"k": 0.7})
    assert level == "policy" and obj.gain(2) == 0.7
    obj, level = itf.load_controller("mut_lab_ctl:Gain")
    assert obj.k == 1.0
    with pytest.raises(ControllerError) as e:
        itf.load_controller("mut_lab_ctl:NOT_CALLABLE")
    names(
        str(e.value),
        "--controller mut_lab_ctl:NOT_CALLABLE",
        "int",
        "is not callable",
        "name a class or a function that returns the controller",
    )
    # exolift's own errors pass through with the spec in front
    with pytest.raises(ControllerError) as e:
        itf.load_controller("mut_lab_ctl:picky", {"k": 3})
    names(str(e.value), "--controller mut_lab_ctl:picky", "k=3 is too picky")
    assert isinstance(e.value, ExoliftError)
    # anything else: its first line, the keyword names, the fix
    with pytest.raises(ControllerError) as e:
        itf.load_controller("mut_lab_ctl:broken", {"a": 1, "b": 2})
    names(
        str(e.value),
        "--controller mut_lab_ctl:broken(a, b) failed",
        "RuntimeError: first line",
        "check the [controller] table of --config",
    )
    assert "second line" not in str(e.value)
    with pytest.raises(ControllerError) as e:
        itf.load_controller("mut_lab_ctl:silent")
    names(str(e.value), "silent() failed: KeyError: ;")
    with pytest.raises(ControllerError) as e:
        itf.load_controller("mut_lab_ctl:NoReset")
    names(
        str(e.value),
        "NoReset satisfies no controller protocol",
        "it lacks the law method(s) reset()",
    )
    with pytest.raises(ControllerError) as e:
        itf.load_controller("mut_lab_ctl:nothing")
    names(
        str(e.value),
        "--controller mut_lab_ctl:nothing",
        "object satisfies no controller protocol",
        "it lacks none of the controller methods",
        "docs/controllers.md",
    )
