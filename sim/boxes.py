"""Box catalogue and box builder for the lifting scenes.

A *box* is one :class:`BoxType` (an open-top storage box: bottom plate, four
walls, optional side handle bars) filled with one :class:`ContentLayout` (gym
plates, dumbbells, kettlebells). Both come from ``assets/boxes/catalogue.toml``
(see ``assets/boxes/README.md``).

The total mass of a built box (shell + contents) equals the layout's
``payload_kg`` exactly: the nominal item masses are scaled by a common factor
``(payload_kg - shell_mass_kg) / sum(nominal)`` that must lie in
[:data:`MIN_MASS_SCALE`, :data:`MAX_MASS_SCALE`]; the item geometry is not
scaled.

Box frame (the frame of the body added by :func:`add_box`): origin at the
geometric centre of the outer box, x along the length (the short walls and
the handles are at +-x), y along the width, z up. The ``handle_left`` site is
at -x, ``handle_right`` at +x.

Units: metres, kilograms, radians.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from exolift.errors import ExoliftError, InvalidInputError, MissingFileError
from exolift.sim.paths import asset_location
from exolift.vocabulary import payload_class  # noqa: F401  (re-exported: part of the box API)

__all__ = [
    "CATALOGUE_RELPATH",
    "FLOOR_GAP_M",
    "HANDLE_HEIGHT_FRAC",
    "MAX_MASS_SCALE",
    "MIN_MASS_SCALE",
    "BoxPlacement",
    "BoxType",
    "Catalogue",
    "CatalogueError",
    "ContentItem",
    "ContentLayout",
    "PlacedItem",
    "UnknownBoxTypeError",
    "UnknownLayoutError",
    "add_box",
    "GENERATED_TEST_RANGE",
    "GENERATED_TRAIN_RANGE",
    "default_catalogue_path",
    "generate_layout",
    "load_catalogue",
    "payload_class",
    "plan_contents",
]

CATALOGUE_RELPATH = "assets/boxes/catalogue.toml"
"""Path of the default catalogue relative to the repository root."""

MIN_MASS_SCALE = 0.8
"""Smallest allowed factor between scaled and nominal content masses."""

MAX_MASS_SCALE = 1.2
"""Largest allowed factor between scaled and nominal content masses."""

FLOOR_GAP_M = 0.001
"""Gap between the floor (z = 0) and the bottom face of a freshly added box, m."""

HANDLE_HEIGHT_FRAC = 0.75
"""Height of the handle bars above the bottom face, as a fraction of the box height."""

HANDLE_OFFSET_M = 0.035
"""Distance from the outer face of a short wall to the handle bar axis, m."""

HANDLE_RADIUS_M = 0.012
"""Radius of a handle bar, m."""

HANDLE_MAX_LENGTH_M = 0.14
"""Length of a handle bar (cylindrical part), m; shorter on narrow boxes."""

HANDLE_STANDOFF_HALF_M = (0.006, 0.010)
"""Half width (y) and half height (z) of the standoffs holding a handle bar, m."""

SHELL_FRICTION = (1.0, 0.005, 0.0001)
"""Sliding, torsional and rolling friction of the shell geoms."""

CONTENT_GROUP = 1
"""Geom group of content items (the shell is group 0)."""

_EPS = 1e-9

_ORIENTATIONS: dict[str, tuple[str, ...]] = {
    "plate": ("flat", "edge"),
    "dumbbell": ("along", "across"),
    "kettlebell": ("upright",),
}

_SQRT_HALF = math.sqrt(0.5)
# Quaternions (w, x, y, z) turning a geom's local z axis onto the box axes.
_QUAT_Z_TO_X = (_SQRT_HALF, 0.0, _SQRT_HALF, 0.0)
_QUAT_Z_TO_Y = (_SQRT_HALF, -_SQRT_HALF, 0.0, 0.0)
_QUAT_IDENTITY = (1.0, 0.0, 0.0, 0.0)


class UnknownBoxTypeError(ExoliftError, ValueError):
    """A box type id that the catalogue does not define."""


class UnknownLayoutError(ExoliftError, ValueError):
    """A content layout id that the catalogue does not define."""


class CatalogueError(ExoliftError, ValueError):
    """A malformed catalogue or a box type/layout combination that cannot be built."""


@dataclass(frozen=True)
class BoxType:
    """An open-top storage box shell.

    Attributes:
        id: Catalogue id.
        size_m: Outer length (x), width (y) and height (z), m.
        wall_m: Thickness of the bottom plate and of the walls, m.
        shell_mass_kg: Mass of the empty box including handles, kg.
        rgba: Shell colour, each in [0, 1]; alpha < 1 means translucent.
        handles: Whether the box has two handle bars outside its short walls.
        held_out: Whether the type is reserved for evaluation.
    """

    id: str
    size_m: tuple[float, float, float]
    wall_m: float
    shell_mass_kg: float
    rgba: tuple[float, float, float, float]
    handles: bool
    held_out: bool

    @property
    def translucent(self) -> bool:
        """Whether the shell is see-through (alpha < 1)."""
        return self.rgba[3] < 1.0

    @property
    def interior_m(self) -> tuple[float, float, float]:
        """Inner length, width and height (bottom plate to rim), m."""
        length, width, height = self.size_m
        t = self.wall_m
        return (length - 2.0 * t, width - 2.0 * t, height - t)


@dataclass(frozen=True)
class ContentItem:
    """One content item of a layout, with its nominal mass and placement.

    Attributes:
        kind: ``"plate"``, ``"dumbbell"`` or ``"kettlebell"``.
        item_id: Id of the item definition in the catalogue's ``[items]`` table.
        mass_kg: Nominal mass, kg (scaled when a box is built).
        x_frac: Position of the item centre along the box length as a fraction
            of its free travel in the interior, in [-1, 1] (+-1: touching the
            short wall at +-x).
        y_frac: Same along the box width, in [-1, 1].
        orientation: Plate ``"flat"`` (face down) or ``"edge"`` (standing on its
            rim, face normal along x); dumbbell ``"along"`` (bar along x) or
            ``"across"`` (bar along y); kettlebell ``"upright"``.
        rgba: Colour, each in [0, 1].
        radius_m: Plate radius, dumbbell end-cylinder radius, or kettlebell
            sphere radius, m.
        thickness_m: Plate thickness or length of one dumbbell end cylinder, m
            (0 for kettlebells).
        length_m: Dumbbell length end to end, m (0 for other kinds).
        bar_radius_m: Dumbbell handle radius, m (0 for other kinds).
    """

    kind: str
    item_id: str
    mass_kg: float
    x_frac: float
    y_frac: float
    orientation: str
    rgba: tuple[float, float, float, float]
    radius_m: float
    thickness_m: float = 0.0
    length_m: float = 0.0
    bar_radius_m: float = 0.0

    @property
    def extent_m(self) -> tuple[float, float, float]:
        """Full size of the item's axis-aligned bounding box in the box frame, m."""
        r = self.radius_m
        if self.kind == "plate":
            if self.orientation == "flat":
                return (2.0 * r, 2.0 * r, self.thickness_m)
            return (self.thickness_m, 2.0 * r, 2.0 * r)
        if self.kind == "dumbbell":
            if self.orientation == "along":
                return (self.length_m, 2.0 * r, 2.0 * r)
            return (2.0 * r, self.length_m, 2.0 * r)
        return (2.0 * r, 2.0 * r, 2.0 * r)


