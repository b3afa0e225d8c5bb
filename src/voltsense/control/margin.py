"""An online disturbance margin for the voltage limits (beyond the paper; docs/method.md).

The controller predicts the voltage by persistence of everything it does not control: it
assumes the uncontrollable injections and the slack voltage stay where they are for the
next period. They do not, so a controller that puts the predicted voltage exactly at the
limit spends part of the time above it. :class:`DisturbanceMargin` learns from the 1-s
measured voltages how far the voltages move within one period for reasons *other than the
controllable plants*, and returns a margin per node by which the limits are tightened.

What is measured. With coefficients ``K = [Kp, Kq]`` (n_meas × 2 n_pv) of the controllable
plants and their measured injections ``u(t) = [p(t), q(t)]``, the *unexplained* voltage is
``w(t) = v(t) − K u(t)``; its change over a lag is the voltage change with the plants' own
contribution removed. This matters in closed loop: a controller that curtails moves the
voltage by its own action every period; counting that as disturbance would inflate the
margin, which would curtail more, which would inflate it again. Removing ``K Δu`` breaks
that loop (what remains of it is the estimation error ``ΔK Δu``, small). ``method="raw"``
uses plain voltage changes instead (``w = v``), for comparison.

For each origin ``t`` in the horizon, the upward excursion is
``max_{0<τ≤T} w(t+τ) − w(t)`` (``excursion="max"``: the voltage must stay within limits at
every second of the period, not only at its end) or ``w(t+T) − w(t)`` (``excursion="end"``).
The margin is the ``quantile`` of the upward excursions (and of the downward ones for the
lower limit), clipped to ``[0, max_margin_pu]``. Windows touching a NaN sample are skipped.
Until ``min_windows`` windows are available the margin is ``initial_margin_pu``.

``method="off"`` always returns 0: the paper's formulation.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import maximum_filter1d, minimum_filter1d

from voltsense.errors import ConfigError, InputDataError

__all__ = ["DisturbanceMargin", "Margin", "excursions"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
MarginMethod = Literal["unexplained", "raw", "off"]
Excursion = Literal["max", "end"]


@dataclass(frozen=True, eq=False)
class Margin:
    """Margins by which to tighten the limits at each measured node.

    Attributes
    ----------
    upper_pu, lower_pu : (n_meas,)
        Tighten ``v_max`` by ``upper_pu`` and ``v_min`` by ``lower_pu`` [pu] (>= 0).
    n_windows : int
        Number of period windows the estimate is based on (0: initial margin).
    """

    upper_pu: FloatArray
    lower_pu: FloatArray
    n_windows: int


def excursions(
    w: ArrayLike, lag: int, *, excursion: Excursion = "max"
) -> tuple[FloatArray, FloatArray]:
    """Upward and downward excursions of a series over windows of ``lag`` samples.

    Parameters
    ----------
    w : array_like, shape (T, n)
        Time-first series (NaN = missing).
    lag : int
        Period in samples (>= 1).
    excursion : {"max", "end"}
        ``max``: ``max_{1≤τ≤lag} w[t+τ] − w[t]`` (and ``w[t] − min``); ``end``:
        ``w[t+lag] − w[t]`` (and its negative).

    Returns
    -------
    up, down : ndarray, shape (T − lag, n)
        Excursions per origin ``t``; NaN where the window ``[t, t+lag]`` has a NaN sample
        (``max``) or where either end is NaN (``end``).
    """
    arr = np.asarray(w, dtype=np.float64)
    t_len = arr.shape[0]
    if t_len <= lag:
        empty = np.empty((0, *arr.shape[1:]))
        return empty, empty.copy()
    origin = arr[: t_len - lag]
    if excursion == "end":
        end = arr[lag:]
        up = end - origin
        return up, -up
    nan = np.isnan(arr)
    has_nan = bool(nan.any())
    # with this origin, hi[k] = max(arr[k : k+lag]); we want max(arr[t+1 : t+lag+1])
    hi = maximum_filter1d(
        np.where(nan, -np.inf, arr) if has_nan else arr, size=lag, axis=0, origin=-(lag // 2)
    )
    lo = minimum_filter1d(
        np.where(nan, np.inf, arr) if has_nan else arr, size=lag, axis=0, origin=-(lag // 2)
    )
    up = hi[1 : t_len - lag + 1] - origin
    down = origin - lo[1 : t_len - lag + 1]
    if has_nan:
        counts = np.cumsum(np.concatenate([np.zeros((1, *arr.shape[1:])), nan], axis=0), axis=0)
        bad = (counts[lag + 1 :] - counts[: t_len - lag]) > 0  # NaN anywhere in [t, t+lag]
        up = np.where(bad, np.nan, up)
        down = np.where(bad, np.nan, down)
    return up, down


def _max_excursions_by_row(
    w: FloatArray, lag: int, scratch: tuple[FloatArray, FloatArray, FloatArray] | None = None
) -> FloatArray:
    """``excursions(w, lag, excursion="max")`` of a series without NaN, as one table with
    the series along the rows: ``[up.T; down.T]``, shape ``(2 n, T − lag)``.

    The same numbers: the window maxima are selections, taken here by doubling spans
    (``max`` over ``2s`` samples from two overlapping spans of ``s``) instead of
    :func:`scipy.ndimage.maximum_filter1d`, and the minima as maxima of ``−w``
    (``t − min = t + max(−w)`` exactly), so one pass serves both directions.

    ``scratch``: three arrays of at least ``(2 n, T)`` to work in (the result is a view on
    one of them); allocating them anew each call costs more than the arithmetic.
    """
    t_len, n = w.shape
    if scratch is None:
        scratch = (np.empty((2 * n, t_len)), np.empty((2 * n, t_len)), np.empty((2 * n, t_len)))
    z, spare, other = (a[: 2 * n, :t_len] for a in scratch)
    z[:n] = w.T
    np.negative(w.T, out=z[n:])
    hi = z  # hi[:, i] = max(z[:, i : i + span]), i < length
    length = t_len
    span = 1
    while 2 * span <= lag:
        length -= span
        np.maximum(hi[:, :length], hi[:, span : span + length], out=spare[:, :length])
        hi, spare = spare, (other if hi is z else hi)
        span *= 2
    if span < lag:
        length -= lag - span
        shift = lag - span
        np.maximum(hi[:, :length], hi[:, shift : shift + length], out=spare[:, :length])
        hi, spare = spare, (other if hi is z else hi)
    # hi[:, i] = max(z[:, i : i + lag]); the window of origin t is z[:, t + 1 : t + lag + 1]
    out = spare[:, : t_len - lag]
    np.subtract(hi[:, 1 : t_len - lag + 1], z[:, : t_len - lag], out=out)
    return out


def _upper_quantile(values: FloatArray, q: float) -> FloatArray:
    """``np.quantile(values, q, axis=1)`` (method "linear"), the same numbers, faster for
    ``q`` near 1 (issue 13: the margin's quantiles were a quarter of its cost).

    Only the top of each row matters for a high quantile: a threshold from a strided
    sample of each row keeps its largest values, and is checked to keep enough of them
    (else every row goes through ``np.quantile``). The two order statistics the quantile
    interpolates between are then selected among those and interpolated as numpy does
    (its ``_lerp``, term for term; tested against ``np.quantile``).
    """
    rows, n = values.shape
    virtual = (n - 1) * q  # numpy's virtual index for "linear"
    below = math.floor(virtual)
    if n < 64 or below >= n - 1 or not np.isfinite(values).all():
        return cast(FloatArray, np.quantile(values, q, axis=1))
    need = n - below  # the order statistic `below` is the need-th largest (need >= 2)
    stride = 8
    sample = values[:, ::stride]
    n_sample = sample.shape[1]
    # the sample's k-th largest: about stride·k values of the row lie above it
    k = min(n_sample, need // stride + 4)
    thresh = np.partition(sample, n_sample - k, axis=1)[:, n_sample - k]
    keep = values >= thresh[:, None]
    counts = np.count_nonzero(keep, axis=1)
    if np.any(counts < need):  # a threshold kept too few
        return cast(FloatArray, np.quantile(values, q, axis=1))
    top = values[keep]  # row by row
    top = top[np.lexsort((top, np.repeat(np.arange(rows), counts)))]  # each row ascending
    at = np.cumsum(counts) - need  # position of the order statistic `below` of each row
    lo, hi = top[at], top[at + 1]
    # numpy's linear interpolation (numpy.lib._function_base_impl._lerp), term for term
    gamma = virtual - below
    diff = hi - lo
    if gamma >= 0.5:
        return cast(FloatArray, hi - diff * (1.0 - gamma))
    return cast(FloatArray, lo + diff * gamma)


class DisturbanceMargin:
    """Learn the one-period voltage disturbance online and turn it into margins.

    Parameters
    ----------
    n_meas : int
        Measured nodes.
    n_pv : int
        Controllable plants (columns of the coefficients passed to :meth:`margin`).
    method : {"unexplained", "raw", "off"}
        See the module docstring; ``off`` is the paper's formulation (margin 0).
    horizon_s : float
        Length of history used [s] (default one hour).
    period_s : float
        Control period [s].
    sample_s : float
        Interval between the samples given to :meth:`update` [s] (one row per interval;
        a missing sample is a NaN row).
    quantile : float
        Quantile of the excursions in (0, 1].
    excursion : {"max", "end"}
    max_margin_pu : float
        Upper bound of the margin [pu].
    initial_margin_pu : float
        Margin before ``min_windows`` windows are available [pu].
    min_windows : int
        Windows needed for an estimate.
    """

    def __init__(
        self,
        n_meas: int,
        n_pv: int,
        *,
        method: MarginMethod = "unexplained",
        horizon_s: float = 3600.0,
        period_s: float = 30.0,
        sample_s: float = 1.0,
        quantile: float = 0.99,
        excursion: Excursion = "max",
        max_margin_pu: float = 0.01,
        initial_margin_pu: float = 0.0,
        min_windows: int = 60,
    ) -> None:
        problems = []
        if not (isinstance(n_meas, int) and n_meas >= 1):
            problems.append(f"n_meas={n_meas!r} must be an integer >= 1")
        if not (isinstance(n_pv, int) and n_pv >= 0):
            problems.append(f"n_pv={n_pv!r} must be an integer >= 0")
        if method not in ("unexplained", "raw", "off"):
            problems.append(
                f"method={method!r} is not allowed; allowed: 'unexplained', 'raw', 'off'"
            )
        if excursion not in ("max", "end"):
            problems.append(f"excursion={excursion!r} is not allowed; allowed: 'max', 'end'")
        for name, value in (
            ("horizon_s", horizon_s),
            ("period_s", period_s),
            ("sample_s", sample_s),
        ):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                problems.append(f"{name}={value!r} must be a finite number > 0 [s]")
        if not problems:
            if period_s < sample_s:
                problems.append(f"period_s={period_s} must be >= sample_s={sample_s}")
            if horizon_s < period_s:
                problems.append(f"horizon_s={horizon_s} must be >= period_s={period_s}")
        if not (isinstance(quantile, int | float) and 0 < quantile <= 1):
            problems.append(f"quantile={quantile!r} must lie in (0, 1]")
        for name, value in (
            ("max_margin_pu", max_margin_pu),
            ("initial_margin_pu", initial_margin_pu),
        ):
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                problems.append(f"{name}={value!r} must be a finite number >= 0 [pu]")
        if not (isinstance(min_windows, int) and min_windows >= 1):
            problems.append(f"min_windows={min_windows!r} must be an integer >= 1")
        if problems:
            raise ConfigError(problems, source="DisturbanceMargin")
        self.n_meas, self.n_pv = n_meas, n_pv
        self.method: MarginMethod = method
        self.excursion: Excursion = excursion
        self.quantile = float(quantile)
        self.max_margin_pu = float(max_margin_pu)
        self.initial_margin_pu = float(min(initial_margin_pu, max_margin_pu))
        self.min_windows = min_windows
        self.lag = max(1, round(period_s / sample_s))
        self.capacity = round(horizon_s / sample_s) + self.lag
        self._v = np.full((self.capacity, n_meas), np.nan)
        self._u = np.full((self.capacity, 2 * n_pv), np.nan)
        self._next = 0  # total rows written
        self.n_samples = 0
        # Work arrays of margin() (allocating them per call cost more than the arithmetic).
        self._scratch_w = np.empty((self.capacity, n_meas))
        self._scratch = (
            np.empty((2 * n_meas, self.capacity)),
            np.empty((2 * n_meas, self.capacity)),
            np.empty((2 * n_meas, self.capacity)),
        )

    def update(self, vm_pu: ArrayLike, p_kw: ArrayLike, q_kvar: ArrayLike) -> None:
        """Append one sample (``(n_meas,)``, ``(n_pv,)``, ``(n_pv,)``) or a block ``(T, ...)``.

        Measured voltages at the measured nodes [pu] and measured injections of the
        controllable plants [kW], [kvar]. NaN marks a missing value.
        """
        v = np.atleast_2d(np.asarray(vm_pu, dtype=np.float64))
        p = np.atleast_2d(np.asarray(p_kw, dtype=np.float64))
        q = np.atleast_2d(np.asarray(q_kvar, dtype=np.float64))
        if self.n_pv == 0:
            p = p.reshape(v.shape[0], 0)
            q = q.reshape(v.shape[0], 0)
        rows = v.shape[0]
        if v.shape != (rows, self.n_meas) or p.shape != (rows, self.n_pv) or q.shape != p.shape:
            raise InputDataError(
                f"DisturbanceMargin.update: shapes vm_pu {v.shape}, p_kw {p.shape}, "
                f"q_kvar {q.shape}; expected (T, {self.n_meas}), (T, {self.n_pv}), (T, {self.n_pv})"
            )
        if rows > self.capacity:
            v, p, q = v[-self.capacity :], p[-self.capacity :], q[-self.capacity :]
            self._next += rows - self.capacity
            rows = self.capacity
        start = self._next % self.capacity
        if start + rows <= self.capacity:  # one stretch of the ring (the usual block): slices
            at: slice | NDArray[np.int64] = slice(start, start + rows)
        else:
            at = (self._next + np.arange(rows)) % self.capacity
        self._v[at] = v
        self._u[at, : self.n_pv] = p
        self._u[at, self.n_pv :] = q
        self._next += rows
        self.n_samples = min(self.n_samples + rows, self.capacity)

    def state(self) -> dict[str, Any]:
        """JSON-able state (the buffered history, NaN as None) for a checkpoint."""

        def plain(a: FloatArray) -> list[Any]:
            return [[None if not math.isfinite(x) else float(x) for x in row] for row in a]

        v, u = self.history()
        return {"n_meas": self.n_meas, "n_pv": self.n_pv, "v": plain(v), "u": plain(u)}

    def restore(self, state: Mapping[str, Any]) -> None:
        """Refill the history from :meth:`state` (a checkpoint of the same layout)."""
        if (state.get("n_meas"), state.get("n_pv")) != (self.n_meas, self.n_pv):
            raise ConfigError(
                f"margin checkpoint is for {state.get('n_meas')} nodes and {state.get('n_pv')} "
                f"plants, this margin has {self.n_meas} and {self.n_pv}",
                source="DisturbanceMargin",
            )
        v = np.array(state["v"], dtype=np.float64).reshape(-1, self.n_meas)
        u = np.array(state["u"], dtype=np.float64).reshape(-1, 2 * self.n_pv)
        self._next = 0
        self.n_samples = 0
        if len(v):
            self.update(v, u[:, : self.n_pv], u[:, self.n_pv :])

    def _history_views(self) -> tuple[FloatArray, FloatArray]:
        """:meth:`history` without the copy when the samples lie in one stretch."""
        n = self.n_samples
        first = (self._next - n) % self.capacity
        if first + n <= self.capacity:
            return self._v[first : first + n], self._u[first : first + n]
        return self.history()

    def history(self) -> tuple[FloatArray, FloatArray]:
        """The buffered samples in time order: ``vm_pu (T, n_meas)``, ``u (T, 2 n_pv)``."""
        n = self.n_samples
        first = (self._next - n) % self.capacity
        if first + n <= self.capacity:  # one stretch of the ring
            return self._v[first : first + n].copy(), self._u[first : first + n].copy()
        # wrapped: the two stretches joined (issue 13: a modulo fancy-index of the whole
        # hour cost ~0.15 ms per refresh, and the ring is wrapped at most refreshes)
        tail = slice(first, self.capacity)
        head = slice(0, n - (self.capacity - first))
        return (
            np.concatenate([self._v[tail], self._v[head]]),
            np.concatenate([self._u[tail], self._u[head]]),
        )

    def margin(
        self,
        kp_pu_per_kw: ArrayLike | None = None,
        kq_pu_per_kvar: ArrayLike | None = None,
    ) -> Margin:
        """Margins from the buffered history.

        Parameters
        ----------
        kp_pu_per_kw, kq_pu_per_kvar : (n_meas, n_pv), optional
            Current coefficients of the measured nodes w.r.t. the controllable plants, used
            to remove the plants' own effect (``method="unexplained"``). Without them, or
            with NaN in them, raw voltage changes are used and this is logged.
        """
        zeros = np.zeros(self.n_meas)
        if self.method == "off":
            return Margin(zeros, zeros.copy(), 0)
        v, u = self._history_views()
        w = v
        if self.method == "unexplained" and self.n_pv:
            if kp_pu_per_kw is None or kq_pu_per_kvar is None:
                logger.warning("DisturbanceMargin: no coefficients given; using raw changes")
            else:
                k = np.concatenate(
                    [np.asarray(kp_pu_per_kw, float), np.asarray(kq_pu_per_kvar, float)], axis=1
                )
                if k.shape != (self.n_meas, 2 * self.n_pv):
                    raise InputDataError(
                        f"DisturbanceMargin.margin: coefficients shape {k.shape[0]}x"
                        f"{k.shape[1] // 2} per kind, expected ({self.n_meas}, {self.n_pv})"
                    )
                if np.all(np.isfinite(k)):
                    w = self._scratch_w[: v.shape[0]]
                    np.matmul(u, k.T, out=w)
                    np.subtract(v, w, out=w)  # v − u Kᵀ
                else:
                    logger.warning("DisturbanceMargin: NaN coefficients; using raw changes")
        if self.excursion == "max" and w.shape[0] > self.lag and np.isfinite(w).all():
            # No gap in the history: every window counts (issue 13: the common case, fast).
            both = _max_excursions_by_row(w, self.lag, self._scratch)
            n_windows = both.shape[1]
        else:
            up, down = excursions(w, self.lag, excursion=self.excursion)
            valid = np.all(np.isfinite(up), axis=1) & np.all(np.isfinite(down), axis=1)
            n_windows = int(valid.sum())
            both = np.ascontiguousarray(np.concatenate([up[valid], down[valid]], axis=1).T)
        if n_windows < self.min_windows:
            init = np.full(self.n_meas, self.initial_margin_pu)
            return Margin(init, init.copy(), n_windows)
        # Both quantiles at once, along the rows of the (2 n_meas, windows) table.
        both_q = _upper_quantile(both, self.quantile)
        upper, lower = both_q[: self.n_meas], both_q[self.n_meas :]
        return Margin(
            np.clip(upper, 0.0, self.max_margin_pu),
            np.clip(lower, 0.0, self.max_margin_pu),
            n_windows,
        )
