"""Recursive least squares with forgetting (RLS-F) and selective forgetting (RLS-SF).

Both estimators track the coefficient matrix ``X`` (features × outputs) of ``γ ≈ h X``
with one covariance factor ``P`` (features × features) shared by every output: all
outputs have the same regressor row ``h``, so ``P`` and the gain are computed once per
sample, whatever the number of outputs (docs/method.md).

RLS-F (forgetting factor ``0 < μ ≤ 1``)::

    e = γ − h X̂,   G = P hᵀ / (μ + h P hᵀ),   X̂ ← X̂ + G e,   P ← (I − G h) P / μ

RLS-SF (selective forgetting, Parkum, Poulsen & Holst 1992)::

    G = P hᵀ / (1 + h P hᵀ),   X̂ ← X̂ + G e,   P̄ = (I − G h) P,
    P ← Σ f(τ_i) u_i u_iᵀ  over the eigenpairs (τ_i, u_i) of P̄,
    f(τ) = τ if τ > τ_max else τ_min + (1 − τ_min/τ_max) τ

Implementation notes
--------------------
* The covariance downdate is written ``P − u uᵀ`` with ``u = P hᵀ / sqrt(s)``, which
  keeps ``P`` exactly symmetric in floating point.
* ``P̄ ≼ P`` (a rank-one downdate never increases an eigenvalue), so once every
  eigenvalue of ``P`` is at most ``τ_max`` every eigenvalue of ``P̄`` is too, and the
  selective-forgetting map is its affine branch for all of them:
  ``Σ f(τ_i) u_i u_iᵀ = (1 − τ_min/τ_max) P̄ + τ_min I`` exactly. The eigendecomposition
  is therefore only computed while some eigenvalue exceeds ``τ_max`` (a covariance
  started above the bound); ``f`` is continuous at ``τ_max``, so rounding at the bound
  is harmless. The affine map also keeps every eigenvalue at least ``τ_min``.
* The eigenvalue bounds apply to the covariance of the *scaled* features
  ``h / feature_scale`` so that ``τ_min, τ_max`` do not depend on the units
  (kW, kvar, pu) of the regressors. ``coef`` and ``covariance`` are always reported in
  the original units.
* RLS-F winds up (``P`` grows like ``μ⁻ᵏ``) without excitation, as the paper says; to
  keep it finite, the division by ``μ`` is skipped while the trace of the scaled
  covariance would exceed ``covariance_limit``. Every 10 000 updates ``P`` is checked
  with a Cholesky factorisation and, if rounding made it indefinite, repaired by
  clipping its eigenvalues (logged, counted in ``n_repairs``).

Noise variance and intervals
----------------------------
For a sample ``(h, γ)`` the a-priori residual ``e = γ − h X̂`` of output ``i`` has
variance ``σ²_i (1 + h P⁻ hᵀ)``, where ``P⁻`` is the covariance factor before the
update (``P/μ`` for RLS-F, ``P`` for RLS-SF): the noise plus the estimation error of
``X̂``. Dividing ``e²`` by that factor gives an unbiased sample of ``σ²_i`` (for RLS-F
with ``μ = 1`` these are the classical recursive residuals, i.i.d. ``N(0, σ²)`` on data
that follow the model). ``σ²_i`` is the mean of the last ``noise_window`` such samples;
until the window is full the missing samples count as the ``initial_noise_variance``
when one is given (e.g. from the LS seed), otherwise the mean of those collected is
used. Using the raw ``e²`` instead would overestimate ``σ²`` by the factor
``1 + h P hᵀ``, large just after a seed on few samples. The half-width of the
interval is ``z·sqrt(σ²_i P_jj)``.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Mapping
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense._options import check_choice, reject_unknown
from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation.intervals import half_width as _half_width
from voltsense.estimation.intervals import z_score

__all__ = [
    "DEFAULT_FORGETTING",
    "DEFAULT_TAU_MAX",
    "DEFAULT_TAU_MIN",
    "Method",
    "RecursiveLeastSquares",
    "load_kernel",
]

logger = logging.getLogger(__name__)

Method = Literal["sf", "f"]

#: RLS-F forgetting factor: a memory of about 1/(1 − μ) = 200 samples.
DEFAULT_FORGETTING = 0.995
#: RLS-SF lower eigenvalue bound [scaled units]: in a well-excited direction the
#: covariance settles near sqrt(τ_min), a memory of about 1/sqrt(τ_min) ≈ 300 samples.
DEFAULT_TAU_MIN = 1e-5
#: RLS-SF upper eigenvalue bound [scaled units]: no direction is ever less certain than
#: one sample of typical (unit-RMS) excitation would make it.
DEFAULT_TAU_MAX = 1.0
#: Initial scaled covariance of RLS-F without a seed (a weak prior: ridge 1e-3).
DEFAULT_INITIAL_COVARIANCE_F = 1e3
#: RLS-F stops forgetting while the trace of the scaled covariance would exceed this.
DEFAULT_COVARIANCE_LIMIT = 1e8

#: The block update's kernel: ``"numba"`` (compiled, :mod:`voltsense.estimation._rls_kernel`;
#: the default) or ``"numpy"`` (the reference the tests compare against). Read from the
#: environment variable ``VOLTSENSE_RLS_KERNEL`` at import; an estimator's ``_kernel``
#: attribute, when set, takes precedence (tests run both side by side).
KERNEL: Literal["numba", "numpy"] = "numba"
_kernel_env = os.environ.get("VOLTSENSE_RLS_KERNEL", "").strip().lower()
if _kernel_env == "numpy":
    KERNEL = "numpy"
elif _kernel_env not in ("", "numba"):
    logger.warning(
        "VOLTSENSE_RLS_KERNEL=%r is neither 'numba' nor 'numpy'; using 'numba'", _kernel_env
    )
_compiled_kernel: Any = None
_compiled_failed = False


#: Attempts to load the compiled kernel, and the pause between them [s]: a process that
#: finds the disk cache half-rewritten by another one tries again before it falls back.
_LOAD_ATTEMPTS = 3
_LOAD_RETRY_S = 0.25


def _compiled() -> Any:
    """The compiled kernel module, imported on the first update that uses it (importing
    numba costs ~0.4 s, which a process that never updates an estimator does not pay);
    ``None``, logged once, when numba cannot be imported or the kernel cannot be compiled
    (the numpy kernel is used then)."""
    global _compiled_kernel, _compiled_failed
    if _compiled_kernel is None and not _compiled_failed:
        for attempt in range(1, _LOAD_ATTEMPTS + 1):
            try:
                from voltsense.estimation import _rls_kernel

                _warm_up(_rls_kernel)
            except Exception as exc:  # any failure of numba: fall back, do not crash
                if attempt < _LOAD_ATTEMPTS:
                    # e.g. another process rewriting the disk cache at this moment
                    logger.info("RLS: loading the numba kernel failed (%s); retrying", exc)
                    time.sleep(_LOAD_RETRY_S)
                    continue
                _compiled_failed = True
                logger.warning("RLS: numba kernel unavailable (%s); using the numpy kernel", exc)
                return None
            _compiled_kernel = _rls_kernel
            break
    return _compiled_kernel


def load_kernel() -> bool:
    """Load (or compile) the compiled kernel now, if it is the one selected; ``True`` when
    it is ready. A loop calls this when it is built, so that its first cycle does not pay
    the 0.3–3 s of importing numba and loading or compiling the kernel (docs/performance.md,
    fourth round). Safe to call more than once; a failure falls back to numpy, logged once."""
    return KERNEL == "numba" and _compiled() is not None


def _warm_up(kernel: Any) -> None:
    """Compile (or load from the disk cache) the kernel's functions for the argument types
    :meth:`RecursiveLeastSquares._run_numba` passes, on a one-feature, one-output row: a
    failure to compile or to write the cache shows here, inside :func:`_compiled`'s
    fallback, not in the middle of an update."""
    one = np.ones((1, 1))
    res, innov = np.full((1, 1), np.nan), np.full(1, np.nan)
    kernel.run_rows(
        one, one.copy(), np.ones(1, dtype=np.bool_), 0, -2, np.zeros((1, 1)), one.copy(),
        one.copy(), np.zeros(1), False, True, 1.0, 0.0, 1.0, 0.0, 1e8, 0.0, 0.0, 1.0,
        res, innov, np.empty((5, 1)),
    )  # fmt: skip
    kernel.push_noise(res, innov, np.zeros((2, 1)), np.zeros(1), 0, 0)


def _c_array(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """``a`` if it is a writable, C-contiguous float64 array, else such a copy of it."""
    if a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=np.float64, order="C")


_CHECK_EVERY = 10_000
_STATE_FORMAT = "voltsense.estimation.RecursiveLeastSquares"
_STATE_VERSION = 1
_OPTIONS = (
    "method",
    "forgetting",
    "tau_min",
    "tau_max",
    "initial_coef",
    "initial_covariance",
    "initial_noise_variance",
    "noise_window",
    "feature_scale",
    "covariance_limit",
    "drift",
    "residual_correlation",
    "model_error",
)


class _Workspace:
    """The state ``B = [X̂ | P | Q]`` of :meth:`RecursiveLeastSquares._run` and its scratch.

    ``x``, ``p``, ``q`` are views on ``big`` and become the estimator's ``_x``, ``_p``,
    ``_q``: an update works on them in place, without copying the state in and out and
    allocating the scratch on every call (issue 13). ``key`` holds the settings the
    affine map of RLS-SF (``scale``, ``shift``) was built with.
    """

    def __init__(
        self, x: NDArray[np.float64], p: NDArray[np.float64], q: NDArray[np.float64], key: Any
    ) -> None:
        n, m = x.shape
        width = m + 2 * n
        self.key = key
        self.big = np.empty((n, width))
        self.big[:, :m] = x
        self.big[:, m : m + n] = p
        self.big[:, m + n :] = q
        self.x, self.p, self.q = self.big[:, :m], self.big[:, m : m + n], self.big[:, m + n :]
        flat = self.big.reshape(-1)
        self.diag = flat[m :: width + 1][:n]  # P's diagonal (a view)
        self.q_diag = flat[m + n :: width + 1][:n]
        method, tau_min, tau_max, drift = key
        keep = 1.0 - tau_min / tau_max if method != "f" else 1.0
        self.scale = np.ones((n, width))
        self.scale[:, m : m + n] = keep
        self.shift = np.zeros((n, width))
        if method != "f":
            self.shift.reshape(-1)[m :: width + 1][:n] = tau_min
            self.shift.reshape(-1)[m + n :: width + 1][:n] = drift * tau_min
        # buf = [h X̂ | k | w | u | g]; [k; w] and [w; u; g] are views on it.
        buf = np.empty(m + 4 * n)
        self.v = buf[: m + 2 * n]
        self.hx, self.k = buf[:m], buf[m : m + n]
        self.w, self.u = buf[m + n : m + 2 * n], buf[m + 2 * n : m + 3 * n]
        self.gain = buf[m + 3 * n :]
        self.k_and_w = buf[m : m + 2 * n].reshape(2, n)
        self.left = buf[m + n :].reshape(3, n).T  # (n, 3): columns w, u, g
        self.right = np.zeros((3, width))  # [[0, 0, −g], [0, −u, 0], [e, 0, a]]
        self.minus_g = self.right[0, m + n :]
        self.minus_u = self.right[1, m : m + n]
        self.e_part, self.a_part = self.right[2, :m], self.right[2, m + n :]
        self.quad = np.empty(2)  # [h P hᵀ, h Q hᵀ]
        self.step = np.empty((n, width))
        self.prev_gain = np.empty(n)


class RecursiveLeastSquares:
    """Online estimator of ``X`` in ``γ ≈ h X`` (RLS-F or RLS-SF) with intervals.

    Parameters
    ----------
    n_features : int
        Length of a regressor row ``h``.
    n_outputs : int
        Length of an output row ``γ``.
    method : {"sf", "f"}, default "sf"
        ``"sf"``: selective forgetting (bounded covariance); ``"f"``: exponential
        forgetting.
    forgetting : float, optional
        RLS-F forgetting factor ``0 < μ ≤ 1`` (default 0.995). Only for ``method="f"``.
    tau_min, tau_max : float, optional
        RLS-SF eigenvalue bounds ``0 < τ_min < τ_max`` of the scaled covariance
        (defaults 1e-5 and 1.0). Only for ``method="sf"``.
    initial_coef : array_like, shape (n_features, n_outputs), optional
        Starting coefficients (default zeros), in the original units.
    initial_covariance : array_like, shape (n_features, n_features), optional
        Starting covariance factor (symmetric positive semi-definite), in the original
        units. Default: ``τ_max`` (SF) or ``1e3`` (F) times the identity in scaled units.
    initial_noise_variance : float or array_like of shape (n_outputs,), optional
        Prior noise variance (e.g. the LS seed's), used until ``noise_window`` residuals
        have been collected.
    noise_window : int, default 300
        Number of recent a-priori residuals the noise variance is estimated from.
    feature_scale : array_like, shape (n_features,), optional
        Positive typical magnitude of each feature (e.g. the RMS of its differences);
        the estimator works on ``h / feature_scale``. Default ones.
    covariance_limit : float, default 1e8
        RLS-F only: bound on the trace of the scaled covariance beyond which the
        division by ``μ`` is skipped (anti-overflow guard; windup stays visible).
    drift : float, default 0
        Random-walk allowance of the true coefficients in the estimate's covariance
        (:attr:`estimate_covariance`), per sample, as a share of the forgetting the
        estimator applies (``τ_min`` per sample in scaled units for RLS-SF, ``(1/μ − 1) P``
        for RLS-F): 0 counts the noise alone, 1 makes the covariance equal ``P`` (the
        Kalman-filter view of forgetting). The coefficients do move with the operating
        point, so a small share keeps the intervals calibrated (docs/estimation.md).
    residual_correlation : float, default 0
        Lag-1 autocorrelation ``ρ`` of the noise of consecutive rows, in ``[−0.5, 0.5]``
        (first differences of white sensor noise: −0.5). The estimate's covariance then
        carries the cross term of consecutive noises exactly (see :meth:`update`'s
        ``contiguous``), which the white-noise formula gets wrong in both directions.
    model_error : float, default 0
        Relative error ``ε`` of the linear model itself, in ``[0, 1)``: each half-width
        becomes ``z·sqrt(σ²_i Q_jj + (ε·X̂_ji)²)`` (:meth:`half_width`), as for
        :class:`~voltsense.estimation.bias_compensation.BiasCompensatedLS`. It covers what
        no noise model counts: the coefficients' change with the operating point faster
        than the memory follows, and the errors-in-variables attenuation of the
        best-excited coefficients (docs/estimation.md, "Calibration: choosing the interval
        defaults"). :attr:`estimate_covariance` does not include it.

    Raises
    ------
    ConfigError
        Bad or unknown options, or options of the other method.
    """

    def __init__(
        self,
        n_features: int,
        n_outputs: int,
        *,
        method: Method = "sf",
        forgetting: float | None = None,
        tau_min: float | None = None,
        tau_max: float | None = None,
        initial_coef: ArrayLike | None = None,
        initial_covariance: ArrayLike | None = None,
        initial_noise_variance: float | ArrayLike | None = None,
        noise_window: int = 300,
        feature_scale: ArrayLike | None = None,
        covariance_limit: float = DEFAULT_COVARIANCE_LIMIT,
        drift: float = 0.0,
        residual_correlation: float = 0.0,
        model_error: float = 0.0,
        **unknown: Any,
    ) -> None:
        where = "RecursiveLeastSquares"
        if unknown:
            reject_unknown(where, unknown, _OPTIONS)
        check_choice(where, "method", method, ["sf", "f"])
        problems: list[str] = []
        n = int(n_features)
        m = int(n_outputs)
        if n < 1 or m < 1:
            raise ConfigError(
                f"{where}: n_features={n_features} and n_outputs={n_outputs} must be >= 1"
            )
        if method == "sf":
            if forgetting is not None:
                problems.append(
                    f"{where}: forgetting applies to method='f' only; "
                    "method='sf' uses tau_min/tau_max"
                )
            t_min = DEFAULT_TAU_MIN if tau_min is None else float(tau_min)
            t_max = DEFAULT_TAU_MAX if tau_max is None else float(tau_max)
            if not (0.0 < t_min < t_max < math.inf):
                problems.append(
                    f"{where}: need 0 < tau_min < tau_max < inf, "
                    f"got tau_min={t_min}, tau_max={t_max}"
                )
            mu = 1.0
        else:
            if tau_min is not None or tau_max is not None:
                problems.append(
                    f"{where}: tau_min/tau_max apply to method='sf' only; "
                    "method='f' uses forgetting"
                )
            mu = DEFAULT_FORGETTING if forgetting is None else float(forgetting)
            if not 0.0 < mu <= 1.0:
                problems.append(
                    f"{where}: forgetting={forgetting} must satisfy 0 < forgetting <= 1"
                )
            t_min, t_max = math.nan, math.nan
        window = int(noise_window)
        if window < 1 or window != noise_window:
            problems.append(f"{where}: noise_window={noise_window!r} must be an integer >= 1")
        limit = float(covariance_limit)
        if not limit > 0.0:
            problems.append(f"{where}: covariance_limit={covariance_limit} must be > 0")
        drift_share = float(drift)
        if not (math.isfinite(drift_share) and drift_share >= 0.0):
            problems.append(f"{where}: drift={drift!r} must be a finite number >= 0")
        eps = float(model_error)
        if not (math.isfinite(eps) and 0.0 <= eps < 1.0):
            problems.append(f"{where}: model_error={model_error!r} must lie in [0, 1)")
        rho = float(residual_correlation)
        if not (math.isfinite(rho) and -0.5 <= rho <= 0.5):
            problems.append(
                f"{where}: residual_correlation={residual_correlation!r} must lie in [-0.5, 0.5]"
            )

        d = np.ones(n) if feature_scale is None else np.asarray(feature_scale, dtype=float).copy()
        if d.shape != (n,) or not np.all(np.isfinite(d)) or np.any(d <= 0):
            problems.append(f"{where}: feature_scale must be {n} positive finite numbers")
            d = np.ones(n)
        x = np.zeros((n, m)) if initial_coef is None else np.asarray(initial_coef, dtype=float)
        if x.shape != (n, m) or not np.all(np.isfinite(x)):
            problems.append(
                f"{where}: initial_coef must be finite with shape ({n}, {m}), got {np.shape(x)}"
            )
            x = np.zeros((n, m))
        s2_init: NDArray[np.float64] | None = None
        if initial_noise_variance is not None:
            s2_init = np.broadcast_to(np.asarray(initial_noise_variance, dtype=float), (m,)).copy()
            if not np.all(np.isfinite(s2_init)) or np.any(s2_init < 0):
                problems.append(f"{where}: initial_noise_variance must be finite and >= 0")
                s2_init = None
        if initial_covariance is None:
            p = np.eye(n) * (t_max if method == "sf" else DEFAULT_INITIAL_COVARIANCE_F)
        else:
            p0 = np.asarray(initial_covariance, dtype=float)
            if p0.shape != (n, n) or not np.all(np.isfinite(p0)):
                problems.append(
                    f"{where}: initial_covariance must be finite with shape ({n}, {n}), "
                    f"got {np.shape(p0)}"
                )
                p = np.eye(n)
            else:
                asym = float(np.max(np.abs(p0 - p0.T), initial=0.0))
                if asym > 1e-8 * float(np.max(np.abs(p0), initial=0.0)):
                    problems.append(f"{where}: initial_covariance is not symmetric")
                p = 0.5 * (p0 + p0.T) * np.outer(d, d)
                w = np.linalg.eigvalsh(p)
                if w[0] < -1e-10 * max(float(w[-1]), 0.0) or w[-1] <= 0:
                    problems.append(f"{where}: initial_covariance is not positive semi-definite")
        if problems:
            raise ConfigError(problems)

        self.method: Method = method
        self.n_features = n
        self.n_outputs = m
        self.forgetting = mu
        self.tau_min = t_min
        self.tau_max = t_max
        self.noise_window = window
        self.covariance_limit = limit
        self.drift = drift_share
        self.residual_correlation = rho
        self.model_error = eps
        self._g_prev: NDArray[np.float64] | None = None  # last gain (scaled), for the MA(1) term
        self._d = d
        self._x = np.ascontiguousarray(x * d[:, None])
        self._p = np.ascontiguousarray(p)
        self._q = self._p.copy()  # exact covariance of the estimate / σ² (scaled)
        self._buf = np.zeros((window, m))
        self._buf_sum = np.zeros(m)
        self._buf_pos = 0
        self._buf_filled = 0
        self._s2_init = s2_init
        self.n_updates = 0
        self.n_skipped = 0
        self.n_repairs = 0
        self.n_limited = 0
        self._since_check = 0
        self._fast = method == "sf" and self._max_eig() <= t_max * (1.0 + 1e-12)
        self._work: _Workspace | None = None

    # ------------------------------------------------------------------ properties
    @property
    def coef(self) -> NDArray[np.float64]:
        """Current coefficients ``X̂``, shape (n_features, n_outputs) (a copy)."""
        return self._x / self._d[:, None]

    @property
    def covariance(self) -> NDArray[np.float64]:
        """Current covariance factor ``P`` in original units, (n_features, n_features)."""
        return self._p / np.outer(self._d, self._d)

    @property
    def estimate_covariance(self) -> NDArray[np.float64]:
        """Covariance of the estimate divided by ``σ²_i``, in original units.

        Propagated exactly through the estimator's own gains (the Joseph form
        ``Q ← (I − G h) Q (I − G h)ᵀ + G Gᵀ``, started at the seed's ``(HᵀH)⁻¹``), so it is
        right under forgetting, where ``P`` is not: with forgetting factor ``μ`` in steady
        state ``σ² P`` overstates the variance by about ``1 + μ`` (docs/estimation.md).
        """
        return self._q / np.outer(self._d, self._d)

    def set_estimate_covariance(
        self, covariance: ArrayLike, *, last_gain: ArrayLike | None = None
    ) -> None:
        """Start :attr:`estimate_covariance` at ``covariance`` (original units), e.g. the LS
        seed's ``(HᵀH)⁻¹`` when the estimator's own ``P₀`` was clipped into bounds.

        ``last_gain`` (original units): ``Cov(X̃, n_last)/σ²`` of the seed, for the
        residual-correlation term of the next row (the LS seed's ``(HᵀH)⁻¹ h_lastᵀ``).
        """
        c = np.asarray(covariance, dtype=float)
        if c.shape != (self.n_features, self.n_features) or not np.all(np.isfinite(c)):
            raise ConfigError(
                f"set_estimate_covariance: need a finite ({self.n_features}, "
                f"{self.n_features}) matrix, got {c.shape}"
            )
        self._q = np.ascontiguousarray(0.5 * (c + c.T) * np.outer(self._d, self._d))
        self._g_prev = None if last_gain is None else np.asarray(last_gain, float) * self._d

    @property
    def scaled_covariance(self) -> NDArray[np.float64]:
        """The covariance of the scaled features, whose eigenvalues RLS-SF bounds."""
        return self._p.copy()

    @property
    def feature_scale(self) -> NDArray[np.float64]:
        """The feature scale the estimator works with (a copy)."""
        return self._d.copy()

    @property
    def noise_variance(self) -> NDArray[np.float64]:
        """Noise variance ``σ²_i`` of each output from the recent a-priori residuals.

        NaN before any residual was collected when no initial value was given.
        """
        window, filled = self.noise_window, self._buf_filled
        if filled >= window:
            return self._buf_sum / window
        if self._s2_init is not None:
            return (self._buf_sum + (window - filled) * self._s2_init) / window
        if filled > 0:
            return self._buf_sum / filled
        return np.full(self.n_outputs, np.nan)

    @property
    def n_noise_samples(self) -> int:
        """Number of residuals the noise variance is currently estimated from."""
        return self._buf_filled

    def half_width(self, confidence: float = 0.99) -> NDArray[np.float64]:
        """Interval half-widths ``z·sqrt(σ²_i Q_jj + (ε·X̂_ji)²)``, shape (n_features,
        n_outputs).

        ``Q`` is :attr:`estimate_covariance`, the exact covariance of the estimate under
        the noise model; ``ε`` the ``model_error``.
        """
        diag = np.diag(self._q) / self._d**2
        hw = _half_width(diag, self.noise_variance, confidence=confidence)
        if self.model_error > 0.0:
            hw = np.hypot(hw, z_score(confidence) * self.model_error * self.coef)
        return hw

    def predict(self, h: ArrayLike) -> NDArray[np.float64]:
        """Predicted outputs ``h X̂`` for rows ``h`` of shape (n_features,) or (m, n_features)."""
        return np.asarray(h, dtype=float) @ self.coef

    def scaled_eigenvalues(self) -> NDArray[np.float64]:
        """Eigenvalues of the scaled covariance, ascending (RLS-SF keeps them in bounds)."""
        return cast(NDArray[np.float64], np.linalg.eigvalsh(self._p))

    # ------------------------------------------------------------------ updating
    def update(
        self, h: ArrayLike, gamma: ArrayLike, *, contiguous: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        """Process one sample or a block of samples, in order.

        Parameters
        ----------
        h : array_like, shape (n_features,) or (m, n_features)
            Regressor row(s).
        gamma : array_like, shape (n_outputs,) or (m, n_outputs)
            Output row(s).
        contiguous : array_like of bool, shape () or (m,), optional
            Whether each row's noise follows the previous row's (the difference chain is
            unbroken), for the ``residual_correlation`` term; default True for every row.

        Returns
        -------
        numpy.ndarray, shape (n_outputs,) or (m, n_outputs)
            The a-priori residuals ``γ − h X̂`` (NaN for skipped rows).

        Notes
        -----
        Rows with a NaN or infinite value in ``h`` or ``γ`` are skipped (counted in
        ``n_skipped``); they never change the state.
        """
        h_arr = np.asarray(h, dtype=float)
        g_arr = np.asarray(gamma, dtype=float)
        single = h_arr.ndim == 1
        hb = h_arr.reshape(1, -1) if single else h_arr
        if hb.ndim != 2 or hb.shape[1] != self.n_features:
            raise InputDataError(
                f"RecursiveLeastSquares.update: h must have shape ({self.n_features},) or "
                f"(m, {self.n_features}), got {h_arr.shape}"
            )
        if g_arr.size != hb.shape[0] * self.n_outputs:
            raise InputDataError(
                f"RecursiveLeastSquares.update: gamma must have shape ({self.n_outputs},) or "
                f"({hb.shape[0]}, {self.n_outputs}) to match h, got {g_arr.shape}"
            )
        gb = g_arr.reshape(hb.shape[0], self.n_outputs)
        if contiguous is None:
            cont = np.ones(hb.shape[0], dtype=bool)
        else:
            cont = np.asarray(contiguous, dtype=bool)
            if cont.shape != (hb.shape[0],):
                cont = np.broadcast_to(cont, (hb.shape[0],))
        if single:
            return self._run(hb / self._d, gb, cont, carry=True)[0]
        return self._run(hb / self._d, gb, cont)

    def _workspace(self) -> _Workspace:
        """The update's workspace, rebuilt when the state arrays were replaced (a copy, a
        restored state, a new estimate covariance) or the settings changed."""
        key = (self.method, self.tau_min, self.tau_max, self.drift)
        ws: _Workspace | None = getattr(self, "_work", None)  # absent in old pickles
        if (
            ws is None
            or ws.key != key
            or not (ws.x is self._x and ws.p is self._p and ws.q is self._q)
        ):
            ws = self._work = _Workspace(self._x, self._p, self._q, key)
            self._x, self._p, self._q = ws.x, ws.p, ws.q
        return ws

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_work"] = None  # views and scratch: rebuilt on the next update
        return state

    def _run(
        self,
        hs: NDArray[np.float64],
        g: NDArray[np.float64],
        cont: NDArray[np.bool_],
        *,
        carry: bool = False,
    ) -> NDArray[np.float64]:
        """Process the (scaled) rows ``hs`` in order; the a-priori residuals (NaN: skipped).

        The compiled kernel (:mod:`voltsense.estimation._rls_kernel`) when :data:`KERNEL`
        (or the estimator's ``_kernel``) is ``"numba"`` and the update is its fast path
        (RLS-F, or RLS-SF once every eigenvalue is within ``τ_max``); otherwise the numpy
        kernel :meth:`_run_numpy`, the reference.
        """
        choice = getattr(self, "_kernel", None) or KERNEL
        if choice == "numba" and (self.method == "f" or self._fast):
            kernel = _compiled()
            if kernel is not None:
                return self._run_numba(kernel, hs, g, cont, carry=carry)
        return self._run_numpy(hs, g, cont, carry=carry)

    def _run_numba(
        self,
        kernel: Any,
        hs: NDArray[np.float64],
        g: NDArray[np.float64],
        cont: NDArray[np.bool_],
        *,
        carry: bool = False,
    ) -> NDArray[np.float64]:
        """:meth:`_run_numpy`'s arithmetic in the compiled kernel (rounding-level equal)."""
        rows = hs.shape[0]
        m, n = self.n_outputs, self.n_features
        res = np.full((rows, m), np.nan)
        if rows == 0:
            return res
        if getattr(self, "_work", None) is not None:
            # leave the numpy kernel's workspace (views on one array): own contiguous arrays
            self._x, self._p, self._q = self._x.copy(), self._p.copy(), self._q.copy()
            self._work = None
        # the state as the one specialisation compiled in _warm_up takes it (a state put in
        # by hand may be a view or read-only: numba would compile another one, or fail)
        self._x, self._p, self._q = _c_array(self._x), _c_array(self._p), _c_array(self._q)
        self._buf, self._buf_sum = _c_array(self._buf), _c_array(self._buf_sum)
        # fresh, writable, C-contiguous arguments: one compiled specialisation for every call
        gb = np.array(g, dtype=np.float64, order="C")
        cb = np.array(cont, dtype=np.bool_)
        innov = np.full(rows, np.nan)
        scratch = np.empty((5, n))
        g_prev = np.zeros(n) if self._g_prev is None else np.array(self._g_prev, dtype=float)
        has_prev = self._g_prev is not None
        is_f = self.method == "f"
        mu = self.forgetting
        keep = 1.0 - self.tau_min / self.tau_max if not is_f else 1.0
        q_shift = self.drift * self.tau_min if not is_f else 0.0
        drift_f = self.drift * (1.0 / mu - 1.0) if is_f else 0.0
        p = self._p
        trace = float(p.reshape(-1)[:: n + 1].sum()) if is_f else 0.0
        start, previous = 0, (-1 if carry else -2)
        n_bad = 0
        while True:
            stop, bad, has_prev, limited, trace = kernel.run_rows(
                hs, gb, cb, start, previous, self._x, p, self._q, g_prev, has_prev,
                is_f, mu, self.tau_min, keep, q_shift, self.covariance_limit,
                self.residual_correlation, drift_f, trace, res, innov, scratch,
            )  # fmt: skip
            n_bad += bad
            self.n_limited += limited
            if stop >= rows:
                break
            self._repair("non-positive innovation factor")
            self.n_skipped += 1
            trace = float(p.reshape(-1)[:: n + 1].sum())
            start, previous = stop + 1, -2
        if n_bad:
            self.n_skipped += n_bad
            logger.debug("RLS: skipped %d rows with NaN/inf", n_bad)
        self._g_prev = g_prev if has_prev else None
        used, all_used = self._count_used(innov, carry)
        self._buf_pos, self._buf_filled = kernel.push_noise(
            res, innov, self._buf, self._buf_sum, self._buf_pos, self._buf_filled
        )
        self._check_now_and_then(rows if all_used else int(used.sum()))
        return res

    def _run_numpy(
        self,
        hs: NDArray[np.float64],
        g: NDArray[np.float64],
        cont: NDArray[np.bool_],
        *,
        carry: bool = False,
    ) -> NDArray[np.float64]:
        """Process the (scaled) rows ``hs`` in order with numpy: the reference kernel.

        ``carry``: the first row's MA(1) cross term follows the last update's gain when
        ``cont[0]`` (a single row); a block starts its chain afresh.

        The per-row cost is the number of numpy calls (issue 13), so ``X̂``, ``P`` and ``Q``
        are worked on side by side in one array ``B = [X̂ | P | Q]`` (features ×
        (outputs + 2 features)): one vector-matrix product gives ``h X̂``, ``hᵀP = (P h)ᵀ``
        (``P`` is exactly symmetric) and ``w = hᵀQ``; one product gives ``h P hᵀ`` and
        ``h Q hᵀ``; and one rank-3 product updates all three,

            B ← B + [w, u, g] [[0, 0, −g], [0, −u, 0], [e, 0, a]]

        that is ``X̂ + g eᵀ``, ``P − u uᵀ`` (``u = P h / √s``: exactly symmetric) and
        ``Q − w gᵀ + g aᵀ`` with ``a = (1 + h Q hᵀ) g − w``: the Joseph form
        ``Q − g wᵀ − w gᵀ + (1 + h Q hᵀ) g gᵀ``. With ``residual_correlation`` the MA(1)
        term ``c̃ gᵀ + g c̃ᵀ`` enters as ``a + c̃`` and ``w − c̃``. RLS-SF's affine map and
        the drift allowance are one multiply and one add on ``B`` (× 1 and + 0 on the
        other entries, exact).
        """
        rows = hs.shape[0]
        res = np.full((rows, self.n_outputs), np.nan)
        if rows == 0:
            return res
        if np.isfinite(hs).all() and np.isfinite(g).all():
            order: Any = range(rows)
        else:
            good = np.isfinite(hs).all(axis=1) & np.isfinite(g).all(axis=1)
            n_bad = int(rows - good.sum())
            self.n_skipped += n_bad
            logger.debug("RLS: skipped %d rows with NaN/inf", n_bad)
            order = np.flatnonzero(good).tolist()
        innov = np.full(rows, np.nan)  # innovation factor s of each used row
        ws = self._workspace()
        big, p, q = ws.big, ws.p, ws.q
        diag, q_diag = ws.diag, ws.q_diag
        sqrt, isfinite = math.sqrt, math.isfinite
        dot, multiply, subtract, add, negative = (
            np.dot,
            np.multiply,
            np.subtract,
            np.add,
            np.negative,
        )
        is_f = self.method == "f"
        mu = self.forgetting
        inv_mu = 1.0 / mu
        tau_min = self.tau_min
        limit = self.covariance_limit
        rho = self.residual_correlation
        drift = self.drift
        drift_f = drift * (1.0 / mu - 1.0) if is_f else 0.0
        s_add = mu if is_f else 1.0
        scale, shift = ws.scale, ws.shift
        v, hx, k, w, u, gain = ws.v, ws.hx, ws.k, ws.w, ws.u, ws.gain
        k_and_w, left, right, step = ws.k_and_w, ws.left, ws.right, ws.step
        minus_g, minus_u, e_part, a_part = ws.minus_g, ws.minus_u, ws.e_part, ws.a_part
        quad, prev_gain = ws.quad, ws.prev_gain
        trace = float(diag.sum()) if is_f else 0.0  # RLS-F: tracked exactly enough for the guard
        previous = -1 if carry else -2
        g_prev = self._g_prev
        chained = cont.tolist()
        for i in order:
            if not chained[i] or i != previous + 1:
                g_prev = None  # chain broken (or a row skipped): no noise cross term
            previous = i
            hr = hs[i]
            if rho and g_prev is gain:  # the gain buffer is about to be overwritten
                prev_gain[...] = gain
                g_prev = prev_gain
            dot(hr, big, out=v)
            dot(k_and_w, hr, out=quad)
            hph, hqh = quad.tolist()
            s = hph + s_add
            if not (s > 0.0 and isfinite(s)):
                self._g_prev = None if g_prev is None else g_prev.copy()
                self._repair("non-positive innovation factor")
                self.n_skipped += 1
                previous = -2
                trace = float(diag.sum())
                continue
            subtract(g[i], hx, out=e_part)
            res[i] = e_part
            inv_s = 1.0 / s
            multiply(k, inv_s, out=gain)
            multiply(k, 1.0 / sqrt(s), out=u)
            negative(gain, out=minus_g)
            negative(u, out=minus_u)
            multiply(gain, hqh + 1.0, out=a_part)
            subtract(a_part, w, out=a_part)
            var = 1.0 + hqh
            if rho and g_prev is not None:
                c = rho * g_prev  # Cov(X̃_{t−1}, n_t)/σ² = ρ g_{t−1}: in e_t and X̃_t
                hc = float(dot(hr, c))
                var -= 2.0 * hc
                cross = c - gain * hc  # (I − g hᵀ) c
                add(a_part, cross, out=a_part)
                subtract(w, cross, out=w)
            g_prev = gain
            innov[i] = max(var, 1e-12)
            if drift and is_f:
                q += drift_f * p
            dot(left, right, out=step)
            add(big, step, out=big)
            if is_f:
                trace -= float(dot(u, u))
                if trace * inv_mu <= limit:
                    p *= inv_mu
                    trace *= inv_mu
                else:
                    self.n_limited += 1
            elif self._fast:
                multiply(big, scale, out=big)
                add(big, shift, out=big)
            else:
                if drift:
                    q_diag += drift * tau_min
                self._selective_forgetting_exact()
        self._g_prev = None if g_prev is None else g_prev.copy()
        used, all_used = self._count_used(innov, carry)
        # Standardised squared residuals e² / (1 + h Q⁻ hᵀ), Q⁻ the estimate's covariance.
        if all_used:
            self._push_noise(res**2 / innov[:, None])
        else:
            self._push_noise(res[used] ** 2 / innov[used][:, None])
        self._check_now_and_then(rows if all_used else int(used.sum()))
        return res

    def _count_used(
        self, innov: NDArray[np.float64], carry: bool
    ) -> tuple[NDArray[np.bool_], bool]:
        """Both kernels' bookkeeping after a block: the rows used (finite innovation factor),
        whether all were, ``n_updates``; a skipped single row breaks the MA(1) chain."""
        used = np.isfinite(innov)
        all_used = bool(used.all())
        if carry and not all_used:
            self._g_prev = None  # a single row skipped: the next one starts a new chain
        self.n_updates += innov.shape[0] if all_used else int(used.sum())
        return used, all_used

    def _check_now_and_then(self, n_used: int) -> None:
        """The positive-definiteness check, every :data:`_CHECK_EVERY` rows used."""
        self._since_check += n_used
        if self._since_check >= _CHECK_EVERY:
            self._since_check = 0
            self._check_positive_definite()

    def _selective_forgetting_exact(self) -> None:
        """Apply the SF eigenvalue map through an eigendecomposition of ``P̄`` (in place)."""
        w, v = np.linalg.eigh(self._p)
        f = np.where(w > self.tau_max, w, self.tau_min + (1.0 - self.tau_min / self.tau_max) * w)
        new = (v * f) @ v.T
        self._p[...] = 0.5 * (new + new.T)
        if float(f.max()) <= self.tau_max * (1.0 + 1e-12):
            self._fast = True

    def _push_noise(self, w2: NDArray[np.float64]) -> None:
        k = w2.shape[0]
        if k == 0:
            return
        window = self.noise_window
        if k >= window:
            self._buf[...] = w2[-window:]
            self._buf_pos = 0
            self._buf_filled = window
            self._buf_sum = self._buf.sum(axis=0)
            return
        pos = self._buf_pos
        end = pos + k
        if end <= window:
            self._buf_sum += w2.sum(axis=0) - self._buf[pos:end].sum(axis=0)
            self._buf[pos:end] = w2
        else:
            first = window - pos
            self._buf[pos:] = w2[:first]
            self._buf[: k - first] = w2[first:]
            self._buf_sum = self._buf.sum(axis=0)
        self._buf_pos = end % window
        self._buf_filled = min(window, self._buf_filled + k)
        if self._buf_pos == 0:  # once per window: remove the running sum's rounding drift
            self._buf_sum = self._buf.sum(axis=0)

    def _max_eig(self) -> float:
        return float(np.linalg.eigvalsh(self._p)[-1])

    def _check_positive_definite(self) -> None:
        p = self._p
        p[...] = 0.5 * (p + p.T)
        try:
            np.linalg.cholesky(p)
        except np.linalg.LinAlgError:
            self._repair("covariance lost positive definiteness")

    def _repair(self, why: str) -> None:
        p = self._p
        w, v = np.linalg.eigh(0.5 * (p + p.T))
        top = float(np.max(np.abs(w), initial=0.0))
        floor = self.tau_min if self.method == "sf" else max(top, 1e-300) * 1e-12
        w = np.clip(w, floor, None)
        p[...] = (v * w) @ v.T
        p[...] = 0.5 * (p + p.T)
        self.n_repairs += 1
        logger.warning("RLS covariance repaired (%s); eigenvalues clipped at %.3g", why, floor)

    # ------------------------------------------------------------------ persistence
    def copy(self) -> RecursiveLeastSquares:
        """An independent copy (arrays copied; cheap)."""
        new = object.__new__(RecursiveLeastSquares)
        new.__dict__.update(self.__dict__)
        new._work = None
        for name in ("_d", "_x", "_p", "_q", "_buf", "_buf_sum"):
            setattr(new, name, getattr(self, name).copy())
        if self._g_prev is not None:
            new._g_prev = self._g_prev.copy()
        if self._s2_init is not None:
            new._s2_init = self._s2_init.copy()
        return new

    def state(self) -> dict[str, Any]:
        """The complete state as plain JSON-able data (numbers and lists).

        ``RecursiveLeastSquares.from_state(est.state())`` continues bit for bit where
        ``est`` stands (floats survive a JSON round trip exactly).
        """
        return {
            "format": _STATE_FORMAT,
            "version": _STATE_VERSION,
            "method": self.method,
            "n_features": self.n_features,
            "n_outputs": self.n_outputs,
            "forgetting": self.forgetting,
            "tau_min": None if math.isnan(self.tau_min) else self.tau_min,
            "tau_max": None if math.isnan(self.tau_max) else self.tau_max,
            "noise_window": self.noise_window,
            "covariance_limit": self.covariance_limit,
            "drift": self.drift,
            "residual_correlation": self.residual_correlation,
            "model_error": self.model_error,
            "last_gain_scaled": None if self._g_prev is None else self._g_prev.tolist(),
            "feature_scale": self._d.tolist(),
            "coef_scaled": self._x.tolist(),
            "covariance_scaled": self._p.tolist(),
            "estimate_covariance_scaled": self._q.tolist(),
            "noise_buffer": self._buf.tolist(),
            "noise_sum": self._buf_sum.tolist(),
            "noise_position": self._buf_pos,
            "noise_filled": self._buf_filled,
            "initial_noise_variance": None if self._s2_init is None else self._s2_init.tolist(),
            "n_updates": self.n_updates,
            "n_skipped": self.n_skipped,
            "n_repairs": self.n_repairs,
            "n_limited": self.n_limited,
            "since_check": self._since_check,
            "fast": self._fast,
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> RecursiveLeastSquares:
        """Rebuild an estimator from :meth:`state` output.

        Raises
        ------
        ConfigError
            The mapping is not such a state (every missing key is named) or is inconsistent.
        """
        required = (
            "format",
            "version",
            "method",
            "n_features",
            "n_outputs",
            "forgetting",
            "tau_min",
            "tau_max",
            "noise_window",
            "covariance_limit",
            "feature_scale",
            "coef_scaled",
            "covariance_scaled",
            "noise_buffer",
            "noise_sum",
            "noise_position",
            "noise_filled",
            "initial_noise_variance",
            "n_updates",
            "n_skipped",
            "n_repairs",
            "n_limited",
            "since_check",
            "fast",
        )
        missing = [k for k in required if k not in state]
        if missing:
            raise ConfigError([f"RLS state: missing key {k!r}" for k in missing])
        if state["format"] != _STATE_FORMAT or state["version"] != _STATE_VERSION:
            raise ConfigError(
                f"RLS state: format {state['format']!r} version {state['version']!r} is not "
                f"{_STATE_FORMAT!r} version {_STATE_VERSION}"
            )
        method = state["method"]
        kwargs: dict[str, Any] = {"method": method}
        if method == "f":
            kwargs["forgetting"] = state["forgetting"]
        else:
            kwargs["tau_min"] = state["tau_min"]
            kwargs["tau_max"] = state["tau_max"]
        n, m = int(state["n_features"]), int(state["n_outputs"])
        est = cls(
            n,
            m,
            noise_window=int(state["noise_window"]),
            covariance_limit=float(state["covariance_limit"]),
            drift=float(state.get("drift", 0.0)),
            residual_correlation=float(state.get("residual_correlation", 0.0)),
            model_error=float(state.get("model_error", 0.0)),
            feature_scale=state["feature_scale"],
            **kwargs,
        )
        try:
            x = np.array(state["coef_scaled"], dtype=float).reshape(n, m)
            p = np.array(state["covariance_scaled"], dtype=float).reshape(n, n)
            buf = np.array(state["noise_buffer"], dtype=float).reshape(est.noise_window, m)
        except ValueError as exc:
            raise ConfigError(f"RLS state: array of the wrong size ({exc})") from exc
        est._x = np.ascontiguousarray(x)
        est._p = np.ascontiguousarray(p)
        q_state = state.get("estimate_covariance_scaled")
        try:
            q = p.copy() if q_state is None else np.array(q_state, dtype=float).reshape(n, n)
        except ValueError as exc:
            raise ConfigError(f"RLS state: array of the wrong size ({exc})") from exc
        est._q = np.ascontiguousarray(q)
        g_prev = state.get("last_gain_scaled")
        est._g_prev = None if g_prev is None else np.asarray(g_prev, dtype=float).reshape(n)
        est._buf = buf
        est._buf_sum = np.array(state["noise_sum"], dtype=float).reshape(m)
        est._buf_pos = int(state["noise_position"])
        est._buf_filled = int(state["noise_filled"])
        s2 = state["initial_noise_variance"]
        est._s2_init = None if s2 is None else np.array(s2, dtype=float).reshape(m)
        est.n_updates = int(state["n_updates"])
        est.n_skipped = int(state["n_skipped"])
        est.n_repairs = int(state["n_repairs"])
        est.n_limited = int(state["n_limited"])
        est._since_check = int(state["since_check"])
        est._fast = bool(state["fast"])
        return est

    def __repr__(self) -> str:
        opts = (
            f"forgetting={self.forgetting}"
            if self.method == "f"
            else f"tau_min={self.tau_min}, tau_max={self.tau_max}"
        )
        return (
            f"RecursiveLeastSquares({self.n_features}, {self.n_outputs}, method={self.method!r}, "
            f"{opts}, n_updates={self.n_updates})"
        )