@dataclass(frozen=True)
class ContentLayout:
    """A set of content items for one payload.

    Attributes:
        id: Catalogue id.
        payload_kg: Total mass of a box filled with this layout (shell included), kg.
        held_out: Whether the layout is reserved for evaluation.
        items: The items, in stacking order.
    """

    id: str
    payload_kg: float
    held_out: bool
    items: tuple[ContentItem, ...]

    @property
    def nominal_mass_kg(self) -> float:
        """Sum of the nominal item masses, kg."""
        return math.fsum(item.mass_kg for item in self.items)


@dataclass(frozen=True)
class PlacedItem:
    """A content item resolved for one box type: scaled mass and position.

    Attributes:
        item: The layout's item.
        mass_kg: Scaled mass, kg.
        pos_m: Centre of the item's bounding box in the box frame, m.
    """

    item: ContentItem
    mass_kg: float
    pos_m: tuple[float, float, float]


@dataclass(frozen=True)
class Catalogue:
    """Box types and content layouts, keyed by id (in catalogue order).

    Attributes:
        box_types: Box types by id.
        layouts: Content layouts by id.
        source: File the catalogue was read from (``None`` if built in code).
    """

    box_types: dict[str, BoxType]
    layouts: dict[str, ContentLayout]
    source: Path | None = None

    def box_type(self, type_id: str) -> BoxType:
        """Return a box type.

        Args:
            type_id: Box type id.

        Returns:
            The box type.

        Raises:
            UnknownBoxTypeError: If the catalogue has no such type.
        """
        try:
            return self.box_types[type_id]
        except KeyError:
            raise UnknownBoxTypeError(
                f"unknown box type {type_id!r}; known types: {', '.join(self.box_types)} "
                f"(see {self._source_hint()})"
            ) from None

    def layout(self, layout_id: str) -> ContentLayout:
        """Return a content layout.

        Args:
            layout_id: Layout id.

        Returns:
            The layout.

        Raises:
            UnknownLayoutError: If the catalogue has no such layout.
        """
        try:
            return self.layouts[layout_id]
        except KeyError:
            raise UnknownLayoutError(
                f"unknown layout {layout_id!r}; known layouts: {', '.join(self.layouts)} "
                f"(see {self._source_hint()})"
            ) from None

    def translucent_of(self, boxes) -> dict[str, bool | None]:
        """Box id -> whether its shell is translucent, for box records with ``id`` and
        ``type`` (a trial summary's ``boxes``); None where the type is not in the catalogue."""
        return {
            str(b["id"]): self.box_types[b["type"]].translucent
            if b.get("type") in self.box_types
            else None
            for b in boxes
            if "id" in b
        }

    def split(self, *, held_out: bool) -> tuple[list[str], list[str]]:
        """Return the ids of the held-out or of the training types and layouts.

        Args:
            held_out: ``True`` for the evaluation split, ``False`` for training.

        Returns:
            ``(type_ids, layout_ids)`` in catalogue order.
        """
        types = [t.id for t in self.box_types.values() if t.held_out == held_out]
        layouts = [lay.id for lay in self.layouts.values() if lay.held_out == held_out]
        return types, layouts

    def layouts_for(self, payload_kg: float, *, held_out: bool | None = None) -> list[str]:
        """Return the ids of the layouts with a given payload.

        Args:
            payload_kg: Total box mass, kg (compared to within 1e-9 kg).
            held_out: If given, only layouts of that split.

        Returns:
            Layout ids in catalogue order (possibly empty).
        """
        return [
            lay.id
            for lay in self.layouts.values()
            if abs(lay.payload_kg - payload_kg) <= _EPS
            and (held_out is None or lay.held_out == held_out)
        ]

    def validate_combinations(self) -> None:
        """Check that every box type can be filled with every layout.

        Raises:
            CatalogueError: For the first combination whose items do not fit or
                whose payload is not reachable (see :func:`plan_contents`).
        """
        for box_type in self.box_types.values():
            for layout in self.layouts.values():
                plan_contents(box_type=box_type, layout=layout)

    def extended(
        self,
        *,
        box_types: Mapping[str, BoxType] | None = None,
        layouts: Mapping[str, ContentLayout] | None = None,
    ) -> Catalogue:
        """A copy with more box types and/or layouts (e.g. generated ones); ids must be new.

        Raises:
            CatalogueError: If an added id is already defined.
        """
        new_types, new_layouts = dict(box_types or {}), dict(layouts or {})
        for kind, old, new in (
            ("box type", self.box_types, new_types),
            ("layout", self.layouts, new_layouts),
        ):
            taken = sorted(set(old) & set(new))
            if taken:
                raise CatalogueError(
                    f"{kind} id {taken[0]!r} is already in the catalogue; pick a new id"
                )
        return Catalogue(
            box_types={**self.box_types, **new_types},
            layouts={**self.layouts, **new_layouts},
            source=self.source,
        )

    def _source_hint(self) -> str:
        return str(self.source) if self.source is not None else CATALOGUE_RELPATH


