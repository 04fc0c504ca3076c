"""The ``bayes-cf`` command line.

Exit status: 0 done; 2 bad input or usage (one line on stderr, no traceback); 1 an internal error (the
traceback is shown with ``--debug``).
"""

from __future__ import annotations

import argparse
import json
import sys
import traceback

from bayes_cf import __version__
from bayes_cf.arguments import RULES
from bayes_cf.errors import BayesCFError

__all__ = ["main"]


def _rule(name: str):
    """An argparse type from the shared rule ``name`` (bayes_cf.arguments): a bad value is a usage error."""
    def convert(text):
        try:
            return RULES[name](text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    convert.__name__ = name  # argparse names the type in its message
    return convert


def _columns(text: str) -> dict:
    out = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        if "=" not in item:
            raise argparse.ArgumentTypeError(f"column map entry {item!r} is not CANONICAL=NAME")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def _add_source_options(p: argparse.ArgumentParser, positional: bool = True) -> None:
    help_ = "a bundled set (fhwa-hv, fhwa-acc), a HighD folder, or a CSV/parquet file"
    if positional:
        p.add_argument("source", metavar="SOURCE", help=help_)
    else:
        p.add_argument("--data", dest="source", metavar="SOURCE", required=True, help=help_)
    p.add_argument("--format", choices=("highd", "csv", "parquet"), help="source format (inferred when omitted)")
    p.add_argument("--units", choices=("si", "ft"), default="si", help="units of a CSV/parquet file (default si)")
    p.add_argument("--columns", type=_columns, metavar="MAP",
                   help="column map for a CSV/parquet file, e.g. 's=Space_Headway,v=v_Vel'")
    p.add_argument("--dt", type=_rule("dt"), default=None, help="resample to this step in seconds (default 0.2)")
    p.add_argument("--native", action="store_true", help="keep the source's own step (no resampling)")
    p.add_argument("--resample", choices=("take", "mean"), default="take",
                   help="downsample by taking every k-th frame (default) or by averaging")
    p.add_argument("--min-duration", type=_rule("min_duration"), metavar="SECONDS",
                   help="drop pairs shorter than this (HighD: default 30 s)")


def _add_protocol_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--samples", type=_rule("samples"), default=200, help="rollouts per start (default 200)")
    p.add_argument("--horizon", type=_rule("horizon"), default=10.0, help="seconds simulated per start (default 10)")
    p.add_argument("--conditioning", choices=("exact", "paper"), default="exact",
                   help="how rollouts condition on their own simulated residuals: exact (no nugget on simulated "
                        "slots, the default) or paper (the nugget on every slot, Algorithm 1 as printed)")
    p.add_argument("--decompose", action="store_true",
                   help="also score every model with the residual unconditioned and off (the mean alone)")
    p.add_argument("--latent", action="store_true",
                   help="score the simulated latent states (default: draws of the record, the latent states plus "
                        "the fitted observation noise, which is what the recorded truth carries)")


def _load_source(args):
    from bayes_cf.data import load

    if args.native and args.dt is not None:
        raise BayesCFError("--dt and --native contradict each other: --native keeps the source's own step")
    return load(args.source, format=args.format, units=args.units, columns=args.columns,
                dt=None if args.native else (args.dt if args.dt is not None else 0.2), resample=args.resample,
                min_duration=args.min_duration)


def _cmd_data_info(args) -> int:
    table = _load_source(args)
    print(table.to_json())
    return 0


def _cmd_data_check(args) -> int:
    from pathlib import Path

    from bayes_cf.errors import DataError

    for flag, path in (("--per-pair", args.per_pair), ("--clean", args.clean)):
        if path and Path(path).exists():
            raise DataError(path, f"already exists: {flag} writes a new file (remove it or choose another name)")
    if args.clean and Path(args.clean).suffix.lower() not in (".parquet", ".pq"):
        raise DataError(args.clean, "--clean writes a parquet file: give it a name ending in .parquet")
    table = _load_source(args)
    from bayes_cf.data.quality import check_records

    tolerances = {"speed_tol": args.speed_tol, "position_tol": args.position_tol, "jerk_max": args.jerk_max}
    per_pair, summary = check_records(table, **tolerances)
    if args.per_pair:
        from bayes_cf.provenance import atomic_write_text

        atomic_write_text(args.per_pair, per_pair.to_csv(index=False))
        summary["per_pair"] = str(args.per_pair)
    if args.clean:
        from bayes_cf.data.smooth import smooth_table
        from bayes_cf.data.table import COLUMNS
        from bayes_cf.provenance import atomic_write_parquet

        cleaned, changes = smooth_table(table)
        frame = cleaned.frame[list(COLUMNS)].merge(cleaned.meta, left_on="pair_id", right_index=True, how="left")
        atomic_write_parquet(args.clean, frame)
        after = check_records(cleaned, **tolerances)[1]["checks"]
        summary["clean"] = {"file": str(args.clean), "method": cleaned.info["smoothed"]["method"], **changes,
                            "checks_after": {k: {"steps": v["steps"], "share_of_steps": v["share_of_steps"]}
                                             for k, v in after.items()}}
    print(json.dumps(summary))
    return 0


def _cmd_fit(args) -> int:
    from bayes_cf.specs import InferenceSpec, load_inference_spec, load_model_spec

    # the specs and the data first: a bad one is refused before torch and the fitters are imported
    model_spec = load_model_spec(args.model_spec)
    inference_spec = load_inference_spec(args.inference) if args.inference else InferenceSpec()
    table = _load_source(args)
    from bayes_cf.fitting import fit_bayes, fit_map, fit_oracle

    if inference_spec.method == "oracle":
        res = fit_oracle(inference_spec, table, out_dir=args.out, seed=args.seed, overwrite=args.overwrite)
        md = res.mean_diagnostics.get("validation", res.mean_diagnostics.get("train", {}))
        print(json.dumps({"model": res.model.spec.name, "method": "oracle", "out": str(args.out),
                          "explained_variance": md.get("explained_variance")}))
        return 0
    if inference_spec.method != "map":
        from bayes_cf.simulate import prior_predictive_check

        res = fit_bayes(model_spec, inference_spec, table, out_dir=args.out, seed=args.seed, quiet=args.quiet,
                        overwrite=args.overwrite, prior_check=prior_predictive_check)
        d = res.diagnostics
        print(json.dumps({"model": model_spec.name, "method": inference_spec.method, "out": str(args.out),
                          **{k: d[k] for k in ("divergences", "max_r_hat", "min_ess_bulk", "bfmi") if k in d},
                          "chain_errors": len(res.chain_errors)}))
        return 0
    result = fit_map(model_spec, inference_spec, table, out_dir=args.out, seed=args.seed,
                     max_epochs=args.max_epochs, quiet=args.quiet, overwrite=args.overwrite)
    last = result.history[-1] if result.history else {}
    md = result.mean_diagnostics.get("validation", result.mean_diagnostics.get("train", {}))
    print(json.dumps({"model": model_spec.name, "out": str(args.out), "epochs": len(result.history),
                      "best_epoch": result.best_epoch, "stopped": result.stopped,
                      "optimizer_steps": result.segments.get("optimizer_steps"),
                      "train_nll": last.get("train_nll"), "val_nll": last.get("val_nll"),
                      "mean_explained_variance": md.get("explained_variance"), "mean_degenerate": md.get("degenerate")}))
    return 0


def _cmd_evaluate(args) -> int:
    table = _load_source(args)  # bad data is refused before torch and the simulator are imported
    from bayes_cf.evaluation import evaluate_run, summary_table

    scores, ro, which = evaluate_run(args.run_dir, table, args.out, samples=args.samples, horizon=args.horizon,
                                     seed=args.seed, conditioning=args.conditioning, decompose=args.decompose,
                                     overwrite=args.overwrite, observed="latent" if args.latent else "record")
    print(summary_table(scores).to_string())
    from bayes_cf.runfolder import EvalFolder

    md = EvalFolder(args.out).read_summary().get("mean_diagnostics", {})
    if md.get("degenerate"):
        print(f"bayes-cf: warning: the fitted mean is degenerate on these pairs: {md['reason']}", file=sys.stderr)
    print(json.dumps({"out": str(args.out), "pairs": which, **ro.summary(),
                      "mean_explained_variance": md.get("explained_variance"), "mean_degenerate": md.get("degenerate")}))
    return 0


def _seeds(text: str) -> list[int]:
    try:
        seeds = [RULES["seed"](x.strip()) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"seeds {text!r}: {exc}") from None
    if not seeds:
        raise argparse.ArgumentTypeError("no seeds given")
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"seeds {text!r} repeat a seed")
    return seeds


