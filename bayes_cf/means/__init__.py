"""Mean models of the follower's acceleration (one per file): DeepAR, MLP with delay embedding, IDM, and the
IDM with a bounded MLP correction (``hybrid``).

Each maps a context ``(n, warmup + L, 3)`` of raw ``(s, dv, v)`` to :class:`MeanOutput` over the last
``L`` steps, and has a ``step`` method for simulation. :func:`make_mean` builds one from a model spec.
``min_warmup`` is the least warm-up its ``forward`` accepts (``delay - 1`` for a delay embedding, else 0),
and :func:`priming_steps` the context a simulation reads before the mean's first ``step``.
"""

from bayes_cf.kernels import residual_class
from bayes_cf.means.base import L_MIN, SIGMA_MIN, ContextScaler, MeanOutput, AccelScaleHeads
from bayes_cf.means.deepar_mean import DeepARMean
from bayes_cf.means.hybrid_mean import HybridMean
from bayes_cf.means.idm_mean import IDM_PARAMS, IDMMean
from bayes_cf.means.mlp_mean import MLPMean

__all__ = ["ContextScaler", "DeepARMean", "HybridMean", "IDMMean", "IDM_PARAMS", "L_MIN", "MLPMean", "MeanOutput",
           "AccelScaleHeads", "SIGMA_MIN", "make_mean", "priming_steps"]


def priming_steps(mean, warmup: int = 0) -> int:
    """Steps of context a simulation reads before ``mean``'s first ``step``: at least ``warmup`` (a spec's
    ``[segments] warmup``), and one step more than the mean's ``min_warmup`` so that ``prime`` has an output
    (a delay embedding's full window of ``delay`` steps)."""
    return max(int(warmup), mean.min_warmup + 1)


def make_mean(spec):
    """The mean module a :class:`~bayes_cf.specs.ModelSpec` describes."""
    o = dict(spec.mean_options)
    init = {"init_lengthscale": spec.residual_init.lengthscale, "init_sigma": spec.residual_init.sigma}
    if spec.mean == "deepar":
        return DeepARMean(**o, **init)
    if spec.mean == "mlp":
        return MLPMean(**o, **init)
    if spec.mean == "hybrid":
        return HybridMean(**o, context_net=residual_class(spec.residual).context_scales, **init)
    return IDMMean(**o, context_net=residual_class(spec.residual).context_scales, **init)