@dataclass(frozen=True)
class BoxPlacement:
    """Where to put one box in a scene.

    Attributes:
        name: Unique name; MuJoCo names get the prefix ``box_<name>``.
        type_id: Box type id.
        layout_id: Content layout id.
        pos_xy: Position of the box centre on the floor, m.
        yaw_rad: Rotation about the vertical axis, rad.
    """

    name: str
    type_id: str
    layout_id: str
    pos_xy: tuple[float, float]
    yaw_rad: float = 0.0


def default_catalogue_path() -> Path:
    """Return the path of the packaged catalogue (which may not exist).

    Returns:
        ``boxes/catalogue.toml`` of the ``exolift.assets`` package data.
    """
    return asset_location("boxes", "catalogue.toml")


def load_catalogue(path: str | Path | None = None) -> Catalogue:
    """Read and check a box catalogue.

    Only the file's structure is checked here; use
    :meth:`Catalogue.validate_combinations` to check every type/layout pair.

    Args:
        path: TOML file; default: the packaged ``assets/boxes/catalogue.toml``.

    Returns:
        The catalogue.

    Raises:
        FileNotFoundError: If the file does not exist.
        CatalogueError: If the file is not valid TOML or is malformed.
    """
    file = default_catalogue_path() if path is None else Path(path)
    if not file.is_file():
        fix = (
            "reinstall exolift (pip install -e .) so that the assets are present"
            if path is None
            else "pass the path of an existing catalogue"
        )
        raise MissingFileError(f"box catalogue not found at {file}; {fix}")
    try:
        with file.open("rb") as fh:
            raw = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise CatalogueError(f"{file}: not valid TOML: {exc}") from exc
    try:
        return _parse_catalogue(raw, source=file)
    except CatalogueError as exc:
        raise CatalogueError(f"{file}: {exc}") from None


def plan_contents(*, box_type: BoxType, layout: ContentLayout) -> tuple[PlacedItem, ...]:
    """Resolve a layout inside a box type: scaled masses and item positions.

    Each item is placed at its fractions of the free travel, resting on the
    bottom plate or, where its footprint overlaps an earlier item, on top of
    the highest such item.

    Args:
        box_type: The box.
        layout: The contents.

    Returns:
        The placed items, in layout order; their masses sum to
        ``layout.payload_kg - box_type.shell_mass_kg``.

    Raises:
        CatalogueError: If the mass scale factor is outside
            [MIN_MASS_SCALE, MAX_MASS_SCALE] or an item does not fit inside the
            interior (the message names the box type and the layout).
    """
    where = f"box type {box_type.id!r} with layout {layout.id!r}"
    target = layout.payload_kg - box_type.shell_mass_kg
    nominal = layout.nominal_mass_kg
    scale = target / nominal if nominal > 0.0 else math.inf
    if not MIN_MASS_SCALE - _EPS <= scale <= MAX_MASS_SCALE + _EPS:
        raise CatalogueError(
            f"{where}: payload {layout.payload_kg:g} kg not achievable: contents must weigh "
            f"{target:g} kg (payload - shell {box_type.shell_mass_kg:g} kg) but the items "
            f"weigh {nominal:g} kg nominally, a mass scale of {scale:.3f} outside "
            f"[{MIN_MASS_SCALE}, {MAX_MASS_SCALE}]"
        )

    inner_l, inner_w, inner_h = box_type.interior_m
    floor_z = -box_type.size_m[2] / 2.0 + box_type.wall_m
    rim_z = box_type.size_m[2] / 2.0
    placed: list[PlacedItem] = []
    boxes: list[tuple[float, float, float, float, float]] = []  # x0, x1, y0, y1, top
    for index, item in enumerate(layout.items):
        dx, dy, dz = item.extent_m
        label = f"item {index} ({item.item_id}, {item.orientation})"
        for axis, size, room in (("length", dx, inner_l), ("width", dy, inner_w)):
            if size > room + _EPS:
                raise CatalogueError(
                    f"{where}: {label} does not fit: {size:.3f} m across the box {axis}, "
                    f"interior is {room:.3f} m"
                )
        x = item.x_frac * (inner_l - dx) / 2.0
        y = item.y_frac * (inner_w - dy) / 2.0
        x0, x1, y0, y1 = x - dx / 2.0, x + dx / 2.0, y - dy / 2.0, y + dy / 2.0
        base = floor_z
        for bx0, bx1, by0, by1, top in boxes:
            overlaps = min(x1, bx1) - max(x0, bx0) > 1e-6 and min(y1, by1) - max(y0, by0) > 1e-6
            if overlaps:
                base = max(base, top)
        top = base + dz
        if top > rim_z + _EPS:
            raise CatalogueError(
                f"{where}: {label} does not fit: its top is {top - floor_z:.3f} m above the "
                f"bottom plate (stacked on earlier items), interior height is {inner_h:.3f} m"
            )
        boxes.append((x0, x1, y0, y1, top))
        placed.append(
            PlacedItem(item=item, mass_kg=item.mass_kg * scale, pos_m=(x, y, base + dz / 2))
        )
    return tuple(placed)


