"""Tests for the box catalogue and the box builder (sim/boxes.py)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import mujoco
import numpy as np
import pytest

from exolift.sim.boxes import (
    FLOOR_GAP_M,
    MAX_MASS_SCALE,
    MIN_MASS_SCALE,
    BoxPlacement,
    Catalogue,
    CatalogueError,
    UnknownBoxTypeError,
    UnknownLayoutError,
    add_box,
    default_catalogue_path,
    load_catalogue,
    payload_class,
    plan_contents,
)

_ROOT = Path(__file__).resolve().parents[1]
CATALOGUE = load_catalogue()
TYPE_IDS = list(CATALOGUE.box_types)
LAYOUT_IDS = list(CATALOGUE.layouts)
COMBOS = [(t, lay) for t in TYPE_IDS for lay in LAYOUT_IDS]


def _spec(
    type_id: str,
    layout_id: str,
    *,
    catalogue: Catalogue = CATALOGUE,
    pos_xy: tuple[float, float] = (0.0, 0.0),
    yaw_rad: float = 0.0,
) -> mujoco.MjSpec:
    """Floor plane + one box named 'b', implicitfast, default timestep."""
    spec = mujoco.MjSpec()
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1])
    placement = BoxPlacement(
        name="b", type_id=type_id, layout_id=layout_id, pos_xy=pos_xy, yaw_rad=yaw_rad
    )
    add_box(spec, placement=placement, catalogue=catalogue)
    return spec


def _build(type_id: str, layout_id: str, **kwargs) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """Compile :func:`_spec` and run mj_forward."""
    model = _spec(type_id, layout_id, **kwargs).compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _in_body_frame(data: mujoco.MjData, body_id: int, point: np.ndarray) -> np.ndarray:
    rot = data.xmat[body_id].reshape(3, 3)
    return rot.T @ (np.asarray(point) - data.xpos[body_id])


# --------------------------------------------------------------------------
# catalogue contents
# --------------------------------------------------------------------------


def test_catalogue_box_types_cover_the_required_variety():
    types = list(CATALOGUE.box_types.values())
    assert len(types) >= 8
    for t in types:
        length, width, height = t.size_m
        assert 0.30 <= length <= 0.60 and 0.25 <= width <= 0.40 and 0.20 <= height <= 0.35, t.id
        assert length > width, f"{t.id}: x must be the long axis (handles on the short sides)"
        assert 0.6 <= t.shell_mass_kg <= 1.5, t.id
        assert t.rgba[3] == 1.0 or 0.25 <= t.rgba[3] <= 0.45, t.id
    opaque = [t for t in types if not t.translucent]
    translucent = [t for t in types if t.translucent]
    assert len(opaque) >= 2 and len(translucent) > len(opaque)
    assert {t.handles for t in types} == {True, False}
    assert len({t.size_m for t in types}) == len(types)
    assert len({t.rgba for t in types}) == len(types)
    assert len({t.wall_m for t in types}) >= 2
    assert sum(t.held_out for t in translucent) == 2
    assert sum(t.held_out for t in opaque) == 1


def test_catalogue_layouts_cover_each_payload_class():
    layouts = list(CATALOGUE.layouts.values())
    assert len(layouts) >= 9
    assert {lay.payload_kg for lay in layouts} == {5.0, 10.0, 15.0}
    for payload in (5.0, 10.0, 15.0):
        assert len(CATALOGUE.layouts_for(payload)) >= 3
    kinds = {item.kind for lay in layouts for item in lay.items}
    assert {"plate", "dumbbell"} <= kinds
    for lay in layouts:
        for item in lay.items:
            assert max(item.rgba[:3]) <= 0.3, f"{lay.id}: {item.item_id} should be a dark colour"
            assert -1.0 <= item.x_frac <= 1.0 and -1.0 <= item.y_frac <= 1.0


def test_default_catalogue_path_is_the_repository_asset():
    path = default_catalogue_path()
    assert path.resolve() == (_ROOT / "assets" / "boxes" / "catalogue.toml").resolve()
    assert load_catalogue(path) == CATALOGUE


# --------------------------------------------------------------------------
# building every combination
# --------------------------------------------------------------------------


@pytest.mark.parametrize(("type_id", "layout_id"), COMBOS)
def test_every_combination_builds_with_exact_payload(type_id, layout_id):
    box_type = CATALOGUE.box_type(type_id)
    layout = CATALOGUE.layout(layout_id)
    spec = _spec(type_id, layout_id, yaw_rad=0.4)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    body = model.body("box_b").id
    spec_mass = {g.name: g.mass for g in spec.geoms}

    assert model.body_subtreemass[body] == pytest.approx(layout.payload_kg, abs=1e-9, rel=0)
    shell = [
        g for g in range(model.ngeom) if model.geom_bodyid[g] == body and model.geom_group[g] == 0
    ]
    content = [
        g for g in range(model.ngeom) if model.geom_bodyid[g] == body and model.geom_group[g] == 1
    ]
    shell_mass = math.fsum(spec_mass[model.geom(g).name] for g in shell)
    assert shell_mass == pytest.approx(box_type.shell_mass_kg, abs=1e-9)
    assert all(spec_mass[model.geom(g).name] > 0.0 for g in shell + content)
    assert len(content) >= len(layout.items)

    # scaled masses stay within the allowed factor of the nominal ones
    scale = (layout.payload_kg - box_type.shell_mass_kg) / layout.nominal_mass_kg
    assert MIN_MASS_SCALE <= scale <= MAX_MASS_SCALE
    for placed in plan_contents(box_type=box_type, layout=layout):
        assert placed.mass_kg == pytest.approx(placed.item.mass_kg * scale, rel=1e-12)

    # centre of mass inside the outer extent of the box
    com = _in_body_frame(data, body, data.subtree_com[body])
    half = np.array(box_type.size_m) / 2.0
    assert np.all(np.abs(com) < half), (com, half)

    # bottom face 1 mm above the floor
    bottom = model.geom("box_b_bottom").id
    assert data.geom_xpos[bottom][2] - box_type.wall_m / 2.0 == pytest.approx(FLOOR_GAP_M, abs=1e-9)


@pytest.mark.parametrize(("type_id", "layout_id"), COMBOS)
def test_contents_lie_inside_the_interior_without_interpenetrating(type_id, layout_id):
    box_type = CATALOGUE.box_type(type_id)
    layout = CATALOGUE.layout(layout_id)
    inner_l, inner_w, inner_h = box_type.interior_m
    floor_z = -box_type.size_m[2] / 2.0 + box_type.wall_m
    lo = np.array([-inner_l / 2.0, -inner_w / 2.0, floor_z]) - 1e-9
    hi = np.array([inner_l / 2.0, inner_w / 2.0, floor_z + inner_h]) + 1e-9
    boxes = []
    for placed in plan_contents(box_type=box_type, layout=layout):
        centre = np.array(placed.pos_m)
        ext = np.array(placed.item.extent_m) / 2.0
        assert np.all(centre - ext >= lo) and np.all(centre + ext <= hi), placed
        for other_lo, other_hi in boxes:
            overlap = np.minimum(centre + ext, other_hi) - np.maximum(centre - ext, other_lo)
            assert np.any(overlap <= 1e-6), f"{placed.item.item_id} interpenetrates another item"
        boxes.append((centre - ext, centre + ext))
    # the first item rests on the bottom plate
    first = plan_contents(box_type=box_type, layout=layout)[0]
    assert first.pos_m[2] - first.item.extent_m[2] / 2.0 == pytest.approx(floor_z)
    # the built geoms sit where the plan says
    spec = _spec(type_id, layout_id)
    for i, placed in enumerate(plan_contents(box_type=box_type, layout=layout)):
        suffix = "_bar" if placed.item.kind == "dumbbell" else ""
        geom = spec.geom(f"box_b_item{i}_{placed.item.kind}{suffix}")
        assert np.asarray(geom.pos) == pytest.approx(placed.pos_m, abs=1e-12)


@pytest.mark.parametrize("type_id", TYPE_IDS)
def test_shell_walls_tile_the_outer_box_around_an_open_interior(type_id):
    box_type = CATALOGUE.box_type(type_id)
    length, width, height = box_type.size_m
    inner_l, inner_w, inner_h = box_type.interior_m
    model, _ = _build(type_id, LAYOUT_IDS[0])
    names = ["bottom", "wall_neg_y", "wall_pos_y", "wall_neg_x", "wall_pos_x"]
    lo, hi, volume = np.full(3, np.inf), np.full(3, -np.inf), 0.0
    for name in names:
        g = model.geom(f"box_b_{name}").id
        assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
        assert np.allclose(model.geom_quat[g], [1, 0, 0, 0])
        half, pos = model.geom_size[g], model.geom_pos[g]
        assert min(2.0 * half) == pytest.approx(box_type.wall_m)
        lo, hi = np.minimum(lo, pos - half), np.maximum(hi, pos + half)
        volume += float(np.prod(2.0 * half))
    half_outer = np.array([length, width, height]) / 2.0
    assert lo == pytest.approx(-half_outer) and hi == pytest.approx(half_outer)
    # inside the outer box and with the volume of outer minus interior: no overlaps, no gaps
    assert volume == pytest.approx(length * width * height - inner_l * inner_w * inner_h)


@pytest.mark.parametrize(("type_id", "layout_id"), COMBOS)
def test_dropped_box_settles_upright_on_the_floor(type_id, layout_id):
    box_type = CATALOGUE.box_type(type_id)
    model, data = _build(type_id, layout_id, pos_xy=(0.2, -0.1), yaw_rad=0.3)
    assert model.opt.timestep == pytest.approx(0.002)
    body = model.body("box_b").id
    qadr = model.jnt_qposadr[model.joint("box_b_free").id]
    data.qpos[qadr + 2] += 0.05  # a real drop, 5 cm
    for _ in range(500):
        mujoco.mj_step(model, data)
    assert all(data.warning[i].number == 0 for i in range(len(data.warning)))
    bottom = model.geom("box_b_bottom").id
    assert data.geom_xpos[bottom][2] - box_type.wall_m / 2.0 == pytest.approx(0.0, abs=0.005)
    assert data.xmat[body].reshape(3, 3)[2, 2] > math.cos(math.radians(1.0))
    assert np.linalg.norm(data.qvel[model.jnt_dofadr[model.joint("box_b_free").id] :][:6]) < 0.01
    assert np.allclose(data.xpos[body][:2], (0.2, -0.1), atol=0.005)


def test_shell_collides_and_contents_do_not():
    model, _ = _build("clear_20l", "p10_dumbbell_pair")
    body = model.body("box_b").id
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != body:
            continue
        if model.geom_group[g] == 0:
            assert (model.geom_contype[g], model.geom_conaffinity[g]) == (1, 1)
            assert model.geom_friction[g][0] == 1.0
            assert np.allclose(model.geom_rgba[g], CATALOGUE.box_type("clear_20l").rgba)
        else:
            assert model.geom_group[g] == 1
            assert (model.geom_contype[g], model.geom_conaffinity[g]) == (0, 0)
            assert max(model.geom_rgba[g][:3]) <= 0.3


def test_item_geometry_is_not_scaled():
    layout = CATALOGUE.layout("p05_plates_flat")
    spec = _spec("opaque_yellow_tote", layout.id)
    model = spec.compile()
    plate = layout.items[0]
    gid = model.geom("box_b_item0_plate").id
    assert model.geom_type[gid] == mujoco.mjtGeom.mjGEOM_CYLINDER
    assert model.geom_size[gid][:2] == pytest.approx([plate.radius_m, plate.thickness_m / 2.0])
    # the yellow tote is light: the plates must have been scaled up, not resized
    assert spec.geom("box_b_item0_plate").mass > plate.mass_kg


def test_yaw_rotates_the_long_axis():
    yaw = 0.9
    model, data = _build("clear_45l", "p15_kettlebell_pair", yaw_rad=yaw)
    x_axis = data.xmat[model.body("box_b").id].reshape(3, 3)[:, 0]
    assert x_axis == pytest.approx([math.cos(yaw), math.sin(yaw), 0.0], abs=1e-12)


def test_duplicate_box_name_is_rejected():
    spec = mujoco.MjSpec()
    placement = BoxPlacement(
        name="b", type_id="clear_20l", layout_id="p05_plates_flat", pos_xy=(0, 0)
    )
    add_box(spec, placement=placement, catalogue=CATALOGUE)
    with pytest.raises(ValueError, match="box_b"):
        add_box(spec, placement=placement, catalogue=CATALOGUE)


# --------------------------------------------------------------------------
# handles and sites
# --------------------------------------------------------------------------


@pytest.mark.parametrize("type_id", TYPE_IDS)
def test_handle_sites_are_symmetric_and_on_the_short_sides(type_id):
    box_type = CATALOGUE.box_type(type_id)
    length, width, height = box_type.size_m
    model, data = _build(type_id, "p05_kettlebell_offset", pos_xy=(0.4, 0.3), yaw_rad=1.1)
    body = model.body("box_b").id
    centre = data.site_xpos[model.site("box_b_center").id]
    left = data.site_xpos[model.site("box_b_handle_left").id]
    right = data.site_xpos[model.site("box_b_handle_right").id]

    assert centre == pytest.approx(data.xpos[body], abs=1e-12)
    # mirror images through the vertical axis of the box centre
    assert ((left + right) / 2.0)[:2] == pytest.approx(centre[:2], abs=1e-12)
    assert left[2] == pytest.approx(right[2], abs=1e-12)
    left_b = _in_body_frame(data, body, left)
    right_b = _in_body_frame(data, body, right)
    assert left_b[0] < 0.0 < right_b[0]
    assert left_b[1] == pytest.approx(0.0, abs=1e-12)
    assert right_b == pytest.approx([-left_b[0], left_b[1], left_b[2]], abs=1e-12)
    assert abs(left_b[0]) >= length / 2.0 - box_type.wall_m  # at a short wall or outside it

    bars = [model.geom(f"box_b_handle_{s}_bar") for s in ("left", "right") if box_type.handles]
    if box_type.handles:
        assert abs(left_b[0]) > length / 2.0
        assert left_b[2] + height / 2.0 == pytest.approx(0.75 * height)
        for bar in bars:
            assert bar.contype[0] == 1 and bar.conaffinity[0] == 1
            assert model.geom_size[bar.id][1] * 2.0 < width
        assert _in_body_frame(data, body, data.geom_xpos[bars[0].id]) == pytest.approx(left_b)
    else:
        assert abs(left_b[0]) < length / 2.0
        assert left_b[2] == pytest.approx(height / 2.0)
        names = [model.geom(g).name for g in range(model.ngeom)]
        assert not any("handle" in n for n in names)


# --------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------


def test_unknown_type_error_names_the_known_types():
    with pytest.raises(UnknownBoxTypeError) as info:
        CATALOGUE.box_type("cardboard")
    message = str(info.value)
    assert "'cardboard'" in message and "catalogue.toml" in message
    assert all(t in message for t in TYPE_IDS)
    with pytest.raises(UnknownBoxTypeError):
        add_box(
            mujoco.MjSpec(),
            placement=BoxPlacement(
                name="x", type_id="cardboard", layout_id=LAYOUT_IDS[0], pos_xy=(0, 0)
            ),
            catalogue=CATALOGUE,
        )


def test_unknown_layout_error_names_the_known_layouts():
    with pytest.raises(UnknownLayoutError) as info:
        CATALOGUE.layout("bricks")
    message = str(info.value)
    assert "'bricks'" in message
    assert all(lay in message for lay in LAYOUT_IDS)
    assert isinstance(info.value, ValueError)
    with pytest.raises(UnknownLayoutError):
        add_box(
            mujoco.MjSpec(),
            placement=BoxPlacement(
                name="x", type_id=TYPE_IDS[0], layout_id="bricks", pos_xy=(0, 0)
            ),
            catalogue=CATALOGUE,
        )


_MINI_TYPE = """
[[box_type]]
id = "mini"
size_m = [0.40, 0.30, 0.22]
wall_m = 0.005
shell_mass_kg = 1.0
rgba = [0.9, 0.9, 0.9, 0.3]
handles = true
held_out = false
"""

_MINI_ITEMS = """
[items.plate_2p5]
kind = "plate"
mass_kg = 2.5
radius_m = 0.105
thickness_m = 0.02
rgba = [0.05, 0.05, 0.05, 1.0]

