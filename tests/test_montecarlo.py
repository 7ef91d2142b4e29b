"""Monte Carlo engine: exact, chunk- and device-independent reductions; resumable folders.

Most tests use a tiny scalar problem (a random constant seen in white noise, its posterior
mean and SD by a scan, two "hypotheses"), which compiles in a second or two; one test runs the
north-finding CLI end to end at a tiny size.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adaptive_jax.montecarlo import (
    Metrics,
    Quantity,
    chi2_quantile,
    load_runs,
    load_study,
    monte_carlo,
    read_study,
)

S = 6
TRACES = []


def toy_run_fn(key):
    """x ~ N(0, 1), y_i = x + 0.5 v_i; posterior mean / SD after each y (scan), and
    P(h0) = sigmoid(i/2 + x) vs h1; decided for h0 once P(h0) > 0.95."""
    TRACES.append(1)
    k1, k2 = jax.random.split(key)
    x = jax.random.normal(k1)
    ys = x + 0.5 * jax.random.normal(k2, (S,))

    def step(c, y):
        prec, s = c
        prec, s = prec + 4.0, s + 4.0 * y
        return (prec, s), (s / prec, 1 / jnp.sqrt(prec))

    _, (mean, sd) = jax.lax.scan(step, (jnp.ones(()), jnp.zeros(())), ys)
    p0 = jax.nn.sigmoid(0.5 * jnp.arange(1, S + 1) + x)
    over = p0 > 0.95
    decided = over.any()
    err = mean - x
    return dict(
        err=err.at[0].set(jnp.where(x > 1.5, jnp.nan, err[0])),  # some missing values
        sd=sd,
        raw=ys,  # no SD: RMSE only
        p=jnp.stack([p0, 1 - p0], -1),
        dec=jnp.where(decided, 0, -1),
        step=jnp.where(decided, jnp.argmax(over), -1),
        x=x,
    )


TOY = Metrics(
    quantities={"x": Quantity("err", "sd"), "raw": Quantity("raw")},
    probabilities="p",
    decision="dec",
    decision_step="step",
    hypotheses=("h0", "h1"),
    true_hypothesis=0,
    saved_steps=tuple(range(S)),
    dt=0.5,
)
KEY = 7  # an int seed: importing this module starts no JAX backend (see test_distributed)
HERE = os.path.dirname(os.path.abspath(__file__))


def toy(runs, **kw):
    kw.setdefault("progress", False)
    return monte_carlo(toy_run_fn, runs, KEY, metrics=TOY, **kw)


def assert_same(a, b):
    """Every statistic (and per-run final value) of two results equal, bit for bit."""
    sa, sb = a.summary(), b.summary()
    sa.pop("hash"), sb.pop("hash")
    assert json.dumps(sa, sort_keys=True) == json.dumps(sb, sort_keys=True)


@pytest.fixture(scope="module")
def ref23():
    return toy(23, chunk=7, keep_runs=True)


def test_chunk_sizes_bit_identical(ref23):
    for c in (1, 64):
        assert_same(toy(23, chunk=c), ref23)


def test_statistics_equal_numpy_reference(ref23):
    from scipy import stats

    r, R = ref23.per_run, 23
    assert np.array_equal(ref23.final["run_index"], np.arange(R))
    e, sd = r["err"], r["sd"]
    ok = np.isfinite(e)
    assert not ok.all()  # the NaN path is exercised
    n = ok.sum(0)
    q = ref23.quantities["x"]
    np.testing.assert_array_equal(q["count"], n)
    e0 = np.where(ok, e, 0)
    np.testing.assert_allclose(q["rmse"], np.sqrt((e0**2).sum(0) / n), rtol=1e-14)
    rms_sd = np.sqrt((np.where(ok, sd, 0) ** 2).sum(0) / n)
    np.testing.assert_allclose(q["rms_sd"], rms_sd, rtol=1e-14)
    np.testing.assert_allclose(q["ratio"], q["rmse"] / rms_sd, rtol=1e-14)
    np.testing.assert_allclose(q["ratio_hi"], q["ratio"] * (1 + 1.959964 / np.sqrt(2 * n)))
    nees = (np.where(ok, e / sd, 0) ** 2).sum(0) / n
    np.testing.assert_allclose(q["nees"], nees, rtol=1e-14)
    np.testing.assert_allclose(q["nees_lo"], stats.chi2.ppf(0.025, n) / n, rtol=1e-10)
    np.testing.assert_allclose(q["nees_hi"], stats.chi2.ppf(0.975, n) / n, rtol=1e-10)
    raw = ref23.quantities["raw"]
    assert set(raw) == {"count", "rmse", "excluded"}
    np.testing.assert_array_equal(raw["excluded"]["error_nonfinite"], 0)
    np.testing.assert_allclose(raw["rmse"], np.sqrt(np.mean(r["raw"] ** 2, 0)), rtol=1e-14)

    p = r["p"]
    np.testing.assert_allclose(ref23.probability_mean, p.mean(0), rtol=1e-14)
    np.testing.assert_array_equal(ref23.argmax_fraction[:, 0], (p[..., 0] >= p[..., 1]).mean(0))
    dec, step = r["dec"], r["step"]
    assert 0 < (dec == 0).sum() < R  # some decided, some not
    for s in range(S):
        assert ref23.decided_fraction[s, 0] == np.mean((dec == 0) & (step <= s))
    t = (step[dec == 0] + 1) * 0.5
    dt = ref23.decision_time
    assert dt["h0"]["count"] == t.size and dt["undecided"] == int((dec < 0).sum())
    assert dt["h0"]["quantiles"]["0.5"] == np.median(t)
    # by hypothesis name or index: the same columns
    by_name, by_index = ref23["h1"], ref23[1]
    np.testing.assert_array_equal(by_name["probability_mean"], p.mean(0)[:, 1])
    np.testing.assert_array_equal(by_index["argmax_fraction"], ref23.argmax_fraction[:, 1])
    assert ref23["h0"]["decision_time"] == dt["h0"]
    with pytest.raises(KeyError, match="no hypothesis 'h7'"):
        ref23["h7"]
    np.testing.assert_array_equal(ref23.final["err"], e[:, -1])
    np.testing.assert_array_equal(ref23.final["x"], r["x"])
    np.testing.assert_allclose(ref23.times, 0.5 * np.arange(1, S + 1))


def test_chi2_quantile_against_scipy():
    from scipy import stats

    for k in (1, 2, 7.5, 64, 1000, 20000):
        for p in (0.025, 0.5, 0.975):
            np.testing.assert_allclose(chi2_quantile(p, k), stats.chi2.ppf(p, k), rtol=1e-11)


def test_one_compile_for_all_chunks(tmp_path):
    def run_fn(key):  # a new function: nothing cached from other tests
        return toy_run_fn(key)

    TRACES.clear()
    monte_carlo(run_fn, 10, KEY, metrics=TOY, chunk=3, progress=False)  # 4 chunks, last partial
    assert len(TRACES) == 1
    out = tmp_path / "s"
    monte_carlo(run_fn, 10, KEY, metrics=TOY, chunk=3, out=out, progress=False)
    assert len(TRACES) == 1  # same study again in this process: no new compile


def _subprocess(code: str, env_extra: dict | None = None):
    env = {**os.environ, **(env_extra or {})}
    prelude = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {HERE!r})
        import jax
        jax.config.update("jax_enable_x64", True)
        from test_montecarlo import toy
        """
    )
    return subprocess.run(
        [sys.executable, "-c", prelude + textwrap.dedent(code)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_sigkill_then_resume_equals_uninterrupted(tmp_path):
    out = tmp_path / "study"
    code = f"""
        import os, signal
        def kill(i):
            if i == 1:  # after the second chunk is written
                os.kill(os.getpid(), signal.SIGKILL)
        toy(14, chunk=3, out={str(out)!r}, on_chunk=kill)
        """
    proc = _subprocess(code)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    files = sorted(os.listdir(out))
    chunks = ["chunk_000000.npz", "chunk_000001.npz"]
    assert files == [*chunks, "process_00000.lock", "study.json", "study.lock"], files
    with pytest.raises(ValueError, match="resume"):
        toy(14, chunk=3, out=out)  # same study without resume: refused
    done = []
    resumed = toy(14, chunk=3, out=out, resume=True, on_chunk=done.append)
    assert done == [2, 3, 4]  # only the missing chunks computed
    assert_same(resumed, toy(14, chunk=3))
    assert_same(load_study(out), resumed)
    assert np.array_equal(load_runs(out)["run_index"], np.arange(14))


def test_four_devices_equal_one(tmp_path):
    out = tmp_path / "four"
    code = f"""
        assert jax.device_count() == 4, jax.devices()
        toy(10, chunk=7, out={str(out)!r})  # batch 8 = 7 runs + 1 padding; last chunk 3 + 5
        """
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4"
    env = {"XLA_FLAGS": flags.strip(), "JAX_PLATFORMS": "cpu", "PJRT_NPROC": "5"}
    proc = _subprocess(code, env)
    assert proc.returncode == 0, proc.stderr
    one = toy(10, chunk=7, keep_runs=True)
    four = load_study(out, keep_runs=True)
    for k in one.per_run:  # bit for bit on CPU (XLA: same per-device code for batches >= 2)
        assert np.array_equal(one.per_run[k], four.per_run[k], equal_nan=True), k
    assert_same(four, one)


def test_devices_beyond_the_cpu_pool_are_left_out_with_a_warning(tmp_path):
    """Two CPU devices and a client pool of two threads: a program over both can deadlock
    (docs/montecarlo.md, "Cores"), so the study runs on one of them, says so, and gives the
    same results."""
    out = tmp_path / "two"
    code = f"""
        import warnings
        assert jax.device_count() == 2, jax.devices()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            toy(6, chunk=4, out={str(out)!r})
        msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
        assert len(msgs) == 1 and "sharded over 1 of them" in msgs[0], msgs
        assert "PJRT_NPROC=3" in msgs[0], msgs
        """
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    env = {"XLA_FLAGS": flags.strip(), "JAX_PLATFORMS": "cpu", "PJRT_NPROC": "2"}
    proc = _subprocess(code, env)
    assert proc.returncode == 0, proc.stderr
    assert_same(load_study(out), toy(6, chunk=4))


def test_bad_input_refused(tmp_path):
    for runs in (0, -3, 2.5):
        with pytest.raises(ValueError, match="runs must be a positive integer"):
            toy(runs)
    with pytest.raises(ValueError, match="chunk"):
        toy(4, chunk=0)
    out = tmp_path / "s"
    toy(4, chunk=2, out=out, settings={"a": 1})
    before = {n: (out / n).read_bytes() for n in os.listdir(out)}
    with pytest.raises(ValueError, match=r"different study.*settings\.a: 1 -> 2.*nothing"):
        toy(4, chunk=2, out=out, settings={"a": 2}, resume=True)
    with pytest.raises(ValueError, match="different study"):
        toy(5, chunk=2, out=out, settings={"a": 1}, resume=True)
    assert {n: (out / n).read_bytes() for n in os.listdir(out)} == before
    assert read_study(out)["settings"] == {"a": 1}
    foreign = tmp_path / "f"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="not empty"):
        toy(4, out=foreign)
    with pytest.raises(ValueError, match="no Monte Carlo study"):
        load_study(foreign)


def test_cli_north_finding_study_and_report(tmp_path, capsys):
    from adaptive_jax.apps import cli

    out = tmp_path / "nf"
    # the Wiener hypothesis alone (a sixth of the default bank to compile): the study with
    # both is test_north_finding's (the same `study`); two-hypothesis reports are the toy
    # study's below and test_plotting's
    args = ["montecarlo", "north-finding", "--runs", "3", "--out", str(out), "--duration", "2"]
    args += ["--chunk", "2", "--sigma-w", "3e-3", "--quiet", "--baselines"]
    args += ["--hypotheses", "wiener"]
    assert cli.main(args) == 0
    err = capsys.readouterr().err
    assert "warning: true sigma_w 0.003 is outside the grid" in err
    with pytest.raises(SystemExit, match="already holds this study"):
        cli.main(args)
    with pytest.raises(SystemExit, match="different study"):
        cli.main([*args, "--seed", "1", "--resume"])
    with pytest.raises(SystemExit, match="--runs must be >= 1"):
        cli.main([*args[:3], "0", *args[4:]])
    assert cli.main([*args, "--resume"]) == 0  # complete already: nothing to do
    png, js = tmp_path / "r.png", tmp_path / "r.json"
    assert cli.main(["report", str(out), "--plot", str(png), "--json", str(js)]) == 0
    assert png.stat().st_size > 0
    rep = json.loads(js.read_text())
    assert rep["runs"] == 3 and rep["hypotheses"] == ["wiener"]
    baselines = {"sage_husa", "cov_matching", "vb_akf", "kf_x0.1", "kf_x10"}
    assert (
        set(rep["quantities"])
        == {
            "adaptive",  # the model average over the hypotheses (no oracle)
            "adaptive_most_probable",
            "adaptive_true_hypothesis",
            "lsq",
            "lsq_trend",
            "sigma_w",
        }
        | baselines
    )
    assert set(rep["extra"]["exact_rmse"]) >= {"lsq_rmse_deg", "kf_x10_rmse_deg"}
    assert len(rep["time"]) == 2 and len(rep["extra"]["bounds"]["adaptive"]) == 2
    assert rep["settings"]["config"]["sigma_w"] == 3e-3
    assert len(rep["final"]["error_deg"]) == 3
    runs = load_runs(out)
    e = runs["error_deg"]
    np.testing.assert_allclose(
        rep["quantities"]["adaptive"]["rmse"], np.sqrt(np.mean(e**2, 0)), rtol=1e-13
    )
    assert np.all(np.abs(e) <= 180)


# --------------------------------------------------------------------------------------------
# every run counted: SD 0, NaN probabilities (each statistic says over how many runs)


def collapsing_run_fn(key):
    """Half the runs (u < 0.5) are a collapsed filter: error 50, computed SD 0; the others
    error ~ N(0, 1) with SD 1. Probabilities NaN at the last saved step in runs with u > 0.8
    (a failed bank), otherwise h1 most probable."""
    k1, k2 = jax.random.split(key)
    u = jax.random.uniform(k1)
    collapsed = u < 0.5
    e = jax.random.normal(k2, (3,))
    err = jnp.where(collapsed, 50.0, e)
    sd = jnp.where(collapsed, 0.0, jnp.ones(3))
    p = jnp.broadcast_to(jnp.array([0.2, 0.8]), (3, 2))
    p = p.at[-1].set(jnp.where(u > 0.8, jnp.nan, p[-1]))
    return dict(err=err, sd=sd, p=p, u=u)


COLLAPSE = Metrics(
    quantities={"x": Quantity("err", "sd")},
    probabilities="p",
    hypotheses=("h0", "h1"),
    saved_steps=(0, 1, 2),
)


def test_sd_zero_runs_stay_in_rmse_and_nan_probabilities_are_no_argmax(tmp_path):
    R = 20
    res = monte_carlo(
        collapsing_run_fn, R, KEY, metrics=COLLAPSE, chunk=6, keep_runs=True, progress=False
    )
    u, e = res.per_run["u"], res.per_run["err"]
    n0 = int((u < 0.5).sum())
    assert 0 < n0 < R  # both kinds of runs are there
    q = res.quantities["x"]
    # the RMSE and the RMS SD keep every run; a collapsed run's error counts in full
    np.testing.assert_array_equal(q["count"], R)
    np.testing.assert_array_equal(q["sd_count"], R)
    np.testing.assert_allclose(q["rmse"], np.sqrt(np.mean(e**2, 0)), rtol=1e-14)
    assert np.all(q["rmse"] > 50 * np.sqrt(n0 / R) * 0.999)
    rms_sd = np.sqrt((R - n0) / R)
    np.testing.assert_allclose(q["rms_sd"], rms_sd, rtol=1e-14)
    np.testing.assert_allclose(q["ratio"], q["rmse"] / rms_sd, rtol=1e-14)
    # NEES (e / sd)^2 is infinite at SD 0: those runs are left out of it, and counted
    np.testing.assert_array_equal(q["nees_count"], R - n0)
    np.testing.assert_array_equal(q["excluded"]["sd_zero"], n0)
    np.testing.assert_array_equal(q["excluded"]["error_nonfinite"], 0)
    ok = u >= 0.5
    np.testing.assert_allclose(q["nees"], np.mean(e[ok] ** 2, 0), rtol=1e-14)
    # NaN probabilities are no hypothesis' argmax; the mean is over the finite ones
    bad = u > 0.8
    assert 0 < bad.sum() < R
    np.testing.assert_array_equal(res.probability_count, [R, R, R - bad.sum()])
    np.testing.assert_array_equal(res.argmax_fraction[:, 0], 0.0)
    np.testing.assert_array_equal(res.argmax_fraction[:, 1], 1.0)
    np.testing.assert_allclose(res.probability_mean[-1], [0.2, 0.8], rtol=1e-14)
    summary = res.summary()
    assert summary["probability_count"] == [R, R, R - int(bad.sum())]
    assert summary["quantities"]["x"]["excluded"]["sd_zero"] == [n0] * 3


def test_report_shows_run_counts(tmp_path, capsys):
    from adaptive_jax.apps import cli

    out = tmp_path / "c"
    monte_carlo(collapsing_run_fn, 20, KEY, metrics=COLLAPSE, chunk=6, out=out, progress=False)
    res = load_study(out)
    n0 = int(res.quantities["x"]["excluded"]["sd_zero"][-1])
    nbad = 20 - int(res.probability_count[-1])
    assert cli.main(["report", str(out)]) == 0
    text = capsys.readouterr().out
    assert "runs" in text.splitlines()[1]  # the table's header names the run-count column
    assert f"{n0} of 20 runs with computed SD 0" in text
    assert f"probabilities over 20 runs, {20 - nbad} at the last step ({nbad} not finite)" in text


def test_use_all_cpu_cores_leaves_a_started_process_alone(monkeypatch):
    """Once JAX has started, the device-count flag could only reach child processes (a CLI
    run in-process by a test once gave the notebook kernels started after it two devices)."""
    from adaptive_jax._devices import use_all_cpu_cores

    jax.devices()
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    use_all_cpu_cores(4)
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false"


def test_use_all_cpu_cores_sizes_the_pool_for_a_given_device_count():
    """A device count already in XLA_FLAGS stands, and the CPU pool gets one thread more."""
    code = (
        "import os\n"
        "from adaptive_jax._devices import use_all_cpu_cores\n"
        "use_all_cpu_cores()\n"
        "print(os.environ['XLA_FLAGS'], '|', os.environ.get('PJRT_NPROC'))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("PJRT_NPROC", "NPROC")}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=5"
    env["PYTHONPATH"] = os.pathsep.join([os.path.dirname(HERE), env.get("PYTHONPATH", "")])
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    pool = max(6, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
    assert out.stdout.split() == ["--xla_force_host_platform_device_count=5", "|", str(pool)]
