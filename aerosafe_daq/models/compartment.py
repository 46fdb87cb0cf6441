"""The paper's multi-compartment model: nine well-mixed cells, 4-neighbour exchange, solved exactly.

Per cell ``i`` (volume ``V``, concentration ``C_i`` in normalized excess, time in s):

    V dC_i/dt = sum_j (alpha_ji C_j - alpha_ij C_i) - Q_i C_i - gamma omega_i C_i + m_i(t)

the paper's equation, with this small parametrization (every rate in 1/s, i.e. divided by V):

- Exchange ``alpha_ij / V = k_s + g F_ij(s) / V`` between 4-neighbours. ``k_s`` is an isotropic
  mixing rate per AC state ``s`` (``off`` and each fan level). ``F_ij`` is the AC's
  circulation: its fan flow (m3/h, known) times a fitted jet gain ``g`` (entrainment), along
  the line of cells the jet blows down from the unit's cell, split at the far wall into the
  neighbouring lanes, back along them and into the unit's cell again, so air is conserved in
  every cell.
- Loss ``Q_i / V = lambda_s`` (the same in every cell; per AC state): deposition, exhaust,
  leakage and the slow loss of the fog residue. Fog evaporates in two stages (REFERENCE.md
  section 7): a share ``v`` of each cough's mass is volatile and is lost at
  ``lambda_s + lambda_evap``; the rest at ``lambda_s``.
- Filter ``gamma omega / V = CADR(fan) / V``: the purifier as a known sink in its cell
  (``GridSpec.purifier_cadr_m3_h``), never fitted, so the model predicts purifier cells it never
  saw.
- Source: each cough an impulse of mass ``M`` (in cell volumes of normalized excess), a share
  ``f`` into the cough cell and ``1 - f`` into the cell it faces (all of it into the cough cell
  when it faces a wall).

With the rate matrix ``A`` of a condition (AC state and location, purifier cell and fan),
``C(t) = sum_k expm(A (t - t_k)) b_k``; through ``A = V diag(mu) V^-1`` that is
``V diag(exp(mu (t - t_k))) V^-1 b_k``, and a uniform loss only shifts ``mu``. Predictions
are the mean of ``C`` over each sample's bin ``[t - step/2, t + step/2)`` (how
:func:`~aerosafe_daq.models.data.load_trials` averages the 1 Hz data), also in closed form.
The rates are fitted by :func:`scipy.optimize.differential_evolution` (seeded, vectorized
over the population; rates searched in log10) on purifier-off trials, then polished by
L-BFGS-B. The objective (:class:`Objective`) is a deviance that weighs the decay tails that
set the MRT as much as the peaks, like the squared error of ``s asinh(y / s)``, but whose
slope is nought on average at the true curve whatever the noise (a quasi-likelihood: the
noisy samples are not transformed), divided by that of curves of zeros (a scale of one
whatever the normalization; the polish's tolerances are absolute).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, Self

import numpy as np
import pandas as pd
from threadpoolctl import ThreadpoolController

from .base import RATES_JSON, WEIGHTS_NPZ, Estimator, ModelError, Progress, register
from .data import HEADINGS, GridSpec, Normalization, Trials

OFF = "off"
COND_TOL = 1e8  # |V| |V^-1| above this: the eigenbasis is too ill-conditioned, use expm
POP_CHUNK = 8  # population members evaluated at once (bounds the temporaries' memory)


# ---- parameters -------------------------------------------------------------------------
@dataclass(frozen=True)
class ParamLayout:
    """Names and DE bounds of the parameter vector; ``log`` ones are searched as log10."""

    states: tuple[str, ...]
    """AC states with their own exchange and loss rate (``off`` and fan levels)."""
    jet: bool

    @property
    def names(self) -> list[str]:
        return ([f"exchange_{s}" for s in self.states] + (["jet_gain"] if self.jet else [])
                + [f"loss_{s}" for s in self.states]
                + ["volatile_share", "evaporation", "source_share", "source_mass"])

    BOUNDS = {"exchange": (-4.0, 0.0), "jet_gain": (-1.0, 1.5), "loss": (-5.0, -1.0),
              "volatile_share": (0.0, 1.0), "evaporation": (-3.0, 0.0),
              "source_share": (0.0, 1.0), "source_mass": (-2.0, 2.0)}
    LINEAR = ("volatile_share", "source_share")

    def bounds(self) -> list[tuple[float, float]]:
        return [self.BOUNDS[n.split("_")[0] if n.startswith(("exchange", "loss")) else n]
                for n in self.names]

    def decode(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Search vector(s) ``x`` (D, P) to rates (each (P,)), log10 undone."""
        out = {}
        for name, row in zip(self.names, np.atleast_2d(x.T).T, strict=True):
            out[name] = row if name in self.LINEAR else 10.0 ** row
        return out


