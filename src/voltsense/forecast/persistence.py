"""Persistence forecasts: the next period looks like the last measured seconds.

Uncontrollable injections and air temperature persist as they are; ``ghi`` persists either
as it is (``naive``) or through its clear-sky index (``clearsky_index``, "smart
persistence": the index ``kt = ghi / ghi_clear`` persists and the clear sky moves on), which
follows the sun over the horizon. Gaps (NaN) in the history are skipped; a column with no
valid value at all forecasts NaN (counted and logged), never a made-up number.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import InputDataError

__all__ = [
    "InjectionForecast",
    "last_valid",
    "persist_ghi",
    "persist_injections",
    "persist_temp_air",
]

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]


def last_valid(values: ArrayLike, *, average_s: int = 1) -> FloatArray:
    """Per column, the mean of the valid values among the last ``average_s`` rows.

    Parameters
    ----------
    values : array (W,) or (W, n)
        History, time first, oldest first; NaN = missing.
    average_s : int
        Rows averaged (1: the last valid value itself).

    Returns
    -------
    array () or (n,)
        If a column has no valid value in the last ``average_s`` rows, its last valid value
        before them; NaN if it has none at all.
    """
    if average_s < 1:
        raise InputDataError(f"average_s must be >= 1, got {average_s}")
    x = np.asarray(values, dtype=float)
    if average_s == 1 and x.ndim in (1, 2) and x.shape[0] and np.isfinite(x[-1]).all():
        # the common case, once or twice per cycle: the last row itself (what the general
        # path below gives, total / 1)
        return x[-1] if x.ndim == 1 else x[-1].copy()
    one = x.ndim == 1
    if one:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] == 0:
        raise InputDataError(f"history must be (W,) or (W, n) with W >= 1, got {x.shape}")
    valid = np.isfinite(x)
    tail = x[-average_s:]
    tail_valid = valid[-average_s:]
    count = tail_valid.sum(axis=0)
    total = np.where(tail_valid, tail, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = total / count
    missing = count == 0
    if missing.any():
        # last valid row per column (argmax on the reversed mask), NaN if none
        rev = valid[::-1]
        any_valid = rev.any(axis=0)
        last = x.shape[0] - 1 - rev.argmax(axis=0)
        fallback = np.where(any_valid, x[last, np.arange(x.shape[1])], np.nan)
        out = np.where(missing, fallback, out)
        empty = int(np.sum(missing & ~any_valid))
        if empty:
            log.warning("persistence: %d column(s) without any valid value forecast NaN", empty)
    return out[0] if one else out


@dataclass(frozen=True)
class InjectionForecast:
    """Persistence forecast of the uncontrollable injections (one value per bus).

    Attributes
    ----------
    p_kw, q_kvar : array (n,)
        Forecast injections over the next period, generator sign [kW], [kvar].
    """

    p_kw: FloatArray
    q_kvar: FloatArray


def persist_injections(
    p_kw: ArrayLike, q_kvar: ArrayLike, *, average_s: int = 1
) -> InjectionForecast:
    """Persistence forecast of measured injections: the last valid (mean of) values.

    Parameters
    ----------
    p_kw, q_kvar : array (W, n)
        Measured injections of the recent seconds, oldest first [kW], [kvar].
    average_s : int
        Seconds averaged (1 = pure persistence of the last valid sample).
    """
    return InjectionForecast(
        p_kw=np.atleast_1d(last_valid(p_kw, average_s=average_s)),
        q_kvar=np.atleast_1d(last_valid(q_kvar, average_s=average_s)),
    )


def persist_temp_air(temp_air: ArrayLike, *, horizon: int, average_s: int = 1) -> FloatArray:
    """Persistence of air temperature over ``horizon`` seconds, shape ``(horizon,)`` [°C]."""
    value = float(last_valid(np.asarray(temp_air, dtype=float).ravel(), average_s=average_s))
    return np.full(horizon, value)


def persist_ghi(
    ghi: ArrayLike,
    *,
    ghi_clear: ArrayLike,
    ghi_clear_future: ArrayLike,
    method: Literal["clearsky_index", "naive"] = "clearsky_index",
    average_s: int = 1,
    kt_max: float = 1.3,
    min_clear: float = 20.0,
) -> FloatArray:
    """Persistence forecast of global horizontal irradiance [W/m²].

    Parameters
    ----------
    ghi : array (W,)
        Measured ghi of the recent seconds, oldest first [W/m²].
    ghi_clear : array (W,)
        Clear-sky ghi at the same seconds [W/m²].
    ghi_clear_future : array (H,)
        Clear-sky ghi at the forecast seconds [W/m²].
    method : {'clearsky_index', 'naive'}
        Persist the clear-sky index (default) or the value itself.
    average_s : int
        Seconds averaged at the end of the history.
    kt_max : float
        Largest clear-sky index persisted (cloud enhancement is short-lived).
    min_clear : float
        Below this clear-sky ghi (dawn, dusk, night) the index is unreliable and the
        forecast is the clear sky itself scaled by 1 [W/m²].

    Returns
    -------
    array (H,)
    """
    g = np.asarray(ghi, dtype=float).ravel()
    gc = np.asarray(ghi_clear, dtype=float).ravel()
    gf = np.asarray(ghi_clear_future, dtype=float).ravel()
    if g.shape != gc.shape:
        raise InputDataError(f"ghi {g.shape} and ghi_clear {gc.shape} must have one shape")
    if method == "naive":
        value = float(last_valid(g, average_s=average_s))
        return np.full(gf.shape, max(value, 0.0) if np.isfinite(value) else np.nan)
    if method != "clearsky_index":
        raise InputDataError(f"method={method!r}; allowed: 'clearsky_index', 'naive'")
    usable = np.isfinite(g) & (gc >= min_clear)
    kt_hist = np.where(usable, g / np.where(usable, gc, 1.0), np.nan)
    if not usable.any():
        if np.isfinite(g).any():
            return np.asarray(gf, dtype=float).copy()  # sun too low: clear sky
        log.warning("persist_ghi: no valid ghi in the history; forecast NaN")
        return np.full(gf.shape, np.nan)
    kt = float(last_valid(kt_hist, average_s=average_s))
    return np.clip(kt, 0.0, kt_max) * gf


def persist_temp_air_fast(temp_air: FloatArray, *, horizon: int) -> FloatArray:
    """:func:`persist_temp_air` with ``average_s=1`` on a float array (the loop's, every
    cycle): the last value itself when it is finite, without the general path's checks."""
    last = temp_air[-1] if temp_air.ndim == 1 and temp_air.shape[0] else np.nan
    if not math.isfinite(last):
        return persist_temp_air(temp_air, horizon=horizon)
    return np.full(horizon, float(last))


def persist_ghi_fast(
    ghi: FloatArray, *, ghi_clear: FloatArray, ghi_clear_future: FloatArray
) -> FloatArray:
    """:func:`persist_ghi` (``clearsky_index``, ``average_s=1``, the default bounds) on 1-D
    float arrays of one length: the last second's index itself when it is usable (the
    general path's value, a quotient of the same two numbers), else the general path."""
    n = ghi.shape[0]
    if ghi.ndim == 1 and n and ghi_clear.shape == (n,):
        g, gc = float(ghi[-1]), float(ghi_clear[-1])
        if math.isfinite(g) and gc >= 20.0:
            kt = min(max(g / gc, 0.0), 1.3)
            return kt * ghi_clear_future
    return persist_ghi(ghi, ghi_clear=ghi_clear, ghi_clear_future=ghi_clear_future)
