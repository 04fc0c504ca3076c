"""What a fitted mean model learned: its teacher-forced fit and its response to the gap and closing speed.

A fit whose loss fell can still have a mean that outputs a constant while the GP residual explains the
data (a smooth, nearly noise-free residual interpolates recorded accelerations better than any function
of the context). :func:`mean_diagnostics` measures, on recorded pairs:

- the **teacher-forced** mean ``f(x_t)`` (fed the recorded context, as in training) against the recorded
  acceleration: its RMSE, the **explained variance** ``1 - var(a - f) / var(a)``, the correlation and the
  ratio of the mean's standard deviation to the data's;
- its **response curves**: the mean acceleration over the data's range (1st to 99th percentile) of the
  gap at ``dv = 0``, and of the closing speed at the median gap, at the median speed, each context held
  for the mean's warm-up so that a recurrent or delay-embedded mean sees it as steady; the slopes of a
  least-squares line through each curve (``da/ds`` in 1/s^2, ``da/d(dv)`` in 1/s) summarise them (the IDM
  brakes harder when closer and when closing faster: ``da/ds > 0``, ``da/d(dv) < 0``);
- its **partial derivatives at the recorded contexts**, ``df/ds`` and ``df/d(dv)`` by central differences
  (the gap or the closing speed shifted by :data:`PARTIAL_STEPS` over the whole window the mean reads, so a
  recurrent or delay-embedded mean answers a sustained change): their medians over the steps are the
  mean's typical response where the data are, while the response curves above also cross combinations the
  data never reach (a small gap at the median speed, where the IDM brakes hardest);
- on a synthetic table (``info["truth"]``), **agreement with the true IDM** (:func:`truth_agreement`);
- a **degenerate** flag, raised when the explained variance is below :data:`MIN_EXPLAINED` or the mean's
  spread is below :data:`MIN_SPREAD` of the data's, with the reason in words and its kind
  (:func:`degenerate_kind`): nearly constant, or varying (its spread and closing-speed slope given) without
  tracking the recorded accelerations.
"""

from __future__ import annotations

import numpy as np
import torch

from bayes_cf.model.batch import to_batch

__all__ = ["MIN_EXPLAINED", "MIN_SPREAD", "degenerate_kind", "mean_diagnostics", "response_curves",
           "truth_agreement"]

#: A mean explaining less than this share of the acceleration variance is flagged as degenerate.
MIN_EXPLAINED = 0.05
#: ... and so is one whose output varies less than this share of the data's standard deviation.
MIN_SPREAD = 0.1
#: Steps of the central differences of the partial derivatives: the gap (m) and the closing speed (m/s).
PARTIAL_STEPS = (0.25, 0.1)


def _teacher_forced(model, table):
    """The teacher-forced mean, the recorded acceleration (flat arrays), the contexts ``(n, 3)`` and the mean's
    partial derivatives ``(n, 2)`` there, over ``table``'s spans."""
    from bayes_cf.data.segments import segment

    s = model.spec.segments
    segs = segment(table, length=s.length, warmup=max(s.warmup, model.mean.min_warmup),
                   min_span=min(s.min_span, s.length), lengths="pow2")
    pred, obs, ctx, partials = [], [], [], []
    with torch.no_grad():
        for sb in segs.batches:
            b = to_batch(sb, table.dt)
            pred.append(model.mean_outputs(b).a.double().reshape(-1).numpy())
            obs.append(b.a.reshape(-1).numpy())
            ctx.append(sb.context[:, sb.warmup:].reshape(-1, 3))
            partials.append(np.stack([_central_difference(lambda c: model.mean(c, b.warmup).a, b.context, k)
                                      .double().reshape(-1).numpy() for k in range(2)], -1))
    if not pred:
        return np.array([]), np.array([]), np.zeros((0, 3)), np.zeros((0, 2))
    return np.concatenate(pred), np.concatenate(obs), np.concatenate(ctx), np.concatenate(partials)


