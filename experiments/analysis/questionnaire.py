"""The paper's discomfort questionnaire (Eq. 3), real answers from a CSV, and a *model* of answers.

Scoring follows the paper exactly. Nine statements are rated 1 (strongly disagree) to 5
(strongly agree); the positively framed ones (items 2, 7, 8, 9) are flipped, ``q' = 6 - q``,
so that a higher value always means more discomfort; Eq. 3 is the weighted sum

    J_dsc = sum_k w_k * q'_k,   w = (2, 2, 1.5, 2, 1, 1, 1, 1, 1),

which ranges over [12.5, 62.5] (:data:`RAW_MIN`, :data:`RAW_MAX`). The paper's mixed model ran on
the score "scaled from 0 to 1"; :func:`discomfort_score` with ``normalise=True`` gives
``(J_dsc - 12.5) / 50``, the min-max scaling over the possible range (not over the sample).

Real answers come from a CSV (:func:`read_answers_csv`, format in ``docs/questionnaire.md``).

Virtual answers come from :class:`VirtualRater`, a **response model**, not a measured person: a
seeded set of sensitivities that maps what the simulation measures (interaction forces at the
thigh cuffs and the trunk frame, contact pressure, hip misalignment, the fraction of interaction
power that is negative, i.e. the subject working against the assistance, deviation from the
intended motion, and the EMG reduction the subject gets) to agreement with each statement. Its
structure and numbers are modelling choices made here; none of them was fitted to people.
"""

from __future__ import annotations

import csv
import math
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from exolift.experiments.analysis import AnalysisError
from exolift.vocabulary import CONDITIONS, PROTOCOLS

#: The nine statements, in the paper's order (item k is ``ITEMS[k-1]``).
ITEMS: tuple[str, ...] = (
    "I experience uncomfortable forces compared to other conditions.",
    "I feel highly comfortable in the current setting.",
    "I had to work against the assistance in the current setting.",
    "The exoskeleton restricts my natural movement in the current setting.",
    "I have to think more about my movements in the current setting.",
    "I felt nervous and unsafe in the current setting.",
    "My fatigue is reduced in the current setting.",
    "I am satisfied with the current setting.",
    "The exoskeleton is useful for my task in the current setting.",
)
#: Eq. 3 weights w_1..w_9.
WEIGHTS: tuple[float, ...] = (2.0, 2.0, 1.5, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0)
#: Positively framed items (1-based), flipped before weighting.
REVERSED: tuple[int, ...] = (2, 7, 8, 9)
#: Column names of the nine answers.
ITEM_COLUMNS: tuple[str, ...] = tuple(f"q{k}" for k in range(1, 10))
#: Smallest and largest possible Eq. 3 score.
RAW_MIN: float = float(sum(WEIGHTS) * 1)
RAW_MAX: float = float(sum(WEIGHTS) * 5)

_W = np.asarray(WEIGHTS)
_REV = np.zeros(9, dtype=bool)
_REV[[k - 1 for k in REVERSED]] = True


class QuestionnaireError(AnalysisError):
    """Questionnaire answers that are not nine integers from 1 to 5."""


# --------------------------------------------------------------------------------- scoring


