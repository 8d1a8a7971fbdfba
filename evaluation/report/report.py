"""The report of a results folder: ``summary.md``, ``summary.csv``, ``episodes.csv``,
figures, ``report.md``.

:func:`write_report` rebuilds everything from the saved results (``riskmpc report DIR``),
so it works on a finished, an interrupted or a resumed run alike. Numbers compared
between agents are over the episodes they all finished (:func:`common_episodes`); the
report says how many episodes are present, not how many were planned.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from riskmpc.evaluation.analysis import claims as claims_module
from riskmpc.evaluation.analysis import metrics as metrics_module
from riskmpc.evaluation.analysis.metrics import DERIVED, METRICS
from riskmpc.evaluation.analysis.statistics import holm
from riskmpc.evaluation.analysis.summary import (
    REFERENCE_AGENT,
    Stat,
    Values,
    beats_oracle,
    common_episodes,
    finished_episodes,
    metric_values,
    oracle_agent,
    paired_tests,
    summarise,
    with_holm,
)
from riskmpc.evaluation.config.presets import EnvSpec
from riskmpc.evaluation.report import style
from riskmpc.evaluation.report import tables as tables
from riskmpc.evaluation.results import provenance
from riskmpc.evaluation.results.store import ResultsStore, TrajectoryError, write_atomic

#: Shown in the printed table and report.md; summary.csv/md hold every metric.
MAIN_METRICS = ("total_cost", "tracking_error", "estimation_error", "violations", "success",
                "upright", "safe", "early_violations", "oracle_ratio", "act_time_median")
FIGURES = {"metrics.png": "The paper's four metrics per episode: box (quartiles) and every "
                          "episode as a dot, on the common episodes; `random` is drawn but "
                          "does not set the scale.",
           "outcomes.png": "Success (settled within 0.2 rad) and upright (held within 0.5 rad) "
                           "over the last second, with 95% Wilson intervals.",
           "angle.png": "Pole angle q(t): median and 10-90% band over episodes; dashed: "
                        "upright (pi), dotted: the constraint -pi.",
           "estimates.png": "Parameter estimates with their credible box over one episode, "
                            "against the truth.",
           "estimation_error.png": "Estimation error over time: median and 10-90% band.",
           "radius.png": "Ambiguity radius eps_k over time, for the agents that plan over an "
                         "ambiguity set: median and 10-90% band."}


def format_table(summary: dict[str, dict[str, Stat]], metrics: tuple[str, ...] = MAIN_METRICS
                 ) -> str:
    """The summary as aligned plain text (what ``riskmpc evaluate`` prints)."""
    return tables.plain(tables.HEADER, tables.rows(summary, metrics))


#: Runs independent calls ``(function, *args)`` and returns their results in order.
CallRunner = Callable[[Sequence[tuple[Any, ...]]], list[Any]]


def one_by_one(calls: Sequence[tuple[Any, ...]]) -> list[Any]:
    """``[function(*args) for function, *args in calls]``, here: the default
    :data:`CallRunner`."""
    return [function(*args) for function, *args in calls]


def write_report(out: Path, *, figures: bool = True,
                 warn: Callable[[str], None] | None = None,
                 run_calls: CallRunner = one_by_one) -> str:
    """Write the summary, the tests, the claims, the figures and ``report.md`` into ``out``.

    Returns the printed table. Figures need the ``report`` extra; without it they are
    skipped with a note in ``report.md``. What was skipped (lines of ``results.jsonl``
    that are no records of the run, trajectories that do not open) is listed under
    "Problems" in ``report.md`` and passed to ``warn`` one note at a time. ``run_calls``
    computes the parts that do not depend on each other (the six figures and the claims'
    stability), e.g. in other processes (``riskmpc report`` passes
    :func:`~riskmpc.evaluation.run.backends.parallel_calls`): the files are the same
    whichever it is.
    """
    out = Path(out)
    store = ResultsStore.open(out)
    config = store.config
    agents = style.ordered(list(config["agents"]))  # the same order in every run
    records = store.records()
    values = metric_values(records, agents)
    common = common_episodes(values)
    summary = summarise(values, common)
    oracle = oracle_agent(records, agents)
    tests, note = paired_tests(values, [a for a in agents if a != oracle])
    claims = claims_module.check_claims(values)
    family = [t.p_value for t in tests] + claims_module.p_values(claims)
    adjusted = holm(family)
    tests = with_holm(tests, adjusted[:len(tests)])
    claims = claims_module.with_holm(claims, adjusted[len(tests):])
    family_size = sum(p is not None for p in family)
    tests_md = tables.tests_markdown(tests, note)
    write_atomic(out / "summary.csv", tables.summary_csv(summary))
    write_atomic(out / "episodes.csv", tables.episodes_csv(records, values))
    write_atomic(out / "summary.md", "# Summary\n\n" + _episodes_line(config, values, common)
                 + "\n\n" + tables.markdown(tables.HEADER, tables.rows(
                     summary, tuple(METRICS) + tuple(DERIVED)))
                 + "\n\n## Paired Wilcoxon signed-rank tests\n\n"
                 + f"p (Holm): adjusted over all {family_size} tests of report.md (these and the "
                 "claims).\n\n" + tests_md + "\n")
    figure_note, drawings = _figure_calls(store, values, summary, records, agents, config,
                                          common) if figures else ("figures not requested", [])
    # the longest first: the stability's bootstrap
    shares, *_ = run_calls([(claims_module.stability, values, claims), *drawings])
    parts = _report_md(config, values, common, summary, tests_md, family_size, oracle)
    parts += ["## The paper's claims (Section 7)", "", _CLAIMS_INTRO, "",
              tables.claims_markdown(claims, shares), ""]
    parts += _problems(records, store.notes)
    if warn:
        for note in store.notes:
            warn(note)
    parts += _figures_md(figure_note)
    parts += ["## Provenance", "", tables.provenance_markdown(provenance.read(out)), "",
              "## Metric definitions", "", metrics_module.__doc__.strip(), ""]
    write_atomic(out / "report.md", "\n".join(parts))
    return format_table(summary)


_CLAIMS_INTRO = (
    "Each claim is tested on the episodes both agents finished (n), against the paper's four "
    "controllers only. `a < b`: paired Wilcoxon signed-rank test of a - b, one-sided in the "
    "claimed direction and in the opposite one; `varies more than`: one-sided paired spread "
    "test (signed-rank test of the paired absolute deviations from each agent's median); `~`: "
    "an equivalence check (the median difference's 95% interval within "
    f"±{claims_module.EQUIVALENCE_MARGIN:.0%} of the median), the two-sided Wilcoxon p shown "
    "beside it. p-values are Holm-adjusted over the report's whole family. Verdict: "
    "**reproduced** if every comparison is significant (Holm p < 0.05) in the claimed "
    "direction (for `~`: equivalence shown); **refuted** if one is significant in the opposite "
    "direction (for `~`: a difference beyond the margin shown); **not significant** otherwise; "
    "**not testable** if an agent is missing or a test could not run. Each verdict carries "
    f"its stability: the share of {claims_module.RESAMPLES} bootstrap resamples of the "
    "episodes that give the same verdict; a reproduced or refuted claim below "
    f"{claims_module.STABLE_SHARE:.0%} is **fragile**. Effect: median paired difference "
    "a - b with its 95% interval (for `varies more than`: std(a) - std(b)).")


def _episodes_line(config: dict[str, Any], values: Values, common: set[int]) -> str:
    done = finished_episodes(values)
    present = ", ".join(f"`{a}` {len(e)}" for a, e in done.items())
    line = (f"Planned {config['episodes']} episodes per agent; finished ok: {present}. "
            f"Common to every agent with a finished episode: **{len(common)}** episodes; the "
            "summary and the distributions use these, each paired comparison the episodes "
            "its two agents finished.")
    if any(len(e) < config["episodes"] for e in done.values()):
        line += (f" This report covers a partial run: fewer than the planned "
                 f"{config['episodes']} episodes are present for some agent.")
    return line


def _report_md(config: dict[str, Any], values: Values, common: set[int],
               summary: dict[str, dict[str, Stat]], tests_md: str, family_size: int,
               oracle: str | None) -> list[str]:
    env = config["env"]
    theta = "drawn from the prior per episode" if env["params"] is None else \
        f"m = {env['params'][0]} kg, l = {env['params'][1]} m"
    return [f"# riskmpc evaluation: {config['name']}", "",
            f"Episodes of {config['max_steps']} steps, root seed {config['seed']}, true theta "
            f"{theta}, sigma_w = {env['noise_std']}, x0 = {env['initial_state']}. Agents: "
            f"{', '.join(config['agents'])}. Every agent meets the same true theta and noise "
            "in episode i (common random numbers).", "",
            _episodes_line(config, values, common), "",
            *_task_lines(env, values),
            "`oracle_ratio` (cost / the oracle's cost; not a regret, the oracle is no lower "
            "bound) against: " + (f"`{oracle}`." if oracle else "none (no oracle in the run: "
                                  "n/a).") + " `best_ratio` divides by the lowest "
            "cost of any agent in the same episode." + _beats_oracle_line(values, oracle), "",
            "## Summary", "",
            f"Mean over the {len(common)} common episodes with the 95% interval of the mean, "
            "inside each metric's range: Wilson for fractions (success, upright: k/n), a "
            "seeded BCa bootstrap otherwise (t below 10 episodes):", "",
            tables.compact(summary, MAIN_METRICS), "",
            "Median, std and every metric: [summary.md](summary.md), "
            "[summary.csv](summary.csv); per episode: [episodes.csv](episodes.csv).", "",
            f"## Paired tests: `{REFERENCE_AGENT}` against each baseline", "",
            "Two-sided Wilcoxon signed-rank tests on the episodes both agents finished; "
            "effect: the median paired difference with its distribution-free 95% interval; "
            f"p (Holm): adjusted over the family of all {family_size} tests in this report "
            "(this table and the claims).", "", tests_md, "",
            *tables.identifiability(values, common)]


def _task_lines(env: dict[str, Any], values: Values) -> list[str]:
    """The task settings that differ from the paper's, whether theta* lies outside the
    prior, and how often each agent's misspecification test fired."""
    parts = []
    if env.get("track_limit") is not None:
        end = ", episodes end when the cart leaves it" if env.get("terminate_on_track_limit") else ""
        parts.append(f"a track |p| <= {env['track_limit']} m (leaving it is counted per step "
                     f"as a track violation{end})")
    if env.get("force_limit", 10.0) != 10.0:
        parts.append(f"the force limit |u| <= {env['force_limit']} N")
    schedule = env.get("param_schedule")
    if schedule:
        parts.append("theta changes during the episode: " + ", ".join(
            f"to m = {m} kg, l = {l} m at t = {t} s" for t, (m, l) in schedule))
    thetas = ([] if env["params"] is None else [env["params"]]) + [p for _, p in schedule or ()]
    outside = [t for t in thetas if not (env["mass_bounds"][0] <= t[0] <= env["mass_bounds"][1]
                                         and env["length_bounds"][0] <= t[1] <= env["length_bounds"][1])]
    lines = ["Task: the paper's, with " + "; ".join(parts) + ".", ""] if parts else []
    if outside:
        lines += [f"**The true theta lies outside the prior box** (m in {env['mass_bounds']} kg, "
                  f"l in {env['length_bounds']} m): {outside}. Learners that keep to their "
                  "prior cannot learn it.", ""]
    detected = [f"`{a}` {int(sum(v.values()))}/{len(v)}" for a, metrics in values.items()
                if (v := {e: x for e, x in metrics.get("misspecification_detected", {}).items()
                          if not math.isnan(x)})]
    if detected:
        lines += ["Misspecification detected (the agent's test rejected every theta of its "
                  "support at some step; episodes): " + ", ".join(detected) + ".", ""]
    return lines


