"""Streamwise marching of steady layers without streamwise diffusion (eq. 2.14, 3.9): one loop.

When streamwise diffusion is dropped (delta/L << 1, eq. 2.13 -> 2.14) the steady layer equation is
parabolic with x~ as the time-like variable. Discretised in z~ it is the system of ODEs

    d Phi(x, C)/dx = R(x, C),        Phi = a(x) M C   (streamwise flux, int u~ c_i dz~ per node),

with C the nodal concentrations of all species (see :class:`femseg.scenes.layer.LayerSystem`).
:func:`march` integrates it with a diagonally implicit Runge–Kutta method applied to this
*conservative* form: every stage solves ``Phi(x_s, C_s) - h a_ss R(x_s, C_s) = Phi_n + h sum_j a_sj
R_j`` and the new flux is ``Phi_n + h sum_j b_j R_j``, so the discrete flux of every species changes
over a step by exactly the stage-weighted boundary outflow (deposition) — budgets telescope to
round-off whatever the nonlinear solver's tolerance. All tableaux are stiffly accurate (the last
stage is the new state), so a vanishing mass weight (the heap's u~ = 0 at x~ = 1) is harmless.

Schemes (:data:`SCHEMES`):

* ``"euler"`` — backward Euler, first order, L-stable, fixed step ``dx``;
* ``"cn"`` — Crank–Nicolson (the trapezoidal rule), second order, A-stable but not L-stable,
  fixed step ``dx`` after ``CN_STARTUP_STEPS`` backward-Euler steps (Rannacher's start-up damps
  the inlet/boundary incompatibility of a mixed inlet);
* ``"esdirk4"`` — ESDIRK4(3)6L[2]SA of Kennedy & Carpenter (2003; the implicit part of their
  ARK4(3)6L[2]SA): fourth order, L-stable, stiffly accurate, stage order 2, five implicit stages
  with the same diagonal 1/4 and an embedded third-order solution. Its steps are chosen adaptively for a
  requested accuracy ``tol``. (ESDIRK3(2)4L[2]SA was tried too: at the tolerances of the
  benchmarks it needed 2-4x the steps for the same error.) Outputs between steps are not
  interpolated by the scheme: a dense output in the flux, or a Hermite cubic with slopes
  ``(a M)^-1 R``, was 10-100x less accurate than the steps at the no-slip wall, whose nodes
  carry almost no streamwise flux (a stiff, quasi-steady component); stations are hit exactly.

Step-size control (``"esdirk4"``): the embedded difference ``h sum_j (b_j - bhat_j) R_j`` is a flux
error; it is mapped to concentrations through the last stage's linear operator (the filtered
estimate of Hairer & Wanner, which damps the stiff near-wall components) and measured in the max
norm over nodes and species. A step is accepted when its error is at most ``tol`` (error per
step, as ``scipy.integrate.solve_ivp`` controls ``atol``: an error per unit step, as
:mod:`femseg.timestepping` uses for t, forces thousands of steps through the stiff near-wall
transient at a mixed inlet, whose local errors are damped downstream anyway), and the next step is
``h min(max_growth, max(min_shrink, safety r^(-1/(q+1))))`` with ``r = error / tol`` and ``q`` the
embedded order. A step whose state leaves the admissible set (``MarchSystem.violation``:
concentrations outside [0, 1]) further than the march has so far, by more than
:data:`VIOLATION_FRACTION` of ``tol``, is rejected as if its error were that excess over the
fraction — unless the retried, shorter step deepens the excursion at least half as fast per unit
x: then the excursion belongs to the semi-discrete solution (an under-resolved mesh), the rule is
dropped and the caller's bounds check judges the result. Measured on the inverted inlet at Pe = 1000 (800 cells, tol 1e-4): the estimate allowed
an undershoot of 5e-5 at a travelling front (within tol), which, on reaching the no-slip wall,
ran away to -0.35 through steps whose estimates were 1e-13 — the wall nodes carry almost no
streamwise flux and are stiff, where ESDIRK4 (stage order 2) and its embedded solution share their
error; SciPy's BDF on the same semi-discrete system stayed above -7e-13. With the rule the march
stays within [-1e-9, 1 + 1e-9] at 1.1 s. A failed nonlinear solve rejects the step and quarters it. Stations (output points,
the heap's thirds) are hit exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from femseg.errors import FemsegError, require_choice, require_positive

__all__ = [
    "CN_STARTUP_STEPS",
    "SCHEMES",
    "MarchControl",
    "MarchReport",
    "MarchStep",
    "MarchSystem",
    "StageFailure",
    "Tableau",
    "march",
    "tableau",
]

CN_STARTUP_STEPS = 4
"""Backward-Euler steps before Crank–Nicolson (Rannacher start-up)."""

SCHEMES = ("euler", "cn", "esdirk4")
ADAPTIVE = ("esdirk4",)
VIOLATION_FRACTION = 1e-3
"""A step may take the state further out of its admissible set by this fraction of ``tol``."""


@dataclass(frozen=True, slots=True)
class Tableau:
    """A stiffly accurate diagonally implicit Runge–Kutta tableau.

    Attributes:
        name: scheme name.
        A: (s, s) lower-triangular coefficients; ``A[0, 0] = 0`` marks an explicit first stage.
        c: stage abscissae (``c[-1] = 1``).
        b_hat: weights of the embedded solution, or None.
        order: order of the method; embedded_order: order of ``b_hat``.
    """

    name: str
    A: np.ndarray
    c: np.ndarray
    b_hat: np.ndarray | None = None
    order: int = 1
    embedded_order: int | None = None
    @property
    def b(self) -> np.ndarray:
        """Weights (the last row of ``A``: stiffly accurate)."""
        return self.A[-1]

    @property
    def stages(self) -> int:
        """Number of stages."""
        return self.A.shape[0]


def _esdirk4() -> Tableau:
    A = np.zeros((6, 6))
    A[1, :2] = [0.25, 0.25]
    A[2, :3] = [8611.0 / 62500.0, -1743.0 / 31250.0, 0.25]
    A[3, :4] = [5012029.0 / 34652500.0, -654441.0 / 2922500.0, 174375.0 / 388108.0, 0.25]
    A[4, :5] = [15267082809.0 / 155376265600.0, -71443401.0 / 120774400.0,
                730878875.0 / 902184768.0, 2285395.0 / 8070912.0, 0.25]
    A[5, :] = [82889.0 / 524892.0, 0.0, 15625.0 / 83664.0, 69875.0 / 102672.0,
               -2260.0 / 8211.0, 0.25]
    b_hat = np.array([4586570599.0 / 29645900160.0, 0.0, 178811875.0 / 945068544.0,
                      814220225.0 / 1159782912.0, -3700637.0 / 11593932.0, 61727.0 / 225920.0])
    c = np.array([0.0, 0.5, 83.0 / 250.0, 31.0 / 50.0, 17.0 / 20.0, 1.0])
    return Tableau("esdirk4", A, c, b_hat, 4, 3)


_TABLEAUX = {
    "euler": Tableau("euler", np.array([[1.0]]), np.array([1.0])),
    "cn": Tableau("cn", np.array([[0.0, 0.0], [0.5, 0.5]]), np.array([0.0, 1.0]), order=2),
    "esdirk4": _esdirk4(),
}


def tableau(name: str) -> Tableau:
    """The tableau of scheme ``name`` (one of :data:`SCHEMES`)."""
    return _TABLEAUX[require_choice("numerics.scheme", name, SCHEMES)]


class StageFailure(Exception):
    """Raised by :meth:`MarchSystem.solve_stage` when its nonlinear iteration fails (the step is
    then rejected and retried with a quarter of its length)."""


class MarchSystem(Protocol):
    """What :func:`march` needs of a semi-discrete layer (see the module docstring).

    Arrays ``C`` hold the nodal values of all species, shape ``(nodes, species)``.
    """

    def flux(self, x: float, C: np.ndarray) -> np.ndarray:
        """``Phi(x, C) = a(x) M C``."""

    def rate(self, x: float, C: np.ndarray) -> np.ndarray:
        """``R(x, C)``."""

    def solve_stage(self, x: float, beta: float, rhs: np.ndarray,
                    guess: np.ndarray) -> tuple[np.ndarray, int]:
        """Solve ``Phi(x, C) - beta R(x, C) = rhs``: ``(C, iterations)`` (or raise
        :class:`StageFailure`)."""

    def filter_error(self, E: np.ndarray) -> np.ndarray:
        """Map a flux error through the inverse of the last stage's linear operator."""

    def violation(self, C: np.ndarray) -> float:
        """How far ``C`` lies outside its admissible set (0 inside; concentrations: [0, 1])."""