[items.plate_5]
kind = "plate"
mass_kg = 5.0
radius_m = 0.135
thickness_m = 0.026
rgba = [0.05, 0.05, 0.05, 1.0]
"""


def _mini_layout(items: str, payload: float = 5) -> str:
    return f"""
[[layout]]
id = "lay"
payload_kg = {payload}
held_out = false
items = [{items}]
"""


_FLAT_2P5 = '{ item = "plate_2p5", x_frac = 0.0, y_frac = 0.0, orientation = "flat" }'


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "catalogue.toml"
    path.write_text(text)
    return path


def _add(catalogue: Catalogue) -> None:
    add_box(
        mujoco.MjSpec(),
        placement=BoxPlacement(name="m", type_id="mini", layout_id="lay", pos_xy=(0, 0)),
        catalogue=catalogue,
    )


def test_minimal_catalogue_is_valid(tmp_path):
    text = _MINI_TYPE + _MINI_ITEMS + _mini_layout(f"{_FLAT_2P5}, {_FLAT_2P5}")
    catalogue = load_catalogue(_write(tmp_path, text))
    catalogue.validate_combinations()
    model, _ = _build("mini", "lay", catalogue=catalogue)
    assert model.body_subtreemass[model.body("box_b").id] == pytest.approx(5.0, abs=1e-9)


@pytest.mark.parametrize("key", ["shell_mass_kg", "size_m", "handles", "held_out"])
def test_missing_box_type_key_is_a_catalogue_error(tmp_path, key):
    lines = [ln for ln in _MINI_TYPE.splitlines() if not ln.startswith(f"{key} ")]
    text = "\n".join(lines) + _MINI_ITEMS + _mini_layout(_FLAT_2P5)
    with pytest.raises(CatalogueError, match=rf"box_type 'mini': missing key '{key}'"):
        load_catalogue(_write(tmp_path, text))


def test_missing_layout_item_key_is_a_catalogue_error(tmp_path):
    item = '{ item = "plate_2p5", x_frac = 0.0, orientation = "flat" }'
    text = _MINI_TYPE + _MINI_ITEMS + _mini_layout(item)
    with pytest.raises(CatalogueError, match=r"layout 'lay' item 0: missing key 'y_frac'"):
        load_catalogue(_write(tmp_path, text))


@pytest.mark.parametrize(
    ("item", "problem"),
    [
        ('{ item = "brick", x_frac = 0.0, y_frac = 0.0, orientation = "flat" }', "unknown item"),
        ('{ item = "plate_2p5", x_frac = 1.5, y_frac = 0.0, orientation = "flat" }', "x_frac"),
        (
            '{ item = "plate_2p5", x_frac = 0.0, y_frac = 0.0, orientation = "along" }',
            "orientation",
        ),
    ],
)
def test_bad_layout_item_is_a_catalogue_error(tmp_path, item, problem):
    text = _MINI_TYPE + _MINI_ITEMS + _mini_layout(item)
    with pytest.raises(CatalogueError, match=problem):
        load_catalogue(_write(tmp_path, text))


def test_invalid_toml_and_duplicate_ids_are_catalogue_errors(tmp_path):
    with pytest.raises(CatalogueError, match="not valid TOML"):
        load_catalogue(_write(tmp_path, "[[box_type]\nid = "))
    text = _MINI_TYPE + _MINI_TYPE + _MINI_ITEMS + _mini_layout(_FLAT_2P5)
    with pytest.raises(CatalogueError, match="duplicate box_type id 'mini'"):
        load_catalogue(_write(tmp_path, text))


def test_items_that_do_not_fit_are_a_catalogue_error(tmp_path):
    # a 5 kg plate (0.27 m) standing on edge is taller than the 0.215 m interior
    edge = '{ item = "plate_5", x_frac = 0.0, y_frac = 0.0, orientation = "edge" }'
    catalogue = load_catalogue(_write(tmp_path, _MINI_TYPE + _MINI_ITEMS + _mini_layout(edge, 6)))
    with pytest.raises(CatalogueError, match=r"'mini' with layout 'lay'.*does not fit.*height"):
        _add(catalogue)
    with pytest.raises(CatalogueError, match="does not fit"):
        catalogue.validate_combinations()

    # lying flat it is wider (0.27 m) than a 0.25 m wide box's interior
    narrow = _MINI_TYPE.replace("[0.40, 0.30, 0.22]", "[0.40, 0.25, 0.22]")
    flat = edge.replace('"edge"', '"flat"')
    catalogue = load_catalogue(_write(tmp_path, narrow + _MINI_ITEMS + _mini_layout(flat, 6)))
    with pytest.raises(CatalogueError, match=r"'mini' with layout 'lay'.*does not fit.*width"):
        _add(catalogue)


def test_stack_taller_than_the_box_is_a_catalogue_error(tmp_path):
    stack = ", ".join([_FLAT_2P5] * 4)  # 4 x 2.5 kg = 10 kg, 0.08 m: fits 0.22 m box
    ok = load_catalogue(_write(tmp_path, _MINI_TYPE + _MINI_ITEMS + _mini_layout(stack, 11)))
    _add(ok)
    low = _MINI_TYPE.replace("[0.40, 0.30, 0.22]", "[0.40, 0.30, 0.07]")
    bad = load_catalogue(_write(tmp_path, low + _MINI_ITEMS + _mini_layout(stack, 11)))
    with pytest.raises(CatalogueError, match=r"item 3 .*does not fit.*stacked"):
        _add(bad)


@pytest.mark.parametrize(
    ("payload", "ok"),
    [(2.9, False), (3.0, True), (3.5, True), (4.0, True), (4.1, False), (7.5, False)],
)
def test_unachievable_payload_is_a_catalogue_error(tmp_path, payload, ok):
    # one 2.5 kg plate and a 1 kg shell: contents scale = (payload - 1) / 2.5
    text = _MINI_TYPE + _MINI_ITEMS + _mini_layout(_FLAT_2P5, payload)
    catalogue = load_catalogue(_write(tmp_path, text))
    if ok:
        _add(catalogue)
    else:
        with pytest.raises(CatalogueError, match=r"'mini' with layout 'lay'.*not achievable"):
            _add(catalogue)


def test_missing_default_catalogue_says_how_to_fix_it(tmp_path, monkeypatch):
    from exolift import sim

    missing = tmp_path / "assets" / "boxes" / "catalogue.toml"
    monkeypatch.setattr(sim.boxes, "default_catalogue_path", lambda: missing)
    with pytest.raises(FileNotFoundError) as info:
        load_catalogue()
    message = str(info.value)
    assert str(missing) in message and "pip install -e ." in message and "\n" not in message


def test_missing_catalogue_file_names_the_path(tmp_path):
    missing = tmp_path / "nope" / "catalogue.toml"
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))) as info:
        load_catalogue(missing)
    assert "\n" not in str(info.value)


# --------------------------------------------------------------------------
# splits and payload classes
# --------------------------------------------------------------------------


def test_split_is_disjoint_and_covers_every_payload_class():
    train_types, train_layouts = CATALOGUE.split(held_out=False)
    test_types, test_layouts = CATALOGUE.split(held_out=True)
    assert set(train_types).isdisjoint(test_types)
    assert set(train_layouts).isdisjoint(test_layouts)
    assert set(train_types) | set(test_types) == set(TYPE_IDS)
    assert set(train_layouts) | set(test_layouts) == set(LAYOUT_IDS)
    assert all(CATALOGUE.box_type(t).held_out for t in test_types)
    assert not any(CATALOGUE.box_type(t).held_out for t in train_types)
    for ids in (train_types, test_types):
        assert {CATALOGUE.box_type(t).translucent for t in ids} == {True, False}
    for ids in (train_layouts, test_layouts):
        classes = [payload_class(CATALOGUE.layout(lay).payload_kg) for lay in ids]
        assert sorted(set(classes)) == [0, 1, 2]


def test_layouts_for_filters_payload_and_split():
    for payload in (5.0, 10.0, 15.0):
        every = CATALOGUE.layouts_for(payload)
        held = CATALOGUE.layouts_for(payload, held_out=True)
        train = CATALOGUE.layouts_for(payload, held_out=False)
        assert all(CATALOGUE.layout(lay).payload_kg == payload for lay in every)
        assert held and train and sorted(held + train) == sorted(every)
    assert CATALOGUE.layouts_for(7.0) == []


@pytest.mark.parametrize(
    ("payload", "expected"),
    [
        (0.0, 0),
        (5.0, 0),
        (7.4999, 0),
        (7.5, 1),
        (10.0, 1),
        (12.5, 1),
        (12.5001, 2),
        (15.0, 2),
        (40.0, 2),
    ],
)
def test_payload_class_boundaries(payload, expected):
    assert payload_class(payload) == expected


@pytest.mark.parametrize("payload", [-0.1, math.nan, math.inf])
def test_payload_class_rejects_bad_masses(payload):
    with pytest.raises(ValueError):
        payload_class(payload)


def test_translucent_of_reads_the_shells_alpha_and_marks_unknown_types():
    cat = load_catalogue()
    boxes = [
        {"id": "b0", "type": "clear_20l"},
        {"id": "b1", "type": "opaque_yellow_tote"},
        {"id": "b2", "type": "no_such_type"},
        {"type": "clear_20l"},  # no id: not a box record
    ]
    assert cat.translucent_of(boxes) == {"b0": True, "b1": False, "b2": None}
    assert cat.box_type("clear_20l").rgba[3] < 1.0 <= cat.box_type("opaque_yellow_tote").rgba[3]
