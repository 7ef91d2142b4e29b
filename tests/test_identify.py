"""Sensor error identification: units, Allan deviation, decimation, identification, bad input."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import adaptive_jax as aj
from adaptive_jax import identify as idn
from adaptive_jax.apps import cli


def test_unit_conversions():
    # WN: σ = 0.4 deg/s per sample at 100 Hz → N = 0.04 deg/√s = 2.4 deg/√h
    assert idn.arw_from_sigma(0.4, 100.0) == pytest.approx(2.4)
    assert idn.sigma_from_arw(2.4, 100.0) == pytest.approx(0.4)
    # RW: σ_w = 1e-5 deg/s per sample at 100 Hz → K = 1e-4 deg/s/√s = 21.6 deg/h/√h
    assert idn.rrw_from_sigma(1e-5, 100.0) == pytest.approx(1e-4 * 3600 * 60)
    assert idn.sigma_from_rrw(21.6, 100.0) == pytest.approx(1e-5)
    # Allan-deviation readings: ADEV(1 s) = N for white noise, ADEV(3 s) = K for a walk
    n_adev = idn.theoretical_adev("WN", {"sigma_wn": 0.4}, 100.0, [1.0])[0]
    assert n_adev * 60 == pytest.approx(2.4)
    k_adev = idn.theoretical_adev("RW", {"sigma_rw": 1e-5}, 100.0, [3.0])[0]
    assert k_adev * 3600 * 60 == pytest.approx(21.6, rel=1e-4)
    ph = idn.to_physical({"sigma_wn": 0.4, "sigma_gm": 0.01, "tau_gm": 50.0}, 100.0)
    assert ph == pytest.approx({"arw_deg_sqrt_h": 2.4, "sigma_gm_deg_h": 36.0, "tau_gm_s": 50.0})
    assert idn.quantisation_variance(0.05) == pytest.approx(0.05**2 / 12)


def _adev_bruteforce(y, m):
    x = np.concatenate([[0.0], np.cumsum(y)])
    terms = [(x[i + 2 * m] - 2 * x[i + m] + x[i]) ** 2 for i in range(len(x) - 2 * m)]
    return math.sqrt(np.mean(terms) / (2 * m * m))


def test_adev_definition_and_missing():
    rng = np.random.default_rng(1)
    y = rng.normal(size=300) + 0.3
    taus, ad, n = idn.allan_deviation(y, 10.0, [0.1, 0.5, 2.0])
    for tau, a in zip(taus, ad, strict=True):
        assert a == pytest.approx(_adev_bruteforce(y, int(round(tau * 10))), rel=1e-12)
    y[100] = np.nan
    _, ad2, n2 = idn.allan_deviation(y, 10.0, [0.1])
    assert np.isfinite(ad2[0]) and n2[0] == n[0] - 2


def test_adev_against_allantools():
    at = pytest.importorskip("allantools")
    rng = np.random.default_rng(2)
    y = rng.normal(size=5000) + np.cumsum(rng.normal(scale=0.01, size=5000))
    taus, ad, _ = idn.allan_deviation(y, 10.0)
    t2, ad2, _, _ = at.oadev(y, rate=10.0, data_type="freq", taus=taus)
    np.testing.assert_allclose(t2, taus)
    np.testing.assert_allclose(ad, ad2, rtol=1e-10)


def test_theoretical_adev_closed_forms_and_gm_limits():
    m = np.array([1, 2, 10, 100, 3000, 10000])
    th = {"sigma_wn": 0.3, "sigma_rw": 1e-3, "sigma_gm": 0.1, "tau_gm": 20.0}
    f = 10.0
    np.testing.assert_allclose(idn.theoretical_adev("WN", th, f, m / f) ** 2, 0.09 / m)
    np.testing.assert_allclose(
        idn.theoretical_adev("RW", th, f, m / f) ** 2, 1e-6 * (2 * m * m + 1) / (6 * m)
    )
    # GM: continuous formula for τ ≫ dt; both branches (direct sum / closed form) agree
    tau = m / f
    x = tau / 20.0
    cont = 2 * 0.01 * 20.0 / tau * (1 - (3 - 4 * np.exp(-x) + np.exp(-2 * x)) / (2 * x))
    gm = idn.theoretical_adev("GM", th, f, tau) ** 2
    np.testing.assert_allclose(gm[2:], cont[2:], rtol=2e-2)
    a = idn._gm_avar(0.1, 20.0, f, np.array([2000]))
    b = idn._gm_avar(0.1, 20.0, f, np.array([2001]))
    assert a[0] == pytest.approx(b[0], rel=2e-3)
    # bias contributes nothing; sums add in variance
    tot = idn.theoretical_adev("WN+B+GM+RW", th, f, tau) ** 2
    parts = sum(idn.theoretical_adev(s, th, f, tau) ** 2 for s in ("WN", "RW", "GM"))
    np.testing.assert_allclose(tot, parts)


def test_theoretical_adev_matches_simulation():
    """Mean Allan variance over simulated records = the model's, within Monte Carlo error."""
    th = {"sigma_wn": 0.2, "sigma_rw": 2e-3, "sigma_gm": 0.05, "tau_gm": 5.0}
    f, n, R = 10.0, 20000, 24
    model = idn.error_model("WN+B+GM+RW", bias_sigma=1.0)
    ts = jnp.arange(1, n + 1) / f
    keys = jax.random.split(jax.random.PRNGKey(3), R)
    ys = np.asarray(jax.vmap(lambda k: aj.simulate(model, th, k, ts)[1][:, 0])(keys))
    taus = np.array([0.1, 0.5, 2.0, 10.0, 50.0, 200.0])
    av = np.array([idn.allan_deviation(y, f, taus)[1] ** 2 for y in ys])
    mean, se = av.mean(0), av.std(0, ddof=1) / math.sqrt(R)
    theory = idn.theoretical_adev("WN+B+GM+RW", th, f, taus) ** 2
    assert np.all(np.abs(mean - theory) < 4 * se + 1e-12), (mean / theory, se / theory)


def test_decimated_theta_consistent():
    th = {"sigma_wn": 0.3, "sigma_rw": 1e-3, "sigma_gm": 0.05, "tau_gm": 200.0}
    f, N = 100.0, 10
    d = idn.decimated_theta(th, N)
    tau = np.array([0.1, 1.0, 10.0, 100.0, 1000.0])
    raw = idn.theoretical_adev("WN+RW", th, f, tau)
    dec = idn.theoretical_adev("WN+RW", d, f / N, tau)
    np.testing.assert_allclose(dec, raw, rtol=1e-12)  # exact for WN + RW
    tau = tau[1:]  # GM: O(N dt / τ), from a few decimated samples on
    raw = idn.theoretical_adev("GM", th, f, tau)
    dec = idn.theoretical_adev("GM", d, f / N, tau)
    np.testing.assert_allclose(dec, raw, rtol=2e-2)
    # block means
    y = np.arange(12.0)
    y[1] = np.nan
    np.testing.assert_allclose(idn.decimate(y, 4), [(0 + 2 + 3) / 3, 5.5, 9.5])


# One record length for the identification tests at 1 Hz: the bank, its refinement and the
# dense references compile once per shape (record length, hypothesis set, saves), so tests on
# records of the same length share their compiled programs within one run.
N_REC = 3000


def _simulate(structure, th, f, n, seed):
    model = idn.error_model(structure, bias_sigma=0.5)
    ts = jnp.arange(1, n + 1) / f
    return np.asarray(aj.simulate(model, th, jax.random.PRNGKey(seed), ts)[1][:, 0])


