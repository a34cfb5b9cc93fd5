"""UFL weak forms of the advection–diffusion–segregation equation for one species.

The equation solved for each species i is (eqs. 1.1, 3.1, 5.1 of the seed)

    d(m c)/dt + div(b c) - div(K grad c) = f,        b = u + chi * w_p * n_hat,

with
    u      material (bulk) velocity,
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
(flux (u.n) c_in enters with a prescribed c_in).

Moving meshes (conservative ALE, derived in MOVING.md §1). With test functions v that move with the
mesh nodes and mesh velocity u_m, Reynolds' transport theorem turns the equation into

    d/dt int_{Omega(t)} m c v dx - int c (b - u_m).grad v dx + int K grad c . grad v dx
        + int_{declared} ((u - u_m).n) c v ds = int f v dx,

the natural condition elsewhere being zero total flux relative to the mesh. Declared boundaries
carry the velocity relative to the mesh: outflow ((u - u_m).n) c, inflow ((u - u_m).n) c_in.
In time (P1 geometry, nodes moving on straight lines over a step, u_m = (x^{n+1} - x^n)/dt a vector
P1 Function; :class:`femseg.ale.AleGeometry` places the mesh) an integral over the configuration
Omega^a of another level is mapped exactly to the assembly configuration with the cellwise
constant F_a = dx^a/dx: int_{Omega^a} g = int g det F_a, grad_a v = F_a^{-T} grad v,
n_a ds_a = cof(F_a) N ds (Nanson; cof F = det F F^{-T}).

* Theta schemes (``euler`` theta = 1, ``cn`` theta = 1/2), every term on the midpoint
  configuration x^{n+1/2} (x^{n+1} = x^{n+1/2} + (dt/2) u_m, x^n = x^{n+1/2} - (dt/2) u_m):

      int [m J_+ c^{n+1} - m_old J_- c^n] v / dt + theta G(c^{n+1}) + (1 - theta) G(c^n) = 0,
      J_+- = det(I +- (dt/2) grad u_m),

  G the spatial operator with flux -c (b - u_m).grad v and declared boundaries (u - u_m).n.
  DGCL (c = 1): the mass terms give int v (J_+ - J_-)/dt, and in 2-D det(I + A) = 1 + tr A + det A,
  so (J_+ - J_-)/dt = div u_m exactly (in 1-D too). With int v div u_m = -int u_m.grad v
  + int_boundary (u_m.n) v the residual of c = 1 is int v div b - int_undeclared ((b - u_m).n) v:
  exactly zero for a divergence-free b (e.g. a P2 stream-function velocity, no segregation) with
  (b - u_m).n = 0 on the undeclared boundaries of the midpoint configuration.
  In 3-D det(I + A) - det(I - A) = 2 tr A + 2 det A leaves an O(dt^3) GCL defect; an exact 3-D
  statement needs the time-averaged cofactor (Simpson's rule, cof F(t) is quadratic in t) and is
  not implemented.
* ``bdf2`` (constant dt), assembled on x^{n+1}:

      int m [3 c^{n+1} - 4 J_n c^n + J_{n-1} c^{n-1}] v / (2 dt) + G_{n+1}(c^{n+1})
          + (3/2) M_{n+1/2}(c^{n+1}) - (1/2) M_{n-1/2}(c^{n+1}) = 0,

  G_{n+1} the fixed-mesh operator (flux -c b.grad v, declared boundaries (u.n)), M_a the mesh part
  of the flux on the half-level Omega^a, mapped: M_a(c) = int c u_m^a.cof(F_a) grad v
  - int_{declared} c v u_m^a.cof(F_a) N ds (inflow facets with c_in), u_m^{n+1/2} = u_m,
  u_m^{n-1/2} = u_m_prev = (x^n - x^{n-1})/dt, J_n = det(I - dt grad u_m),
  J_{n-1} = det(I - dt grad u_m - dt grad u_m_prev), F_{n+1/2} = I - (dt/2) grad u_m,
  F_{n-1/2} = I - dt grad u_m - (dt/2) grad u_m_prev (gradients on Omega^{n+1}).
  DGCL: the theta identity on each half level gives |v|_{n+1} - |v|_n = dt int_{n+1/2} v div u_m
  and |v|_n - |v|_{n-1} = dt int_{n-1/2} v div u_m_prev, so (3|v|_{n+1} - 4|v|_n + |v|_{n-1})/(2dt)
  equals the divergence form of (3/2) M_{n+1/2} - (1/2) M_{n-1/2} up to the undeclared boundary
  terms (3/2) int_{n+1/2} (u_m.n) v - (1/2) int_{n-1/2} (u_m_prev.n) v, against the material
  term int_{n+1} (u.n) v. The discrete GCL is exact when u_m.n = u.n = 0 on the undeclared
  boundaries of every level (fixed walls, nodes sliding along straight walls); a moving boundary,
  even one moving with the material (u.n = u_m.n, only O(dt^2) mismatch), must be declared, and its
  flux is then in the budget (the budget itself holds exactly whatever is declared). u_m_prev is
  taken with the current dt, so the mapping stays exact after a step-size change (the BDF2 weights
  themselves assume a constant dt).

Budgets (sum over all test functions: sum v = 1, sum grad v = 0 removes the volume fluxes and
every SUPG term), M^k = int_{Omega^k} m c^k: theta: M^{n+1} - M^n = -dt [theta F(c^{n+1})
+ (1 - theta) F(c^n)] + dt int f; bdf2: (3 M^{n+1} - 4 M^n + M^{n-1})/2 = -dt F(c^{n+1}) + dt int f,
with F the declared-boundary flux of the scheme (:func:`declared_normal_velocity`,
:class:`femseg.species.SpeciesIntegrals`). Kinematics are evaluated on the assembly configuration,
at t_{n+1/2} for ``cn``, t_{n+1} for ``bdf2`` (any time in the step for first-order ``euler``).

SUPG (streamline-upwind Petrov–Galerkin) adds sum_K int_K tau R(c) (a . grad v) with the strong
residual R (time difference + div(b c) - w_m . grad c - div(K grad c) - f, the mesh-frame form of
the equation, w_m the mesh velocity at the scheme's time: u_m for theta schemes,
(3/2) u_m - (1/2) u_m_prev for bdf2), the advective velocity a = b - w_m and

    tau = ( (2 m / dt)^2 + 4 |a|^2 / h^2 + 9 (4 D / h^2)^2 )^(-1/2),        h = cell diameter,

(Shakib–Hughes–Johan form; the time term is dropped for steady problems). Because tau depends on
dt, refining dt also changes the stabilisation: a self-convergence study in dt of an SUPG-stabilised
Crank–Nicolson run therefore sees that change too (measured orders 1.48, 1.18 with ``"full"``);
``supg_time_term=False`` uses the steady tau for every scheme and restores the schemes' orders.
``supg="full"`` uses each species' own a (robust when segregation dominates, but sum_i c_i = 1
then drifts by O(h^2)); ``supg="bulk"`` uses the species-independent a = u - w_m and the same tau
for all species, so the stabilisation terms sum to tau R(sum c) (a . grad v) and sum c = 1 is kept
exactly. (A lagged residual-based discontinuity-capturing diffusivity was tried and removed: it
slowed the Picard iteration 2-7x and did not reduce the overshoot of a sharp segregation front;
sharp fronts are handled by the mesh-Peclet guard of the scenes, ``supg="full"`` and the bounds
check instead.)

Every species shares one compiled form: the species-dependent quantities (w_p, previous states,
inflow and Dirichlet data, source) are :class:`dolfinx.fem.Function` objects whose values are
copied in before each assembly. The new-level operator is linear in w_p; when tau does not depend
on the species (``supg="bulk"`` or ``"off"``) ``species_step_form(split=True)`` returns it as
``a_base + a_seg`` (:func:`segregation_operator`), with ``a_base`` and ``L`` the same for every
Picard iterate, so a solver assembles them once per step (on a moving mesh, once per step on that
step's assembly configuration).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

from dataclasses import dataclass

import ufl
from dolfinx import fem

from femseg.errors import FemsegError, require_choice

SCHEMES = ("steady", "euler", "cn", "bdf2")
SUPG_MODES = ("full", "bulk", "off")
DIFFUSION_MODELS = ("isotropic", "normal", "layer_normal")

__all__ = [
    "DIFFUSION_MODELS",
    "SCHEMES",
    "SUPG_MODES",
    "AleTerms",
    "SpeciesData",
    "TransportTerms",
    "ale_terms",
    "declared_normal_velocity",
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
        diffusion: ``"isotropic"`` (K = D I), ``"normal"`` (K = D n n^T, no streamwise diffusion)
            or ``"layer_normal"`` (normal where layer_indicator = 1, isotropic elsewhere).
        layer_indicator: chi, 1 where segregation acts and 0 elsewhere (UFL scalar or float).
        mesh_velocity: ALE mesh velocity u_m = (x^{n+1} - x^n)/dt of the step, a vector P1
            Function on the geometry nodes (:attr:`femseg.ale.AleGeometry.velocity`), or None on
            a fixed mesh (the forms are then the fixed-mesh ones).
        mesh_velocity_prev: u_m_prev = (x^n - x^{n-1})/dt (:attr:`AleGeometry.velocity_prev`),
            needed by ``bdf2`` on a moving mesh; None otherwise.
        dx: cell measure (with quadrature degree set by :func:`species_step_form`).
        ds: exterior facet measure carrying facet tags.
        segregation_dx: measure of the Galerkin segregation terms, restricted to the cells where
            ``layer_indicator`` can be nonzero (e.g. ``domain.dx(degree=q)(layer_id)``); None:
            ``dx``. Exact (chi = 0 elsewhere) and cheaper where the layer is a fraction of the
            mesh (hopper: ~20 % of the cells, the segregation assembly ~40 % of a step).
        outflow: facet-tag ids where the advective flux ((u - u_m).n) c leaves.
        inflow: facet-tag ids where the advective flux ((u - u_m).n) c_in enters.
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
    mesh_velocity_prev: ufl.core.expr.Expr | None = None
    dx: ufl.Measure
    ds: ufl.Measure
    segregation_dx: ufl.Measure | None = None
    outflow: tuple[int, ...] = ()
    inflow: tuple[int, ...] = ()
    supg: str = "full"
    supg_time_term: bool = True

    def __post_init__(self) -> None:
        require_choice("numerics.supg", self.supg, SUPG_MODES)
        require_choice("numerics.diffusion", self.diffusion, DIFFUSION_MODELS)
        if self.mesh_velocity_prev is not None and self.mesh_velocity is None:
            raise FemsegError("mesh_velocity_prev", "given without a mesh velocity",
                              "both mesh velocities (AleGeometry.velocity, .velocity_prev)")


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


@dataclass(frozen=True, slots=True)
class AleTerms:
    """Mesh-motion ingredients of one scheme's forms on its assembly configuration.

    Attributes:
        jacobians: mass weights of the time levels mapped to the assembly configuration:
            ``(J_+, J_-)`` for theta schemes (levels n+1, n), ``(J_n, J_{n-1})`` for bdf2.
        flux: mesh parts of the flux as ``(w, cof)`` pairs, each contributing
            int c w.(cof grad v) dx - int_declared c v w.(cof N) ds; ``cof`` None is the identity
            (theta: ``((u_m, None),)``; bdf2: ``((3/2 u_m, cof F_{n+1/2}),
            (-1/2 u_m_prev, cof F_{n-1/2}))``).
        velocity: the mesh velocity at the scheme's time, seen by SUPG (u_m; bdf2
            (3/2) u_m - (1/2) u_m_prev).
    """

    jacobians: tuple[ufl.core.expr.Expr, ...]
    flux: tuple[tuple[ufl.core.expr.Expr, ufl.core.expr.Expr | None], ...]
    velocity: ufl.core.expr.Expr


def _cofactor(F: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
    """cof F = det(F) F^{-T} (Nanson's formula n_a ds_a = cof(F_a) N ds); the identity in 1-D."""
    if F.ufl_shape == (1, 1):
        return ufl.Identity(1)
    return ufl.cofac(F)


def ale_terms(terms: TransportTerms, *, scheme: str, dt) -> AleTerms | None:
    """The conservative-ALE ingredients of ``scheme`` (module docstring), None on a fixed mesh.

    Args:
        terms: transport terms; ``mesh_velocity`` (and ``mesh_velocity_prev`` for bdf2) set.
        scheme: ``"euler"``, ``"cn"`` or ``"bdf2"``.
        dt: the step Constant (the one ``AleGeometry.begin_step`` divided by).

    Raises:
        FemsegError: for a steady problem on a moving mesh, or bdf2 without ``mesh_velocity_prev``.
    """
    um = terms.mesh_velocity
    if um is None:
        return None
    if scheme == "steady":
        raise FemsegError("numerics.scheme", "a steady problem has no mesh motion",
                          "euler, cn or bdf2 with a mesh velocity")
    eye = ufl.Identity(um.ufl_shape[0])
    grad_m = ufl.grad(um)
    if scheme in ("euler", "cn"):
        return AleTerms(jacobians=(ufl.det(eye + 0.5 * dt * grad_m),
                                   ufl.det(eye - 0.5 * dt * grad_m)),
                        flux=((um, None),), velocity=um)
    up = terms.mesh_velocity_prev
    if up is None:
        raise FemsegError("mesh_velocity_prev", "bdf2 on a moving mesh needs u_m of the previous "
                          "step", "TransportTerms(mesh_velocity_prev=AleGeometry.velocity_prev)")
    grad_p = ufl.grad(up)
    return AleTerms(
        jacobians=(ufl.det(eye - dt * grad_m), ufl.det(eye - dt * grad_m - dt * grad_p)),
        flux=((1.5 * um, _cofactor(eye - 0.5 * dt * grad_m)),
              (-0.5 * up, _cofactor(eye - dt * grad_m - 0.5 * dt * grad_p))),
        velocity=1.5 * um - 0.5 * up,
    )


def declared_normal_velocity(terms: TransportTerms, n: ufl.core.expr.Expr,
                             ale: AleTerms | None) -> ufl.core.expr.Expr:
    """Normal velocity of the declared boundary terms: u.n, minus the mesh parts of ``ale``.

    Theta schemes: (u - u_m).n on the midpoint configuration; bdf2: u.n - (3/2) u_m.cof(F_{n+1/2}) N
    + (1/2) u_m_prev.cof(F_{n-1/2}) N on x^{n+1}. The declared flux of a species is int (this) c ds.
    """
    un = ufl.dot(terms.velocity, n)
    for w, cof in () if ale is None else ale.flux:
        un -= ufl.dot(w, n if cof is None else cof * n)
    return un


def diffusion_tensor(terms: TransportTerms) -> ufl.core.expr.Expr:
    """The diffusion tensor K of the species flux -K grad c.

    ``"isotropic"``: K = D I; ``"normal"``: K = D n n^T (diffusion normal to the free surface
    only, eq. 2.13 -> 2.14); ``"layer_normal"``: K = chi D n n^T + (1 - chi) D I — normal in the
    flowing layer and isotropic in the bulk below it, as the hopper of ch. 5 diffuses (§5.3.1).
    """
    identity = ufl.Identity(len(terms.normal))
    normal = ufl.outer(terms.normal, terms.normal)
    if terms.diffusion == "isotropic":
        return terms.diffusivity * identity
    if terms.diffusion == "normal":
        return terms.diffusivity * normal
    chi = terms.layer_indicator
    return terms.diffusivity * (chi * normal + (1.0 - chi) * identity)


def _segregation_measure(terms: TransportTerms) -> ufl.Measure:
    """Cells of the Galerkin segregation terms: ``segregation_dx`` or the whole ``dx``."""
    return terms.dx if terms.segregation_dx is None else terms.segregation_dx


def _segregation_flux_term(c, v, terms: TransportTerms, wp) -> ufl.Form | int:
    """-c chi w_p n_hat . grad v, the Galerkin segregation flux (eq. 3.1); 0 without segregation."""
    if isinstance(wp, int | float) and wp == 0:
        return 0
    flux = terms.layer_indicator * wp * terms.normal
    return -c * ufl.dot(flux, ufl.grad(v)) * _segregation_measure(terms)


def _flux_velocity(terms: TransportTerms, wp: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
    """b = u + chi w_p n_hat: the velocity carrying species mass (eq. 3.1)."""
    return terms.velocity + terms.layer_indicator * wp * terms.normal


def _advective_velocity(wp: ufl.core.expr.Expr, terms: TransportTerms,
                        ale: AleTerms | None) -> ufl.core.expr.Expr:
    """a = b - w_m: the velocity relative to the (moving) mesh."""
    b = _flux_velocity(terms, wp)
    return b if ale is None else b - ale.velocity


def galerkin_operator(c, v, terms: TransportTerms, data: SpeciesData, wp, *,
                      ale: AleTerms | None = None, source=True):
    """Spatial Galerkin part G(c, v): advection + segregation, diffusion, boundaries, mesh flux.

    Integration by parts of div(b c - K grad c) leaves boundary terms only where the total flux is
    not zero: advective outflow (u.n) c v and prescribed inflow (u.n) c_in v (eq. 2.15 elsewhere).
    With ``ale`` the mesh parts of the flux are added (the module docstring): -c (b - u_m).grad v
    and ((u - u_m).n) on declared facets for theta schemes, the mapped bdf2 combination otherwise.
    """
    dx, ds = terms.dx, terms.ds
    n = ufl.FacetNormal(v.ufl_function_space().mesh)
    u = terms.velocity
    K = diffusion_tensor(terms)
    mapped = []
    for w, cof in () if ale is None else ale.flux:
        if cof is None:
            u = u - w
        else:
            mapped.append(c * ufl.dot(w, cof * ufl.grad(v)) * dx)
    G = (-c * ufl.dot(u, ufl.grad(v)) * dx + ufl.inner(K * ufl.grad(c), ufl.grad(v)) * dx
         + _segregation_flux_term(c, v, terms, wp))
    for term in mapped:
        G += term
    un = declared_normal_velocity(terms, n, ale)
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


def strong_residual(c, terms: TransportTerms, data: SpeciesData, wp, *,
                    ale: AleTerms | None = None, source=True):
    """Strong spatial residual div(b c) - w_m . grad c - div(K grad c) - f, used by SUPG."""
    b = _flux_velocity(terms, wp)
    K = diffusion_tensor(terms)
    r = ufl.div(b * c) - ufl.div(K * ufl.grad(c))
    if ale is not None:
        r -= ufl.dot(ale.velocity, ufl.grad(c))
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
    step's matrix is A_base + theta * A_seg[w_p] with A_base shared by all species (on a moving
    mesh the segregation flux is assembled on the same configuration as the rest of the step).
    """
    flux = terms.layer_indicator * wp * terms.normal
    G = -c * ufl.dot(flux, ufl.grad(v)) * _segregation_measure(terms)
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
    ale = ale_terms(terms, scheme=scheme, dt=dt)
    a_vel = _advective_velocity(wp, terms, ale)
    spatial = {"ale": ale}

    if scheme == "steady":
        F = galerkin_operator(c, v, terms, data, wp)
        R = strong_residual(c, terms, data, wp)
        tau_args = {}
    elif scheme in ("euler", "cn"):
        theta = 1.0 if scheme == "euler" else 0.5
        dmc = (m * c - m_old * data.c_old) / dt
        if ale is None:
            F = dmc * v * terms.dx
        else:  # both levels mapped to the midpoint configuration
            J_new, J_old = ale.jacobians
            F = (m * J_new * c - m_old * J_old * data.c_old) / dt * v * terms.dx
        F += theta * galerkin_operator(c, v, terms, data, wp, **spatial)
        R = dmc + theta * strong_residual(c, terms, data, wp, **spatial)
        if scheme == "cn":
            seg_old = data.seg_old if data.seg_old is not None else data.seg
            wp_old = terms.shear_rate * seg_old
            F += (1.0 - theta) * galerkin_operator(data.c_old, v, terms, data, wp_old, **spatial)
            R += (1.0 - theta) * strong_residual(data.c_old, terms, data, wp_old, **spatial)
        tau_args = {"mass": m, "dt": dt}
    else:  # bdf2
        dmc = m * (3.0 * c - 4.0 * data.c_old + data.c_older) / (2.0 * dt)
        if ale is None:
            F = dmc * v * terms.dx
        else:  # levels n and n-1 mapped to x^{n+1}
            J_n, J_nm1 = ale.jacobians
            F = (m * (3.0 * c - 4.0 * J_n * data.c_old + J_nm1 * data.c_older) / (2.0 * dt)
                 * v * terms.dx)
        F += galerkin_operator(c, v, terms, data, wp, **spatial)
        R = dmc + strong_residual(c, terms, data, wp, **spatial)
        tau_args = {"mass": 1.5 * m, "dt": dt}

    if not terms.supg_time_term:
        tau_args = {}
    if terms.supg == "bulk":
        a_vel = _advective_velocity(0.0, terms, ale)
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

    On a moving mesh (``terms.mesh_velocity`` set) the forms are the conservative ALE statement of
    the module docstring; assemble them with the mesh on the scheme's assembly configuration
    (:meth:`femseg.ale.AleGeometry.begin_step`).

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