def _cmd_ablate(args) -> int:
    from bayes_cf.experiment import Protocol, grid_cells, run_grid

    cells, skipped = grid_cells(args.models, args.inference, seeds=args.seeds, max_epochs=args.max_epochs,
                                train_fractions=args.train_fractions, folds=args.folds, group=args.group)
    table = _load_source(args)
    protocol = Protocol(samples=args.samples, horizon=args.horizon, platoon_vehicles=args.platoon_vehicles,
                        platoon_duration=args.platoon_duration, conditioning=args.conditioning,
                        decompose=args.decompose, observed="latent" if args.latent else "record",
                        sumo=args.sumo or "", sumo_duration=args.sumo_duration)
    result = run_grid(cells, table, args.out, protocol, scheduler=args.scheduler, workers=args.workers,
                      quiet=args.quiet, skipped=skipped, overwrite=args.overwrite, force=args.force)
    if len(result.scores):
        print(result.summary().to_string())
    print(json.dumps({"out": str(args.out), "cells": len(result.records), "failed": len(result.failed),
                      "skipped": len(skipped)}))
    return 0


def _cmd_report(args) -> int:
    from bayes_cf.reporting import build_report

    res = build_report(args.directory, out=args.out, title=args.title)
    print(json.dumps({"html": res["html"], "markdown": res["markdown"], "figures": len(res["figures"]),
                      "tables": len(res["tables"])}))
    return 0