def _central_difference(f, x, k: int):
    """``(f(x + h e_k) - f(x - h e_k)) / 2h`` with ``h = PARTIAL_STEPS[k]``, for column ``k`` of the contexts ``x``
    (``(..., 3)``, torch or NumPy)."""
    h = PARTIAL_STEPS[k]
    e = np.zeros(3)
    e[k] = h
    if isinstance(x, torch.Tensor):
        e = torch.as_tensor(e, dtype=x.dtype)
    return (f(x + e) - f(x - e)) / (2.0 * h)


def _partial_summary(d: np.ndarray) -> dict:
    """Medians of the partial derivatives ``(n, 2)`` over the steps (``nan`` where there are none)."""
    med = np.nanmedian(d, axis=0) if len(d) else np.full(2, np.nan)
    return {"partial_gap": float(med[0]), "partial_closing_speed": float(med[1])}


def truth_agreement(f: np.ndarray, ctx: np.ndarray, resp: dict, truth: dict,
                    partials: np.ndarray | None = None) -> dict:
    """How close a mean is to a synthetic truth's IDM: the teacher-forced mean ``f`` at contexts ``ctx``
    against the true IDM acceleration there (RMSE, and the share of the true mean's variance explained),
    the response curves ``resp`` against the true IDM's at the same points (RMS and median absolute
    differences, m/s^2: the RMS is dominated by the smallest gaps, where the IDM brakes hardest and data are
    fewest; the median by the typical context), and the mean's partial derivatives at ``ctx`` (``partials``,
    ``(n, 2)``) against the true IDM's by the same central differences: the true medians and the median
    absolute difference, in 1/s^2 for the gap and 1/s for the closing speed."""
    from bayes_cf.dynamics.idm import idm_acceleration

    prm = truth["idm"]
    true = idm_acceleration(ctx[:, 0], ctx[:, 1], ctx[:, 2], **prm)
    var_t = float(true.var())
    out = {"rmse_to_true_mean": float(np.sqrt(np.mean((f - true) ** 2))),
           "explained_true_mean": 1.0 - float((f - true).var()) / var_t if var_t > 0 else float("nan")}
    if partials is not None and len(partials):
        for k, name in enumerate(("gap", "closing_speed")):
            with np.errstate(divide="ignore", invalid="ignore"):  # a gap within one step of zero has no derivative
                d_true = _central_difference(lambda c: idm_acceleration(c[:, 0], c[:, 1], c[:, 2], **prm), ctx, k)
            ok = np.isfinite(d_true) & np.isfinite(partials[:, k])
            out[f"{name}_partial_true"] = float(np.median(d_true[ok])) if ok.any() else float("nan")
            out[f"{name}_partial_median_abs"] = (float(np.median(np.abs(partials[ok, k] - d_true[ok])))
                                                 if ok.any() else float("nan"))
    at = resp["at"]
    for name in ("gap", "closing_speed"):
        x = np.asarray(resp[name]["x"])
        s, dv = (x, np.zeros_like(x)) if name == "gap" else (np.full_like(x, at["s"]), x)
        a_true = idm_acceleration(s, dv, np.full_like(x, at["v"]), **prm)
        diff = np.asarray(resp[name]["a"]) - a_true
        out[f"{name}_response_rmse"] = float(np.sqrt(np.mean(diff ** 2)))
        out[f"{name}_response_median_abs"] = float(np.median(np.abs(diff)))
        out[f"{name}_true_a"] = a_true.tolist()
    return out


