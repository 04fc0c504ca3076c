"""``bayes-cf report DIR``: one self-contained HTML file and its Markdown twin from a grid's or a fit's folder.

The HTML embeds its figures (PNG as data URIs) and styles, so it opens anywhere without a network; the
Markdown twin ``report.md`` links the same figures, written beside it in ``report_files/``. A
``report.json`` lists what was rendered (sections, figures, tables) for tools and tests.
"""

from __future__ import annotations

import base64
import html
import json
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from bayes_cf.errors import DataError
from bayes_cf.experiment.files import (CALIBRATION_COLUMNS, CONTEXT_SCALES_COLUMNS, EXAMPLES_ARRAYS, LOG_SCORE_COLUMNS,
                                       PLATOON_ARRAYS, SCORES_COLUMNS, check_cell_files, check_grid, read_arrays,
                                       read_table)
from bayes_cf.experiment.grid import code_label
from bayes_cf.provenance import atomic_write_bytes, atomic_write_json, atomic_write_text
from bayes_cf.runfolder import CellFolder, GridFolder, ReportFolder, RunFolder

__all__ = ["Report", "build_report"]

FEATURE_ORDER = ("deepar-gibbs", "mlp-gibbs", "idm-gibbs")


@dataclass
class Report:
    """Blocks of a report, rendered to HTML and Markdown alike."""

    title: str
    blocks: list = field(default_factory=list)

    def h(self, text: str, level: int = 2):
        self.blocks.append(("h", level, text))

    def p(self, text: str):
        self.blocks.append(("p", text))

    def table(self, df: pd.DataFrame, caption: str = ""):
        self.blocks.append(("table", df, caption))

    def figure(self, name: str, fig, caption: str):
        from bayes_cf.reporting.figures import png

        self.blocks.append(("figure", name, png(fig), caption))

    def code(self, text: str, summary: str):
        self.blocks.append(("code", text, summary))

    # -- rendering -----------------------------------------------------------------------------------
    def markdown(self, files_dir: str) -> tuple[str, dict]:
        lines, files = [f"# {self.title}", ""], {}
        for b in self.blocks:
            if b[0] == "h":
                lines += ["#" * b[1] + " " + b[2], ""]
            elif b[0] == "p":
                lines += [b[1], ""]
            elif b[0] == "table":
                from bayes_cf.evaluation import markdown_table

                if b[2]:
                    lines += [f"*{b[2]}*", ""]
                lines += [markdown_table(b[1]), ""]
            elif b[0] == "figure":
                fname = f"{b[1]}.png"
                files[fname] = b[2]
                lines += [f"![{b[3]}]({files_dir}/{fname})", "", f"*{b[3]}*", ""]
            elif b[0] == "code":
                lines += [f"<details><summary>{b[2]}</summary>", "", "```json", b[1], "```", "", "</details>", ""]
        return "\n".join(lines), files

    def html(self) -> str:
        body = []
        for b in self.blocks:
            if b[0] == "h":
                body.append(f"<h{b[1]}>{html.escape(b[2])}</h{b[1]}>")
            elif b[0] == "p":
                body.append(f"<p>{_inline(b[1])}</p>")
            elif b[0] == "table":
                body.append(_html_table(b[1], b[2]))
            elif b[0] == "figure":
                data = base64.b64encode(b[2]).decode()
                body.append(f'<figure id="{b[1]}"><img alt="{html.escape(b[3])}" src="data:image/png;base64,{data}">'
                            f"<figcaption>{_inline(b[3])}</figcaption></figure>")
            elif b[0] == "code":
                body.append(f"<details><summary>{html.escape(b[2])}</summary><pre>{html.escape(b[1])}</pre></details>")
        return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{html.escape(self.title)}"
                f"</title>\n<style>{CSS}</style></head>\n<body><main>\n<h1>{html.escape(self.title)}</h1>\n"
                + "\n".join(body) + "\n</main></body></html>\n")

    def manifest(self) -> dict:
        return {"title": self.title,
                "sections": [b[2] for b in self.blocks if b[0] == "h"],
                "figures": [b[1] for b in self.blocks if b[0] == "figure"],
                "tables": [b[2] for b in self.blocks if b[0] == "table"]}


CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;color:#222;background:#fafafa;margin:0}
main{max-width:1200px;margin:0 auto;padding:1.5rem 2rem;background:#fff}
h1{border-bottom:2px solid #1b9e77;padding-bottom:.3rem}h2{margin-top:2.2rem;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:.6rem 0 1.2rem;font-size:.85rem}
th,td{border:1px solid #ccc;padding:.25rem .5rem;text-align:right;white-space:nowrap}
th:first-child,td:first-child{text-align:left}thead th{background:#eef6f3}
caption{caption-side:top;text-align:left;font-style:italic;padding:.3rem 0}
figure{margin:1rem 0}figure img{max-width:100%;border:1px solid #eee}
figcaption{font-size:.85rem;color:#555}pre{background:#f4f4f4;padding:.6rem;overflow-x:auto;font-size:.8rem}
code{background:#f4f4f4;padding:0 .2rem}details{margin:.4rem 0}
"""


def _inline(text: str) -> str:
    """Markdown's ``**bold**`` and ```code``` in escaped HTML."""
    out = html.escape(text)
    out = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", out)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", out)


def _html_table(df: pd.DataFrame, caption: str) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in [df.index.name or "", *df.columns])
    rows = "".join("<tr>" + f"<td>{_inline(str(i))}</td>" + "".join(f"<td>{_inline(str(v))}</td>" for v in r) + "</tr>"
                   for i, r in zip(df.index, df.to_numpy()))
    cap = f"<caption>{_inline(caption)}</caption>" if caption else ""
    return f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>"


def _read_json(path: Path) -> dict:
    from bayes_cf.runfolder import read_json

    return read_json(path, path.name) if path.exists() else {}


def _fmt(x, digits: int = 3):
    if isinstance(x, float):
        return f"{x:.{digits}g}" if abs(x) < 1e-3 or abs(x) >= 1e4 else f"{x:.{digits}f}"
    return x


# -- sections ------------------------------------------------------------------------------------------

def _scores_section(rep: Report, scores: pd.DataFrame, note: str):
    from bayes_cf.evaluation import METRICS, summary_table
    from bayes_cf.reporting.figures import error_distributions

    full = scores
    if "mode" in scores:
        scores = scores[scores["mode"] == "conditioned"]
    rule = ", ".join(sorted(scores["conditioning"].unique())) if "conditioning" in scores else "exact"
    note = (f"{note} Residual conditioning: **{rule}** (exact: the rollouts' own draws enter the conditioning "
            "window without the nugget; paper: with it, as the paper's Algorithm 1 writes it).").strip()
    rep.h("10-second stochastic simulations: the paper's summary table")
    seeds = sorted(set(scores["seed"])) if "seed" in scores else [0]
    rep.p(f"Rows metric(state), columns mean model, cells Gibbs / Matérn-5/2 / SE / white noise. Each number is "
          f"the mean over forecast starts on the test pairs{', then over seeds ' + str(seeds) + ' ± their standard deviation' if len(seeds) > 1 else ''}"
          f", with its standard error over test pairs in parentheses; the best of a row is in bold where its lead "
          f"over the runner-up is outside their paired 95 % interval over test pairs, and a row without bold has no "
          f"distinguishable best; `-` marks a residual not in the run. Lower is better. {note}")
    rep.table(summary_table(scores, mark=("**", "**")), "summary table")
    _uncertainty_section(rep, scores)
    rep.h("Error distributions (Figure 5)")
    rep.figure("fig5_error_distributions", error_distributions(scores[scores["metric"].isin(list(METRICS))]),
               "Per-start RMSE, CRPS and energy score of acceleration, speed and gap; one box per model "
               "(colour = residual kernel), whiskers at 1.5 IQR, outliers not drawn.")
    _decomposition_section(rep, full)


def _uncertainty_section(rep: Report, scores: pd.DataFrame):
    """Every model's CRPS with its interval over test pairs, and each score's best model against the others."""
    from bayes_cf.evaluation.intervals import uncertainty

    if "pair" not in scores:
        return
    sections = uncertainty(scores)["sections"]
    if not sections:
        return
    rep.h("How sure: intervals over test pairs and paired comparisons")
    rep.p("The unit of every interval is the test pair: the starts of one pair share its driver, leader and residual "
          "and are resampled together (a bootstrap of whole pairs, 4,000 resamples).")
    for (text, frame), caption in zip(sections, ("scores with 95 % intervals", "paired comparisons with each "
                                                                                "score's best")):
        rep.p(text)
        rep.table(frame, caption)


def _log_score_section(rep: Report, logs: pd.DataFrame):
    """Every model's log score of the test record with its interval, and the best of each likelihood against
    the others."""
    from bayes_cf.evaluation.intervals import log_score_uncertainty

    sections = log_score_uncertainty(logs)["sections"] if len(logs) else []
    if not sections:
        return
    rep.h("The log score of the test record")
    rep.p("A proper score of the whole test record: each pair cut into the model's likelihood spans, each span's "
          "negative log density per observed step under the model's own fitted likelihood (the exact GP predictive "
          "of every step given the span's past; for Student-t noise its variational bound, so an upper bound of its "
          "exact score). Models compare by it only under the same likelihood; a Bayesian "
          "fit by its posterior predictive density (the mean of the density over as many posterior draws as its "
          "rollouts take, at most 100: the "
          "expected log predictive density of the test record; PSIS-LOO of its training segments is in the "
          "ArviZ section).")
    for (text, frame), caption in zip(sections, ("log scores with 95 % intervals",
                                                 "paired comparisons of the log score")):
        rep.p(text)
        rep.table(frame, caption)


def _decomposition_section(rep: Report, scores: pd.DataFrame):
    from bayes_cf.evaluation import decomposition_table

    if "mode" not in scores or scores["mode"].nunique() < 2:
        return
    rep.h("Decomposition: the mean, the residual, and its conditioning")
    rep.p("CRPS of speed and gap with the residual **off** (the mean model alone, deterministic), "
          "**unconditioned** (the residual drawn with no recorded history) and **conditioned** (the protocol: "
          "conditioned on the residuals of the record before the start). Off minus unconditioned is what the "
          "residual's spread adds; unconditioned minus conditioned what the recorded history adds.")
    rep.table(decomposition_table(scores).map(_fmt), "CRPS by residual mode (mean over starts and seeds)")


#: The checks of ``bayes-cf data check`` in words, for the report's table.
_CHECK_WORDS = {"speed_step": "speed step misses v + a dt by more than speed_tol",
                "position_step": "position step misses the trapezoid of the speeds by more than position_tol",
                "jerk": "|jerk| above jerk_max", "frozen": "speed frozen for frozen_steps or more",
                "acceleration": "|a| above a_max", "range": "gap or speed out of range"}


def _records_section(rep: Report, data: dict, model_specs: list):
    """What ``bayes-cf data check`` finds in the grid's data, and what it means for the noise models fitted."""
    checks = (data or {}).get("checks")
    if not checks:
        return
    rep.h("The records")
    th = checks.get("thresholds", {})
    rep.p(f"`bayes-cf data check` on `{data.get('name')}` ({checks.get('steps')} steps; thresholds "
          + ", ".join(f"{k} {v:g}" for k, v in th.items() if isinstance(v, (int, float))) + ").")
    rows = {_CHECK_WORDS.get(k, k): {"steps": c.get("steps"),
                                     "share of steps": f"{100 * c.get('share_of_steps', 0):.3f} %",
                                     "pairs": c.get("pairs_flagged"),
                                     "worst pairs": ", ".join(map(str, c.get("worst_pairs", [])[:3]))}
            for k, c in checks.get("checks", {}).items()}
    rep.table(pd.DataFrame(rows).T.rename_axis("check"), "defects of the record")
    glitches = sum((checks.get("checks", {}).get(k) or {}).get("steps", 0) for k in ("speed_step", "position_step"))
    gaussian = sorted({ms.get("name") for ms in model_specs if ms and ms.get("likelihood") == "multistate"
                       and ms.get("noise_family", "gaussian") == "gaussian"})
    if glitches and gaussian:
        rep.p(f"{glitches} speed or position steps miss their kinematics: under the multi-state likelihood with "
              f"Gaussian noise ({', '.join(gaussian)}) each such step costs hundreds of nats once the fitted noise is "
              "small, so a few glitches rule the fit's validation criterion; `noise_family = \"student_t\"` "
              "(for example the shipped `idm-matern52-t`) is robust to them.")


def _likelihood_section(rep: Report, model_specs: list):
    """The measured recovery of the IDM under both likelihoods (shipped with the package, with its command)."""
    path = Path(__file__).with_name("likelihood_recovery.json")
    if not path.exists() or not any(ms.get("mean") == "idm" for ms in model_specs if ms):
        return
    rec = json.loads(path.read_text())
    used = sorted({ms.get("likelihood", "accel") for ms in model_specs if ms and ms.get("mean") == "idm"})
    rep.h("Which likelihood for the IDM: recovery on synthetic truth")
    rep.p(f"This run's IDM models use the {' and '.join(used)} likelihood. On synthetic truth (the IDM with an SE "
          "residual that moves the follower, and a nugget that is measurement noise only), the acceleration-only "
          "likelihood treats the context as independent of the residual and estimates `a` and `b` too low; the "
          "multi-state (a, v, p) likelihood sees the residual through the speed and position increments and "
          "recovers them: the shipped IDM specs use `likelihood = \"multistate\"`, and `\"accel\"` is the "
          "paper's acceleration-only likelihood, kept as an option. Measured by "
          f"`{rec['command']}` (commit `{str(rec.get('git_commit'))[:12]}`, {rec.get('date')}); with every other "
          f"parameter true, the acceleration-only profile's best `a` is {rec.get('profile_best_a')} per nugget.")
    cols = ["nugget", "likelihood", "v0", "T", "s0", "a", "b", "lengthscale", "sigma", "sigma_0"]
    truth = {"nugget": "truth", "likelihood": "", **rec["truth"], "sigma_0": "= nugget"}
    table = pd.DataFrame([truth] + [{k: r.get(k) for k in cols} for r in rec["rows"]])[cols].set_index("nugget")
    rep.table(table.map(_fmt), "MAP estimates of the IDM and the residual under each likelihood")


def _calibration_section(rep: Report, cal: pd.DataFrame):
    from bayes_cf.evaluation import calibration_summary
    from bayes_cf.reporting.figures import coverage_figure, pit_figure

    if "mode" in cal:
        cal = cal[cal["mode"] == "conditioned"]
    if not len(cal):
        return
    rep.h("Calibration of the rollouts")
    rep.p("Is each model's spread right, not only its score? For every state and horizon step: the coverage of "
          "the rollouts' central 50 % and 90 % intervals (read off the randomised PIT, so nominal for a calibrated "
          "ensemble of any size), the spread-skill ratio (ensemble spread over the error of the ensemble mean; 1 "
          "when calibrated, below 1 when under-dispersed) and the PIT histogram. The p-values are chi-square tests "
          "of the PIT's uniformity over the starts at the horizon's last and middle step.")
    cs = calibration_summary(cal)
    show = [c for c in ("model", "method", "state", "cov50", "cov90", "ssr", "pit_p_last", "pit_p_mid") if c in cs]
    rep.table(cs[show].set_index("model").map(_fmt), "coverage, spread-skill ratio and PIT uniformity per model and "
                                                     "state (conditioned rollouts)")
    rep.figure("calibration_coverage", coverage_figure(cal),
               "Coverage of the central 90 % (top) and 50 % (bottom) intervals against the horizon, per model.")
    rep.figure("calibration_pit", pit_figure(cal),
               "PIT histograms per model and state: flat at the dashed line is calibrated, a U shape "
               "under-dispersed, a hump over-dispersed.")


def _feature(records: list) -> dict | None:
    done = [r for r in records if r.get("status") == "done"]
    for prefix in FEATURE_ORDER:
        for r in sorted(done, key=lambda r: (r.get("seed", 0), r.get("method") != "map")):
            if r.get("model") == prefix:
                return r
    return done[0] if done else None


def _kind(diag: dict) -> str | None:
    """A degenerate mean's kind (``None`` for a mean that is not degenerate)."""
    return diag.get("degenerate_kind")


def _means_section(rep: Report, rows: list):
    """What every mean learned: ``rows`` of ``(name, diagnostics)`` (the test pairs' where known)."""
    from bayes_cf.reporting.figures import response_figure

    rows = [(n, d) for n, d in rows if d and d.get("degenerate") is not None]
    if not rows:
        return
    rep.h("What the mean models learned")
    kinds = {n: _kind(d) for n, d in rows}
    constant = [n for n, k in kinds.items() if k == "constant"]
    uninformative = [n for n, k in kinds.items() if k == "uninformative"]
    if constant:
        rep.p(f"**Warning: {len(constant)} constant mean{'s' if len(constant) > 1 else ''}** ({', '.join(constant)}): "
              "the output hardly varies with the context, so the residual GP does the work and their columns in "
              "the tables above describe a Gaussian process with a (nearly) constant mean, not the mean model.")
    if uninformative:
        rep.p(f"**Warning: {len(uninformative)} uninformative mean{'s' if len(uninformative) > 1 else ''}** "
              f"({', '.join(uninformative)}): the output varies with the context (see its spread and slopes) but, "
              "fed the recorded context, predicts the recorded accelerations hardly better than their average, or "
              "worse: either the context says little about the next acceleration on these records, or the mean "
              "was trained for something else (the closed-loop objective, in the cells table).")
    rep.p("The teacher-forced mean (fed the recorded context, as in training) against the recorded acceleration: "
          "its RMSE, the share of the acceleration variance it explains, its spread relative to the data's, and "
          "the slopes of its response curves to the gap (positive: brakes harder when closer) and to the closing "
          "speed (negative: brakes harder when closing faster), as the IDM does. The curves run at the median "
          "speed over each variable's whole range, so they also cross combinations the records never reach; the "
          "medians of its partial derivatives at the recorded contexts (∂a/∂s in 1/s², ∂a/∂dv in 1/s) are its "
          "typical response where the data are.")
    table = pd.DataFrame([{"model": n, "RMSE": d.get("rmse"), "explained variance": d.get("explained_variance"),
                           "spread ratio": d.get("spread_ratio"), "correlation": d.get("correlation"),
                           "curve slope da/ds": d.get("slope_gap"),
                           "curve slope da/d(dv)": d.get("slope_closing_speed"),
                           "median ∂a/∂s": d.get("partial_gap"), "median ∂a/∂dv": d.get("partial_closing_speed"),
                           "degenerate": f"**{kinds[n]}**" if kinds[n] else "no",
                           **({"explained true mean": d["truth"].get("explained_true_mean"),
                               "gap response RMSE": d["truth"].get("gap_response_rmse"),
                               "dv response RMSE": d["truth"].get("closing_speed_response_rmse")}
                              if d.get("truth") else {})} for n, d in rows]).set_index("model")
    rep.table(table.map(_fmt), "teacher-forced mean diagnostics")
    curves = {n: d["response"] for n, d in rows if d.get("response")}
    if curves:
        rep.figure("mean_response", response_figure(curves),
                   "Mean acceleration against the gap and the closing speed at the median speed (solid: IDM means; "
                   "dashed: neural means). A flat line is a mean that ignores the context.")


def _cell_figures(rep: Report, root: Path, records: list):
    from bayes_cf.reporting.figures import context_scales_figure, example_pairs, platoon_figure

    done = [r for r in records if r.get("status") == "done"]
    with_scales = [r for r in done if r.get("residual") == "gibbs"
                   and CellFolder(root / r["folder"]).context_scales.exists()]
    if with_scales:
        rep.h("Learned lengthscale against the context (Figure 2)")
        seen = set()
        for r in sorted(with_scales, key=lambda r: (r.get("seed", 0), r["model"])):
            if r["model"] in seen or r.get("method") != "map":
                continue
            seen.add(r["model"])
            cs = read_table(CellFolder(root / r["folder"]).context_scales, "cell's context scales",
                            CONTEXT_SCALES_COLUMNS)
            rep.figure(f"fig2_{r['model']}", context_scales_figure(cs, r["model"]),
                       f"{r['model']} (seed {r.get('seed')}): the lengthscale its network predicts along the test "
                       "pairs against gap, closing speed, speed and acceleration; histograms on the diagonal, "
                       "pairwise densities below.")
    feat = _feature(records)
    if feat is None:
        return
    folder = CellFolder(root / feat["folder"])
    if folder.examples.exists():
        ex = read_arrays(folder.examples, "cell's example rollouts", EXAMPLES_ARRAYS, allow_empty=True)
        if ex:
            rep.h("Example rollouts (Figure 4)")
            rep.figure("fig4_examples", example_pairs(ex, feat["name"]),
                       f"{feat['name']}: rollouts from the middle of the longest test pairs (thin lines; dashed: 5 % "
                       "and 95 %) against the record (black; before 0 the history it conditions on), the simulated "
                       "l(t) and σ(t), and the residual kernel matrix K over the 10 s horizon at the first rollout's "
                       "scales.")
    if folder.platoon.exists():
        pl = read_arrays(folder.platoon, "cell's platoon", PLATOON_ARRAYS)
        info = feat.get("platoon", {})
        rep.h("Platoon (Figure 3)")
        rep.figure("fig3_platoon", platoon_figure(pl, feat["name"]),
                   f"{feat['name']}: {info.get('vehicles')} followers behind a trapezoidal leader for "
                   f"{info.get('duration_s')} s (leader between {_speeds(info)} m/s, inside the training speeds); "
                   f"collisions {info.get('collisions')}, speed-clipped steps {info.get('speed_clipped_steps')}.")
    rows = [{"cell": r["name"], "collisions": r["platoon"].get("collisions"),
             "vehicles collided": r["platoon"].get("vehicles_collided"),
             "min gap (m)": _fmt(r["platoon"].get("min_gap")),
             "time with TTC < 1.5 s": _fmt(r["platoon"].get("share_ttc_under_1_5s")),
             "bound hits": r["platoon"].get("bound_hits"),
             "outside training range": _fmt(r["platoon"].get("outside_training_share")),
             "speed-clipped steps": r["platoon"].get("speed_clipped_steps"),
             "last follower's speed amplification": _fmt(r["platoon"].get("last_vehicle_amplification"))}
            for r in done if r.get("platoon")]
    if rows:
        rep.h("Closed loop: every model's platoon", 3)
        rep.p("Followers that would reach the vehicle ahead stop at a zero gap behind it (a collision, counted with "
              "its closing speed); accelerations are bounded (bound hits: clipped steps); the leader's manoeuvre lies "
              "between the 10th and 90th percentile of the model's training speeds; 'outside training range' is the "
              "share of simulated contexts outside the 1st-99th percentile box of the training contexts.")
        rep.table(pd.DataFrame(rows).set_index("cell"),
                  "every cell's platoon: an amplification above 1 means the leader's speed oscillation grows "
                  "along the platoon (string instability)")
    _sumo_section(rep, done)


def _sumo_section(rep: Report, done: list) -> None:
    """Every cell's model in the grid's SUMO scenario, beside SUMO's own models on the same scenario."""
    tried = [r for r in done if r.get("sumo")]
    runs = [r for r in tried if "error" not in r["sumo"]]
    if not tried:
        return
    scenario = tried[0]["sumo"].get("scenario")
    cols = {"collisions": "collisions", "contacts": "of them stopped contacts",
            "sumo_emergency_braking": "SUMO emergency braking", "sumo_emergency_stops": "SUMO emergency stops",
            "min_gap": "min gap (m)", "share_ttc_under_1_5s": "time with TTC < 1.5 s",
            "mean_speed": "mean speed (m/s)"}
    cols.update({"ring": {"oscillation_amplitude_kmh": "speed oscillation (km/h)",
                          "wave_speed_kmh": "wave speed (km/h)"},
                 "platoon": {"last_vehicle_amplification": "last follower's amplification"},
                 "merge": {"throughput_veh_per_h": "throughput (veh/h)"}}.get(scenario, {}))
    rows = [{"model": r["name"], **{label: _fmt(r["sumo"].get(k)) for k, label in cols.items()}} for r in runs]
    for name, b in ((runs[0]["sumo"].get("baselines") or {}) if runs else {}).items():
        rows.append({"model": f"{name} (baseline)", **{label: _fmt(b.get(k)) for k, label in cols.items()}})
    if scenario == "ring" and runs:
        from bayes_cf.sumo.study import PUBLISHED_RING as pub

        rows.append({"model": "published experiment", **{label: "" for label in cols.values()},
                     "speed oscillation (km/h)": _fmt(
            pub["speed_range_kmh"][1] - pub["speed_range_kmh"][0]), "wave speed (km/h)": _fmt(
            -pub["wave_speed_upstream_kmh"])})
    rep.h(f"Inside SUMO: the {scenario}", 3)
    text = {"ring": "22 vehicles on a 230 m single-lane ring from rest (the experiment of Sugiyama et al., 2008, whose "
                    "jam travelled upstream at about 20 km/h, the vehicles stopping in it and leaving it at up to "
                    "40 km/h); the baselines are SUMO's IDM, EIDM and Krauss with their default parameters on the "
                    "same ring. A negative wave speed runs upstream.",
            "platoon": "the cell's platoon inside SUMO, with the residual draws of the project's own platoon, which "
                       "is the baseline: for a point estimate the two agree up to rounding until a vehicle first "
                       "touches its leader (the two contact rules differ after it); a posterior's vehicles each "
                       "drive their own draw in SUMO and the posterior mean in the project's platoon.",
            "merge": "a two-lane road with an on-ramp, half the vehicles the model's and half SUMO's IDM; the "
                     "baseline is the same flows with SUMO's IDM alone."}.get(scenario, "")
    rep.p("Each model drives the vehicles of a SUMO scenario (bayes-cf sumo; SUMO's lane changing, junctions and "
          "collision detection on, its car-following off for them): " + text + " Collisions count the model's "
          "vehicles stopped at a zero gap behind their leader and SUMO's own collisions. The cell's sumo/ folder "
          "holds the trajectories, SUMO's FCD output and the figures.")
    if scenario == "ring" and runs:
        waves = [r["name"] for r in runs if r["sumo"].get("wave_speed_kmh") is not None]
        calm = [r["name"] for r in runs if r["sumo"].get("wave_speed_kmh") is None]
        hit = [r["name"] for r in runs if (r["sumo"].get("collisions") or 0) > 0]
        rep.p(f"Stop-and-go waves (a speed oscillation of at least 1 m/s whose upstream wave was measured): "
              f"{', '.join(waves) or 'none'}; no wave: {', '.join(calm) or 'none'}. Collide on the ring: "
              f"{', '.join(hit) or 'none'}.")
    failed = [r for r in tried if "error" in r["sumo"]]
    if failed:
        rep.p("The SUMO scenario failed for " + "; ".join(f"{r['name']} ({r['sumo']['error']})" for r in failed)
              + " (the cells' fits and scores are kept).")
    if rows:
        rep.table(pd.DataFrame(rows).set_index("model"), f"every cell's model in SUMO's {scenario}")


def _speeds(info: dict) -> str:
    sp = info.get("leader_speeds") or [info.get("leader", {}).get("v_low"), info.get("leader", {}).get("v_high")]
    return " and ".join(str(x) for x in sp)


def _posterior_shape(rep: Report, r: dict, idata, names: list, diag: dict):
    """What a statistician checks beyond R-hat: the data set by prior against posterior, the IDM parameters'
    correlations, the energy plot, and PSIS-LOO leaving out a segment and a pair, with Pareto k."""
    from bayes_cf.fitting.inference_data import loo_by_group
    from bayes_cf.reporting.figures import energy_figure, khat_figure, pair_figure, prior_posterior_figure

    name = r["name"]
    seg = (_read_json(RunFolder(r["_run"]).fit).get("segments") if r.get("_run") else None) or {}
    if seg:
        which = ("every training segment" if seg.get("selection") == "all"
                 else f"a seeded subsample of the {seg.get('available', '?')} training segments")
        rep.p(f"Data: {seg.get('n_segments')} segments of {seg.get('segment_length')} steps "
              f"({seg.get('steps', '?')} steps), {which}.")
    if "prior" in idata.groups():
        rep.figure(f"prior_posterior_{name}", prior_posterior_figure(idata, names, name),
                   f"{name}: prior (grey) and posterior (green) of each parameter.")
    idm = [n for n in ("v0", "T", "s0", "a", "b") if n in idata.posterior and idata.posterior[n].ndim == 2]
    if len(idm) >= 2:
        rep.figure(f"pairs_{name}", pair_figure(idata, idm, name),
                   f"{name}: pairwise posterior draws of the IDM parameters, with their correlations.")
    if r.get("method") == "nuts" and "energy" in idata.sample_stats:
        rep.figure(f"energy_{name}", energy_figure(idata, name),
                   f"{name}: marginal energy against energy transitions (BFMI per chain "
                   + ", ".join(f"{b:.2f}" for b in (diag.get("bfmi") or [])) + ").")
    rows, khats = [], {}
    for by in ("segment", "pair"):
        try:
            loo, k = loo_by_group(idata, by)
        except Exception as exc:  # e.g. a posterior saved before pairs were recorded
            rep.p(f"PSIS-LOO by {by}: not available ({type(exc).__name__}: {exc}).")
            continue
        khats[by] = k
        rows.append({"left out": f"one {by}", "units": len(k), "elpd_loo": float(loo.elpd_loo), "se": float(loo.se),
                     "p_loo": float(loo.p_loo), "k <= 0.5": int((k <= 0.5).sum()),
                     "0.5 < k <= 0.7": int(((k > 0.5) & (k <= 0.7)).sum()), "k > 0.7": int((k > 0.7).sum())})
    if rows:
        rep.table(pd.DataFrame(rows).set_index("left out").map(_fmt), f"{name}: PSIS-LOO leaving out one segment and "
                  "one pair (segments of one pair are not independent); Pareto k counts")
        rep.figure(f"khat_{name}", khat_figure(khats, name), f"{name}: Pareto k per segment and per pair.")


def _svi_section(rep: Report, loaded: dict):
    """SVI posteriors against the NUTS posterior of the same model, data, seed and segments."""
    from bayes_cf.fitting.inference_data import svi_against_nuts

    def key(r):
        inf = r.get("inference_spec") or {}
        return (r.get("model"), r.get("seed"), (r.get("data") or {}).get("hash"),
                json.dumps(inf.get("bayes"), sort_keys=True), json.dumps(inf.get("split"), sort_keys=True))

    nuts = {key(r): (r, idata) for r, idata in loaded.values() if r.get("method") == "nuts"}
    by_ref = {}
    for r, idata in loaded.values():
        if r.get("method") == "svi" and key(r) in nuts:
            guide = (r.get("inference_spec") or {}).get("svi", {}).get("guide", "?")
            by_ref.setdefault(key(r), {})[f"{guide} ({r['name']})"] = (r, idata)
    if not by_ref:
        return
    rep.h("SVI against NUTS", 3)
    rep.p("Each variational posterior beside the NUTS posterior of the same model on the same segments: how far "
          "its mean lies from NUTS's in NUTS standard deviations, and the ratio of its standard deviation to "
          "NUTS's (1 is right; mean-field guides are known to come out too narrow where parameters correlate). "
          "Wall times are each cell's fit.")
    for k, fits in by_ref.items():
        r_nuts, id_nuts = nuts[k]
        table = svi_against_nuts({g: idata for g, (_, idata) in fits.items()}, id_nuts)
        secs = {g: (r.get("wall_seconds") or {}).get("fit") for g, (r, _) in fits.items()}
        table["fit (s)"] = table["guide"].map(secs)
        table = table.set_index("guide")
        rep.table(table.map(_fmt), f"{k[0]} (seed {k[1]}): SVI guides against NUTS "
                  f"(NUTS fit {_fmt((r_nuts.get('wall_seconds') or {}).get('fit'))} s)")


def _bayes_section(rep: Report, runs: list):
    """Diagnostics of every Bayesian fit in ``runs``, a list of ``(record, run folder)``."""
    bayes = [(r, RunFolder(run)) for r, run in runs if r.get("status") == "done" and RunFolder(run).has_posterior()]
    if not bayes:
        return
    rep.h("Bayesian fits: diagnostics")
    loaded = {}
    for r, run in bayes:
        r = {**r, "_run": str(run.path)}
        loaded[r["name"]] = (r, _bayes_fit(rep, r, run))
    _svi_section(rep, loaded)
    _loo_comparison(rep, loaded)


def _chain_line(diag: dict) -> str:
    bits = []
    if "divergences" in diag:
        bits.append(f"divergences {diag['divergences']} (per chain {diag.get('divergences_per_chain')})")
    if diag.get("bfmi"):
        bits.append("BFMI " + ", ".join(f"{b:.2f}" for b in diag["bfmi"]))
    if "max_r_hat" in diag:
        bits.append(f"max R-hat {diag['max_r_hat']:.3f}, min bulk ESS {diag['min_ess_bulk']:.0f}")
    if "mean_tree_depth" in diag:
        bits.append(f"mean tree depth {diag['mean_tree_depth']:.1f}")
    if diag.get("chain_errors"):
        bits.append(f"**{len(diag['chain_errors'])} chains failed**: {diag['chain_errors']}")
    line = "; ".join(bits) + "." if bits else "Variational fit (no chain diagnostics)."
    if diag.get("fixed"):
        line += " Held fixed (not sampled): " + ", ".join(f"{k} = {_fmt(v)}" for k, v in diag["fixed"].items()) + "."
    return line


def _bayes_fit(rep: Report, r: dict, run: RunFolder):
    """One Bayesian fit's diagnostics: the chains, the ArviZ summary, trace, rank and predictive plots, the
    posterior's shape, the prior predictive check. Returns its posterior."""
    import arviz as az

    from bayes_cf.fitting import load_posterior
    from bayes_cf.reporting.figures import ppc_figure, rank_figure, trace_figure

    idata = load_posterior(run.posterior)
    diag = _read_json(run.diagnostics)
    rep.h(f"{r['name']} ({r.get('method', '').upper()})", 3)
    rep.p(_chain_line(diag))
    names = diag.get("parameters") or [k for k in idata.posterior.data_vars if not k.startswith("z_")][:8]
    scalars = [k for k in names if idata.posterior[k].ndim == 2]   # the plots take one number per draw
    # an SVI posterior is one set of independent draws: chain diagnostics (R-hat, ESS) do not apply
    summ = az.summary(idata, var_names=names, kind="all" if r.get("method") == "nuts" else "stats",
                      round_to="none")
    cols = [c for c in ("mean", "sd", "hdi_3%", "hdi_97%", "mcse_mean", "ess_bulk", "ess_tail", "r_hat") if c in summ]
    rep.table(summ[cols].map(_fmt), f"{r['name']}: ArviZ summary (R-hat, bulk and tail ESS, MCSE)")
    if r.get("method") == "nuts":
        rep.figure(f"trace_{r['name']}", trace_figure(idata, scalars, r["name"]),
                   f"{r['name']}: posterior densities per chain and the chains' draws.")
        rep.figure(f"rank_{r['name']}", rank_figure(idata, scalars, r["name"]),
                   f"{r['name']}: rank plots (near-uniform bars mean the chains mix).")
    if "posterior_predictive" in idata.groups():
        rep.figure(f"ppc_{r['name']}", ppc_figure(idata, r["name"]),
                   f"{r['name']}: posterior predictive densities of the observed accelerations against the data.")
    _posterior_shape(rep, r, idata, scalars, diag)
    pp = diag.get("prior_predictive_check")
    if pp:
        rep.p("Prior predictive check: " + ", ".join(f"{k} {_fmt(v)}" for k, v in pp.items()) + ".")
    return idata


def _loo_comparison(rep: Report, loaded: dict) -> None:
    """``az.compare`` of the fits that score the same segments (same seed, ``bayes`` settings and data)."""
    from bayes_cf.fitting import compare_fits

    groups = {}
    for name, (r, idata) in loaded.items():
        key = (r.get("seed"), json.dumps(r.get("inference_spec", {}).get("bayes"), sort_keys=True),
               r.get("data", {}).get("hash"))
        groups.setdefault(key, {})[name] = idata
    rep.h("LOO comparison", 3)
    compared = False
    for key, fits in groups.items():
        if len(fits) < 2:
            continue
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                cmp = compare_fits(fits)
            for w in {str(w.message).split(".")[0] for w in caught}:
                rep.p(f"ArviZ warned: {w}.")
        except Exception as exc:  # recorded in the report, not fatal to it
            rep.p(f"Seed {key[0]}: the fits could not be compared ({type(exc).__name__}: {exc}).")
            continue
        cols = [c for c in ("rank", "elpd_loo", "p_loo", "elpd_diff", "weight", "se", "dse", "warning") if c in cmp]
        rep.table(cmp[cols].map(_fmt), f"seed {key[0]}: fits on the same segments ranked by PSIS-LOO (az.compare)")
        compared = True
    if not compared:
        rep.p("No two Bayesian fits share their segments (same seed, data and `bayes` settings): nothing to compare.")


def _objective(record: dict) -> str:
    """What a cell optimised: the MAP objective (``likelihood``, the paper's, or ``closed_loop``), or the method."""
    inf = record.get("inference_spec") or {}
    if inf.get("method", record.get("method")) != "map":
        return str(inf.get("method", record.get("method", "")))
    return str((inf.get("map") or {}).get("objective", "likelihood"))


def _selection(record: dict) -> str:
    """What chose a MAP fit's epoch: the validation NLL, or under the closed-loop objective the rollouts' CRPS
    (or the training term, ``selection = "objective"``) plus ``selection_nll_weight`` times the NLL."""
    inf = record.get("inference_spec") or {}
    if inf.get("method", record.get("method")) != "map":
        return "-"
    m = inf.get("map") or {}
    if m.get("objective", "likelihood") != "closed_loop":
        return "validation NLL"
    watched = "rollout CRPS" if m.get("selection") == "crps" else "rollout term"
    rw = float(m.get("rollout_weight", 1.0))
    watched = watched if rw == 1 else f"{rw:g} x {watched}"
    w = float(m.get("selection_nll_weight", 1.0))
    return watched if w == 0 else f"{'' if w == 1 else f'{w:g} x '}validation NLL + {watched}"


def _spans_per_step(record: dict) -> str:
    """Spans per MAP optimiser step (:func:`bayes_cf.fitting.map.spans_per_step`: the inference spec's
    ``batch_size``, or the model spec's ``[segments] per_step`` where that is 0); ``-`` for other methods."""
    inf = record.get("inference_spec") or {}
    if inf.get("method", record.get("method")) != "map":
        return "-"
    n = int((inf.get("map") or {}).get("batch_size", 1))
    return str(n or int(((record.get("model_spec") or {}).get("segments") or {}).get("per_step", 1)))


def _likelihood(record: dict) -> str:
    """The likelihood a cell's model was fitted under (``multistate`` or the paper's ``accel``, with ``t<nu>``
    after it for Student-t noise; ``-`` for the oracle, which is not fitted)."""
    if record.get("method") == "oracle":
        return "-"
    spec = record.get("model_spec") or {}
    lik = str(spec.get("likelihood", "accel"))
    if spec.get("noise_family") == "student_t":
        lik += f", t{float((spec.get('noise') or {}).get('nu', 4.0)):g}"
    return lik


def _crps_by_cell(scores: pd.DataFrame) -> pd.DataFrame:
    """Mean CRPS of speed and gap over starts per grid cell (rows: cell keys; columns ``v``, ``s``), from the
    conditioned rollouts (the protocol's numbers)."""
    sub = scores[(scores["metric"] == "CRPS") & scores["state"].isin(["v", "s"])]
    if "mode" in sub:
        sub = sub[sub["mode"] == "conditioned"]
    return sub.groupby(["cell", "state"])["value"].mean().unstack("state")


def _oracle_section(rep: Report, scores: pd.DataFrame, records: list):
    """Each model's CRPS of speed and gap over the oracle's (the true process, same starts and protocol)."""
    done = {r["key"]: r for r in records if r.get("status") == "done" and "key" in r}
    oracles = [k for k, r in done.items() if r.get("method") == "oracle"]
    if not oracles or "cell" not in scores:
        return
    crps = _crps_by_cell(scores)
    rows = []
    for key, r in done.items():
        if key not in crps.index or r.get("method") == "oracle":
            continue
        ref = next((o for o in oracles if done[o].get("seed") == r.get("seed")  # the same test pairs
                    and done[o].get("fold") == r.get("fold")), oracles[0])
        truth = ((r.get("mean_diagnostics") or {}).get("test") or {}).get("truth") or {}
        rows.append({"cell": r["name"], "objective": _objective(r), "likelihood": _likelihood(r),
                     "training data (h)": r.get("train_hours"),
                     "CRPS(v) / oracle": crps.loc[key, "v"] / crps.loc[ref, "v"],
                     "CRPS(s) / oracle": crps.loc[key, "s"] / crps.loc[ref, "s"],
                     "explained true mean": truth.get("explained_true_mean"),
                     "gap response RMSE": truth.get("gap_response_rmse"),
                     "gap response median |diff|": truth.get("gap_response_median_abs"),
                     "dv response RMSE": truth.get("closing_speed_response_rmse"),
                     "∂a/∂s median |diff|": truth.get("gap_partial_median_abs"),
                     "∂a/∂dv median |diff|": truth.get("closing_speed_partial_median_abs")})
    if not rows:
        return
    rep.h("Against the oracle (synthetic truth)")
    rep.p("The data are a synthetic truth, so the true process itself was rolled out from the same starts by the "
          "same protocol (the *oracle* row of the summary table). Below, each model's CRPS of speed and gap over "
          "the oracle's (1 is as good as the truth), and on the test pairs how close its mean is to the true IDM: "
          "the share of the true mean's variance its teacher-forced output explains, the RMS and median "
          "differences (m/s²) of its gap and closing-speed response curves from the true IDM's (at the median "
          "speed over each variable's range, where the RMS is dominated by small gaps the records rarely reach at "
          "that speed), and the median absolute difference of its partial derivatives from the true IDM's at the "
          "recorded contexts (1/s² and 1/s; the true medians are in the cell records).")
    rep.table(pd.DataFrame(rows).set_index("cell").map(_fmt), "CRPS relative to the oracle and agreement with the "
                                                                "true mean")


def _learning_section(rep: Report, scores: pd.DataFrame, records: list):
    """CRPS(v) and CRPS(s) against hours of training data, when the grid ran several training fractions."""
    from bayes_cf.reporting.figures import learning_curve_figure

    done = [r for r in records if r.get("status") == "done" and "key" in r]
    if len({r.get("train_fraction") for r in done if r.get("method") != "oracle"}) < 2 or "cell" not in scores:
        return
    crps = _crps_by_cell(scores)
    rows = []
    for r in done:
        if r["key"] not in crps.index:
            continue
        label = r.get("inference", "")
        base = label.rsplit("-f", 1)[0] if "-f" in label else label
        rows.append({"series": r["model"] if base in ("map", "oracle") else f"{r['model']} ({base})",
                     "oracle": r.get("method") == "oracle", "hours": r.get("train_hours"), "seed": r.get("seed"),
                     "crps_v": crps.loc[r["key"], "v"], "crps_s": crps.loc[r["key"], "s"]})
    curve = pd.DataFrame(rows)
    rep.h("Learning curves")
    rep.p("CRPS of speed and gap on the same test pairs against the hours of training data each fit saw (a share of "
          "the training pairs' driving time, `[split] train_fraction`; validation and test pairs unchanged). Lower "
          "is better; the dashed line is the oracle where the data are a synthetic truth.")
    rep.figure("learning_curve", learning_curve_figure(curve), "CRPS(v) and CRPS(s) against hours of training data, "
               "per model (mean over seeds).")
    table = (curve[~curve["oracle"]].groupby(["series", "hours"])[["crps_v", "crps_s"]].mean().reset_index()
             .set_index("series"))
    rep.table(table.map(_fmt), "CRPS against hours of training data")


def _cells_section(rep: Report, records: list, skipped: list):
    rep.h("Cells")
    rows = []
    for r in records:
        w = r.get("wall_seconds", {})
        rows.append({"cell": r.get("name"), "status": r.get("status"), "attempts": r.get("attempts"),
                     "objective": _objective(r), "epoch chosen by": _selection(r), "likelihood": _likelihood(r),
                     "spans per step": _spans_per_step(r), "training data (h)": _fmt(r.get("train_hours")),
                     "fit (s)": _fmt(w.get("fit")), "evaluate (s)": _fmt(w.get("evaluate")),
                     "figures + platoon (s)": _fmt(w.get("figures_and_platoon")), "total (s)": _fmt(w.get("total")),
                     "code": code_label(r), "error": r.get("error", "")})
    rep.table(pd.DataFrame(rows).set_index("cell"), "every cell: status, attempts, wall time and the code that "
                                                    "computed it (bayes_cf version, source hash, git commit)")
    if skipped:
        rep.p("Not run: " + "; ".join(f"{s['model']} x {s['inference']} ({s['reason']})" for s in skipped) + ".")
    params = [{"cell": r["name"], **{k: _fmt(v) for k, v in (r.get("parameters") or {}).items()}}
              for r in records if r.get("status") == "done" and r.get("parameters")]
    if params:
        rep.table(pd.DataFrame(params).set_index("cell").fillna(""),
                  "fitted parameters (MAP; posterior means for NUTS/SVI)")


def _provenance_section(rep: Report, prov: dict, machine: dict, data: dict | None, records: list, extra: dict):
    rep.h("Provenance")
    v = prov.get("versions", {})
    rep.p(f"git commit `{prov.get('git_commit')}`; data {data.get('name') if data else '?'} hash "
          f"`{(data or {}).get('hash', '')}`; seeds {sorted({r.get('seed') for r in records if 'seed' in r})}; "
          f"machine {machine.get('platform', '?')}, {machine.get('cpus', '?')} cores"
          f"{', ' + str(machine['memory_gb']) + ' GB' if 'memory_gb' in machine else ''}.")
    if v:
        rep.table(pd.DataFrame({"version": v}).rename_axis("package"), "package versions")
    specs = {r["name"]: {"model_spec": r.get("model_spec"), "inference_spec": r.get("inference_spec"),
                         "seed": r.get("seed"), "protocol": r.get("protocol")} for r in records if "name" in r}
    rep.code(json.dumps(specs, indent=1, default=str), "specs, seeds and protocol of every cell")
    rep.code(json.dumps({"provenance": prov, "machine": machine, "data": data, **extra}, indent=1, default=str),
             "full provenance record")


# -- entry points ----------------------------------------------------------------------------------------

def _grid_report(root: Path, title: str | None) -> Report:
    gf = GridFolder(root)
    grid = check_grid(_read_json(gf.grid), gf.grid, root)
    records = grid["cells"]
    for r in records:  # every finished cell's figure data, before any figure is drawn
        if r.get("status") == "done":
            check_cell_files(root / r["folder"])
    scores = read_table(gf.scores, "grid's scores table", SCORES_COLUMNS) if gf.scores.exists() else pd.DataFrame()
    data = grid.get("data") or {}
    rep = Report(title or f"bayes_cf report: {root.name}")
    done = [r for r in records if r.get("status") == "done"]
    failed = [r for r in records if r.get("status") != "done"]
    rep.p(f"{len(records)} cells ({len(done)} finished, {len(failed)} not) on `{data.get('name', '?')}` "
          f"({data.get('pairs', '?')} pairs, step {data.get('dt', '?')} s); protocol "
          + ", ".join(f"{k} {v}" for k, v in (grid.get("protocol") or {}).items()) + ".")
    if failed:
        rep.p("**Cells without results**: " + "; ".join(f"{r.get('name')}: {r.get('status')}"
                                                       f"{' (' + r['error'] + ')' if r.get('error') else ''}"
                                                       for r in failed) + ".")
    if len(scores):
        _scores_section(rep, scores, "")
        if gf.log_scores.exists():
            _log_score_section(rep, read_table(gf.log_scores, "grid's log scores", LOG_SCORE_COLUMNS))
        _oracle_section(rep, scores, records)
        _learning_section(rep, scores, records)
    if (grid.get("oracle") or {}).get("note"):
        rep.p(grid["oracle"]["note"][0].upper() + grid["oracle"]["note"][1:] + ".")
    if gf.calibration.exists():
        _calibration_section(rep, read_table(gf.calibration, "grid's calibration table", CALIBRATION_COLUMNS))
    md_rows = []
    for r in sorted(done, key=lambda r: (r.get("seed", 0), r.get("name", ""))):
        md = r.get("mean_diagnostics") or {}
        md_rows.append((r["name"], md.get("test") or md.get("validation") or md.get("train")))
    _means_section(rep, md_rows)
    _records_section(rep, data, [r.get("model_spec") for r in done])
    _likelihood_section(rep, [r.get("model_spec") for r in done])
    _cell_figures(rep, root, records)
    _bayes_section(rep, [(r, CellFolder(root / r["folder"]).run.path) for r in records if "folder" in r])
    _cells_section(rep, records, grid.get("skipped", []))
    extra = {k: grid[k] for k in ("wall_seconds", "scheduler", "demo") if k in grid}
    _provenance_section(rep, grid.get("provenance", {}), grid.get("machine", {}), data, records, extra)
    return rep


def _fit_report(root: Path, title: str | None) -> Report:
    from bayes_cf.reporting.figures import training_curve

    run = RunFolder(root)
    fit = run.read_fit()   # checked against the run folder's schema: a damaged record is bad input
    spec, inf = fit.get("model_spec", {}), fit.get("inference_spec", {})
    name = spec.get("name", root.name)
    rep = Report(title or f"bayes_cf report: {name} ({inf.get('method', 'map').upper()})")
    data = fit.get("data", {})
    rep.p(f"Model `{name}` (mean {spec.get('mean')}, residual {spec.get('residual')}, likelihood "
          f"{spec.get('likelihood')}) fitted by {inf.get('method', 'map').upper()} on `{data.get('name')}` "
          f"({data.get('pairs')} pairs; test pairs {len(fit.get('split', {}).get('test', []))}); seed {fit.get('seed')}.")
    if fit.get("parameters"):
        rep.table(pd.DataFrame({"value": {k: _fmt(v) for k, v in fit["parameters"].items()}}).rename_axis("parameter"),
                  "fitted parameters")
    if fit.get("history"):
        rep.h("Training")
        rep.figure("training_curve", training_curve(fit["history"], name),
                   f"{name}: NLL per step by epoch (best epoch {fit.get('best_epoch')}, stopped: {fit.get('stopped')}).")
    ev = run.eval
    if ev.scores.exists():
        _scores_section(rep, read_table(ev.scores, "evaluation's scores table", SCORES_COLUMNS[:-3]), "")
    if ev.calibration.exists():
        _calibration_section(rep, read_table(ev.calibration, "evaluation's calibration table",
                                             CALIBRATION_COLUMNS[:-3]))
    md = (ev.read_summary() if ev.summary.exists() else {}).get("mean_diagnostics") or (
        (fit.get("mean_diagnostics") or {}).get("validation") or (fit.get("mean_diagnostics") or {}).get("train"))
    _means_section(rep, [(name, md)])
    record = {"name": name, "folder": ".", "status": "done", "method": inf.get("method"), "seed": fit.get("seed"),
              "inference_spec": inf, "data": data, "model_spec": spec}
    _bayes_section(rep, [(record, root)])
    _provenance_section(rep, fit.get("provenance", {}), {}, data, [record], {})
    return rep


def build_report(directory, out=None, title: str | None = None) -> dict:
    """Write ``report.html``, ``report.md`` (+ ``report_files/``) and ``report.json`` for ``directory``.

    ``directory`` is a grid's folder (``grid.json``, from :func:`~bayes_cf.experiment.run_grid`, the demo
    or ``bayes-cf ablate``) or one fit's run folder (``fit.json``, from ``bayes-cf fit``). Returns the
    paths written and the manifest.
    """
    root = Path(directory)
    if GridFolder(root).grid.exists():
        rep = _grid_report(root, title)
    elif RunFolder(root).fit.exists():
        rep = _fit_report(root, title)
    else:
        raise DataError(root, "nothing to report here: no grid.json (bayes-cf ablate / demo) or fit.json "
                              "(bayes-cf fit)")
    out = ReportFolder(out if out is not None else root)
    out.path.mkdir(parents=True, exist_ok=True)
    md, files = rep.markdown(ReportFolder.FILES)
    for fname, data in files.items():
        atomic_write_bytes(out.files / fname, data)
    for old in out.files.glob("*.png"):  # figures of an earlier report that this one has not
        if old.name not in files:
            old.unlink()
    atomic_write_text(out.md, md)
    atomic_write_text(out.html, rep.html())
    manifest = rep.manifest()
    atomic_write_json(out.json, manifest)
    return {"html": str(out.html), "markdown": str(out.md), **manifest}
