"""Why DeepAR + Gibbs learned a constant mean under the paper's one-step likelihood, measured.

Each variant of DeepAR + Gibbs, and the MLP + Gibbs control, is fitted by MAP with the shipped ``map`` spec
(the demo's split on a bundled set, two test pairs on the smooth truth) and prints one JSON line:

* the fit: best validation NLL (nats per step) and its epoch, the mean's teacher-forced explained variance
  and output spread on the validation pairs, and on synthetic truth the share of the true mean's variance it
  explains;
* per optimiser step (medians over the fit): the gradient norms of the body (the LSTM, or the MLP's hidden
  layers), of the mean head and of the lengthscale and scale heads, and of the kernel and noise parameters,
  before clipping, with the factor ``clip_norm = 1`` scaled the whole step by and the share of steps clipped;
* per epoch (the first, the best and the last): on eight validation segments, the spread of the body's
  features over the steps against their size (``feature_sd_over_rms``), the LSTM's gate saturation (share of
  input, forget and output gates beyond 0.05 / 0.95, of the cell input beyond +-0.95), the signal-to-noise
  ratio at the mean head's hidden units that a dropout of 0.1 on the features would give (the variance of
  their pre-activations over the steps against the variance the dropout adds), the mean's output spread over
  the steps against the record's, and the variance the mean's own dropout puts into each step's mean
  acceleration (median over steps of the variance over 16 draws) against the nugget's ``sigma_0^2``.

Variants (``--variants``: names joining parts with ``+``; ``--residuals`` fits the other kernels too):
``shipped`` (``dropout_at = "layers"``: a one-layer LSTM without dropout), ``output`` (dropout 0.1 on the
LSTM's output before the heads, the former placement), and one change each: ``lr1e-2`` (the networks'
learning rate), ``wd0`` (no weight decay), ``noclip`` (no gradient clipping), ``headinit`` (the mean head's
output weights at full scale instead of a tenth), ``lstminit`` (Xavier input and orthogonal recurrent
weights, forget-gate bias 1), ``raw`` (the context unstandardised), ``layernorm`` (the LSTM's output
layer-normalised before the heads); ``mlp`` (the shipped MLP + Gibbs), ``mlp+dropout`` (a dropout of 0.1
after each hidden layer) and ``mlp+delay1`` (the MLP on the current context alone).

    cd benchmarks && ../.venv/bin/python deepar_learning.py --data smooth
    cd benchmarks && ../.venv/bin/python deepar_learning.py --data fhwa-hv --seeds 0 1 2 --variants shipped output mlp

Every variant is fitted as the shipped specs are (the multi-state likelihood, 16 spans per optimiser step),
on the smooth truth with speed and position noise of 0.01 (which that likelihood needs) for ``--epochs``
(30); ``--paper`` fits the paper's acceleration-only likelihood with one span per step instead, on the
smooth truth without that noise for 6 epochs (the figures of the diagnosis in
``docs/results/deepar-learning.md``). On a bundled set the spec's early stopping decides.
"""

from __future__ import annotations

import argparse
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

from bayes_cf.specs import RESIDUALS
from common import emit

VARIANTS = ("shipped", "output", "output+lr1e-2", "output+wd0", "output+noclip", "output+headinit",
            "output+lstminit", "output+raw", "mlp", "mlp+dropout")
#: What a variant's name may join with "+" (the shipped DeepAR + Gibbs when it names none)
PARTS = ("shipped", "output", "lr1e-2", "wd0", "noclip", "headinit", "lstminit", "raw", "layernorm", "mlp",
         "dropout", "delay1")
PROBE_SEGMENTS = 8
DRAWS = 16
DROPOUT = 0.1


def _table(data: str, paper: bool):
    from bayes_cf.data import load
    from bayes_cf.demo import SPLIT

    if data == "smooth":
        from bayes_cf.dynamics.synthetic import Residual, simulate_truth

        noise = 0.0 if paper else 0.01
        table = simulate_truth(n_pairs=16, duration=300.0, residual=Residual("se", lengthscale=1.5, sigma=0.3),
                               nugget=0.02, stop_and_go=0.5, seed=11, speed_noise=noise, position_noise=noise)
        return table, {"n_test": 2, "min_test_duration": 50.0, "val_fraction": 0.3}
    return load(data), SPLIT


def _variant(text: str) -> str:
    unknown = set(text.split("+")) - set(PARTS)
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown part {', '.join(sorted(unknown))} (known: {', '.join(PARTS)})")
    return text


