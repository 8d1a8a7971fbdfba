"""The report: intervals inside each metric's range, Holm, the paper's claims, figures'
colours, provenance and file permissions, and ``riskmpc report DIR`` on a saved run."""

from __future__ import annotations

import math
import os
import stat
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from riskmpc.evaluation.analysis import claims as C
from riskmpc.evaluation.analysis import metrics as M
from riskmpc.evaluation.analysis.metrics import METRICS
from riskmpc.evaluation.analysis.statistics import holm, median_interval, spread_greater_paired
from riskmpc.evaluation.analysis.summary import describe
from riskmpc.evaluation.cli import main
from riskmpc.evaluation.config.presets import parse_run_config
from riskmpc.evaluation.config.seeding import episode_seeds
from riskmpc.evaluation.report import style
from riskmpc.evaluation.results import provenance
from riskmpc.evaluation.results.store import ResultsStore, write_atomic
from riskmpc.evaluation.results.trajectory import TrajectoryRecorder

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)


# --- intervals ---------------------------------------------------------------------------
@pytest.mark.parametrize("k, n", [(50, 50), (0, 50), (1, 1), (0, 1), (25, 50)])
def test_fraction_intervals_stay_in_zero_one(k, n):
    s = describe([1.0] * k + [0.0] * (n - k), "success")
    assert 0.0 <= s.ci_low <= s.mean <= s.ci_high <= 1.0 and s.ci_method == "Wilson"
    if k == n:
        assert s.ci_high == 1.0 and s.ci_low < 1.0  # not the t-interval's [1, 1] or 1.02
    if k == 0:
        assert s.ci_low == 0.0 and s.ci_high > 0.0


def test_counts_and_costs_stay_non_negative():
    few = describe([0.0, 0.0, 0.0, 40.0], "violations")  # t-interval would go below 0
    assert few.ci_low == 0.0 and few.ci_high > few.mean and few.ci_method == "t"
    skewed = describe([0.0] * 45 + [100.0] * 5, "violations")
    assert 0.0 <= skewed.ci_low <= skewed.mean <= skewed.ci_high
    assert skewed.ci_method == "BCa bootstrap"
    assert describe([7.0] * 20, "total_cost").ci_low == 7.0  # constant: [c, c]
    again = describe([0.0] * 45 + [100.0] * 5, "violations")
    assert (again.ci_low, again.ci_high) == (skewed.ci_low, skewed.ci_high)  # seeded


@settings(max_examples=25, deadline=None)
@given(st.lists(st.sampled_from([0.0, 1.0]), min_size=1, max_size=60),
       st.lists(st.floats(0, 1e4), min_size=2, max_size=60))
def test_every_interval_lies_in_the_metric_range(outcomes, costs):
    for values, metric in ((outcomes, "upright"), (costs, "tracking_error")):
        info = METRICS[metric]
        s = describe(values, metric)
        assert info.low <= s.ci_low <= s.ci_high <= info.high
        assert s.ci_low <= s.mean + 1e-9 and s.mean - 1e-9 <= s.ci_high


def test_median_interval_is_the_sign_test_interval():
    d = np.arange(50.0)
    ci = median_interval(d[::-1])
    assert (ci.low, ci.high) == (17.0, 32.0)  # d_(18), d_(33): coverage 96.7%
    assert math.isnan(median_interval(np.arange(5.0)).low)  # n < 6: no 95% interval