@dataclass(frozen=True, slots=True, kw_only=True)
class MarchControl:
    """Steps of the march.

    Attributes:
        scheme: one of :data:`SCHEMES` (``numerics.scheme``).
        dx: step of the fixed-step schemes; the largest step of an adaptive one (None: no limit).
        tol: largest local x~-integration error of a step, max norm (adaptive schemes only).
        dx_first: first trial step of an adaptive march (default ``1e-4 tol^(1/3)`` of the range).
        safety, min_shrink, max_growth: step-size controller constants.
        max_steps: accepted plus rejected steps before giving up.
    """

    scheme: str = "esdirk4"
    dx: float | None = None
    tol: float = 1e-4
    dx_first: float | None = None
    safety: float = 0.9
    min_shrink: float = 0.2
    max_growth: float = 4.0
    max_steps: int = 100_000

    def __post_init__(self) -> None:
        require_choice("numerics.scheme", self.scheme, SCHEMES)
        require_positive("numerics.tol", self.tol)
        if self.dx is not None:
            require_positive("numerics.dx", self.dx)
        if self.scheme not in ADAPTIVE and self.dx is None:
            raise FemsegError("numerics.dx", f"scheme {self.scheme!r} takes fixed steps and needs "
                              "dx", "dx > 0, or scheme = 'esdirk4' (adaptive, numerics.tol)")

    @property
    def adaptive(self) -> bool:
        """Whether steps are chosen by the error estimate."""
        return self.scheme in ADAPTIVE