def _specs(variant: str, residual: str, split: dict, epochs, paper: bool):
    from bayes_cf.specs import load_inference_spec, load_model_spec

    parts = set(variant.split("+"))
    spec = load_model_spec(f"{'mlp' if 'mlp' in parts else 'deepar'}-{residual}")
    opts = dict(spec.mean_options)
    if "output" in parts:
        opts["dropout_at"] = "output"
    if "dropout" in parts:
        opts["dropout"] = DROPOUT
    if "delay1" in parts:  # the MLP on the current context alone: no window to difference the speeds in
        opts["delay"] = 1
    spec = replace(spec, mean_options=opts)
    if paper:
        spec = replace(spec, likelihood="accel", segments=replace(spec.segments, per_step=1))
    inf = load_inference_spec("map")
    ms = {}
    if "lr1e-2" in parts:
        ms["lr"] = 1e-2
    if "wd0" in parts:
        ms["weight_decay"] = 0.0
    if "noclip" in parts:
        ms["clip_norm"] = 1e12
    if epochs is not None:
        ms.update(max_epochs=epochs, min_steps=0)
    return spec, replace(inf, map=replace(inf.map, **ms), split=replace(inf.split, **split)), parts


def _head_norms(heads) -> dict:
    """Gradient norms of the mean head and of the two scale heads (the heads share one layer, split by block)."""
    hh = heads.head_hidden
    out = {}
    for k, name in enumerate(("head_mean", "head_scales")):
        rows = slice(0, hh) if k == 0 else slice(hh, 3 * hh)
        outs = slice(0, 1) if k == 0 else slice(1, 3)
        sq = (heads.hidden.weight.grad[rows].pow(2).sum() + heads.hidden.bias.grad[rows].pow(2).sum()
              + heads.out.grad[outs].pow(2).sum() + heads.bias.grad[outs].pow(2).sum())
        out[name] = float(sq.sqrt())
    return out


def _group_norm(params) -> float:
    sq = [float(p.grad.pow(2).sum()) for p in params if p.grad is not None]
    return math.sqrt(sum(sq))


def _features(mean, context):
    """The body's features at every step of ``context`` (the heads' input) and, for an LSTM, its gates."""
    import torch

    x = mean.scaler(context)
    if not hasattr(mean, "lstm"):
        return mean.body(mean.embed(context, mean.delay - 1)), None
    lstm, hid = mean.lstm, mean.lstm.hidden_size
    w_ih, w_hh = lstm.weight_ih_l0, lstm.weight_hh_l0
    bias = lstm.bias_ih_l0 + lstm.bias_hh_l0
    h = x.new_zeros(x.shape[0], hid)
    c = torch.zeros_like(h)
    hs, sat = [], []
    for t in range(x.shape[1]):
        gates = x[:, t] @ w_ih.T + h @ w_hh.T + bias
        i, f, g, o = gates.split(hid, -1)
        i, f, o, g = i.sigmoid(), f.sigmoid(), o.sigmoid(), g.tanh()
        c = f * c + i * g
        h = o * c.tanh()
        hs.append(h)
        sig = torch.cat([i, f, o], -1)
        sat.append(torch.stack([((sig < 0.05) | (sig > 0.95)).float().mean(), (g.abs() > 0.95).float().mean()]))
    feats = torch.stack(hs, 1)
    if lstm.num_layers > 1:  # the further layers as nn.LSTM runs them (their gates are not counted)
        feats, _ = lstm(x)
    return feats, torch.stack(sat).mean(0)


def _epoch_stats(model, probe) -> dict:
    import torch

    mean = model.mean
    model.eval()
    with torch.no_grad():
        feats, sat = _features(mean, probe.context)
        feats = feats[:, -probe.a.shape[1]:].reshape(-1, feats.shape[-1])
        sd, rms = feats.std(0), feats.pow(2).mean(0).sqrt().clamp_min(1e-12)
        w = mean.heads.hidden.weight[:mean.heads.head_hidden]
        signal = ((feats - feats.mean(0)) @ w.T).var(0)
        noise = DROPOUT / (1 - DROPOUT) * (feats.pow(2) @ w.pow(2).T).mean(0)
        a = mean(probe.context, probe.warmup).a
        rng = torch.get_rng_state()  # the draws leave the fit's random stream as it was
        mean.train()  # the mean's own dropout, where it has one: its per-step variance in the mean acceleration
        draws = torch.stack([mean(probe.context, probe.warmup).a for _ in range(DRAWS)])
        model.eval()
        torch.set_rng_state(rng)
        dropout_var = float(draws.var(0).median())
    out = {"dropout_var_over_nugget_var": dropout_var / float(model.sigma_0.detach()) ** 2,
           "feature_sd_over_rms": float((sd / rms).median()), "feature_rms": float(rms.median()),
           "dropout_snr_at_mean_head": float((signal / noise.clamp_min(1e-30)).median()),
           "mean_spread": float(a.std() / probe.a.std())}
    if sat is not None:
        out.update(gate_saturation=float(sat[0]), cell_input_saturation=float(sat[1]))
    return out


