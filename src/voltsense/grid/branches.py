"""Two-port admittance models of lines and two-winding transformers, in per unit.

Each model returns the four admittances of a branch,

    | I_f |   | y_ff  y_ft | | V_f |
    | I_t | = | y_tf  y_tt | | V_t |

per branch (vectorised), on the network's power base and each bus's own voltage base.
The transformer model is the one pandapower's power flow uses by default (``trafo_model="t"``):
the short-circuit impedance split half and half around the magnetising branch, behind an ideal
transformer with complex ratio ``N = ratio * exp(j * shift)`` on the high-voltage side, tap changes
applied to the rated voltages as pandapower does ("Ratio"/"Symmetrical" and "Ideal" tap changers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]


@dataclass(frozen=True)
class BranchAdmittance:
    """Per-unit two-port admittances of a set of branches (all arrays shaped ``(n_branch,)``)."""

    y_ff: ComplexArray
    y_ft: ComplexArray
    y_tf: ComplexArray
    y_tt: ComplexArray


def line_admittance(
    r_ohm: FloatArray,
    x_ohm: FloatArray,
    g_s: FloatArray,
    b_s: FloatArray,
    base_kv: FloatArray,
    s_base_mva: float,
) -> BranchAdmittance:
    """Pi-model admittances of lines from their total series impedance and shunt admittance.

    Parameters
    ----------
    r_ohm, x_ohm : array
        Total series resistance and reactance of each line [Ω].
    g_s, b_s : array
        Total shunt conductance and susceptance of each line [S], half at each end.
    base_kv : array
        Voltage base of the line's buses [kV].
    s_base_mva : float
        Power base [MVA].
    """
    z_base = np.square(base_kv) / s_base_mva
    y_series = 1.0 / ((r_ohm + 1j * x_ohm) / z_base)
    y_half = (g_s + 1j * b_s) * z_base / 2.0
    y_self = np.asarray(y_series + y_half, dtype=complex)
    y_mutual = np.asarray(-y_series, dtype=complex)
    return BranchAdmittance(y_ff=y_self, y_ft=y_mutual, y_tf=y_mutual, y_tt=y_self.copy())


def transformer_admittance(
    *,
    z_series_pu: ComplexArray,
    y_magnetising_pu: ComplexArray,
    hv_share: FloatArray,
    ratio: FloatArray,
    shift_degree: FloatArray,
) -> BranchAdmittance:
    """T-model transformer admittances behind an ideal transformer on the high-voltage side.

    Parameters
    ----------
    z_series_pu : complex array
        Short-circuit impedance referred to the low-voltage bus base [pu].
    y_magnetising_pu : complex array
        Magnetising admittance ``g + jb`` (``b < 0`` for an inductive branch) [pu].
    hv_share : array
        Share of the series impedance on the high-voltage side of the magnetising branch.
    ratio : array
        Off-nominal ratio (rated ratio with tap over the ratio of the bus voltage bases).
    shift_degree : array
        Phase shift of the low-voltage side behind the high-voltage side [°].
    """
    n_complex = ratio * np.exp(1j * np.deg2rad(shift_degree))
    y_hv = 1.0 / (z_series_pu * hv_share)
    y_lv = 1.0 / (z_series_pu * (1.0 - hv_share))
    y_sum = y_hv + y_lv + y_magnetising_pu
    # Kron reduction of the middle node of the T.
    y_aa = y_hv - y_hv * y_hv / y_sum
    y_bb = y_lv - y_lv * y_lv / y_sum
    y_ab = -y_hv * y_lv / y_sum
    return BranchAdmittance(
        y_ff=y_aa / np.abs(n_complex) ** 2,
        y_ft=y_ab / np.conj(n_complex),
        y_tf=y_ab / n_complex,
        y_tt=y_bb,
    )


def open_end_shunt(branch: BranchAdmittance, *, open_at: str) -> ComplexArray:
    """Admittance seen from the closed end of branches whose other end is open.

    A branch with an open switch at one end still loads the other end with its shunt
    admittance (line charging, magnetising current): the Kron reduction of the open end.
    """
    if open_at == "to":
        return branch.y_ff - branch.y_ft * branch.y_tf / branch.y_tt
    if open_at == "from":
        return branch.y_tt - branch.y_tf * branch.y_ft / branch.y_ff
    raise ValueError(f"open_at must be 'from' or 'to', not {open_at!r}")