def _beats_oracle_line(values: Values, oracle: str | None) -> str:
    """How often each agent cost less than the oracle (which is then no lower bound)."""
    counts = beats_oracle(values, oracle) if oracle else {}
    flagged = [f"`{a}` {k}/{n}" for a, (k, n) in counts.items() if k]
    if not oracle:
        return ""
    if not flagged:
        return " No agent cost less than the oracle in any episode."
    return (" The oracle is a reference, not a lower bound: episodes where an agent cost "
            "less than it: " + ", ".join(flagged) + " (per episode: `oracle_ratio` < 1 in "
            "[episodes.csv](episodes.csv)).")


def _problems(records: list[dict[str, Any]], notes: list[str]) -> list[str]:
    failures: dict[str, list[dict[str, Any]]] = {}
    for rec in records:
        if rec["status"] != "ok":
            failures.setdefault(rec["agent"], []).append(rec)
    if not (failures or notes):
        return []
    parts = ["## Problems", ""] + [f"- {n}" for n in notes]
    for agent, recs in failures.items():
        parts.append(f"- `{agent}`: {len(recs)} episode(s) failed; first error: "
                     f"{recs[0]['error']}")
    return parts + [""]


def _figures_md(note: str | None) -> list[str]:
    parts = ["## Figures", ""]
    if note:
        return parts + [note, ""]
    for name, caption in FIGURES.items():
        parts += [f"![{caption}]({name})", "", caption, ""]
    return parts


