"""Procedural box contents (sim.boxes.generate_layout) and the dataset's generated, randomised
and loop-like views (perception.dataset)."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from exolift.errors import InvalidInputError  # noqa: E402
from exolift.sim.boxes import (  # noqa: E402
    GENERATED_PAYLOAD_RANGE_KG,
    GENERATED_TEST_RANGE,
    GENERATED_TRAIN_RANGE,
    ITEM_DENSITY_RANGE_KG_M3,
    BoxPlacement,
    CatalogueError,
    add_box,
    generate_layout,
    load_catalogue,
    plan_contents,
)

CAT = load_catalogue()
TYPES = list(CAT.box_types)


def _volume(item) -> float:
    r = item.radius_m
    if item.kind == "plate":
        return math.pi * r**2 * item.thickness_m
    if item.kind == "kettlebell":
        return 4.0 / 3.0 * math.pi * r**3
    return 2.0 * math.pi * r**2 * item.thickness_m + math.pi * item.bar_radius_m**2 * (
        item.length_m - 2.0 * item.thickness_m
    )


def test_same_index_same_layout_and_other_indices_differ():
    bt = CAT.box_type("clear_20l")
    assert generate_layout(7, bt) == generate_layout(7, bt)
    assert generate_layout(7, bt) != generate_layout(8, bt)


def test_train_and_test_ranges_are_disjoint_and_flag_held_out():
    assert GENERATED_TRAIN_RANGE[1] <= GENERATED_TEST_RANGE[0]
    bt = CAT.box_type("clear_45l")
    assert not generate_layout(GENERATED_TRAIN_RANGE[1] - 1, bt).held_out
    assert generate_layout(GENERATED_TEST_RANGE[0], bt).held_out


@pytest.mark.parametrize("type_id", TYPES)
def test_generated_layouts_fit_and_weigh_exactly_the_payload(type_id):
    bt = CAT.box_type(type_id)
    il, iw, _ = bt.interior_m
    floor_z = -bt.size_m[2] / 2 + bt.wall_m
    for k in range(40):
        lay = generate_layout(k, bt)
        lo, hi = GENERATED_PAYLOAD_RANGE_KG
        assert lo - 1e-9 <= lay.payload_kg <= hi + 1e-9
        placed = plan_contents(box_type=bt, layout=lay)  # raises if it does not fit
        # item masses are exact (no scaling): shell + contents == payload
        assert math.fsum(p.mass_kg for p in placed) + bt.shell_mass_kg == pytest.approx(
            lay.payload_kg, abs=1e-12
        )
        for p in placed:
            assert p.mass_kg == pytest.approx(p.item.mass_kg, rel=1e-12)
            dx, dy, dz = p.item.extent_m
            x, y, z = p.pos_m
            assert abs(x) + dx / 2 <= il / 2 + 1e-9 and abs(y) + dy / 2 <= iw / 2 + 1e-9
            assert z - dz / 2 >= floor_z - 1e-9 and z + dz / 2 <= bt.size_m[2] / 2 + 1e-9


def test_item_sizes_follow_their_masses():
    """Plates and kettlebells are sized from the mass at a density in the stated range; the
    dumbbell's closed-form volume (ends + bar between them) too."""
    lo, hi = ITEM_DENSITY_RANGE_KG_M3
    seen = set()
    for k in range(200):
        for item in generate_layout(k, CAT.box_type("clear_wide_60l")).items:
            rho = item.mass_kg / _volume(item)
            seen.add(item.kind)
            tol = 1e-6
            assert lo * (1 - tol) <= rho <= hi * (1 + tol), (item.kind, rho)
    assert seen == {"plate", "dumbbell", "kettlebell"}


def test_masses_cover_the_classes_and_crowd_the_class_limits():
    from exolift.vocabulary import payload_class

    masses = np.array(
        [generate_layout(k, CAT.box_type(TYPES[k % len(TYPES)])).payload_kg for k in range(900)]
    )
    counts = np.bincount([payload_class(m) for m in masses], minlength=3)
    assert counts.min() > 150
    near = np.minimum(abs(masses - 7.5), abs(masses - 12.5)) <= 1.0
    # half drawn in the bands, and the uniform half puts 4 of its 15 kg there: 0.633
    p = 0.5 + 0.5 * 4.0 / 15.0
    sd = math.sqrt(p * (1 - p) / len(masses))
    assert abs(near.mean() - p) < 4 * sd


