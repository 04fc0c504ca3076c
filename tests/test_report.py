"""The report, checked as a person would: opened in a headless browser, every figure and table rendered;
its Markdown twin; the report of a single fit; the command's errors."""

import html
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from bayes_cf.data import load
from bayes_cf.evaluation import evaluate_run
from bayes_cf.fitting import fit_map
from bayes_cf.reporting import build_report
from bayes_cf.specs import load_inference_spec, load_model_spec

# run once the page has loaded: what the browser made of every image and table
CHECK = """<script>
window.addEventListener("load", function () {
  var imgs = Array.from(document.images).map(function (i) {
    return {id: i.parentElement.id, ok: i.complete && i.naturalWidth > 0, width: i.naturalWidth,
            shown: i.getBoundingClientRect().width};
  });
  var tables = Array.from(document.querySelectorAll("table")).map(function (t) {
    return {caption: t.caption ? t.caption.textContent : "", rows: t.tBodies[0] ? t.tBodies[0].rows.length : 0,
            cells: t.querySelectorAll("td").length, height: t.getBoundingClientRect().height};
  });
  var heads = Array.from(document.querySelectorAll("h2, h3")).map(function (h) { return h.textContent; });
  var pre = document.createElement("pre");
  pre.id = "bayes-cf-check";
  pre.textContent = JSON.stringify({images: imgs, tables: tables, heads: heads});
  document.body.appendChild(pre);
});
</script>"""


def _browser():
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _render(page, tmp_path) -> dict:
    browser = _browser()
    if browser is None:
        pytest.skip("no Chromium on this machine: `python3 tasks.py test` installs Debian's chromium when it runs "
                    "as root with apt-get; elsewhere install chromium to run this check")
    check = tmp_path / "check.html"
    check.write_text(page.read_text().replace("</body>", CHECK + "</body>"))
    proc = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                           "--disable-background-networking", "--disable-component-update", "--disable-sync",
                           f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1280,1000",
                           "--virtual-time-budget=15000", "--dump-dom", check.as_uri()],
                          capture_output=True, text=True, timeout=180)
    m = re.search(r'<pre id="bayes-cf-check">(.*?)</pre>', proc.stdout, re.S)
    assert m, f"the browser did not run the page's check: {proc.stderr[-2000:]}"
    return json.loads(html.unescape(m.group(1)))


@pytest.fixture(scope="module")
def demo_report(quick_demo):
    out, _ = quick_demo
    return out, json.loads((out / "report.json").read_text())


def test_report_renders_every_figure_and_table_in_a_browser(demo_report, tmp_path):
    out, manifest = demo_report
    page = out / "report.html"
    text = page.read_text()
    assert not re.search(r'(src|href)="(https?:)?//', text), "the report must not load anything from a network"
    got = _render(page, tmp_path)
    assert [i["id"] for i in got["images"]] == manifest["figures"]
    for img in got["images"]:
        assert img["ok"] and img["width"] > 200 and img["shown"] > 200, img
    assert [t["caption"] for t in got["tables"]] == manifest["tables"]
    for t in got["tables"]:
        assert t["rows"] >= 1 and t["cells"] >= 2 and t["height"] > 20, t
    assert got["heads"] == manifest["sections"]
    # the parts the issue asks for
    figs = set(manifest["figures"])
    assert {"fig5_error_distributions", "fig4_examples", "fig3_platoon"} <= figs
    assert {"fig2_deepar-gibbs", "fig2_mlp-gibbs", "fig2_idm-gibbs"} <= figs
    for name in ("idm-se-nuts-s0", "idm-gibbs-nuts-s0"):
        assert {f"trace_{name}", f"rank_{name}", f"ppc_{name}"} <= figs
    assert any("PSIS-LOO" in t for t in manifest["tables"])
    assert "LOO comparison" in manifest["sections"] and "Provenance" in manifest["sections"]


