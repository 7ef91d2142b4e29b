"""Grid refinement (adaptive_jax.refinement) against brute-force quadratures of the exact posterior.

References: the dense joint Gaussian likelihood of the whole record (tests/reference.py, numpy),
integrated against a normalised prior pdf on a fine midpoint grid. Refined grids of M nodes must
match its posterior mean, SD and log-evidence better than fixed grids of 10·M nodes.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import reference as ref

import adaptive_jax as aj
from adaptive_jax.refinement import (
    CoarseGrid,
    Doubling,
    GaussHermite,
    HostGrid,
    LatticeNewton,
    LocalGrid,
    RefineOptions,
    Regular,
    refine,
    refine_in_jit,
    refine_schedule,
    result_codes,
    run_refined,
)


def opts(num_nodes=7, rule=GaussHermite, **kw):
    """RefineOptions with `num_nodes` nodes of `rule` (other fields as keywords)."""
    return RefineOptions(rule=rule(num_nodes=num_nodes), **kw)


P = aj.Param


def log_uniform(name, lo, hi):
    L = math.log(hi / lo)

    def prior(th):
        x = th[name]
        return jnp.where((x >= lo) & (x <= hi), -jnp.log(x) - math.log(L), -jnp.inf)

    return prior


def bank_moments(hyps, ys, ts, names):
    r = aj.run_bank(hyps, ys, ts, save_every=len(ts))
    return float(r.log_evidence[-1, 0]), {
        k: (float(r.theta_mean[0][k][-1]), float(r.theta_sd[0][k][-1])) for k in names
    }


def errors(got, exact):
    z, mom = got
    z0, mom0 = exact
    out = [abs(z - z0)]
    for k, (m0, s0) in mom0.items():
        out += [abs(mom[k][0] - m0) / s0, abs(mom[k][1] - s0) / s0]
    return np.array(out)


# --------------------------------------------------------------------------------------------
# 1-D: random constant + white noise of unknown SD σ


LO1, HI1 = 0.01, 100.0
PRIOR1 = log_uniform("sigma", LO1, HI1)


@pytest.fixture(scope="module")
def problem_1d():
    model = aj.RandomConstant(1.0) + aj.WhiteNoise(P("sigma"))
    T = 400
    rng = np.random.default_rng(11)
    ts = np.arange(T, dtype=float)
    ys = 0.7 + 0.8 * rng.normal(size=T)
    logZ, mean, sd = ref.white_sigma_quadrature(model, ys, ts, LO1, HI1, 40000)
    exact = (logZ, {"sigma": (mean, sd)})
    return model, ys, ts, exact


@pytest.mark.parametrize("rule", [GaussHermite, Regular])
def test_1d_refined_beats_ten_times_finer_fixed_grid(problem_1d, rule):
    model, ys, ts, exact = problem_1d
    M = 5 if rule is GaussHermite else 9
    coarse = aj.Hypothesis(model, {"sigma": ref.log_midpoints(LO1, HI1, M)}, prior=PRIOR1)
    fixed = aj.Hypothesis(model, {"sigma": ref.log_midpoints(LO1, HI1, 10 * M)}, prior=PRIOR1)
    hyps, rep = refine([coarse], ys, ts, opts(M, rule, fallback=CoarseGrid()), priors=[PRIOR1])
    e = rep[0]
    assert e.status == "refined" and e.converged and e.hessian_pd, rep
    assert hyps[0].num_nodes == M and e.steps >= 1
    assert e.map_theta["sigma"] == pytest.approx(exact[1]["sigma"][0], rel=0.01)
    err_ref = errors(bank_moments(hyps, ys, ts, ["sigma"]), exact)
    err_fix = errors(bank_moments([fixed], ys, ts, ["sigma"]), exact)
    assert np.all(err_ref < err_fix), (err_ref, err_fix)
    tol = 1e-3 if rule is GaussHermite else 2e-2
    assert np.all(err_ref < tol), err_ref


def test_coarse_node_weights_given_and_explicit_node_lists(problem_1d):
    """A coarse run's node log-weights (the BankResult, or the final arrays) give the same
    refinement as evaluating the objective at the nodes; an explicit node list (with its
    prior pdf) refines to the same posterior as the product grid."""
    model, ys, ts, exact = problem_1d
    grid = ref.log_midpoints(LO1, HI1, 9)
    h = aj.Hypothesis(model, {"sigma": grid}, prior=PRIOR1)
    res = aj.run_bank([h], ys, ts, save_every=len(ts), save_nodes=True)
    runs = [
        refine([h], ys, ts, priors=[PRIOR1], coarse=c)
        for c in (None, res, [np.asarray(res.log_weights[0][-1])])
    ]
    maps = [r[1][0].map_theta["sigma"] for r in runs]
    assert maps[0] == pytest.approx(maps[1], rel=1e-6) and maps[1] == pytest.approx(maps[2])
    listed = aj.Hypothesis(model, aj.Nodes({"sigma": grid}))
    hyps, rep = refine([listed], ys, ts, priors=[PRIOR1])
    assert rep[0].status == "refined", rep
    _, mom = bank_moments(hyps, ys, ts, ["sigma"])
    m0, s0 = exact[1]["sigma"]
    assert abs(mom["sigma"][0] - m0) < 1e-3 * s0 and mom["sigma"][1] == pytest.approx(s0, rel=1e-3)


def test_outer_cells_hold_the_early_wider_posterior(problem_1d):
    """Refined on the whole record (400 samples), a regular block of ±6 Laplace SDs alone cuts
    the posterior after 16 samples (5× wider): its SD comes out ~0.6 of the exact one and the
    log-evidence 0.35 nats off. Graded outer cells out to the coarse range (the prior's
    support, 4.6 log-units each side of the mode) hold it: posterior mean, SD and log-evidence
    against the quadrature of the 16-sample record, and at the final step both are exact
    (same node count)."""
    model, ys, ts, exact = problem_1d
    coarse = aj.Hypothesis(model, {"sigma": ref.log_midpoints(LO1, HI1, 9)}, prior=PRIOR1)
    te = 16
    z_e, m_e, s_e = ref.white_sigma_quadrature(model, ys[:te], ts[:te], LO1, HI1, 40000)
    got = {}
    for name, kw in (
        ("block", Regular(num_nodes=29, width=6.0)),
        ("outer", Regular(num_nodes=13, width=6.0, outer_nodes=8)),
    ):
        hyps, rep = refine([coarse], ys, ts, RefineOptions(rule=kw, fallback=CoarseGrid()))
        assert rep[0].status == "refined" and hyps[0].num_nodes == 29, rep
        r = aj.run_bank(hyps, ys, ts, save_every=te)
        assert int(r.saved_steps[0]) == te - 1 and int(r.saved_steps[-1]) == len(ts) - 1
        got[name] = [
            (float(r.log_evidence[i, 0]), float(r.theta_mean[0]["sigma"][i]),
             float(r.theta_sd[0]["sigma"][i]))
            for i in (0, -1)
        ]  # fmt: skip
    (zb, mb, sb), (zb_f, mb_f, sb_f) = got["block"]
    (zo, mo, so), (zo_f, mo_f, so_f) = got["outer"]
    # the cut: the block alone is off early (the reason for the outer cells)
    assert abs(zb - z_e) > 0.05 and sb < 0.9 * s_e, (zb - z_e, sb / s_e)
    assert abs(zo - z_e) < 0.015, zo - z_e
    assert abs(mo - m_e) < 0.02 * s_e and so == pytest.approx(s_e, rel=0.02), (mo, m_e, so, s_e)
    z_f, (m_f, s_f) = exact[0], exact[1]["sigma"]
    for z, m, sd in ((zb_f, mb_f, sb_f), (zo_f, mo_f, so_f)):
        assert abs(z - z_f) < 1e-4 and abs(m - m_f) < 1e-3 * s_f, (z - z_f, m, m_f)
        assert sd == pytest.approx(s_f, rel=1e-3)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_graded_cell_widths(dtype):
    """n widths h0·r^k summing to D: the first one h0, a constant ratio, r = 1 (D/n each) where
    n·h0 ≥ D; in float32 too."""
    from adaptive_jax.refinement.laplace import _graded_widths

    rtol = 1e-10 if dtype == np.float64 else 1e-5
    for h0, D, n in ((0.07, 4.3, 5), (0.5, 1.0, 4), (0.01, 100.0, 3), (0.3, 0.2, 1)):
        w = np.asarray(_graded_widths(jnp.asarray(h0, dtype), jnp.asarray(D, dtype), n))
        assert w.dtype == dtype and w.shape == (n,)
        assert w.sum() == pytest.approx(D, rel=rtol)
        if n == 1:
            continue
        r = w[1:] / w[:-1]
        assert np.allclose(r, r[0], rtol=10 * rtol)
        if n * h0 >= D:
            assert np.allclose(w, D / n, rtol=rtol)
        else:
            assert w[0] == pytest.approx(h0, rel=10 * rtol) and r[0] > 1


# --------------------------------------------------------------------------------------------
# 2-D: Gauss–Markov (σ, τ) + white noise


SV = 0.3
SLO, SHI, TLO, THI = 0.05, 5.0, 0.3, 30.0


def prior2(th):
    ok = (th["s"] >= SLO) & (th["s"] <= SHI) & (th["tau"] >= TLO) & (th["tau"] <= THI)
    lp = (
        -jnp.log(th["s"]) - jnp.log(th["tau"]) - math.log(math.log(SHI / SLO) * math.log(THI / TLO))
    )
    return jnp.where(ok, lp, -jnp.inf)


def gm_loglik(S, TAU, ys):
    """Scalar Kalman filter of Gauss–Markov(s, τ) + white noise, vectorised over nodes (numpy,
    independent of the library's kernels): log-likelihood of the record at every (s, τ)."""
    phi = np.exp(-1.0 / TAU)
    x = np.zeros(np.broadcast(S, TAU).shape)
    P = S**2 + 0 * x
    Q = S**2 * (1 - phi**2)
    ll = 0.0
    for y in ys:
        x = phi * x
        P = phi**2 * P + Q
        Sv = P + SV**2
        e = y - x
        ll = ll - 0.5 * (e**2 / Sv + np.log(Sv) + math.log(2 * math.pi))
        K = P / Sv
        x = x + K * e
        P = (1 - K) * P
    return ll


@pytest.fixture(scope="module")
def problem_2d():
    model = aj.GaussMarkov(P("s"), P("tau")) + aj.WhiteNoise(SV)
    T = 1000
    rng = np.random.default_rng(5)
    ts = np.arange(T, dtype=float)
    x, xs = 0.8 * rng.normal(), []
    for _ in range(T):  # s = 0.8, τ = 4
        x = math.exp(-1 / 4) * x + 0.8 * math.sqrt(1 - math.exp(-1 / 2)) * rng.normal()
        xs.append(x)
    ys = np.array(xs) + SV * rng.normal(size=T)
    # the vectorised filter against the dense joint Gaussian (short prefix) and the loop filter
    m = ref.sample_model_batch(model, {"s": np.array([0.77]), "tau": np.array([4.4])}, ts)[0]
    short = {
        k: (v[:60] if isinstance(v, list | np.ndarray) and len(v) == T else v) for k, v in m.items()
    }
    assert gm_loglik(np.array(0.77), np.array(4.4), ys[:60]) == pytest.approx(
        ref.dense_loglik(short, ys[:60]), rel=1e-10
    )
    assert gm_loglik(np.array(0.77), np.array(4.4), ys) == pytest.approx(
        ref.loop_filter(m, ys[:, None])[0], rel=1e-10
    )

    # midpoint rule in (log s, log τ) (the prior is uniform there): a pilot pass over the whole
    # prior box, then a fine one over the sub-box holding all the mass (e^-40 cut)
    def midpoint(slo, shi, tlo, thi, n):
        S, TAU = ref.log_midpoints(slo, shi, n), ref.log_midpoints(tlo, thi, n)
        cell = math.log(shi / slo) * math.log(thi / tlo) / n**2
        L = math.log(SHI / SLO) * math.log(THI / TLO)
        return S, TAU, gm_loglik(S[:, None], TAU[None, :], ys) + math.log(cell / L)

    S, TAU, lw = midpoint(SLO, SHI, TLO, THI, 100)
    keep = lw > lw.max() - 40
    si, ti = np.flatnonzero(keep.any(1)), np.flatnonzero(keep.any(0))
    r_s, r_t = (SHI / SLO) ** (1 / 200), (THI / TLO) ** (1 / 200)
    box = (S[si[0]] / r_s, S[si[-1]] * r_s, TAU[ti[0]] / r_t, TAU[ti[-1]] * r_t)
    S, TAU, lw = midpoint(*box, 400)
    logZ = float(ref.logsumexp(lw))
    w = np.exp(lw - logZ)
    mom = {}
    for name, grid in (("s", S[:, None]), ("tau", TAU[None, :])):
        mean = float(np.sum(w * grid))
        mom[name] = (mean, math.sqrt(np.sum(w * (grid - mean) ** 2)))
    return model, ys, ts, (logZ, mom)


def test_2d_refined_beats_ten_times_finer_fixed_grid(problem_2d):
    model, ys, ts, exact = problem_2d
    M = 5  # per axis: 25 refined nodes against 16 x 16 = 256 fixed ones
    axes = {"s": ref.log_midpoints(SLO, SHI, M), "tau": ref.log_midpoints(TLO, THI, M)}
    coarse = aj.Hypothesis(model, axes, prior=prior2)
    fine = {"s": ref.log_midpoints(SLO, SHI, 16), "tau": ref.log_midpoints(TLO, THI, 16)}
    fixed = aj.Hypothesis(model, fine, prior=prior2)
    hyps, rep = refine([coarse], ys, ts, opts(M, fallback=CoarseGrid()), priors=[prior2])
    e = rep[0]
    assert e.status == "refined" and e.converged, rep
    assert isinstance(hyps[0].axis_values, tuple) and not hyps[0].product  # rotated nodes
    assert hyps[0].num_nodes == M * M
    err_ref = errors(bank_moments(hyps, ys, ts, ["s", "tau"]), exact)
    err_fix = errors(bank_moments([fixed], ys, ts, ["s", "tau"]), exact)
    assert np.all(err_ref < err_fix), (err_ref, err_fix)
    assert np.all(err_ref < 0.02), err_ref
    # Laplace SDs are close to the exact posterior SDs
    for k in ("s", "tau"):
        assert e.laplace_sd[k] == pytest.approx(exact[1][k][1], rel=0.15)


# --------------------------------------------------------------------------------------------
# The default solver (batched lattice fits) against analytic optima and the autodiff path


def gamma_bowl(dtype):
    """−log of a Gamma(a, b) density in u = log x (a correlated pair, x1 and x2 = x1·e^v):
    mode and Hessian in closed form."""
    a, b, c = 40.0, 3.0, 0.6

    def f(y, args):
        u, v = y[0], y[1]
        return (b * jnp.exp(u) - a * u) + 0.5 * (v - c * u) ** 2 / 0.04

    u_star = math.log(a / b)
    mode = np.array([u_star, c * u_star])
    # ∇²: [[a + c²/0.04, −c/0.04], [−c/0.04, 1/0.04]]
    H = np.array([[a + c * c / 0.04, -c / 0.04], [-c / 0.04, 1 / 0.04]])
    return f, mode, H


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_lattice_newton_finds_analytic_mode_and_curvature(dtype):
    f, mode, H = gamma_bowl(dtype)
    y0 = jnp.asarray([0.0, 1.5], dtype)  # ~16 and ~2 posterior SDs from the mode
    sol = optx.minimise(
        f, LatticeNewton(), y0, options={"scale": jnp.asarray([1.0, 1.0], dtype)},
        max_steps=50, throw=False,
    )  # fmt: skip
    assert sol.result == optx.RESULTS.successful
    assert sol.value.dtype == dtype
    st = sol.state
    assert bool(st.pd) and bool(st.fine)
    # distance from the analytic mode in posterior SDs (Mahalanobis in the exact Hessian)
    du = np.asarray(sol.value, float) - mode
    tol = 1e-4 if dtype == np.float64 else 2e-2
    assert math.sqrt(du @ H @ du) < tol, (sol.value, mode)
    rel = 2e-3 if dtype == np.float64 else 2e-2
    np.testing.assert_allclose(np.asarray(st.hessian, float), H, rtol=rel, atol=rel * H[0, 0])
    assert int(sol.stats["num_steps"]) <= 12


def test_lattice_newton_equals_the_autodiff_path(problem_2d):
    """Default solver against BFGS on forward-mode gradients with the autodiff Hessian."""
    model, ys, ts, exact = problem_2d
    axes = {"s": ref.log_midpoints(SLO, SHI, 5), "tau": ref.log_midpoints(TLO, THI, 5)}
    coarse = aj.Hypothesis(model, axes, prior=prior2)
    cg = CoarseGrid()
    h_lat, rep_lat = refine([coarse], ys, ts, opts(5, fallback=cg), priors=[prior2])
    bfgs = optx.BFGS(rtol=1e-5, atol=1e-5)
    h_ad, rep_ad = refine([coarse], ys, ts, opts(5, fallback=cg, solver=bfgs), priors=[prior2])
    _, rep_ex = refine([coarse], ys, ts, opts(5, fallback=cg, exact_hessian=True), priors=[prior2])
    a, b, x = rep_lat[0], rep_ad[0], rep_ex[0]
    assert a.status == b.status == x.status == "refined", (rep_lat, rep_ad, rep_ex)
    assert a.steps < b.steps
    H = np.linalg.inv(b.laplace_cov_u)
    du = a.map_u - b.map_u
    assert math.sqrt(du @ H @ du) < 1e-3  # the same mode, to 1e-3 posterior SDs
    np.testing.assert_allclose(a.laplace_cov_u, b.laplace_cov_u, rtol=5e-3)
    np.testing.assert_allclose(x.laplace_cov_u, b.laplace_cov_u, rtol=1e-6)
    # the refined banks agree with each other and with the quadrature
    z_a, m_a = bank_moments(h_lat, ys, ts, ["s", "tau"])
    z_b, m_b = bank_moments(h_ad, ys, ts, ["s", "tau"])
    assert z_a == pytest.approx(z_b, abs=1e-3)
    for k in ("s", "tau"):
        assert m_a[k][0] == pytest.approx(m_b[k][0], abs=1e-3 * m_b[k][1])
        assert m_a[k][1] == pytest.approx(m_b[k][1], rel=1e-3)
    assert np.all(errors((z_a, m_a), exact) < 0.02)


QUICK = dict(coarse_start=True, newton_tol=0.5, solver=LatticeNewton(fine=0.5, atol=0.5))


def test_coarse_start_stops_sooner_on_the_same_posterior(problem_1d):
    """`coarse_start`: the solver starts at the vertex of the parabola through the coarse
    log-posterior at the best node and its neighbours (here 6.5 posterior SDs apart), its
    first lattice laid in the parabola's SDs, so a solver that accepts a step below 0.5 SD
    from a ±1 SD lattice stops after one step. Same posterior as the default solve: mode within
    0.05 SD, Laplace SD within 5 %, and the refined bank's evidence and moments against the
    quadrature as tight as the default's."""
    model, ys, ts, exact = problem_1d
    nodes = ref.log_midpoints(LO1, HI1, 40)
    coarse = aj.Hypothesis(model, {"sigma": nodes}, prior=PRIOR1)
    cg = CoarseGrid()
    h_a, rep_a = refine([coarse], ys, ts, opts(9, Regular, fallback=cg), priors=[PRIOR1])
    h_b, rep_b = refine([coarse], ys, ts, opts(9, Regular, fallback=cg, **QUICK), priors=[PRIOR1])
    a, b = rep_a[0], rep_b[0]
    assert a.status == b.status == "refined", (rep_a, rep_b)
    assert b.steps == 1 < a.steps, (a.steps, b.steps)
    assert a.start_theta["sigma"] in nodes  # the default starts at the best node
    assert np.min(np.abs(nodes - b.start_theta["sigma"])) > 1e-3 * b.start_theta["sigma"]
    sd_u = math.sqrt(a.laplace_cov_u[0, 0])
    assert abs(b.map_u[0] - a.map_u[0]) < 0.05 * sd_u
    assert math.sqrt(b.laplace_cov_u[0, 0]) == pytest.approx(sd_u, rel=0.05)
    err_a = errors(bank_moments(h_a, ys, ts, ["sigma"]), exact)
    err_b = errors(bank_moments(h_b, ys, ts, ["sigma"]), exact)
    assert np.all(err_b < 2e-2) and np.all(err_b < err_a + 1e-3), (err_a, err_b)


def test_coarse_start_refuses_a_quadratic_that_misses_the_coarse_posterior(problem_2d):
    """In 2-D the coarse fit has residuals: on a 9 × 9 grid 4 to 10 posterior SDs apart the
    quadratic misses the 3 × 3 neighbourhood by more than half a nat, so the solver starts at
    the best node as by default (the looser solver still stops a step sooner), on the same
    posterior against the quadrature."""
    model, ys, ts, exact = problem_2d
    axes = {"s": ref.log_midpoints(SLO, SHI, 9), "tau": ref.log_midpoints(TLO, THI, 9)}
    coarse = aj.Hypothesis(model, axes, prior=prior2)
    cg = CoarseGrid()
    _, rep_a = refine([coarse], ys, ts, opts(5, fallback=cg), priors=[prior2])
    h_b, rep_b = refine([coarse], ys, ts, opts(5, fallback=cg, **QUICK), priors=[prior2])
    a, b = rep_a[0], rep_b[0]
    assert a.status == b.status == "refined", (rep_a, rep_b)
    assert b.start_theta == a.start_theta and b.steps < a.steps, (a.steps, b.steps)
    H = np.linalg.inv(a.laplace_cov_u)
    du = b.map_u - a.map_u
    assert math.sqrt(du @ H @ du) < 0.2
    np.testing.assert_allclose(b.laplace_cov_u, a.laplace_cov_u, rtol=0.1)
    assert np.all(errors(bank_moments(h_b, ys, ts, ["s", "tau"]), exact) < 0.02)


# --------------------------------------------------------------------------------------------
# Failure modes are reported and the coarse grid kept


def test_bimodal_posterior_keeps_the_coarse_grid_and_says_so(problem_1d):
    model, ys, ts, _ = problem_1d

    def bimodal(th):  # two narrow log-normal bumps at σ = 0.3 and 3; the data barely inform
        u = jnp.log(th["sigma"])
        a = -0.5 * ((u - math.log(0.3)) / 0.1) ** 2
        b = -0.5 * ((u - math.log(3.0)) / 0.1) ** 2
        return jnp.logaddexp(a, b) - u

    h = aj.Hypothesis(model, {"sigma": aj.log_axis(0.1, 10.0, 21)}, prior=bimodal)
    hyps, rep = refine([h], ys[:2], ts[:2], opts(5, fallback=CoarseGrid()), priors=[bimodal])
    e = rep[0]
    assert e.status == "multimodal" and e.multimodal and len(e.modes) == 2, rep
    assert hyps[0] is h
    peaks = sorted(m[0]["sigma"] for m in e.modes)
    assert peaks[0] == pytest.approx(0.3, rel=0.3) and peaks[1] == pytest.approx(3.0, rel=0.3)
    assert "multimodal" in str(rep)


def test_non_convergence_and_flat_posterior_are_flagged(problem_1d):
    model, ys, ts, _ = problem_1d
    h = aj.Hypothesis(model, {"sigma": ref.log_midpoints(LO1, HI1, 5)}, prior=PRIOR1)
    hyps, rep = refine(
        [h], ys, ts, RefineOptions(fallback=CoarseGrid(), max_steps=1), priors=[PRIOR1]
    )
    e = rep[0]
    assert e.status == "not_converged" and not e.converged and e.result != "successful", rep
    assert hyps[0] is h
    # no data: the posterior in u = log σ is the flat prior; Hessian 0, not positive definite
    flat = np.full_like(ys, np.nan)
    hyps, rep = refine([h], flat, ts, priors=[PRIOR1])
    assert rep[0].status == "hessian_not_pd" and rep[0].hessian_pd is False, rep
    assert hyps[0] is h


def test_mode_on_the_edge_of_the_prior_support_is_reported(problem_1d):
    """Data with σ ≈ 0.8 and a grid (hence a grid-implied prior) that stops below 0.3: the
    posterior piles up against the support's edge, where no Laplace region exists."""
    model, ys, ts, _ = problem_1d
    h = aj.Hypothesis(model, {"sigma": aj.log_axis(0.01, 0.2, 5)})
    hyps, rep = refine([h], ys, ts)
    e = rep[0]
    assert e.status == "at_boundary" and hyps[0] is h, rep
    edge = 0.2 * math.sqrt((0.2 / 0.01) ** (1 / 4))  # the outer cell edge
    assert e.map_theta["sigma"] == pytest.approx(edge, rel=0.05)


@pytest.mark.parametrize("cells, tol_sd", [(5, 0.15), (9, 0.08)])
def test_mode_on_the_edge_with_the_grid_fallback_gives_the_truncated_posterior(
    problem_1d, cells, tol_sd
):
    """The same data and grid with the HostGrid fallback: the posterior truncated to the support
    (pressed against its edge, an exponential-like tail inward) on a local midpoint grid,
    against the dense Gaussian likelihood integrated over that support (numpy). The pressed
    posterior's SD is resolved to the grid's cells: 12 % low on 5 cells, 7 % on 9."""
    model, ys, ts, _ = problem_1d
    h = aj.Hypothesis(model, {"sigma": aj.log_axis(0.01, 0.2, 5)})
    hyps, rep = refine([h], ys, ts, RefineOptions(fallback=HostGrid(num_nodes=cells)))
    e = rep[0]
    assert e.status == "truncated" and e.refined and "support's edge" in e.message, rep
    assert hyps[0] is not h and hyps[0].num_nodes == cells
    r = math.sqrt((0.2 / 0.01) ** (1 / 4))
    logZ, mean, sd = ref.white_sigma_quadrature(model, ys, ts, 0.01 / r, 0.2 * r, 40000)
    z, mom = bank_moments(hyps, ys, ts, ["sigma"])
    assert abs(mom["sigma"][0] - mean) < 0.1 * sd, (mom, mean, sd)
    assert mom["sigma"][1] == pytest.approx(sd, rel=tol_sd)
    assert z == pytest.approx(logZ, abs=0.1)
    # an interior mode is untouched by the fallback: the Laplace region as without it
    h2 = aj.Hypothesis(model, {"sigma": aj.log_axis(0.01, 100.0, 9)}, prior=PRIOR1)
    (a,), ra = refine([h2], ys, ts, RefineOptions(fallback=HostGrid()), priors=[PRIOR1])
    (b,), rb = refine([h2], ys, ts, priors=[PRIOR1])
    assert ra[0].status == rb[0].status == "refined"
    np.testing.assert_allclose(a.nodes()["sigma"], b.nodes()["sigma"], rtol=1e-12)


# --------------------------------------------------------------------------------------------
# Mean axes (regression path) are kept as they are


@pytest.fixture(scope="module")
def harmonic_problem():
    omega = 0.3
    model = aj.Harmonic(1.0, omega, P("K")) + aj.RandomWalk(0.05) + aj.WhiteNoise(P("sigma"))
    T = 300
    ts = np.arange(1, T + 1, dtype=float)
    rng = np.random.default_rng(2)
    walk = np.cumsum(0.05 * rng.normal(size=T))
    ys = np.cos(omega * ts + 1.0) + walk + 0.4 * rng.normal(size=T)
    return model, ys, ts


def test_mean_axis_is_left_untouched_and_marginalised_exactly(harmonic_problem):
    model, ys, ts = harmonic_problem
    K = aj.circular_axis(36)
    coarse = aj.Hypothesis(model, {"K": K, "sigma": aj.log_axis(0.01, 10.0, 6)})
    assert aj.bank_init([coarse]).plans[0].kind == "regression"
    hyps, rep = refine([coarse], ys, ts)
    e = rep[0]
    assert e.status == "refined" and e.cov_names == ("sigma",) and e.mean_names == ("K",), rep
    new = hyps[0]
    assert new.names == ("K", "sigma") and new.shape == (36, 7)
    np.testing.assert_array_equal(np.asarray(new.axis_values[0]), np.asarray(K))
    assert new.periods[0] == pytest.approx(2 * math.pi)
    assert aj.bank_init(hyps).plans[0].kind == "regression"
    # reference: the same K axis with a very fine σ axis over the same (grid-implied) prior,
    # log-uniform on the coarse grid's cells [0.01/√r, 10·√r]
    r = (10.0 / 0.01) ** (1 / 5)
    lo, hi = 0.01 / math.sqrt(r), 10.0 * math.sqrt(r)
    prior = log_uniform("sigma", lo, hi)

    def pr_k(th):
        return prior(th) - math.log(2 * math.pi)

    fine = aj.Hypothesis(model, {"K": K, "sigma": ref.log_midpoints(lo, hi, 1500)}, prior=pr_k)
    names = ["K", "sigma"]
    z0, m0 = bank_moments([fine], ys, ts, names)
    z1, m1 = bank_moments(hyps, ys, ts, names)
    assert z1 == pytest.approx(z0, abs=1e-3)
    for k in names:
        assert m1[k][0] == pytest.approx(m0[k][0], abs=0.01 * m0[k][1])
        assert m1[k][1] == pytest.approx(m0[k][1], rel=0.01)


def test_schedule_and_one_call_mode(harmonic_problem):
    model, ys, ts = harmonic_problem
    coarse = aj.Hypothesis(
        model, {"K": aj.circular_axis(36), "sigma": aj.log_axis(0.01, 10.0, 6)}, name="h"
    )
    hyps, reps = refine_schedule([coarse], ys, ts, schedule=[75, 150, 300])
    assert [r.record_length for r in reps] == [75, 150, 300]
    assert all(r.all_refined for r in reps), [str(r) for r in reps]
    sd = [r["h"].laplace_sd["sigma"] for r in reps]
    assert sd[0] > sd[1] > sd[2]  # the posterior narrows as the record grows
    res = run_refined(
        [coarse], ys, ts, RefineOptions(fallback=CoarseGrid()), schedule=[75, 150, 300]
    )
    direct = aj.run_bank(hyps, ys, ts)
    np.testing.assert_allclose(res.bank.log_evidence, direct.log_evidence, rtol=1e-12)
    assert res.names == ("h",) and len(res.reports) == len(res.refinements) == 3
    assert bool(res.refinement["h"].refined) and bool(res["h"]["refinement"].refined)
    assert int(res.codes()["h"]) == result_codes()["successful"]
    np.testing.assert_allclose(res["h"]["log_evidence"], direct["h"]["log_evidence"], rtol=1e-12)
    # a doubling schedule: T/16 … T (here 300 → 18, 37, 75, 150, 300)
    assert Doubling().lengths(300) == [18, 37, 75, 150, 300]
    assert Doubling(min_length=100).lengths(300) == [150, 300]
    with pytest.raises(ValueError, match="LocalGrid"):
        run_refined([coarse], ys, ts, schedule=[150, 300])


def test_bad_arguments_raise_value_error(problem_1d):
    """Bad options fail when built, naming the field; the old keywords and strings fail
    naming their replacement."""
    model, ys, ts, _ = problem_1d
    h = aj.Hypothesis(model, {"sigma": ref.log_midpoints(LO1, HI1, 5)})
    with pytest.raises(ValueError, match="rule=GaussHermite"):
        RefineOptions(rule="gauss-hermite")
    with pytest.raises(ValueError, match="priors"):
        refine([h], ys, ts, priors=[None, None])
    with pytest.raises(ValueError, match=r"Regular.width must be a finite number > 0, got 0.0"):
        Regular(width=0.0)
    with pytest.raises(ValueError, match="GaussHermite.num_nodes must be an integer >= 1"):
        GaussHermite(num_nodes={"sigma": 0})
    with pytest.raises(ValueError, match="one entry per hypothesis"):
        refine([h], ys, ts, coarse=[None, None])
    with pytest.raises(ValueError, match="shape"):
        refine([h], ys, ts, coarse=[np.zeros(3)])
    with pytest.raises(ValueError, match="'grid' HostGrid"):
        RefineOptions(fallback="grid")
    with pytest.raises(ValueError, match="HostGrid.num_nodes must be an integer >= 2, got 1"):
        HostGrid(num_nodes=1)
    with pytest.raises(ValueError, match="got HostGrid"):
        refine_in_jit([h], ys, ts, RefineOptions(fallback=HostGrid()))
    with pytest.raises(ValueError, match="got LocalGrid"):
        refine([h], ys, ts, RefineOptions(fallback=LocalGrid()))
    with pytest.raises(ValueError, match="Regular.outer_nodes must be an integer >= 0"):
        Regular(outer_nodes=-1)
    with pytest.raises(ValueError, match="RefineOptions.max_steps"):
        RefineOptions(max_steps=0)
    with pytest.raises(ValueError, match="optimistix minimiser"):
        RefineOptions(solver="bfgs")
    # the old interface names the new one
    with pytest.raises(TypeError, match=r"num_nodes=: use RefineOptions\(rule=GaussHermite"):
        refine([h], ys, ts, num_nodes=5)
    with pytest.raises(TypeError, match=r"fallback_nodes=: use .*HostGrid\(num_nodes"):
        refine_in_jit([h], ys, ts, fallback_nodes=5)
    with pytest.raises(TypeError, match="schedule=Doubling"):
        refine_schedule([h], ys, ts, refine_at="doubling")
    with pytest.raises(ValueError, match="is now schedule=Doubling"):
        refine_schedule([h], ys, ts, schedule="doubling")
    with pytest.raises(TypeError, match="options argument"):
        run_refined([h], ys, ts, refine_kwargs={"num_nodes": 5})
    with pytest.raises(ValueError, match="a dict of keywords is now RefineOptions"):
        run_refined([h], ys, ts, {"num_nodes": 5})


# --------------------------------------------------------------------------------------------
# The traceable refinement: jit, vmap over records, failures as codes, no recompilation


def test_refinement_under_jit_and_vmap_equals_the_host_path(problem_1d):
    """run_refined under jax.jit(jax.vmap(...)) over three records — two that refine,
    one without data (flat posterior: Hessian not positive definite) — against the host path
    record by record and the exact quadrature; the failed record runs on the coarse grid
    (`CoarseGrid()`) without disturbing the others; the hypothesis' own (callable) prior
    is used by default; new data do not recompile."""
    model, ys, ts, exact = problem_1d
    T = len(ts)
    # the coarse grid and options of the 1-D test above: the host path's compilation is shared
    h = aj.Hypothesis(model, {"sigma": ref.log_midpoints(LO1, HI1, 5)}, prior=PRIOR1)
    rng = np.random.default_rng(3)
    Y = np.stack([ys, -0.4 + 1.7 * rng.normal(size=T), np.full(T, np.nan)])

    @jax.jit
    def run(Y):
        def one(y):
            rr = run_refined([h], y, ts, opts(5, fallback=CoarseGrid()), save_every=T)
            o, r = rr.refinement[0], rr.bank
            return dict(
                code=o.result._value,
                u=o.map_u,
                C=o.laplace_cov_u,
                z=r.log_evidence[-1, 0],
                m=r.theta_mean[0]["sigma"][-1],
                s=r.theta_sd[0]["sigma"][-1],
            )

        return jax.vmap(one)(Y)

    out = jax.device_get(run(jnp.asarray(Y)))
    codes = result_codes()
    assert out["code"].tolist() == [codes["successful"]] * 2 + [codes["hessian_not_pd"]]
    for i in range(2):
        hyps, rep = refine([h], Y[i], ts, opts(5, fallback=CoarseGrid()), priors=[PRIOR1])
        assert rep[0].status == "refined", rep
        np.testing.assert_allclose(out["u"][i], rep[0].map_u, rtol=1e-9)
        np.testing.assert_allclose(out["C"][i], rep[0].laplace_cov_u, rtol=1e-7)
        z, mom = bank_moments(hyps, Y[i], ts, ["sigma"])
        assert out["z"][i] == pytest.approx(z, abs=1e-9)
        assert out["m"][i] == pytest.approx(mom["sigma"][0], rel=1e-9)
        assert out["s"][i] == pytest.approx(mom["sigma"][1], rel=1e-7)
    z0, mom0 = exact
    assert abs(out["z"][0] - z0) < 1e-3
    assert abs(out["m"][0] - mom0["sigma"][0]) < 1e-3 * mom0["sigma"][1]
    assert out["s"][0] == pytest.approx(mom0["sigma"][1], rel=1e-3)
    zc, momc = bank_moments([h], Y[2], ts, ["sigma"])  # the fallback: the coarse grid
    assert out["z"][2] == pytest.approx(zc, abs=1e-12)
    assert out["m"][2] == pytest.approx(momc["sigma"][0], rel=1e-12)
    run(jnp.asarray(Y[::-1] * 1.1))
    assert run._cache_size() == 1


@pytest.mark.slow  # a second large compilation (jit of vmap); the 1-D case above runs by default
def test_padded_product_layout_and_fallback_with_a_mean_axis(harmonic_problem):
    """More refined σ nodes (7) than coarse ones (6), a heading mean axis kept: refined and
    coarse share one padded product layout (zero-weight copies of a node); under vmap a
    record that refines equals the host path's hypothesis, a record without data equals the
    coarse grid. (The grids of the mean-axis test above: the host compilation is shared.)"""
    model, ys, ts = harmonic_problem
    K = aj.circular_axis(36)
    coarse = aj.Hypothesis(model, {"K": K, "sigma": aj.log_axis(0.01, 10.0, 6)})
    Y = jnp.stack([jnp.asarray(ys), jnp.full(len(ts), jnp.nan)])

    def one(y):
        hyps, oc = refine_in_jit([coarse], y, ts, RefineOptions(fallback=CoarseGrid()))
        assert hyps[0].shape == (36, 7)  # static: the padded layout
        r = aj.run_bank(hyps, y, ts, save_every=len(ts))
        return oc["h0"].result._value, r.log_evidence[-1, 0], r.theta_mean[0], r.theta_sd[0]

    code, z, m, s = jax.device_get(jax.jit(jax.vmap(one))(Y))
    codes = result_codes()
    assert code.tolist() == [codes["successful"], codes["hessian_not_pd"]]
    hyps, rep = refine([coarse], ys, ts)
    assert rep["h0"].status == "refined" and hyps[0].shape == (36, 7), rep
    z1, m1 = bank_moments(hyps, ys, ts, ["K", "sigma"])
    assert z[0] == pytest.approx(z1, abs=1e-9)
    for k in ("K", "sigma"):
        assert m[k][0] == pytest.approx(m1[k][0], rel=1e-9)
        assert s[k][0] == pytest.approx(m1[k][1], rel=1e-7)
    z2, m2 = bank_moments([coarse], np.full(len(ts), np.nan), ts, ["K", "sigma"])
    assert z[1] == pytest.approx(z2, abs=1e-12)
    assert m["sigma"][1] == pytest.approx(m2["sigma"][0], rel=1e-12)


def test_own_callable_prior_is_used_by_default_against_quadrature(problem_2d):
    """A Gauss–Markov (σ, τ) hypothesis with a callable log-uniform prior and no `priors=`:
    the refined 5 × 5 grid's log-evidence is within 0.05 nats of the quadrature (the grid-
    implied density instead would put it off by the coarse grid's interpolation error).
    (The grid of the 2-D test above: the compilation is shared.)"""
    model, ys, ts, exact = problem_2d
    axes = {"s": ref.log_midpoints(SLO, SHI, 5), "tau": ref.log_midpoints(TLO, THI, 5)}
    coarse = aj.Hypothesis(model, axes, prior=prior2)
    assert coarse.prior_pdf is prior2
    hyps, rep = refine([coarse], ys, ts, opts(5, fallback=CoarseGrid()))
    assert rep[0].status == "refined" and rep[0].log_pdf is prior2, rep
    assert hyps[0].prior_pdf is prior2  # a later refinement uses the same density
    z, mom = bank_moments(hyps, ys, ts, ["s", "tau"])
    assert abs(z - exact[0]) < 0.05, (z, exact[0])
    for k in ("s", "tau"):
        assert abs(mom[k][0] - exact[1][k][0]) < 0.05 * exact[1][k][1]


def test_traced_refinement_in_float32(problem_1d):
    """A float32 record: the refinement runs in float32 (its lattice at ±0.5 SD), converges,
    and its refined posterior agrees with the exact one to float32's digits."""
    model, ys, ts, exact = problem_1d
    h = aj.Hypothesis(model, {"sigma": ref.log_midpoints(LO1, HI1, 5)}, prior=PRIOR1)

    def one(y):
        rr = run_refined([h], y, ts.astype(np.float32), opts(5), save_every=len(ts))
        o, r = rr.refinement[0], rr.bank
        return o.result._value, o.map_u, r.theta_mean[0]["sigma"][-1], r.theta_sd[0]["sigma"][-1]

    code, u, m, s = jax.device_get(jax.jit(one)(jnp.asarray(ys, jnp.float32)))
    assert u.dtype == np.float32 and np.asarray(m).dtype == np.float32
    assert int(code) == result_codes()["successful"]
    m0, s0 = exact[1]["sigma"]
    assert abs(float(m) - m0) < 0.02 * s0 and float(s) == pytest.approx(s0, rel=0.02)


# --------------------------------------------------------------------------------------------
# No Laplace region: the local-grid fallback against brute-force quadrature

# The Monte Carlo notebook's Gauss–Markov problem: (s, τ) log-uniform on [0.1, 3] × [1, 30],
# a 7 × 7 grid of log-midpoints, T = 1000. Records 9 and 17 of 24 draws (key 7) put the
# posterior against the support's edge (τ → 30 with s → 0.1; τ → 1 with s → 0.1): the
# refinement reports at_boundary, and the coarse grid collapses onto one node there. Record 31
# of 48 (key 2024: s = 2.9, τ = 5.2) used to fail with hessian_not_pd (a sharp minimum under
# the first lattice at the coarse step, which then widened) and now refines; its posterior
# (s = 2.76 ± 0.12) is cut by the edge s = 3.
GM_RANGES = {"s": (0.1, 3.0), "tau": (1.0, 30.0)}
GM_T = 1000


def gm_prior(th):
    lp, ok = 0.0, True
    for k, (lo, hi) in GM_RANGES.items():
        lp = lp - jnp.log(th[k]) - math.log(math.log(hi / lo))
        ok = ok & (th[k] >= lo) & (th[k] <= hi)
    return jnp.where(ok, lp, -jnp.inf)


def gm_hypothesis(n):
    model = aj.GaussMarkov(P("s"), P("tau")) + aj.WhiteNoise(0.3)
    axes = {k: ref.log_midpoints(lo, hi, n) for k, (lo, hi) in GM_RANGES.items()}
    return aj.Hypothesis(model, axes, prior=gm_prior, name="GM")


def gm_record(seed, n, i):
    key = jax.random.split(jax.random.PRNGKey(seed), n)[i]
    ks, kt, kx = jax.random.split(key, 3)
    th = {
        k: jnp.exp(jax.random.uniform(kk, (), minval=math.log(lo), maxval=math.log(hi)))
        for kk, (k, (lo, hi)) in zip((ks, kt), GM_RANGES.items(), strict=True)
    }
    ts = jnp.arange(1, GM_T + 1, dtype=float)
    _, y = aj.simulate(gm_hypothesis(7).model, th, kx, ts)
    return np.asarray(y[:, 0]), np.asarray(ts)


@pytest.fixture(scope="module")
def edge_records():
    recs = [gm_record(7, 24, 9), gm_record(7, 24, 17), gm_record(2024, 48, 31)]
    Y = np.stack([r[0] for r in recs])
    ts = recs[0][1]
    dense = gm_hypothesis(100)  # brute force: 100 × 100 log-midpoint cells (7 × 7: 14 × finer)
    exact = [bank_moments([dense], y, ts, ["s", "tau"]) for y in Y]
    return Y, ts, exact


def test_edge_posteriors_fall_back_to_a_local_grid_that_matches_quadrature(edge_records):
    """Two records whose posterior lies against the prior's edge and one that used to fail
    (hessian_not_pd), under jit(vmap(run_refined(...))): the first two fail (at_boundary:
    the lattice steps keep leaving the support), the codes are counted, and the fallback — the
    local grid re-laid on its own posterior moments — matches the 100 × 100 quadrature; the
    third refines now, but the edge s = 3 cuts off more than 1e-3 of its Laplace Gaussian, so
    it gets the local grid too. Against the quadrature: log-evidence within 0.03 nats, the
    mean of s and τ within 0.05 posterior SDs, their SDs within 12 % (7 cells per axis over
    ±5 SDs cut at the edge: the tolerance is the midpoint rule's on a skewed, truncated
    posterior). The coarse 7 × 7 grid it replaces (the old fallback) has collapsed: SD of s
    below 5 % of the quadrature's."""
    Y, ts, exact = edge_records
    h = gm_hypothesis(7)

    @jax.jit
    @jax.vmap
    def run(y):
        rr = run_refined([h], y, ts, save_every=len(ts))
        o, r = rr.refinement[0], rr.bank
        mom = {k: (r.theta_mean[0][k][-1], r.theta_sd[0][k][-1]) for k in ("s", "tau")}
        return o.result._value, o.local_grid, r.log_evidence[-1, 0], mom

    code, local, z, mom = jax.device_get(run(jnp.asarray(Y)))
    codes = result_codes()
    counts = {n: int(np.sum(code == c)) for n, c in codes.items() if np.any(code == c)}
    assert counts == {"at_boundary": 2, "successful": 1}, counts
    assert code[2] == codes["successful"]
    assert local.tolist() == [True, True, True]  # the third: its Laplace block is cut at s = 3
    for i, (z0, mom0) in enumerate(exact):
        assert abs(z[i] - z0) < 0.03, (i, z[i], z0)
        for k, (m0, s0) in mom0.items():
            assert abs(mom[k][0][i] - m0) < 0.05 * s0, (i, k, mom[k][0][i], m0, s0)
            assert mom[k][1][i] == pytest.approx(s0, rel=0.12), (i, k)
        _, crs = bank_moments([h], Y[i], ts, ["s"])
        assert crs["s"][1] < 0.05 * mom0["s"][1], (i, crs, mom0)


@pytest.mark.parametrize("outer", [0, 3])
def test_local_grid_with_outer_cells_holds_the_early_posterior(edge_records, outer):
    """A local-grid fallback under a rule with outer cells (`Regular(outer_nodes=...)`) lays
    its inner cells on the whole record's posterior and adds graded cells out to the coarse
    range, as the Laplace nodes do. After 30 of the 1000 samples the posterior is far wider than
    the record's: with 3 outer cells per side (3 inner) the log-evidence there matches the
    100 × 100 quadrature of that prefix within 0.1 nats (measured +0.008; 2 outer cells −0.7,
    1: −1.0); with all 9 cells on the final posterior it is cut by more than a nat (−3.2).
    The coarse 9 × 9 grid itself is within 0.02 nats there."""
    Y, ts, _ = edge_records
    y = Y[0]  # a posterior against the prior's edge: the local grid takes over
    te = 30
    options = RefineOptions(rule=Regular(num_nodes=9 - 2 * outer, outer_nodes=outer))
    rr = run_refined([gm_hypothesis(9)], y, ts, options, save_every=te)
    assert bool(rr.refinement[0].local_grid)
    z = float(rr.bank.log_evidence[0, 0])  # after te samples
    z0 = bank_moments([gm_hypothesis(100)], y[:te], ts[:te], ["s"])[0]
    if outer:
        assert abs(z - z0) < 0.1, (z, z0)
    else:
        assert z < z0 - 1.0, (z, z0)


def test_edge_fallback_skips_the_solve_where_the_coarse_mode_is_on_the_edge(edge_records):
    """`edge_fallback` (with the quick coarse-start solver of the north-finding job): a record
    whose best coarse node lies on the grid's edge runs no lattice step (steps 0, code
    at_boundary) and goes straight to the local grid; every record's posterior still matches
    the 100 × 100 quadrature to the tolerances of the test above."""
    Y, ts, exact = edge_records
    h = gm_hypothesis(7)
    options = RefineOptions(rule=GaussHermite(num_nodes=7), edge_fallback=True, **QUICK)

    @jax.jit
    @jax.vmap
    def run(y):
        rr = run_refined([h], y, ts, options, save_every=len(ts))
        o, r = rr.refinement[0], rr.bank
        mom = {k: (r.theta_mean[0][k][-1], r.theta_sd[0][k][-1]) for k in ("s", "tau")}
        return o.result._value, o.at_edge, o.steps, o.local_grid, r.log_evidence[-1, 0], mom

    code, edge, steps, local, z, mom = jax.device_get(run(jnp.asarray(Y)))
    codes = result_codes()
    assert np.any(edge), edge  # some record has its coarse mode on the edge
    assert np.all(steps[edge] == 0) and np.all(code[edge] == codes["at_boundary"]), (steps, code)
    assert np.all(local[edge]), local
    assert np.all(steps[~edge] >= 1), steps
    for i, (z0, mom0) in enumerate(exact):
        assert abs(z[i] - z0) < 0.03, (i, z[i], z0)
        for k, (m0, s0) in mom0.items():
            assert abs(mom[k][0][i] - m0) < 0.05 * s0, (i, k, mom[k][0][i], m0, s0)
            assert mom[k][1][i] == pytest.approx(s0, rel=0.12), (i, k)


@pytest.mark.slow  # two more compilations (~20 s on 2 cores); the float64 test above is default
def test_local_grid_fallback_in_float32(edge_records):
    """The local-grid fallback on a float32 record (record 9), refinement alone: float32
    throughout, at_boundary again, and the local grid's posterior mean and SD in u equal the
    float64 run's (checked against quadrature above) to float32-sized tolerances (the lattice
    runs at ±0.5 SD in float32, so its end point, the grid's first centre, differs)."""
    Y, ts, _ = edge_records
    h = gm_hypothesis(7)

    def one(y, ts):
        _, oc = refine_in_jit([h], y, ts)
        return oc[0].result._value, oc[0].local_grid, oc[0].local_mean_u, oc[0].local_sd_u

    f32 = jax.device_get(jax.jit(one)(jnp.asarray(Y[0], jnp.float32), jnp.asarray(ts, jnp.float32)))
    f64 = jax.device_get(jax.jit(one)(jnp.asarray(Y[0]), jnp.asarray(ts)))
    assert f32[2].dtype == np.float32 and f32[3].dtype == np.float32
    assert int(f32[0]) == int(f64[0]) == result_codes()["at_boundary"]
    assert bool(f32[1]) and bool(f64[1])
    np.testing.assert_allclose(f32[2], f64[2], atol=0.05 * float(np.min(f64[3])))
    np.testing.assert_allclose(f32[3], f64[3], rtol=0.05)


# --------------------------------------------------------------------------------------------
# No oracle: the most probable hypothesis' estimate and the model average


def test_shared_estimates_most_probable_and_model_average(harmonic_problem):
    """Two hypotheses sharing the heading K and the walk state (white noise 0.4 — the truth —
    and 0.7): the most probable one's estimates, and the model average against its closed
    form computed here in numpy from the per-hypothesis posteriors (circular for K)."""
    model, ys, ts = harmonic_problem
    K = aj.circular_axis(36)
    hs = [
        aj.Hypothesis(
            aj.Harmonic(1.0, 0.3, P("K")) + aj.RandomWalk(0.05) + aj.WhiteNoise(s), {"K": K}
        )
        for s in (0.4, 0.7)
    ]
    r = aj.run_bank(hs, ys[:40], ts[:40], save_every=4)
    se = aj.shared_estimates(r)
    p = np.asarray(r.probabilities)
    assert se.param_names == ("K",) and se.state_names == ("x0",)
    np.testing.assert_array_equal(np.asarray(se.most_probable), np.argmax(p, 1))
    assert np.any((p[:, 0] > 0.05) & (p[:, 0] < 0.95))  # both hypotheses matter somewhere
    m = np.stack([np.asarray(r.theta_mean[k]["K"]) for k in range(2)], 1)
    s = np.stack([np.asarray(r.theta_sd[k]["K"]) for k in range(2)], 1)
    best = np.argmax(p, 1)
    rows = np.arange(len(p))
    np.testing.assert_allclose(se.best_theta_mean["K"], m[rows, best], rtol=1e-12)
    mbar = np.arctan2(np.sum(p * np.sin(m), 1), np.sum(p * np.cos(m), 1))
    dev = np.angle(np.exp(1j * (m - mbar[:, None])))
    np.testing.assert_allclose(se.average_theta_mean["K"], mbar, atol=1e-12)
    np.testing.assert_allclose(
        se.average_theta_sd["K"], np.sqrt(np.sum(p * (s**2 + dev**2), 1)), rtol=1e-10
    )
    x = np.stack([np.asarray(r.x_mean[k])[:, 0] for k in range(2)], 1)
    P0 = np.stack([np.asarray(r.x_cov[k])[:, 0, 0] for k in range(2)], 1)
    xbar = np.sum(p * x, 1)
    np.testing.assert_allclose(se.average_x_mean[:, 0], xbar, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(
        se.average_x_cov[:, 0, 0], np.sum(p * (P0 + (x - xbar[:, None]) ** 2), 1), rtol=1e-10
    )
    # an explicit mapping: a component only the first hypothesis has is its own estimate
    se1 = aj.shared_estimates(r, states={"walk": (0, None)})
    np.testing.assert_allclose(se1.average_x_mean[:, 0], x[:, 0], rtol=1e-12)
    with pytest.raises(ValueError, match="one index"):
        aj.shared_estimates(r, states={"walk": (0,)})
    with pytest.raises(ValueError, match="no hypothesis"):
        aj.shared_estimates(r, params=("sigma",))


def test_outer_cells_tile_to_the_range_and_leave_a_thin_gap_empty():
    """The graded outer cells tile [lo, first inner cell] exactly; a gap to the range's end
    thinner than a thousandth of an inner cell gets zero-weight nodes, not cells a rounding
    error wide (whose nodes, mapped back to θ, once coincided at the prior's edge)."""
    from adaptive_jax.refinement.laplace import _with_outer_cells

    h = 0.1
    ax = jnp.arange(5) * h  # inner cells tile [-0.05, 0.45]
    lq = jnp.log(jnp.full(5, h))
    nodes, lw = _with_outer_cells(ax, lq, h, (jnp.asarray(-1.0), jnp.asarray(0.45 + 1e-7)), 3)
    nodes, lw = np.asarray(nodes), np.asarray(lw)
    wl = np.exp(lw[:3])
    assert wl.sum() == pytest.approx(0.95, rel=1e-12)
    edges = -0.05 - np.concatenate([[0.0], np.cumsum(wl[::-1])])  # from the block outwards
    np.testing.assert_allclose(nodes[:3][::-1], 0.5 * (edges[:-1] + edges[1:]), rtol=1e-12)
    assert np.all(np.diff(wl[::-1]) >= 0)  # widths grow away from the block
    assert np.all(np.isneginf(lw[-3:])) and np.all(nodes[-3:] > 0.45)
    assert np.unique(nodes).size == nodes.size