def test_a_built_generated_box_weighs_its_payload():
    bt = CAT.box_type("smoke_tall_25l")
    lay = generate_layout(GENERATED_TEST_RANGE[0] + 5, bt)
    cat = CAT.extended(layouts={lay.id: lay})
    spec = mujoco.MjSpec()
    add_box(
        spec,
        placement=BoxPlacement(name="g", type_id=bt.id, layout_id=lay.id, pos_xy=(0.0, 0.0)),
        catalogue=cat,
    )
    model = spec.compile()
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "box_g")
    assert model.body_mass[bid] == pytest.approx(lay.payload_kg, abs=1e-9)
    n_items = sum(
        model.geom_bodyid[g] == bid and model.geom_group[g] == 1 for g in range(model.ngeom)
    )
    assert n_items >= len(lay.items)  # a dumbbell is three geoms


def test_bad_inputs_are_refused():
    bt = CAT.box_type("clear_20l")
    for bad in (-1, 1.5, True):
        with pytest.raises(InvalidInputError, match="index"):
            generate_layout(bad, bt)
    with pytest.raises(InvalidInputError, match="total_kg"):
        generate_layout(0, bt, total_kg=bt.shell_mass_kg + 0.1)
    with pytest.raises(CatalogueError, match="already"):
        CAT.extended(layouts={"p05_plates_flat": CAT.layout("p05_plates_flat")})


def test_total_kg_is_honoured_near_a_class_limit():
    bt = CAT.box_type("clear_blue_30l")
    for total in (7.45, 7.55, 12.45, 12.55):
        assert generate_layout(3, bt, total_kg=total).payload_kg == pytest.approx(total, abs=1e-12)


# -- the dataset -------------------------------------------------------------------------------


def test_generated_randomised_views_are_labelled_per_item():
    from exolift.perception.dataset import DatasetConfig, render_split

    cfg = DatasetConfig(
        n_train=0,
        n_test=2,
        n_test_close=4,
        views_per_scene=2,
        seed=4,
        layouts="generated",
        randomize=True,
        arms_prob=1.0,
    )
    res = render_split(cfg, "test", 2)
    metas = res["crop_meta"] + [b for lab in res["labels"] for b in lab["boxes"]]
    assert metas
    test_types = set(CAT.split(held_out=True)[0])
    for m in metas:
        assert m["generated"] and m["type_id"] in test_types
        index = int(m["layout_id"][3:].split("_")[0])
        assert GENERATED_TEST_RANGE[0] <= index < GENERATED_TEST_RANGE[1]
        shell = CAT.box_type(m["type_id"]).shell_mass_kg
        assert math.fsum(i["mass_kg"] for i in m["items"]) + shell == pytest.approx(m["mass_kg"])
        assert m["translucent"] == (m["shell_rgba"][3] < 1.0)
        assert m["translucent"] == CAT.box_type(m["type_id"]).translucent  # tint keeps it
    # same seed, same views
    again = render_split(cfg, "test", 2)
    assert np.array_equal(res["crops"], again["crops"])


def test_arms_are_placed_in_front_of_the_camera_or_hidden():
    from exolift.perception.dataset import _ARM_HIDDEN, _place_arms, rig_spec

    model = rig_spec(boxes=[], arms=True).compile()
    data = mujoco.MjData(model)
    ids = {
        s: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"wearer/arm_{s}")
        for s in ("right", "left")
    }
    rng = np.random.default_rng(0)
    for _ in range(20):
        _place_arms(model, data, ids, rng, True)
        mujoco.mj_forward(model, data)
        hand = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "wearer/hand_right")
        rig = data.xpos[model.body_parentid[ids["right"]]]
        # the right hand is ahead of and below the camera mount
        assert data.geom_xpos[hand][0] - rig[0] > 0.0 and data.geom_xpos[hand][2] < rig[2]
    _place_arms(model, data, ids, rng, False)
    for bid in ids.values():
        assert tuple(model.body_pos[bid]) == _ARM_HIDDEN


def test_dataset_options_are_checked_at_the_door(tmp_path, capsys):
    from exolift.experiments.cli import main
    from exolift.perception.dataset import DatasetConfig, DatasetError

    with pytest.raises(DatasetError, match="layouts"):
        DatasetConfig(layouts="random")
    with pytest.raises(DatasetError, match="arms_prob"):
        DatasetConfig(arms_prob=1.5)
    for extra, needle in (
        (["--arms-prob", "2"], "--arms-prob"),
        (["--crop-size", "8"], "--crop-size"),
    ):
        out = tmp_path / "d"
        assert main(["perception", "dataset", "--out", str(out), *extra]) == 2
        err = capsys.readouterr().err
        assert needle in err and len(err.strip().splitlines()) == 1
        assert not out.exists()