def add_box(spec: mujoco.MjSpec, *, placement: BoxPlacement, catalogue: Catalogue) -> None:
    """Add a filled box as a free body to ``spec.worldbody``.

    Adds body ``box_<name>`` with free joint ``box_<name>_free``, its bottom
    face ``FLOOR_GAP_M`` above z = 0, rotated by ``placement.yaw_rad``. Shell
    geoms (group 0, contype = conaffinity = 1, friction 1) and content geoms
    (group 1, no collisions) all carry explicit masses, so the body's mass is
    exactly the layout's payload. Sites: ``box_<name>_center`` (geometric
    centre), ``box_<name>_handle_left`` / ``_handle_right`` (on the handle bars
    at -x / +x, or at the top edge of the short walls if the type has no
    handles).

    Args:
        spec: Spec to add to.
        placement: Name, type, layout and pose of the box.
        catalogue: Catalogue holding the type and layout.

    Raises:
        UnknownBoxTypeError: If the type id is unknown.
        UnknownLayoutError: If the layout id is unknown.
        CatalogueError: If the contents cannot be built in this type
            (see :func:`plan_contents`).
        ValueError: If the name is empty, contains whitespace, or is taken.
    """
    name = placement.name
    if not name or any(ch.isspace() for ch in name):
        raise InvalidInputError(f"box name must be non-empty without whitespace, got {name!r}")
    prefix = f"box_{name}"
    if spec.body(prefix) is not None:
        raise InvalidInputError(f"spec already has a body named {prefix!r}")
    box_type = catalogue.box_type(placement.type_id)
    layout = catalogue.layout(placement.layout_id)
    placed = plan_contents(box_type=box_type, layout=layout)

    length, width, height = box_type.size_m
    half_yaw = placement.yaw_rad / 2.0
    body = spec.worldbody.add_body(
        name=prefix,
        pos=[float(placement.pos_xy[0]), float(placement.pos_xy[1]), height / 2.0 + FLOOR_GAP_M],
        quat=[math.cos(half_yaw), 0.0, 0.0, math.sin(half_yaw)],
    )
    body.add_freejoint(name=f"{prefix}_free")

    _add_shell(body, prefix=prefix, box_type=box_type)
    for index, item in enumerate(placed):
        _add_item(body, name=f"{prefix}_item{index}_{item.item.kind}", placed=item)

    body.add_site(name=f"{prefix}_center", pos=[0.0, 0.0, 0.0], size=[0.01, 0.0, 0.0], group=3)
    if box_type.handles:
        site_x = length / 2.0 + HANDLE_OFFSET_M
        site_z = HANDLE_HEIGHT_FRAC * height - height / 2.0
    else:
        site_x = length / 2.0 - box_type.wall_m / 2.0
        site_z = height / 2.0
    for side, sign in (("left", -1.0), ("right", 1.0)):
        body.add_site(
            name=f"{prefix}_handle_{side}",
            pos=[sign * site_x, 0.0, site_z],
            size=[0.01, 0.0, 0.0],
            group=3,
        )


# --------------------------------------------------------------------------
# geometry helpers
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class _GeomSpec:
    name: str
    type: mujoco.mjtGeom
    size: tuple[float, float, float]
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    volume: float


def _box(name: str, half: tuple[float, float, float], pos: tuple[float, float, float]) -> _GeomSpec:
    return _GeomSpec(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=half,
        pos=pos,
        quat=_QUAT_IDENTITY,
        volume=8.0 * half[0] * half[1] * half[2],
    )


def _cylinder(
    name: str,
    radius: float,
    half_len: float,
    pos: tuple[float, float, float],
    quat: tuple[float, float, float, float],
) -> _GeomSpec:
    return _GeomSpec(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=(radius, half_len, 0.0),
        pos=pos,
        quat=quat,
        volume=math.pi * radius**2 * 2.0 * half_len,
    )


def _capsule(
    name: str,
    radius: float,
    half_len: float,
    pos: tuple[float, float, float],
    quat: tuple[float, float, float, float],
) -> _GeomSpec:
    return _GeomSpec(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        size=(radius, half_len, 0.0),
        pos=pos,
        quat=quat,
        volume=math.pi * radius**2 * 2.0 * half_len + 4.0 / 3.0 * math.pi * radius**3,
    )


