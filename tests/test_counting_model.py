"""The counting model's metric scaling, its mass uncertainty and the shipped file (issue 13,
part 3): closed forms and physical laws, no rendering."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from exolift.errors import InvalidInputError
from exolift.perception import counting as cm


def _features(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 40, 16, 16, generator=g), torch.randn(n, 112, 8, 8, generator=g)


def test_cube_scaling_multiplies_the_map_by_the_cube_of_the_box_extent():
    """Same image (features) and same input planes, box extent k doubled: an item's volume,
    and so its mass, is (2)^3 = 8 times larger; the shell term is not scaled."""
    torch.manual_seed(0)
    head = cm.ItemDensityHead(scale="cube").eval()
    s8, s16 = _features(2)
    g_in = torch.tensor([[0.4, 0.3, 1.8], [0.4, 0.3, 1.8]])
    g = torch.tensor([[0.4, 0.3, 1.8], [0.8, 0.6, 1.8]])  # max(w, h) 0.4 -> 0.8 m
    s8[1], s16[1] = s8[0], s16[0]
    with torch.no_grad():
        total, dens, _ = head(s8, s16, g, g_in)
    np.testing.assert_allclose(dens[1].numpy(), 8.0 * dens[0].numpy(), rtol=1e-5)
    shell = float(head.shell_kg.detach())
    assert float(total[1]) - shell == pytest.approx(8.0 * (float(total[0]) - shell), rel=1e-5)
    # the reference extent 0.5 m leaves the map unscaled: k^3 = 1
    ref = cm.ItemDensityHead(scale="none").eval()
    ref.load_state_dict(head.state_dict())
    g_ref = torch.tensor([[0.5, 0.2, 1.8]])
    with torch.no_grad():
        a = head(s8[:1], s16[:1], g_ref)[1]
        b = ref(s8[:1], s16[:1], g_ref)[1]
    np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-6)


def test_unscaled_head_and_unknown_scale():
    torch.manual_seed(0)
    head = cm.ItemDensityHead().eval()  # the first weights' layout: no metric scaling
    assert head.scale == "none"
    s8, s16 = _features(1)
    g = torch.tensor([[0.4, 0.3, 1.8]])
    with torch.no_grad():
        a = head(s8, s16, g)[0]
        b = head(s8, s16, 2 * g, g)[0]  # planes the same: the scale geometry is ignored
    assert float(a) == pytest.approx(float(b))
    with pytest.raises(InvalidInputError, match="scale 'square' unknown"):
        cm.ItemDensityHead(scale="square")


def test_mass_sd_and_probabilities_with_a_relative_term():
    from scipy.stats import norm

    m = np.array([2.0, 7.5, 10.0, 12.5, 16.0])
    sd = cm.mass_sd(m, 0.6, 0.08)
    np.testing.assert_allclose(sd, np.sqrt(0.36 + (0.08 * m) ** 2))
    p = cm.class_probabilities(m, 0.6, 0.08)
    np.testing.assert_allclose(p.sum(1), 1.0)
    # at a limit the two neighbouring classes split evenly whatever the sd
    assert p[1, 0] == pytest.approx(0.5) and p[3, 2] == pytest.approx(0.5)
    s = float(sd[2])
    assert p[2, 1] == pytest.approx(norm.cdf(2.5 / s) - norm.cdf(-2.5 / s))
    # sigma_rel 0 is the constant-sd model of the first weights
    np.testing.assert_allclose(cm.class_probabilities(m, 1.3, 0.0), cm.class_probabilities(m, 1.3))


def test_fit_sigma_recovers_a_known_noise_model():
    rng = np.random.default_rng(4)
    pred = rng.uniform(2.5, 17.5, 6000)
    true = pred + rng.normal(0.0, np.sqrt(0.8**2 + (0.1 * pred) ** 2))
    a, b = cm.fit_sigma(pred, true)
    assert a == pytest.approx(0.8, abs=0.1) and b == pytest.approx(0.1, abs=0.01)
    # constant noise: no relative term
    a, b = cm.fit_sigma(pred, pred + rng.normal(0.0, 1.5, pred.size))
    assert a == pytest.approx(1.5, abs=0.1) and b <= 0.02
    with pytest.raises(InvalidInputError, match="fit_sigma needs >= 2"):
        cm.fit_sigma(np.ones(1), np.ones(1))


def test_training_data_from_several_renders_keeps_scenes_apart(tmp_path):
    for k in range(2):
        np.savez(
            tmp_path / f"d{k}.npz",
            crops=np.zeros((2, 128, 128, 3), np.uint8),
            items=np.zeros((2, 128, 128), np.uint8),
        )
        (tmp_path / f"d{k}.json").write_text(json.dumps([{"scene": 6}, {"scene": 3}]))
    crops, items, metas = cm.load_training_data([tmp_path / "d0", tmp_path / "d1"])
    assert crops.shape[0] == items.shape[0] == len(metas) == 4
    scenes = [m["scene"] for m in metas]
    assert len(set(scenes)) == 4 and [s % 7 for s in scenes] == [6, 3, 6, 3]
    with pytest.raises(InvalidInputError, match="not found; render it first"):
        cm.load_training_data([tmp_path / "missing"])


def test_shipped_counting_files_agree():
    """counting.json names the scaling and noise model of the weights whose sha256 it and
    SHA256SUMS record; the model loads (checksum-verified) and is finite on a crop."""
    from exolift.perception.calibration import _sha
    from exolift.perception.classifier import geom_features
    from exolift.perception.models import default_weights_dir

    folder = default_weights_dir()
    meta = json.loads((folder / cm.COUNTING_META).read_text())
    digest = _sha(folder / cm.COUNTING_WEIGHTS)
    assert meta["weights_sha256"] == digest
    assert f"{digest}  {cm.COUNTING_WEIGHTS}" in (folder / "SHA256SUMS").read_text()
    assert meta.get("scale", "none") in cm.SCALES and meta["sigma_kg"] > 0
    model = cm.CountingModel(folder)
    assert model.head.scale == meta.get("scale", "none")
    # the shipped (second) weights: cube scaling and the fitted two-term noise model, as trained
    assert meta["scale"] == meta["metrics"]["scale"] == "cube"
    assert meta["sigma_kg"] == meta["metrics"]["sigma_kg"] == model.sigma_kg
    assert meta["sigma_rel"] == meta["metrics"]["sigma_rel"] == model.sigma_rel > 0
    crop = np.full((1, 128, 128, 3), 128, np.uint8)
    mass, prob = model.predict(crop, geom_features([0.45], [0.3], [1.9]))
    assert np.isfinite(mass).all() and prob.sum() == pytest.approx(1.0)