@pytest.mark.parametrize(
    "truth,th,n",
    [
        # WN+B on the shared length (was 5000): its grid probability stays above 0.998 on
        # seeds 4-6, far from the 0.9 asserted
        ("WN+B", {"sigma_wn": 0.04}, N_REC),
        # GM: 5000 samples kept; on 3000 its Laplace nodes leave the prior's support (τ_gm's
        # posterior is too wide), so the refinement is "truncated", not "refined"
        ("WN+B+GM", {"sigma_wn": 0.04, "sigma_gm": 0.03, "tau_gm": 60.0}, 5000),
    ],
)
def test_identifies_structure_short_record(truth, th, n):
    y = _simulate(truth, th, 1.0, n, seed=4)
    r = idn.identify(y, 1.0, ["WN+B", "WN+B+RW", "WN+B+GM"], n_saves=30)
    assert r.best == truth, r.probabilities[-1]
    assert r.probabilities[-1, r.structures.index(truth)] > 0.9
    est, sd = r.theta[truth]["sigma_wn"], r.theta_sd[truth]["sigma_wn"]
    assert abs(est - 0.04) < 3 * sd + 0.01 * 0.04
    assert r.physical[truth]["arw_deg_sqrt_h"] == pytest.approx(60 * est)
    assert r.bias[truth]["bias_sd_deg_s"] > 0
    # the decided/best structure's parameters are its refined posterior's; the grid's are kept
    assert r.refinement.structure == truth and r.refinement.refined, r.refinement
    assert r.theta[truth] == r.refinement.theta and r.grid_theta is not None
    assert json.loads(json.dumps(r.to_dict()))["refinement"]["status"] == "refined"


def test_decimation_gives_same_physical_parameters():
    th = {"sigma_wn": 0.3, "sigma_rw": 1.5e-3}  # inside both grids (above detectability)
    y = _simulate("WN+B+RW", th, 10.0, 20000, seed=5)
    g = idn.GridSpec(n_wn=11, n_rw=13, wn_halfwidth=0.1)
    kw = {"grid": g, "n_saves": 10, "refine": False, "evidence": "grid"}  # the grid's posterior
    a = idn.identify(y, 10.0, ["WN+B+RW"], **kw).physical["WN+B+RW"]
    b = idn.identify(y, 10.0, ["WN+B+RW"], decimate_by=10, **kw)
    b = b.physical["WN+B+RW"]
    for k in ("arw_deg_sqrt_h", "rrw_deg_h_sqrt_h"):
        sd = math.hypot(a[k + "_sd"], b[k + "_sd"])
        assert abs(a[k] - b[k]) < 3 * sd + 0.03 * a[k], (k, a, b)
    truth = idn.to_physical(th, 10.0)
    assert a["arw_deg_sqrt_h"] == pytest.approx(truth["arw_deg_sqrt_h"], rel=0.03)
    assert a["rrw_deg_h_sqrt_h"] == pytest.approx(truth["rrw_deg_h_sqrt_h"], rel=0.6)


# ------------------------------------------------------------------------------------------
# Continuous posterior of the parameters (refinement)


def _white_record(n, seed=7, sd=0.04):
    return np.asarray(jax.random.normal(jax.random.PRNGKey(seed), (n,))) * sd


def test_grid_prior_is_a_normalised_log_uniform_density_on_the_grid():
    y = _white_record(4000)
    gm, two = idn.candidate_hypotheses(y, 1.0, ["WN+B+GM", "WN+B+2GM"])
    prior = idn.grid_prior(gm)
    nodes = {k: np.asarray(v) for k, v in gm.nodes().items()}
    lp_nodes = np.asarray(jax.vmap(prior)({k: jnp.asarray(v) for k, v in nodes.items()}))
    assert np.all(np.isfinite(lp_nodes))

    # brute-force quadrature in u = log θ over a box holding the support: ∫ p(θ) dθ = 1
    def box(v):  # the nodes' log span widened by half a step (σ_gm: over all its τ)
        u = np.unique(np.log(v))
        half = 0.5 * np.median(np.diff(u)) if v is not nodes["sigma_gm"] else 0.6
        return u[0] - half, u[-1] + half

    edges = {k: box(v) for k, v in nodes.items()}
    m = 64
    axes = {k: a + (np.arange(m) + 0.5) * (b - a) / m for k, (a, b) in edges.items()}
    mesh = np.meshgrid(*axes.values(), indexing="ij")
    U = {k: jnp.asarray(g.reshape(-1)) for k, g in zip(axes, mesh, strict=True)}
    lp = np.asarray(jax.vmap(prior)({k: jnp.exp(u) for k, u in U.items()}))
    du = np.prod([(b - a) / m for a, b in edges.values()])
    jac = sum(np.asarray(u) for u in U.values())
    assert np.sum(np.exp(lp + jac)) * du == pytest.approx(1.0, abs=0.03)
    # σ_gm's support follows its τ: half a step below the lowest σ node of that τ is outside
    t0 = float(nodes["tau_gm"][0])
    s_t0 = np.unique(nodes["sigma_gm"][nodes["tau_gm"] == t0])
    step = s_t0[1] / s_t0[0]
    th = {"sigma_wn": float(np.median(nodes["sigma_wn"])), "tau_gm": t0}
    assert np.isfinite(float(prior({**th, "sigma_gm": s_t0[0] / step**0.4})))
    assert float(prior({**th, "sigma_gm": s_t0[0] / step**0.6})) == -np.inf
    # 2GM: τ₂ > τ₁
    p2 = idn.grid_prior(two)
    n2 = {k: float(np.asarray(v)[0]) for k, v in two.nodes().items()}
    assert np.isfinite(float(p2(n2)))
    swap = {**n2, "tau_gm": n2["tau_gm2"], "tau_gm2": n2["tau_gm"]}
    assert float(p2(swap)) == -np.inf
    # float32: the same density
    th32 = {k: jnp.asarray(v[3], jnp.float32) for k, v in nodes.items()}
    assert float(prior(th32)) == pytest.approx(float(lp_nodes[3]), rel=1e-5)


def test_refined_parameters_match_dense_grid_quadrature():
    """The refined posterior (Laplace region, 5×5 Gauss–Hermite nodes) against brute force: a
    dense 41×81 product grid over the whole support of the same prior density (cell volumes ×
    pdf), laid out without the refinement's results."""
    f, n = 1.0, N_REC
    y0 = _white_record(n)
    (h,) = idn.candidate_hypotheses(y0, f, ["WN+B+RW"])
    s_rw = 3.0 * float(np.min(np.asarray(h.nodes()["sigma_rw"])))
    th = {"sigma_wn": 0.04, "sigma_rw": s_rw}
    y = _simulate("WN+B+RW", th, f, n, seed=11)
    (h,) = idn.candidate_hypotheses(y, f, ["WN+B+RW"])
    pr = idn.refine_parameters(h, y, f)
    assert pr.refined, pr
    prior = idn.grid_prior(h)
    nodes = {k: np.unique(np.asarray(v)) for k, v in h.nodes().items()}
    axes = {}  # midpoints of equal log-cells over the whole prior support (the grid's cells)
    for k, m in (("sigma_wn", 41), ("sigma_rw", 81)):
        r = math.sqrt(nodes[k][1] / nodes[k][0])
        a, b = math.log(nodes[k][0] / r), math.log(nodes[k][-1] * r)
        axes[k] = np.exp(a + (np.arange(m) + 0.5) * (b - a) / m)
    dense = aj.Hypothesis(h.model, axes, prior=prior)
    ts = jnp.arange(1, n + 1) / f
    ref = aj.run_bank([dense], jnp.asarray(y), ts, save_every=n)
    for k in axes:
        m_ref, sd_ref = float(ref.theta_mean[0][k][-1]), float(ref.theta_sd[0][k][-1])
        assert abs(pr.theta[k] - m_ref) < 0.03 * sd_ref, (k, pr.theta[k], m_ref, sd_ref)
        assert pr.theta_sd[k] == pytest.approx(sd_ref, rel=0.03), k
    # the coarse grid's mean agrees with the refined one within its SDs
    coarse = aj.run_bank([h], jnp.asarray(y), ts, save_every=n)
    assert abs(float(coarse.theta_mean[0]["sigma_rw"][-1]) - pr.theta["sigma_rw"]) < (
        3 * pr.theta_sd["sigma_rw"]
    )


