"""`identify`: the bank of candidate error structures over a static record."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from .._grid import Hypothesis
from ..bank import run_bank
from .components import Bias, parse_structure, structure_params, to_physical
from .decimation import choose_decimation
from .evidence import refine_parameters, refined_log_evidence
from .grids import CANDIDATES, candidate_hypotheses
from .records import as_real_record, check_quantisation, check_rate, decimate
from .result import Identification, final_decision, flicker_taus_of
from .spec import GridSpec
from .units import quantisation_variance


def even_chunks(n: int, n_saves: int, chunks=(8, 7, 9, 6, 10, 5, 11, 12, 4, 13, 14, 15, 16, 3)):
    """(save_every, chunk_size) that split n steps into equal time chunks (`chunks` tried in
    turn), so one compiled chunk serves the whole record (an unequal last chunk compiles
    again), with save_every a divisor of the chunk between n/(4 n_saves) and n/n_saves; None
    where n has no such split."""
    top = max(1, n // max(1, n_saves))
    low = max(1, n // (4 * max(1, n_saves)))
    for k in chunks:
        if n % k:
            continue
        c = n // k
        divs = [d for d in range(low, top + 1) if c % d == 0]
        if divs:
            return max(divs), c
    return None


def identify(
    data,
    rate_hz: float,
    structures: Sequence[str] = CANDIDATES,
    *,
    decimate_by: int | None = 1,
    quantisation: float | None = None,
    threshold: float = 0.99,
    grid: GridSpec | None = None,
    n_saves: int = 200,
    chunk_size: int | None = None,
    hypotheses: Sequence[Hypothesis] | None = None,
    refine: bool = True,
    evidence: str = "auto",
    screen: float = 30.0,
    progress=None,
) -> Identification:
    """Run the bank of candidate error structures over a static record.

    data: (n,) rate samples at `rate_hz` (NaN = missing); averaged in blocks of `decimate_by`
    first; `decimate_by=None`: the factor is read from the record (`choose_decimation`: the
    largest that keeps the white-noise region and the lowest GM τ node), said in `notes` and
    kept in `Identification.decimation`. `progress`: a callable (done, total) called with
    (0, total) as the bank's run starts and after each of its time chunks.

    Bad input fails early, naming the argument: `rate_hz` not finite and > 0, `data` not
    1-D, complex or not numeric (`TypeError`), ±inf samples (mark missing ones NaN), values
    whose squares overflow float64, a record without noise (constant), `quantisation` not
    finite and ≥ 0 (0 or None: none), `threshold` outside (0, 1].

    `quantisation`: the raw LSB (its q²/12 enters as a fixed white term, scaled 1/N by the
    averaging). About `n_saves` summaries are kept; long records go through the bank in
    time chunks of `chunk_size` steps (default: 50 saves' worth, a multiple of save_every).
    `refine` (default): the decided structure's parameters (the most probable one's when none
    is decided) come from its refined, continuous posterior (`refine_parameters`), not from
    the grid's nodes. `evidence`: where the end-of-record structure probabilities, and so the
    decision, come from. "grid": the bank's nodes. "refined": every candidate whose grid
    log-evidence is within `screen` nats of the best is refined (`refined_log_evidence`:
    `refine_parameters` under `grid_prior` with the soft pruning's look-alike factor) and its
    evidence taken on the refined nodes; a coarse grid underestimates it where the posterior
    is narrower than its cells (most for the five-parameter 2GM, by up to 9 nats on the
    ADIS16405 records). "auto" (default): the grid's where they decide, the refined ones where
    they do not (no structure above `threshold`), so a grid decision stands and the refinement
    is paid for only on undecided records. The probabilities over time are the grid's.
    """
    rate_hz = check_rate(rate_hz, "rate_hz")
    y_raw = as_real_record(data, "data")
    check_quantisation(quantisation)
    if not (isinstance(threshold, int | float | np.floating) and 0 < threshold <= 1):
        raise ValueError(f"threshold must be a probability in (0, 1], got {threshold!r}")
    fin = y_raw[np.isfinite(y_raw)]
    big = float(np.max(np.abs(fin))) if fin.size else 0.0
    if not big * big * max(1, y_raw.size) < 1e300:
        raise ValueError(
            f"data reaches {big:.3g}: its squares overflow float64 in the filters; rescale "
            "the record (e.g. to deg/s)"
        )
    notes: list = []
    decimation = None
    if decimate_by is None:
        decimation = choose_decimation(y_raw, rate_hz, grid=grid)
        nr = decimation.factor
        for k in range(nr, max(1, int(0.9 * nr)) - 1, -1):  # the rule is not sharp to 10 %
            if nr > 1 and n_saves > 50 and even_chunks(y_raw.shape[0] // k, n_saves):
                decimation = dataclasses.replace(decimation, factor=k, rule_factor=nr)
                break
        decimate_by = decimation.factor
        notes.append(decimation.reason)
    y = decimate(y_raw, decimate_by)
    f = float(rate_hz) / decimate_by
    n = y.shape[0]
    n_missing = int(np.sum(~np.isfinite(y)))
    if n - n_missing < 10:
        raise ValueError(
            f"record too short: {n - n_missing} finite samples after decimation by "
            f"{decimate_by} (need at least 10)"
        )
    q = quantisation / math.sqrt(decimate_by) if quantisation else None
    if evidence not in ("grid", "refined", "auto"):
        raise ValueError(f"evidence must be 'grid', 'refined' or 'auto', got {evidence!r}")
    hyps = list(hypotheses) if hypotheses is not None else None
    lookalikes: dict = {}
    if hyps is None:
        hyps = candidate_hypotheses(
            y, f, structures, quantisation=q, grid=grid, notes=notes, lookalikes=lookalikes
        )
    names = [h.name for h in hyps]
    fl_taus = flicker_taus_of(hyps)
    save_every = max(1, n // max(1, n_saves))
    even = even_chunks(n, n_saves) if chunk_size is None and n_saves > 50 else None
    if even is not None:
        save_every, chunk_size = even
    elif chunk_size is None:
        chunk_size = save_every * 50
    chunk_size = max(save_every, chunk_size // save_every * save_every)
    ts = jnp.asarray(np.arange(1, n + 1) / f)  # host-side: no compiled programs
    if progress is not None:
        progress(0, n)
    res = run_bank(
        hyps,
        jnp.asarray(y),
        ts,
        save_every=save_every,
        threshold=threshold,
        chunk_size=chunk_size,
        save_nodes=refine or evidence != "grid",
        progress=progress,
    )
    probs = np.asarray(res.probabilities)
    saved = np.asarray(res.saved_steps)
    dec = int(res.decision)
    theta, theta_sd, phys, bias = {}, {}, {}, {}
    for s in names:
        r = res[s]
        theta[s] = {k: float(np.asarray(v)[-1]) for k, v in r["theta_mean"].items()}
        theta_sd[s] = {k: float(np.asarray(v)[-1]) for k, v in r["theta_sd"].items()}
        p = to_physical(theta[s], f)
        psd = {k + "_sd": v for k, v in to_physical(theta_sd[s], f).items()}
        phys[s] = {**p, **psd}
        xm, xc = np.asarray(r["x_mean"])[-1], np.asarray(r["x_cov"])[-1]
        bias[s] = (
            {"bias_deg_s": float(xm[0]), "bias_sd_deg_s": float(math.sqrt(max(xc[0, 0], 0)))}
            if parse_structure(s).has(Bias)
            else {}
        )
    best = names[int(np.argmax(probs[-1]))]
    decided, decided_t = final_decision(probs, saved, names, threshold, f)
    p_final = log_z = None
    by_end = False  # decided by the refined end-of-record evidences alone
    refined: dict = {}  # structure -> ParameterRefinement (evidence="refined")
    if evidence == "refined" or (evidence == "auto" and decided is None):
        if hypotheses is not None:
            notes.append("hypotheses given: refined evidences without look-alike factors")
        log_z, refined = refined_log_evidence(
            hyps, y, f, np.asarray(res.log_evidence)[-1],
            [np.asarray(res.log_weights[k])[-1] for k in range(len(hyps))],
            lookalikes=lookalikes, screen=screen, notes=notes,
        )  # fmt: skip
        p_final = np.exp(log_z - np.max(log_z))
        p_final /= p_final.sum()
        best = names[int(np.argmax(p_final))]
        grid_decided, decided = decided, (best if p_final.max() > threshold else None)
        if decided is not None and decided != grid_decided:
            decided_t, by_end = float(n / f), True
            notes.append(
                f"{decided} decided by its refined evidence at the end of the record (the "
                f"grid's probabilities over time do not end above the threshold for it)"
            )
        elif decided is None:
            decided_t = None
    refinement = grid_theta = grid_theta_sd = None
    target = decided or best
    if refine and structure_params(target):
        k = names.index(target)
        refinement = refined.get(target) or refine_parameters(
            hyps[k], y, f, log_weights=np.asarray(res.log_weights[k])[-1]
        )
        if refinement.refined:
            grid_theta, grid_theta_sd = theta[target], theta_sd[target]
            theta[target], theta_sd[target] = refinement.theta, refinement.theta_sd
            p = to_physical(refinement.theta, f)
            psd = {k2 + "_sd": v for k2, v in to_physical(refinement.theta_sd, f).items()}
            phys[target] = {**p, **psd}
            bias[target] = refinement.bias
        else:
            notes.append(
                f"{target}: parameters from the grid (refinement: {refinement.status}; "
                f"{refinement.message})"
            )
    for s, pr in refined.items():  # refined evidences: the others' refined parameters too
        if refine and s != target and pr.refined:
            theta[s], theta_sd[s] = pr.theta, pr.theta_sd
            p = to_physical(pr.theta, f)
            psd = {k2 + "_sd": v for k2, v in to_physical(pr.theta_sd, f).items()}
            phys[s], bias[s] = {**p, **psd}, pr.bias
    first = names[dec] if dec >= 0 else None
    first_t = float((int(res.decision_step) + 1) / f) if dec >= 0 else None
    if decided is not None and decided == first and not by_end:
        k = names.index(first)
        later = saved >= int(res.decision_step)
        if np.all(probs[later, k] > threshold):  # the first crossing still holds
            decided_t = first_t
    return Identification(
        structures=names,
        rate_hz=f,
        raw_rate_hz=float(rate_hz),
        decimate=int(decimate_by),
        n_samples=n,
        n_missing=n_missing,
        time_s=(saved + 1) / f,
        probabilities=probs,
        decided=decided,
        decided_time_s=decided_t,
        best=best,
        theta=theta,
        theta_sd=theta_sd,
        physical=phys,
        bias=bias,
        quantisation_sd=math.sqrt(quantisation_variance(q)) if q else 0.0,
        notes=notes,
        first_crossing=first,
        first_crossing_time_s=first_t,
        flicker_taus=fl_taus,
        refinement=refinement,
        grid_theta=grid_theta,
        grid_theta_sd=grid_theta_sd,
        final_probabilities=p_final,
        log_evidence=log_z,
        decimation=decimation,
    )