def test_the_interval_and_test_shortcuts_give_scipy_s_numbers_bit_for_bit():
    """Wilson, the sign-test interval and the signed-rank normal approximation are computed
    without scipy.stats (its import, and its per-call cost in the claims' bootstrap);
    they equal SciPy's, ties and zeros included."""
    from scipy import stats

    from riskmpc.evaluation.analysis.statistics import LEVEL, mean_interval, signed_rank

    for n in (1, 2, 7, 40, 333):
        for k in sorted({0, 1, n // 3, n - 1, n}):
            ci = stats.binomtest(k, n).proportion_ci(confidence_level=LEVEL, method="wilson")
            got = mean_interval([1.0] * k + [0.0] * (n - k), "fraction", 0.0, 1.0)
            assert (got.low, got.high) == (float(ci.low), float(ci.high)), (k, n)
    for n in (6, 9, 50, 201):
        j = int(stats.binom.ppf((1 - LEVEL) / 2, n, 0.5))
        j -= int(stats.binom.cdf(j, n, 0.5) > (1 - LEVEL) / 2)
        d = np.arange(float(n))
        assert (median_interval(d).low, median_interval(d).high) == (d[j], d[n - 1 - j])
    rng = np.random.default_rng(5)
    for d in (rng.normal(size=30), rng.integers(-3, 4, 25).astype(float),
              np.round(rng.normal(size=60), 1), np.r_[np.zeros(4), 1.0, 2.0, 2.0, -1.0]):
        for alternative in ("two-sided", "less", "greater"):
            want = stats.wilcoxon(d, alternative=alternative, method="asymptotic")
            got = signed_rank(d, alternative, method="approx")
            assert (got.statistic, got.p_value) == (float(want.statistic), float(want.pvalue))


def test_holm_against_a_hand_computed_example():
    # sorted: 0.005*4 = 0.02, 0.01*3 = 0.03, 0.03*2 = 0.06, max(0.04*1, 0.06) = 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.02, None, 0.9]) == [pytest.approx(0.04), None, pytest.approx(0.9)]
    assert holm([0.6, 0.7]) == [1.0, 1.0] and holm([]) == []


def test_paired_spread_test_direction():
    rng = np.random.default_rng(1)
    wide, narrow = rng.normal(0, 10, 40), rng.normal(0, 1, 40)
    assert spread_greater_paired(wide, narrow).p_value < 1e-6
    assert spread_greater_paired(narrow, wide).p_value > 0.99
    assert spread_greater_paired(wide[:3], narrow[:3]).p_value is None
    # paired: a common episode effect (shared by both agents) is no spread of either
    shared = rng.normal(0, 100, 40)
    assert spread_greater_paired(shared + narrow, shared + narrow * 0.9).p_value > 0.05


# --- claims ------------------------------------------------------------------------------
def values_of(costs: dict[str, np.ndarray]) -> dict:
    """Synthetic metric values: every claim metric of agent a equals ``costs[a]``."""
    names = ("total_cost", "tracking_error", "estimation_error", "violations")
    return {a: {m: dict(enumerate(x.tolist())) for m in names} for a, x in costs.items()}


def test_claim_verdicts_on_synthetic_episodes():
    rng = np.random.default_rng(0)
    base = rng.normal(1000, 50, 30)
    costs = {"risk-averse": base - 100 + rng.normal(0, 1, 30), "nominal": base,
             "stochastic": base + rng.normal(0, 1, 30), "tube": base + 500}
    by_key = {cl.key: cl for cl in C.check_claims(values_of(costs))}
    family = C.p_values(list(by_key.values()))
    claims = {cl.key: cl for cl in C.with_holm(list(by_key.values()), holm(family))}
    assert C.verdict(claims["1"]) == "reproduced"        # risk-averse lowest
    assert C.verdict(claims["3"]) == "reproduced"        # tube highest
    assert C.verdict(claims["6"]) == "refuted"           # tube has the most, not the fewest
    assert C.verdict(claims["4a"]) == "reproduced"       # nominal ~ stochastic within 10%
    assert C.verdict(claims["4b"]) == "not significant"  # same spread
    stability = C.stability(values_of(costs), list(claims.values()), resamples=40)
    shares = dict(zip(claims, stability, strict=True))
    assert shares["1"] == 1.0 and shares["3"] == 1.0  # clear effects: every resample agrees
    assert "stable" in C.stable_verdict(claims["1"], shares["1"])
    assert C.stable_verdict(claims["1"], 0.6) == "fragile (reproduced in 60% of resamples)"
    first = claims["1"].comparisons[0]
    assert (first.a, first.b, first.n) == ("risk-averse", "nominal", 30)
    assert first.ci_low <= first.effect <= first.ci_high < 0


def test_comparable_is_decided_by_equivalence_not_by_a_significant_difference():
    """4a: a difference that is significant but far inside the margin is "comparable";
    one whose interval lies wholly beyond the margin refutes it."""
    rng = np.random.default_rng(2)
    base = rng.normal(1000, 50, 40)
    small = {"nominal": base, "stochastic": base * 1.01 + rng.normal(0, 0.5, 40),
             "risk-averse": base, "tube": base}
    claims = {cl.key: cl for cl in C.check_claims(values_of(small))}
    close = claims["4a"].comparisons[0]
    assert close.p is not None and close.p < 1e-4 and close.equivalent  # 1 %: significant
    assert C.verdict(claims["4a"]) == "reproduced"
    far = dict(small, stochastic=base * 1.3)
    claims = {cl.key: cl for cl in C.check_claims(values_of(far))}
    assert claims["4a"].comparisons[0].beyond_margin and C.verdict(claims["4a"]) == "refuted"


def test_claims_not_testable_without_an_agent_or_episodes():
    rng = np.random.default_rng(0)
    costs = {a: rng.normal(1000, 50, 30) for a in ("risk-averse", "nominal", "stochastic")}
    claims = C.check_claims(values_of(costs))
    claims = C.with_holm(claims, holm(C.p_values(claims)))
    verdicts = {cl.key: C.verdict(cl) for cl in claims}
    assert verdicts["1"] == verdicts["3"] == "not testable"
    assert "tube not in the run" in claims[0].comparisons[1].note
    assert verdicts["7"] == "not significant"  # noise only
    few = C.check_claims(values_of({a: x[:4] for a, x in costs.items()}))
    assert C.verdict(C.with_holm(few, holm(C.p_values(few)))[-1]) == "not testable"


# --- style -------------------------------------------------------------------------------
def test_agent_colours_and_order_are_fixed():
    assert style.color("risk-averse") == style.PALETTE["risk-averse"]
    plug_in = style.color("my-agent")
    assert plug_in == style.color("my-agent") and plug_in.startswith("#") and len(plug_in) == 7
    assert plug_in not in style.PALETTE.values()
    assert style.ordered(["zeta", "random", "nominal", "alpha", "risk-averse"]) == [
        "risk-averse", "nominal", "random", "alpha", "zeta"]


def test_plug_ins_of_one_figure_get_distinct_colours_never_a_built_in_s():
    names = [f"plug-in-{i}" for i in range(len(style.EXTRA))]
    tint = style.colors(["nominal", "risk-averse", *names])
    assert tint["nominal"] == style.PALETTE["nominal"]
    assert len({tint[n] for n in names}) == len(names)
    assert not {tint[n] for n in names} & set(style.PALETTE.values())
    assert style.colors(["plug-in-3", "nominal"])["plug-in-3"] == style.color("plug-in-3")


# --- outcome metrics ---------------------------------------------------------------------
def trajectory(q: np.ndarray, theta=(0.2, 0.5)):
    """An episode whose pole angles are ``q`` (T,), everything else zero."""
    rec = TrajectoryRecorder(np.zeros(4), np.array(theta))
    for qk in q:
        rec.add(state=np.array([0.0, 0.0, qk, 0.0]),
                info={"applied_force": 0.0, "stage_cost": 10 * (qk - math.pi) ** 2,
                      "constraint_violation": abs(qk) > math.pi},
                diagnostics={}, act_time=1e-3, step_time=1e-4)
    return rec.finish(None)


def test_upright_is_held_loosely_success_is_settled():
    loose = np.r_[np.zeros(70), np.full(30, math.pi + 0.4)]  # up, 0.4 rad off
    m = M.episode_metrics(trajectory(loose), dt=0.05)
    assert (m["upright"], m["success"]) == (1.0, 0.0)
    assert m["time_to_upright"] == pytest.approx(71 * 0.05)
    short = np.r_[np.zeros(85), np.full(15, math.pi)]  # up for 0.75 s only
    m = M.episode_metrics(trajectory(short), dt=0.05)
    assert (m["upright"], m["success"]) == (0.0, 0.0)
    assert M.episode_metrics(trajectory(short), dt=0.0625)["upright"] == 0.0  # 16 steps


# --- a saved run: provenance, permissions, report --------------------------------------
AGENTS = ["risk-averse", "nominal", "tube", "stochastic", "random"]


def saved_run(root: Path, episodes: int = 8, missing: int = 0) -> Path:
    """A results folder with synthetic episodes of the real agents (nothing is run);
    ``risk-averse`` lacks its last ``missing`` episodes (a partial run)."""
    config, _ = parse_run_config("synthetic", {"agents": AGENTS, "episodes": episodes})
    store = ResultsStore.create(root, config.to_json())
    rng = np.random.default_rng(3)
    offset = {"risk-averse": 0.05, "nominal": 0.1, "tube": 0.45, "stochastic": 0.1,
              "random": 2.5}
    for e in range(episodes):
        for agent in AGENTS:
            if agent == "risk-averse" and e >= episodes - missing:
                continue
            q = np.r_[np.zeros(50), math.pi + offset[agent] + rng.normal(0, 0.02, 50)]
            traj = trajectory(q)
            store.add({"agent": agent, "episode": e, "status": "ok", "error": None,
                       "oracle": False, "ambiguity_set": agent == "risk-averse",
                       "theta_true": [0.2, 0.5], "seeds": asdict(episode_seeds(0, e)),
                       "steps": 100,
                       "metrics": M.episode_metrics(traj, 0.05), "wall_time": 0.1}, traj)
    store.close()
    return root


def test_provenance_is_recorded_and_reported(tmp_path):
    root = saved_run(tmp_path / "run")
    sessions = provenance.read(root)
    assert len(sessions) == 1
    s = sessions[0]
    assert s["start"] <= s["end"] and s["wall_time_s"] >= 0
    for lib in ("riskmpc", "python", "numpy", "scipy", "numba", "gymnasium"):
        assert s["versions"][lib]
    assert s["cpu"]["cores"] >= 1 and "model" in s["cpu"]
    assert s["git"] is None or len(s["git"]["commit"]) == 40
    nominal = s["agent_configs"]["nominal"]
    assert nominal["horizon"] >= 1 and {"n_particles", "credible_level", "policy"} <= set(nominal)
    assert not {"n_scenarios", "alpha"} & set(nominal)  # keys nominal does not use
    assert s["agent_configs"]["random"] == {}
    ResultsStore.open(root, writer=True).close()  # a --resume adds a session
    assert len(provenance.read(root)) == 2
    main(["report", str(root), "--no-figures"])
    report = (root / "report.md").read_text()
    assert "## Provenance" in report and "Resolved agent configs" in report
    assert '"horizon"' in report


def test_git_state_never_fails(monkeypatch):
    monkeypatch.setenv("PATH", "")
    assert provenance.git_state() is None


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_files_honour_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        write_atomic(tmp_path / "x.md", "text")
        root = saved_run(tmp_path / "run", episodes=2)
        main(["report", str(root), "--no-figures"])
    finally:
        os.umask(old)
    files = [tmp_path / "x.md"] + [root / n for n in ("config.json", "provenance.json",
                                                      "report.md", "summary.md", "summary.csv",
                                                      "episodes.csv")]
    files += list((root / "trajectories").rglob("*.npz"))
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == mode, f


@pytest.mark.slow  # long: runs in CI's slow pass (pytest -m slow)
def test_report_rebuilds_everything_from_a_saved_run(tmp_path):
    root = saved_run(tmp_path / "run", episodes=8, missing=2)
    assert main(["report", str(root), "--workers", "1"]) == 0
    names = ("report.md", "summary.md", "summary.csv", "episodes.csv", "metrics.png",
             "outcomes.png", "angle.png", "estimates.png", "estimation_error.png", "radius.png")
    first = {n: (root / n).read_bytes() for n in names}
    for n in names:
        (root / n).unlink()
    # two processes drawing the figures and computing the claims' stability: the same bytes
    assert main(["report", str(root), "--workers", "2"]) == 0
    for n in names:
        assert (root / n).read_bytes() == first[n], n  # deterministic: seeded bootstrap
    report = (root / "report.md").read_text()
    assert "finished ok: `risk-averse` 6, `nominal` 8" in report
    assert "Common to every agent with a finished episode: **6** episodes" in report
    assert "partial run" in report
    assert "## The paper's claims (Section 7)" in report
    assert "1. Risk-averse MPC achieves the lowest total cost" in report
    rows = (root / "summary.csv").read_text().splitlines()
    assert rows[0] == "agent,metric,n,mean,median,std,ci95_low,ci95_high,ci_method"
    success = next(r for r in rows if r.startswith("nominal,success,"))
    assert success.split(",")[2] == "6"  # over the common episodes


def test_figure_series_keep_the_first_episodes_and_count_all():
    from riskmpc.evaluation.report import plots

    series = plots.AgentSeries()
    for k in range(plots.FIGURE_EPISODES + 5):
        q = np.r_[np.zeros(99), 4.0 if k % 2 else 0.0]  # every other episode: one violation
        series.add(trajectory(q))
    assert series.episodes == plots.FIGURE_EPISODES + 5
    assert len(series.angle) == len(series.error) == len(series.radius) == plots.FIGURE_EPISODES
    assert series.violation_steps == (plots.FIGURE_EPISODES + 5) // 2  # over all, not the kept
    assert series.drawn == f"n = {plots.FIGURE_EPISODES + 5}, the first {plots.FIGURE_EPISODES} drawn"
    assert series.angle[0] is not series.angle[1] and series.angle[1][-1] == 4.0


def test_a_report_past_the_figure_cap_draws_the_first_episodes(tmp_path, monkeypatch):
    from riskmpc.evaluation.report import plots

    root = saved_run(tmp_path / "run", episodes=8)
    assert main(["report", str(root), "--no-figures"]) == 0
    tables = {n: (root / n).read_bytes() for n in ("summary.csv", "episodes.csv")}
    monkeypatch.setattr(plots, "FIGURE_EPISODES", 3)
    seen = []
    monkeypatch.setattr(plots, "save", lambda fig, path: seen.append(
        (path.name, [t.get_text() for ax in fig.axes for t in (ax.title,)] + [fig.get_suptitle()])))
    assert main(["report", str(root), "--workers", "1"]) == 0  # drawn here, where `save` is patched
    titles = dict(seen)
    assert any(t.startswith("risk-averse\nn = 8, the first 3 drawn, ") for t in titles["angle.png"])
    assert "each agent's first 3" in " ".join(titles["estimation_error.png"])
    for name, data in tables.items():  # the tables are over every episode, as before
        assert (root / name).read_bytes() == data, name


@pytest.mark.parametrize("n", [21, 50, 1001])
def test_the_bootstrap_in_batches_gives_the_one_batch_interval(n, monkeypatch):
    from scipy.stats import bootstrap

    from riskmpc.evaluation.analysis import statistics as S

    x = np.random.default_rng(n).lognormal(size=n)
    monkeypatch.setattr(S, "BOOTSTRAP_BATCH_VALUES", 7 * n)  # 7 resamples a batch
    got = S.mean_interval(x, "cost")
    whole = bootstrap((x,), np.mean, confidence_level=S.LEVEL, method="BCa",
                      n_resamples=S.BOOTSTRAP_RESAMPLES, vectorized=True,
                      rng=np.random.default_rng(S.BOOTSTRAP_SEED)).confidence_interval
    assert (got.low, got.high, got.method) == (whole.low, whole.high, "BCa bootstrap")