@dataclass(slots=True)
class MarchStep:
    """One accepted step, handed to the ``on_step`` observer of :func:`march`.

    Attributes:
        index: 1, 2, ... for accepted steps.
        x_old, x_new: the step's ends.
        C_old, C: the old and the new state (nodes, species).
        stages: ``(x_s, C_s, h b_s)`` of every stage (explicit first stages included), whose
            weighted outflows make up the step's boundary budget exactly.
        error: the step's error estimate in the max norm (adaptive schemes; else None).
        iterations: nonlinear iterations spent on the step.
    """

    index: int
    x_old: float
    x_new: float
    C_old: np.ndarray
    C: np.ndarray
    stages: list[tuple[float, np.ndarray, float]]
    error: float | None
    iterations: int


@dataclass(slots=True)
class MarchReport:
    """What a march did: counts of accepted and rejected steps, iterations, step sizes."""

    scheme: str
    steps: int = 0
    rejected: int = 0
    failed_solves: int = 0
    iterations: list[int] = field(default_factory=list)
    dx_min: float = math.inf
    dx_max: float = 0.0

    def as_dict(self) -> dict[str, object]:
        """A JSON-friendly summary."""
        return {"scheme": self.scheme, "steps": self.steps, "rejected": self.rejected,
                "failed_solves": self.failed_solves,
                "iterations_total": int(sum(self.iterations)),
                "iterations_max": int(max(self.iterations, default=0)),
                "dx_min": self.dx_min if self.steps else None, "dx_max": self.dx_max}


def _check_stations(stations, x0: float, x_end: float) -> np.ndarray:
    st = np.asarray(stations, dtype=float).ravel()
    if not np.all(np.isfinite(st)):
        raise FemsegError("stations", f"got {st}", "finite x~ values")
    if np.any(st < x0 - 1e-12 * (x_end - x0)) or np.any(st > x_end + 1e-12 * (x_end - x0)):
        raise FemsegError("stations", f"got {st}", f"values in [{x0:g}, {x_end:g}]")
    return np.unique(np.clip(st, x0, x_end))


