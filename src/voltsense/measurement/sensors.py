"""What the controller sees: PMU voltage phasors and P, Q from transducer-grade phasors.

Error model
-----------
Every measured bus has a voltage transducer (IEC 61869-3, class 0.2 by default: ratio error
±0.2 %, phase displacement ±10 min); every injection bus has a current transducer on its
feeder (IEC 61869-2, class 0.5: ±0.5 %, ±30 min). A transducer multiplies the true phasor by
``(1 + ε) e^{jδ}``, with the ratio error ``ε`` and the phase displacement ``δ`` each the sum of

* a fixed per-sensor bias, drawn once per sensor (the same on every day: it is hardware), and
* white noise, drawn for every PMU report,

both zero-mean normal with ``σ_bias² + σ_noise² = (limit / 3)²``: 3σ at the class limit.
``noise_share`` is the share ``σ_noise² / (limit / 3)²``.

PMUs report every 100 ms (``report_rate_hz``); the twin runs at 1 s, so the reports of one
second see the same true phasor and are reduced to one value by averaging them (white noise
std divided by ``sqrt(report_rate_hz)``, exactly, since a mean of normals is normal) or by
decimation (keep one report: the full per-report std). Biases are not reduced.

Powers come from the noisy phasors: the true current phasor of an injection is
``I = conj(S / V)`` with ``S = p + jq`` (generator sign), and the measured power is
``S_m = V_m conj(I_m) = S (1 + ε_V)(1 + ε_I) e^{j(δ_V − δ_I)}``: to first order the
relative P error is ``ε_V + ε_I`` and a phase error turns P into Q (``ΔQ ≈ P (δ_V − δ_I)``).

Dropouts: each measured bus's device loses whole seconds (all its channels are NaN) in bursts
of geometric length (mean ``dropout_mean_s``) starting at a rate that makes the long-run lost
share ``dropout_rate``.

Randomness and increments: the model draws every number of one second from one uniform row
of a fixed width (normals by the inverse CDF), so measuring second by second, block by block
or the whole day at once gives the same numbers for the same seed. The true arrays are only
read, never written.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.special
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import ConfigError, InputDataError
from voltsense.scenario.config import MeasurementSettings, Scenario
from voltsense.scenario.profiles import stream

__all__ = [
    "Measurements",
    "SensorBiases",
    "SensorModel",
    "SensorSigmas",
    "WeatherMeasurements",
]

FloatArray = NDArray[np.float64]
_MIN_RAD = np.pi / (180.0 * 60.0)  # one minute of arc in radians


def _ro(a: FloatArray) -> FloatArray:
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class Measurements:
    """Measured values of one block of seconds (arrays shaped like the true input's time axis).

    Attributes
    ----------
    start : int
        Position of the first row, in seconds since the model started measuring.
    pmu_buses : tuple of str
        Columns of ``vm_pu`` and ``va_degree``.
    injection_buses : tuple of str
        Columns of ``p_kw`` and ``q_kvar``.
    vm_pu, va_degree : array (T, n_pmu) or (n_pmu,)
        Measured voltage magnitude [pu] and angle [°]; NaN where the device dropped out.
    p_kw, q_kvar : array (T, n_inj) or (n_inj,)
        Measured injections, generator sign [kW], [kvar]; NaN where the device dropped out.
    """

    start: int
    pmu_buses: tuple[str, ...]
    injection_buses: tuple[str, ...]
    vm_pu: FloatArray
    va_degree: FloatArray
    p_kw: FloatArray
    q_kvar: FloatArray

    @property
    def n_steps(self) -> int:
        """Number of seconds in the block (1 for a single row)."""
        return 1 if self.vm_pu.ndim == 1 else int(self.vm_pu.shape[0])


@dataclass(frozen=True)
class WeatherMeasurements:
    """Measured ``ghi`` [W/m²] and ``temp_air`` [°C] of one block (shaped like the input)."""

    start: int
    ghi: FloatArray
    temp_air: FloatArray


@dataclass(frozen=True)
class SensorBiases:
    """The fixed errors of each sensor (drawn once from the scenario's bias stream).

    Attributes
    ----------
    voltage_buses : tuple of str
        Buses with a voltage transducer (PMU buses, then injection-only buses).
    voltage_ratio, voltage_phase_rad : array (n_v,)
        Ratio error [1] and phase displacement [rad] of each voltage transducer.
    current_ratio, current_phase_rad : array (n_inj,)
        Same for the current transducer of each injection bus.
    ghi_ratio : float
        Relative pyranometer error [1].
    temp_air_c : float
        Thermometer offset [°C].
    """

    voltage_buses: tuple[str, ...]
    voltage_ratio: FloatArray
    voltage_phase_rad: FloatArray
    current_ratio: FloatArray
    current_phase_rad: FloatArray
    ghi_ratio: float
    temp_air_c: float


@dataclass(frozen=True)
class SensorSigmas:
    """Standard deviations of the error terms, at the 1-s output (after the reduction).

    Ratio errors are relative [1]; phase errors in radians. ``*_noise`` is the white part
    of one 1-s value, ``*_bias`` the fixed part's spread across sensors.
    """

    voltage_ratio_noise: float
    voltage_ratio_bias: float
    voltage_phase_noise: float
    voltage_phase_bias: float
    current_ratio_noise: float
    current_ratio_bias: float
    current_phase_noise: float
    current_phase_bias: float
    ghi_ratio_noise: float
    ghi_ratio_bias: float
    temp_air_noise: float
    temp_air_bias: float


def _split(limit: float, share: float) -> tuple[float, float]:
    """(noise, bias) standard deviations for a class limit at 3 sigma."""
    sigma = limit / 3.0
    return sigma * float(np.sqrt(share)), sigma * float(np.sqrt(1.0 - share))


class SensorModel:
    """Transducer and PMU error model with its own seeded random streams (see the module doc).

    Parameters
    ----------
    bus_names : sequence of str
        Column order of the true per-bus arrays.
    pmu_buses : sequence of str
        Buses whose voltage phasor is reported.
    injection_buses : sequence of str
        Buses whose P, Q are measured.
    settings : MeasurementSettings
        Classes, noise shares, reporting, dropouts.
    seed : int
        Root seed (the scenario's).
    key : str
        Key of the noise streams (for example the date): different keys give independent
        noise with the same sensor biases.

    Notes
    -----
    The model is stateful only in its position (seconds measured so far), the random
    streams and the dropouts in progress. Calls must be consecutive blocks of time.
    """

    def __init__(
        self,
        *,
        bus_names: Sequence[str],
        pmu_buses: Sequence[str],
        injection_buses: Sequence[str],
        settings: MeasurementSettings,
        seed: int,
        key: str = "",
    ) -> None:
        self.bus_names = tuple(bus_names)
        self.pmu_buses = tuple(pmu_buses)
        self.injection_buses = tuple(injection_buses)
        self.settings = settings
        pos = {b: k for k, b in enumerate(self.bus_names)}
        unknown = [b for b in (*self.pmu_buses, *self.injection_buses) if b not in pos]
        if unknown:
            raise ConfigError(
                f"sensor buses {', '.join(map(repr, unknown))} are not in bus_names "
                f"({', '.join(self.bus_names)})"
            )
        extra = [b for b in self.injection_buses if b not in self.pmu_buses]
        self.voltage_buses: tuple[str, ...] = (*self.pmu_buses, *extra)
        v_pos = {b: k for k, b in enumerate(self.voltage_buses)}
        self._v_bus = np.array([pos[b] for b in self.voltage_buses], dtype=np.int64)
        self._pmu_v = np.arange(len(self.pmu_buses), dtype=np.int64)
        self._inj_bus = np.array([pos[b] for b in self.injection_buses], dtype=np.int64)
        self._inj_v = np.array([v_pos[b] for b in self.injection_buses], dtype=np.int64)
        n_v, n_i = len(self.voltage_buses), len(self.injection_buses)

        s = settings
        reduce = float(np.sqrt(s.report_rate_hz)) if s.reporting == "average" else 1.0
        vr_n, vr_b = _split(s.voltage.ratio_limit_pct / 100.0, s.voltage.noise_share)
        vp_n, vp_b = _split(s.voltage.phase_limit_min * _MIN_RAD, s.voltage.noise_share)
        ir_n, ir_b = _split(s.current.ratio_limit_pct / 100.0, s.current.noise_share)
        ip_n, ip_b = _split(s.current.phase_limit_min * _MIN_RAD, s.current.noise_share)
        gr_n, gr_b = _split(s.weather.ghi_limit_pct / 100.0, s.weather.noise_share)
        ta_n, ta_b = _split(s.weather.temp_air_limit_c, s.weather.noise_share)
        on = 1.0 if s.errors else 0.0
        # white noise is reduced by averaging the reports of a second; the meteo box is
        # read once per second
        self.sigmas = SensorSigmas(
            voltage_ratio_noise=on * vr_n / reduce,
            voltage_ratio_bias=on * vr_b,
            voltage_phase_noise=on * vp_n / reduce,
            voltage_phase_bias=on * vp_b,
            current_ratio_noise=on * ir_n / reduce,
            current_ratio_bias=on * ir_b,
            current_phase_noise=on * ip_n / reduce,
            current_phase_bias=on * ip_b,
            ghi_ratio_noise=on * gr_n,
            ghi_ratio_bias=on * gr_b,
            temp_air_noise=on * ta_n,
            temp_air_bias=on * ta_b,
        )
        sg = self.sigmas
        bias_rng = stream(seed, "sensors", "bias")
        z = bias_rng.standard_normal(2 * n_v + 2 * n_i + 2)
        self.biases = SensorBiases(
            voltage_buses=self.voltage_buses,
            voltage_ratio=_ro(z[:n_v] * sg.voltage_ratio_bias),
            voltage_phase_rad=_ro(z[n_v : 2 * n_v] * sg.voltage_phase_bias),
            current_ratio=_ro(z[2 * n_v : 2 * n_v + n_i] * sg.current_ratio_bias),
            current_phase_rad=_ro(z[2 * n_v + n_i : 2 * n_v + 2 * n_i] * sg.current_phase_bias),
            ghi_ratio=float(z[-2] * sg.ghi_ratio_bias),
            temp_air_c=float(z[-1] * sg.temp_air_bias),
        )
        self._rng = stream(seed, "sensors", "noise", key)
        self._weather_rng = stream(seed, "sensors", "weather", key)
        self._n_cols = 2 * n_v + 2 * n_i + 2 * n_v  # noise (V, I) + dropout (start, length)
        self._position = 0
        self._weather_position = 0
        rate = s.dropout_rate if s.errors else 0.0
        self._p_start = -np.log1p(-rate) / s.dropout_mean_s if rate > 0 else 0.0
        self._drop_until = np.zeros(n_v, dtype=np.int64)  # absolute second a dropout ends
        # error factors of the seconds [buf_start, buf_end), drawn in fixed chunks
        self._buf_start = 0
        self._buf_end = 0
        self._fv = np.zeros((0, n_v), dtype=complex)  # (1 + eps_v) e^{j delta_v}, NaN if lost
        self._fi = np.zeros((0, n_i), dtype=complex)  # conj((1 + eps_i) e^{j delta_i})

    @classmethod
    def from_scenario(
        cls,
        scenario: Scenario,
        *,
        bus_names: Sequence[str] | None = None,
        date: dt.date | None = None,
    ) -> SensorModel:
        """The sensors of a scenario, with the noise streams of ``date`` (default its day).

        Biases depend only on the scenario's seed (the same hardware every day); the noise
        depends on the date too, so the day and the previous day get independent noise.
        """
        m = scenario.measurement
        day = scenario.time.date if date is None else date
        return cls(
            bus_names=scenario.bus_names if bus_names is None else bus_names,
            pmu_buses=m.pmu_buses,
            injection_buses=m.injection_buses,
            settings=m,
            seed=scenario.seed,
            key=day.isoformat(),
        )

    @property
    def position(self) -> int:
        """Seconds measured so far (the ``start`` of the next block)."""
        return self._position

    # ------------------------------------------------------------------------------------

    def _normals(self, u: FloatArray) -> FloatArray:
        return np.asarray(scipy.special.ndtri(np.maximum(u, 2.0**-54)), dtype=float)

    def _check(self, name: str, a: ArrayLike) -> FloatArray:
        x = np.asarray(a, dtype=float)
        n = len(self.bus_names)
        if x.ndim not in (1, 2) or x.shape[-1] != n:
            raise InputDataError(
                f"{name}: expected shape (T, {n}) or ({n},) in bus_names order, got {x.shape}"
            )
        return x

    def measure(
        self, vm_pu: ArrayLike, va_degree: ArrayLike, p_kw: ArrayLike, q_kvar: ArrayLike
    ) -> Measurements:
        """Measure the next second(s) of the true state.

        Parameters
        ----------
        vm_pu, va_degree : array (T, n_bus) or (n_bus,)
            True voltage magnitude [pu] and angle [°] at every bus (``bus_names`` order).
        p_kw, q_kvar : array (T, n_bus) or (n_bus,)
            True net injections at every bus (PV included), generator sign [kW], [kvar].

        Returns
        -------
        Measurements
            Shaped like the inputs' time axis; the inputs are not modified.
        """
        vm = np.asarray(vm_pu, dtype=float)
        va = np.asarray(va_degree, dtype=float)
        p = np.asarray(p_kw, dtype=float)
        q = np.asarray(q_kvar, dtype=float)
        arrays = (vm, va, p, q)
        shape = vm.shape
        n_bus = len(self.bus_names)
        if (
            len(shape) not in (1, 2)
            or shape[-1] != n_bus
            or va.shape != shape
            or p.shape != shape
            or q.shape != shape
        ):
            for name, a in zip(("vm_pu", "va_degree", "p_kw", "q_kvar"), arrays, strict=True):
                self._check(name, a)
            raise InputDataError(
                "vm_pu, va_degree, p_kw and q_kvar must have the same shape, got "
                + ", ".join(str(a.shape) for a in arrays)
            )
        single = len(shape) == 1
        t_count = 1 if single else shape[0]
        fv, fi = self._factors(t_count)
        if single:
            fv, fi = fv[0], fi[0]
        # the same elementwise formulas for one row (n_bus,) and a block (T, n_bus)
        v_bus, inj_v = self._v_bus, self._inj_v
        inj_bus = self._inj_bus
        v_true = vm.take(v_bus, axis=-1) * np.exp(1j * np.radians(va.take(v_bus, axis=-1)))
        v_meas = v_true * fv
        s_true = p.take(inj_bus, axis=-1) + 1j * q.take(inj_bus, axis=-1)
        # conj(I) = S / V (a solved grid has no zero voltage; NaN stays NaN)
        s_meas = v_meas.take(inj_v, axis=-1) * (s_true / v_true.take(inj_v, axis=-1) * fi)
        v_pmu = v_meas[..., : len(self.pmu_buses)]
        start = self._position
        self._position += t_count
        return Measurements(
            start=start,
            pmu_buses=self.pmu_buses,
            injection_buses=self.injection_buses,
            vm_pu=_ro(np.abs(v_pmu)),
            va_degree=_ro(np.degrees(np.arctan2(v_pmu.imag, v_pmu.real))),
            p_kw=_ro(np.ascontiguousarray(s_meas.real)),
            q_kvar=_ro(np.ascontiguousarray(s_meas.imag)),
        )

    def seek(self, position: int) -> None:
        """Measure again from second ``position`` of this model's stream.

        The same seconds get the same errors: a simulation that recomputes the rest of a
        block (after an event-triggered cycle changed the setpoints) re-measures it with the
        noise it had. ``position`` must lie in the current buffer, at or after the start of
        the last block measured.
        """
        if not self._buf_start <= position <= self._position:
            raise InputDataError(
                f"seek({position}): only positions {self._buf_start}..{self._position} "
                "(the current block) can be measured again"
            )
        self._position = int(position)

    _CHUNK = 3600

    def _factors(self, t_count: int) -> tuple[NDArray[np.complex128], NDArray[np.complex128]]:
        """The error factors of the next ``t_count`` seconds (drawn chunk by chunk)."""
        lo = self._position - self._buf_start
        hi = lo + t_count
        if self._position + t_count > self._buf_end:
            need = self._position + t_count - self._buf_end
            chunks = -(-need // self._CHUNK)
            new = [self._draw_chunk() for _ in range(chunks)]
            self._fv = np.concatenate([self._fv[lo:], *(c[0] for c in new)])
            self._fi = np.concatenate([self._fi[lo:], *(c[1] for c in new)])
            self._buf_start = self._position
            lo, hi = 0, t_count
        return self._fv[lo:hi], self._fi[lo:hi]

    def _draw_chunk(self) -> tuple[NDArray[np.complex128], NDArray[np.complex128]]:
        """Draw the next chunk of seconds: one uniform row per second, fixed width."""
        n_v, n_i = len(self.voltage_buses), len(self.injection_buses)
        rows = self._CHUNK
        u = self._rng.random((rows, self._n_cols))
        z = self._normals(u[:, : 2 * n_v + 2 * n_i])
        sg, b = self.sigmas, self.biases
        eps_v = b.voltage_ratio + sg.voltage_ratio_noise * z[:, :n_v]
        dlt_v = b.voltage_phase_rad + sg.voltage_phase_noise * z[:, n_v : 2 * n_v]
        eps_i = b.current_ratio + sg.current_ratio_noise * z[:, 2 * n_v : 2 * n_v + n_i]
        dlt_i = b.current_phase_rad + sg.current_phase_noise * z[:, 2 * n_v + n_i :]
        fv = (1.0 + eps_v) * np.exp(1j * dlt_v)
        fi = (1.0 + eps_i) * np.exp(-1j * dlt_i)
        dropped = self._dropouts(u[:, 2 * n_v + 2 * n_i :], self._buf_end)
        if dropped is not None:
            fv[dropped] = np.nan
        self._buf_end += rows
        return fv, fi

    def _dropouts(self, u: FloatArray, first: int) -> NDArray[np.bool_] | None:
        """Dropout mask (rows, n_v) of the seconds from ``first``; None if dropouts are off."""
        if self._p_start <= 0.0:
            return None
        n_v = len(self.voltage_buses)
        u_start, u_len = u[:, :n_v], u[:, n_v:]
        t_abs = first + np.arange(u.shape[0], dtype=np.int64)[:, None]
        m = self.settings.dropout_mean_s
        if m > 1.0:
            # geometric length >= 1 with mean m, by the inverse CDF
            length = 1 + np.floor(np.log1p(-u_len) / np.log1p(-1.0 / m)).astype(np.int64)
        else:
            length = np.ones_like(u_len, dtype=np.int64)
        starts = u_start < self._p_start
        end = np.where(starts, t_abs + length, np.int64(-1))
        running = np.maximum(np.maximum.accumulate(end, axis=0), self._drop_until[None, :])
        self._drop_until = running[-1].copy()
        return np.asarray(running > t_abs)

    def measure_weather(self, ghi: ArrayLike, temp_air: ArrayLike) -> WeatherMeasurements:
        """Measure the next second(s) of ``ghi`` [W/m²] and ``temp_air`` [°C] (meteo box).

        ``ghi`` gets a relative error, ``temp_air`` an absolute one (bias + white noise);
        measured ``ghi`` is never negative. Its own stream: independent of :meth:`measure`.
        """
        g = np.asarray(ghi, dtype=float)
        ta = np.asarray(temp_air, dtype=float)
        if g.shape != ta.shape or g.ndim > 1:
            raise InputDataError(
                f"ghi and temp_air must be two arrays (T,) of one shape, got {g.shape}, {ta.shape}"
            )
        g1, t1 = np.atleast_1d(g), np.atleast_1d(ta)
        z = self._normals(self._weather_rng.random((g1.size, 2)))
        sg, b = self.sigmas, self.biases
        g_m = np.maximum(g1 * (1.0 + b.ghi_ratio + sg.ghi_ratio_noise * z[:, 0]), 0.0)
        t_m = t1 + b.temp_air_c + sg.temp_air_noise * z[:, 1]
        start = self._weather_position
        self._weather_position += g1.size
        return WeatherMeasurements(
            start=start, ghi=_ro(g_m.reshape(g.shape)), temp_air=_ro(t_m.reshape(g.shape))
        )