def _cmd_compare(args) -> int:
    from pathlib import Path

    from bayes_cf.errors import DataError
    from bayes_cf.evaluation.intervals import paired_comparisons
    from bayes_cf.evaluation.protocol import METRICS
    from bayes_cf.experiment import files
    from bayes_cf.simulate.rollout import STATES

    folder = Path(args.directory)
    path = folder / "scores.parquet"
    if not path.is_file():
        raise DataError(folder, "no scores.parquet here: give a grid folder (bayes-cf ablate, bayes-cf demo) or an "
                                "evaluation folder (bayes-cf evaluate)")
    scores = files.read_table(path, "scores table", ("model", "mean", "residual", "method", "pair", "state",
                                                     "metric", "value"))
    for name, value, allowed in (("--metric", args.metric, METRICS), ("--state", args.state, STATES)):
        bad = [v for v in value if v not in allowed]
        if bad:
            raise DataError(path, f"{name} {bad[0]!r} is not one of {', '.join(allowed)}")
    comp = paired_comparisons(scores, metrics=args.metric, reference=args.reference)
    comp = comp[comp["state"].isin(args.state)]
    if args.json:
        print(comp.to_json(orient="records"))
        return 0
    if comp.empty:
        print("no two models were scored on the same test pairs")
        return 0
    shown = comp.assign(difference=[f"{d:+.3f} [{lo:+.3f}, {hi:+.3f}]" for d, lo, hi in
                                    zip(comp["difference"], comp["ci_low"], comp["ci_high"])],
                        a_wins=[f"{w:.0%}" for w in comp["a_wins"]], p_holm=[f"{p:.3g}" for p in comp["p_holm"]])
    cols = ["metric", "state", "a", "b", "mean_a", "mean_b", "difference", "p_holm", "a_wins", "n_pairs", "verdict"]
    print(shown[cols].round(3).to_string(index=False))
    print("difference: a - b over the common test pairs with its paired 95 % bootstrap interval (negative: a lower, "
          "better); p_holm: sign-flip test, Holm-adjusted within each state and metric; a_wins: share of pairs a "
          "scores lower.")
    return 0


