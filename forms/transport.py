"""UFL weak forms of the advection–diffusion–segregation equation for one species.

The strong form solved for each species i is (eqs. 1.1, 3.1, 5.1 of the seed, written for a moving
mesh in ALE form)

    d(m c)/dt|_mesh + div(b c) - u_m . grad(c) - div(K grad c) = f,
    b = u + chi * w_p * n_hat,

with
    u      material (bulk) velocity,
    u_m    mesh velocity (zero on fixed meshes),
    w_p    the species' percolation (segregation) speed along the unit normal n_hat, eq. (3.6),
           w_p,i = gamma_dot * s_i with s_i = sum_j S_ij c_j, the *segregation sum* (a P1 Function
           lagged in a Picard iteration, so each solve is linear). Keeping gamma_dot as a separate
           factor makes sum_i w_p,i c_i = gamma_dot sum_ij S_ij c_i c_j = 0 hold pointwise,
    chi    indicator of the flowing layer (1 in the layer, 0 in the bed): segregation acts there,
    K      D I (isotropic) or D n_hat n_hat^T (normal-only diffusion, eq. 2.13 -> 2.14),
    m      a mass weight: 1 for time stepping; u~(z) when marching in x~ (time-like, eq. 2.14).

The weak form is conservative: the flux b c - K grad c is integrated by parts, so the natural
boundary condition is zero total (segregation + diffusion) flux at free surfaces, walls and the
layer bottom (eq. 2.15). Boundary parts can be declared advective *outflow* (flux (u.n) c leaves:
heap deposition through the layer bottom, a hopper outlet, a chute's downstream end) or *inflow*
(flux (u.n) c_in enters with a prescribed c_in). The advective velocity seen by the SUPG term is
u - u_m + chi w_p n_hat, so fixed-mesh and ALE scenes share one form.

SUPG (streamline-upwind Petrov–Galerkin) adds sum_K int_K tau R(c) (a . grad v) with the strong
residual R and

    tau = ( (2 m / dt)^2 + 4 |a|^2 / h^2 + 9 (4 D / h^2)^2 )^(-1/2),        h = cell diameter,

(Shakib–Hughes–Johan form; the time term is dropped for steady problems). Because tau depends on
dt, refining dt also changes the stabilisation: a self-convergence study in dt of an SUPG-stabilised
Crank–Nicolson run therefore sees that change too (measured orders 1.48, 1.18 with ``"full"``);
``supg_time_term=False`` uses the steady tau for every scheme and restores the schemes' orders. ``supg="full"`` uses
each species' own a (robust when segregation dominates, but sum_i c_i = 1 then drifts by O(h^2));
``supg="bulk"`` uses the species-independent a = u - u_m and the same tau for all species, so the
stabilisation terms sum to tau R(sum c) (a . grad v) and sum c = 1 is kept exactly. (A lagged
residual-based discontinuity-capturing diffusivity was tried and removed: it slowed the Picard
iteration 2-7x and did not reduce the overshoot of a sharp segregation front; sharp fronts are
handled by the mesh-Peclet guard of the scenes, ``supg="full"`` and the bounds check instead.)

Every species shares one compiled form: the species-dependent quantities (w_p, previous states,
inflow and Dirichlet data, source) are :class:`dolfinx.fem.Function` objects whose values are
copied in before each assembly. The new-level operator is linear in w_p; when tau does not depend
on the species (``supg="bulk"`` or ``"off"``) ``species_step_form(split=True)`` returns it as
``a_base + a_seg`` (:func:`segregation_operator`), with ``a_base`` and ``L`` the same for every
Picard iterate, so a solver assembles them once per step.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

from dataclasses import dataclass

import ufl
from dolfinx import fem

from femseg.errors import FemsegError, require_choice

SCHEMES = ("steady", "euler", "cn", "bdf2")
SUPG_MODES = ("full", "bulk", "off")
DIFFUSION_MODELS = ("isotropic", "normal")

__all__ = [
    "DIFFUSION_MODELS",
    "SCHEMES",
    "SUPG_MODES",
    "SpeciesData",
    "TransportTerms",
    "diffusion_tensor",
    "galerkin_operator",
    "segregation_operator",
    "strong_residual",
    "supg_tau",
    "species_step_form",
]


@dataclass(frozen=True, slots=True, kw_only=True)
class TransportTerms:
    """Species-independent ingredients of the transport operator.

    Attributes:
        velocity: material velocity u (UFL vector of the mesh's geometric dimension).
        shear_rate: gamma_dot (UFL scalar), the factor of the percolation velocity (eq. 3.6).
        normal: unit vector n_hat along which percolation acts (UFL vector).
        diffusivity: scalar D (UFL expression, Constant or Function).
        diffusion: ``"isotropic"`` (K = D I) or ``"normal"`` (K = D n n^T, no streamwise diffusion).
        layer_indicator: chi, 1 where segregation acts and 0 elsewhere (UFL scalar or float).
        mesh_velocity: ALE mesh velocity u_m, or None on a fixed mesh.
        dx: cell measure (with quadrature degree set by :func:`species_step_form`).
        ds: exterior facet measure carrying facet tags.
        outflow: facet-tag ids where the advective flux (u.n) c leaves.
        inflow: facet-tag ids where the advective flux (u.n) c_in enters.
        supg: ``"full"``, ``"bulk"`` or ``"off"`` (see the module docstring).
        supg_time_term: include (2m/dt)^2 in tau (the transient form); ``False`` uses the steady
            tau, so the stabilisation — and the spatial scheme — does not change with dt (what a
            step-size controller or a dt self-convergence study needs).
    """

    velocity: ufl.core.expr.Expr
    shear_rate: ufl.core.expr.Expr | float
    normal: ufl.core.expr.Expr
    diffusivity: ufl.core.expr.Expr
    diffusion: str = "isotropic"
    layer_indicator: ufl.core.expr.Expr | float = 1.0
    mesh_velocity: ufl.core.expr.Expr | None = None
    dx: ufl.Measure
    ds: ufl.Measure
    outflow: tuple[int, ...] = ()
    inflow: tuple[int, ...] = ()
    supg: str = "full"
    supg_time_term: bool = True

    def __post_init__(self) -> None:
        require_choice("numerics.supg", self.supg, SUPG_MODES)
        require_choice("numerics.diffusion", self.diffusion, DIFFUSION_MODELS)


@dataclass(slots=True, kw_only=True)
class SpeciesData:
    """Per-species data Functions, overwritten in place for each species before assembly.

    Attributes:
        seg: segregation sum s_i = sum_j S_ij c_j at the new level / iterate (w_p = gamma_dot s_i).
        c_old: concentration at the previous time level (or x~ station when marching).
        seg_old: s_i at the previous level (used by Crank–Nicolson only).
        c_older: concentration two levels back (BDF2 only).
        c_in: inflow concentration on the ``inflow`` facets.
        source: volumetric source f (manufactured solutions), or None.
    """

    seg: fem.Function
    c_old: fem.Function
    seg_old: fem.Function | None = None
    c_older: fem.Function | None = None
    c_in: fem.Function | fem.Constant | None = None
    source: fem.Function | ufl.core.expr.Expr | None = None


def diffusion_tensor(terms: TransportTerms) -> ufl.core.expr.Expr:
    """K = D I (isotropic) or D n n^T (diffusion normal to the free surface only, eq. 2.14)."""
    if terms.diffusion == "isotropic":
        return terms.diffusivity * ufl.Identity(len(terms.normal))
    return terms.diffusivity * ufl.outer(terms.normal, terms.normal)


def _flux_velocity(terms: TransportTerms, wp: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
    """b = u + chi w_p n_hat: the velocity carrying species mass (eq. 3.1)."""
    return terms.velocity + terms.layer_indicator * wp * terms.normal


def _advective_velocity(terms: TransportTerms, wp: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
    """a = u - u_m + chi w_p n_hat: the velocity relative to the (moving) mesh."""
    b = _flux_velocity(terms, wp)
    return b if terms.mesh_velocity is None else b - terms.mesh_velocity


def galerkin_operator(c, v, terms: TransportTerms, data: SpeciesData, wp, *, source=True):
    """Spatial Galerkin part G(c, v): advection + segregation, ALE, diffusion, boundaries.

    Integration by parts of div(b c - K grad c) leaves boundary terms only where the total flux is
    not zero: advective outflow (u.n) c v and prescribed inflow (u.n) c_in v (eq. 2.15 elsewhere).
    """
    dx, ds = terms.dx, terms.ds
    n = ufl.FacetNormal(v.ufl_function_space().mesh)
    b = _flux_velocity(terms, wp)
    K = diffusion_tensor(terms)
    G = -c * ufl.dot(b, ufl.grad(v)) * dx + ufl.inner(K * ufl.grad(c), ufl.grad(v)) * dx
    if terms.mesh_velocity is not None:
        G += -ufl.dot(terms.mesh_velocity, ufl.grad(c)) * v * dx
    un = ufl.dot(terms.velocity, n)
    for tag in terms.outflow:
        G += un * c * v * ds(tag)
    if terms.inflow:
        if data.c_in is None:
            raise FemsegError(
                "inflow", "inflow facets are declared but no inflow concentration was given",
                "SpeciesSystem(with_inflow=True) with the inflow array set",
            )
        for tag in terms.inflow:
            G += un * data.c_in * v * ds(tag)
    if source and data.source is not None:
        G += -data.source * v * dx
    return G


def strong_residual(c, terms: TransportTerms, data: SpeciesData, wp, *, source=True):
    """Strong spatial residual div(b c) - u_m . grad c - div(K grad c) - f, used by SUPG."""
    b = _flux_velocity(terms, wp)
    K = diffusion_tensor(terms)
    r = ufl.div(b * c) - ufl.div(K * ufl.grad(c))
    if terms.mesh_velocity is not None:
        r -= ufl.dot(terms.mesh_velocity, ufl.grad(c))
    if source and data.source is not None:
        r -= data.source
    return r


def supg_tau(a, terms: TransportTerms, h, *, mass=None, dt=None):
    """SUPG parameter tau = ((2m/dt)^2 + 4|a|^2/h^2 + 9 (4 D/h^2)^2)^(-1/2) (Shakib et al.)."""
    inv2 = 4.0 * ufl.dot(a, a) / h**2 + 9.0 * (4.0 * terms.diffusivity / h**2) ** 2
    if dt is not None:
        m = 1.0 if mass is None else mass
        inv2 += (2.0 * m / dt) ** 2
    return 1.0 / ufl.sqrt(inv2 + 1e-300)


def segregation_operator(c, v, terms: TransportTerms, wp, *, supg_weight=None):
    """The new-level segregation part of the operator: -chi w_p c n_hat . grad v (eq. 3.1).

    With ``supg_weight`` = tau (a . grad v) (species-independent, ``supg="bulk"``), the matching
    SUPG term tau div(chi w_p n_hat c) (a . grad v) is added. The operator is linear in w_p, so a
    step's matrix is A_base + theta * A_seg[w_p] with A_base shared by all species.
    """
    flux = terms.layer_indicator * wp * terms.normal
    G = -c * ufl.dot(flux, ufl.grad(v)) * terms.dx
    if supg_weight is not None:
        G += ufl.div(flux * c) * supg_weight * terms.dx
    return G


def _step_residual(V, terms: TransportTerms, data: SpeciesData, wp, *, scheme: str, dt, mass,
                   mass_old) -> tuple[ufl.Form, ufl.core.expr.Expr | None]:
    """Residual form F(c, v) of one step with new-level percolation speed ``wp``.

    Returns ``(F, supg_weight)`` where ``supg_weight`` = tau (a . grad v), or None without SUPG.
    """
    c, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    h = ufl.CellDiameter(V.mesh)
    m = 1.0 if mass is None else mass
    m_old = m if mass_old is None else mass_old
    a_vel = _advective_velocity(terms, wp)

    if scheme == "steady":
        F = galerkin_operator(c, v, terms, data, wp)
        R = strong_residual(c, terms, data, wp)
        tau_args = {}
    elif scheme in ("euler", "cn"):
        theta = 1.0 if scheme == "euler" else 0.5
        dmc = (m * c - m_old * data.c_old) / dt
        F = dmc * v * terms.dx + theta * galerkin_operator(c, v, terms, data, wp)
        R = dmc + theta * strong_residual(c, terms, data, wp)
        if scheme == "cn":
            seg_old = data.seg_old if data.seg_old is not None else data.seg
            wp_old = terms.shear_rate * seg_old
            F += (1.0 - theta) * galerkin_operator(data.c_old, v, terms, data, wp_old)
            R += (1.0 - theta) * strong_residual(data.c_old, terms, data, wp_old)
        tau_args = {"mass": m, "dt": dt}
    else:  # bdf2
        dmc = m * (3.0 * c - 4.0 * data.c_old + data.c_older) / (2.0 * dt)
        F = dmc * v * terms.dx + galerkin_operator(c, v, terms, data, wp)
        R = dmc + strong_residual(c, terms, data, wp)
        tau_args = {"mass": 1.5 * m, "dt": dt}

    if not terms.supg_time_term:
        tau_args = {}
    if terms.supg == "bulk":
        a_vel = _advective_velocity(terms, 0.0)
    weight = None
    if terms.supg in ("full", "bulk"):
        weight = supg_tau(a_vel, terms, h, **tau_args) * ufl.dot(a_vel, ufl.grad(v))
        F += R * weight * terms.dx
    return F, weight


def species_step_form(
    V: fem.FunctionSpace,
    terms: TransportTerms,
    data: SpeciesData,
    *,
    scheme: str,
    dt: fem.Constant | None = None,
    mass: ufl.core.expr.Expr | None = None,
    mass_old: ufl.core.expr.Expr | None = None,
    split: bool = False,
) -> tuple[ufl.Form, ...]:
    """Bilinear and linear forms (a, L) of one linearised step for one species.

    Args:
        V: scalar concentration space.
        terms: species-independent operator ingredients.
        data: species data Functions (overwritten per species before assembly).
        scheme: ``"steady"``, ``"euler"`` (backward Euler), ``"cn"`` (Crank–Nicolson), ``"bdf2"``.
        dt: time step (or x~ step when marching) as a Constant; required unless steady.
        mass: mass weight m at the new level (default 1); ``u~`` when marching in x~.
        mass_old: mass weight at the old level (default: ``mass``).
        split: return ``(a_base, a_seg, L)`` with ``a = a_base + a_seg``: ``a_base`` does not
            depend on the species' segregation sum and ``a_seg`` is linear in it (only for
            ``supg`` ``"bulk"``/``"off"``, where tau and ``L`` are species-independent too).

    Returns:
        ``(a, L)`` (or ``(a_base, a_seg, L)``) with the species concentration as trial function.
    """
    require_choice("numerics.scheme", scheme, SCHEMES)
    if scheme != "steady" and dt is None:
        raise FemsegError("numerics.dt", f"scheme {scheme!r} needs a time step", "a Constant > 0")
    if scheme == "bdf2" and data.c_older is None:
        raise FemsegError("numerics.scheme", "bdf2 needs the level n-1 (SpeciesData.c_older)")
    wp = terms.shear_rate * data.seg
    step = {"scheme": scheme, "dt": dt, "mass": mass, "mass_old": mass_old}
    if not split:
        return ufl.system(_step_residual(V, terms, data, wp, **step)[0])
    if terms.supg == "full":
        raise FemsegError("numerics.supg", "the split operator needs a species-independent tau",
                          "'bulk' or 'off'")
    F0, weight = _step_residual(V, terms, data, 0.0, **step)
    a_base, L = ufl.system(F0)
    theta = 0.5 if scheme == "cn" else 1.0
    c, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    return a_base, theta * segregation_operator(c, v, terms, wp, supg_weight=weight), L