def march(
    system: MarchSystem,
    C0: np.ndarray,
    *,
    x_range: tuple[float, float],
    control: MarchControl,
    stations: np.ndarray | tuple[float, ...] = (),
    on_step: Callable[[MarchStep], None] | None = None,
) -> MarchReport:
    """March ``system`` from the inlet state ``C0`` at ``x_range[0]`` to ``x_range[1]``.

    Args:
        system: the semi-discrete layer (:class:`MarchSystem`).
        C0: inlet nodal values, shape (nodes, species).
        x_range: ``(x_0, x_end)``.
        control: scheme and step control.
        stations: x~ positions every march must land on (recorded outputs, budget sections).
        on_step: called after every accepted step.

    Returns:
        The :class:`MarchReport`.

    Raises:
        FemsegError: bad stations or controls, or steps that keep failing (naming ``numerics.tol``
            or ``numerics.dx``).
    """
    x0, x_end = (float(v) for v in x_range)
    if not x_end > x0:
        raise FemsegError("x_range", f"got {x_range}", "x_0 < x_end")
    span = x_end - x0
    targets = [s for s in _check_stations(stations, x0, x_end) if s > x0 + 1e-12 * span]
    if not targets or targets[-1] < x_end - 1e-12 * span:
        targets.append(x_end)
    report = MarchReport(scheme=control.scheme)
    x, C = x0, np.array(C0, dtype=float)
    phi = system.flux(x, C)
    rate0: np.ndarray | None = None
    if control.adaptive:
        h = control.dx_first or 1e-4 * span * control.tol ** (1.0 / 3.0)
    else:
        h = control.dx
    if control.dx is not None:
        h = min(h, control.dx)
    history: list[tuple[float, np.ndarray]] = []  # the last step's stages: predictor data
    violation = system.violation(C)  # largest departure from the admissible set so far
    last_excess, semi_discrete = None, False  # its growth per unit x on a rejected attempt
    attempts = 0
    for target in targets:
        while x < target - 1e-12 * span:
            attempts += 1
            if attempts > control.max_steps:
                raise FemsegError(
                    "numerics.tol" if control.adaptive else "numerics.dx",
                    f"the march took more than {control.max_steps} steps and reached x~ = {x:.6g}",
                        "a larger numerics.tol" if control.adaptive else "a larger numerics.dx")
            h_step = min(h, target - x)
            if target - x - h_step < 0.01 * h_step:  # no sliver before a station
                h_step = target - x
            elif target - x < 2.0 * h_step and control.adaptive:
                h_step = 0.5 * (target - x)
            k = report.steps + 1
            tab = tableau("euler" if control.scheme == "cn" and k <= CN_STARTUP_STEPS
                          else control.scheme)
            if rate0 is None and tab.A[0, 0] == 0.0:
                rate0 = system.rate(x, C)
            try:
                stages, rates, its = _step(system, tab, x, h_step, C, phi, rate0, history)
            except StageFailure:
                report.failed_solves += 1
                report.rejected += 1
                if not control.adaptive and h_step < 1e-6 * span:
                    raise FemsegError("numerics.dx", f"the nonlinear solve failed at x~ = {x:.6g} "
                                      "even on a reduced step", "a smaller numerics.dx") from None
                h = 0.25 * h_step
                if h < 1e-12 * span:
                    raise FemsegError("numerics.tol", f"the nonlinear solve failed at x~ = "
                                      f"{x:.6g} for every step size tried",
                                      "a finer numerics.n_cells") from None
                continue
            error = None
            if control.adaptive:
                E = h_step * np.tensordot(tab.b - tab.b_hat, np.asarray(rates), axes=(0, 0))
                error = float(np.max(np.abs(system.filter_error(E)), initial=0.0))
                ratio = error / control.tol
                # a step deepening an excursion out of the admissible set is rejected, unless
                # a shorter step deepens it as fast per unit x (then it is the semi-discrete
                # solution's, not the step's, and the caller's bounds check judges it)
                excess = (system.violation(stages[-1][1]) - violation) / h_step
                if not semi_discrete and excess * h_step > VIOLATION_FRACTION * control.tol:
                    if last_excess is not None and excess > 0.5 * last_excess:
                        semi_discrete = True
                    else:
                        last_excess = excess
                        ratio = max(ratio, excess * h_step / (VIOLATION_FRACTION * control.tol))
                factor = (control.max_growth if ratio == 0.0 else
                          control.safety * ratio ** (-1.0 / (tab.embedded_order + 1)))
                if ratio > 1.0:
                    report.rejected += 1
                    h = h_step * max(control.min_shrink, min(factor, 0.9))
                    if h < 1e-14 * span:
                        raise FemsegError("numerics.tol", f"the step fell below {h:.3g} at x~ = "
                                          f"{x:.6g}", "a larger numerics.tol")
                    continue
                grown = h_step * min(control.max_growth, max(control.min_shrink, factor))
                h = max(grown, h) if h_step < h else grown  # a step cut short by a station
                if control.dx is not None:
                    h = min(h, control.dx)
            else:
                h = control.dx  # back to the fixed step after a reduced one
            last_excess = None
            history = [(xs, Cs) for xs, Cs, _ in stages]
            x_new = target if target - (x + h_step) < 1e-12 * span else x + h_step
            C_old, C = C, stages[-1][1]
            violation = max(violation, system.violation(C))
            phi = system.flux(x_new, C)
            rate0 = rates[-1]  # stiffly accurate: the rate at the new state
            report.steps += 1
            report.iterations.append(its)
            report.dx_min = min(report.dx_min, h_step)
            report.dx_max = max(report.dx_max, h_step)
            if on_step is not None:
                on_step(MarchStep(report.steps, x, x_new, C_old, C, stages, error, its))
            x = x_new
    return report


