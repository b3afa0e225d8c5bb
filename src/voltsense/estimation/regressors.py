"""Regressors of the voltage model from measurements: first differences.

``γ_t = |v(t)| − |v(t−1)|`` (one column per output bus) and
``h_t = [Δp_kw, Δq_kvar, Δvm_slack_pu]`` (docs/method.md). Feature order: every
``Δp`` in injection-bus order, then every ``Δq``, then (optional, on by default) the
slack-voltage change. A difference is used only when both endpoints are present:
a NaN anywhere in either row, or a time step longer than ``max_step_s``, breaks the
difference chain and the pair is dropped; nothing is interpolated (that would create
fake excitation).

:class:`FeatureLayout` maps between the stacked coefficient matrix
``X`` (features × outputs) and the blocks the controller uses, oriented like the
grid's sensitivities: ``kp_pu_per_kw[i, j] = ∂|v_i|/∂p_j``.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from voltsense._options import reject_unknown
from voltsense.errors import ConfigError, InputDataError

__all__ = ["CoefficientBlocks", "FeatureLayout", "Regressors", "build_regressors"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class CoefficientBlocks:
    """Coefficients (or half-widths) split by kind, oriented ``[..., i, j] = ∂|v_i|/∂x_j``.

    Attributes
    ----------
    kp_pu_per_kw : numpy.ndarray, shape (..., n_outputs, n_p)
        Active-power block [pu/kW].
    kq_pu_per_kvar : numpy.ndarray, shape (..., n_outputs, n_q)
        Reactive-power block [pu/kvar].
    kv0_pu_per_pu : numpy.ndarray of shape (..., n_outputs), or None
        Slack-voltage coefficient [pu/pu]; None without a slack regressor.
    layout : FeatureLayout
        Names of the rows and columns.
    """

    kp_pu_per_kw: NDArray[np.float64]
    kq_pu_per_kvar: NDArray[np.float64]
    kv0_pu_per_pu: NDArray[np.float64] | None
    layout: FeatureLayout


@dataclass(frozen=True)
class FeatureLayout:
    """Which bus each feature and output of the regression belongs to.

    Attributes
    ----------
    output_buses : tuple of str
        Buses whose voltage changes are the outputs (the slack excluded).
    p_buses : tuple of str
        Buses whose ``Δp_kw`` are features, in feature order.
    q_buses : tuple of str
        Buses whose ``Δq_kvar`` are features, in feature order (usually ``p_buses``).
    slack_bus : str or None
        Name of the slack bus whose voltage change is the last feature; None: no
        slack regressor.
    """

    output_buses: tuple[str, ...]
    p_buses: tuple[str, ...]
    q_buses: tuple[str, ...]
    slack_bus: str | None = None

    def __post_init__(self) -> None:
        problems = []
        for name, buses in (
            ("output_buses", self.output_buses),
            ("p_buses", self.p_buses),
            ("q_buses", self.q_buses),
        ):
            if len(set(buses)) == len(buses):
                continue  # the common case, without the quadratic count (once per cycle)
            dup = sorted({b for b in buses if list(buses).count(b) > 1})
            if dup:
                problems.append(f"FeatureLayout: {name} lists {', '.join(dup)} more than once")
        if not self.output_buses:
            problems.append("FeatureLayout: no output bus")
        if not (self.p_buses or self.q_buses or self.slack_bus is not None):
            problems.append("FeatureLayout: no feature (no p, q or slack bus)")
        if problems:
            raise ConfigError(problems)

    @property
    def n_features(self) -> int:
        """Number of features ``len(p_buses) + len(q_buses) (+ 1 with a slack)``."""
        return len(self.p_buses) + len(self.q_buses) + (self.slack_bus is not None)

    @property
    def n_outputs(self) -> int:
        """Number of outputs."""
        return len(self.output_buses)

    @property
    def feature_names(self) -> list[str]:
        """``["p_kw.B03", ..., "q_kvar.B03", ..., "vm_pu.B01"]``."""
        names = [f"p_kw.{b}" for b in self.p_buses] + [f"q_kvar.{b}" for b in self.q_buses]
        if self.slack_bus is not None:
            names.append(f"vm_pu.{self.slack_bus}")
        return names

    @property
    def output_names(self) -> list[str]:
        """``["vm_pu.B03", ...]``."""
        return [f"vm_pu.{b}" for b in self.output_buses]

    def split(self, values: ArrayLike) -> CoefficientBlocks:
        """Split ``X`` (or half-widths) shaped (..., n_features, n_outputs) into blocks."""
        x = np.asarray(values, dtype=float)
        if x.ndim < 2 or x.shape[-2:] != (self.n_features, self.n_outputs):
            raise InputDataError(
                f"FeatureLayout.split: expected (..., {self.n_features}, {self.n_outputs}), "
                f"got {x.shape}"
            )
        n_p, n_q = len(self.p_buses), len(self.q_buses)
        kp = np.swapaxes(x[..., :n_p, :], -1, -2).copy()
        kq = np.swapaxes(x[..., n_p : n_p + n_q, :], -1, -2).copy()
        kv0 = x[..., n_p + n_q, :].copy() if self.slack_bus is not None else None
        return CoefficientBlocks(kp, kq, kv0, self)

    def join(
        self,
        kp_pu_per_kw: ArrayLike,
        kq_pu_per_kvar: ArrayLike,
        kv0_pu_per_pu: ArrayLike | None = None,
    ) -> NDArray[np.float64]:
        """Inverse of :meth:`split`: stack blocks into ``X`` (..., n_features, n_outputs).

        A missing ``kv0_pu_per_pu`` is taken as 1 (the slack voltage passes through).
        """
        kp = np.asarray(kp_pu_per_kw, dtype=float)
        kq = np.asarray(kq_pu_per_kvar, dtype=float)
        m = self.n_outputs
        if kp.shape[-2:] != (m, len(self.p_buses)) or kq.shape[-2:] != (m, len(self.q_buses)):
            raise InputDataError(
                f"FeatureLayout.join: kp must be (..., {m}, {len(self.p_buses)}) and kq "
                f"(..., {m}, {len(self.q_buses)}), got {kp.shape} and {kq.shape}"
            )
        parts = [np.swapaxes(kp, -1, -2), np.swapaxes(kq, -1, -2)]
        if self.slack_bus is not None:
            kv0 = np.ones(kp.shape[:-1]) if kv0_pu_per_pu is None else kv0_pu_per_pu
            parts.append(np.broadcast_to(np.asarray(kv0, dtype=float), kp.shape[:-1])[..., None, :])
        return np.concatenate(parts, axis=-2)


@dataclass(frozen=True, eq=False)
class Regressors:
    """Regression data built from a measurement series.

    Attributes
    ----------
    H : numpy.ndarray, shape (M, n_features)
        Regressor rows ``[Δp_kw, Δq_kvar, Δvm_slack_pu]``.
    Gamma : numpy.ndarray, shape (M, n_outputs)
        Voltage changes [pu].
    index : numpy.ndarray of int, shape (M,)
        Row ``t`` of the input the difference ends at (the pair is ``t−1 → t``).
    valid : numpy.ndarray of bool, shape (T,)
        ``valid[t]`` is True when a pair ending at row ``t`` is a row of ``H``.
    start_index : numpy.ndarray of int, shape (M,)
        Row the difference starts at (``index − 1``, or earlier across a bridged row).
    contiguous : numpy.ndarray of bool, shape (M,)
        True when the pair starts where the previous pair ended (the difference chain is
        unbroken); the first pair is False.
    layout : FeatureLayout
        Names of features and outputs.
    n_dropped_gap, n_dropped_nan, n_dropped_no_excitation : int
        Pairs dropped for a time gap, a NaN in either endpoint, or too little excitation
        (each pair is counted once, in this order of precedence).
    n_bridged : int
        Rows left out of the difference chain (``bridge``).
    n_dropped_slack_step : int
        Pairs dropped for an upstream voltage step (see ``deadband_rel``).
    """

    H: NDArray[np.float64]
    Gamma: NDArray[np.float64]
    index: NDArray[np.int64]
    valid: NDArray[np.bool_]
    layout: FeatureLayout
    n_dropped_gap: int
    n_dropped_nan: int
    n_dropped_no_excitation: int
    start_index: NDArray[np.int64]
    contiguous: NDArray[np.bool_]
    n_bridged: int = 0
    n_dropped_slack_step: int = 0

    @property
    def feature_names(self) -> list[str]:
        """Feature names, see :attr:`FeatureLayout.feature_names`."""
        return self.layout.feature_names

    @property
    def n_samples(self) -> int:
        """Number of rows ``M``."""
        return int(self.H.shape[0])


def _names(given: Sequence[str] | None, count: int, what: str, prefix: str) -> tuple[str, ...]:
    if given is None:
        return tuple(f"{prefix}{k}" for k in range(count))
    names = tuple(str(b) for b in given)
    if len(names) != count:
        raise InputDataError(f"build_regressors: {len(names)} {what} for {count} columns")
    return names


def _key(names: Sequence[str] | None) -> tuple[str, ...] | None:
    return None if names is None else tuple(str(b) for b in names)


@functools.lru_cache(maxsize=64)
def _layout(
    output_buses: tuple[str, ...] | None,
    injection_buses: tuple[str, ...] | None,
    q_buses: tuple[str, ...] | None,
    counts: tuple[int, int, int],
    slack_bus: str | None,
) -> FeatureLayout:
    """The layout of :func:`build_regressors`' columns, built once per set of names (it is
    frozen; validating it every cycle cost more than a difference of the rows)."""
    n_out, n_p, n_q = counts
    inj = _names(injection_buses, n_p, "injection_buses", "inj")
    qn = inj if q_buses is None and n_q == n_p else _names(q_buses, n_q, "q_buses", "inj")
    return FeatureLayout(
        output_buses=_names(output_buses, n_out, "output_buses", "out"),
        p_buses=inj,
        q_buses=qn,
        slack_bus=slack_bus,
    )


def _seconds(timestamps: ArrayLike | pd.DatetimeIndex) -> NDArray[np.float64]:
    if isinstance(timestamps, np.ndarray) and timestamps.dtype == np.float64:
        return timestamps  # seconds already (the loop's, every cycle): read, never written
    if isinstance(timestamps, pd.DatetimeIndex):
        return np.asarray(timestamps.asi8, dtype=float) / 1e9
    arr = np.asarray(timestamps)
    if np.issubdtype(arr.dtype, np.datetime64):
        return arr.astype("datetime64[ns]").astype(np.int64).astype(float) / 1e9
    return arr.astype(float)


def build_regressors(
    vm_pu: ArrayLike,
    p_kw: ArrayLike,
    q_kvar: ArrayLike,
    *,
    vm_slack_pu: ArrayLike | None = None,
    slack_regressor: bool = True,
    timestamps: ArrayLike | pd.DatetimeIndex | None = None,
    max_step_s: float | None = None,
    excitation_threshold_kw: float | None = None,
    deadband_rel: float = 0.0,
    deadband_kw: float = 0.0,
    bridge: ArrayLike | None = None,
    output_buses: Sequence[str] | None = None,
    injection_buses: Sequence[str] | None = None,
    q_buses: Sequence[str] | None = None,
    slack_bus: str | None = None,
    **unknown: Any,
) -> Regressors:
    """First-difference regressors of the voltage model, skipping gaps.

    Parameters
    ----------
    vm_pu : array_like, shape (T, n_outputs)
        Voltage magnitudes of the output buses [pu] (NaN = missing).
    p_kw : array_like, shape (T, n_p)
        Active-power injections, generator sign [kW].
    q_kvar : array_like, shape (T, n_q)
        Reactive-power injections, generator sign [kvar].
    vm_slack_pu : array_like, shape (T,), optional
        Slack-bus voltage magnitude [pu]; needed when ``slack_regressor`` is True.
    slack_regressor : bool, default True
        Append ``Δvm_slack_pu`` as the last feature.
    timestamps : DatetimeIndex or array_like of shape (T,), optional
        Sample times (datetimes, or seconds as numbers), increasing. With them, a pair
        whose time step exceeds ``max_step_s`` is dropped as a gap.
    max_step_s : float, optional
        Longest admissible step [s]; default 1.5 × the median step.
    excitation_threshold_kw : float, optional
        Drop pairs whose ``|Δp|`` [kW] and ``|Δq|`` [kvar] are all below this value.
    deadband_rel, deadband_kw : float, default 0
        Per-feature noise deadband: a ``Δp`` (``Δq``) smaller than
        ``deadband_kw + deadband_rel·|p|`` is set to 0 (the level ``|p|`` is the larger of
        the pair). P and Q computed by a PMU from the same noisy voltage phasor as the
        voltage output share that noise; when an injection hardly moves (a PV plant under a
        clear sky), its ``Δp`` is that noise alone and regressing on it biases the
        coefficient by about ``|v|/|p|·σ_v²/(σ_v² + σ_i²)`` however small the noise. Zeroing
        such entries removes the bias and keeps the genuine steps (see docs/estimation.md).
        With the slack regressor, a pair whose slack-voltage change exceeds
        ``deadband_rel·|vm_slack_pu|`` is dropped like a gap: an upstream step (a tap,
        0.01 pu) and not sensor noise (2e-4 pu), which the slack coefficient, attenuated by
        that noise, cannot explain (docs/estimation.md, "The slack regressor").
    bridge : array_like of bool, shape (T,), optional
        Rows to leave out of the difference chain: the pair runs from the row before to the
        row after (its time step may be one sample longer per bridged row). Used for the
        samples a control decision was computed from: in closed loop the setpoint that takes
        effect next depends on that sample's noise, and a pair starting at it would correlate
        the actuation with the residual (docs/estimation.md, "Closed-loop identification").
    output_buses, injection_buses, q_buses : sequence of str, optional
        Names of the columns of ``vm_pu``, ``p_kw`` and ``q_kvar`` (``q_buses``
        defaults to ``injection_buses``); default ``"out0"...``, ``"inj0"...``.
    slack_bus : str, optional
        Name of the slack bus (default ``"slack"``).

    Returns
    -------
    Regressors

    Raises
    ------
    InputDataError
        Shapes disagree or timestamps are not increasing.
    ConfigError
        ``slack_regressor`` without ``vm_slack_pu``, or an unknown keyword.
    """
    if unknown:
        reject_unknown(
            "build_regressors",
            unknown,
            [
                "vm_slack_pu",
                "slack_regressor",
                "timestamps",
                "max_step_s",
                "excitation_threshold_kw",
                "deadband_rel",
                "deadband_kw",
                "bridge",
                "output_buses",
                "injection_buses",
                "q_buses",
                "slack_bus",
            ],
        )
    v = np.asarray(vm_pu, dtype=float)
    p = np.asarray(p_kw, dtype=float)
    q = np.asarray(q_kvar, dtype=float)
    if v.ndim == 1:
        v = v[:, None]
    problems = []
    if v.ndim != 2:
        problems.append(f"vm_pu must be (T, n_outputs), got {np.shape(vm_pu)}")
    if p.ndim != 2 or q.ndim != 2:
        problems.append(f"p_kw and q_kvar must be (T, n), got {p.shape} and {q.shape}")
    t_len = v.shape[0] if v.ndim else 0
    if p.shape[:1] != (t_len,) or q.shape[:1] != (t_len,):
        problems.append(f"p_kw {p.shape} and q_kvar {q.shape} must have T={t_len} rows like vm_pu")
    if slack_regressor and vm_slack_pu is None:
        raise ConfigError(
            "build_regressors: slack_regressor=True needs vm_slack_pu; pass the slack-bus "
            "voltage or slack_regressor=False"
        )
    vs: NDArray[np.float64] | None = None
    if slack_regressor and vm_slack_pu is not None:
        vs = np.asarray(vm_slack_pu, dtype=float).reshape(-1)
        if vs.shape != (t_len,):
            problems.append(f"vm_slack_pu must be ({t_len},), got {np.shape(vm_slack_pu)}")
    if problems:
        raise InputDataError("build_regressors: " + "; ".join(problems))

    layout = _layout(
        _key(output_buses),
        _key(injection_buses),
        _key(q_buses),
        (v.shape[1], p.shape[1], q.shape[1]),
        (slack_bus or "slack") if vs is not None else None,
    )

    cols = [p, q] + ([vs[:, None]] if vs is not None else [])
    x_all = np.concatenate(cols, axis=1)
    if bridge is None:
        rows = np.arange(t_len)
    else:
        skip = np.asarray(bridge, dtype=bool).reshape(-1)
        if skip.shape != (t_len,):
            raise InputDataError(f"build_regressors: bridge has {skip.size} flags for T={t_len}")
        rows = np.flatnonzero(~skip)
    n_bridged = t_len - rows.size
    x = x_all[rows]
    v_kept = v[rows]
    n_pairs = max(rows.size - 1, 0)
    # first differences as a[1:] - a[:-1] (np.diff's own arithmetic, without its overhead)
    span = rows[1:] - rows[:-1]  # nominal samples spanned by each pair (1, or more if bridged)
    dx = x[1:] - x[:-1]
    dv = v_kept[1:] - v_kept[:-1]

    gap = np.zeros(n_pairs, dtype=bool)
    if timestamps is not None:
        ts_all = _seconds(timestamps).reshape(-1)
        if ts_all.shape != (t_len,):
            raise InputDataError(f"build_regressors: {ts_all.size} timestamps for T={t_len} rows")
        step_all = ts_all[1:] - ts_all[:-1]
        if not (step_all > 0).all():
            bad = int(np.flatnonzero(~(step_all > 0))[0]) + 1
            raise InputDataError(
                f"build_regressors: timestamps must be strictly increasing (row {bad} is not)"
            )
        if max_step_s is not None:
            limit = float(max_step_s)
        else:
            limit = 1.5 * float(np.median(step_all)) if step_all.size else 0.0
        ts_kept = ts_all[rows]
        gap = ts_kept[1:] - ts_kept[:-1] > limit * span
    elif max_step_s is not None:
        raise ConfigError("build_regressors: max_step_s needs timestamps")
    nan = ~(np.isfinite(dx).all(axis=1) & np.isfinite(dv).all(axis=1)) & ~gap
    n_pq = p.shape[1] + q.shape[1]
    if deadband_rel or deadband_kw:
        size = np.abs(x[:, :n_pq])
        d_pq = dx[:, :n_pq]
        with np.errstate(invalid="ignore"):
            level = np.maximum(size[1:], size[:-1])
            small = np.abs(d_pq) < float(deadband_kw) + float(deadband_rel) * level
        np.copyto(d_pq, 0.0, where=small)
    step = np.zeros(n_pairs, dtype=bool)
    if vs is not None and deadband_rel:
        # An upstream step (a tap) is far larger than anything the slack coefficient learns
        # from: regressed on every sample, that coefficient is attenuated by the slack PMU's
        # own noise (to ~0.2 of its true ~1 on the default scenario), so the step would be
        # mostly residual and land on the power steps sharing its row.
        d_v0 = dx[:, n_pq]
        with np.errstate(invalid="ignore"):
            level_v0 = np.maximum(np.abs(x[1:, n_pq]), np.abs(x[:-1, n_pq]))
            step = np.abs(d_v0) > float(deadband_rel) * level_v0
    low = np.zeros(n_pairs, dtype=bool)
    if excitation_threshold_kw is not None:
        thr = float(excitation_threshold_kw)
        with np.errstate(invalid="ignore"):
            low = (np.abs(dx[:, :n_pq]) < thr).all(axis=1) & ~gap & ~nan
    step &= ~(gap | nan | low)
    keep = ~(gap | nan | low | step)
    pair = np.flatnonzero(keep)
    index = rows[pair + 1]
    start = rows[pair]
    contiguous = np.zeros(index.size, dtype=bool)
    if index.size > 1:
        contiguous[1:] = start[1:] == index[:-1]
    valid = np.zeros(t_len, dtype=bool)
    valid[index] = True
    counts = (int(gap.sum()), int(nan.sum()), int(low.sum()), int(step.sum()))
    if any(counts):
        logger.info(
            "build_regressors: %d of %d pairs used; dropped %d at gaps, %d with NaN, "
            "%d without excitation, %d with an upstream voltage step",
            index.size,
            n_pairs,
            *counts,
        )
    every = pair.size == n_pairs  # dx, dv are fresh contiguous arrays: no copy needed
    return Regressors(
        H=dx if every else np.ascontiguousarray(dx[keep]),
        Gamma=dv if every else np.ascontiguousarray(dv[keep]),
        index=index.astype(np.int64),
        valid=valid,
        layout=layout,
        n_dropped_gap=counts[0],
        n_dropped_nan=counts[1],
        n_dropped_no_excitation=counts[2],
        n_dropped_slack_step=counts[3],
        start_index=start.astype(np.int64),
        contiguous=contiguous,
        n_bridged=int(n_bridged),
    )
