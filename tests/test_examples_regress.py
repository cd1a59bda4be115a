"""The regress references of the example controllers (examples/regress_*.json, issue 17 item 6):
each names its controller, holds the documented default trial set and records why it was
made; the slow test runs ``exolift regress`` for each against its reference and expects a pass
(on the machine kind the references were recorded on: docs/regress.md, "Tolerances")."""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import pytest

from exolift.controllers.law import LawParams
from exolift.experiments import regress as rg

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = {
    "examples.laws:GravityCompensation": ROOT / "examples" / "regress_gravity.json",
    "examples.laws:VelocityOnly": ROOT / "examples" / "regress_velocity.json",
}


@pytest.mark.parametrize("spec", sorted(EXAMPLES))
def test_reference_names_its_controller_holds_the_default_set_and_a_reason(spec):
    path = EXAMPLES[spec]
    raw = json.loads(path.read_text())
    assert raw["written_by"] == rg.WRITER and raw["schema_version"] == rg.SCHEMA_VERSION
    ref = rg.read_reference(path)  # the checks exolift regress itself makes on a reference
    assert ref["controller"]["spec"] == spec
    # the example's default arguments: no [controller] table, no --config, the [law] gains
    # left at the paper's (recorded, unused by a law of one's own), no ablations
    assert ref["controller"]["kwargs"] == {} and ref["controller"]["config"] is None
    assert ref["controller"]["ablations"] == []
    assert ref["controller"]["law"] == LawParams().as_dict()
    # the parameters in force: the factory's defaults (examples/laws.py), as a mid-level law
    # whose output is the torque command itself (k_pyl = 1 at every level)
    params = ref["controller"]["parameters"]
    assert params["name"] == spec and params["level"] == "law"
    module, factory = spec.split(":")
    law = getattr(importlib.import_module(module), factory)()
    assert {k: params[k] for k in law.parameters()} == law.parameters()
    assert params["k_pyl"] == {"light": 1.0, "medium": 1.0, "heavy": 1.0}
    # the documented default set (docs/regress.md): 13 trials, in order
    assert ref["trial_set"]["name"] == rg.DEFAULT_TRIALS == "default"
    assert ref["trial_set"]["trials"] == list(rg.default_trials())
    assert len(ref["trial_set"]["trials"]) == 13
    assert list(ref["values"]) == [t.name for t in rg.default_trials()]
    assert all(len(v) > 100 for v in ref["values"].values())  # every trial ran and was kept
    assert ref["tolerances"] == {}
    # a measured noise floor (docs/regress.md "Noise floor"), nothing held exactly unstable
    noise = ref["_noise"]
    assert noise["nudges_m"] == list(rg.NUDGES_M) and noise["factor"] == rg.NOISE_FACTOR
    assert noise["relative"] and noise["unstable"] == []
    reason = ref["reason"]
    assert isinstance(reason, str) and reason.strip() and spec in reason


def test_the_two_references_differ():
    # two laws that command different torques cannot share a reference
    a, b = (json.loads(p.read_text())["values"] for p in EXAMPLES.values())
    key = "ts.tau_cmd_nm.max"
    trial = "baseline-s00-strong-10kg"
    assert a[trial][key] != b[trial][key]


@pytest.mark.slow
@pytest.mark.parametrize("spec", sorted(EXAMPLES))
def test_example_passes_against_its_reference(spec, monkeypatch, capsys):
    """The full default set (13 trials, 2 workers): about 2-6 minutes per example on 2 cores."""
    from exolift.experiments.cli.main import main

    monkeypatch.chdir(ROOT)
    monkeypatch.setenv("PYTHONPATH", str(ROOT))  # the spawned workers import examples.laws
    monkeypatch.setenv("EXOLIFT_PROGRESS", "0")
    rc = main(["regress", "--controller", spec, "--reference", str(EXAMPLES[spec])])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "regress: ok:" in out and "REGRESSED" not in out