def test_posterior_pressed_on_the_grid_edge_is_the_truncated_one():
    """A RW σ_w 1.5× the grid's top node: the posterior presses against the support's upper
    edge, with no Laplace region. refine_parameters follows it on a local grid on its
    principal axes cut by the support ("truncated"), against brute force: a dense 61×61
    product grid over the whole support of the same prior, then one over its own mean ± 8 SD
    (within the support)."""
    f, n = 1.0, N_REC
    (h0,) = idn.candidate_hypotheses(_white_record(n), f, ["WN+B+RW"])
    th = {"sigma_wn": 0.04, "sigma_rw": 1.5 * float(np.max(np.asarray(h0.nodes()["sigma_rw"])))}
    y = _simulate("WN+B+RW", th, f, n, seed=5)
    (h,) = idn.candidate_hypotheses(y, f, ["WN+B+RW"])
    pr = idn.refine_parameters(h, y, f)
    assert pr.status == "truncated" and pr.refined, pr
    assert "cut by the prior's support" in pr.message, pr.message
    kept = idn.refine_parameters(h, y, f, fallback=aj.CoarseGrid())
    with pytest.raises(TypeError, match="CoarseGrid"):
        idn.refine_parameters(h, y, f, fallback="grid")
    assert not kept.refined and kept.theta is None, kept
    prior = idn.grid_prior(h)
    nodes = {k: np.unique(np.asarray(v)) for k, v in h.nodes().items()}
    ts = jnp.arange(1, n + 1) / f
    box = {}  # the whole support (the grid's cells), in log
    for k in nodes:
        r = math.sqrt(nodes[k][1] / nodes[k][0])
        box[k] = (math.log(nodes[k][0] / r), math.log(nodes[k][-1] * r))
    for _ in range(2):  # dense, then dense again over its own mean ± 8 SD within the support
        axes = {k: np.exp(a + (np.arange(61) + 0.5) * (b - a) / 61) for k, (a, b) in box.items()}
        dense = aj.Hypothesis(h.model, axes, prior=prior)
        ref = aj.run_bank([dense], jnp.asarray(y), ts, save_every=n)
        mom = {k: (float(ref.theta_mean[0][k][-1]), float(ref.theta_sd[0][k][-1])) for k in box}
        for k, (a, b) in box.items():  # half-width ≥ 3 of the previous cells (log)
            c, half = math.log(mom[k][0]), max(8 * mom[k][1] / mom[k][0], 3 * (b - a) / 61)
            box[k] = (max(a, c - half), min(b, c + half))
    # (5 cells per axis on the principal axes, cut obliquely by the edge: means 0.1-0.3 SD off)
    for k, (m_ref, sd_ref) in mom.items():
        assert abs(pr.theta[k] - m_ref) < 0.35 * sd_ref, (k, pr.theta[k], m_ref, sd_ref)
        assert pr.theta_sd[k] == pytest.approx(sd_ref, rel=0.15), (k, pr.theta_sd[k], sd_ref)
    # pressed: the posterior of σ_w sits within a few SDs of the support's upper edge
    edge = nodes["sigma_rw"][-1] * math.sqrt(nodes["sigma_rw"][-1] / nodes["sigma_rw"][-2])
    assert edge - 4 * pr.theta_sd["sigma_rw"] < pr.theta["sigma_rw"] < edge


# ------------------------------------------------------------------------------------------
# Bad input and the CLI


@pytest.fixture
def npz(tmp_path):
    y = _simulate("WN+B+GM", {"sigma_wn": 0.04, "sigma_gm": 0.03, "tau_gm": 40.0}, 1.0, N_REC, 6)
    y = np.stack([y, y], 1)
    y[100:110, 0] = np.nan
    path = tmp_path / "rec.npz"
    np.savez(path, gyro=y)
    return path


def test_bad_inputs(npz, tmp_path):
    with pytest.raises(ValueError, match="has no array 'acc'"):
        idn.load_record(npz, "acc")
    with pytest.raises(ValueError, match="column 5 is out of range"):
        idn.load_record(npz, "gyro", 5)
    with pytest.raises(ValueError, match="does not exist"):
        idn.load_record(tmp_path / "nope.npz")
    with pytest.raises(ValueError, match="record too short"):
        idn.identify(np.ones(5), 1.0)
    with pytest.raises(ValueError, match="unknown component"):
        idn.identify(np.random.default_rng(0).normal(size=100), 1.0, ["WN+FOO"])
    with pytest.raises(ValueError, match="not small against"):
        idn.candidate_hypotheses(np.random.default_rng(0).normal(size=100), 1.0, quantisation=3.0)
    for argv, msg in [
        (["--key", "acc"], "no array 'acc'"),
        (["--column", "2"], "out of range"),
        (["--max-samples", "5"], "record too short"),
    ]:
        with pytest.raises(SystemExit, match=msg):
            cli.main(["identify", "--data", str(npz), "--rate", "1", *argv])


def test_cli_nan_record_and_short_record(npz, tmp_path, capsys):
    js, fig = tmp_path / "out.json", tmp_path / "out.png"
    argv = ["identify", "--data", str(npz), "--rate", "1", "--hypotheses", "WN+B", "WN+B+GM"]
    assert cli.main([*argv, "--json", str(js), "--plot", str(fig)]) == 0
    out = json.loads(js.read_text())
    assert out["n_missing"] == 10
    assert set(out["final_probabilities"]) == {"WN+B", "WN+B+GM"}
    assert "arw_deg_sqrt_h" in out["physical"]["WN+B"] and fig.stat().st_size > 0
    assert all(np.isfinite(v) for v in out["final_probabilities"].values())
    first = capsys.readouterr().out  # the parameters' source is said: refined, or why not
    assert "parameters from its refined posterior" in first or "(refinement: " in first
    assert out["refinement"]["structure"] in ("WN+B", "WN+B+GM")
    # too short for any decision: said, not crashed (and GM left out, with a note)
    assert cli.main([*argv, "WN+B+RW", "--max-samples", "40", "--no-refine"]) == 0
    text = capsys.readouterr().out
    assert "refined posterior" not in text
    # (the RW grid starts at the 40-sample record's detectability limit, so WN+B may win)
    assert ("no decision" in text or "decided" in text) and "WN+B+GM left out" in text


def test_real_data_small():
    folder = idn.data_folder()
    if folder is None:
        pytest.skip("ADIS16405 data absent (../shared/data/adis16405 or $ADAPTIVE_JAX_DATA)")
    y = np.load(folder / "imu1_gyro.npz")["gyro"][:100000, 0]
    r = idn.identify(y, 100.0, ["WN+B", "WN+B+GM"], decimate_by=100, quantisation=0.05)
    s = r.best
    _, ad1, _ = idn.allan_deviation(y, 100.0, [1.0])
    white = math.hypot(r.theta[s]["sigma_wn"], r.quantisation_sd)
    assert idn.arw_from_sigma(white, r.rate_hz) == pytest.approx(60 * ad1[0], rel=0.15)