def test_markdown_twin_links_the_same_figures_and_marks_the_best(demo_report):
    out, manifest = demo_report
    md = (out / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\((report_files/[^)]+)\)", md)
    assert [link.split("/")[-1][:-4] for link in links] == manifest["figures"]
    for link in links:
        assert (out / link).stat().st_size > 1000
    summary = md.split("*summary table*")[1].split("\n\n")[1]
    rows = [r for r in summary.splitlines() if r.startswith("| RMSE") or r.startswith("| CRPS") or r.startswith("| ES")]
    # at most one best per row and set of test pairs (the single split's, the cross-validation's), marked only
    # where its lead over that set's runner-up is outside their paired interval
    assert len(rows) == 9 and all(r.count("**") in (0, 2, 4) for r in rows)
    assert any("**" in r for r in rows)
    scores = pd.read_parquet(out / "scores.parquet")
    scores = scores[scores["mode"] == "conditioned"]
    for row in rows:  # each bold number is the minimum of its set of pairs (the standard errors left out)
        means = re.sub(r"\(\d+\.\d+\)", "", row.split("|", 2)[2].replace("**", ""))
        nums = [float(x) for x in re.findall(r"\d+\.\d+", means)]
        assert len(nums) == len(re.findall(r"\(\d+\.\d+\)", row))  # every number has its standard error
        metric, state = row.split("|")[1].strip()[:-1].split("(")
        sub = scores[(scores["metric"] == metric) & (scores["state"] == state)]
        lowest = {round(g.groupby(["model", "inference"])["value"].mean().min(), 3)
                  for _, g in sub.groupby(sub["inference"] == "map-cv")}
        bold = {float(x) for x in re.findall(r"\*\*(\d+\.\d+)", row)}
        assert bold <= lowest, (row, lowest)
    assert "How sure: intervals over test pairs and paired comparisons" in manifest["sections"]
    assert {"scores with 95 % intervals", "paired comparisons with each score's best"} <= set(manifest["tables"])
    assert "The log score of the test record" in manifest["sections"]
    assert "log scores with 95 % intervals" in manifest["tables"]
    assert "git commit" in md and "fhwa-hv" in md and "package versions" in md
    assert "| rollout CRPS |" in md and "| validation NLL |" in md  # what chose each MAP fit's epoch
    # the records' defects (bayes-cf data check on fhwa-hv: 33 speed steps), and what they mean for the
    # Gaussian multi-state models beside the Student-t one
    assert "The records" in manifest["sections"] and "defects of the record" in manifest["tables"]
    records = md.split("## The records")[1].split("\n## ")[0]
    assert re.search(r"\| speed step misses v \+ a dt by more than speed_tol \| 33 \|", records), records
    assert "idm-se" in records and 'noise_family = "student_t"' in records
    assert "multistate, t4" in md                         # the Student-t cells named as such in the cells table
    assert "| spans per step |" in md


def test_the_cells_table_says_what_chose_the_epoch():
    from bayes_cf.reporting.build import _selection

    def rec(**m):
        return {"method": "map", "inference_spec": {"method": "map", "map": m}}

    assert _selection(rec(objective="likelihood")) == "validation NLL"
    assert _selection(rec(objective="closed_loop", selection="crps", selection_nll_weight=0.0)) == "rollout CRPS"
    assert (_selection(rec(objective="closed_loop", selection="crps", selection_nll_weight=1.0))
            == "validation NLL + rollout CRPS")
    assert (_selection(rec(objective="closed_loop", selection="objective", selection_nll_weight=0.5,
                           rollout_weight=2.0)) == "0.5 x validation NLL + 2 x rollout term")
    assert _selection(rec(objective="closed_loop")) == "validation NLL + rollout term"  # a fit from before the keys
    assert _selection({"method": "nuts", "inference_spec": {"method": "nuts"}}) == "-"


def test_the_cells_table_says_how_many_spans_each_optimiser_step_took():
    from bayes_cf.reporting.build import _spans_per_step

    def rec(batch_size=None, per_step=None, method="map"):
        m = {} if batch_size is None else {"batch_size": batch_size}
        seg = {} if per_step is None else {"per_step": per_step}
        return {"method": method, "inference_spec": {"method": method, "map": m}, "model_spec": {"segments": seg}}

    assert _spans_per_step(rec(batch_size=0, per_step=16)) == "16"     # the model spec's
    assert _spans_per_step(rec(batch_size=4, per_step=16)) == "4"      # the inference spec's, for every model
    assert _spans_per_step(rec()) == "1"                                # a record from before the keys
    assert _spans_per_step(rec(method="nuts")) == "-"


def test_report_of_a_single_map_fit(tmp_path):
    table = load("fhwa-hv")
    spec = load_model_spec("idm-gibbs")
    run = tmp_path / "run"
    fit_map(spec, load_inference_spec("map"), table, out_dir=run, max_epochs=2, quiet=True)
    evaluate_run(run, table, run / "eval", samples=10)
    res = build_report(run)
    assert res["figures"] == ["training_curve", "fig5_error_distributions", "calibration_coverage", "calibration_pit",
                              "mean_response"]
    assert "summary table" in res["tables"] and "fitted parameters" in res["tables"]
    md = (run / "report.md").read_text()
    assert "idm-gibbs" in md and "| CRPS(a) |" in md and "## Calibration of the rollouts" in md
    assert "## What the mean models learned" in md and "teacher-forced mean diagnostics" in res["tables"]
    assert pd.read_parquet(run / "eval" / "scores.parquet")["method"].eq("map").all()