def run_one(job) -> dict:
    data, variant, residual, seed, epochs, paper = job
    import torch

    torch.set_num_threads(1)
    import bayes_cf.fitting.map as fm

    table, split = _table(data, paper)
    spec, inf, parts = _specs(variant, residual, split, epochs, paper)
    steps, epochs_seen, probe = [], [], {}
    real_clip = torch.nn.utils.clip_grad_norm_
    build = fm._model_and_optimiser
    held = {}

    def model_and_optimiser(model_spec, ms, train, dt):
        model, _ = build(model_spec, ms, train, dt)
        mean = model.mean
        with torch.no_grad():
            if "headinit" in parts:
                mean.heads.out[0].normal_(0.0, 1.0 / math.sqrt(mean.heads.head_hidden))
            if "lstminit" in parts:
                hid = mean.lstm.hidden_size
                torch.nn.init.xavier_uniform_(mean.lstm.weight_ih_l0)
                torch.nn.init.orthogonal_(mean.lstm.weight_hh_l0)
                mean.lstm.bias_ih_l0[hid:2 * hid].fill_(1.0)
                mean.lstm.bias_hh_l0[hid:2 * hid].zero_()
            if "layernorm" in parts:  # the LSTM's output layer-normalised before the heads (and any dropout)
                mean.drop = torch.nn.Sequential(torch.nn.LayerNorm(mean.lstm.hidden_size), mean.drop)
            if "raw" in parts:
                mean.scaler.loc.zero_()
                mean.scaler.scale.fill_(1.0)
        held["model"] = model
        return model, fm.optimiser_for(model, ms)  # afresh: a layer norm adds parameters

    def clip(params, max_norm, *args, **kwargs):
        model = held["model"]
        body = model.mean.lstm if hasattr(model.mean, "lstm") else model.mean.body
        total = real_clip(params, max_norm, *args, **kwargs)
        # the norms before clipping, from the clipped gradients and the factor they were scaled by
        factor = min(1.0, max_norm / (float(total) + 1e-6))
        rec = {"total": float(total), "factor": factor, "body": _group_norm(body.parameters()) / factor,
               "physical": _group_norm(model.physical_parameters()) / factor}
        rec.update({k: v / factor for k, v in _head_norms(model.mean.heads).items()})
        steps.append(rec)
        return total

    def callback(epoch, record):
        model = held["model"]
        if "batch" not in probe:
            groups = fm._training_batches(spec, fm.split_for(inf, table, seed), table.dt)[2]
            probe["batch"] = groups[0][:PROBE_SEGMENTS]
        epochs_seen.append({"epoch": epoch, "val_nll": record["val_nll"], **_epoch_stats(model, probe["batch"])})

    fm._model_and_optimiser = model_and_optimiser
    torch.nn.utils.clip_grad_norm_ = clip
    try:
        result = fm.fit_map(spec, inf, table, seed=seed, quiet=True, callback=callback)
    finally:
        fm._model_and_optimiser = build
        torch.nn.utils.clip_grad_norm_ = real_clip
    diag = result.mean_diagnostics.get("validation", result.mean_diagnostics["train"])
    med = {f"grad_{k}_median": float(np.median([s[k] for s in steps]))
           for k in ("body", "head_mean", "head_scales", "physical", "total")}
    return {"data": data, "variant": variant, "residual": residual, "seed": seed, "likelihood": spec.likelihood,
            "spans_per_step": result.segments["batch_size"], "epochs": len(result.history),
            "best_epoch": result.best_epoch, "best_val_nll": min(h["val_nll"] for h in result.history),
            "explained_variance": diag["explained_variance"], "spread_ratio": diag["spread_ratio"],
            "degenerate_kind": diag.get("degenerate_kind"),
            "explained_true_mean": (diag.get("truth") or {}).get("explained_true_mean"),
            **med, "clip_factor_median": float(np.median([s["factor"] for s in steps])),
            "clipped_share": float(np.mean([s["factor"] < 1 for s in steps])),
            "first_epoch": epochs_seen[0], "last_epoch": epochs_seen[-1],
            "best_epoch_stats": epochs_seen[result.best_epoch - 1]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="smooth", help="smooth (the IDM + SE truth) or a bundled set (fhwa-hv)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), type=_variant,
                    help=f"names joining parts with + ({', '.join(PARTS)}); default: {' '.join(VARIANTS)}")
    ap.add_argument("--residuals", nargs="+", default=["gibbs"], choices=RESIDUALS)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--epochs", type=int, default=None,
                    help="epochs per fit (default on the smooth truth: 30, with --paper 6; the spec's early "
                         "stopping otherwise)")
    ap.add_argument("--paper", action="store_true",
                    help="the paper's acceleration-only likelihood and one span per optimiser step for every variant")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    epochs = a.epochs if a.epochs is not None else ((6 if a.paper else 30) if a.data == "smooth" else None)
    jobs = [(a.data, v, r, s, epochs, a.paper) for s in a.seeds for r in a.residuals for v in a.variants]
    with ProcessPoolExecutor(a.workers) as pool:
        for rec in pool.map(run_one, jobs):
            emit(**rec)


if __name__ == "__main__":
    main()