def test_decided_is_the_structure_above_threshold_at_the_end():
    names = ["WN+B", "WN+B+RW", "WN+B+GM"]
    saved = np.array([9, 19, 29, 39, 49])  # 0-based steps, 1 Hz
    # WN+B crosses first (t = 20 s) and falls back; WN+B+GM holds from t = 40 s to the end
    p = np.array(
        [[0.5, 0.2, 0.3], [0.995, 0.0, 0.005], [0.3, 0.0, 0.7], [0.0, 0.0, 1.0], [0, 0, 1]]
    )
    assert idn.final_decision(p, saved, names, 0.99, 1.0) == ("WN+B+GM", 40.0)
    assert idn.final_decision(p[:3], saved[:3], names, 0.99, 1.0) == (None, None)
    r = idn.Identification(
        structures=names, rate_hz=1.0, raw_rate_hz=1.0, decimate=1, n_samples=50, n_missing=0,
        time_s=(saved + 1.0), probabilities=p, decided="WN+B+GM", decided_time_s=40.0,
        best="WN+B+GM", theta={}, theta_sd={}, physical={}, bias={}, quantisation_sd=0.0,
        notes=[], first_crossing="WN+B", first_crossing_time_s=20.0,
    )  # fmt: skip
    msg = r.message()
    assert msg.startswith("decided: WN+B+GM") and "from t = 40 s" in msg
    assert "WN+B first passed it at t = 20 s but fell back" in msg
    d = r.to_dict()
    assert d["decided"] == "WN+B+GM" and d["first_crossing"] == "WN+B"
    # on a real run: the decided structure is above the threshold at the end
    y = np.asarray(jax.random.normal(jax.random.PRNGKey(3), (N_REC,))) * 0.1
    # (10 saves: the shapes of the evidence-mode test's grid runs, compiled once)
    ident = idn.identify(
        y, 1.0, ["WN+B", "WN+B+RW"], threshold=0.6, n_saves=10, refine=False, evidence="grid"
    )
    if ident.decided is not None:
        k = ident.structures.index(ident.decided)
        assert ident.probabilities[-1, k] > 0.6
        assert ident.decided_time_s >= ident.first_crossing_time_s


def test_soft_pruning_prior_mass_and_nested_truth():
    """Soft pruning: the look-alike nodes (those a hard-pruned grid leaves out) hold exactly
    the set prior mass of their hypothesis, and a nested RW truth is no longer held at
    1/(1 + f) by the bigger structure's look-alikes."""
    f, n = 1.0, 2500
    y0 = np.asarray(jax.random.normal(jax.random.PRNGKey(7), (n,))) * 0.04
    both = ["WN+B+RW", "WN+B+GM+RW"]
    m = 0.02
    soft = idn.candidate_hypotheses(y0, f, both, grid=idn.GridSpec(lookalike_mass_gmrw=m))
    hard = idn.candidate_hypotheses(y0, f, both, grid=idn.GridSpec(prune=True))
    flat = idn.candidate_hypotheses(
        y0, f, both, grid=idn.GridSpec(lookalike_mass_gmrw=None, lookalike_mass_2gm=None)
    )
    s, h = soft[1], hard[1]
    assert s.num_nodes == flat[1].num_nodes > h.num_nodes
    w = np.exp(np.asarray(s.log_prior))
    sn = np.stack([np.asarray(v) for v in s.nodes().values()], 1)
    hn = np.stack([np.asarray(v) for v in h.nodes().values()], 1)
    kept = np.array([np.any(np.all(np.isclose(hn, row, rtol=1e-12), 1)) for row in sn])
    assert kept.sum() == h.num_nodes
    assert w.sum() == pytest.approx(1.0)
    assert w[~kept].sum() == pytest.approx(m, rel=1e-10)
    np.testing.assert_allclose(w[kept], (1 - m) / kept.sum(), rtol=1e-10)
    np.testing.assert_allclose(w[~kept], m / (~kept).sum(), rtol=1e-10)
    np.testing.assert_allclose(np.exp(np.asarray(soft[0].log_prior)), 1 / soft[0].num_nodes)
    # a WN+B+RW truth on an RW node: uniform priors stall, soft pruning decides
    rw = float(np.unique(np.asarray(s.nodes()["sigma_rw"]))[1])
    y = _simulate("WN+B+RW", {"sigma_wn": 0.04, "sigma_rw": rw}, f, n, seed=8)
    kw = {"n_saves": 5, "refine": False, "evidence": "grid"}  # the grid's probabilities
    p_flat = idn.identify(y, f, hypotheses=flat, **kw).probabilities[-1, 0]
    p_soft = idn.identify(y, f, hypotheses=soft, **kw).probabilities[-1, 0]
    assert p_soft > 0.99 > p_flat, (p_soft, p_flat)


def test_flicker_structure_units_and_band():
    assert idn.structure_params("WN+B+FL+RW") == ("sigma_wn", "sigma_rw", "b_fl")
    assert idn.to_physical({"b_fl": 0.01}, 7.0) == pytest.approx({"bias_instability_deg_h": 36.0})
    band = idn.flicker_band(10000, 1.0)  # 10 samples .. the record, one term per decade
    np.testing.assert_allclose(band, [10.0, 100.0, 1000.0, 10000.0])
    assert idn.flicker_band(15, 1.0) == ()
    with pytest.raises(ValueError, match="flicker_taus"):
        idn.error_model("WN+B+FL")
    with pytest.raises(ValueError, match="flicker_taus"):
        idn.theoretical_adev("FL", {"b_fl": 1.0}, 1.0, [1.0])
    # the FL model's Allan variance is its GM terms' (stationary variances B² Δ/π)
    th = {"b_fl": 0.02}
    t = np.array([1.0, 30.0, 300.0])
    gm = sum(
        idn.theoretical_adev("GM", {"sigma_gm": 0.02 * math.sqrt(math.log(10) / math.pi),
                                    "tau_gm": tk}, 1.0, t) ** 2
        for tk in band
    )  # fmt: skip
    np.testing.assert_allclose(idn.theoretical_adev("FL", th, 1.0, t, flicker_taus=band) ** 2, gm)


def test_flicker_adev_matches_simulation():
    """Mean Allan variance of simulated WN+B+FL+RW records = the model's, within MC error."""
    th = {"sigma_wn": 0.2, "sigma_rw": 1e-3, "b_fl": 0.05}
    f, n, R = 1.0, 20000, 24
    band = idn.flicker_band(n, f)
    model = idn.error_model("WN+B+FL+RW", bias_sigma=1.0, flicker_taus=band)
    ts = jnp.arange(1, n + 1) / f
    keys = jax.random.split(jax.random.PRNGKey(5), R)
    ys = np.asarray(jax.vmap(lambda k: aj.simulate(model, th, k, ts)[1][:, 0])(keys))
    taus = np.array([1.0, 10.0, 100.0, 1000.0])
    av = np.array([idn.allan_deviation(y, f, taus)[1] ** 2 for y in ys])
    mean, se = av.mean(0), av.std(0, ddof=1) / math.sqrt(R)
    theory = idn.theoretical_adev("WN+B+FL+RW", th, f, taus, flicker_taus=band) ** 2
    assert np.all(np.abs(mean - theory) < 4 * se), (mean / theory, se / theory)


def test_identifies_flicker_and_its_bias_instability():
    f, n = 1.0, 2500
    band = idn.flicker_band(n, f)
    b = 0.02
    model = idn.error_model("WN+B+FL", bias_sigma=0.5, flicker_taus=band)
    ts = jnp.arange(1, n + 1) / f
    y = np.asarray(aj.simulate(model, {"sigma_wn": 0.04, "b_fl": b}, jax.random.PRNGKey(9), ts)[1])
    notes = []
    cands = ["WN+B", "WN+B+FL", "WN+B+FL+RW"]
    hyps = idn.candidate_hypotheses(y[:, 0], f, cands, notes=notes)
    assert [h.name for h in hyps] == cands
    assert any(s.startswith("WN+B+FL+RW:") and "share prior mass" in s for s in notes), notes
    # the grid's probabilities and parameters (the refinement has its own tests)
    r = idn.identify(y[:, 0], f, hypotheses=hyps, n_saves=10, refine=False, evidence="grid")
    assert r.best == "WN+B+FL", r.probabilities[-1]
    assert r.flicker_taus == band
    est, sd = r.theta["WN+B+FL"]["b_fl"], r.theta_sd["WN+B+FL"]["b_fl"]
    assert abs(est - b) < 3 * sd + 0.2 * b  # nodes ×1.36 apart: at most half a cell off
    assert r.physical["WN+B+FL"]["bias_instability_deg_h"] == pytest.approx(est * 3600)


