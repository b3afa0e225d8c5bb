"""Injections decoupled from the voltage-transducer noise, and the way back to powers.

A PMU computes ``P + jQ = V·conj(I)`` from the same noisy voltage phasor whose magnitude is
regressed on it. To first order the measured power is ``S (1 + ε_V + ε_I)``: the voltage
ratio error ``ε_V`` of bus ``j`` appears both in ``|v_j|`` (the output) and in ``p_j``, ``q_j``
(the regressors). That is errors in variables with *correlated* errors, and on a plant whose
power hardly moves it biases ``Kp[j, j]`` many times over (docs/estimation.md).

Dividing the measured injection by the measured magnitude of its own bus cancels ``ε_V``
exactly: ``ι_j = x_j / |v_j|`` carries only the current transducer's error, which is
independent of every output. The estimator therefore works on ``ι`` (a current-like
injection, [kW/pu]) wherever the injection bus is also an output bus, and the coefficients
are mapped back to powers exactly (to first order in the changes): with ``x = ι·v``,
``Δx_j = v_j Δι_j + ι_j Δv_j`` and ``Δv_o = Σ_k K_ι[o, k] Δι_k``, so ``Δx = B Δι`` with
``B[j, k] = v_j δ_jk + ι_j K_ι[o(j), k]`` and the power coefficients are
``X = B⁻ᵀ X_ι`` (``X`` features × outputs), their covariance ``σ²_i B⁻ᵀ P B⁻¹``.
Features whose bus has no measured voltage (and the slack feature) are left as they are
(``B`` row = identity).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import InputDataError
from voltsense.estimation.intervals import z_score
from voltsense.estimation.regressors import FeatureLayout

__all__ = ["Decoupling", "decoupling_for"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Decoupling:
    """Which regressor features are divided by which output's voltage.

    Attributes
    ----------
    feature_output : tuple of int
        For each feature of the layout, the output column whose voltage divides it, or -1
        (not decoupled: no measured voltage at its bus, the slack feature, or switched off).
    """

    feature_output: tuple[int, ...]

    @property
    def active(self) -> bool:
        """True when at least one feature is decoupled."""
        return any(o >= 0 for o in self.feature_output)

    def _mask(self) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        fo = np.asarray(self.feature_output, dtype=np.intp)
        cols = np.flatnonzero(fo >= 0)
        return cols, fo[cols]

    def basis_matrix(
        self, coef_iota: ArrayLike, level_iota: ArrayLike, vm_level_pu: ArrayLike
    ) -> FloatArray:
        """``B`` with ``Δx = B Δι`` at the operating point (``level_iota`` [kW/pu] and the
        output voltages ``vm_level_pu`` [pu]); ``coef_iota`` is ``X_ι`` (features × outputs)."""
        k = np.asarray(coef_iota, dtype=float)
        n = k.shape[0]
        if len(self.feature_output) != n:
            raise InputDataError(
                f"Decoupling: {len(self.feature_output)} features, coefficients have {n}"
            )
        lev = np.asarray(level_iota, dtype=float)
        v = np.asarray(vm_level_pu, dtype=float)
        b = np.eye(n)
        cols, outs = self._mask()
        if cols.size:
            b[cols, cols] = v[outs]
            b[cols, :] += lev[cols, None] * k[:, outs].T
        return b

    def to_power(
        self,
        coef_iota: ArrayLike,
        covariance_iota: ArrayLike,
        noise_variance: ArrayLike,
        *,
        level_iota: ArrayLike,
        vm_level_pu: ArrayLike,
        confidence: float,
        model_error: float = 0.0,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Power-basis coefficients, half-widths and covariance factor.

        ``model_error`` is the estimator's relative error of the linear model (``ε``), added
        to every half-width in quadrature on the power-basis coefficient, as
        :meth:`RecursiveLeastSquares.half_width` does in the basis it estimates in.

        Returns
        -------
        coef : (n_features, n_outputs)
            ``B⁻ᵀ X_ι`` [pu/kW, pu/kvar, pu/pu].
        half_width : (n_features, n_outputs)
            ``z·sqrt(σ²_i (B⁻ᵀ P B⁻¹)_jj + (ε X_ij)²)``.
        covariance : (n_features, n_features)
            ``B⁻ᵀ P B⁻¹`` (shared by the outputs, scaled by ``σ²_i``).
        """
        x_i = np.asarray(coef_iota, dtype=float)
        p = np.asarray(covariance_iota, dtype=float)
        s2 = np.maximum(np.asarray(noise_variance, dtype=float), 0.0)
        if not self.active:
            cov = p
            coef = x_i
        else:
            lev = np.where(np.isfinite(level_iota), level_iota, 0.0)
            v = np.where(np.isfinite(vm_level_pu), vm_level_pu, 1.0)
            b = self.basis_matrix(x_i, lev, v)
            try:
                b_inv = np.linalg.inv(b)
            except np.linalg.LinAlgError:
                b_inv = np.linalg.pinv(b)
            coef = b_inv.T @ x_i
            cov = b_inv.T @ p @ b_inv
            cov = 0.5 * (cov + cov.T)
        z = z_score(confidence)
        hw = z * np.sqrt(np.multiply.outer(np.maximum(np.diag(cov), 0.0), s2))
        if model_error > 0.0:
            hw = np.hypot(hw, z * model_error * coef)
        return coef, hw, cov

    def to_power_snapshots(
        self,
        coef_iota: ArrayLike,
        covariance_iota: ArrayLike,
        noise_variance: ArrayLike,
        *,
        level_iota: ArrayLike,
        vm_level_pu: ArrayLike,
        confidence: float,
        model_error: float = 0.0,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """:meth:`to_power` of ``K`` snapshots, each at its own operating point.

        ``coef_iota`` (K, n_features, n_outputs), ``covariance_iota`` (K, n_features,
        n_features), ``noise_variance`` (K, n_outputs), ``level_iota`` (K, n_features)
        and ``vm_level_pu`` (K, n_outputs); returns the three stacked the same way.
        """
        x_i = np.asarray(coef_iota, dtype=float)
        p = np.asarray(covariance_iota, dtype=float)
        s2 = np.asarray(noise_variance, dtype=float)
        lev = np.asarray(level_iota, dtype=float)
        v = np.asarray(vm_level_pu, dtype=float)
        coef = np.empty_like(x_i)
        hw = np.empty_like(x_i)
        cov = np.empty_like(p)
        for k in range(x_i.shape[0]):
            coef[k], hw[k], cov[k] = self.to_power(
                x_i[k],
                p[k],
                s2[k],
                level_iota=lev[k],
                vm_level_pu=v[k],
                confidence=confidence,
                model_error=model_error,
            )
        return coef, hw, cov


def decoupling_for(
    layout: FeatureLayout, *, enabled: bool = True, buses: Sequence[str] | None = None
) -> Decoupling:
    """The decoupling of ``layout``: every p/q feature whose bus is an output bus.

    ``buses`` restricts it to these injection buses (default: all that qualify).
    """
    outs = list(layout.output_buses)
    allowed = set(outs if buses is None else buses)
    fo: list[int] = []
    for name in layout.feature_names:
        kind, _, bus = name.partition(".")
        ok = enabled and kind in ("p_kw", "q_kvar") and bus in outs and bus in allowed
        fo.append(outs.index(bus) if ok else -1)
    return Decoupling(tuple(fo))