def validate_answers(answers: Sequence[float] | np.ndarray) -> np.ndarray:
    """Answers as an ``(n, 9)`` int array (a single answer set gives ``(1, 9)``).

    Raises :class:`QuestionnaireError` unless every answer is an integer 1..5 and there are 9.
    """
    a = np.asarray(answers, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 9:
        raise QuestionnaireError(
            f"questionnaire answers must be 9 per set (items q1..q9), got shape {a.shape}"
        )
    bad = ~np.isfinite(a) | (a != np.round(a)) | (a < 1) | (a > 5)
    if bad.any():
        i, k = np.argwhere(bad)[0]
        raise QuestionnaireError(
            f"answer set {i}, item q{k + 1} is {a[i, k]!r}: answers must be integers 1 to 5"
        )
    return a.astype(int)


def flipped(answers: Sequence[float] | np.ndarray) -> np.ndarray:
    """Answers with items 2, 7, 8, 9 flipped (``6 - q``): higher is more discomfort."""
    a = validate_answers(answers)
    return np.where(_REV, 6 - a, a)


def discomfort_score(
    answers: Sequence[float] | np.ndarray, *, normalise: bool = False
) -> float | np.ndarray:
    """Eq. 3: ``sum_k w_k q'_k`` of one answer set (a float) or of ``(n, 9)`` sets (an array).

    ``normalise=True`` maps the score to [0, 1] as ``(J - 12.5) / 50``.
    """
    single = np.asarray(answers).ndim == 1
    raw = flipped(answers) @ _W
    out = (raw - RAW_MIN) / (RAW_MAX - RAW_MIN) if normalise else raw
    return float(out[0]) if single else out


def score_table(df: pd.DataFrame) -> pd.DataFrame:
    """A copy of ``df`` (columns ``q1``..``q9``) with ``j_dsc_raw`` and ``j_dsc`` (0-1) added."""
    missing = [c for c in ITEM_COLUMNS if c not in df.columns]
    if missing:
        raise QuestionnaireError(f"questionnaire table lacks columns {', '.join(missing)}")
    out = df.copy()
    a = out[list(ITEM_COLUMNS)].to_numpy(dtype=float)
    raw = discomfort_score(a) if len(a) else np.zeros(0)
    out["j_dsc_raw"] = raw
    out["j_dsc"] = (raw - RAW_MIN) / (RAW_MAX - RAW_MIN)
    return out


# ------------------------------------------------------------------------------ CSV answers

#: Required columns of an answers CSV (``docs/questionnaire.md``), besides ``q1``..``q9``.
CSV_KEYS: tuple[str, ...] = ("subject_id", "protocol", "condition", "payload_kg")
CSV_PROTOCOLS = PROTOCOLS
#: Conditions with the exoskeleton (the questionnaire is answered after wearing it).
CSV_CONDITIONS = tuple(c for c in CONDITIONS if c != "no_exo")


def read_answers_csv(path: str | Path) -> pd.DataFrame:
    """Read real questionnaire answers (format: ``docs/questionnaire.md``), scored.

    Returns one row per answer set with the key columns, ``q1``..``q9`` (int), any extra columns
    as text, ``j_dsc_raw``, ``j_dsc`` and ``source = "measured"``. Errors name the line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as e:
        raise QuestionnaireError(f"cannot read questionnaire CSV {path}: {e.strerror}") from e
    rows = [r for r in csv.reader(text.splitlines()) if any(c.strip() for c in r)]
    if not rows:
        raise QuestionnaireError(f"{path}: empty file, expected a header row")
    header = [h.strip() for h in rows[0]]
    need = list(CSV_KEYS) + list(ITEM_COLUMNS)
    missing = [c for c in need if c not in header]
    if missing:
        raise QuestionnaireError(f"{path}: header lacks {', '.join(missing)}")
    if len(set(header)) != len(header):
        raise QuestionnaireError(f"{path}: a column name appears twice in the header")
    recs = []
    seen: set[tuple] = set()
    for n, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise QuestionnaireError(f"{path}:{n}: {len(row)} cells, the header has {len(header)}")
        rec = {h: c.strip() for h, c in zip(header, row, strict=True)}
        if not rec["subject_id"]:
            raise QuestionnaireError(f"{path}:{n}: empty subject_id")
        if rec["protocol"] not in CSV_PROTOCOLS:
            raise QuestionnaireError(
                f"{path}:{n}: protocol {rec['protocol']!r}, expected one of {CSV_PROTOCOLS}"
            )
        if rec["condition"] not in CSV_CONDITIONS:
            raise QuestionnaireError(
                f"{path}:{n}: condition {rec['condition']!r}, expected one of {CSV_CONDITIONS}"
            )
        try:
            rec["payload_kg"] = float(rec["payload_kg"])
        except ValueError:
            raise QuestionnaireError(
                f"{path}:{n}: payload_kg {rec['payload_kg']!r} is not a number"
            ) from None
        if not math.isfinite(rec["payload_kg"]) or rec["payload_kg"] <= 0:
            raise QuestionnaireError(f"{path}:{n}: payload_kg must be a positive number")
        for c in ITEM_COLUMNS:
            v = rec[c]
            if v not in ("1", "2", "3", "4", "5"):
                raise QuestionnaireError(
                    f"{path}:{n}: {c} is {v!r}: answers must be integers 1 to 5"
                )
            rec[c] = int(v)
        key = (rec["subject_id"], rec["protocol"], rec["condition"], rec["payload_kg"])
        if key in seen:
            raise QuestionnaireError(
                f"{path}:{n}: a second answer set for subject {key[0]}, {key[1]}, {key[2]}, "
                f"{key[3]:g} kg"
            )
        seen.add(key)
        recs.append(rec)
    if not recs:
        raise QuestionnaireError(f"{path}: no answer rows under the header")
    df = pd.DataFrame.from_records(recs, columns=header)
    df = score_table(df)
    df["source"] = "measured"
    return df


# ---------------------------------------------------------------- the virtual response model

#: What the simulation measures per trial (or per payload within a trial), fed to the model.
MEASURES: tuple[str, ...] = (
    "cuff_force_peak_n",  # peak interaction force at the thigh cuffs (both together), N
    "cuff_force_mean_n",  # mean of it over the lifting cycles, N
    "frame_force_peak_n",  # peak interaction force at the trunk frame / chest pad, N
    "frame_force_mean_n",  # mean of it, N
    "pressure_peak_kpa",  # peak contact pressure over the cuffs and pads, kPa
    "hip_misalignment_m",  # RMS distance of the exo's hip axis from the human hip joint, m
    "negative_power_fraction",  # |negative interaction power| / |all interaction power|, 0..1
    "motion_deviation_rad",  # RMS trunk-angle deviation from the intended motion, rad
    "emg_reduction_pct",  # back EMG mean reduction vs the subject's no-exoskeleton trial, %
)

#: The size of each measure that moves agreement by one step at sensitivity 1 (model choice).
REFERENCE: dict[str, float] = {
    "cuff_force_peak_n": 80.0,
    "cuff_force_mean_n": 30.0,
    "frame_force_peak_n": 60.0,
    "frame_force_mean_n": 25.0,
    "pressure_peak_kpa": 15.0,
    "hip_misalignment_m": 0.02,
    "negative_power_fraction": 0.25,
    "motion_deviation_rad": 0.10,
    "emg_reduction_pct": 10.0,
}

#: Per item: agreement with nothing felt (intercept) and the weight of each scaled measure.
#: Negative statements start at 1 (strongly disagree) and rise with what causes them; positive
#: ones (2, 7, 8, 9) fall with discomfort or rise with effort relief. Model choices.
ITEM_MODEL: tuple[tuple[float, dict[str, float]], ...] = (
    (
        1.0,
        {
            "cuff_force_peak_n": 0.5,
            "cuff_force_mean_n": 0.3,
            "frame_force_peak_n": 0.4,
            "frame_force_mean_n": 0.3,
            "pressure_peak_kpa": 0.5,
        },
    ),
    (
        5.0,
        {
            "cuff_force_peak_n": -0.4,
            "pressure_peak_kpa": -0.4,
            "hip_misalignment_m": -0.4,
            "negative_power_fraction": -0.3,
            "motion_deviation_rad": -0.3,
        },
    ),
    (1.0, {"negative_power_fraction": 1.2, "motion_deviation_rad": 0.3}),
    (1.0, {"motion_deviation_rad": 0.8, "hip_misalignment_m": 0.6, "frame_force_peak_n": 0.2}),
    (1.0, {"motion_deviation_rad": 0.7, "negative_power_fraction": 0.4}),
    (1.0, {"cuff_force_peak_n": 0.3, "frame_force_peak_n": 0.3, "motion_deviation_rad": 0.4}),
    (2.0, {"emg_reduction_pct": 0.8}),
    (
        3.0,
        {
            "emg_reduction_pct": 0.4,
            "cuff_force_peak_n": -0.3,
            "pressure_peak_kpa": -0.3,
            "negative_power_fraction": -0.3,
            "motion_deviation_rad": -0.3,
        },
    ),
    (2.0, {"emg_reduction_pct": 0.9}),
)


def _stable_int(key: str) -> int:
    return zlib.crc32(key.encode("utf-8"))


@dataclass(frozen=True)
class VirtualRater:
    """A virtual subject's questionnaire answers and preferences: a seeded **model**.

    From ``seed`` it draws, once: a sensitivity factor per measure (log-normal around 1, spread
    ``sensitivity_sd``: one subject minds pressure, another misalignment), a response bias per
    item (normal, ``bias_sd`` answer steps), and the weights it gives effort relief and
    discomfort when choosing (log-normal around 1, spread ``preference_sd``). Each answer adds
    normal noise (``noise_sd`` steps) drawn from ``seed`` and the trial's key, so the same trial
    rated twice gives the same answers. The agreement ``1 + bias + sum(weight * factor * x /
    reference)`` (or the item's own intercept) is rounded and clipped to 1..5.
    """

    seed: int
    sensitivity_sd: float = 0.4
    bias_sd: float = 0.3
    noise_sd: float = 0.4
    preference_sd: float = 0.4
    choice_temperature: float = 1.0
    reference: Mapping[str, float] = field(default_factory=lambda: dict(REFERENCE))

    def __post_init__(self) -> None:
        rng = np.random.default_rng(np.random.SeedSequence([int(self.seed), 0x5155]))
        object.__setattr__(
            self,
            "_factor",
            dict(
                zip(
                    MEASURES,
                    np.exp(self.sensitivity_sd * rng.standard_normal(len(MEASURES))),
                    strict=True,
                )
            ),
        )
        object.__setattr__(self, "_bias", self.bias_sd * rng.standard_normal(9))
        w = np.exp(self.preference_sd * rng.standard_normal(2))
        object.__setattr__(self, "_w_effort", float(w[0]))
        object.__setattr__(self, "_w_discomfort", float(w[1]))

    @property
    def sensitivities(self) -> dict[str, float]:
        """The subject's factor per measure (1 = the model's reference sensitivity)."""
        return dict(self._factor)  # type: ignore[attr-defined]

    @property
    def preference_weights(self) -> dict[str, float]:
        return {"effort": self._w_effort, "discomfort": self._w_discomfort}  # type: ignore

    def agreement(self, measures: Mapping[str, float]) -> np.ndarray:
        """The noiseless latent agreement (real-valued, unclipped) with each of the 9 items."""
        x = _check_measures(measures)
        out = np.empty(9)
        for k, (intercept, weights) in enumerate(ITEM_MODEL):
            s = intercept + self._bias[k]  # type: ignore[attr-defined]
            for m, w in weights.items():
                s += w * self._factor[m] * x[m] / self.reference[m]  # type: ignore
            out[k] = s
        return out

    def answer(self, measures: Mapping[str, float], key: str) -> np.ndarray:
        """Nine answers 1..5 for one trial (``key`` identifies it, e.g. the trial id)."""
        rng = np.random.default_rng(np.random.SeedSequence([int(self.seed), _stable_int(key)]))
        z = self.agreement(measures) + self.noise_sd * rng.standard_normal(9)
        return np.clip(np.rint(z), 1, 5).astype(int)

    def utility(self, emg_reduction_pct: float, discomfort: float) -> float:
        """Utility of an assistance level: effort relief (per 10 %) minus discomfort (per 0.1)."""
        return float(
            self._w_effort * emg_reduction_pct / 10.0  # type: ignore[attr-defined]
            - self._w_discomfort * discomfort / 0.1
        )  # type: ignore[attr-defined]

    def prefer(self, options: Mapping[str, tuple[float, float]], key: str) -> str:
        """Choose among assistance levels, e.g. ``{"low": (red_pct, dsc), "strong": (...)}``.

        ``red_pct`` is the back EMG reduction the subject got at that level and payload, ``dsc``
        its normalised discomfort (0-1). A logit choice: probability proportional to
        ``exp(utility / choice_temperature)``, drawn from ``seed`` and ``key``.
        """
        if len(options) < 2:
            raise AnalysisError("a preference needs at least two assistance levels to choose from")
        names = sorted(options)
        u = np.array([self.utility(*options[n]) for n in names]) / self.choice_temperature
        p = np.exp(u - u.max())
        p /= p.sum()
        rng = np.random.default_rng(
            np.random.SeedSequence([int(self.seed), _stable_int("prefer:" + key)])
        )
        return names[int(rng.choice(len(names), p=p))]


def _check_measures(measures: Mapping[str, float]) -> dict[str, float]:
    missing = [m for m in MEASURES if m not in measures]
    if missing:
        raise AnalysisError(f"the response model needs measures {', '.join(missing)}")
    out = {}
    for m in MEASURES:
        v = float(measures[m])
        if not math.isfinite(v):
            raise AnalysisError(f"measure {m} is {v!r}, expected a finite number")
        out[m] = v
    return out


def rate_trials(trials: pd.DataFrame, raters: Mapping[str, VirtualRater]) -> pd.DataFrame:
    """Virtual questionnaire table from a table of trial measures.

    ``trials``: one row per rated setting, columns ``subject_id``, ``trial_id``, ``protocol``,
    ``condition``, ``payload_kg`` and the :data:`MEASURES`. ``raters``: subject id -> rater.
    Returns the key columns, ``q1``..``q9``, ``j_dsc_raw``, ``j_dsc`` and ``source = "model"``.
    """
    need = ["subject_id", "trial_id", "protocol", "condition", "payload_kg", *MEASURES]
    missing = [c for c in need if c not in trials.columns]
    if missing:
        raise AnalysisError(f"trial measures table lacks columns {', '.join(missing)}")
    rows = []
    for rec in trials.to_dict("records"):
        sid = str(rec["subject_id"])
        if sid not in raters:
            raise AnalysisError(f"no virtual rater for subject {sid}")
        key = f"{rec['trial_id']}:{float(rec['payload_kg']):g}"
        q = raters[sid].answer(rec, key)
        row = {c: rec[c] for c in ("subject_id", "trial_id", "protocol", "condition", "payload_kg")}
        row.update(dict(zip(ITEM_COLUMNS, q.tolist(), strict=True)))
        rows.append(row)
    out = score_table(pd.DataFrame(rows, columns=[*need[:5], *ITEM_COLUMNS]))
    out["source"] = "model"
    return out


#: Payloads and levels of the paper's preference question (light vs strong at 5 and 15 kg).
PREFERENCE_PAYLOADS_KG: tuple[float, float] = (5.0, 15.0)
PREFERENCE_LEVELS: tuple[str, str] = ("low", "strong")


def choose_preferences(outcomes: pd.DataFrame, raters: Mapping[str, VirtualRater]) -> pd.DataFrame:
    """Each virtual subject's choice of ``low`` vs ``strong`` at 5 and 15 kg.

    ``outcomes``: columns ``subject_id``, ``condition`` (``low``/``strong``), ``payload_kg``,
    ``emg_reduction_pct`` (back mean), ``j_dsc`` (0-1); one row per subject, level and payload.
    Returns ``subject_id``, ``payload_kg``, ``preferred`` (level name), ``source = "model"``.
    """
    need = ["subject_id", "condition", "payload_kg", "emg_reduction_pct", "j_dsc"]
    missing = [c for c in need if c not in outcomes.columns]
    if missing:
        raise AnalysisError(f"preference outcomes table lacks columns {', '.join(missing)}")
    rows = []
    for sid, g in outcomes.groupby("subject_id", sort=True):
        for kg in PREFERENCE_PAYLOADS_KG:
            opts = {}
            for lvl in PREFERENCE_LEVELS:
                sel = g[(g["condition"] == lvl) & np.isclose(g["payload_kg"].astype(float), kg)]
                if len(sel) == 0:
                    raise AnalysisError(f"subject {sid}: no {lvl} outcome at {kg:g} kg to choose")
                opts[lvl] = (float(sel["emg_reduction_pct"].mean()), float(sel["j_dsc"].mean()))
            if str(sid) not in raters:
                raise AnalysisError(f"no virtual rater for subject {sid}")
            pick = raters[str(sid)].prefer(opts, key=f"{sid}:{kg:g}")
            rows.append({"subject_id": sid, "payload_kg": kg, "preferred": pick, "source": "model"})
    return pd.DataFrame(rows)


def preference_samples(
    prefs: pd.DataFrame, levels: Mapping[str, float] | None = None
) -> pd.DataFrame:
    """J_prf samples from preferences: the chosen level scores 1, the other 0.

    ``prefs``: ``subject_id``, ``payload_kg``, ``preferred``. ``levels`` maps level names to
    normalised assistance (default ``low`` -1, ``strong`` +1). Returns ``subject_id``,
    ``assistance`` (normalised), ``payload_kg``, ``value``: two rows per choice.
    """
    levels = dict(levels or {"low": -1.0, "strong": 1.0})
    rows = []
    for rec in prefs.to_dict("records"):
        if rec["preferred"] not in levels:
            raise AnalysisError(f"preferred level {rec['preferred']!r} not in {sorted(levels)}")
        for name, a in levels.items():
            rows.append(
                {
                    "subject_id": rec["subject_id"],
                    "assistance": a,
                    "payload_kg": float(rec["payload_kg"]),
                    "value": 1.0 if name == rec["preferred"] else 0.0,
                }
            )
    return pd.DataFrame(rows, columns=["subject_id", "assistance", "payload_kg", "value"])


def raters_for(subject_ids: Iterable[str], seed: int, **kwargs) -> dict[str, VirtualRater]:
    """One :class:`VirtualRater` per subject, seeds derived from ``seed`` and the subject id."""
    return {
        str(s): VirtualRater(
            seed=int(np.random.SeedSequence([int(seed), _stable_int(str(s))]).generate_state(1)[0]),
            **kwargs,
        )
        for s in subject_ids
    }