def rates_to_dict(layout: ParamLayout, x: np.ndarray, grid: GridSpec) -> dict[str, Any]:
    """A fitted vector as named rates (1/s), every AC state of ``grid`` filled."""
    r = {k: float(v[0]) for k, v in layout.decode(x[:, None]).items()}
    states = _all_states(grid)
    seen = list(layout.states)
    pick = {s: s if s in seen else _nearest(s, seen, grid) for s in states}
    return {"exchange_per_s": {s: r[f"exchange_{pick[s]}"] for s in states},
            "loss_per_s": {s: r[f"loss_{pick[s]}"] for s in states},
            "jet_gain": r.get("jet_gain", 1.0), "volatile_share": r["volatile_share"],
            "evaporation_per_s": r["evaporation"], "source_share": r["source_share"],
            "source_mass": r["source_mass"], "fitted_states": seen}


def _all_states(grid: GridSpec) -> list[str]:
    return [OFF, *sorted(grid.ac_fans_m3_h, key=grid.ac_fans_m3_h.get)]


def _flow(grid: GridSpec, state: str) -> float:
    return 0.0 if state == OFF else grid.ac_fans_m3_h.get(state, 0.0)


def _nearest(state: str, seen: list[str], grid: GridSpec) -> str:
    """The fitted AC state with the closest fan flow (for states the data never had)."""
    return min(seen, key=lambda s: abs(_flow(grid, s) - _flow(grid, state)))


# ---- the rate matrix --------------------------------------------------------------------
def laplacian(grid: GridSpec) -> np.ndarray:
    """(C, C): unit exchange with every 4-neighbour, ``dC/dt = L C`` for rate 1 /s."""
    a = grid.adjacency().astype(float)
    return a - np.diag(a.sum(axis=0))


def jet_matrix(grid: GridSpec, location: str) -> np.ndarray:
    """(C, C): the AC circulation for a flow of one cell volume per second (module docstring)."""
    n = grid.n_cells
    flows = np.zeros((n, n))  # flows[i, j]: from cell i to cell j
    xy = grid.ac_positions_m.get(location)
    heading = grid.ac_directions.get(location)
    if xy is None or heading is None or not all(grid.room_m[:2]):
        return flows
    row = min(int(xy[1] / grid.room_m[1] * grid.rows), grid.rows - 1)
    col = min(int(xy[0] / grid.room_m[0] * grid.cols), grid.cols - 1)
    d_row, d_col = HEADINGS[heading]
    line = [(row, col)]
    while 0 <= line[-1][0] + d_row < grid.rows and 0 <= line[-1][1] + d_col < grid.cols:
        line.append((line[-1][0] + d_row, line[-1][1] + d_col))
    sides = [(d_col, d_row), (-d_col, -d_row)]  # perpendicular offsets
    lanes = [[(r + s[0], c + s[1]) for r, c in line] for s in sides
             if 0 <= line[0][0] + s[0] < grid.rows and 0 <= line[0][1] + s[1] < grid.cols]
    if len(line) < 2 or not lanes:
        return flows
    cell = lambda rc: grid.cell(*rc)  # noqa: E731
    for a, b in zip(line, line[1:], strict=False):
        flows[cell(a), cell(b)] += 1.0
    share = 1.0 / len(lanes)
    for lane in lanes:
        flows[cell(line[-1]), cell(lane[-1])] += share
        for a, b in zip(lane[::-1], lane[-2::-1], strict=False):
            flows[cell(a), cell(b)] += share
        flows[cell(lane[0]), cell(line[0])] += share
    return flows.T - np.diag(flows.sum(axis=1))


@dataclass(frozen=True)
class Condition:
    """What sets the rate matrix: the AC state and location, the purifier's cell and fan."""

    state: str
    location: str
    purifier_cell: int
    purifier_fan: int


def _conditions(frame: pd.DataFrame, grid: GridSpec) -> list[Condition]:
    out = []
    for r in frame.itertuples(index=False):
        on = bool(r.ac_power) and r.ac_fan != OFF
        out.append(Condition(r.ac_fan if on else OFF, r.ac_location if on else "",
                             grid.cell(r.purifier_row, r.purifier_col) if r.purifier_fan > 0
                             else -1, int(r.purifier_fan)))
    return out


