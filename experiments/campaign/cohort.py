"""Virtual subjects drawn from the paper's demographics (healthy young men).

Stature 176.0 +- 5.3 cm within the study's 160-200 cm eligibility, mass 72.0 +- 8.2 kg; each
subject ``n`` is drawn from its own seeded stream, so subject 3 is the same person in every
campaign that uses the same cohort seed, whatever the cohort size.
"""

from __future__ import annotations

import numpy as np

from exolift.errors import InvalidInputError
from exolift.sim.anthropometry import (  # noqa: F401 (MEAN_SUBJECT re-exported)
    COHORT_HEIGHT_M,
    COHORT_MASS_KG,
    MEAN_SUBJECT,
    Subject,
)

HEIGHT_M = COHORT_HEIGHT_M
MASS_KG = COHORT_MASS_KG
HEIGHT_LIMITS_M = (1.60, 2.00)
MASS_LIMITS_KG = (50.0, 110.0)


def virtual_subject(n: int, *, cohort_seed: int = 0) -> Subject:
    """Subject ``n`` (0, 1, ...) of the cohort with seed ``cohort_seed``."""
    if n < 0:
        raise InvalidInputError(f"subject number must be >= 0, got {n}")
    rng = np.random.default_rng([cohort_seed, n, 17])
    h = float(np.clip(rng.normal(*HEIGHT_M), *HEIGHT_LIMITS_M))
    m = float(np.clip(rng.normal(*MASS_KG), *MASS_LIMITS_KG))
    return Subject(height_m=round(h, 4), mass_kg=round(m, 2), id=f"s{n:02d}")