def _shell_geoms(prefix: str, box_type: BoxType) -> list[_GeomSpec]:
    length, width, height = box_type.size_m
    t = box_type.wall_m
    hl, hw, hh = length / 2.0, width / 2.0, height / 2.0
    wall_hh = (height - t) / 2.0
    wall_z = -hh + t + wall_hh
    geoms = [
        _box(f"{prefix}_bottom", (hl, hw, t / 2.0), (0.0, 0.0, -hh + t / 2.0)),
        # long walls (full length) at +-y, short walls between them at +-x
        _box(f"{prefix}_wall_neg_y", (hl, t / 2.0, wall_hh), (0.0, -hw + t / 2.0, wall_z)),
        _box(f"{prefix}_wall_pos_y", (hl, t / 2.0, wall_hh), (0.0, hw - t / 2.0, wall_z)),
        _box(f"{prefix}_wall_neg_x", (t / 2.0, hw - t, wall_hh), (-hl + t / 2.0, 0.0, wall_z)),
        _box(f"{prefix}_wall_pos_x", (t / 2.0, hw - t, wall_hh), (hl - t / 2.0, 0.0, wall_z)),
    ]
    if box_type.handles:
        bar_half = min(HANDLE_MAX_LENGTH_M, width - 2.0 * HANDLE_OFFSET_M) / 2.0
        z = HANDLE_HEIGHT_FRAC * height - hh
        so_hy, so_hz = HANDLE_STANDOFF_HALF_M
        so_hx = HANDLE_OFFSET_M / 2.0
        for side, sign in (("left", -1.0), ("right", 1.0)):
            x_bar = sign * (hl + HANDLE_OFFSET_M)
            geoms.append(
                _capsule(
                    f"{prefix}_handle_{side}_bar",
                    HANDLE_RADIUS_M,
                    bar_half,
                    (x_bar, 0.0, z),
                    _QUAT_Z_TO_Y,
                )
            )
            for end, y_sign in (("a", -1.0), ("b", 1.0)):
                geoms.append(
                    _box(
                        f"{prefix}_handle_{side}_standoff_{end}",
                        (so_hx, so_hy, so_hz),
                        (sign * (hl + so_hx), y_sign * (bar_half + so_hy), z),
                    )
                )
    return geoms


def _item_geoms(name: str, placed: PlacedItem) -> list[_GeomSpec]:
    item = placed.item
    pos = placed.pos_m
    if item.kind == "plate":
        quat = _QUAT_IDENTITY if item.orientation == "flat" else _QUAT_Z_TO_X
        return [_cylinder(name, item.radius_m, item.thickness_m / 2.0, pos, quat)]
    if item.kind == "dumbbell":
        axis = np.array([1.0, 0.0, 0.0] if item.orientation == "along" else [0.0, 1.0, 0.0])
        quat = _QUAT_Z_TO_X if item.orientation == "along" else _QUAT_Z_TO_Y
        centre = np.array(pos)
        end_offset = item.length_m / 2.0 - item.thickness_m / 2.0
        bar_half = item.length_m / 2.0 - item.thickness_m
        geoms = [_capsule(f"{name}_bar", item.bar_radius_m, bar_half, pos, quat)]
        for end, sign in (("a", -1.0), ("b", 1.0)):
            ex, ey, ez = (float(v) for v in centre + sign * end_offset * axis)
            end_pos = (ex, ey, ez)
            geoms.append(
                _cylinder(f"{name}_end_{end}", item.radius_m, item.thickness_m / 2.0, end_pos, quat)
            )
        return geoms
    sphere = _GeomSpec(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=(item.radius_m, 0.0, 0.0),
        pos=pos,
        quat=_QUAT_IDENTITY,
        volume=4.0 / 3.0 * math.pi * item.radius_m**3,
    )
    return [sphere]


def _add_geoms(
    body: mujoco.MjsBody,
    geoms: list[_GeomSpec],
    *,
    total_mass: float,
    rgba: tuple[float, float, float, float],
    group: int,
    collide: bool,
) -> None:
    """Add geoms to a body, splitting ``total_mass`` between them by volume."""
    total_volume = math.fsum(g.volume for g in geoms)
    masses = [total_mass * g.volume / total_volume for g in geoms]
    masses[-1] = total_mass - math.fsum(masses[:-1])  # exact sum despite rounding
    for geom, mass in zip(geoms, masses, strict=True):
        g = body.add_geom(
            name=geom.name,
            type=geom.type,
            size=list(geom.size),
            pos=list(geom.pos),
            quat=list(geom.quat),
            mass=mass,
            rgba=list(rgba),
            group=group,
            contype=1 if collide else 0,
            conaffinity=1 if collide else 0,
        )
        if collide:
            g.friction = list(SHELL_FRICTION)


def _add_shell(body: mujoco.MjsBody, *, prefix: str, box_type: BoxType) -> None:
    _add_geoms(
        body,
        _shell_geoms(prefix, box_type),
        total_mass=box_type.shell_mass_kg,
        rgba=box_type.rgba,
        group=0,
        collide=True,
    )


def _add_item(body: mujoco.MjsBody, *, name: str, placed: PlacedItem) -> None:
    _add_geoms(
        body,
        _item_geoms(name, placed),
        total_mass=placed.mass_kg,
        rgba=placed.item.rgba,
        group=CONTENT_GROUP,
        collide=False,
    )


# --------------------------------------------------------------------------
# catalogue parsing
# --------------------------------------------------------------------------


def _get(table: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in table:
        raise CatalogueError(f"{where}: missing key {key!r}")
    return table[key]


def _number(table: Mapping[str, Any], key: str, where: str, *, positive: bool = True) -> float:
    value = _get(table, key, where)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CatalogueError(f"{where}: {key!r} must be a finite number, got {value!r}")
    if positive and value <= 0.0:
        raise CatalogueError(f"{where}: {key!r} must be > 0, got {value!r}")
    return float(value)


def _bool(table: Mapping[str, Any], key: str, where: str) -> bool:
    value = _get(table, key, where)
    if not isinstance(value, bool):
        raise CatalogueError(f"{where}: {key!r} must be true or false, got {value!r}")
    return value


def _str(table: Mapping[str, Any], key: str, where: str) -> str:
    value = _get(table, key, where)
    if not isinstance(value, str) or not value or any(ch.isspace() for ch in value):
        raise CatalogueError(f"{where}: {key!r} must be a non-empty string without spaces")
    return value


def _vector(table: Mapping[str, Any], key: str, where: str, n: int) -> tuple[float, ...]:
    value = _get(table, key, where)
    ok = isinstance(value, list) and len(value) == n
    ok = ok and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value
    )
    if not ok:
        raise CatalogueError(f"{where}: {key!r} must be a list of {n} numbers, got {value!r}")
    return tuple(float(v) for v in value)