@pytest.mark.slow
def test_real_record_imu1z_full_default_set():
    """The ADIS16405 record that set the old GM+RW look-alike trade-off: on the default grids
    its GM+RW fit sits on a detectable node, so it is decided at the low look-alike mass and
    the identified model's Allan deviation is within 25 % of the data's over τ 0.1-300 s."""
    folder = idn.data_folder()
    if folder is None:
        pytest.skip("ADIS16405 data absent (../shared/data/adis16405 or $ADAPTIVE_JAX_DATA)")
    y = np.load(folder / "imu1_gyro.npz")["gyro"][:, 2]
    r = idn.identify(y, 100.0, decimate_by=100, quantisation=0.05, n_saves=20)
    assert r.decided == "WN+B+GM+RW", r.probabilities[-1]
    taus = np.geomspace(0.1, 300, 25)
    _, ad, _ = idn.allan_deviation(y, 100.0, taus)
    assert np.max(np.abs(idn.model_adev(r, taus) / ad - 1)) < 0.25


# --------------------------------------------------------------------------------------------
# Refined evidences (structure probabilities off the grid)


def _softmax(lz):
    p = np.exp(np.asarray(lz) - np.max(lz))
    return p / p.sum()


def test_lookalike_density_is_the_soft_pruning_as_a_normalised_density():
    """The continuous look-alike factor flags the grid's look-alike nodes exactly, its
    divergence matches a numpy loop over the family, and under an exact sampler of the
    log-uniform prior (not the construction's box draws) the factor keeps the prior normalised
    with the look-alike region holding its set mass."""
    y0 = _white_record(4000)
    la = {}
    (h,) = idn.candidate_hypotheses(y0, 1.0, ["WN+B+GM+RW"], lookalikes=la)
    d = la["WN+B+GM+RW"]()
    nodes = {k: jnp.asarray(v) for k, v in h.nodes().items()}
    lp = np.asarray(h.log_prior)
    look = lp < lp.max() - 1e-9
    assert 0 < look.sum() < look.size
    mk = np.asarray(jax.lax.map(d.min_kl, nodes, batch_size=256))
    np.testing.assert_array_equal(mk < d.kl_min, look)
    # off the nodes: numpy spectra from the components, weighted Whittle divergence, a loop
    th = {k: float(np.exp(np.mean(np.log(np.asarray(v))))) for k, v in h.nodes().items()}
    om, wts = np.asarray(d.om), np.asarray(d.wts)
    q = (
        idn._spectrum("WN", th["sigma_wn"], 1.0, om)
        + d.q_var
        + idn._spectrum("RW", th["sigma_rw"], 1.0, om)
        + idn._spectrum("GM", (th["sigma_gm"], th["tau_gm"]), 1.0, om)
    )
    best = np.inf
    for fam in d.families:
        for p_spec in np.asarray(fam):
            r = p_spec / q
            best = min(best, float(np.sum(wts * (r - 1 - np.log(r)))))
    assert float(d.min_kl({k: jnp.asarray(v) for k, v in th.items()})) == pytest.approx(best)
    # normalisation, by direct draws from the log-uniform prior: log τ, then log σ_gm on its
    # τ's span, the others on theirs
    pr = idn.grid_prior(h)
    rng = np.random.default_rng(3)
    N = 20000
    U = {k: rng.uniform(float(pr.lo[k]), float(pr.hi[k]), N) for k in ("sigma_wn", "sigma_rw")}
    U["tau_gm"] = rng.uniform(float(pr.lo["tau_gm"]), float(pr.hi["tau_gm"]), N)
    lo = np.interp(U["tau_gm"], np.asarray(pr.log_tau["sigma_gm"]), np.asarray(pr.lo["sigma_gm"]))
    hi = np.interp(U["tau_gm"], np.asarray(pr.log_tau["sigma_gm"]), np.asarray(pr.hi["sigma_gm"]))
    U["sigma_gm"] = lo + rng.uniform(size=N) * (hi - lo)
    draws = {k: jnp.asarray(np.exp(u)) for k, u in U.items()}
    factor = np.exp(np.asarray(jax.lax.map(d, draws, batch_size=500)))
    in_region = np.asarray(jax.lax.map(d.min_kl, draws, batch_size=500)) < d.kl_min
    # (2 % of this short record's prior is outside the region, so either estimate is noisy:
    # SD 0.047 for these draws, about 0.04 for the construction's)
    assert np.mean(factor) == pytest.approx(1.0, abs=0.15)
    # the region holds about the set mass (more than 0.001: the smoothed edge lets some in)
    assert 1e-3 < np.mean(in_region * factor) < 3e-3
    # the region's edge stays at kl_min: 3 nats inside it the factor is within 5 % (of its
    # log range) of the deep-inside level, 3 nats outside within 5 % of the far level
    lo_f, hi_f = float(d.log_look), float(d.log_rest)
    assert hi_f - lo_f > 6
    inside, outside = mk < d.kl_min - 3, mk > d.kl_min + 3
    f_nodes = np.asarray(jax.lax.map(d, nodes, batch_size=256))
    assert inside.any() and outside.any()
    assert np.all(f_nodes[inside] < lo_f + 0.05 * (hi_f - lo_f))
    assert np.all(f_nodes[outside] > hi_f - 0.05 * (hi_f - lo_f))
    # inside the support the prior with the factor is the log-uniform one times it
    with_f = idn.grid_prior(h, d)
    t0 = {k: v[5] for k, v in nodes.items()}
    assert float(with_f(t0)) == pytest.approx(float(pr(t0)) + float(d(t0)), abs=1e-12)
    # float32: the same factor
    t32 = {k: jnp.asarray(v, jnp.float32) for k, v in t0.items()}
    assert float(d(t32)) == pytest.approx(float(d(t0)), abs=2e-3)


def test_refined_evidence_matches_dense_quadrature():
    """WN+B (σ_wn alone) on a white record: the refined log-evidence against the midpoint rule
    in log σ (20000 cells) over the exact Gaussian likelihood of y ~ N(0, σ² I + s_b² 11ᵀ)
    under the same log-uniform prior."""
    from adaptive_jax.bank import run_bank

    n = N_REC  # any length: the reference is exact (the refinement's compiled shapes)
    y = _white_record(n, seed=11) + 0.3
    (h,) = idn.candidate_hypotheses(y, 1.0, ["WN+B"])
    ts = jnp.arange(1, n + 1) / 1.0
    res = run_bank([h], jnp.asarray(y), ts, save_every=n, save_nodes=True)
    lz_grid = np.asarray(res.log_evidence[-1])
    lz, reps = idn.refined_log_evidence([h], y, 1.0, lz_grid, [np.asarray(res.log_weights[0][-1])])
    assert reps["WN+B"].refined
    s_b = 10.0 * (abs(float(np.mean(y))) + float(np.std(y))) + 1e-12  # the bias prior's SD
    pr = idn.grid_prior(h)
    a, b = float(pr.lo["sigma_wn"]), float(pr.hi["sigma_wn"])
    u = a + (np.arange(20000) + 0.5) * (b - a) / 20000
    v = np.exp(2 * u)[:, None]
    ss, sy = float(np.sum(y**2)), float(np.sum(y))
    quad = ss / v - s_b**2 * sy**2 / (v * (v + n * s_b**2))
    logdet = (n - 1) * np.log(v) + np.log(v + n * s_b**2)
    loglik = -0.5 * (quad + logdet + n * math.log(2 * math.pi))[:, 0]
    top = loglik.max()
    ref = top + math.log(np.mean(np.exp(loglik - top)))  # × du / (b − a): the prior's mass
    assert lz[0] == pytest.approx(ref, abs=0.02)


def test_identify_evidence_modes():
    """The "auto" mode keeps a grid decision and refines an undecided record."""
    y = _white_record(N_REC, seed=5, sd=0.1)
    both = ["WN+B", "WN+B+RW"]
    r = idn.identify(y, 1.0, both, n_saves=10, evidence="auto", refine=False)
    assert r.decided == "WN+B" and r.evidence == "grid" and r.final_probabilities is None
    r = idn.identify(y, 1.0, both, n_saves=10, evidence="auto", threshold=1 - 1e-12)
    assert r.decided is None and r.evidence == "refined"
    assert r.final_probabilities.sum() == pytest.approx(1.0)
    d = json.loads(json.dumps(r.to_dict()))
    assert set(d["final_probabilities"]) == set(d["grid_final_probabilities"]) == set(both)
    assert r.p_end("WN+B") == pytest.approx(d["final_probabilities"]["WN+B"])
    with pytest.raises(ValueError, match="evidence"):
        idn.identify(y, 1.0, both, evidence="dense")


