"""Controllers by name: ``robust``, ``nonrobust``, ``oracle``, ``local``, ``none``.

All share the :class:`~voltsense.control.types.Controller` protocol, so the loop treats
them alike (same scenario, same sensors):

- ``robust``: :class:`~voltsense.control.robust.RobustController` (default full box ``xi``,
  sign prior and nominal floor on).
- ``nonrobust``: the same QP with ``xi = 0``.
- ``oracle``: the same QP; the caller feeds the twin's true coefficients with zero
  half-widths (the controller cannot tell, so nothing differs here but the name).
- ``local``: IEEE 1547-2018 volt-var / volt-watt at each inverter; the central setpoints
  pass through (no limit) and the simulator runs
  :class:`~voltsense.control.local.LocalInverterControl` with ``local_settings`` every second.
- ``none``: no control: the setpoints never bind.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from voltsense._options import check_choice, reject_unknown
from voltsense.control.local import LocalSettings
from voltsense.control.robust import RobustController, check_inputs_match
from voltsense.control.types import ControlInputs, Controller, PlantSpec, Setpoints
from voltsense.errors import ConfigError

__all__ = ["CONTROLLER_NAMES", "PassthroughController", "make_controller"]

ControllerName = Literal["robust", "nonrobust", "oracle", "local", "none"]
CONTROLLER_NAMES: tuple[str, ...] = ("robust", "nonrobust", "oracle", "local", "none")

_QP_OPTIONS = (
    "penalty",
    "capability",
    "n_sides",
    "formulation",
    "solver",
    "slack_tol_pu",
)
ALLOWED_OPTIONS: dict[str, tuple[str, ...]] = {
    "robust": ("xi", "sign_prior", "nominal_floor", "nominal_weight", *_QP_OPTIONS),
    "nonrobust": _QP_OPTIONS,
    "oracle": _QP_OPTIONS,
    "local": ("settings", *LocalSettings.__dataclass_fields__),
    "none": (),
}


class PassthroughController:
    """``none`` and ``local``: setpoints that never bind (``p = S``, ``q = 0``).

    The inverter applies ``min(setpoint, available)``, so ``p = s_kva`` leaves the available
    power untouched (a setpoint equal to the MPP *forecast* would curtail whenever the
    forecast is low). For ``local``, ``local_settings`` tells the simulator to run the
    IEEE 1547 curves at the inverters.
    """

    def __init__(
        self,
        name: str,
        plants: Sequence[PlantSpec],
        n_meas: int,
        local_settings: LocalSettings | None = None,
    ) -> None:
        self.name = name
        self.plants = tuple(plants)
        self.n_meas = n_meas
        self._local = local_settings

    @property
    def local_settings(self) -> LocalSettings | None:
        """IEEE 1547 settings for the inverters, or None for ``none``."""
        return self._local

    def solve(self, inputs: ControlInputs) -> Setpoints:
        """Pass-through setpoints; the predicted voltage is the measured one."""
        start = time.perf_counter()
        check_inputs_match(f"controller {self.name!r}", inputs, self.plants, self.n_meas)
        n_meas = self.n_meas
        return Setpoints(
            p_kw=np.array([p.s_kva for p in self.plants]),
            q_kvar=np.zeros(len(self.plants)),
            status="passthrough",
            slack_pu=np.zeros(n_meas),
            predicted_vm_pu=np.asarray(inputs.vm_pu, dtype=np.float64).copy(),
            protection_pu=np.zeros(n_meas),
            solve_ms=(time.perf_counter() - start) * 1e3,
        )

    def __repr__(self) -> str:
        return f"PassthroughController(name={self.name!r}, n_pv={len(self.plants)})"


def make_controller(
    name: str, plants: Sequence[PlantSpec], n_meas: int, **options: Any
) -> Controller:
    """Build a controller by name.

    Parameters
    ----------
    name : {"robust", "nonrobust", "oracle", "local", "none"}
    plants : sequence of PlantSpec
    n_meas : int
        Number of measured (constrained) nodes.
    **options
        ``robust``: ``xi``, ``sign_prior``, ``nominal_floor``, ``nominal_weight`` and the QP
        options of :class:`~voltsense.control.robust.RobustController` (``penalty``,
        ``capability``, ``n_sides``, ``formulation``, ``solver``, ``slack_tol_pu``);
        ``nonrobust`` and ``oracle``: the QP options (``xi`` is fixed to 0, so the
        robust-only options would do nothing and are rejected); ``local``: ``settings`` (a
        :class:`~voltsense.control.local.LocalSettings` or mapping) or the individual
        :class:`LocalSettings` fields; ``none``: nothing.

    Raises
    ------
    ConfigError
        Unknown name, unknown option or invalid value (every problem listed).
    """
    check_choice("make_controller", "name", name, CONTROLLER_NAMES)
    reject_unknown(f"controller {name!r}", options, ALLOWED_OPTIONS[name])
    if name == "robust":
        return RobustController(plants, n_meas, name="robust", **options)
    if name in ("nonrobust", "oracle"):
        return RobustController(plants, n_meas, xi=0.0, name=name, **options)
    if name == "local":
        settings = options.pop("settings", None)
        if settings is not None and options:
            raise ConfigError(
                "give either settings=... or individual fields, not both "
                f"(got settings and {sorted(options)})",
                source="controller 'local'",
            )
        if settings is None:
            settings = LocalSettings.from_mapping(options, source="controller 'local'")
        elif not isinstance(settings, LocalSettings):
            settings = LocalSettings.from_mapping(settings, source="controller 'local'")
        return PassthroughController("local", plants, n_meas, local_settings=settings)
    return PassthroughController("none", plants, n_meas)
