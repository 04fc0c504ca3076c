"""Checks of the training records against what a fit's likelihood needs of them.

The multi-state likelihood explains the recorded speeds and positions through their observation noise.
Records that satisfy the kinematic update exactly (positions integrated from speeds, as a simulation writes
them) leave that noise without a lower bound: the likelihood grows without limit as the noise terms go to
zero, and a sampler's chains can agree on a wrong posterior (docs/results/nuts.md). So NUTS and SVI refuse
such records unless a noise term that carries the relation is held fixed; MAP, whose early stopping keeps
the noise finite, warns.
"""

from __future__ import annotations

from bayes_cf.errors import DataError
from bayes_cf.likelihoods import exact_kinematics

__all__ = ["describe", "kinematics_check", "require_noisy_records"]


def kinematics_check(model_spec, table) -> dict | None:
    """``None`` unless the spec's likelihood is multi-state and ``table``'s records satisfy an exact
    kinematic relation (:func:`~bayes_cf.likelihoods.exact_kinematics`); then that finding, with ``held``:
    the noise terms carrying it that the spec fixes (any one of them bounds the likelihood)."""
    if model_spec.likelihood != "multistate":
        return None
    found = exact_kinematics(((g["a"].to_numpy(), g["v"].to_numpy(), g["p"].to_numpy())
                              for _, g in table.groups()), table.dt)
    if found is None:
        return None
    fixed = model_spec.fixed()
    found["held"] = [t for t in found["terms"] if fixed.get(t, 0.0) > 0.0]
    return found


def describe(found: dict) -> str:
    """The finding in one line, with what to do."""
    terms = " and ".join(found["terms"])
    return (f"{found['relation']} (root mean square deviation {found['rms']:.1e}): under the multi-state "
            f"likelihood {terms} have no lower bound there and run to zero; fix one of them in the model "
            f"spec's [priors] (for example {found['terms'][-1]} = 0.01), use likelihood = \"accel\", or use records "
            f"with measurement noise (a synthetic source takes ?sigma_v=0.01&sigma_p=0.01)")


def require_noisy_records(model_spec, table) -> dict | None:
    """:func:`kinematics_check`, raising :class:`~bayes_cf.errors.DataError` when nothing bounds the
    likelihood (the Bayesian methods: their posterior would sit on the singularity)."""
    found = kinematics_check(model_spec, table)
    if found is not None and not found["held"]:
        raise DataError(table.name, describe(found))
    return found