@pytest.mark.slow  # two refinements of a 4-parameter structure (~80 CPU s); the default run
# keeps the grid-level nested truth (test_soft_pruning_prior_mass_and_nested_truth), the
# look-alike density (test_lookalike_density_is_the_soft_pruning_as_a_normalised_density) and
# the refined evidence against quadrature (test_refined_evidence_matches_dense_quadrature)
def test_refined_evidence_decides_a_nested_truth_with_the_lookalike_factor():
    """With the look-alike factor the refined evidences still decide a nested RW truth, without
    it the bigger structure's look-alikes take probability from it (the reason for the
    factor)."""
    from adaptive_jax.bank import run_bank

    # a nested RW truth against GM+RW; 3000 samples (was 5000): the grid still gives the
    # truth 0.99993, the refined evidences with the factor 0.99988 and without it 0.92 (seed 8)
    n = N_REC
    y0 = _white_record(n)
    (rw_h,) = idn.candidate_hypotheses(y0, 1.0, ["WN+B+RW"])
    rw = float(np.unique(np.asarray(rw_h.nodes()["sigma_rw"]))[1])
    y = _simulate("WN+B+RW", {"sigma_wn": 0.04, "sigma_rw": rw}, 1.0, n, seed=8)
    la = {}
    hyps = idn.candidate_hypotheses(y, 1.0, ["WN+B+RW", "WN+B+GM+RW"], lookalikes=la)
    ts = jnp.arange(1, n + 1) / 1.0
    res = run_bank(hyps, jnp.asarray(y), ts, save_every=n, save_nodes=True)
    args = (hyps, y, 1.0, np.asarray(res.log_evidence[-1]))
    lw = [np.asarray(w[-1]) for w in res.log_weights]
    p_with = _softmax(idn.refined_log_evidence(*args, lw, lookalikes=la)[0])
    p_without = _softmax(idn.refined_log_evidence(*args, lw)[0])
    assert float(res.probabilities[-1, 0]) > 0.99
    assert p_with[0] > 0.99 and p_without[0] < p_with[0], (p_with, p_without)


def test_undecided_model_adev_is_the_posterior_model_average():
    """No structure decided: the model's Allan variance is Σ_h P_h AVAR_h over the structures
    above min_p (renormalised); decided: the decided structure's alone."""
    names = ["WN+B", "WN+B+RW", "WN+B+GM"]
    p_end = np.array([0.6, 0.3999, 1e-4])
    theta = {
        "WN+B": {"sigma_wn": 0.04},
        "WN+B+RW": {"sigma_wn": 0.04, "sigma_rw": 1e-3},
        "WN+B+GM": {"sigma_wn": 0.04, "sigma_gm": 0.05, "tau_gm": 30.0},
    }
    r = idn.Identification(
        structures=names, rate_hz=1.0, raw_rate_hz=1.0, decimate=1, n_samples=100,
        n_missing=0, time_s=np.array([100.0]), probabilities=p_end[None, :], decided=None,
        decided_time_s=None, best="WN+B", theta=theta, theta_sd={}, physical={}, bias={},
        quantisation_sd=0.0, notes=[],
    )  # fmt: skip
    taus = np.array([1.0, 10.0, 50.0])
    # closed forms (per-sample σ at 1 Hz): WN σ²/τ, RW + σ_w² (2τ² + 1) / (6τ)
    wn = 0.04**2 / taus
    rw = wn + 1e-6 * (2 * taus**2 + 1) / (6 * taus)
    want = np.sqrt((0.6 * wn + 0.3999 * rw) / 0.9999)  # GM's 1e-4 is below min_p
    np.testing.assert_allclose(idn.model_adev(r, taus), want, rtol=1e-10)
    np.testing.assert_allclose(idn.model_adev(r, taus, "WN+B"), np.sqrt(wn), rtol=1e-10)
    r.decided = "WN+B+RW"
    np.testing.assert_allclose(idn.model_adev(r, taus), np.sqrt(rw), rtol=1e-10)


# --------------------------------------------------------------------------------------------
# Bad input says what is wrong (each case once returned NaN, a crash or a dropped part)


def _small(n=400, seed=0):
    return np.random.default_rng(seed).normal(size=n) * 0.04


@pytest.mark.parametrize(
    "kwargs,exc,msg",
    [
        ({"rate_hz": 0.0}, ValueError, "rate_hz must be a finite sample rate > 0"),
        ({"rate_hz": -1.0}, ValueError, "rate_hz must be a finite sample rate > 0"),
        ({"rate_hz": float("nan")}, ValueError, "rate_hz must be a finite sample rate > 0"),
        ({"data": np.ones(400)}, ValueError, "no noise.*every finite sample is 1"),
        ({"data": np.zeros(400)}, ValueError, "no noise"),
        ({"quantisation": float("nan")}, ValueError, "quantisation must be the sensor's LSB"),
        ({"quantisation": -0.05}, ValueError, "quantisation must be the sensor's LSB"),
        ({"data": "inf5"}, ValueError, "1 infinite sample.*index 5.*NaN"),
        ({"data": _small() * (1 + 1j)}, TypeError, "complex.*data.real"),
        ({"data": _small().astype(str)}, TypeError, "numeric array"),
        ({"data": np.stack([_small(), _small()], 1)}, ValueError, "1-D.*shape \\(400, 2\\)"),
        ({"data": _small() * 1e160}, ValueError, "overflow float64"),
        ({"threshold": 1.5}, ValueError, "threshold must be a probability"),
        ({"decimate_by": 0}, ValueError, "decimation factor must be a positive integer"),
    ],
)
def test_identify_refuses_bad_input_naming_it(kwargs, exc, msg):
    args = {"data": _small(), "rate_hz": 1.0, **kwargs}
    if isinstance(args["data"], str):  # one +inf sample: once "1 missing" and NaN everywhere
        args["data"] = _small()
        args["data"][5] = np.inf
    data, rate = args.pop("data"), args.pop("rate_hz")
    with pytest.raises(exc, match=msg):
        idn.identify(data, rate, ["WN+B"], n_saves=5, **args)


def test_allan_deviation_bad_input_and_tau_range():
    y = _small(100)
    with pytest.raises(ValueError, match="rate_hz must be a finite sample rate > 0"):
        idn.allan_deviation(y, 0.0)
    with pytest.raises(TypeError, match="complex"):
        idn.allan_deviation(y + 1j, 1.0)
    with pytest.raises(ValueError, match="infinite sample"):
        idn.allan_deviation(np.r_[y, np.inf], 1.0)
    # τ below one sample: refused (it was clamped to one sample without a word)
    with pytest.raises(ValueError, match=r"below one sample.*1/rate_hz = 0.1 s"):
        idn.allan_deviation(y, 10.0, [0.01, 1.0])
    # beyond half the record: refused (it was a NaN row)
    with pytest.raises(ValueError, match=r"need more than the record.*at most n/2 = 50"):
        idn.allan_deviation(y, 1.0, [10.0, 51.0])
    # τ rounds to whole samples (returned), sorted, merged; 2m = n is one term
    t, ad, k = idn.allan_deviation(y, 1.0, [50.0, 2.6, 3.4, 1.0])
    np.testing.assert_array_equal(t, [1.0, 3.0, 50.0])
    np.testing.assert_array_equal(k, [99, 95, 1])
    one = abs(y[50:].mean() - y[:50].mean()) / math.sqrt(2)  # one pair of windows
    assert ad[-1] == pytest.approx(one, rel=1e-12)
    # every window of a τ holds a missing sample: NaN with 0 terms (the count says it)
    z = y.copy()
    z[::5] = np.nan
    _, ad, k = idn.allan_deviation(z, 1.0, [1.0, 5.0])
    assert np.isfinite(ad[0]) and k[0] > 0 and np.isnan(ad[1]) and k[1] == 0


