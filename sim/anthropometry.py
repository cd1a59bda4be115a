"""Subject anthropometry: de Leva (1996) segment parameters scaled to a height and a mass.

Segment lengths scale with stature (``height_m / 1.741``), segment masses are fractions of body
mass, centres of mass lie at fixed fractions of segment length from the segment's origin and
radii of gyration are fractions of segment length (de Leva 1996, Table 4, males).

The trunk is split as de Leva splits it: the lower trunk (omphalion to hip joint centres) is the
pelvis segment, the middle trunk (xiphion to omphalion) the lumbar segment, the upper trunk
(cervicale to xiphion) the thorax.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from exolift.errors import ExoliftError, InvalidInputError, InvalidKeyError
from exolift.sim.paths import asset_path

#: Stature of de Leva's male reference sample (m).
REFERENCE_HEIGHT_M = 1.741
#: Mean mass of de Leva's male reference sample (kg).
REFERENCE_MASS_KG = 73.0

HEIGHT_RANGE_M = (1.50, 2.05)
MASS_RANGE_KG = (45.0, 120.0)

#: Segments that exist on both sides of the body.
BILATERAL = ("upper_arm", "forearm", "hand", "thigh", "shank", "foot")


class SubjectError(ExoliftError, ValueError):
    """A subject parameter is outside the range the model is valid for."""


@dataclass(frozen=True)
class SegmentParameters:
    """One de Leva segment, scaled to a subject.

    Attributes:
        name: de Leva segment name (``thigh``, ``lower_trunk``, ...).
        origin: the landmark the length and centre of mass are measured from.
        insertion: the other end of the segment.
        length_m: origin-to-insertion length (m).
        mass_kg: segment mass (kg), one side for bilateral segments.
        com_fraction: centre of mass distance from the origin as a fraction of ``length_m``.
        radii_of_gyration_m: (sagittal, transverse, longitudinal) radii of gyration (m): about
            the antero-posterior, medio-lateral and long axes.
    """

    name: str
    origin: str
    insertion: str
    length_m: float
    mass_kg: float
    com_fraction: float
    radii_of_gyration_m: tuple[float, float, float]

    @property
    def com_from_origin_m(self) -> float:
        """Distance of the centre of mass from the origin landmark (m)."""
        return self.com_fraction * self.length_m

    @property
    def principal_inertia(self) -> tuple[float, float, float]:
        """Principal moments of inertia about the model axes (x forward, y left, z up), kg m^2.

        The sagittal axis is x, the transverse axis y, the longitudinal axis z.
        """
        r_sag, r_trans, r_long = self.radii_of_gyration_m
        return (self.mass_kg * r_sag**2, self.mass_kg * r_trans**2, self.mass_kg * r_long**2)


@dataclass(frozen=True)
class DeLevaRow:
    origin: str
    insertion: str
    length_mm: float
    mass_pct: float
    com_pct: float
    r_sag_pct: float
    r_trans_pct: float
    r_long_pct: float


@cache
def deleva_table(path: Path | None = None) -> dict[str, DeLevaRow]:
    """The de Leva (1996) male table from ``assets/human/deleva_male.csv``."""
    path = path or asset_path("human", "deleva_male.csv")
    with open(path, newline="") as fh:
        rows = csv.DictReader(line for line in fh if not line.startswith("#"))
        table = {
            r["segment"]: DeLevaRow(
                origin=r["origin"],
                insertion=r["insertion"],
                length_mm=float(r["length_mm"]),
                mass_pct=float(r["mass_pct"]),
                com_pct=float(r["com_pct"]),
                r_sag_pct=float(r["r_sag_pct"]),
                r_trans_pct=float(r["r_trans_pct"]),
                r_long_pct=float(r["r_long_pct"]),
            )
            for r in rows
        }
    total = sum(row.mass_pct * (2 if name in BILATERAL else 1) for name, row in table.items())
    if abs(total - 100.0) > 0.05:
        raise InvalidInputError(f"{path}: segment mass fractions sum to {total:.2f} %, not 100 %")
    return table


@dataclass(frozen=True)
class Subject:
    """A virtual subject.

    Args:
        height_m: stature (m), 1.50 to 2.05.
        mass_kg: body mass (kg), 45 to 120.
        id: a label used in file names and summaries.
        sex: only ``"male"`` is tabulated (the paper's subjects were all male).
    """

    height_m: float = 1.76
    mass_kg: float = 72.0
    id: str = "S00"
    sex: str = "male"

    def __post_init__(self) -> None:
        lo, hi = HEIGHT_RANGE_M
        if not (lo <= self.height_m <= hi):
            raise SubjectError(
                f"height {self.height_m} m is outside the model's valid range {lo}-{hi} m; "
                f"pass --height-m between {lo} and {hi}"
            )
        lo, hi = MASS_RANGE_KG
        if not (lo <= self.mass_kg <= hi):
            raise SubjectError(
                f"mass {self.mass_kg} kg is outside the model's valid range {lo:g}-{hi:g} kg; "
                f"pass --mass-kg between {lo:g} and {hi:g}"
            )
        if self.sex != "male":
            raise SubjectError(
                f"sex {self.sex!r} is not tabulated; only 'male' de Leva parameters ship"
            )

    @property
    def length_scale(self) -> float:
        """Stature relative to de Leva's reference stature."""
        return self.height_m / REFERENCE_HEIGHT_M

    @property
    def strength_scale(self) -> float:
        """Muscle and joint strength relative to the reference subject.

        Force scales with cross-sectional area, i.e. with mass^(2/3) for geometrically similar
        bodies.
        """
        return (self.mass_kg / REFERENCE_MASS_KG) ** (2.0 / 3.0)

    def segment(self, name: str) -> SegmentParameters:
        """The scaled parameters of one de Leva segment."""
        table = deleva_table()
        if name not in table:
            raise InvalidKeyError(f"unknown segment {name!r}; known: {', '.join(table)}")
        row = table[name]
        length = row.length_mm / 1000.0 * self.length_scale
        return SegmentParameters(
            name=name,
            origin=row.origin,
            insertion=row.insertion,
            length_m=length,
            mass_kg=row.mass_pct / 100.0 * self.mass_kg,
            com_fraction=row.com_pct / 100.0,
            radii_of_gyration_m=(
                row.r_sag_pct / 100.0 * length,
                row.r_trans_pct / 100.0 * length,
                row.r_long_pct / 100.0 * length,
            ),
        )

    def segments(self) -> dict[str, SegmentParameters]:
        """All scaled segments by de Leva name."""
        return {name: self.segment(name) for name in deleva_table()}


#: The paper's cohort (24 healthy young men): stature and mass, mean and SD.
COHORT_HEIGHT_M = (1.760, 0.053)
COHORT_MASS_KG = (72.0, 8.2)
#: The cohort's mean subject: the default subject of ``exolift trial`` and of a trial spec
#: built from Python, so that "the same trial" is the same either way.
MEAN_SUBJECT = Subject(height_m=COHORT_HEIGHT_M[0], mass_kg=COHORT_MASS_KG[0], id="mean")