def _step(system: MarchSystem, tab: Tableau, x: float, h: float, C: np.ndarray, phi: np.ndarray,
          rate0: np.ndarray | None, history: list[tuple[float, np.ndarray]]):
    """One Runge–Kutta step: stage states (with weights h b_s), stage rates, iterations.

    The first iterate of a stage is the polynomial through the last (up to) three distinct
    points among the previous step's stages, the old state and this step's computed stages.
    """
    rates: list[np.ndarray] = []
    earlier = [(xs, Cs) for xs, Cs in history if xs < x - 1e-14 * max(h, 1.0)]
    points = [earlier[0], earlier[len(earlier) // 2]] if len(earlier) > 2 else earlier
    points = points[-2:] + [(x, C)]
    states: list[np.ndarray] = []
    its = 0
    for s in range(tab.stages):
        x_s = x + tab.c[s] * h
        if tab.A[s, s] == 0.0:  # explicit first stage: the old state
            states.append(C)
            rates.append(rate0)
            continue
        rhs = phi + h * sum(tab.A[s, j] * rates[j] for j in range(s))
        beta = h * tab.A[s, s]
        C_s, n_its = system.solve_stage(x_s, beta, rhs, _extrapolate(points[-3:], x_s))
        its += n_its
        states.append(C_s)
        # the rate the stage equation implies, not rate(x_s, C_s): at the stiff wall nodes a
        # re-evaluation multiplies the iteration's error by the inverse time scale
        rates.append((system.flux(x_s, C_s) - rhs) / beta)
        points.append((x_s, C_s))
        points.sort(key=lambda p: p[0])
    weights = h * tab.b
    return [(x + tab.c[s] * h, states[s], weights[s]) for s in range(tab.stages)], rates, its


def _extrapolate(points: list[tuple[float, np.ndarray]], x: float) -> np.ndarray:
    """The Lagrange polynomial through ``points`` ((x_k, C_k), distinct x_k) evaluated at ``x``."""
    guess = np.zeros_like(points[0][1])
    for a, (xa, Ca) in enumerate(points):
        weight = 1.0
        for b, (xb, _) in enumerate(points):
            if b != a:
                weight *= (x - xb) / (xa - xb)
        guess += weight * Ca
    return guess