def _sources(frame: pd.DataFrame, grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """One-hot (C, N) of each trial's cough cell and of the cell it faces (the cough cell
    itself when it faces a wall)."""
    n = len(frame)
    cough, faced = np.zeros((grid.n_cells, n)), np.zeros((grid.n_cells, n))
    for k, r in enumerate(frame.itertuples(index=False)):
        i = grid.cell(r.cough_row, r.cough_col)
        j = grid.faced_cell(r.cough_row, r.cough_col, r.orientation)
        cough[i, k] = 1.0
        faced[i if j is None else j, k] = 1.0
    return cough, faced


# ---- the exact solution -----------------------------------------------------------------
def _phi(mu: np.ndarray, t_s: np.ndarray, coughs: tuple[float, ...], half_s: float
         ) -> np.ndarray:
    """(..., T): sum over coughs ``t_k`` of the bin mean of ``exp(mu (s - t_k))`` over the
    part after ``t_k`` of ``[t - h, t + h)``, divided by ``2 h`` (the point value
    ``exp(mu (t - t_k))`` for ``t >= t_k`` when ``h = 0``)."""
    step = np.diff(t_s)
    if step.size and np.allclose(step, step[0], rtol=0, atol=1e-9 * max(1.0, step[0])):
        return sum(_phi_uniform(mu, float(t_s[0]), float(step[0]), t_s.size, tk, half_s)
                   for tk in coughs)
    return sum(_phi_general(mu, t_s, tk, half_s) for tk in coughs)


def _expm1_over(z: np.ndarray) -> np.ndarray:
    """``expm1(z) / z``, 1 at 0."""
    small = np.abs(z) < 1e-12
    return np.where(small, 1.0, np.expm1(z) / np.where(small, 1.0, z))


def _phi_uniform(mu: np.ndarray, t0: float, step: float, n: int, tk: float, half_s: float
                 ) -> np.ndarray:
    """:func:`_phi` of one cough on ``t0 + step * j``: the bins wholly after the cough are
    ``base * z^j`` with ``z = exp(mu step)`` (a running product, not an exp per sample)."""
    out = np.zeros((*mu.shape, n), complex)
    first = max(int(np.ceil((tk + half_s - t0) / step - 1e-9)), 0)  # first whole bin
    if first < n:
        base = np.exp(mu * (t0 + first * step - half_s - tk))
        if half_s > 0:
            base = base * _expm1_over(2 * half_s * mu)
        run = np.empty((*mu.shape, n - first), complex)
        run[..., 0] = base
        run[..., 1:] = np.exp(mu * step)[..., None]
        out[..., first:] = np.cumprod(run, axis=-1)
    part = first - 1  # the bin the cough falls in
    if half_s > 0 and 0 <= part < n and t0 + part * step + half_s > tk:
        width = t0 + part * step + half_s - tk
        out[..., part] = width * _expm1_over(mu * width) / (2 * half_s)
    return out


def _phi_general(mu: np.ndarray, t_s: np.ndarray, tk: float, half_s: float) -> np.ndarray:
    mu = mu[..., None]
    if half_s <= 0:
        after = t_s >= tk
        return np.where(after, np.exp(mu * np.where(after, t_s - tk, 0.0)), 0.0)
    lo = np.maximum(t_s - half_s, tk)
    width = np.clip(t_s + half_s - lo, 0.0, None)
    return np.exp(mu * (lo - tk)) * width * _expm1_over(mu * width) / (2 * half_s)


class _Problem:
    """Trials prepared for fast evaluation: one rate matrix per distinct condition, trials
    grouped by (condition, cough times)."""

    def __init__(self, grid: GridSpec, frame: pd.DataFrame, layout: ParamLayout):
        self.grid, self.layout = grid, layout
        self.lap = laplacian(grid)
        conditions = _conditions(frame, grid)
        self.conditions = sorted(set(conditions), key=lambda c: (c.state, c.location,
                                                                   c.purifier_cell, c.purifier_fan))
        vc = grid.cell_volume_m3
        self.jet = np.stack([_flow(grid, c.state) / 3600 / vc * jet_matrix(grid, c.location)
                             for c in self.conditions])
        self.sink = np.stack([np.diag(_sink(grid, c) / vc) for c in self.conditions])
        self.cough, self.faced = _sources(frame, grid)
        index = {c: k for k, c in enumerate(self.conditions)}
        groups: dict[tuple, list[int]] = {}
        for n, (c, times) in enumerate(zip(conditions, frame["cough_times_s"], strict=True)):
            groups.setdefault((index[c], tuple(float(t) for t in times)), []).append(n)
        self.groups = [(k, times, np.array(rows)) for (k, times), rows in groups.items()]
        self.n = len(frame)

    def matrices(self, r: dict[str, np.ndarray]) -> np.ndarray:
        """(P, K, C, C) transport matrices (exchange, jet, purifier; no uniform loss)."""
        p = len(r["source_mass"])
        ex = np.zeros((p, len(self.conditions)))
        for k, c in enumerate(self.conditions):
            ex[:, k] = r[f"exchange_{self._fit_state(c.state)}"]
        gain = r.get("jet_gain", np.ones(p))
        return (ex[:, :, None, None] * self.lap + gain[:, None, None, None] * self.jet
                - self.sink)

    def _fit_state(self, state: str) -> str:
        seen = list(self.layout.states)
        return state if state in seen else _nearest(state, seen, self.grid)

    def predict(self, x: np.ndarray, t_s: np.ndarray, half_s: float) -> np.ndarray:
        """(P, N, C, T) for search vectors ``x`` (D, P)."""
        with _blas().limit(limits=1, user_api="blas"):  # BLAS threads only slow products of
            return self._predict(x, t_s, half_s)  # this size (13x on two busy cores)

    def _predict(self, x: np.ndarray, t_s: np.ndarray, half_s: float) -> np.ndarray:
        r = self.layout.decode(x)
        a0 = self.matrices(r)
        p, k, c, _ = a0.shape
        mu, v = np.linalg.eig(a0.reshape(p * k, c, c))
        w = _inverse(v)
        bad = ~(np.abs(v).max(axis=(1, 2)) * np.abs(w).max(axis=(1, 2)) * c <= COND_TOL)
        mu, v, w = mu.reshape(p, k, c), v.reshape(p, k, c, c), w.reshape(p, k, c, c)
        out = np.empty((p, self.n, c, t_s.size))
        f, m = r["source_share"][:, None, None], r["source_mass"][:, None, None]
        sources = m * (f * self.cough + (1 - f) * self.faced)  # (P, C, N)
        phis = self._phis(r, mu, t_s, half_s)
        for ki, times, rows in self.groups:
            phi = phis[times][:, ki]  # (P, C, T)
            wb = np.ascontiguousarray(w[:, ki]) @ sources[:, :, rows]  # (P, C, n): eigenbasis
            # y[p, i, n, t] = sum_l V[p, i, l] wb[p, l, n] phi[p, l, t], as one matmul per p,
            # in real arithmetic: Re(U phi) = [Re U, -Im U] @ [Re phi; Im phi] (numpy's
            # stacked complex matmul is some 40x slower than the real one)
            u = v[:, ki][:, None, :, :] * wb.transpose(0, 2, 1)[:, :, None, :]  # (P, n, C, C)
            u = np.concatenate([u.real, -u.imag], axis=3).reshape(p, rows.size * c, 2 * c)
            y = u @ np.concatenate([phi.real, phi.imag], axis=1)  # (P, n C, T)
            out[:, rows] = y.reshape(p, rows.size, c, t_s.size)
        if bad.any():
            for pi in np.unique(np.nonzero(bad.reshape(p, k))[0]):
                out[pi] = self.predict_expm(x[:, pi], t_s, half_s)
        return out

    def _phis(self, r: dict[str, np.ndarray], mu: np.ndarray, t_s: np.ndarray,
              half_s: float) -> dict[tuple[float, ...], np.ndarray]:
        """Per distinct cough-time pattern, (P, K, C, T): both aerosol stages' :func:`_phi`
        weighted by their shares, for every condition at once."""
        loss = np.stack([r[f"loss_{self._fit_state(c.state)}"] for c in self.conditions],
                        axis=1)[:, :, None]  # (P, K, 1)
        vol = r["volatile_share"][:, None, None, None]
        stages = np.stack([mu - loss, mu - loss - r["evaporation"][:, None, None]])
        out = {}
        for times in {g[1] for g in self.groups}:
            both = _phi(stages, t_s, times, half_s)
            out[times] = (1 - vol) * both[0] + vol * both[1]
        return out

    def predict_expm(self, x: np.ndarray, t_s: np.ndarray, half_s: float) -> np.ndarray:
        """(N, C, T) for one vector ``x`` (D,) through ``scipy.linalg.expm`` (slow, robust)."""
        from scipy.linalg import expm

        r = self.layout.decode(x[:, None])
        a0 = self.matrices(r)[0]
        c = self.grid.n_cells
        out = np.zeros((self.n, c, t_s.size))
        f, m, vol = (float(r[k][0]) for k in ("source_share", "source_mass", "volatile_share"))
        for ki, times, rows in self.groups:
            b = m * (f * self.cough[:, rows] + (1 - f) * self.faced[:, rows])
            loss = float(r[f"loss_{self._fit_state(self.conditions[ki].state)}"][0])
            for share, extra in ((1 - vol, 0.0), (vol, float(r["evaporation"][0]))):
                a = a0[ki] - (loss + extra) * np.eye(c)
                for tk in times:
                    out[rows] += share * _bin_means_expm(a, b, t_s - tk, half_s, expm)
        return out


def _inverse(v: np.ndarray) -> np.ndarray:
    """Batched inverse; NaN for a singular matrix (a defective ``A``: expm takes over)."""
    try:
        return np.linalg.inv(v)
    except np.linalg.LinAlgError:
        out = np.full_like(v, np.nan)
        for i, m in enumerate(v):
            try:
                out[i] = np.linalg.inv(m)
            except np.linalg.LinAlgError:
                continue
        return out


def _bin_means_expm(a: np.ndarray, b: np.ndarray, t: np.ndarray, half_s: float, expm
                    ) -> np.ndarray:
    """(n, C, T) bin means (point values when ``h = 0``) of ``expm(a s) b`` over
    ``[t - h, t + h)`` clipped at 0, from ``expm([[a, I], [0, 0]] d) = [[e^{ad},
    int_0^d e^{au} du], [0, I]]`` stepped from one bin edge to the next (one expm per
    distinct step)."""
    c = a.shape[0]
    edges = t[t >= 0] if half_s <= 0 else np.clip(np.concatenate([t - half_s, t + half_s]),
                                                   0.0, None)
    edges = np.unique(np.concatenate([[0.0], edges]))
    big = np.zeros((2 * c, 2 * c))
    big[:c, :c], big[:c, c:] = a, np.eye(c)
    steps: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    e_now, f_now = np.eye(c), np.zeros((c, c))
    at = {0.0: (e_now, f_now)}
    for s0, s1 in zip(edges[:-1], edges[1:], strict=True):
        key = round(float(s1 - s0), 9)
        if key not in steps:
            m = expm(big * key)
            steps[key] = (m[:c, :c], m[:c, c:])
        e_d, f_d = steps[key]
        e_now, f_now = e_now @ e_d, f_now + e_now @ f_d
        at[float(s1)] = (e_now, f_now)
    out = np.zeros((b.shape[1], c, t.size))
    for j, tj in enumerate(t):
        if half_s <= 0:
            if tj >= 0:
                out[:, :, j] = (at[float(tj)][0] @ b).T
            continue
        hi, lo = tj + half_s, max(tj - half_s, 0.0)
        if hi > 0:
            out[:, :, j] = ((at[float(hi)][1] - at[float(lo)][1]) @ b).T / (2 * half_s)
    return out


def _sink(grid: GridSpec, c: Condition) -> np.ndarray:
    """Purifier removal per cell, m3/s (its CADR at the fan level, in its cell)."""
    out = np.zeros(grid.n_cells)
    if c.purifier_cell >= 0 and c.purifier_fan > 0:
        cadr = grid.purifier_cadr_m3_h
        level = c.purifier_fan if c.purifier_fan in cadr else max(cadr, default=0)
        out[c.purifier_cell] = cadr.get(level, 0.0) / 3600
    return out


# ---- the objective ----------------------------------------------------------------------
class Objective:
    """The DE objective of some trials: the mean tail deviance of the curves over the valid
    samples, divided by that of curves of zeros (a scale of one whatever the normalization:
    the polish's tolerances are absolute).

    The tail deviance of a prediction ``p`` of a sample ``y`` is the Gamma deviance of the
    excess plus ``s``, ``a - 1 - ln a`` with ``a = (y + s) / (p + s)``: about
    ``(p - y)^2 / 2 s^2`` below ``s`` and relative above, so the decay tails that set the MRT
    weigh as much as the peaks, as with ``asinh(y / s)``. Its slope in ``p`` is
    ``(p - y) / (p + s)^2``, the quasi-likelihood of a variance ``(s + p)^2`` taken at the
    *prediction*: nought on average at the true curve whatever the noise, where the squared
    error of ``asinh`` of the noisy samples is not (``E asinh(y + e) != asinh(y)``: it
    moved the rates by tens of percent wherever the noise was above ``s``). ``s`` is
    ``tail_scale``, or the trial's return threshold ``delta`` in that cell where larger (the
    noise must not set the weights). For a sample below ``-s`` (noise) ``a`` has no
    logarithm: the deviance there is its part that depends on ``p``, less its least over
    ``p >= 0``. ``tail_scale`` None: the squared error.

    Call it with search vectors ``x`` (D, P) -> (P,) (``x`` (D,) -> a float); :meth:`of`
    takes curves (..., N, C, T) from anywhere, e.g. :func:`solve_ivp_reference`.
    ``evaluations`` counts the vectors seen.
    """

    def __init__(self, problem: _Problem, trials: Trials, half_s: float,
                 tail_scale: float | None):
        self.problem, self.half_s = problem, half_s
        self.t_s = np.asarray(trials.t_s, dtype=float)
        self.valid = np.isfinite(trials.y)
        self.target = np.where(self.valid, trials.y, 0.0)
        self.shift = None if not tail_scale else \
            np.fmax(tail_scale, np.asarray(trials.delta, dtype=float))[..., None]
        if self.shift is not None:  # -ln(p + s) + (y + s) / (p + s), least at p = max(y, 0)
            self._top = self.target + self.shift
            least = np.maximum(self.target, 0.0) + self.shift
            self._least = self._top / least + np.log(least)
        self.scale = float(self.deviance(np.zeros_like(self.target)).sum()) or 1.0
        self.evaluations = 0

    def deviance(self, pred: np.ndarray) -> np.ndarray:
        """(..., N, C, T) of curves ``pred``: each sample's deviance (0 where it is NaN)."""
        pred = np.asarray(pred, dtype=float)
        if self.shift is None:
            out = (pred - self.target) ** 2
        else:
            q = np.maximum(pred, 0.0) + self.shift  # a curve below zero (rounding) is zero
            out = np.log(q)
            out += np.divide(self._top, q, out=q)
            out -= self._least
        return np.where(self.valid, out, 0.0)

    def of(self, pred: np.ndarray) -> np.ndarray | float:
        out = self.deviance(pred).sum(axis=(-3, -2, -1)) / self.scale
        out = np.where(np.isfinite(out), out, np.inf)
        return out if out.ndim else float(out)

    def __call__(self, x: np.ndarray) -> np.ndarray | float:
        x = np.asarray(x, dtype=float)
        xs = x[:, None] if x.ndim == 1 else x
        self.evaluations += xs.shape[1]
        out = np.empty(xs.shape[1])
        for i in range(0, xs.shape[1], POP_CHUNK):
            out[i:i + POP_CHUNK] = self.of(self.problem.predict(xs[:, i:i + POP_CHUNK],
                                                                 self.t_s, self.half_s))
        return float(out[0]) if x.ndim == 1 else out


@cache
def _blas() -> ThreadpoolController:
    return ThreadpoolController()


# ---- the estimator ----------------------------------------------------------------------
@register
class CompartmentModel(Estimator):
    """The nine-cell compartment model (module docstring), fitted on purifier-off trials.

    Hyper-parameters: ``seed`` (DE), ``maxiter`` and ``popsize`` (DE generations and
    population per parameter), ``tol`` (DE relative tolerance), ``polish`` (an L-BFGS-B step at
    the end), ``bin_average`` (predict bin means like the data, else point values),
    ``purifier_off_only`` (fit only on trials with the purifier off, as the paper does),
    ``tail_scale`` (a scale ``s``, 3e-4 by default, of the objective's tail deviance
    (:class:`Objective`): squared error below ``s``, relative above, so the decay tails that
    set the MRT weigh as much as the peaks; where a trial's return threshold ``delta`` is
    larger, ``delta``. ``None``: the squared error).

    Learned: ``rates_`` (named rates, 1/s), ``x_`` (the search vector), ``layout_``, ``fit_``
    (the final objective, the plain MSE of the fit on its trials, evaluations, generations,
    trials used).
    """

    name = "compartment"

    def __init__(self, *, seed: int = 0, maxiter: int = 150, popsize: int = 8,
                 tol: float = 1e-4, polish: bool = True, bin_average: bool = True,
                 purifier_off_only: bool = True, tail_scale: float | None = 3e-4):
        super().__init__(seed=seed, maxiter=maxiter, popsize=popsize, tol=tol, polish=polish,
                         bin_average=bin_average, purifier_off_only=purifier_off_only,
                         tail_scale=tail_scale)

    @classmethod
    def from_rates(cls, grid: GridSpec, rates: dict[str, Any], *, t_s: np.ndarray,
                   norm: Normalization | None = None, **hyper: Any) -> CompartmentModel:
        """A model with given rates instead of fitted ones (keys as :attr:`rates_`:
        ``exchange_per_s`` and ``loss_per_s`` per AC state, ``jet_gain``, ``volatile_share``,
        ``evaporation_per_s``, ``source_share``, ``source_mass``); for synthetic data."""
        model = cls(**hyper)
        layout = ParamLayout(tuple(_all_states(grid)), jet=True)
        values = {**{f"exchange_{s}": rates["exchange_per_s"][s] for s in layout.states},
                  **{f"loss_{s}": rates["loss_per_s"][s] for s in layout.states},
                  "jet_gain": rates.get("jet_gain", 1.0), "evaporation": rates["evaporation_per_s"],
                  "volatile_share": rates["volatile_share"], "source_share": rates["source_share"],
                  "source_mass": rates["source_mass"]}
        with np.errstate(divide="ignore"):
            model.x_ = np.array([values[n] if n in ParamLayout.LINEAR else np.log10(values[n])
                                 for n in layout.names], dtype=float)
        model.layout_ = layout
        model.grid_, model.norm_ = grid, norm or Normalization()
        model.t_s_ = np.asarray(t_s, dtype=float)
        model.rates_ = rates_to_dict(layout, model.x_, grid)
        model.training_, model.fit_ = {}, {}
        return model

    # ---- fit ----------------------------------------------------------------------------
    def fit(self, trials: Trials, *, progress: Progress | None = None) -> Self:
        from scipy.optimize import differential_evolution

        train = self._training_trials(trials)
        problem, objective = self.objective(train)
        layout = problem.layout
        generation = [0]

        def report(intermediate_result: Any) -> None:
            generation[0] += 1
            if progress is not None:
                progress(generation[0], self.maxiter,
                         f"objective {float(intermediate_result.fun):.4g}")

        result = differential_evolution(
            objective, layout.bounds(), seed=self.seed, maxiter=self.maxiter,
            popsize=self.popsize, tol=self.tol, polish=self.polish, vectorized=True,
            updating="deferred", callback=report)
        self._remember(trials)
        self.layout_ = layout
        self.x_ = np.asarray(result.x, dtype=float)
        self.rates_ = rates_to_dict(layout, self.x_, trials.grid)
        if progress is not None:
            progress(self.maxiter, self.maxiter, f"done: objective {float(result.fun):.4g}")
        pred = problem.predict(self.x_[:, None], objective.t_s, objective.half_s)[0]
        ok = np.isfinite(train.y)
        self.fit_ = {"objective": float(result.fun),
                     "mse": float(np.mean((pred[ok] - train.y[ok]) ** 2)) if ok.any() else
                     float("nan"), "evaluations": objective.evaluations,
                     "generations": int(result.nit), "n_trials": len(train)}
        return self

    def _training_trials(self, trials: Trials) -> Trials:
        if not self.purifier_off_only:
            return trials
        off = trials.conditions["purifier_fan"].to_numpy() == 0
        if not off.any():
            raise ModelError("the compartment model fits its rates on purifier-off trials; "
                             "the data has none")
        return trials.subset(off)

    def objective(self, trials: Trials, *, half_s: float | None = None
                  ) -> tuple[_Problem, Objective]:
        """The problem and the DE objective of ``trials`` (:class:`Objective`), the exact
        solution on the trials' time base (``half_s``: the bin half-width, by default the
        model's)."""
        layout = _layout_for(trials)
        problem = _Problem(trials.grid, trials.conditions, layout)
        t_s = np.asarray(trials.t_s, dtype=float)
        # the trials' own base decides the bins, as it will once the fit has remembered it
        h = self._half_bin(t_s, base=t_s) if half_s is None else half_s
        return problem, Objective(problem, trials, h, self.tail_scale)

    def _half_bin(self, t_s: np.ndarray, base: np.ndarray | None = None) -> float:
        """Half a sensor bin: of ``t_s`` when evenly spaced, else of the time base the model
        was fitted on (``base`` while fitting), its first step."""
        if not self.bin_average:
            return 0.0
        step = np.diff(t_s)
        if step.size and np.allclose(step, step[0]):
            return float(step[0]) / 2
        steps = np.diff(getattr(self, "t_s_", np.array([])) if base is None else base)
        return float(steps[0]) / 2 if steps.size else 0.0

    # ---- predict ------------------------------------------------------------------------
    def predict(self, conditions: pd.DataFrame, t_s: np.ndarray | None = None) -> np.ndarray:
        """(N, C, T) normalized excess for any conditions, purifier cells never seen included."""
        self._check_fitted()
        t = self._time_base(t_s)
        problem = _Problem(self.grid_, conditions.reset_index(drop=True), self.layout_)
        return problem.predict(self.x_[:, None], t, self._half_bin(t))[0]

    simulate = predict

    def predict_ivp(self, conditions: pd.DataFrame, t_s: np.ndarray | None = None,
                    **ivp: Any) -> np.ndarray:
        """The same curves by :func:`scipy.integrate.solve_ivp` (step by step, slow): the
        reference the exact solution is checked against."""
        self._check_fitted()
        t = self._time_base(t_s)
        return solve_ivp_reference(self.grid_, self.layout_, self.x_, conditions, t,
                                   self._half_bin(t), **ivp)

    # ---- save / load --------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        return {"x": self.x_, "states": np.array(self.layout_.states),
                "jet": np.array(self.layout_.jet)}

    def _files(self) -> tuple[str, ...]:
        return (WEIGHTS_NPZ, RATES_JSON)

    def _save(self, run_dir: Path) -> None:
        super()._save(run_dir)
        (run_dir / RATES_JSON).write_text(json.dumps({"rates": self.rates_, "fit": self.fit_},
                                                     indent=2) + "\n")

    def _load_state(self, run_dir: Path, state: dict[str, Any]) -> None:
        if "x" not in state:
            raise ModelError(f"{run_dir}: weights.npz is missing; the saved model is incomplete")
        self.layout_ = ParamLayout(tuple(str(s) for s in state["states"]), bool(state["jet"]))
        self.x_ = np.asarray(state["x"], dtype=float)
        self.rates_ = rates_to_dict(self.layout_, self.x_, self.grid_)
        path = run_dir / RATES_JSON
        self.fit_ = json.loads(path.read_text()).get("fit", {}) if path.is_file() else {}