def _cmd_demo(args) -> int:
    from bayes_cf.demo import run_demo

    summary = run_demo(out=args.out, quick=args.quick, seed=args.seed, quiet=args.quiet, workers=args.workers,
                       scheduler=args.scheduler, overwrite=args.overwrite, force=args.force)
    result = summary["result"]
    if len(result.scores):
        print(result.summary().to_string())
    print(json.dumps({"out": args.out, "report": summary["report"]["html"], "failed_cells": len(result.failed),
                      "wall_seconds": summary["wall_seconds"]["total"]}))
    return 1 if result.failed else 0


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (and exit status 2), pointing at ``--help``."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``bayes-cf`` parser: global flags, then one subparser per command."""
    parser = _Parser(
        prog="bayes-cf",
        description="Stochastic car-following models: a mean model of the driving context plus a "
                    "Gaussian-process residual. Fit, simulate, score and report.",
        epilog="Exit status: 0 done; 2 bad input or usage (one line on stderr naming the file, column or key); "
               "1 an internal error (its traceback with --debug). Run 'bayes-cf COMMAND --help' for a command.")
    parser.add_argument("--version", action="version", version=f"bayes-cf {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    parser.add_argument("--quiet", action="store_true", help="no progress output")
    # the same two flags after the subcommand, too (without overriding a value given before it)
    common = _Parser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    common.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add = sub.add_parser
    sub.add_parser = lambda *a, **k: _add(*a, parents=[common], **k)  # noqa: E731
    sub.required = True

    _data_parser(sub, common)
    _spec_parser(sub, common)
    _fit_parser(sub)
    _evaluate_parser(sub)
    _ablate_parser(sub)
    _report_parser(sub)
    _compare_parser(sub)
    _demo_parser(sub)
    _sumo_parser(sub)
    return parser


def _data_parser(sub, common) -> None:
    """``bayes-cf data info`` and ``bayes-cf data check``."""
    data = sub.add_parser("data", help="inspect car-following data", description="Inspect car-following data.")
    data_sub = data.add_subparsers(dest="data_command", metavar="ACTION")
    data_sub.required = True
    info = data_sub.add_parser("info", parents=[common], help="print a JSON summary of a data source",
                               description="Load SOURCE, validate it, and print a JSON summary: pairs, steps, "
                                           "duration, dt, sources and the pairs dropped by filters.")
    _add_source_options(info)
    info.set_defaults(func=_cmd_data_info)
    check = data_sub.add_parser("check", parents=[common], help="check a data source's records before fitting",
                                description="Load SOURCE and report, per pair and in all, the share of steps where "
                                            "the speed's Euler step from the recorded acceleration or the "
                                            "position's trapezoid step from the speeds misses the next record "
                                            "beyond a threshold, jerk outliers, frozen speeds, implausible "
                                            "accelerations and speeds or gaps out of range, as JSON (the worst "
                                            "pairs of each check by name). Changes nothing.")
    _add_source_options(check)
    check.add_argument("--speed-tol", type=_rule("tolerance"), default=0.1, metavar="M_PER_S",
                       help="speed step miss that counts (default 0.1 m/s)")
    check.add_argument("--position-tol", type=_rule("tolerance"), default=0.1, metavar="M",
                       help="position step miss that counts (default 0.1 m)")
    check.add_argument("--jerk-max", type=_rule("tolerance"), default=15.0, metavar="M_PER_S3",
                       help="jerk that counts as an outlier (default 15 m/s^3)")
    check.add_argument("--per-pair", metavar="FILE.csv",
                       help="also write the per-pair table to this new CSV file (an existing file is refused)")
    check.add_argument("--clean", metavar="FILE.parquet",
                       help="also write the records smoothed by a Rauch-Tung-Striebel smoother of a white-jerk model "
                            "(bayes_cf.data.smooth) to this new parquet file, a data source of its own, and report "
                            "what it changed and the checks after it")
    check.set_defaults(func=_cmd_data_check)


def _cmd_spec_list(args) -> int:
    from bayes_cf.specs.catalog import spec_catalogue

    rows = spec_catalogue()
    width = max(len(r["name"]) for r in rows)
    for kind in ("model", "inference"):
        print(f"{kind} specs:")
        for r in (r for r in rows if r["kind"] == kind):
            base = f" (base: {r['base']})" if r["base"] else ""
            print(f"  {r['name']:<{width}}  {r['about']}{base}")
    print("'bayes-cf spec show NAME' prints one composed, with every default, ready to save and edit")
    return 0


def _cmd_spec_show(args) -> int:
    from bayes_cf.specs.catalog import composed_toml

    sys.stdout.write(composed_toml(args.name, args.kind))
    return 0


def _spec_parser(sub, common) -> None:
    """``bayes-cf spec list`` and ``bayes-cf spec show``."""
    spec = sub.add_parser("spec", help="list the shipped specs, or print one composed",
                          description="The shipped model and inference specs.")
    spec_sub = spec.add_subparsers(dest="spec_command", metavar="ACTION")
    spec_sub.required = True
    ls = spec_sub.add_parser("list", parents=[common], help="list the shipped specs",
                             description="List the shipped model and inference specs with what each one is.")
    ls.set_defaults(func=_cmd_spec_list)
    show = spec_sub.add_parser("show", parents=[common], help="print a spec composed, with every default",
                               description="Print the spec NAME (a shipped name or a spec file) with its bases "
                                           "applied and every default written out, as TOML that parses back to "
                                           "the same spec: save it, edit it, and pass the file where a spec "
                                           "name goes.")
    show.add_argument("name", metavar="NAME", help="a shipped spec's name (e.g. idm-se, nuts) or a spec file")
    show.add_argument("--kind", choices=("model", "inference"),
                      help="the kind of spec (found from NAME when omitted)")
    show.set_defaults(func=_cmd_spec_show)


def _fit_parser(sub) -> None:
    """``bayes-cf fit``."""
    fit = sub.add_parser("fit", help="fit a model spec to data",
                         description="Fit MODEL_SPEC (a spec file, or a shipped spec's name such as idm-se) to SOURCE by the method of the "
                                     "inference spec (default: MAP with the paper's settings). Writes the fitted "
                                     "model (model.pt), fit.json, fit.log and a checkpoint per epoch to --out; a "
                                     "rerun with the same specs, seed and data resumes from the checkpoint.")
    fit.add_argument("model_spec", metavar="MODEL_SPEC", help="a model spec file, or a shipped spec's name, e.g. deepar-gibbs")
    fit.add_argument("--inference", metavar="SPEC", help="an inference spec file or a shipped name, e.g. map, nuts")
    _add_source_options(fit, positional=False)
    fit.add_argument("--out", required=True, metavar="DIR", help="run folder")
    fit.add_argument("--seed", type=_rule("seed"), default=0, help="seed (default 0)")
    fit.add_argument("--max-epochs", type=_rule("epochs"), metavar="N", help="override the spec's max_epochs")
    fit.add_argument("--overwrite", action="store_true",
                     help="replace a finished fit of other specs, seed or data in --out (its outputs are removed)")
    fit.set_defaults(func=_cmd_fit)


def _evaluate_parser(sub) -> None:
    """``bayes-cf evaluate``."""
    ev = sub.add_parser("evaluate", help="simulate and score a fitted model",
                        description="Roll the model fitted in RUN_DIR forward from starts every 5 s along the test "
                                    "pairs (RUN_DIR's split when SOURCE is the data it was fitted on, else every "
                                    "pair of SOURCE) and score RMSE, CRPS and energy score of a, v and s. Writes "
                                    "scores.csv, scores.parquet, summary.md and summary.json to --out.")
    ev.add_argument("run_dir", metavar="RUN_DIR", help="a folder written by bayes-cf fit")
    _add_source_options(ev, positional=False)
    ev.add_argument("--out", required=True, metavar="DIR", help="output folder")
    _add_protocol_options(ev)
    ev.add_argument("--seed", type=_rule("seed"), default=0, help="seed of the residual draws (default 0)")
    ev.add_argument("--overwrite", action="store_true",
                    help="replace an evaluation of another run or protocol in --out")
    ev.set_defaults(func=_cmd_evaluate)


def _ablate_parser(sub) -> None:
    """``bayes-cf ablate``."""
    ab = sub.add_parser("ablate", help="run an ablation grid (model specs x inference specs x seeds) on Dask",
                        description="Every model spec x inference spec x seed is one cell: fit, evaluate with the "
                                    "protocol (rollouts, RMSE/CRPS/energy score, a platoon), save. Cells run as "
                                    "tasks on a Dask LocalCluster (one worker per core), or on the scheduler at "
                                    "--scheduler, whose workers must see --out at the same path. A rerun skips "
                                    "finished cells (those that other code or settings computed are refused, or "
                                    "recomputed with --overwrite); a cell whose worker died is retried; a cell that fails "
                                    "records its error and the grid goes on. Writes cells/<cell>/, scores.csv, "
                                    "scores.parquet, summary.md (mean and spread across seeds), grid.json and "
                                    "grid.log to --out; `bayes-cf report DIR` turns them into a report.")
    ab.add_argument("--models", nargs="+", required=True, metavar="SPEC",
                    help="model spec files, shipped names, or folders of spec files")
    ab.add_argument("--inference", action="append", required=True, metavar="SPEC",
                    help="an inference spec file or shipped name (repeat for several), e.g. map; NUTS and SVI specs are "
                         "paired with the IDM models only")
    _add_source_options(ab, positional=False)
    ab.add_argument("--seeds", type=_seeds, default=[0], metavar="LIST", help="comma-separated seeds (default 0)")
    ab.add_argument("--out", required=True, metavar="DIR", help="the grid's folder")
    ab.add_argument("--scheduler", metavar="ADDRESS",
                    help="a running Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: a LocalCluster)")
    ab.add_argument("--workers", type=_rule("workers"), metavar="N",
                    help="LocalCluster worker processes (default: one per core; at most the cores unless --force)")
    ab.add_argument("--force", action="store_true", help="allow more --workers than this machine has cores")
    ab.add_argument("--overwrite", action="store_true",
                    help="recompute the finished cells that other code or settings computed (without it such cells "
                         "are refused)")
    ab.add_argument("--max-epochs", type=_rule("epochs"), metavar="N", help="cap every MAP fit at N epochs")
    ab.add_argument("--train-fractions", type=_rule("fraction"), nargs="+", metavar="F",
                    help="a learning curve: run every cell once per share of the training pairs' driving time, "
                         "e.g. 0.25 0.5 1 (validation and test pairs unchanged; the report plots CRPS against "
                         "hours of training data)")
    ab.add_argument("--folds", type=_rule("folds"), metavar="K",
                    help="cross-validate: every pair longer than the split's min_test_duration is a test pair once, "
                         "each of K folds fitting on the others (0: a single split, whatever the inference specs say; "
                         "default: each inference spec's [split] folds)")
    ab.add_argument("--group", choices=("pair", "follower"),
                    help="what one fold keeps together under --folds: a pair (default) or every pair of a follower")
    _add_protocol_options(ab)
    ab.add_argument("--platoon-vehicles", type=_rule("vehicles"), default=20, metavar="N",
                    help="followers in each cell's platoon (default 20)")
    ab.add_argument("--platoon-duration", type=_rule("duration"), default=300.0, metavar="SECONDS",
                    help="seconds of each cell's platoon (default 300)")
    ab.add_argument("--sumo", choices=("ring", "platoon", "merge"),
                    help="also drive this SUMO scenario with each cell's model, beside SUMO's own models (needs the "
                         "extra bayes_cf[sumo]; see bayes-cf sumo --help)")
    ab.add_argument("--sumo-duration", type=_rule("duration"), default=300.0, metavar="SECONDS",
                    help="seconds of each cell's SUMO scenario (default 300)")
    ab.set_defaults(func=_cmd_ablate)


def _report_parser(sub) -> None:
    """``bayes-cf report``."""
    rp = sub.add_parser("report", help="write the HTML report and its Markdown twin for a grid or a fit",
                        description="From a grid's folder (bayes-cf ablate, bayes-cf demo) or one fit's run folder "
                                    "(bayes-cf fit): the summary table in the paper's layout (best per row marked, "
                                    "spread across seeds), error distributions, the learned lengthscale against the "
                                    "context, example rollouts with l(t), sigma(t) and the kernel matrix, the "
                                    "platoon, ArviZ diagnostics of every Bayesian fit (summary, trace and rank plots, "
                                    "posterior predictive check, LOO comparison) and the provenance. Writes "
                                    "report.html (self-contained: figures embedded), report.md with report_files/, "
                                    "and report.json.")
    rp.add_argument("directory", metavar="DIR", help="a grid folder (grid.json) or a run folder (fit.json)")
    rp.add_argument("--out", metavar="DIR", help="where to write the report (default DIR)")
    rp.add_argument("--title", help="the report's title")
    rp.set_defaults(func=_cmd_report)


def _compare_parser(sub) -> None:
    """``bayes-cf compare``."""
    cp = sub.add_parser("compare", help="compare the models of a grid or an evaluation pair by pair",
                        description="Every two models scored on the same test pairs: the mean difference of each "
                                    "score over the pairs (the better model as a), its paired 95 %% bootstrap "
                                    "interval over test pairs, a sign-flip randomisation p-value Holm-adjusted "
                                    "within each state and metric, the share of pairs won, and 'not "
                                    "distinguishable' where the interval holds zero. The same table is the folder's "
                                    "comparisons.csv.")
    cp.add_argument("directory", metavar="DIR", help="a grid folder or an evaluation folder (its scores.parquet)")
    cp.add_argument("--reference", metavar="MODEL",
                    help="compare this model with each other one, instead of every two: its name in the comparisons "
                         "(e.g. 'idm-se (map)' where idm-se ran under several inference specs), or a name only one "
                         "model has")
    cp.add_argument("--metric", nargs="+", default=["CRPS"], metavar="METRIC", help="RMSE, CRPS, ES (default CRPS)")
    cp.add_argument("--state", nargs="+", default=["v", "s"], metavar="STATE", help="a, v, s (default v s)")
    cp.add_argument("--json", action="store_true", help="print the table as JSON records")
    cp.set_defaults(func=_cmd_compare)


def _cmd_sumo(args) -> int:
    from bayes_cf.sumo.study import sumo_study

    summary = sumo_study(args.run_dir, args.scenario, args.out, vehicles=args.vehicles, duration=args.duration,
                         share=args.share, seed=args.seed, engine=args.engine, gui=args.gui, overwrite=args.overwrite,
                         quiet=getattr(args, "quiet", False), baselines=not args.no_baselines)
    keys = ("scenario", "vehicles", "model_vehicles", "collisions", "contacts", "sumo_collision_events",
            "sumo_emergency_braking", "sumo_emergency_stops", "min_gap", "share_ttc_under_1_5s", "mean_speed",
            "oscillation_amplitude_kmh",
            "wave_speed_kmh", "last_vehicle_amplification", "throughput_veh_per_h")
    print(json.dumps({"out": str(args.out), **{k: summary[k] for k in keys if k in summary},
                      "baselines": summary.get("baselines", {})}, default=str))
    return 0


def _cmd_sumo_export(args) -> int:
    from bayes_cf.sumo.study import export_vtypes

    path = export_vtypes(args.run_dir, args.out, n=args.draws, seed=args.seed)
    print(json.dumps({"out": str(path), "vehicle_types": args.draws}))
    return 0


def _sumo_parser(sub) -> None:
    """``bayes-cf sumo`` and ``bayes-cf sumo-export`` (the optional extra ``bayes_cf[sumo]``)."""
    sp = sub.add_parser("sumo", help="drive vehicles in a SUMO scenario with a fitted model",
                        description="A fitted model drives the vehicles of a SUMO scenario built at run time "
                                    "(ring: a single-lane ring road, by default 22 vehicles on 230 m; platoon: "
                                    "the project's platoon behind a trapezoidal leader, by default 100 vehicles "
                                    "for 1,000 s; merge: a two-lane road with an on-ramp, a share of the vehicles "
                                    "driven by the model and the rest by SUMO's IDM). Writes SUMO's fcd.xml, "
                                    "trajectories.parquet, summary.json (collisions, emergency braking, minimum "
                                    "gap, time-to-collision share, wave speed, oscillation amplitude, "
                                    "amplification, throughput) with the baselines beside it, and figures. "
                                    "Needs the extra: pip install 'bayes_cf[sumo]'.")
    sp.add_argument("run_dir", metavar="RUN_DIR", help="a folder written by bayes-cf fit (or a grid cell's)")
    sp.add_argument("--scenario", required=True, choices=("ring", "platoon", "merge"))
    sp.add_argument("--vehicles", type=_rule("vehicles"), metavar="N",
                    help="vehicles (ring: default 22; platoon: followers, default 100; not for merge)")
    sp.add_argument("--duration", type=_rule("duration"), metavar="S",
                    help="seconds simulated (default 600; platoon 1000)")
    sp.add_argument("--share", type=_rule("share"), metavar="F",
                    help="merge only: the share of vehicles the model drives, 0 to 1 (default 0.5)")
    sp.add_argument("--seed", type=_rule("seed"), default=0, help="seed of the residual draws and the scenario")
    sp.add_argument("--engine", choices=("libsumo", "traci"), default="libsumo",
                    help="SUMO in this process (libsumo, default) or as a process on a socket (traci)")
    sp.add_argument("--gui", action="store_true", help="watch in sumo-gui (implies --engine traci)")
    sp.add_argument("--no-baselines", action="store_true",
                    help="leave out the baselines (SUMO's IDM, EIDM and Krauss on the ring; the project's platoon)")
    sp.add_argument("--out", required=True, metavar="DIR", help="output folder")
    sp.add_argument("--overwrite", action="store_true", help="replace a finished run of other settings in --out")
    sp.set_defaults(func=_cmd_sumo)
    ex = sub.add_parser("sumo-export", help="write a Bayesian IDM posterior as a SUMO vTypeDistribution",
                        description="Draws of a NUTS or SVI fit of the IDM mean (pooled: posterior draws; "
                                    "hierarchical: new drivers of the population) as a SUMO additional file with "
                                    "one vTypeDistribution of IDM vehicle types, for SUMO without bayes_cf.")
    ex.add_argument("run_dir", metavar="RUN_DIR", help="a folder written by bayes-cf fit with NUTS or SVI")
    ex.add_argument("--out", required=True, metavar="FILE", help="the additional file, e.g. vtypes.add.xml")
    ex.add_argument("--draws", type=_rule("vehicles"), default=100, metavar="N", help="vehicle types (default 100)")
    ex.add_argument("--seed", type=_rule("seed"), default=0, help="seed of the choice of draws")
    ex.set_defaults(func=_cmd_sumo_export)


def _demo_parser(sub) -> None:
    """``bayes-cf demo``."""
    demo = sub.add_parser("demo", help="run the demo study on the bundled data",
                          description="The demo study on the bundled fhwa-hv pairs: the twelve MAP fits, four "
                                      "closed-loop MAP fits, the pooled Bayesian IDM by NUTS with the SE and Gibbs "
                                      "residuals and by SVI with three guides on one split, six MAP models "
                                      "cross-validated in five folds, the evaluation protocol with intervals over "
                                      "test pairs and paired comparisons, a platoon per model, every model on "
                                      "SUMO's ring road (where the bayes_cf[sumo] extra is installed), and the "
                                      "report "
                                      "(report.html, report.md), as a grid of fifty-six cells on a Dask LocalCluster. Reruns resume. Exit status 1 when a cell failed (its "
                                      "error is in the report and in cells/<cell>/cell.log).")
    demo.add_argument("--seed", type=_rule("seed"), default=0,
                      help="seed of the split, the fits and the rollouts (default 0)")
    demo.add_argument("--quick", action="store_true", help="a small, fast version (for tests and CI)")
    demo.add_argument("--out", default="reports/demo", help="output folder (default reports/demo)")
    demo.add_argument("--workers", type=_rule("workers"), metavar="N",
                      help="LocalCluster worker processes (default: one per core)")
    demo.add_argument("--scheduler", metavar="ADDRESS", help="run the cells on this Dask scheduler instead")
    demo.add_argument("--force", action="store_true", help="allow more --workers than this machine has cores")
    demo.add_argument("--overwrite", action="store_true",
                      help="recompute the finished cells that other code or settings computed")
    demo.set_defaults(func=_cmd_demo)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BayesCFError as exc:
        print(f"bayes-cf: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("bayes-cf: interrupted (finished work is kept; rerun the same command to resume)", file=sys.stderr)
        return 130
    except OSError as exc:  # the file system said no: a full disk, no permission, a file where a folder goes
        if isinstance(exc, BrokenPipeError):
            import os

            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"bayes-cf: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # an internal error: say so, traceback only with --debug
        if args.debug:
            traceback.print_exc()
        else:
            print(f"bayes-cf: internal error: {type(exc).__name__}: {exc} (rerun with --debug for the "
                  "traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
