"""What the control loop needs of an online coefficient estimator, and one way back from a
checkpoint to either kind.

Two estimators fit: :class:`~voltsense.estimation.rls.RecursiveLeastSquares` (RLS-SF /
RLS-F, the paper's) and :class:`~voltsense.estimation.bias_compensation.BiasCompensatedLS`
(errors in variables, docs/estimation.md). Both take first-difference rows with chain
flags, report ``coef``, ``estimate_covariance``, ``noise_variance`` and ``half_width``, and
save their whole state as plain data whose ``format`` key names the kind.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import ConfigError
from voltsense.estimation.bias_compensation import BiasCompensatedLS
from voltsense.estimation.rls import RecursiveLeastSquares

__all__ = ["OnlineEstimator", "estimator_from_state", "estimator_kind"]

_KINDS: dict[str, type[RecursiveLeastSquares] | type[BiasCompensatedLS]] = {
    "voltsense.estimation.RecursiveLeastSquares": RecursiveLeastSquares,
    "voltsense.estimation.BiasCompensatedLS": BiasCompensatedLS,
}


class OnlineEstimator(Protocol):
    """An online estimator of ``X`` in ``γ = h X`` (features × outputs): what the control
    loop and :func:`~voltsense.estimation.series.track_coefficients` need of one."""

    n_features: int
    n_outputs: int
    n_updates: int
    n_skipped: int

    @property
    def coef(self) -> NDArray[np.float64]: ...

    @property
    def estimate_covariance(self) -> NDArray[np.float64]: ...

    @property
    def noise_variance(self) -> NDArray[np.float64]: ...

    def half_width(self, confidence: float = 0.99) -> NDArray[np.float64]: ...

    def update(
        self, h: ArrayLike, gamma: ArrayLike, *, contiguous: ArrayLike | None = None
    ) -> Any: ...

    def state(self) -> dict[str, Any]: ...

    def copy(self) -> Any: ...


def estimator_kind(state: Mapping[str, Any]) -> str:
    """``"rls"`` or ``"bc"``: which estimator a saved state belongs to.

    Raises
    ------
    ConfigError
        The state names no known estimator.
    """
    cls = _KINDS.get(str(state.get("format")))
    if cls is None:
        raise ConfigError(
            f"estimator state: format {state.get('format')!r} is not one of "
            f"{', '.join(map(repr, _KINDS))}"
        )
    return "bc" if cls is BiasCompensatedLS else "rls"


def estimator_from_state(state: Mapping[str, Any]) -> RecursiveLeastSquares | BiasCompensatedLS:
    """Rebuild the estimator a ``state()`` came from, whichever kind it is."""
    if estimator_kind(state) == "bc":
        return BiasCompensatedLS.from_state(state)
    return RecursiveLeastSquares.from_state(state)