def _rgba(table: Mapping[str, Any], key: str, where: str) -> tuple[float, float, float, float]:
    rgba = _vector(table, key, where, 4)
    if not all(0.0 <= v <= 1.0 for v in rgba):
        raise CatalogueError(f"{where}: {key!r} values must lie in [0, 1], got {list(rgba)}")
    return rgba  # type: ignore[return-value]


def _table_list(raw: Mapping[str, Any], key: str) -> list[Mapping[str, Any]]:
    value = _get(raw, key, "catalogue")
    if not isinstance(value, list) or not value or not all(isinstance(v, dict) for v in value):
        raise CatalogueError(f"catalogue: {key!r} must be a non-empty array of tables ([[{key}]])")
    return value


def _parse_box_type(entry: Mapping[str, Any], index: int) -> BoxType:
    where = f"box_type #{index}"
    type_id = _str(entry, "id", where)
    where = f"box_type {type_id!r}"
    size = _vector(entry, "size_m", where, 3)
    if not all(v > 0.0 for v in size):
        raise CatalogueError(f"{where}: 'size_m' values must be > 0, got {list(size)}")
    wall = _number(entry, "wall_m", where)
    if 2.0 * wall >= min(size[0], size[1]) or wall >= size[2]:
        raise CatalogueError(f"{where}: 'wall_m' {wall} leaves no interior in size {list(size)}")
    return BoxType(
        id=type_id,
        size_m=size,  # type: ignore[arg-type]
        wall_m=wall,
        shell_mass_kg=_number(entry, "shell_mass_kg", where),
        rgba=_rgba(entry, "rgba", where),
        handles=_bool(entry, "handles", where),
        held_out=_bool(entry, "held_out", where),
    )


def _parse_item_def(item_id: str, entry: Any) -> dict[str, Any]:
    where = f"items.{item_id}"
    if not isinstance(entry, dict):
        raise CatalogueError(f"{where}: must be a table")
    kind = _get(entry, "kind", where)
    if kind not in _ORIENTATIONS:
        raise CatalogueError(
            f"{where}: unknown kind {kind!r}; known kinds: {', '.join(_ORIENTATIONS)}"
        )
    fields: dict[str, Any] = {
        "kind": kind,
        "item_id": item_id,
        "mass_kg": _number(entry, "mass_kg", where),
        "rgba": _rgba(entry, "rgba", where),
        "radius_m": _number(entry, "radius_m", where),
    }
    if kind in ("plate", "dumbbell"):
        fields["thickness_m"] = _number(entry, "thickness_m", where)
    if kind == "dumbbell":
        fields["length_m"] = _number(entry, "length_m", where)
        fields["bar_radius_m"] = _number(entry, "bar_radius_m", where)
        if fields["length_m"] <= 2.0 * fields["thickness_m"]:
            raise CatalogueError(f"{where}: 'length_m' must exceed twice 'thickness_m'")
        if fields["bar_radius_m"] >= fields["radius_m"]:
            raise CatalogueError(f"{where}: 'bar_radius_m' must be smaller than 'radius_m'")
    return fields


def _parse_layout(
    entry: Mapping[str, Any], index: int, item_defs: Mapping[str, dict[str, Any]]
) -> ContentLayout:
    where = f"layout #{index}"
    layout_id = _str(entry, "id", where)
    where = f"layout {layout_id!r}"
    payload = _number(entry, "payload_kg", where)
    held_out = _bool(entry, "held_out", where)
    raw_items = _get(entry, "items", where)
    if not isinstance(raw_items, list) or not raw_items:
        raise CatalogueError(f"{where}: 'items' must be a non-empty list of tables")
    items = []
    for i, raw in enumerate(raw_items):
        item_where = f"{where} item {i}"
        if not isinstance(raw, dict):
            raise CatalogueError(f"{item_where}: must be a table")
        ref = _get(raw, "item", item_where)
        if ref not in item_defs:
            raise CatalogueError(
                f"{item_where}: unknown item {ref!r}; known items: {', '.join(item_defs)}"
            )
        fields = item_defs[ref]
        orientation = _get(raw, "orientation", item_where)
        allowed = _ORIENTATIONS[fields["kind"]]
        if orientation not in allowed:
            raise CatalogueError(
                f"{item_where}: orientation {orientation!r} not valid for a {fields['kind']}; "
                f"use one of {', '.join(allowed)}"
            )
        fracs = {}
        for key in ("x_frac", "y_frac"):
            value = _number(raw, key, item_where, positive=False)
            if not -1.0 <= value <= 1.0:
                raise CatalogueError(f"{item_where}: {key!r} must lie in [-1, 1], got {value}")
            fracs[key] = value
        items.append(ContentItem(orientation=orientation, **fracs, **fields))
    return ContentLayout(id=layout_id, payload_kg=payload, held_out=held_out, items=tuple(items))


