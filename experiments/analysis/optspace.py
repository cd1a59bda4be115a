"""The optimisation space: Gaussian-process surfaces over (assistance, payload) and the optimum.

Following the paper's Methods and Results:

1. Samples ``(A_s, P_yl, value)`` of each objective: J_EMG (percent EMG reduction vs no
   exoskeleton: mean or peak; back, leg or all muscles), J_dsc (Eq. 3 score, 0-1) and J_prf
   (1 for the preferred of light/strong at 5 and 15 kg, 0 for the other). Both inputs are
   normalised to [-1, 1]: assistance -1 = the subject's low level, +1 = strong, 0 = the midpoint
   (the baseline campaign's medium, 50 %); payload ``(kg - 10) / 5``, so 5 kg = -1, 15 kg = +1.
2. One GP per objective (:func:`fit_surface`): scikit-learn's ``GaussianProcessRegressor`` with
   kernel ``ConstantKernel * RBF(ARD length scales) + WhiteKernel`` (RBF plus observation noise;
   the constant is the signal variance), targets standardised (``normalize_y``), hyperparameters
   (amplitude, two length scales, noise level) by maximising the log marginal likelihood with
   L-BFGS-B from the default start plus ``restarts`` random starts.
3. Normalisation before combining (:class:`TotalObjective`): each surface's posterior mean is
   **min-max scaled to [0, 1] over a grid** of the whole space ([-1, 1]^2, ``grid`` points per
   axis); then ``J_tot = 0.6 * J_EMG' - 0.2 * J_dsc' + 0.2 * J_prf'``. The scaling is affine, so
   ``dJ_tot/dA`` is the same combination of the surfaces' derivatives divided by their ranges.
4. Optimal assistance per payload slice (:func:`optimal_assistance`): ``dJ_tot/dA`` on a grid of
   A, each sign change from + to - (a maximum) refined with Brent's method; the zero with the
   highest J_tot wins (``kind = "interior"``). With no interior zero the slice's maximum lies at
   an edge of [-1, 1]: it is taken as the grid argmax and marked ``kind = "boundary"``.
5. ``P = a * exp(b * A_opt) + c`` by ``scipy.optimize.curve_fit`` over the interior optima
   (boundary optima are clamped and carry no information on the curve), with RMSE and R^2 on
   the payload axis; the assistance it implies at 10 kg, ``A = ln(-c / a) / b``, as a percentage
   of [low, strong]: ``100 * (A + 1) / 2``. The paper: a = 0.720, b = 1.100, c = -1.200,
   RMSE 0.088, R^2 0.977, hence A = 0.464, 73.2 % (rounded to 73 %).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import brentq, curve_fit
from threadpoolctl import threadpool_limits

from exolift.experiments.analysis import AnalysisError
from exolift.io import write_text_atomic
from exolift.provenance import provenance

#: The paper's exponential fit and the medium level it implies.
PAPER = {
    "a": 0.720,
    "b": 1.100,
    "c": -1.200,
    "rmse": 0.088,
    "r2": 0.977,
    "medium_assistance_pct": 73.0,
    "emg_metric": "j_emg_mean_all",
}

#: Weights of J_tot (Eq. 4).
TOTAL_WEIGHTS: dict[str, float] = {"emg": 0.6, "dsc": -0.2, "prf": 0.2}

#: Normalised assistance of the named levels in the baseline campaign (medium = 50 %).
ASSISTANCE_LEVELS: dict[str, float] = {"low": -1.0, "medium": 0.0, "strong": 1.0}

#: Payload normalisation: centre and half range in kg (5 kg -> -1, 10 kg -> 0, 15 kg -> +1).
PAYLOAD_CENTRE_KG = 10.0
PAYLOAD_HALF_RANGE_KG = 5.0

#: Objective names of a sample table.
EMG_METRICS: tuple[str, ...] = tuple(
    f"j_emg_{stat}_{grp}" for stat in ("mean", "peak") for grp in ("back", "leg", "all")
)
METRICS: tuple[str, ...] = (*EMG_METRICS, "j_dsc", "j_prf")


def normalise_payload(kg: float | np.ndarray) -> float | np.ndarray:
    """Payload in kg to [-1, 1] (5 kg -> -1, 15 kg -> +1)."""
    return (np.asarray(kg, dtype=float) - PAYLOAD_CENTRE_KG) / PAYLOAD_HALF_RANGE_KG


def payload_kg(p: float | np.ndarray) -> float | np.ndarray:
    """Normalised payload back to kg."""
    return np.asarray(p, dtype=float) * PAYLOAD_HALF_RANGE_KG + PAYLOAD_CENTRE_KG


def normalise_assistance(torque_nm: float | np.ndarray, low_nm: float, strong_nm: float):
    """Peak assistance torque to [-1, 1] over the subject's [low, strong] range."""
    if not strong_nm > low_nm:
        raise AnalysisError(f"strong level {strong_nm} Nm must exceed low level {low_nm} Nm")
    return 2.0 * (np.asarray(torque_nm, dtype=float) - low_nm) / (strong_nm - low_nm) - 1.0


