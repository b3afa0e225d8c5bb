"""IEEE 1547-2018 local control at each inverter: volt-var and volt-watt.

Defaults (IEEE Std 1547-2018, Category B; Tables 8 and 10 of the standard):

- **Volt-var** (voltage–reactive power mode): ``V1..V4 = 0.92, 0.98, 1.02, 1.08`` pu
  (with ``V_ref = 1.0`` pu), ``Q1..Q4 = +44 %, 0, 0, −44 %`` of the nameplate apparent power
  (positive = injection, generator sign: injection at low voltage, absorption at high
  voltage); open-loop response time 5 s (adjustable 1–90 s).
- **Volt-watt** (voltage–active power mode): ``V1 = 1.06``, ``V2 = 1.10`` pu,
  ``P1 = P_rated``, ``P2 = min(0.2·P_rated, P_min)`` for a DER that only generates, which is
  0 for a PV inverter with ``P_min = 0``; open-loop response time 10 s (adjustable 0.5–60 s).
  Beyond ``V2`` the limit stays at ``P2``; below ``V1`` there is no limit.

Curves are piecewise linear with flat ends. The open-loop response time is the time to
reach 90 % of a step change, so each mode acts as a first-order lag with time constant
``τ = T_response / ln 10``. Autonomous ``V_ref`` adjustment is not modelled (the standard
has it disabled by default).

Conventions here: rated active power = the converter rating ``s_kva``; reactive power
takes priority over active power within the rating (``priority="reactive"``, as the
standard permits), and ``|q| <= ζ p`` (``PF_min``) always holds, so at night (``p = 0``) a
PV inverter gives no reactive power. P-only converters get ``q = 0``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.control.types import PlantSpec
from voltsense.errors import ConfigError, InputDataError

__all__ = [
    "LocalInverterControl",
    "LocalOutput",
    "LocalSettings",
    "first_order_gain",
    "volt_var_q_frac",
    "volt_watt_p_frac",
]

FloatArray = NDArray[np.float64]

VOLT_VAR_V_PU = (0.92, 0.98, 1.02, 1.08)
VOLT_VAR_Q_FRAC = (0.44, 0.0, 0.0, -0.44)
VOLT_VAR_RESPONSE_S = 5.0
VOLT_WATT_V_PU = (1.06, 1.10)
VOLT_WATT_P_FRAC = (1.0, 0.0)
VOLT_WATT_RESPONSE_S = 10.0


def volt_var_q_frac(
    vm_pu: ArrayLike,
    v_pu: Sequence[float] = VOLT_VAR_V_PU,
    q_frac: Sequence[float] = VOLT_VAR_Q_FRAC,
) -> FloatArray:
    """Volt-var curve: reactive power as a fraction of the rated apparent power.

    Parameters
    ----------
    vm_pu : array_like
        Voltage magnitude at the inverter [pu].
    v_pu : sequence of 4 float
        Breakpoints ``V1 < V2 <= V3 < V4`` [pu].
    q_frac : sequence of 4 float
        ``Q1..Q4`` as fractions of the rated apparent power [-] (positive = injection).

    Returns
    -------
    ndarray
        ``Q / S_rated`` [-], the shape of ``vm_pu``; flat beyond ``V1`` and ``V4``.
    """
    return np.asarray(
        np.interp(np.asarray(vm_pu, dtype=np.float64), v_pu, q_frac), dtype=np.float64
    )


def volt_watt_p_frac(
    vm_pu: ArrayLike,
    v_pu: Sequence[float] = VOLT_WATT_V_PU,
    p_frac: Sequence[float] = VOLT_WATT_P_FRAC,
) -> FloatArray:
    """Volt-watt curve: active power limit as a fraction of rated (or available) power.

    Parameters
    ----------
    vm_pu : array_like
        Voltage magnitude at the inverter [pu].
    v_pu : sequence of 2 float
        ``V1 < V2`` [pu].
    p_frac : sequence of 2 float
        ``P1, P2`` as fractions [-] (``P1 = 1``: no limit below ``V1``).

    Returns
    -------
    ndarray
        Limit fraction [-], the shape of ``vm_pu``; flat beyond ``V1`` and ``V2``.
    """
    return np.asarray(
        np.interp(np.asarray(vm_pu, dtype=np.float64), v_pu, p_frac), dtype=np.float64
    )


def first_order_gain(dt_s: float, response_s: float) -> float:
    """Discrete gain ``1 − 10^(−dt/T)`` of a first-order lag reaching 90 % in ``T`` seconds.

    ``x ← x + gain·(target − x)`` is exact for a target held constant over ``dt_s``.
    A response time of 0 gives gain 1 (instantaneous).
    """
    if response_s <= 0:
        return 1.0
    return 1.0 - 10.0 ** (-dt_s / response_s)


@dataclass(frozen=True)
class LocalSettings:
    """Settings of the IEEE 1547-2018 local control (defaults: Category B).

    Parameters
    ----------
    volt_var : bool
        Enable volt-var.
    volt_var_v_pu, volt_var_q_frac : tuple of 4 float
        Volt-var breakpoints [pu] and reactive power fractions of rated S [-].
    volt_var_response_s : float
        Volt-var open-loop response time (90 %) [s].
    volt_watt : bool
        Enable volt-watt.
    volt_watt_v_pu, volt_watt_p_frac : tuple of 2 float
        Volt-watt breakpoints [pu] and active power fractions [-].
    volt_watt_response_s : float
        Volt-watt open-loop response time (90 %) [s].
    volt_watt_reference : {"rated", "available"}
        Fractions of the rated power (the standard) or of the available power.
    priority : {"reactive", "active"}
        Which power is kept when the rating binds.
    """

    volt_var: bool = True
    volt_var_v_pu: tuple[float, float, float, float] = VOLT_VAR_V_PU
    volt_var_q_frac: tuple[float, float, float, float] = VOLT_VAR_Q_FRAC
    volt_var_response_s: float = VOLT_VAR_RESPONSE_S
    volt_watt: bool = True
    volt_watt_v_pu: tuple[float, float] = VOLT_WATT_V_PU
    volt_watt_p_frac: tuple[float, float] = VOLT_WATT_P_FRAC
    volt_watt_response_s: float = VOLT_WATT_RESPONSE_S
    volt_watt_reference: Literal["rated", "available"] = "rated"
    priority: Literal["reactive", "active"] = "reactive"

    def __post_init__(self) -> None:
        problems: list[str] = []

        def curve(name: str, value: Any, n: int) -> tuple[float, ...] | None:
            try:
                out = tuple(float(v) for v in value)
            except (TypeError, ValueError):
                problems.append(f"{name}={value!r} must be {n} numbers")
                return None
            if len(out) != n or not all(math.isfinite(v) for v in out):
                problems.append(f"{name}={value!r} must be {n} finite numbers")
                return None
            object.__setattr__(self, name, out)
            return out

        vv = curve("volt_var_v_pu", self.volt_var_v_pu, 4)
        if vv is not None and not (vv[0] < vv[1] <= vv[2] < vv[3]):
            problems.append(f"volt_var_v_pu={vv} must satisfy V1 < V2 <= V3 < V4")
        qv = curve("volt_var_q_frac", self.volt_var_q_frac, 4)
        if qv is not None and not all(-1.0 <= v <= 1.0 for v in qv):
            problems.append(f"volt_var_q_frac={qv} must lie in [-1, 1]")
        wv = curve("volt_watt_v_pu", self.volt_watt_v_pu, 2)
        if wv is not None and not wv[0] < wv[1]:
            problems.append(f"volt_watt_v_pu={wv} must satisfy V1 < V2")
        wp = curve("volt_watt_p_frac", self.volt_watt_p_frac, 2)
        if wp is not None and not all(0.0 <= v <= 1.0 for v in wp):
            problems.append(f"volt_watt_p_frac={wp} must lie in [0, 1]")
        for name in ("volt_var_response_s", "volt_watt_response_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                problems.append(f"{name}={value!r} must be a finite number >= 0 [s]")
        if self.volt_watt_reference not in ("rated", "available"):
            problems.append(
                f"volt_watt_reference={self.volt_watt_reference!r} is not allowed; "
                "allowed: 'rated', 'available'"
            )
        if self.priority not in ("reactive", "active"):
            problems.append(
                f"priority={self.priority!r} is not allowed; allowed: 'reactive', 'active'"
            )
        for name in ("volt_var", "volt_watt"):
            if not isinstance(getattr(self, name), bool):
                problems.append(f"{name}={getattr(self, name)!r} must be true or false")
        if problems:
            raise ConfigError(problems, source="local control settings")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], *, source: str = "local") -> LocalSettings:
        """Settings from a mapping (a scenario table), rejecting unknown keys."""
        allowed = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - allowed)
        if unknown:
            raise ConfigError(
                [f"unknown key {k!r}; allowed: {', '.join(sorted(allowed))}" for k in unknown],
                source=source,
            )
        return cls(**dict(values))


class LocalOutput(NamedTuple):
    """Output of one local-control step (unpacks as ``p_kw, q_kvar``)."""

    p_kw: FloatArray
    q_kvar: FloatArray


class LocalInverterControl:
    """Stateful IEEE 1547-2018 volt-var / volt-watt control of a set of inverters.

    Parameters
    ----------
    plants : sequence of PlantSpec
    settings : LocalSettings

    Notes
    -----
    The curve outputs (``Q/S`` target and the volt-watt limit fraction) pass through
    first-order lags; the state starts at ``q = 0`` and no limit (``reset``). The active
    power follows the available power instantly below the (lagged) volt-watt limit.
    """

    def __init__(self, plants: Sequence[PlantSpec], settings: LocalSettings | None = None) -> None:
        self.plants = tuple(plants)
        self.settings = settings if settings is not None else LocalSettings()
        self._s = np.array([p.s_kva for p in self.plants])
        self._zeta = np.array([p.zeta for p in self.plants])
        self._sin_phi = np.array([math.sqrt(max(0.0, 1.0 - p.pf_min**2)) for p in self.plants])
        self._q_control = np.array([p.q_control for p in self.plants], dtype=bool)
        self.reset()

    def reset(self) -> None:
        """Back to the initial state: no reactive power, no volt-watt limit."""
        n = len(self.plants)
        self.q_frac_state = np.zeros(n)
        self.p_frac_state = np.ones(n)

    def step(self, vm_pu_local: ArrayLike, p_avail_kw: ArrayLike, dt_s: float) -> LocalOutput:
        """Advance by ``dt_s`` and return the inverters' output.

        Parameters
        ----------
        vm_pu_local : (n_pv,)
            Voltage measured at each inverter's terminals [pu]. NaN (a failed measurement)
            holds the previous state.
        p_avail_kw : (n_pv,)
            Available (MPP) active power [kW]; NaN or negative read as 0.
        dt_s : float
            Time step [s] (> 0).

        Returns
        -------
        LocalOutput
            ``p_kw``, ``q_kvar`` (n_pv,) [kW], [kvar], generator sign.
        """
        n = len(self.plants)
        vm = np.asarray(vm_pu_local, dtype=np.float64)
        avail = np.asarray(p_avail_kw, dtype=np.float64)
        if vm.shape != (n,) or avail.shape != (n,):
            raise InputDataError(
                f"LocalInverterControl.step: vm_pu_local {vm.shape} and p_avail_kw "
                f"{avail.shape} must both be ({n},)"
            )
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise InputDataError(f"LocalInverterControl.step: dt_s={dt_s!r} must be > 0")
        avail = np.where(np.isfinite(avail), np.maximum(avail, 0.0), 0.0)
        st = self.settings
        known = np.isfinite(vm)
        vm_safe = np.where(known, vm, 1.0)
        if st.volt_var:
            target_q = np.where(
                self._q_control, volt_var_q_frac(vm_safe, st.volt_var_v_pu, st.volt_var_q_frac), 0.0
            )
            gain = first_order_gain(dt_s, st.volt_var_response_s)
            self.q_frac_state = np.where(
                known, self.q_frac_state + gain * (target_q - self.q_frac_state), self.q_frac_state
            )
        if st.volt_watt:
            target_p = volt_watt_p_frac(vm_safe, st.volt_watt_v_pu, st.volt_watt_p_frac)
            gain = first_order_gain(dt_s, st.volt_watt_response_s)
            self.p_frac_state = np.where(
                known, self.p_frac_state + gain * (target_p - self.p_frac_state), self.p_frac_state
            )
        reference = self._s if st.volt_watt_reference == "rated" else avail
        p = np.minimum(np.minimum(avail, self.p_frac_state * reference), self._s)
        q_wanted = np.where(self._q_control, self.q_frac_state * self._s, 0.0)
        if st.priority == "reactive":
            q_mag = np.minimum(
                np.abs(q_wanted), np.minimum(self._zeta * p, self._sin_phi * self._s)
            )
            p = np.minimum(p, np.sqrt(np.maximum(self._s**2 - q_mag**2, 0.0)))
        else:
            q_mag = np.minimum(
                np.abs(q_wanted),
                np.minimum(self._zeta * p, np.sqrt(np.maximum(self._s**2 - p**2, 0.0))),
            )
        q = np.sign(q_wanted) * q_mag
        return LocalOutput(p_kw=p, q_kvar=q)