def _figure_calls(store: ResultsStore, values: Values, summary: dict[str, dict[str, Stat]],
                  records: list[dict[str, Any]], agents: list[str], config: dict[str, Any],
                  common: set[int]) -> tuple[str | None, list[tuple[Any, ...]]]:
    """Why the figures are skipped (None: they are not), and the calls that draw them
    (a :data:`CallRunner`'s), from the trajectories read here one at a time."""
    try:
        import matplotlib  # noqa: F401

        from riskmpc.evaluation.report import plots
    except ImportError:
        return "figures skipped: install the 'report' extra (pip install 'riskmpc[report]')", []
    oks = sorted((r for r in records if r["status"] == "ok" and r["agent"] in agents),
                 key=lambda r: r["episode"])  # the figures keep each agent's first episodes
    if not oks:
        return "figures skipped: no episode finished", []
    first = min(common) if common else oks[0]["episode"]  # the episode of estimates.png
    series: dict[str, plots.AgentSeries] = {}
    estimates = {}
    hedging = set()  # agents that plan over an ambiguity set (their records say so)
    for rec in oks:  # one trajectory in memory at a time
        try:
            traj = store.trajectory(rec)
        except TrajectoryError as exc:  # the record's metrics still count
            store.notes.append(f"{rec['agent']} episode {rec['episode']}: left out of "
                               f"the figures, its trajectory does not open ({exc})")
            continue
        series.setdefault(rec["agent"], plots.AgentSeries()).add(traj)
        if rec["episode"] == first:
            estimates[rec["agent"]] = traj
        if rec.get("ambiguity_set"):
            hedging.add(rec["agent"])
    if not series:
        return "figures skipped: no trajectory opens", []
    series = {a: series[a] for a in agents if a in series}
    dt = EnvSpec(**config["env"]).model().dt
    root = store.root
    oracles = {r["agent"] for r in records if r.get("oracle")}  # estimate = the truth
    return None, [
        (plots.plot_distributions, {a: values[a] for a in series}, root / "metrics.png", common),
        (plots.plot_outcomes, {a: summary[a] for a in series}, root / "outcomes.png"),
        (plots.plot_angle, series, root / "angle.png", dt),
        (plots.plot_estimates, {a: t for a, t in estimates.items() if a not in oracles},
         root / "estimates.png", dt, first),
        (plots.plot_estimation_error, series, root / "estimation_error.png", dt),
        (plots.plot_radius, {a: s for a, s in series.items() if a in hedging},
         root / "radius.png", dt)]