def assistance_pct(a: float) -> float:
    """Normalised assistance as a percentage of [low, strong] (-1 -> 0 %, +1 -> 100 %)."""
    return 100.0 * (a + 1.0) / 2.0


# ------------------------------------------------------------------------------- surfaces


class Surface:
    """What :class:`TotalObjective` needs: a smooth function of (A, P) and its dA."""

    def predict(self, a: np.ndarray, p: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def d_da(self, a: np.ndarray, p: np.ndarray, h: float = 1e-4) -> np.ndarray:
        """dJ/dA by central differences (the GP mean is smooth; error ~h^2)."""
        a = np.asarray(a, dtype=float)
        return (self.predict(a + h, p) - self.predict(a - h, p)) / (2 * h)


@dataclass
class FunctionSurface(Surface):
    """A known surface (tests, or an analytic model): ``f(A, P)`` and optionally ``df/dA``."""

    f: Callable[[np.ndarray, np.ndarray], np.ndarray]
    df_da: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None

    def predict(self, a, p):
        a, p = np.broadcast_arrays(np.asarray(a, float), np.asarray(p, float))
        return np.asarray(self.f(a, p), dtype=float)

    def d_da(self, a, p, h=1e-4):
        if self.df_da is None:
            return super().d_da(a, p, h)
        a, p = np.broadcast_arrays(np.asarray(a, float), np.asarray(p, float))
        return np.asarray(self.df_da(a, p), dtype=float)


@dataclass
class GPSurface(Surface):
    """A fitted Gaussian process over normalised (A, P)."""

    gp: object
    n_samples: int
    metric: str = ""

    def predict(self, a, p, return_std: bool = False):
        a, p = np.broadcast_arrays(np.asarray(a, float), np.asarray(p, float))
        x = np.column_stack([a.ravel(), p.ravel()])
        if return_std:
            m, s = self.gp.predict(x, return_std=True)
            return m.reshape(a.shape), s.reshape(a.shape)
        return self.gp.predict(x).reshape(a.shape)

    def settings(self) -> dict:
        """Fitted hyperparameters, for ``optimization.json``."""
        k = self.gp.kernel_
        amp, rbf = k.k1.k1, k.k1.k2
        ls = np.atleast_1d(rbf.length_scale).astype(float)
        return {
            "metric": self.metric,
            "n_samples": self.n_samples,
            "kernel": str(k),
            "signal_variance": float(amp.constant_value),
            "length_scale_assistance": float(ls[0]),
            "length_scale_payload": float(ls[-1]),
            "noise_level": float(k.k2.noise_level),
            "log_marginal_likelihood": float(self.gp.log_marginal_likelihood_value_),
            "normalize_y": True,
            "y_mean": float(np.ravel(self.gp._y_train_mean)[0]),
            "y_std": float(np.ravel(self.gp._y_train_std)[0]),
        }


def _check_inputs(a, p, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a, p, y = (np.asarray(v, dtype=float).ravel() for v in (a, p, y))
    if not (len(a) == len(p) == len(y)):
        raise AnalysisError("assistance, payload and values must have the same length")
    if len(y) < 3:
        raise AnalysisError(f"a surface needs at least 3 samples, got {len(y)}")
    for name, v in (("assistance", a), ("payload", p), ("value", y)):
        if not np.isfinite(v).all():
            raise AnalysisError(f"{name} samples contain NaN or inf")
    for name, v in (("assistance", a), ("payload", p)):
        if np.abs(v).max() > 1.0 + 1e-9:
            raise AnalysisError(
                f"{name} samples must be normalised to [-1, 1], got up to {np.abs(v).max():.3g}"
            )
    return a, p, y


def fit_surface(
    assistance: Sequence[float],
    payload: Sequence[float],
    values: Sequence[float],
    *,
    restarts: int = 2,
    seed: int = 0,
    metric: str = "",
) -> GPSurface:
    """GP (``C * RBF + White``) over normalised (A, P), hyperparameters by marginal likelihood."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    a, p, y = _check_inputs(assistance, payload, values)
    kernel = ConstantKernel(1.0, (1e-4, 1e5)) * RBF(
        length_scale=[0.8, 0.8], length_scale_bounds=(0.05, 50.0)
    ) + WhiteKernel(noise_level=0.1, noise_level_bounds=(1e-8, 10.0))
    gp = GaussianProcessRegressor(
        kernel=kernel, normalize_y=True, n_restarts_optimizer=restarts, random_state=seed
    )
    # small matrices: BLAS threads only contend (10x slower on 2 busy cores)
    with warnings.catch_warnings(), threadpool_limits(1):
        warnings.simplefilter("ignore", ConvergenceWarning)
        gp.fit(np.column_stack([a, p]), y)
    return GPSurface(gp=gp, n_samples=len(y), metric=metric)


# --------------------------------------------------------------------------- J_tot, optimum


@dataclass
class TotalObjective:
    """``J_tot = 0.6 J_EMG' - 0.2 J_dsc' + 0.2 J_prf'``, each ' = min-max over a grid to [0, 1]."""

    emg: Surface
    dsc: Surface
    prf: Surface
    grid: int = 101
    weights: Mapping[str, float] = field(default_factory=lambda: dict(TOTAL_WEIGHTS))
    ranges: dict[str, tuple[float, float]] = field(init=False)

    def __post_init__(self) -> None:
        g = np.linspace(-1.0, 1.0, self.grid)
        aa, pp = np.meshgrid(g, g, indexing="ij")
        self.ranges = {}
        for name in ("emg", "dsc", "prf"):
            v = getattr(self, name).predict(aa, pp)
            self.ranges[name] = (float(v.min()), float(v.max()))

    def _scale(self, name: str) -> float:
        lo, hi = self.ranges[name]
        # a flat surface carries no preference: it scales to 0 everywhere
        return 0.0 if hi - lo <= 1e-12 * max(1.0, abs(hi)) else 1.0 / (hi - lo)

    def normalised(self, name: str, a, p) -> np.ndarray:
        lo, _ = self.ranges[name]
        return (getattr(self, name).predict(a, p) - lo) * self._scale(name)

    def predict(self, a, p) -> np.ndarray:
        return sum(self.weights[n] * self.normalised(n, a, p) for n in ("emg", "dsc", "prf"))

    def d_da(self, a, p) -> np.ndarray:
        return sum(
            self.weights[n] * self._scale(n) * getattr(self, n).d_da(a, p)
            for n in ("emg", "dsc", "prf")
        )

    def settings(self) -> dict:
        return {
            "formula": "J_tot = 0.6*J_EMG' - 0.2*J_dsc' + 0.2*J_prf'",
            "normalisation": f"min-max of each GP mean over a {self.grid}x{self.grid} grid "
            "of [-1, 1]^2 to [0, 1]",
            "weights": dict(self.weights),
            "ranges": {k: list(v) for k, v in self.ranges.items()},
        }


def optimal_assistance(
    objective: Surface | TotalObjective,
    payloads: Sequence[float] | None = None,
    *,
    n_grid: int = 201,
) -> pd.DataFrame:
    """The maximising assistance of each payload slice, from dJ/dA = 0.

    Returns columns ``payload`` (normalised), ``payload_kg``, ``assistance_opt``,
    ``assistance_pct``, ``j_tot``, ``dj_da`` (at the optimum), ``kind`` ("interior" for a
    root of dJ/dA, "boundary" when J is maximal at an edge with no interior zero).
    """
    if payloads is None:
        payloads = np.linspace(-1.0, 1.0, 41)
    grid = np.linspace(-1.0, 1.0, n_grid)
    rows = []
    for p in np.asarray(payloads, dtype=float):
        d = objective.d_da(grid, np.full_like(grid, p))
        j = objective.predict(grid, np.full_like(grid, p))
        cands = []
        for i in np.nonzero((d[:-1] > 0) & (d[1:] <= 0))[0]:
            if d[i + 1] == 0:
                root = grid[i + 1]
            else:
                root = brentq(
                    lambda x, p=p: float(objective.d_da(np.array([x]), np.array([p]))[0]),
                    grid[i],
                    grid[i + 1],
                    xtol=1e-10,
                )
            cands.append(root)
        if cands:
            vals = [float(objective.predict(np.array([c]), np.array([p]))[0]) for c in cands]
            k = int(np.argmax(vals))
            a_opt, j_opt, kind = cands[k], vals[k], "interior"
        else:
            k = int(np.argmax(j))
            a_opt, j_opt, kind = float(grid[k]), float(j[k]), "boundary"
        rows.append(
            {
                "payload": float(p),
                "payload_kg": float(payload_kg(p)),
                "assistance_opt": float(a_opt),
                "assistance_pct": assistance_pct(float(a_opt)),
                "j_tot": j_opt,
                "dj_da": float(objective.d_da(np.array([a_opt]), np.array([p]))[0]),
                "kind": kind,
            }
        )
    return pd.DataFrame(rows)


# ------------------------------------------------------------------------ exponential fit


@dataclass(frozen=True)
class ExpFit:
    """``P = a * exp(b * A) + c`` and its goodness of fit on the payload axis."""

    a: float
    b: float
    c: float
    rmse: float
    r2: float
    n: int

    def payload(self, assistance):
        return self.a * np.exp(self.b * np.asarray(assistance, float)) + self.c

    def to_dict(self) -> dict:
        return {
            "a": self.a,
            "b": self.b,
            "c": self.c,
            "rmse": self.rmse,
            "r2": self.r2,
            "n_points": self.n,
        }


def _exp(x, a, b, c):
    return a * np.exp(b * x) + c


def fit_exponential(assistance_opt: Sequence[float], payload: Sequence[float]) -> ExpFit:
    """Least-squares ``P = a exp(b A) + c`` (scipy ``curve_fit``), the best of a few starts."""
    x = np.asarray(assistance_opt, dtype=float)
    y = np.asarray(payload, dtype=float)
    if len(x) != len(y):
        raise AnalysisError("assistance and payload must have the same length")
    if len(x) < 4:
        raise AnalysisError(
            f"the exponential fit needs at least 4 optimum points (3 parameters), got {len(x)}"
        )
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise AnalysisError("optimum points contain NaN or inf")
    if np.ptp(x) <= 1e-9:
        raise AnalysisError("all optimum points share one assistance: no curve to fit")
    best = None
    starts = [
        (PAPER["a"], PAPER["b"], PAPER["c"]),
        (1.0, 1.0, float(y.min()) - 1.0),
        (0.5, 2.0, float(y.mean())),
        (-1.0, -1.0, float(y.max()) + 1.0),
    ]
    for p0 in starts:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                popt, _ = curve_fit(_exp, x, y, p0=p0, maxfev=20000)
        except (RuntimeError, ValueError):
            continue
        sse = float(np.sum((_exp(x, *popt) - y) ** 2))
        if np.isfinite(sse) and (best is None or sse < best[0]):
            best = (sse, popt)
    if best is None:
        raise AnalysisError("the exponential fit did not converge from any start")
    sse, (a, b, c) = best
    sst = float(np.sum((y - y.mean()) ** 2))
    return ExpFit(
        a=float(a),
        b=float(b),
        c=float(c),
        rmse=math.sqrt(sse / len(x)),
        r2=1.0 - sse / sst if sst > 0 else float("nan"),
        n=len(x),
    )


def implied_assistance(a: float, b: float, c: float, payload: float = 0.0) -> float:
    """Normalised assistance where ``a exp(b A) + c = payload``: ``ln((payload - c) / a) / b``."""
    r = (payload - c) / a if a != 0 else float("nan")
    if not (r > 0) or b == 0:
        raise AnalysisError(
            f"the fit a={a:.4g}, b={b:.4g}, c={c:.4g} never reaches payload {payload:g}"
        )
    return math.log(r) / b


def implied_medium_pct(a: float, b: float, c: float) -> float:
    """The medium level (10 kg, P = 0) as a percentage of [low, strong]."""
    return assistance_pct(implied_assistance(a, b, c, 0.0))


# ------------------------------------------------------------------------ samples, tables


#: Columns of a sample table and of the samples CSV (``docs/optspace.md``).
SAMPLE_COLUMNS: tuple[str, ...] = ("metric", "assistance", "payload_kg", "value")


def read_samples_csv(path: str | Path) -> pd.DataFrame:
    """Samples ``metric, assistance, payload_kg, value[, subject_id]`` (``docs/optspace.md``).

    ``assistance`` is normalised [-1, 1] or a level name (``low``, ``medium``, ``strong``).
    Returns the table with ``assistance`` as float and ``payload`` (normalised) added.
    """
    path = Path(path)
    try:
        df = pd.read_csv(path, dtype=str, skip_blank_lines=True, comment="#")
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as e:
        raise AnalysisError(f"cannot read samples CSV {path}: {e}") from e
    df.columns = [c.strip() for c in df.columns]
    missing = [c for c in SAMPLE_COLUMNS if c not in df.columns]
    if missing:
        raise AnalysisError(f"{path}: header lacks {', '.join(missing)}")
    cols: dict[str, list] = {"metric": [], "assistance": [], "payload_kg": [], "value": []}
    for i, rec in enumerate(df.to_dict("records")):
        line = i + 2
        m = str(rec["metric"]).strip()
        if m not in METRICS:
            raise AnalysisError(f"{path}:{line}: metric {m!r}, expected one of {METRICS}")
        a = str(rec["assistance"]).strip()
        try:
            av = ASSISTANCE_LEVELS[a] if a in ASSISTANCE_LEVELS else float(a)
        except ValueError:
            raise AnalysisError(
                f"{path}:{line}: assistance {a!r} is neither a number in "
                "[-1, 1] nor low/medium/strong"
            ) from None
        if not (math.isfinite(av) and -1 - 1e-9 <= av <= 1 + 1e-9):
            raise AnalysisError(f"{path}:{line}: assistance {a!r} outside [-1, 1]")
        vals = {}
        for col in ("payload_kg", "value"):
            try:
                vals[col] = float(rec[col])
            except (TypeError, ValueError):
                raise AnalysisError(f"{path}:{line}: {col} {rec[col]!r} is not a number") from None
            if not math.isfinite(vals[col]):
                raise AnalysisError(f"{path}:{line}: {col} is not finite")
        if abs(float(normalise_payload(vals["payload_kg"]))) > 1 + 1e-9:
            raise AnalysisError(f"{path}:{line}: payload_kg {rec['payload_kg']} outside 5-15 kg")
        cols["metric"].append(m)
        cols["assistance"].append(av)
        cols["payload_kg"].append(vals["payload_kg"])
        cols["value"].append(vals["value"])
    if not cols["metric"]:
        raise AnalysisError(f"{path}: no sample rows under the header")
    out = pd.DataFrame(cols)
    if "subject_id" in df.columns:
        out.insert(1, "subject_id", df["subject_id"].astype(str).str.strip().to_numpy())
    out["payload"] = normalise_payload(out["payload_kg"].to_numpy())
    return out


def samples_from_tables(
    results: pd.DataFrame,
    questionnaire: pd.DataFrame | None = None,
    prf_samples: pd.DataFrame | None = None,
) -> pd.DataFrame:
    """The long sample table from a baseline campaign's tables.

    ``results`` (results.parquet schema): rows with ``condition`` in low/medium/strong, columns
    ``subject_id``, ``assistance`` (normalised), ``payload_kg``, ``muscle_group`` (back/leg),
    ``reduction_mean_pct``, ``reduction_peak_pct``: J_EMG is the mean over the group's muscles
    (``all``: over every muscle) per subject, condition and payload.
    ``questionnaire``: ``subject_id``, ``condition``, ``payload_kg``, ``assistance``, ``j_dsc``.
    ``prf_samples``: :func:`experiments.analysis.questionnaire.preference_samples` output.
    """
    need = [
        "subject_id",
        "condition",
        "assistance",
        "payload_kg",
        "muscle_group",
        "reduction_mean_pct",
        "reduction_peak_pct",
    ]
    missing = [c for c in need if c not in results.columns]
    if missing:
        raise AnalysisError(f"results table lacks columns {', '.join(missing)}")
    r = results[results["condition"].isin(list(ASSISTANCE_LEVELS))]
    r = r.dropna(subset=["assistance"])
    keys = ["subject_id", "condition", "assistance", "payload_kg"]
    parts = []
    for stat in ("mean", "peak"):
        col = f"reduction_{stat}_pct"
        for grp in ("back", "leg", "all"):
            sel = r if grp == "all" else r[r["muscle_group"] == grp]
            if sel.empty:
                continue
            g = sel.groupby(keys, as_index=False)[col].mean().rename(columns={col: "value"})
            g["metric"] = f"j_emg_{stat}_{grp}"
            parts.append(g)
    if questionnaire is not None and len(questionnaire):
        q = questionnaire[questionnaire["condition"].isin(list(ASSISTANCE_LEVELS))].copy()
        if "assistance" not in q.columns:
            q["assistance"] = q["condition"].map(ASSISTANCE_LEVELS)
        g = q.groupby(keys, as_index=False)["j_dsc"].mean().rename(columns={"j_dsc": "value"})
        g["metric"] = "j_dsc"
        parts.append(g)
    if prf_samples is not None and len(prf_samples):
        g = prf_samples[["subject_id", "assistance", "payload_kg", "value"]].copy()
        g["metric"] = "j_prf"
        parts.append(g)
    if not parts:
        raise AnalysisError("no samples: the results table has no low/medium/strong rows")
    out = pd.concat(parts, ignore_index=True)
    out["payload"] = normalise_payload(out["payload_kg"].to_numpy(dtype=float))
    return out[["metric", "subject_id", "assistance", "payload_kg", "payload", "value"]]


@dataclass
class OptimizationResult:
    surfaces: dict[str, GPSurface]
    objective: TotalObjective
    optima: pd.DataFrame
    fit: ExpFit | None
    emg_metric: str
    fit_error: str | None = None

    @property
    def medium_assistance(self) -> float | None:
        if self.fit is None:
            return None
        try:
            return implied_assistance(self.fit.a, self.fit.b, self.fit.c, 0.0)
        except AnalysisError:
            return None

    def grid(self, n: int = 41) -> dict:
        """Posterior means on an n x n grid (``values[i][j]`` at assistance i, payload j)."""
        g = np.linspace(-1.0, 1.0, n)
        aa, pp = np.meshgrid(g, g, indexing="ij")
        return {
            "assistance": g.tolist(),
            "payload": g.tolist(),
            "surfaces": {k: s.predict(aa, pp).tolist() for k, s in self.surfaces.items()},
            "j_tot": self.objective.predict(aa, pp).tolist(),
        }

    def to_dict(self) -> dict:
        a0 = self.medium_assistance
        fit = self.fit.to_dict() if self.fit else None
        comp = {}
        if self.fit:
            for k in ("a", "b", "c", "rmse", "r2"):
                comp[k] = {
                    "virtual": getattr(self.fit, k),
                    "paper": PAPER[k],
                    "difference": getattr(self.fit, k) - PAPER[k],
                }
        pct = assistance_pct(a0) if a0 is not None else None
        comp["medium_assistance_pct"] = {
            "virtual": pct,
            "paper": PAPER["medium_assistance_pct"],
            "difference": None if pct is None else pct - PAPER["medium_assistance_pct"],
        }
        return {
            "inputs": "assistance and payload normalised to [-1, 1] (payload (kg-10)/5)",
            "emg_metric": self.emg_metric,
            "surfaces": {k: s.settings() for k, s in self.surfaces.items()},
            "total": self.objective.settings(),
            "optimal_assistance": self.optima.to_dict("records"),
            "exponential_fit": fit,
            "exponential_fit_points": "interior optima only",
            "fit_error": self.fit_error,
            "medium_assistance": a0,
            "medium_assistance_pct": pct,
            "paper": dict(PAPER),
            "comparison": comp,
            "grid": self.grid(),
        }


def analyse(
    samples: pd.DataFrame,
    *,
    emg_metric: str = "j_emg_mean_all",
    payloads: Sequence[float] | None = None,
    restarts: int = 2,
    seed: int = 0,
    extra_metrics: Sequence[str] = (),
) -> OptimizationResult:
    """Fit the surfaces, J_tot, the optimum per payload and the exponential fit.

    ``samples``: columns ``metric``, ``assistance``, ``payload`` (both normalised) and
    ``value`` (from :func:`samples_from_tables` or :func:`read_samples_csv`). ``emg_metric``
    is the J_EMG used in J_tot (the paper's choice, "Mean All", is the default);
    ``extra_metrics`` are fitted and reported too.
    """
    need = ["metric", "assistance", "payload", "value"]
    missing = [c for c in need if c not in samples.columns]
    if missing:
        raise AnalysisError(f"sample table lacks columns {', '.join(missing)}")
    surfaces: dict[str, GPSurface] = {}
    for m in dict.fromkeys([emg_metric, "j_dsc", "j_prf", *extra_metrics]):
        s = samples[samples["metric"] == m]
        if s.empty:
            raise AnalysisError(f"no samples of {m}")
        surfaces[m] = fit_surface(
            s["assistance"], s["payload"], s["value"], restarts=restarts, seed=seed, metric=m
        )
    obj = TotalObjective(surfaces[emg_metric], surfaces["j_dsc"], surfaces["j_prf"])
    optima = optimal_assistance(obj, payloads)
    inner = optima[optima["kind"] == "interior"]
    fit, err = None, None
    try:
        fit = fit_exponential(inner["assistance_opt"], inner["payload"])
    except AnalysisError as e:
        err = str(e)
    return OptimizationResult(surfaces, obj, optima, fit, emg_metric, err)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json_atomic(path: str | Path, obj: dict) -> Path:
    """Write ``obj`` as strict JSON (no NaN) to ``path`` atomically."""
    text = json.dumps(_clean(obj), indent=2, default=_json_default, allow_nan=False) + "\n"
    return write_text_atomic(path, text)


def _clean(o):
    """NaN/inf -> None so the JSON is strict."""
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def write_optimization_json(path: str | Path, result: OptimizationResult) -> Path:
    """``optimization.json`` of a baseline campaign (atomic)."""
    return write_json_atomic(path, {**result.to_dict(), "versions": provenance()})