def test_report_of_a_single_nuts_fit(tmp_path):
    from bayes_cf.dynamics import IDMParams, Residual, simulate_truth
    from bayes_cf.fitting import fit_bayes
    from bayes_cf.specs import InferenceSpec, ModelSpec

    data = simulate_truth(n_pairs=8, duration=30, idm=IDMParams(), residual=Residual("se", 1.0, 0.2), seed=0)
    inf = InferenceSpec.from_dict({"method": "nuts", "nuts": {"chains": 2, "warmup": 30, "draws": 30},
                                   "split": {"n_test": 0}, "bayes": {"n_segments": 4, "segment_length": 20,
                                                                    "posterior_predictive_draws": 5}})
    run = tmp_path / "nuts"
    fit_bayes(ModelSpec.from_dict(dict(name="idm-se", mean="idm", residual="se")), inf, data, out_dir=run, quiet=True)
    res = build_report(run)
    assert res["figures"] == ["mean_response", "trace_idm-se", "rank_idm-se", "ppc_idm-se", "prior_posterior_idm-se",
                              "pairs_idm-se", "energy_idm-se", "khat_idm-se"]
    assert any("ArviZ summary" in t for t in res["tables"]) and "Bayesian fits: diagnostics" in res["sections"]
    assert any("PSIS-LOO leaving out one segment and one pair" in t for t in res["tables"])
    md = (run / "report.md").read_text()
    assert "4 segments of 20 steps (80 steps), a seeded subsample" in md
    from bayes_cf.fitting import load_posterior
    from bayes_cf.fitting.inference_data import loo_by_group

    idata = load_posterior(run / "posterior.nc")       # each segment's pair survives the netCDF round trip
    pairs = idata.log_likelihood["accel"].coords["pair"].values
    (_, k_seg), (loo_pair, k_pair) = loo_by_group(idata, "segment"), loo_by_group(idata, "pair")
    assert len(k_seg) == 4 and len(k_pair) == len(set(pairs)) and list(k_pair.index) == sorted(set(pairs))


def test_report_command_errors_are_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "bayes_cf", "report", str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "nothing to report" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.slow
def test_report_puts_svi_guides_beside_nuts(tmp_path):
    """A grid with NUTS and SVI fits of one model on the same segments: the report's SVI-against-NUTS table."""
    from bayes_cf.dynamics import IDMParams, Residual, simulate_truth
    from bayes_cf.experiment import Cell, Protocol, run_grid
    from bayes_cf.specs import InferenceSpec, ModelSpec

    data = simulate_truth(n_pairs=10, duration=60, idm=IDMParams(), residual=Residual("se", 1.0, 0.2), seed=3)
    base = {"split": {"n_test": 2, "min_test_duration": 30.0},
            "bayes": {"n_segments": 0, "segment_length": 25, "posterior_predictive_draws": 5, "prior_predictive": False}}
    nuts = InferenceSpec.from_dict({"method": "nuts", "nuts": {"chains": 2, "warmup": 40, "draws": 40}, **base})
    spec = ModelSpec.from_dict(dict(name="idm-se", mean="idm", residual="se"))
    cells = [Cell(spec, nuts, 0, "nuts")]
    for guide in ("normal", "lowrank"):
        svi = InferenceSpec.from_dict({"method": "svi", "svi": {"guide": guide, "steps": 300, "draws": 200}, **base})
        cells.append(Cell(spec, svi, 0, f"svi-{guide}"))
    out = tmp_path / "grid"
    res = run_grid(cells, data, out, Protocol(samples=4, platoon_vehicles=2, platoon_duration=50.0, example_rollouts=2),
                   workers=2, quiet=True)
    assert not res.failed, res.failed
    rep = build_report(out)
    assert "SVI against NUTS" in rep["sections"]
    md = Path(rep["markdown"]).read_text()
    assert "mean shift (NUTS sd)" in md and "lowrank (idm-se-svi-lowrank-s0)" in md and "normal (idm-se-svi-normal-s0)" in md


def test_the_report_tells_a_constant_mean_from_an_uninformative_one():
    """A mean that hardly varies and one that varies without tracking the record get different warnings."""
    from bayes_cf.reporting.build import Report, _means_section

    def diag(ev, spread, kind):
        return {"rmse": 0.8, "explained_variance": ev, "spread_ratio": spread, "correlation": 0.2, "slope_gap": 0.01,
                "slope_closing_speed": -0.3, "degenerate": ev < 0.05 or spread < 0.1, "degenerate_kind": kind}

    rep = Report("t")
    rows = [("flat", diag(0.001, 0.004, "constant")), ("wiggly", diag(-0.14, 0.67, "uninformative")),
            ("good", diag(0.6, 0.8, None)), ("flat-2", diag(0.0, 0.002, "constant")),
            ("wiggly-2", diag(-0.1, 0.5, "uninformative"))]
    _means_section(rep, rows)
    md, _ = rep.markdown("files")
    assert "**Warning: 2 constant means** (flat, flat-2)" in md
    assert "**Warning: 2 uninformative means** (wiggly, wiggly-2)" in md
    table = md.split("teacher-forced mean diagnostics")[1]
    assert "| flat |" in table and "**constant**" in table and "**uninformative**" in table
    assert re.search(r"\| good \|.*\| no \|", table)