def _parse_catalogue(raw: Mapping[str, Any], *, source: Path | None) -> Catalogue:
    box_types: dict[str, BoxType] = {}
    for index, entry in enumerate(_table_list(raw, "box_type")):
        box_type = _parse_box_type(entry, index)
        if box_type.id in box_types:
            raise CatalogueError(f"duplicate box_type id {box_type.id!r}")
        box_types[box_type.id] = box_type

    raw_items = _get(raw, "items", "catalogue")
    if not isinstance(raw_items, dict) or not raw_items:
        raise CatalogueError("catalogue: 'items' must be a non-empty table ([items.<id>])")
    item_defs = {item_id: _parse_item_def(item_id, e) for item_id, e in raw_items.items()}

    layouts: dict[str, ContentLayout] = {}
    for index, entry in enumerate(_table_list(raw, "layout")):
        layout = _parse_layout(entry, index, item_defs)
        if layout.id in layouts:
            raise CatalogueError(f"duplicate layout id {layout.id!r}")
        layouts[layout.id] = layout
    return Catalogue(box_types=box_types, layouts=layouts, source=source)


# --------------------------------------------------------------------------
# procedural contents
# --------------------------------------------------------------------------

GENERATED_TRAIN_RANGE = (0, 1_000_000)
"""Layout indices ``[lo, hi)`` that training data may use (:func:`generate_layout`)."""

GENERATED_TEST_RANGE = (1_000_000, 2_000_000)
"""Layout indices ``[lo, hi)`` reserved for evaluation; disjoint from the training range."""

GENERATED_PAYLOAD_RANGE_KG = (2.5, 17.5)
"""Total box masses drawn by :func:`generate_layout`: the paper's 5 / 10 / 15 kg payloads
+- 2.5 kg, so every class is covered and the class limits (7.5, 12.5 kg) lie inside."""

NEAR_LIMIT_FRACTION = 0.5
"""Share of generated boxes whose total mass is drawn within :data:`NEAR_LIMIT_HALF_WIDTH_KG`
of a class limit (the hard cases), the rest uniformly over the payload range."""

NEAR_LIMIT_HALF_WIDTH_KG = 1.0
"""Half width of the band around each class limit, kg."""

ITEM_DENSITY_RANGE_KG_M3 = (3100.0, 3900.0)
"""Mass per volume of the item primitives, kg/m^3. Not a material density: the range of the
catalogue's own items (solid discs, spheres and capsule-and-disc dumbbells standing for plates
with centre holes, kettlebells without handles, dumbbells), 3110 (kettlebell_8) to 3890
(dumbbell_5) kg/m^3, so a generated item of a given mass looks as large as a catalogue one."""

ITEM_MASS_RANGE_KG = {"plate": (0.5, 7.0), "dumbbell": (1.0, 7.0), "kettlebell": (2.0, 12.0)}
"""Mass range of one generated item per kind, kg (commercial plates 0.5-25 kg, fixed
dumbbells 1-10 kg and kettlebells 2-32 kg, cut to what fits the catalogue's boxes)."""

PLATE_THICKNESS_RATIO = (0.15, 0.25)
"""Plate thickness / radius (the catalogue's plates: 0.19-0.20)."""

DUMBBELL_LENGTH_M = (0.20, 0.34)
"""Dumbbell length end to end, m (the catalogue's: 0.24-0.30)."""

DUMBBELL_BAR_RADIUS_M = (0.012, 0.017)
"""Dumbbell handle radius, m (the catalogue's: 0.014-0.016; grips are 25-35 mm thick)."""

DUMBBELL_END_RATIO = (0.9, 1.3)
"""Dumbbell end-cylinder length / radius (the catalogue's: 1.09-1.13)."""

_MAX_ITEMS = 6
_KINDS = ("plate", "dumbbell", "kettlebell")


def _sample_total_kg(rng: np.random.Generator) -> float:
    lo, hi = GENERATED_PAYLOAD_RANGE_KG
    if rng.random() < NEAR_LIMIT_FRACTION:
        limit = (7.5, 12.5)[int(rng.integers(2))]
        return float(limit + rng.uniform(-NEAR_LIMIT_HALF_WIDTH_KG, NEAR_LIMIT_HALF_WIDTH_KG))
    return float(rng.uniform(lo, hi))