def response_curves(model, table, points: int = 25) -> dict:
    """Mean acceleration against the gap (``dv = 0``) and against the closing speed (median gap), both at the
    median speed, over the 1st-99th percentile of ``table``'s contexts; a dict of lists."""
    x = table.frame[["s", "dv", "v"]].to_numpy(float)
    q = np.quantile(x, [0.01, 0.5, 0.99], axis=0)
    s_med, v_med = float(q[1, 0]), float(q[1, 2])
    gaps = np.linspace(max(q[0, 0], 0.5), q[2, 0], points)
    dvs = np.linspace(q[0, 1], q[2, 1], points)
    warm = max(model.spec.segments.warmup, model.mean.min_warmup, 1)
    ctx_s = np.stack([gaps, np.zeros(points), np.full(points, v_med)], -1)
    ctx_dv = np.stack([np.full(points, s_med), dvs, np.full(points, v_med)], -1)
    out = {}
    with torch.no_grad():
        for name, ctx, grid in (("gap", ctx_s, gaps), ("closing_speed", ctx_dv, dvs)):
            c = torch.as_tensor(ctx, dtype=torch.float32)[:, None].expand(-1, warm + 1, 3).contiguous()
            a = model.mean.forward(c, warm).a[:, -1].double().numpy()
            out[name] = {"x": grid.tolist(), "a": a.tolist(), "slope": float(np.polyfit(grid, a, 1)[0])}
    out["at"] = {"s": s_med, "v": v_med}
    return out


def mean_diagnostics(model, table) -> dict:
    """Teacher-forced fit, response curves and a degenerate flag of ``model``'s mean on ``table``'s pairs."""
    model.eval()
    f, a, ctx, partials = _teacher_forced(model, table)
    if f.size < 2:
        return {"steps": int(f.size), "degenerate": None, "reason": "too few steps to judge the mean"}
    var_a = float(a.var())
    explained = 1.0 - float((a - f).var()) / var_a if var_a > 0 else float("nan")
    spread = float(f.std() / a.std()) if a.std() > 0 else float("nan")
    corr = float(np.corrcoef(f, a)[0, 1]) if f.std() > 0 else 0.0
    reasons = []
    if explained < MIN_EXPLAINED:
        reasons.append(f"explains {explained:.1%} of the acceleration variance (< {MIN_EXPLAINED:.0%})")
    resp = response_curves(model, table)
    if spread < MIN_SPREAD:
        reasons.append(f"its output varies {spread:.1%} as much as the data (< {MIN_SPREAD:.0%}): nearly constant")
    elif reasons:  # it varies, but not with the recorded accelerations: say how, so it is not read as constant
        reasons.append(f"it is not constant (output spread {spread:.2f} of the data's, closing-speed slope "
                       f"{resp['closing_speed']['slope']:+.2f} 1/s) but teacher-forced tracks the record only with "
                       f"correlation {corr:.2f} (rescaled it would explain at most {max(corr, 0.0) ** 2:.1%})")
    truth = (table.info or {}).get("truth")
    extra = {"truth": truth_agreement(f, ctx, resp, truth, partials)} if truth and truth.get("idm") else {}
    return {**extra, "steps": int(f.size), "rmse": float(np.sqrt(np.mean((a - f) ** 2))), "data_sd": float(a.std()),
            "mean_sd": float(f.std()), "explained_variance": explained, "spread_ratio": spread,
            "correlation": corr, "slope_gap": resp["gap"]["slope"],
            "slope_closing_speed": resp["closing_speed"]["slope"], **_partial_summary(partials), "response": resp,
            "degenerate": bool(reasons), "degenerate_kind": degenerate_kind(bool(reasons), spread),
            "reason": "; ".join(reasons)}


def degenerate_kind(degenerate: bool | None, spread: float | None) -> str | None:
    """``"constant"`` (its output varies less than :data:`MIN_SPREAD` of the data's), ``"uninformative"`` (it
    varies, but explains less than :data:`MIN_EXPLAINED` teacher-forced) or ``None`` (not degenerate)."""
    if not degenerate:
        return None
    return "constant" if spread is None or spread < MIN_SPREAD else "uninformative"  # as mean_diagnostics judges
