"""The uncertainty set of the coefficients: intervals, optionally cut by the physical sign.

The estimator gives each coefficient an estimate ``K̂`` and a half-width ``ΔK``: the plain
interval ``[K̂ − ΔK, K̂ + ΔK]``. In a distribution feeder with positive line resistance and
reactance, an injection raises every voltage: ``Kp ≥ 0`` and ``Kq ≥ 0`` (generator sign;
checked on the built-in networks' true coefficients at random operating points). The
*sign prior* intersects each interval with ``K ≥ 0``::

    lo = max(K̂ − ΔK, 0),   hi = K̂ + ΔK,   nominal = clip(K̂, lo, hi)

and describes it around the nominal by two half-widths, ``up = hi − nominal`` (how far the
coefficient may be above it) and ``down = nominal − lo`` (below it). For ``K̂ ≥ 0`` the
nominal is the estimate itself and ``down = min(ΔK, K̂)``; for ``K̂ < 0 ≤ K̂ + ΔK`` the
nominal is 0 (the nearest point the prior allows).

Why (issue 9): when an interval contains 0, the plain box lets a curtailment *raise* the
voltage in the worst case (``K̂ − ΔK < 0``), so the robust QP prefers doing nothing; with
the prior the worst case of a curtailment is "no effect", never the wrong direction.

Where the data contradict the prior (``K̂ + ΔK < 0``: the whole interval is negative) the
estimate is wrong (errors in variables: a bus whose output hardly moves), not the grid: the
interval becomes ``[0, |K̂| + ΔK]`` with nominal 0, so the coefficient is no lever (no gain,
nominal or worst case) and moving it can only cost; it is counted as a *sign conflict*.
Until this release the plain negative interval was kept, and both controllers read an
injection of reactive power as lowering the voltage (docs/control.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Intervals", "deviations", "intervals"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Intervals:
    """Coefficient intervals as a nominal value and two half-widths (all the same shape).

    Attributes
    ----------
    nominal : ndarray
        The coefficient the controller predicts with [pu/kW or pu/kvar].
    up, down : ndarray
        ``≥ 0``: the interval is ``[nominal − down, nominal + up]`` [same unit].
    conflicts : ndarray of bool
        True where the sign prior was asked for but contradicted (``K̂ + ΔK < 0``), so the
        interval is ``[0, |K̂| + ΔK]`` with nominal 0.
    """

    nominal: FloatArray
    up: FloatArray
    down: FloatArray
    conflicts: NDArray[np.bool_]


def intervals(coef: ArrayLike, half_width: ArrayLike, *, sign_prior: bool) -> Intervals:
    """The uncertainty intervals of estimated coefficients.

    Parameters
    ----------
    coef, half_width : array_like, same shape
        Estimates ``K̂`` and half-widths ``ΔK ≥ 0`` [pu/kW or pu/kvar].
    sign_prior : bool
        Intersect each interval with ``K ≥ 0`` (where the data allow, see the module
        docstring); False gives the plain symmetric intervals.
    """
    k = np.asarray(coef, dtype=np.float64)
    dk = np.asarray(half_width, dtype=np.float64)
    if not sign_prior:
        return Intervals(k.copy(), dk.copy(), dk.copy(), np.zeros(k.shape, dtype=bool))
    hi = k + dk
    conflicts = hi < 0
    # A contradicted interval (entirely below 0) is the estimator's error, not the grid's:
    # the truth is >= 0, of about the size the data show. [0, |K̂| + ΔK] with nominal 0:
    # the coefficient is no lever (no gain, nominal or worst case) and moving it can harm.
    hi = np.where(conflicts, np.abs(k) + dk, hi)
    lo = np.maximum(k - dk, 0.0)
    nominal = np.clip(k, lo, hi)
    return Intervals(
        nominal=np.asarray(nominal, dtype=np.float64),
        up=np.asarray(hi - nominal, dtype=np.float64),
        down=np.asarray(np.maximum(nominal - lo, 0.0), dtype=np.float64),
        conflicts=conflicts,
    )


def deviations(up: ArrayLike, down: ArrayLike, change: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Worst-case deviation of each uncertain term ``K·Δu`` from ``nominal·Δu``.

    Parameters
    ----------
    up, down : array_like, shape (..., J)
        Half-widths above and below the nominal [pu per unit of ``change``].
    change : array_like, shape (J,) or (..., J)
        The injection changes ``Δu`` [kW or kvar].

    Returns
    -------
    upper, lower : ndarray, shape (..., J)
        ``upper_j = up_j·max(Δu_j, 0) + down_j·max(−Δu_j, 0)``: how far the term can push
        the voltage *up* (the coefficient at its top where ``Δu > 0``, at its bottom where
        ``Δu < 0``); ``lower`` likewise downwards. Symmetric intervals give
        ``ΔK·|Δu|`` for both.
    """
    du = np.asarray(change, dtype=np.float64)
    pos = np.maximum(du, 0.0)
    neg = np.maximum(-du, 0.0)
    u = np.asarray(up, dtype=np.float64)
    d = np.asarray(down, dtype=np.float64)
    return (
        np.asarray(u * pos + d * neg, dtype=np.float64),
        np.asarray(d * pos + u * neg, dtype=np.float64),
    )