def _item_colour(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """Gym weights: mostly black/grey iron or rubber, some coloured coatings."""
    if rng.random() < 0.6:
        v = float(rng.uniform(0.04, 0.3))
        return (*(min(1.0, v * float(rng.uniform(0.9, 1.1))) for _ in range(3)), 1.0)  # type: ignore[return-value]
    hue = rng.uniform(0.0, 1.0)
    sat, val = rng.uniform(0.5, 0.9), rng.uniform(0.2, 0.75)
    import colorsys

    r, g, b = colorsys.hsv_to_rgb(hue, sat, val)
    return (float(r), float(g), float(b), 1.0)


def _generated_item(rng: np.random.Generator, kind: str, mass: float, k: int) -> ContentItem:
    rho = float(rng.uniform(*ITEM_DENSITY_RANGE_KG_M3))
    vol = mass / rho
    common = {
        "kind": kind,
        "item_id": f"gen_{kind}_{k}",
        "mass_kg": float(mass),
        "x_frac": float(rng.uniform(-1.0, 1.0)),
        "y_frac": float(rng.uniform(-1.0, 1.0)),
        "orientation": str(rng.choice(_ORIENTATIONS[kind])),
        "rgba": _item_colour(rng),
    }
    if kind == "plate":
        a = float(rng.uniform(*PLATE_THICKNESS_RATIO))
        r = (vol / (math.pi * a)) ** (1.0 / 3.0)
        return ContentItem(radius_m=r, thickness_m=a * r, **common)
    if kind == "dumbbell":
        length = float(rng.uniform(*DUMBBELL_LENGTH_M))
        bar_r = float(rng.uniform(*DUMBBELL_BAR_RADIUS_M))
        b = float(rng.uniform(*DUMBBELL_END_RATIO))
        # volume = 2 pi b r^3 (ends) + pi bar_r^2 (length - 2 b r) (bar): solve for r by a
        # bisection; a handle too short to grip (< 3 cm
        # between the ends) is lengthened first and r solved again for the final length
        bar_r0 = bar_r

        def solve(length: float) -> tuple[float, float]:
            def excess(r: float) -> float:
                br = min(bar_r0, 0.6 * r)
                return 2.0 * math.pi * b * r**3 + math.pi * br**2 * (length - 2.0 * b * r) - vol

            lo_r, hi_r = 1e-3, 0.5  # excess() rises with r on this bracket: bisection
            for _ in range(80):
                mid = 0.5 * (lo_r + hi_r)
                lo_r, hi_r = (mid, hi_r) if excess(mid) < 0.0 else (lo_r, mid)
            r = 0.5 * (lo_r + hi_r)
            return r, min(bar_r0, 0.6 * r)

        r, bar_r = solve(length)
        if length <= 2.0 * b * r + 0.03:
            length = 2.0 * b * r + 0.03 + float(rng.uniform(0.0, 0.05))
            r, bar_r = solve(length)
        t = b * r
        return ContentItem(radius_m=r, thickness_m=t, length_m=length, bar_radius_m=bar_r, **common)
    r = (3.0 * vol / (4.0 * math.pi)) ** (1.0 / 3.0)
    return ContentItem(radius_m=r, **common)


def generate_layout(
    index: int, box_type: BoxType, *, total_kg: float | None = None
) -> ContentLayout:
    """A random content layout for one box type, the same for the same ``index`` and type.

    Draws the total mass (:data:`GENERATED_PAYLOAD_RANGE_KG`, half of the boxes near a class
    limit unless ``total_kg`` is given), splits the contents' mass (total - shell) into 1-6
    items (Dirichlet shares), gives each a kind whose mass range holds its share, a size from
    its mass (:data:`ITEM_DENSITY_RANGE_KG_M3` and the shape ratios above), a colour, an
    orientation and a position; overlapping items stack (:func:`plan_contents`). Item masses
    are exact (mass scale 1): the layout's ``payload_kg`` is shell + contents.

    Args:
        index: Layout index; training data draws from :data:`GENERATED_TRAIN_RANGE`, evaluation
            from :data:`GENERATED_TEST_RANGE` (disjoint, so no generated layout is in both).
        box_type: The box to fill (the items must fit its interior).
        total_kg: Total box mass (shell + contents), kg; default: drawn.

    Returns:
        A layout with id ``gen<index>_<type id>``, ``held_out`` True for test-range indices.

    Raises:
        InvalidInputError: If ``index`` is negative or ``total_kg`` leaves less than 0.5 kg of
            contents or more than fits.
        CatalogueError: If no layout fitting the box was found (should not happen for the
            catalogue's boxes).
    """
    if isinstance(index, bool) or not isinstance(index, int | np.integer) or index < 0:
        raise InvalidInputError(f"index must be a whole number >= 0, got {index!r}")
    rng = np.random.default_rng(np.random.SeedSequence([0x6C61796F, int(index)]))
    total = _sample_total_kg(rng) if total_kg is None else float(total_kg)
    contents = total - box_type.shell_mass_kg
    if not math.isfinite(contents) or contents < 0.5 or contents > _MAX_ITEMS * 12.0:
        raise InvalidInputError(
            f"total_kg {total_kg!r} leaves {contents:g} kg of contents in {box_type.id!r}; "
            f"pass a total of shell + 0.5 kg to shell + {_MAX_ITEMS * 12} kg"
        )
    held_out = GENERATED_TEST_RANGE[0] <= index < GENERATED_TEST_RANGE[1]
    layout_id = f"gen{int(index)}_{box_type.id}"
    for _ in range(200):
        n_min = max(1, math.ceil(contents / 12.0))
        n_max = max(n_min, min(_MAX_ITEMS, int(contents / 0.5)))
        n = int(rng.integers(n_min, n_max + 1))
        shares = rng.dirichlet(np.full(n, 2.0)) * contents
        items = []
        for k, m in enumerate(shares):
            kinds = [
                kd for kd in _KINDS if ITEM_MASS_RANGE_KG[kd][0] <= m <= ITEM_MASS_RANGE_KG[kd][1]
            ]
            if not kinds:
                break
            items.append(_generated_item(rng, str(rng.choice(kinds)), float(m), k))
        if len(items) != n:
            continue
        # masses exactly sum to the contents (the last one takes the rounding)
        last = items[-1]
        items[-1] = ContentItem(
            **{**last.__dict__, "mass_kg": contents - math.fsum(i.mass_kg for i in items[:-1])}
        )
        layout = ContentLayout(
            id=layout_id,
            payload_kg=box_type.shell_mass_kg + contents,
            held_out=held_out,
            items=tuple(items),
        )
        for _ in range(8):  # re-place the items a few times before new masses
            try:
                plan_contents(box_type=box_type, layout=layout)
            except CatalogueError:
                layout = ContentLayout(
                    id=layout_id,
                    payload_kg=layout.payload_kg,
                    held_out=held_out,
                    items=tuple(
                        ContentItem(
                            **{
                                **i.__dict__,
                                "x_frac": float(rng.uniform(-1.0, 1.0)),
                                "y_frac": float(rng.uniform(-1.0, 1.0)),
                                "orientation": str(rng.choice(_ORIENTATIONS[i.kind])),
                            }
                        )
                        for i in layout.items
                    ),
                )
                continue
            return layout
    raise CatalogueError(
        f"no generated layout {index} with {contents:g} kg of contents fits box type "
        f"{box_type.id!r}; pass a smaller total_kg or a larger box"
    )
