"""The result of an identification, its decision, and the identified model's Allan deviation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._models import Flicker as FlickerModel
from .._models import Sum
from .allan import theoretical_adev
from .decimation import DecimationChoice
from .evidence import ParameterRefinement


@dataclasses.dataclass
class Identification:
    """Result of `identify` (all arrays numpy). Per-sample parameters refer to `rate_hz` (the
    rate after decimation); `physical` holds them in the usual units."""

    structures: list
    rate_hz: float
    raw_rate_hz: float
    decimate: int
    n_samples: int
    n_missing: int
    time_s: np.ndarray  # (S,) time of the saved steps from the record start
    probabilities: np.ndarray  # (S, K)
    decided: str | None  # above the threshold at the end of the record
    decided_time_s: float | None  # start of its final stretch above the threshold
    best: str
    theta: dict  # per structure: {name: mean} at the end (per sample, rate_hz)
    theta_sd: dict
    physical: dict  # per structure: {name: mean}, {name_sd: sd} in the usual units
    bias: dict  # per structure: posterior mean and SD of the bias state, deg/s
    quantisation_sd: float
    notes: list
    first_crossing: str | None = None  # the first structure to pass the threshold (may lose)
    first_crossing_time_s: float | None = None
    flicker_taus: tuple = ()  # correlation times (s) of the FL terms, when FL is a candidate
    # the decided (else best) structure's parameters off the grid (`refine_parameters`): when
    # refined, theta / theta_sd / physical / bias of that structure are the refined ones and
    # the grid's are kept here
    refinement: ParameterRefinement | None = None
    grid_theta: dict | None = None
    grid_theta_sd: dict | None = None
    # the end-of-record probabilities the decision used, from the close candidates' refined
    # evidences; None: the grid's, probabilities[-1]
    final_probabilities: np.ndarray | None = None  # (K,)
    log_evidence: np.ndarray | None = None  # (K,) the refined log p(record | structure)
    decimation: DecimationChoice | None = None  # how the factor was read (decimate_by=None)

    @property
    def evidence(self) -> str:
        """Where the decision's end-of-record probabilities came from: "grid" or "refined"."""
        return "grid" if self.final_probabilities is None else "refined"

    def p_end(self, structure: str) -> float:
        """A structure's probability at the end of the record (the one the decision uses)."""
        p = self.probabilities[-1] if self.final_probabilities is None else self.final_probabilities
        return float(p[self.structures.index(structure)])

    def message(self) -> str:
        p_best = self.p_end(self.best)
        lost = ""
        if self.first_crossing is not None and (
            self.first_crossing != self.decided or self.first_crossing_time_s != self.decided_time_s
        ):
            lost = (
                f" ({self.first_crossing} first passed it at t = "
                f"{self.first_crossing_time_s:.4g} s but fell back)"
            )
        how = "; end-of-record probabilities from refined evidences" * (self.evidence != "grid")
        if self.decided is not None:
            return (
                f"decided: {self.decided} (probability > threshold from t = "
                f"{self.decided_time_s:.4g} s to the end, {self.time_s[-1]:.4g} s; "
                f"final probability {p_best:.4f}{how}){lost}"
            )
        return (
            f"no decision: no structure is above the threshold at the end of the record "
            f"({self.time_s[-1]:.4g} s){lost}; most probable {self.best} with probability "
            f"{p_best:.3f}{how}"
        )

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["time_s"] = self.time_s.tolist()
        d["probabilities"] = {
            s: self.probabilities[:, k].tolist() for k, s in enumerate(self.structures)
        }
        d["evidence"] = self.evidence
        d["final_probabilities"] = {s: self.p_end(s) for s in self.structures}
        d["grid_final_probabilities"] = {
            s: float(self.probabilities[-1, k]) for k, s in enumerate(self.structures)
        }
        if self.log_evidence is not None:
            d["log_evidence"] = dict(zip(self.structures, self.log_evidence.tolist(), strict=True))
        d["message"] = self.message()
        if self.decimation is not None:
            d["decimation"] = self.decimation.to_dict()
        return d


def flicker_taus_of(hyps) -> tuple:
    """The FL terms' correlation times of the first hypothesis that has a Flicker component."""
    for h in hyps:
        comps = h.model.components if isinstance(h.model, Sum) else (h.model,)
        for c in comps:
            if isinstance(c, FlickerModel):
                return c.taus
    return ()


def final_decision(probs, saved_steps, names, threshold, rate_hz):
    """(structure, time) of the structure above `threshold` at the last saved step and the
    start of its final unbroken stretch above it (saved steps' resolution); (None, None) if no
    structure is above the threshold at the end."""
    probs = np.asarray(probs)
    k = int(np.argmax(probs[-1]))
    if not probs[-1, k] > threshold:
        return None, None
    above = probs[:, k] > threshold
    below = np.flatnonzero(~above)
    i0 = int(below[-1]) + 1 if below.size else 0
    return names[k], float((int(saved_steps[i0]) + 1) / rate_hz)


def raw_theta(ident: Identification, structure: str | None = None) -> dict:
    """The identified per-sample parameters converted back to the raw (undecimated) rate
    (inverse of `decimated_theta`)."""
    s = structure or ident.decided or ident.best
    th = dict(ident.theta[s])
    n = ident.decimate
    if n == 1:
        return th
    s_rw = th.get("sigma_rw", 0.0) / math.sqrt(n)
    if "sigma_rw" in th:
        th["sigma_rw"] = s_rw
    if "sigma_wn" in th:
        th["sigma_wn"] = math.sqrt(n * th["sigma_wn"] ** 2 + s_rw**2 * (n * n - 1) / 6)
    return th


def model_adev(ident: Identification, taus, structure: str | None = None, min_p: float = 1e-3):
    """Allan deviation implied by the identified model at `taus`, evaluated exactly at the raw
    rate (so τ may go below one decimated sample): a given `structure`'s; by default the
    decided structure's, and where none is decided the posterior's model average, √(Σ_h P_h
    AVAR_h) over the structures of end probability above `min_p` (renormalised): a record
    that is structure h with probability P_h has that expected Allan variance."""
    q = ident.quantisation_sd * math.sqrt(12 * ident.decimate) if ident.quantisation_sd else 0.0

    def one(s):
        return theoretical_adev(
            s, raw_theta(ident, s), ident.raw_rate_hz, taus, quantisation=q,
            flicker_taus=ident.flicker_taus,
        )  # fmt: skip

    if structure is not None or ident.decided is not None:
        return one(structure or ident.decided)
    ps = {s: ident.p_end(s) for s in ident.structures if ident.p_end(s) > min_p}
    tot = sum(ps.values())
    return np.sqrt(sum(p / tot * one(s) ** 2 for s, p in ps.items()))