def _layout_for(trials: Trials) -> ParamLayout:
    """Parameters for the AC states the trials have (others borrow the nearest's rates)."""
    frame = trials.conditions
    on = frame["ac_power"].astype(bool) & (frame["ac_fan"] != OFF)
    states = [s for s in _all_states(trials.grid)
              if (s == OFF and (~on).any()) or (s != OFF and (frame.loc[on, "ac_fan"] == s).any())]
    return ParamLayout(tuple(states or [OFF]), jet=bool(on.any()))


def solve_ivp_reference(grid: GridSpec, layout: ParamLayout, x: np.ndarray,
                        conditions: pd.DataFrame, t_s: np.ndarray, half_s: float,
                        **ivp: Any) -> np.ndarray:
    """(N, C, T) of the model ``x`` by integrating the ODE with ``solve_ivp`` (defaults RK45,
    rtol 1e-8, atol 1e-12), one trial and aerosol stage at a time; bin means from an extra
    integral state ``Z' = C``. For checking the exact solution; about 100x slower."""
    from scipy.integrate import solve_ivp

    options = {"method": "RK45", "rtol": 1e-8, "atol": 1e-12, **ivp}
    frame = conditions.reset_index(drop=True)
    problem = _Problem(grid, frame, layout)
    r = {k: float(v[0]) for k, v in layout.decode(np.asarray(x)[:, None]).items()}
    a0 = problem.matrices({k: np.array([v]) for k, v in r.items()})[0]
    index = {c: k for k, c in enumerate(problem.conditions)}
    c = grid.n_cells
    out = np.zeros((len(frame), c, t_s.size))
    for n, cond in enumerate(_conditions(frame, grid)):
        ki = index[cond]
        b = r["source_mass"] * (r["source_share"] * problem.cough[:, n]
                                + (1 - r["source_share"]) * problem.faced[:, n])
        loss = r[f"loss_{problem._fit_state(cond.state)}"]
        for share, extra in ((1 - r["volatile_share"], 0.0),
                             (r["volatile_share"], r["evaporation"])):
            a = a0[ki] - (loss + extra) * np.eye(c)
            for tk in frame["cough_times_s"][n]:
                out[n] += share * _ivp_one(a, b, t_s - tk, half_s, solve_ivp, options)
    return out


def _ivp_one(a: np.ndarray, b: np.ndarray, t: np.ndarray, half_s: float, solve_ivp,
             options: dict) -> np.ndarray:
    """(C, T): bin means (or point values) of the impulse response ``b`` at times ``t``."""
    c = a.shape[0]
    edges = np.unique(np.clip(np.concatenate([t - half_s, t + half_s]), 0.0, None))
    if edges[-1] <= 0:
        return np.zeros((c, t.size))

    def rhs(_s: float, u: np.ndarray) -> np.ndarray:
        return np.concatenate([a @ u[:c], u[:c]])

    sol = solve_ivp(rhs, (0.0, float(edges[-1])), np.concatenate([b, np.zeros(c)]),
                    t_eval=edges, **options)
    state = {float(s): sol.y[:, i] for i, s in enumerate(sol.t)}
    out = np.zeros((c, t.size))
    for j, tj in enumerate(t):
        if half_s <= 0:
            if tj >= 0:
                out[:, j] = state[float(tj)][:c]
            continue
        hi, lo = tj + half_s, max(tj - half_s, 0.0)
        if hi > 0:
            out[:, j] = (state[float(hi)][c:] - state[float(lo)][c:]) / (2 * half_s)
    return out
