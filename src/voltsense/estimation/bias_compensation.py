"""Bias-compensated least squares: errors in variables handled with the noise estimated
from the data itself.

A PMU computes P and Q from the same noisy voltage phasor (and a noisy current) that the
voltage output is read from. In first differences, white sensor noise ``a_t`` on the levels
becomes ``a_t − a_{t−1}`` on every row, in the regressors as well as in the output. Least
squares then solves ``(HᵀH) X = HᵀΓ`` where both sides carry a noise part: ``HᵀH`` the
regressors' own noise energy (attenuation towards 0) and ``HᵀΓ`` the noise that regressors
and output share (the same phasor: on the default day it inflated Kp[B09,B09] ten times).

Both noise parts are estimable from the rows themselves. For white level noise the lag-1
products of consecutive first differences have expectation ``−Σ_a`` (``Σ_a`` the
covariance of the level noise of regressors and outputs jointly), while the true signals'
lag-1 products are small next to it (setpoint steps and cloud edges do not repeat at the
next second; measured 0.3 % of the noise energy on the default day). The noise part of
``HᵀH`` is then ``Σ_r v_r Σ_a``, with ``v_r`` the noise energy one row carries after the
prewhitening filter (2 for a plain difference, ``2/(1 − θ)`` deep in a whitened chain), and
likewise for ``HᵀΓ``::

    X̂ = (HᵀH − N_xx)⁻¹ (HᵀΓ − N_xy)

**Guard.** In directions where the rows are almost all noise (a load's P/Q combination
orthogonal to its power factor, a Q that never moves) ``HᵀH − N_xx`` is close to singular
or indefinite and the correction would amplify the noise of the noise estimate. In the
generalised eigenbasis of ``N_xx`` against ``HᵀH`` (``N_xx v = μ HᵀH v``, ``μ`` the noise
share of the direction's energy), the correction of both sides is applied in full where
``μ ≤ max_noise_share`` and shrunk to ``max_noise_share / μ`` of itself elsewhere; the
corrected matrix then keeps at least ``1 − max_noise_share`` of the energy in every
direction and stays positive definite. ``μ ≤ 0`` (a direction whose estimated noise is
negative) gets no correction.

**Prewhitening.** The rows are whitened with the MA(1) filter of
:mod:`voltsense.estimation.prewhiten` before the sums (the noise of a step signal then weighs
about ten times less, docs/estimation.md); the noise estimate is taken from the raw
differences and carried through the filter exactly (``v_r``).

**Recursion.** :class:`BiasCompensatedLS` keeps exponentially weighted sums (forgetting
``μ_f``; 1 = batch) and solves the guarded system when asked, so the online estimate is the
batch estimate of its weighted window. The interval is the errors-in-variables sandwich
``Var X̂_i = σ²_i A_c⁻¹ (Σ w² h hᵀ) A_c⁻¹`` with ``A_c`` the corrected matrix and ``σ²_i`` the
weighted mean square of the whitened residuals ``γ − hX̂`` (they carry the regressor noise
times the coefficients, as they should).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense._options import reject_unknown
from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation.intervals import half_width as _half_width
from voltsense.estimation.intervals import z_score
from voltsense.estimation.prewhiten import Prewhitener

__all__ = [
    "BiasCompensatedLS",
    "CompensatedSolution",
    "compensated_solve",
    "whitened_noise_energy",
]

FloatArray = NDArray[np.float64]

_STATE_FORMAT = "voltsense.estimation.BiasCompensatedLS"
_STATE_VERSION = 1
_SUMS = ("_a", "_a2", "_b", "_c", "_lag")
_SCALARS = ("_lag_weight", "_energy", "_weight", "_weight2")
_OPTIONS = (
    "forgetting",
    "max_noise_share",
    "drift",
    "regularization",
    "relative_regularization",
    "model_error",
)


@dataclass(frozen=True, eq=False)
class CompensatedSolution:
    """The guarded solution of ``(A − N_xx) X = B − N_xy``.

    Attributes
    ----------
    coef : numpy.ndarray, shape (n_features, n_outputs)
        ``X̂``.
    inverse : numpy.ndarray, shape (n_features, n_features)
        ``A_c⁻¹``, the inverse of the corrected (guarded) matrix.
    noise_share : numpy.ndarray, shape (n_features,)
        ``μ`` of every generalised eigendirection, ascending.
    applied : numpy.ndarray, shape (n_features,)
        Share of the correction applied in each direction (1 = full, 0 = none).
    """

    coef: FloatArray
    inverse: FloatArray
    noise_share: FloatArray
    applied: FloatArray

    @property
    def n_shrunk(self) -> int:
        """Directions where the correction was shrunk (or not applied)."""
        return int(np.sum(self.applied < 1.0))


def compensated_solve(
    A: ArrayLike,
    B: ArrayLike,
    noise_xx: ArrayLike,
    noise_xy: ArrayLike,
    *,
    max_noise_share: float = 0.8,
) -> CompensatedSolution:
    """Solve ``(A − N_xx) X = B − N_xy`` with the correction shrunk where it would not be
    positive definite.

    Parameters
    ----------
    A : array_like, shape (n, n)
        ``HᵀH`` (symmetric positive definite; add a ridge beforehand if needed).
    B : array_like, shape (n, m)
        ``HᵀΓ``.
    noise_xx : array_like, shape (n, n)
        Noise part of ``A`` (symmetric).
    noise_xy : array_like, shape (n, m)
        Noise part of ``B``.
    max_noise_share : float, default 0.8
        Largest share ``μ`` of a direction's energy removed as noise, in [0, 1).

    Returns
    -------
    CompensatedSolution

    Raises
    ------
    InputDataError
        ``A`` is not positive definite.
    ConfigError
        ``max_noise_share`` outside [0, 1).
    """
    if not (math.isfinite(max_noise_share) and 0.0 <= max_noise_share < 1.0):
        raise ConfigError(f"max_noise_share={max_noise_share!r} must lie in [0, 1)")
    a = np.asarray(A, dtype=float)
    b = np.asarray(B, dtype=float)
    nxx = np.asarray(noise_xx, dtype=float)
    nxy = np.asarray(noise_xy, dtype=float)
    # Equilibrate first: kW-, kvar- and pu-sized features side by side.
    d = np.sqrt(np.diag(a))
    d = np.where(d > 0, d, 1.0)
    a_s = a / np.outer(d, d)
    try:
        chol = np.linalg.cholesky(0.5 * (a_s + a_s.T))
    except np.linalg.LinAlgError:
        raise InputDataError(
            "compensated_solve: HᵀH is not positive definite (some feature has no "
            "excitation); add a ridge"
        ) from None
    l_inv = np.linalg.inv(chol)
    m = l_inv @ (nxx / np.outer(d, d)) @ l_inv.T
    mu, u = np.linalg.eigh(0.5 * (m + m.T))
    v = l_inv.T @ u  # Vᵀ A_s V = I, Vᵀ N_s V = diag(μ)
    with np.errstate(divide="ignore"):
        applied = np.where(mu <= 0.0, 0.0, np.minimum(1.0, max_noise_share / mu))
    kept = 1.0 - applied * mu  # ≥ 1 − max_noise_share
    z = (v.T @ (b / d[:, None]) - applied[:, None] * (v.T @ (nxy / d[:, None]))) / kept[:, None]
    coef = (v @ z) / d[:, None]
    inverse = (v / kept) @ v.T / np.outer(d, d)
    return CompensatedSolution(
        coef=coef, inverse=0.5 * (inverse + inverse.T), noise_share=mu, applied=applied
    )


def whitened_noise_energy(
    contiguous: ArrayLike, theta: float, previous: float | None = None
) -> FloatArray:
    """Noise energy of each row after the MA(1) filter, per unit level-noise variance.

    A first difference of white level noise carries 2; the filter
    ``y*_t = y_t − θ y*_{t−1}`` gives ``v_t = 2 + θ² v_{t−1} + 2θ`` along an unbroken chain
    (a bridged row as well: the sample it skips is in neither row), ``2/(1 − θ)`` in the
    limit.

    Parameters
    ----------
    contiguous : array_like of bool, shape (M,)
        Chain flags of the rows (False restarts the filter).
    theta : float
        The filter's MA(1) coefficient.
    previous : float, optional
        ``v`` of the row before the first (its chain continues when ``contiguous[0]``).
    """
    c = np.asarray(contiguous, dtype=bool).reshape(-1)
    out = np.empty(c.size)
    prev = previous
    th = float(theta)
    for k in range(c.size):
        prev = 2.0 + th * th * prev + 2.0 * th if (c[k] and prev is not None) else 2.0
        out[k] = prev
    return out


@dataclass(eq=False)
class _Group:
    """The sums one group of rows adds (a jackknife block): ``Σ w h hᵀ``, ``Σ w h γᵀ``, the
    lag products, their weight, the noise energy and the weight (whitened rows)."""

    a: FloatArray
    b: FloatArray
    lag: FloatArray
    lag_weight: float
    energy: float
    weight: float
    rows: int = 0

    def scaled(self, factor: float) -> None:
        self.a *= factor
        self.b *= factor
        self.lag *= factor
        self.lag_weight *= factor
        self.energy *= factor
        self.weight *= factor

    def copy(self) -> _Group:
        return _Group(self.a.copy(), self.b.copy(), self.lag.copy(), self.lag_weight,
                      self.energy, self.weight, self.rows)  # fmt: skip

    def minus(self, other: _Group) -> _Group:
        return _Group(self.a - other.a, self.b - other.b, self.lag - other.lag,
                      self.lag_weight - other.lag_weight, self.energy - other.energy,
                      self.weight - other.weight)  # fmt: skip

    def add(self, other: _Group) -> None:
        self.a += other.a
        self.b += other.b
        self.lag += other.lag
        self.lag_weight += other.lag_weight
        self.energy += other.energy
        self.weight += other.weight

    def to_state(self) -> dict[str, Any]:
        return {
            "a": self.a.tolist(),
            "b": self.b.tolist(),
            "lag": self.lag.tolist(),
            "lag_weight": self.lag_weight,
            "energy": self.energy,
            "weight": self.weight,
            "rows": self.rows,
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any], n: int, m: int) -> _Group:
        return cls(
            np.array(state["a"], dtype=float).reshape(n, n),
            np.array(state["b"], dtype=float).reshape(n, m),
            np.array(state["lag"], dtype=float).reshape(n + m, n + m),
            float(state["lag_weight"]),
            float(state["energy"]),
            float(state["weight"]),
            int(state["rows"]),
        )


class BiasCompensatedLS:
    """Exponentially weighted, bias-compensated least squares on first-difference rows.

    Parameters
    ----------
    n_features, n_outputs : int
        Sizes of the rows.
    theta : float, default 0
        MA(1) coefficient of the prewhitening filter (0: none).
    theta_limit : float, default 0.97
        Largest ``|θ|`` the filter accepts (:class:`~voltsense.estimation.prewhiten.Prewhitener`).
    forgetting : float, default 1
        Weight decay per row ``μ_f`` in (0, 1] (1: batch least squares).
    max_noise_share : float, default 0.8
        Guard of the correction (:func:`compensated_solve`).
    drift : float, default 0
        Share of the forgetting's covariance in the interval (:attr:`estimate_covariance`).
    regularization : float, default 0
        Ridge added to ``HᵀH`` [feature unit²].
    relative_regularization : float, default 1e-9
        Extra ridge relative to the diagonal of ``HᵀH`` (keeps a direction without
        excitation solvable: its estimate stays near 0 with a wide interval).
    model_error : float, default 0
        Relative error of the linear model itself [1], added to each interval in
        quadrature (:meth:`half_width`): the coefficients are tangents at the operating
        point, the rows measure secants over steps of up to kilowatts, and the operating
        point moves within the estimator's memory. The sensor-noise covariance does not
        count either.
    jackknife_blocks : int, default 0
        With ``K > 0``: the last ``K`` blocks of ``jackknife_block_rows`` rows, and the older
        rows as one more group, are kept apart, and every interval is at least the
        delete-one-group jackknife's (:meth:`jackknife_variance`): the spread of the estimate
        when one stretch of the data is left out, which counts whatever makes the stretches
        disagree (the operating point moving, the model's curvature, the noise estimate).
    jackknife_block_rows : int, default 1200
        Rows per jackknife block.

    Notes
    -----
    ``update`` takes the *raw* first-difference rows (no deadband: the noise estimate needs
    the noise); the filter and the noise estimate are kept across calls, so feeding the rows
    block by block gives the same state as one call.
    """

    def __init__(
        self,
        n_features: int,
        n_outputs: int,
        *,
        theta: float = 0.0,
        theta_limit: float = 0.97,
        forgetting: float = 1.0,
        max_noise_share: float = 0.8,
        drift: float = 0.0,
        regularization: float = 0.0,
        relative_regularization: float = 1e-9,
        model_error: float = 0.0,
        jackknife_blocks: int = 0,
        jackknife_block_rows: int = 1200,
        **unknown: Any,
    ) -> None:
        if unknown:
            reject_unknown(
                "BiasCompensatedLS",
                unknown,
                ["theta", "theta_limit", *_OPTIONS, "jackknife_blocks", "jackknife_block_rows"],
            )
        if not (math.isfinite(forgetting) and 0.0 < forgetting <= 1.0):
            raise ConfigError(f"BiasCompensatedLS: forgetting={forgetting!r} must lie in (0, 1]")
        if not (math.isfinite(max_noise_share) and 0.0 <= max_noise_share < 1.0):
            raise ConfigError(
                f"BiasCompensatedLS: max_noise_share={max_noise_share!r} must lie in [0, 1)"
            )
        if not (math.isfinite(drift) and 0.0 <= drift <= 1.0):
            raise ConfigError(f"BiasCompensatedLS: drift={drift!r} must lie in [0, 1]")
        if regularization < 0 or relative_regularization < 0:
            raise ConfigError("BiasCompensatedLS: regularization must be >= 0")
        if not (math.isfinite(model_error) and 0.0 <= model_error < 1.0):
            raise ConfigError(f"BiasCompensatedLS: model_error={model_error!r} must lie in [0, 1)")
        self.n_features = int(n_features)
        self.n_outputs = int(n_outputs)
        self.forgetting = float(forgetting)
        self.max_noise_share = float(max_noise_share)
        self.drift = float(drift)
        self.regularization = float(regularization)
        self.relative_regularization = float(relative_regularization)
        self.model_error = float(model_error)
        if int(jackknife_blocks) < 0 or int(jackknife_block_rows) < 1:
            raise ConfigError(
                f"BiasCompensatedLS: jackknife_blocks={jackknife_blocks!r} must be >= 0 and "
                f"jackknife_block_rows={jackknife_block_rows!r} >= 1"
            )
        self.jackknife_blocks = int(jackknife_blocks)
        self.jackknife_block_rows = int(jackknife_block_rows)
        self._blocks: list[_Group] = []
        self._jackknife: FloatArray | None = None
        self._white = Prewhitener(theta, self.n_features, self.n_outputs, limit=theta_limit)
        n, m = self.n_features, self.n_outputs
        self._a = np.zeros((n, n))  # Σ w h hᵀ (whitened)
        self._a2 = np.zeros((n, n))  # Σ w² h hᵀ
        self._b = np.zeros((n, m))  # Σ w h γᵀ
        self._c = np.zeros(m)  # Σ w γ²
        self._lag = np.zeros((n + m, n + m))  # Σ w (−x_t x_{t−1}ᵀ), raw rows
        self._lag_weight = 0.0  # Σ w over rows with a lag partner
        self._energy = 0.0  # Σ w v_t
        self._weight = 0.0  # Σ w
        self._weight2 = 0.0  # Σ w²
        self._last_raw: FloatArray | None = None
        self._last_energy: float | None = None
        self._break_next = False
        self._solution: CompensatedSolution | None = None
        self.n_updates = 0
        self.n_skipped = 0

    @property
    def theta(self) -> float:
        """The prewhitening filter's MA(1) coefficient."""
        return self._white.theta

    def update(
        self, H: ArrayLike, Gamma: ArrayLike, *, contiguous: ArrayLike | None = None
    ) -> None:
        """Add raw first-difference rows (in order).

        Parameters
        ----------
        H : array_like, shape (k, n_features) or (n_features,)
        Gamma : array_like, shape (k, n_outputs) or (n_outputs,)
        contiguous : array_like of bool, shape (k,), optional
            ``contiguous[j]`` True when row ``j`` continues the chain of the row before
            (default: all True). Rows with NaN/inf are skipped and break the chain.
        """
        h = np.atleast_2d(np.asarray(H, dtype=float))
        g = np.atleast_2d(np.asarray(Gamma, dtype=float))
        if h.shape[1] != self.n_features or g.shape[1] != self.n_outputs or len(h) != len(g):
            raise InputDataError(
                f"BiasCompensatedLS.update: H {h.shape} and Gamma {g.shape} for "
                f"{self.n_features} features and {self.n_outputs} outputs"
            )
        c = (
            np.ones(len(h), dtype=bool)
            if contiguous is None
            else np.asarray(contiguous, dtype=bool).reshape(-1).copy()
        )
        if c.size != len(h):
            raise InputDataError(
                f"BiasCompensatedLS.update: {c.size} contiguous flags for {len(h)} rows"
            )
        size = self.jackknife_block_rows
        if self.jackknife_blocks and len(h) > size:
            for start in range(0, len(h), size):  # a seed period: block by block
                rows = slice(start, start + size)
                self.update(h[rows], g[rows], contiguous=c[rows])
            return
        if self._break_next and c.size:
            c[0] = False  # the previous call ended on a skipped row
        finite = np.isfinite(h).all(axis=1) & np.isfinite(g).all(axis=1)
        if finite.size:
            self._break_next = not bool(finite[-1])
        if not finite.all():
            # a skipped row breaks the chain: the row after it restarts the filter
            after = np.flatnonzero(~finite) + 1
            c[after[after < c.size]] = False
            self.n_skipped += int(np.sum(~finite))
            h, g, c = h[finite], g[finite], c[finite]
        k = len(h)
        if k == 0:
            return
        hw, gw = self._white.apply(h, g, c)
        energy = whitened_noise_energy(c, self.theta, self._last_energy)
        raw = np.concatenate([h, g], axis=1)
        prev = np.empty_like(raw)
        prev[1:] = raw[:-1]
        has_prev = c.copy()
        if self._last_raw is not None:
            prev[0] = self._last_raw
        else:
            has_prev[0] = False
        lam = self.forgetting
        w = lam ** np.arange(k - 1, -1, -1, dtype=float)  # weight of each row at the end
        decay = lam**k
        w2 = w * w
        da = (hw * w[:, None]).T @ hw
        db = (hw * w[:, None]).T @ gw
        wl = np.where(has_prev, w, 0.0)
        lag = (raw * wl[:, None]).T @ prev
        dlag = -0.5 * (lag + lag.T)
        part = _Group(da, db, dlag, float(wl.sum()), float(w @ energy), float(w.sum()))
        self._a = decay * self._a + da
        self._a2 = decay * decay * self._a2 + (hw * w2[:, None]).T @ hw
        self._b = decay * self._b + db
        self._c = decay * self._c + w @ (gw * gw)
        self._lag = decay * self._lag + dlag
        self._lag_weight = decay * self._lag_weight + part.lag_weight
        self._energy = decay * self._energy + part.energy
        self._weight = decay * self._weight + part.weight
        if self.jackknife_blocks:
            self._add_to_blocks(decay, part, k)
        self._weight2 = decay * decay * self._weight2 + float(w2.sum())
        self._last_raw = raw[-1].copy()
        self._last_energy = float(energy[-1])
        self._solution = None
        self._jackknife = None
        self.n_updates += k

    def _add_to_blocks(self, decay: float, part: _Group, rows: int) -> None:
        for block in self._blocks:
            block.scaled(decay)
        if not self._blocks or self._blocks[-1].rows >= self.jackknife_block_rows:
            block = part.copy()
            block.rows = rows
            self._blocks.append(block)
            if len(self._blocks) > self.jackknife_blocks:
                self._blocks.pop(0)  # its rows stay in the totals, in the older group
        else:
            self._blocks[-1].add(part)
            self._blocks[-1].rows += rows

    def jackknife_variance(self) -> FloatArray | None:
        """Delete-one-group jackknife variance of every coefficient, shape (n_features,
        n_outputs), or None (off, or fewer than three groups with weight).

        The groups are the last ``jackknife_blocks`` blocks and the older rows together.
        For weighted groups, ``Σ_g ((W − w_g)/W)² (X̂_(g) − X̂)² · G/(G − 1)``, ``X̂_(g)`` the
        guarded solution without group ``g``, ``w_g`` its weight of the total ``W``
        (equal groups give the usual ``(G − 1)/G Σ (X̂_(g) − X̂)²`` to first order).
        """
        if not self.jackknife_blocks:
            return None
        if self._jackknife is None:
            total = _Group(self._a, self._b, self._lag, self._lag_weight, self._energy,
                           self._weight)  # fmt: skip
            older = total
            for block in self._blocks:
                older = older.minus(block)
            groups = [g for g in [*self._blocks, older] if 1e-9 * total.weight < g.weight]
            if len(groups) < 3:
                return None
            coef = self.coef
            var = np.zeros_like(coef)
            n = self.n_features
            for g in groups:
                rest = total.minus(g)
                if rest.lag_weight <= 0 or rest.weight <= 0:
                    return None
                noise = rest.lag / rest.lag_weight * rest.energy
                ridge = self.regularization + self.relative_regularization * np.diag(rest.a)
                try:
                    left = compensated_solve(
                        rest.a + np.diag(np.where(ridge > 0, ridge, 1e-300)),
                        rest.b,
                        noise[:n, :n],
                        noise[:n, n:],
                        max_noise_share=self.max_noise_share,
                    ).coef
                except InputDataError:
                    return None
                share = rest.weight / total.weight
                var += share * share * (left - coef) ** 2
            self._jackknife = var * len(groups) / (len(groups) - 1)
        return self._jackknife

    @property
    def level_noise_covariance(self) -> FloatArray:
        """Estimated covariance of the white level noise, features then outputs, shape
        (n_features + n_outputs, n_features + n_outputs) [unit²]."""
        if self._lag_weight <= 0:
            return np.zeros_like(self._lag)
        return self._lag / self._lag_weight

    def solution(self) -> CompensatedSolution:
        """The guarded solution for the current sums (cached until the next update)."""
        if self._solution is None:
            n = self.n_features
            ridge = self._ridge()
            noise = self.level_noise_covariance * self._energy
            self._solution = compensated_solve(
                self._a + np.diag(ridge),
                self._b,
                noise[:n, :n],
                noise[:n, n:],
                max_noise_share=self.max_noise_share,
            )
        return self._solution

    @property
    def coef(self) -> FloatArray:
        """Coefficients ``X̂`` (n_features, n_outputs)."""
        return self.solution().coef

    def _ridge(self) -> FloatArray:
        ridge = self.regularization + self.relative_regularization * np.diag(self._a)
        return np.where(ridge > 0, ridge, 1e-300)

    @property
    def estimate_covariance(self) -> FloatArray:
        """``A_c⁻¹ (Σ w² h hᵀ + drift·Σ (w − w²) h hᵀ + Λ) A_c⁻¹``: the covariance of the
        estimate up to ``σ²_i``.

        ``drift = 0`` counts the sensor noise alone; ``drift = 1`` gives ``A_c⁻¹ A A_c⁻¹``,
        the forgetting's own covariance (the Kalman view: the coefficients are a random walk
        the forgetting is tuned to), which widens while old rows lose weight and no new
        excitation arrives. The ridge ``Λ`` counts as prior information (variance ``σ²/λ``
        around 0), so that a direction without excitation keeps a wide interval.
        """
        inv = self.solution().inverse
        middle = self._a2 + self.drift * (self._a - self._a2) + np.diag(self._ridge())
        q = inv @ middle @ inv
        return 0.5 * (q + q.T)

    @property
    def noise_variance(self) -> FloatArray:
        """Weighted mean square of the whitened residuals per output, corrected for the
        ``n_features`` fitted parameters on the effective sample size ``(Σw)²/Σw²``."""
        x = self.coef
        sse = (
            self._c
            - 2.0 * np.einsum("jo,jo->o", x, self._b)
            + np.einsum("jo,jk,ko->o", x, self._a, x)
        )
        if self._weight <= 0:
            return np.full(self.n_outputs, np.nan)
        n_eff = self._weight**2 / self._weight2
        if n_eff <= self.n_features:
            return np.full(self.n_outputs, np.nan)
        return np.maximum(sse, 0.0) / self._weight * n_eff / (n_eff - self.n_features)

    def half_width(self, confidence: float = 0.99) -> FloatArray:
        """Interval half-widths ``z·sqrt(σ²_i Q_jj + (ε·X̂_ji)²)``, shape (n_features,
        n_outputs), ``ε`` the ``model_error``."""
        hw = _half_width(
            np.diag(self.estimate_covariance), self.noise_variance, confidence=confidence
        )
        if self.model_error > 0:
            hw = np.hypot(hw, z_score(confidence) * self.model_error * self.coef)
        jack = self.jackknife_variance()
        if jack is not None:
            hw = np.maximum(hw, z_score(confidence) * np.sqrt(jack))
        return hw

    # ------------------------------------------------------------------ persistence
    def copy(self) -> BiasCompensatedLS:
        """An independent copy (arrays copied; cheap)."""
        return BiasCompensatedLS.from_state(self.state())

    def state(self) -> dict[str, Any]:
        """The complete state as plain JSON-able data.

        ``BiasCompensatedLS.from_state(est.state())`` continues bit for bit where ``est``
        stands (floats survive a JSON round trip exactly).
        """
        out: dict[str, Any] = {
            "format": _STATE_FORMAT,
            "version": _STATE_VERSION,
            "n_features": self.n_features,
            "n_outputs": self.n_outputs,
            "theta_limit": self._white.limit,
            "prewhitener": self._white.state(),
            "last_raw": None if self._last_raw is None else self._last_raw.tolist(),
            "last_energy": self._last_energy,
            "break_next": self._break_next,
            "n_updates": self.n_updates,
            "n_skipped": self.n_skipped,
            "jackknife_blocks": self.jackknife_blocks,
            "jackknife_block_rows": self.jackknife_block_rows,
            "blocks": [b.to_state() for b in self._blocks],
        }
        for name in _OPTIONS:
            out[name] = getattr(self, name)
        for name in _SUMS:
            out[name.lstrip("_")] = getattr(self, name).tolist()
        for name in _SCALARS:
            out[name.lstrip("_")] = getattr(self, name)
        return out

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> BiasCompensatedLS:
        """Rebuild an estimator from :meth:`state` output.

        Raises
        ------
        ConfigError
            The mapping is not such a state (every missing key is named) or has arrays of
            the wrong size.
        """
        keys = (
            "format",
            "version",
            "n_features",
            "n_outputs",
            "theta_limit",
            "prewhitener",
            "last_raw",
            "last_energy",
            "break_next",
            "n_updates",
            "n_skipped",
            *_OPTIONS,
            *(n.lstrip("_") for n in _SUMS + _SCALARS),
        )
        missing = [k for k in keys if k not in state]
        if missing:
            raise ConfigError([f"bias-compensated LS state: missing key {k!r}" for k in missing])
        if state["format"] != _STATE_FORMAT or state["version"] != _STATE_VERSION:
            raise ConfigError(
                f"bias-compensated LS state: format {state['format']!r} version "
                f"{state['version']!r} is not {_STATE_FORMAT!r} version {_STATE_VERSION}"
            )
        n, m = int(state["n_features"]), int(state["n_outputs"])
        est = cls(
            n,
            m,
            theta=float(state["prewhitener"]["theta"]),
            theta_limit=float(state["theta_limit"]),
            jackknife_blocks=int(state.get("jackknife_blocks", 0)),
            jackknife_block_rows=int(state.get("jackknife_block_rows", 1200)),
            **{k: float(state[k]) for k in _OPTIONS},
        )
        est._white = Prewhitener.from_state(state["prewhitener"], n, m, limit=est._white.limit)
        shapes = {"_a": (n, n), "_a2": (n, n), "_b": (n, m), "_c": (m,), "_lag": (n + m, n + m)}
        try:
            for name in _SUMS:
                arr = np.array(state[name.lstrip("_")], dtype=float).reshape(shapes[name])
                setattr(est, name, arr)
            last = state["last_raw"]
            est._last_raw = None if last is None else np.array(last, dtype=float).reshape(n + m)
        except ValueError as exc:
            raise ConfigError(
                f"bias-compensated LS state: array of the wrong size ({exc})"
            ) from exc
        for name in _SCALARS:
            setattr(est, name, float(state[name.lstrip("_")]))
        energy = state["last_energy"]
        est._last_energy = None if energy is None else float(energy)
        est._break_next = bool(state["break_next"])
        try:
            est._blocks = [_Group.from_state(b, n, m) for b in state.get("blocks", [])]
        except (KeyError, ValueError) as exc:
            raise ConfigError(f"bias-compensated LS state: a jackknife block ({exc})") from exc
        est.n_updates = int(state["n_updates"])
        est.n_skipped = int(state["n_skipped"])
        return est

    def __repr__(self) -> str:
        return (
            f"BiasCompensatedLS({self.n_features}, {self.n_outputs}, theta={self.theta}, "
            f"forgetting={self.forgetting}, n_updates={self.n_updates})"
        )
