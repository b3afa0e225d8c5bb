"""The Bertsimas–Sim protection function in closed form.

For one constraint with uncertain coefficients ``a_j ∈ [â_j − Δ_j, â_j + Δ_j]`` and a
budget of uncertainty ``Γ ∈ [0, J]``, the worst-case increase of ``Σ_j a_j x_j`` over
``Σ_j â_j x_j`` when at most ``⌊Γ⌋`` coefficients move to a bound and one more moves by
the fraction ``Γ − ⌊Γ⌋`` is (Bertsimas & Sim 2004, "The price of robustness")::

    β(x, Γ) = max_{S, t: |S| = ⌊Γ⌋, t ∉ S} Σ_{j∈S} Δ_j |x_j| + (Γ − ⌊Γ⌋) Δ_t |x_t|

i.e. the ``⌊Γ⌋`` largest deviations ``d_j = Δ_j |x_j|`` plus the fraction of the next one.
The robust QP in :mod:`voltsense.control.robust` writes the LP dual of this maximisation
(variables ``z``, ``g``, ``y``); this function is the independent check of it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["protection"]


def protection(deviation: ArrayLike, budget: ArrayLike) -> NDArray[np.float64]:
    """Bertsimas–Sim protection ``β`` of one or many constraints.

    Parameters
    ----------
    deviation : array_like, shape (..., J)
        Per-coefficient deviations ``d_j = Δ_j |x_j|`` (their absolute value is used) [any
        unit, e.g. pu].
    budget : array_like, shape (...) or scalar
        Budget ``Γ`` per constraint; clipped to ``[0, J]``.

    Returns
    -------
    ndarray, shape (...)
        ``β``: the sum of the ``⌊Γ⌋`` largest deviations plus ``(Γ − ⌊Γ⌋)`` times the next
        largest [unit of ``deviation``].
    """
    d = np.abs(np.asarray(deviation, dtype=np.float64))
    n_terms = d.shape[-1]
    ordered = -np.sort(-d, axis=-1)  # descending
    padded = np.concatenate([ordered, np.zeros((*d.shape[:-1], 1))], axis=-1)
    cumulative = np.concatenate([np.zeros((*d.shape[:-1], 1)), np.cumsum(ordered, axis=-1)], -1)
    gamma = np.clip(
        np.broadcast_to(np.asarray(budget, dtype=np.float64), d.shape[:-1]), 0.0, n_terms
    )
    whole = np.floor(gamma).astype(np.intp)
    fraction = gamma - whole
    full = np.take_along_axis(cumulative, whole[..., None], axis=-1)[..., 0]
    nxt = np.take_along_axis(padded, whole[..., None], axis=-1)[..., 0]
    return np.asarray(full + fraction * nxt, dtype=np.float64)