def _adev_windows(z, m):
    """Overlapping ADEV from explicit window means (no running sums): the reference."""
    a = np.lib.stride_tricks.sliding_window_view(z, m).mean(1)
    return math.sqrt(0.5 * np.mean((a[m:] - a[:-m]) ** 2))


@pytest.mark.parametrize(
    "offset,sd",
    [(0.0, 1.0), (1e3, 1.0), (1e6, 1.0), (1e9, 1.0), (1.26e-8, 6.5e-11), (1e7, 1e-3)],
)
def test_allan_deviation_loses_no_digits_to_an_offset(offset, sd):
    """White noise of SD `sd` around `offset` (up to 1e9 σ; fractional frequency 1.26e-8 ±
    6.5e-11; raw counter readings around 1e7 Hz): equal to the window-mean reference on the
    same samples minus the offset (exact in float64 here: Sterbenz), at 1e-12. Without the
    mean removed the running sums reach n × offset: 1e6 σ was 2e-7 off, 1e9 σ 9e-5, 1e7 Hz 1e-3."""
    rng = np.random.default_rng(11)
    y = offset + sd * rng.normal(size=4000)
    z = y - offset
    taus = [1.0, 2.0, 7.0, 40.0, 600.0, 1333.0]
    _, ad, _ = idn.allan_deviation(y, 1.0, taus)
    want = [_adev_windows(z, int(m)) for m in taus]
    np.testing.assert_allclose(ad, want, rtol=1e-12)
    if offset == 1e9:  # float32 samples of the same record: to float32's own rounding
        y32 = y.astype(np.float32)
        z32 = y32.astype(float) - float(np.mean(y32.astype(float)))
        _, ad32, _ = idn.allan_deviation(y32, 1.0, taus)
        np.testing.assert_allclose(ad32, [_adev_windows(z32, int(m)) for m in taus], rtol=1e-9)


def test_load_record_reads_text_tables(tmp_path):
    y = _small(50)
    p = tmp_path / "rec.csv"
    rows = "\n".join(f"{0.01 * i:.2f},{float(v)!r},{-float(v)!r}" for i, v in enumerate(y))
    p.write_text("t_s,gyro_x,gyro_y\n" + rows + "\n")
    np.testing.assert_array_equal(idn.load_record(p, column=1), y)
    np.testing.assert_array_equal(idn.load_record(p, column=2), -y)
    t = tmp_path / "rec.txt"  # whitespace, comments, 'nan' and an empty CSV field
    t.write_text("# static gyro\n1.5 2.5\nnan 3.0\n")
    np.testing.assert_array_equal(idn.load_record(t, column=0), [1.5, np.nan])
    e = tmp_path / "gap.csv"
    e.write_text("a;b\n1;2\n;4\n")
    np.testing.assert_array_equal(idn.load_record(e, column=0), [1.0, np.nan])
    bad = tmp_path / "bad.csv"
    bad.write_text("1,2\n3,x\n")
    with pytest.raises(ValueError, match="line 2: not a number"):
        idn.load_record(bad)
    ragged = tmp_path / "ragged.csv"
    ragged.write_text("1,2\n3\n")
    with pytest.raises(ValueError, match="line 2: 1 fields, the table has 2"):
        idn.load_record(ragged)
    words = tmp_path / "words.txt"
    words.write_text("hello\nworld\n")
    with pytest.raises(ValueError, match="holds no numeric text table"):
        idn.load_record(words)
    obj = tmp_path / "obj.npy"
    np.save(obj, np.array([1, "a"], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="Python objects.*numeric array"):
        idn.load_record(obj)
    cz = tmp_path / "c.npz"
    np.savez(cz, gyro=np.arange(3) + 1j)
    with pytest.raises(ValueError, match="complex"):
        idn.load_record(cz)


def _strict_json(path):
    """Parse as strict JSON: a bare NaN / Infinity is an error."""

    def refuse(name):
        raise AssertionError(f"non-JSON constant {name} in {path}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_cli_reads_a_csv_record_and_writes_strict_json(tmp_path, capsys):
    y = _simulate("WN+B", {"sigma_wn": 0.04}, 1.0, 600, seed=12)
    p = tmp_path / "rec.csv"
    p.write_text("gyro\n" + "\n".join(repr(float(v)) for v in y) + "\n")
    js = tmp_path / "out.json"
    argv = ["identify", "--data", str(p), "--rate", "1", "--hypotheses", "WN+B", "WN+B+RW"]
    assert cli.main([*argv, "--no-refine", "--evidence", "grid", "--json", str(js)]) == 0
    out = _strict_json(js)
    assert out["n_samples"] == 600 and out["decimate"] == 1
    assert "decimated by 1 (chosen from the record)" in capsys.readouterr().out
    assert out["decimation"]["factor"] == 1  # 600 samples: too short to decimate
    for argv2, msg in [
        (["--rate", "0"], "--rate must be a finite sample rate > 0"),
        (["--rate", "nan"], "--rate must be a finite sample rate > 0"),
        (["--quantisation", "nan"], "--quantisation must be the sensor's LSB"),
        (["--decimate", "0"], "--decimate must be >= 1"),
    ]:
        with pytest.raises(SystemExit, match=msg):
            cli.main(["identify", "--data", str(p), "--hypotheses", "WN+B", "--rate", "1", *argv2])


def test_json_writer_writes_null_for_nan_and_inf(tmp_path):
    from adaptive_jax._jsonio import json_safe, write_json

    obj = {
        "a": float("nan"),
        "b": [1.0, float("inf"), -np.inf],
        "c": np.array([[np.nan, 2.0]]),
        "d": np.float32(np.nan),
        "e": (np.int64(3), "x", None, True),
        "f": jnp.array([1.0, jnp.nan]),
    }
    p = tmp_path / "s.json"
    write_json(p, obj)
    assert _strict_json(p) == {
        "a": None, "b": [1.0, None, None], "c": [[None, 2.0]], "d": None,
        "e": [3, "x", None, True], "f": [1.0, None],
    }  # fmt: skip
    assert json_safe({"k": 1.5}) == {"k": 1.5}


@pytest.mark.parametrize(
    "omega,msg",
    [
        ("nan", "--omega-deg must be a finite rotation rate"),
        ("inf", "--omega-deg must be a finite rotation rate"),
        ("0", "--omega-deg 0: the gyro turns by 0 per sample"),
        ("36000", "36000 deg/s × 0.01 s = 360°, a whole turn"),
        ("-18000", "Nyquist rate"),
    ],
)
def test_north_finding_refuses_a_rotation_that_hides_the_heading(omega, msg):
    for cmd in (["north-finding"], ["montecarlo", "north-finding", "--runs", "1", "--out", "x"]):
        with pytest.raises(SystemExit, match=msg):
            cli.main([*cmd, "--omega-deg", omega, "--plot", ""] if len(cmd) == 1 else
                     [*cmd, "--omega-deg", omega])  # fmt: skip
    assert cli._check_rotation(36.0, 300.0) is None
    assert "less than one turn" in cli._check_rotation(0.5, 60.0)


def test_family_divergences_in_matrix_form_equal_the_loop():
    """`_family_min_kl` (a matrix product) against the per-pair Whittle sum."""
    rng = np.random.default_rng(4)
    q = np.exp(rng.normal(size=(7, 30)))
    p = np.exp(rng.normal(size=(5, 30)))
    w = rng.uniform(1, 3, 30)
    want = [min(float(np.sum(w * (pk / qj - 1 - np.log(pk / qj)))) for pk in p) for qj in q]
    np.testing.assert_allclose(idn._family_min_kl(q, p, w, chunk=3), want, rtol=1e-12)


# --------------------------------------------------------------------------------------------
# Automatic decimation (long records)


def _ar1(n, sigma, tau, rate, rng):
    """Stationary sampled GM (AR(1)) of SD sigma and correlation time tau (s)."""
    from scipy.signal import lfilter

    phi = math.exp(-1.0 / (rate * tau))
    e = rng.normal(size=n) * sigma * math.sqrt(1 - phi * phi)
    x0 = rng.normal() * sigma
    return lfilter([1.0], [1.0, -phi], e, zi=[phi * x0])[0]


def _exact_white_end(th, rate, tol=0.1):
    """4 × the last m (from 1) with |W(4m)/W(m) − 1| ≤ tol for the model's exact AVAR."""
    m = np.arange(1, 20001)
    w = idn.theoretical_adev("WN+GM", th, rate, m / rate) ** 2 * m
    w4 = idn.theoretical_adev("WN+GM", th, rate, 4 * m / rate) ** 2 * 4 * m
    bad = np.flatnonzero(np.abs(w4 / w - 1) > tol)
    return 4 * int(m[bad[0] - 1])


def test_choose_decimation_reads_the_white_region():
    rng = np.random.default_rng(21)
    f = 1.0
    # white noise alone: the record length sets N (≥ 2000 decimated samples)
    d = idn.choose_decimation(rng.normal(size=40000), f)
    assert d.factor == 20 and d.limit == "record length" and d.white_start == 1
    # white noise + a GM: the white region ends where the GM adds 10 % (against the exact
    # Allan variance of the model), and the lowest GM τ node (20 N samples) lies there
    th = {"sigma_wn": 1.0, "sigma_gm": 0.3, "tau_gm": 2000.0}
    y = rng.normal(size=200000) + _ar1(200000, 0.3, 2000.0, f, rng)
    d = idn.choose_decimation(y, f)
    end = _exact_white_end(th, f)
    assert d.limit == "white region" and 0.6 < d.white_end / end < 1.6, (d, end)
    assert d.factor == d.white_end // 20 and 20 * d.factor / f < th["tau_gm"]
    # a sensor's internal filter (moving mean of 8 samples): not white below ~8 samples,
    # so N starts there (the decimated samples are white from lag 1)
    z = np.convolve(rng.normal(size=100000), np.ones(8) / 8, mode="valid")
    d = idn.choose_decimation(z, f)
    assert d.white_start >= 8 and d.factor >= d.white_start, d
    # too short to decimate, and no white region at all (a pure random walk)
    assert idn.choose_decimation(rng.normal(size=3000), f).factor == 1
    d = idn.choose_decimation(np.cumsum(rng.normal(size=40000)), f)
    assert d.factor == 1 and d.white_start is None and "no white-noise region" in d.reason


def test_identify_chooses_the_decimation_and_reports_progress():
    """decimate_by=None: the factor from the record, in the notes and the result (and its
    JSON); the physical parameters are the raw record's; `progress` sees every chunk."""
    rng = np.random.default_rng(22)
    f, n = 10.0, 40000
    y = 0.3 + 0.2 * rng.normal(size=n)
    calls = []
    r = idn.identify(
        y, f, ["WN+B", "WN+B+RW"], decimate_by=None, n_saves=20, chunk_size=500,
        refine=False, evidence="grid", progress=lambda done, tot: calls.append((done, tot)),
    )  # fmt: skip
    assert r.decimate == 20 and r.decimation.factor == 20 and r.rate_hz == 0.5
    assert any(s.startswith("decimated by 20 (chosen from the record") for s in r.notes)
    assert json.loads(json.dumps(r.to_dict()))["decimation"]["limit"] == "record length"
    assert calls[0] == (0, 2000) and calls[-1] == (2000, 2000) and len(calls) == 5
    assert [c[0] for c in calls] == sorted(c[0] for c in calls)
    arw = r.physical["WN+B"]["arw_deg_sqrt_h"]
    assert arw == pytest.approx(float(idn.arw_from_sigma(0.2, f)), rel=0.05)


def test_choose_decimation_on_a_real_record():
    """An ADIS16405 record (100 Hz, 1e6 samples): not white below a few samples (its
    internal filter), white to several seconds; N keeps both ends (the lowest GM τ node at
    the white region's end)."""
    folder = idn.data_folder()
    if folder is None:
        pytest.skip("ADIS16405 data absent (../shared/data/adis16405 or $ADAPTIVE_JAX_DATA)")
    y = idn.load_record(folder / "imu1_gyro.npz", "gyro", 0)
    d = idn.choose_decimation(y, 100.0)
    assert d.limit == "white region" and 3 <= d.white_start <= d.factor
    assert 20 * d.factor <= d.white_end < 20 * (d.factor + 1)
    assert 2 <= d.white_end / 100.0 <= 30  # seconds


def test_even_chunks_split_the_record_into_one_chunk_shape():
    for n in (11904, 47619, 5000, 2**14):
        save, c = idn.even_chunks(n, 200)
        assert n % c == 0 and c % save == 0 and 3 <= n // c <= 16
        assert n // 800 <= save <= n // 200
    assert idn.even_chunks(14285, 200) is None  # 5 · 2857: no split with saves in range


# --------------------------------------------------------------------------------------------
# Error components: each class's spectrum, Allan variance, model and units agree


def _allan_from_spectrum(spec_of, m, n=400000):
    """AVAR(m) = (1/2π) ∫_0^π S(ω) 4 sin⁴(mω/2) / (m² sin²(ω/2)) dω (the transfer function of
    the difference of adjacent m-sample means), midpoint rule in ω."""
    om = (np.arange(n) + 0.5) * np.pi / n
    k = 4 * np.sin(m * om / 2) ** 4 / (m * m * np.sin(om / 2) ** 2)
    return float(np.sum(spec_of(om) * k) * (np.pi / n) / (2 * np.pi))


def test_each_component_spectrum_gives_its_allan_variance():
    """For every registered component, its Allan variance (closed forms / autocovariance sums)
    equals the quadrature of its own spectrum against the Allan transfer function; a GM's
    spectrum integrates to its stationary variance."""
    f, band = 2.0, (5.0, 50.0, 500.0)
    th = {"sigma_wn": 0.3, "sigma_rw": 2e-3, "sigma_gm": 0.1, "tau_gm": 7.0}
    th.update({"sigma_gm2": 0.05, "tau_gm2": 60.0, "b_fl": 0.04})
    seen = set()
    for code, comps in idn.COMPONENT_TYPES.items():
        for c in comps:
            if c in seen or not c.params:
                continue
            seen.add(c)
            for m in (1, 3, 20, 150):
                want = _allan_from_spectrum(
                    lambda om, c=c: c.spectrum(th, f, om, flicker_taus=band), m
                )
                got = float(c.avar(th, f, np.array([float(m)]), flicker_taus=band)[0])
                assert got == pytest.approx(want, rel=1e-4), (code, c, m, got, want)
            name, _ = c.units(c.params[0], 1.0, f)
            assert name in idn.to_physical({c.params[0]: 1.0}, f)
    assert {type(c) for c in seen} == {idn.WhiteNoise, idn.RandomWalk, idn.GaussMarkov, idn.Flicker}
    # a structure is its components, parsed once; its parameters and model follow from them
    st = idn.parse_structure("wn + b + 2gm")
    assert [type(c) for c in st] == [idn.WhiteNoise, idn.Bias, idn.GaussMarkov, idn.GaussMarkov]
    assert st.params == ("sigma_wn", "sigma_gm", "tau_gm", "sigma_gm2", "tau_gm2")
    assert idn.parse_structure(st) is st and st.gm_count == 2 and st.has(idn.Bias)
    with pytest.raises(ValueError, match="repeats a component"):
        idn.parse_structure("WN+WN")
    # the GM's stationary variance from its spectrum, σ² = (1/2π)∫S dω
    gm = idn.GaussMarkov()
    om = (np.arange(200000) + 0.5) * np.pi / 200000
    var = float(np.mean(gm.spectrum(th, f, om)))
    assert var == pytest.approx(th["sigma_gm"] ** 2, rel=1e-6)
