"""Bulk kinematic model of quasi-2D hopper discharge, eq. (5.4) and appendix G.

The horizontal velocity is proportional to the horizontal gradient of the vertical velocity,
``u = -b dw/dx`` (5.4); with continuity ``du/dx + dw/dz = 0`` this gives the parabolic problem

    dw/dz = b d2w/dx2,

in which the height ``z`` plays the role of time: the outlet profile ``w(x, 0) = -q_d/W_o`` (the
seed's uniform-outlet assumption, app. G) spreads upwards. It is solved once as a steady 2-D
problem on the hopper mesh (anisotropic diffusion ``diag(b, 0)``, "advection" ``(0, 1)``):

    int (dw/dz v + b dw/dx dv/dx) dx - int_{inclined wall} w n_z v ds
        [+ sum_K int_K tau (dw/dz - b d2w/dx2) dv/dz dx] = 0,

with ``w`` prescribed on the outlet (and ``w = 0`` on a flat floor). The boundary term of the
diffusion is ``b dw/dx n_x v``; no penetration ``(u, w).n = 0`` turns it into the Robin term
``w n_z v`` on the inclined walls, and into zero on vertical walls, on the symmetry line and on the
top (an outflow boundary in the z-marching view).

Exact conservation. The trial function is the flux density ``m = L(z) w`` (``L`` the meshed
section width), Lagrange on the structured quadrilateral meshes of :mod:`femseg.meshes.hopper`.
Then ``int w dx = int m dxi`` is linear in ``z`` inside each row of cells, and testing with the row
functions ``v(z)`` (which lie in the test space) gives ``int v dQ/dz dz = 0`` for all of them
(Leibniz's rule and the Robin term cancel exactly), hence ``Q(z) = -q_d`` on every horizontal
line to round-off. The optional SUPG term (``tau = supg h_z/2``, ``h_z`` the cell's extent in
``z``) makes the scheme monotone but breaks that identity at the inclined walls (``O(h)`` leak);
the default is the centred Galerkin scheme, whose over/undershoots stay below 0.1 % here.

Derived fields are the velocity ``(u, w)``, its magnitude, and the shear-rate magnitude
``gamma_dot = sqrt((du/dx - dw/dz)^2 + (du/dz + dw/dx)^2) = sqrt(2 E:E)`` used in the diffusion
coefficient ``D = C_D gamma_dot d_bar^2`` (5.5). Particle paths, residence times, section fluxes
and MPI-safe point evaluation (for reuse on another, moving mesh) are methods of
:class:`BulkVelocity`; :class:`BulkKinematics` offers the fields through the
:class:`~femseg.kinematics.base.Kinematics` protocol on any domain. SI units throughout (m, s;
``q_d`` in m^2/s per unit depth): this module stays in SI internally, and a scene converts its
inputs (bare lengths in mm, SPEC units) at its boundary (:mod:`femseg.scenes.hopper_kinematics`).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType

import numpy as np
import ufl
from dolfinx import fem, geometry
from dolfinx.fem import petsc as fem_petsc
from mpi4py import MPI
from scipy.integrate import solve_ivp

from femseg.domain import Domain
from femseg.errors import (
    FemsegError,
    require_choice,
    require_int,
    require_positive,
    require_range,
)
from femseg.meshes.hopper import HopperGeometry, is_half

__all__ = [
    "BulkKinematics",
    "BulkVelocity",
    "ParticlePath",
    "bin_fourier_solution",
    "kinematic_length",
    "plug_flow_decay_length",
    "section_width",
    "solve_bulk_velocity",
    "solve_kinematic_model",
]

_prefix = itertools.count()
_DIRECT = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
_MASS = {"ksp_type": "cg", "pc_type": "jacobi", "ksp_rtol": 1e-13, "ksp_atol": 1e-30,
         "ksp_max_it": 2000}


def kinematic_length(d_bar: float, *, factor: float = 3.0) -> float:
    """Kinematic scaling length ``b = factor * d_bar`` of eq. (5.4), ``1.5 <= factor <= 4.5``."""
    require_positive("d_bar", d_bar, units="m")
    require_range("b_factor", factor, 1.5, 4.5)
    return factor * d_bar


def plug_flow_decay_length(W: float, b: float) -> float:
    """Decay length ``W^2/(4 pi^2 b)`` of the slowest symmetric mode of (5.4) with continuity.

    In the vertical section the deviation from plug flow ``w = -q_d/W`` decays like
    ``exp(-z/ell)`` with ``ell = 1/(b k^2)``, ``k = 2 pi/W`` (mode ``cos(2 pi x/W)``).
    """
    return require_positive("W", W) ** 2 / (4.0 * math.pi**2 * require_positive("b", b))


def bin_fourier_solution(x: np.ndarray, z: np.ndarray, *, W: float, W_o: float, q_d: float,
                         b: float, tol: float = 1e-15) -> np.ndarray:
    """Exact ``w`` in a flat-bottomed bin with a centred slot, eqs. (5.4) + continuity.

    ``dw/dz = b d2w/dx2`` on ``0 < x < W`` with ``dw/dx = 0`` at the walls and
    ``w(x, 0) = -q_d/W_o`` on the slot ``|x - W/2| < W_o/2`` (0 on the floor) gives

        w = -q_d/W - sum_n (4 q_d)/(n pi W_o) cos(n pi/2) sin(n pi W_o/(2W)) cos(n pi x/W)
            exp(-b (n pi/W)^2 z),

    over even ``n`` only (the odd terms vanish by symmetry). Terms are summed until
    ``exp(-b k_n^2 z_min) < tol`` for the smallest positive ``z``; at ``z = 0`` the step itself is
    returned (for ``z <= 1e-9 W``), with the half value on the slot edges (the series' limit).
    """
    x = np.asarray(x, dtype=float)
    z = np.broadcast_to(np.asarray(z, dtype=float), x.shape)
    x1, x2 = 0.5 * (W - W_o), 0.5 * (W + W_o)
    edge = 1e-12 * W
    step = np.where((x > x1 + edge) & (x < x2 - edge), 1.0, 0.0)
    step = np.where((np.abs(x - x1) <= edge) | (np.abs(x - x2) <= edge), 0.5, step)
    out = -q_d / W_o * step
    pos = z > 1e-9 * W
    if not np.any(pos):
        return out
    xp, zp = x[pos], z[pos]
    series = np.full(xp.shape, -q_d / W)
    z_min = float(zp.min())
    n_max = 2 + int(W / math.pi * math.sqrt(-math.log(tol) / (b * z_min)))
    for n in range(2, n_max + 1, 2):
        k = n * math.pi / W
        a_n = -4.0 * q_d / (n * math.pi * W_o) * math.cos(0.5 * n * math.pi) * math.sin(
            0.5 * k * W_o)
        series += a_n * np.cos(k * xp) * np.exp(-b * k * k * zp)
    out[pos] = series
    return out


@dataclass(frozen=True, slots=True)
class ParticlePath:
    """A particle path of the bulk flow from its start to the outlet ``z = 0``.

    Attributes:
        t: time since the start (s), increasing.
        x, z: positions (m).
    """

    t: np.ndarray
    x: np.ndarray
    z: np.ndarray

    @property
    def residence_time(self) -> float:
        """Time to reach the outlet (s)."""
        return float(self.t[-1])


class _PointEvaluator:
    """MPI-safe point evaluation: every rank passes the same points and gets the same values."""

    def __init__(self, mesh) -> None:
        self.mesh = mesh
        tdim = mesh.topology.dim
        self.n_owned = mesh.topology.index_map(tdim).size_local
        owned = np.arange(self.n_owned, dtype=np.int32)
        self.tree = geometry.bb_tree(mesh, tdim, entities=owned, padding=1e-12)
        self.midpoints = geometry.create_midpoint_tree(mesh, tdim, owned)

    def cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point: owning local cell (-1 if another rank owns it) and the owning rank."""
        comm = self.mesh.comm
        n = points.shape[0]
        candidates = geometry.compute_collisions_points(self.tree, points)
        colliding = geometry.compute_colliding_cells(self.mesh, candidates, points)
        offsets = colliding.offsets
        found = offsets[1:] > offsets[:-1]
        cell = np.full(n, -1, dtype=np.int32)
        cell[found] = colliding.array[offsets[:-1][found]]
        dist = np.where(found, 0.0, np.inf)
        lost = np.flatnonzero(cell < 0)
        if len(lost) and self.n_owned:
            near = geometry.compute_closest_entity(self.tree, self.midpoints, self.mesh,
                                                   points[lost])
            ok = near >= 0
            cell[lost[ok]] = near[ok]
            dist[lost[ok]] = np.sqrt(geometry.squared_distance(
                self.mesh, self.mesh.topology.dim, near[ok], points[lost[ok]]))
        best = np.empty_like(dist)
        comm.Allreduce(dist, best, op=MPI.MIN)
        mine = np.where(dist <= best, comm.rank, comm.size).astype(np.int32)
        owner = np.empty_like(mine)
        comm.Allreduce(mine, owner, op=MPI.MIN)
        cell[owner != comm.rank] = -1
        return cell, owner

    def __call__(self, function: fem.Function, points: np.ndarray) -> np.ndarray:
        """Values of ``function`` at ``points`` (shape ``(n, 2)`` or ``(n, 3)``)."""
        pts = np.zeros((points.shape[0], 3))
        pts[:, : points.shape[1]] = points
        cell, _ = self.cells(pts)
        size = function.function_space.value_size
        values = np.zeros((pts.shape[0], size))
        mine = np.flatnonzero(cell >= 0)
        if len(mine):
            values[mine] = function.eval(pts[mine], cell[mine]).reshape(len(mine), size)
        total = np.empty_like(values)
        self.mesh.comm.Allreduce(values, total, op=MPI.SUM)
        return total


def _cell_vertices(mesh) -> np.ndarray:
    """Geometry nodes of each cell's vertices, in order around the cell (triangles, quads)."""
    nodes = mesh.geometry.dofmaps[0]
    if mesh.topology.cell_name() == "quadrilateral":
        return nodes[:, [0, 1, 3, 2]]
    return nodes[:, :3]


def _cell_height(mesh) -> fem.Function:
    """DG0 field of each cell's extent in ``z`` (the SUPG length along the z-advection)."""
    Q = fem.functionspace(mesh, ("DG", 0))
    h = fem.Function(Q)
    n_cells = mesh.topology.index_map(2).size_local + mesh.topology.index_map(2).num_ghosts
    z = mesh.geometry.x[_cell_vertices(mesh)[:n_cells], 1]
    h.x.array[Q.dofmap.list[:n_cells, 0]] = z.max(axis=1) - z.min(axis=1)
    return h


def _interpolate_nonmatching(target: fem.Function, source: fem.Function) -> None:
    """``target`` (on any mesh) from ``source``; target nodes outside the source mesh get zero."""
    msh = target.function_space.mesh
    imap = msh.topology.index_map(msh.topology.dim)
    cells = np.arange(imap.size_local + imap.num_ghosts, dtype=np.int32)
    data = fem.create_interpolation_data(target.function_space, source.function_space, cells,
                                         padding=1e-10)
    target.x.array[:] = 0.0
    target.interpolate_nonmatching(source, cells, data)
    target.x.scatter_forward()


def _solve(a, L, u: fem.Function, bcs, options: dict, name: str) -> None:
    problem = fem_petsc.LinearProblem(a, L, u=u, bcs=bcs, petsc_options=options,
                                      petsc_options_prefix=f"femseg_{name}_{next(_prefix)}_")
    problem.solve()
    reason = problem.solver.getConvergedReason()
    if reason <= 0:
        raise FemsegError("petsc_options", f"the {name} solve diverged (reason {reason})",
                          "a converging KSP, e.g. ksp_type=preonly, pc_type=lu")


def _facets(domain: Domain, *names: str) -> np.ndarray:
    """Local facets of those named boundaries the domain has (a bin has a floor, a hopper not)."""
    parts = [domain.facets(n) for n in names if n in domain.boundaries]
    return np.concatenate(parts) if parts else np.empty(0, dtype=np.int32)


def section_width(domain: Domain, z, xp: ModuleType = np):
    """Meshed width ``L(z)`` of the horizontal section at height ``z`` (NumPy or UFL ``xp``).

    ``L = W - 2 x_wall(z)`` for a full mesh and half of it for a half mesh, with
    ``x_wall = max(0, (W - W_o)/2 - z/tan(beta))`` in a hopper and 0 in a bin.
    """
    g = domain.geometry
    scale = 0.5 if is_half(domain) else 1.0
    if not isinstance(g, HopperGeometry):
        return scale * g.W + 0.0 * z
    x_wall = g.x_outlet[0] - z / math.tan(g.beta)
    x_wall = xp.maximum(x_wall, 0.0) if xp is np else ufl.max_value(x_wall, 0.0)
    return scale * (g.W - 2.0 * x_wall)


def solve_kinematic_model(
    domain: Domain,
    *,
    b: float,
    bottom: Callable[[np.ndarray], np.ndarray],
    degree: int = 1,
    supg: float = 0.0,
    petsc_options: dict | None = None,
) -> fem.Function:
    """Flux density ``m = L(z) w`` of eq. (5.4) with continuity, for given ``w`` on the bottom.

    The unknown is ``m`` (Lagrange, degree 1 or 2) and ``w = m/L`` with ``L`` the meshed section
    width (:func:`section_width`): on the structured meshes of :mod:`femseg.meshes.hopper`
    (quadrilaterals) ``m`` is polynomial in ``(xi, z)``, ``xi = (x - x_wall)/L``, so the section
    flux ``int w dx = int m dxi`` is linear in ``z`` inside each row of cells, and the Galerkin
    equations with row test functions (functions of ``z`` only) force it to be constant: the
    discrete discharge is conserved on every horizontal line, to round-off.

    Args:
        domain: hopper or bin mesh (:mod:`femseg.meshes.hopper`).
        b: kinematic scaling length (m), eq. (5.4).
        bottom: ``w`` on the outlet and floor facets as a function of the coordinates
            (``x`` of shape ``(3, n)`` -> ``(n,)``), e.g. a smooth profile for verification.
        degree: Lagrange degree (1 or 2).
        supg: SUPG weight, ``tau = supg h_z/2`` along ``z``. 0 (default): centred Galerkin,
            exactly conservative, small over/undershoots near the outlet; 1: fully upwinded and
            monotone, but the inclined walls then leak ``O(h)`` of the discharge.
        petsc_options: KSP options merged over the default MUMPS LU.
    """
    require_positive("b", b, units="m")
    require_int("degree", degree, 1, 2)
    require_range("supg", supg, 0.0, 1.0)
    msh = domain.mesh
    V = fem.functionspace(msh, ("Lagrange", degree))
    m, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    X = ufl.SpatialCoordinate(msh)
    w = m / section_width(domain, X[1], ufl)
    b_c = fem.Constant(msh, float(b))
    q = 2 * degree + 2
    dx = ufl.Measure("dx", domain=msh, metadata={"quadrature_degree": q})
    ds = ufl.Measure("ds", domain=msh, subdomain_data=domain.facet_tags,
                     metadata={"quadrature_degree": q})
    n = ufl.FacetNormal(msh)
    a = (w.dx(1) * v + b_c * w.dx(0) * v.dx(0)) * dx
    if "inclined_wall" in domain.boundaries:
        a -= w * n[1] * v * ds(domain.boundaries["inclined_wall"])
    if supg > 0.0:
        tau = 0.5 * float(supg) * _cell_height(msh)
        residual = w.dx(1) - b_c * w.dx(0).dx(0)
        a += tau * residual * v.dx(1) * dx
    L = ufl.ZeroBaseForm((v,))
    facets = _facets(domain, "outlet", "floor")
    dofs = fem.locate_dofs_topological(V, msh.topology.dim - 1, facets)
    g = fem.Function(V)
    g.interpolate(lambda x: bottom(x) * section_width(domain, x[1]))
    bcs = [fem.dirichletbc(g, dofs)]
    mh = fem.Function(V, name="m")
    _solve(a, L, mh, bcs, {**_DIRECT, **(petsc_options or {})}, "hopper_kinematics")
    return mh


def _uniform_outlet(domain: Domain, q_d: float) -> Callable[[np.ndarray], np.ndarray]:
    """``w = -q_d/W_o`` on the outlet and 0 on a flat floor (P1-exact outlet flux).

    A slot-edge node between a floor element of width ``h_f`` and a slot element of width ``h_s``
    takes the fraction ``h_s/(h_f + h_s)`` of the slot value, so that the interpolated outlet
    flux is exactly ``q_d`` (half and half for equal widths).
    """
    g = domain.geometry
    x1, x2 = g.x_outlet
    w_o = -q_d / g.W_o
    if "floor" not in domain.boundaries:
        return lambda x: np.full(x.shape[1], w_o)
    tol = 1e-9 * g.W
    xb = domain.mesh.geometry.x
    xb = xb[np.abs(xb[:, 1]) <= tol, 0]
    comm = domain.mesh.comm
    h_f = comm.allreduce(float(np.min(x1 - xb[xb < x1 - tol], initial=np.inf)), op=MPI.MIN)
    h_s = comm.allreduce(float(np.min(xb[xb > x1 + tol] - x1, initial=np.inf)), op=MPI.MIN)
    edge_value = h_s / (h_f + h_s)

    def profile(x: np.ndarray) -> np.ndarray:
        inside = np.where((x[0] > x1 + tol) & (x[0] < x2 - tol), 1.0, 0.0)
        edge = (np.abs(x[0] - x1) <= tol) | (np.abs(x[0] - x2) <= tol)
        return w_o * np.where(edge, edge_value, inside)

    return profile


def solve_bulk_velocity(
    domain: Domain,
    *,
    q_d: float,
    b: float,
    degree: int = 1,
    supg: float = 0.0,
    petsc_options: dict | None = None,
) -> BulkVelocity:
    """Bulk velocity of the hopper (or bin) for a discharge rate ``q_d``, eq. (5.4) and app. G.

    The outlet velocity is uniform, ``w = -q_d/W_o`` (app. G); on a bin's flat floor ``w = 0``,
    and the slot-edge nodes take the fraction that makes the discrete outlet flux exact.

    Args:
        domain: hopper or bin mesh (:func:`~femseg.meshes.hopper.build_hopper_mesh`,
            :func:`~femseg.meshes.hopper.build_bin_mesh`).
        q_d: 2-D discharge rate of the whole hopper (m^2/s per unit depth); a half mesh carries
            ``q_d/2``.
        b: kinematic scaling length (m), ``b = 3 d_bar`` in the seed (:func:`kinematic_length`).
        degree: Lagrange degree (1 or 2).
        supg: SUPG weight in ``[0, 1]`` (see :func:`solve_kinematic_model`).
        petsc_options: KSP options merged over MUMPS LU.

    Raises:
        FemsegError: naming ``q_d``, ``b``, ``degree`` or ``supg`` for invalid values.
    """
    require_positive("q_d", q_d, units="m^2/s")
    m = solve_kinematic_model(domain, b=b, bottom=_uniform_outlet(domain, q_d), degree=degree,
                              supg=supg, petsc_options=petsc_options)
    return BulkVelocity(domain, m, q_d=q_d, b=b)


class BulkVelocity:
    """The bulk velocity field of eq. (5.4), computed once, evaluated anywhere.

    Attributes:
        domain: the mesh it was computed on.
        q_d, b: discharge rate (m^2/s) and kinematic length (m).
        m: the computed flux density ``m = L(z) w`` (:func:`solve_kinematic_model`).
        w, u: vertical and horizontal velocity (Lagrange Functions: ``w`` interpolates ``m/L``,
            ``u`` is the L2 projection of ``-b dw/dx`` with no penetration imposed at the wall
            nodes, so that the vector Function is tangent to every straight wall).
        velocity: vector Function ``(u, w)``.
        speed: ``|(u, w)|``.
        shear_rate: ``gamma_dot = sqrt((u_x - w_z)^2 + (u_z + w_x)^2)`` for eq. (5.5).
    """

    def __init__(self, domain: Domain, m: fem.Function, *, q_d: float, b: float) -> None:
        self.domain, self.m, self.q_d, self.b = domain, m, float(q_d), float(b)
        msh = domain.mesh
        V = m.function_space
        degree = V.element.basix_element.degree
        self._dx = ufl.Measure("dx", domain=msh, metadata={"quadrature_degree": 2 * degree + 2})
        self._w_exact = m / section_width(domain, ufl.SpatialCoordinate(msh)[1], ufl)
        self.w = fem.Function(V, name="w")
        self.w.interpolate(fem.Expression(self._w_exact, V.element.interpolation_points))
        w = self.w
        self.u = self._project(-self.b * self._w_exact.dx(0), V, "u", self._wall_conditions())
        V2 = fem.functionspace(msh, ("Lagrange", degree, (2,)))
        self.velocity = fem.Function(V2, name="velocity")
        self.velocity.interpolate(
            fem.Expression(ufl.as_vector((self.u, w)), V2.element.interpolation_points))
        self.speed = fem.Function(V, name="speed")
        self.speed.interpolate(
            fem.Expression(ufl.sqrt(self.u**2 + w**2), V.element.interpolation_points))
        gamma = ufl.sqrt((self.u.dx(0) - w.dx(1)) ** 2 + (self.u.dx(1) + w.dx(0)) ** 2)
        self.shear_rate = self._project(gamma, V, "shear_rate")
        self._evaluator = _PointEvaluator(msh)

    def _project(self, expr, V, name: str, bcs=()) -> fem.Function:
        f, v = ufl.TrialFunction(V), ufl.TestFunction(V)
        out = fem.Function(V, name=name)
        _solve(f * v * self._dx, expr * v * self._dx, out, list(bcs), dict(_MASS), "projection")
        return out

    def _wall_conditions(self) -> list[fem.DirichletBC]:
        """Nodal no-penetration conditions for the projection of ``u``.

        ``u = -w n_z/n_x`` (``-w/tan(beta)`` left, ``+w/tan(beta)`` right) on the inclined walls,
        ``u = 0`` on vertical walls and the symmetry line; the latter come last, so the wall
        kinks at ``z = H_c`` get ``u = 0``.
        """
        V, g = self.w.function_space, self.domain.geometry
        fdim = self.domain.mesh.topology.dim - 1
        bcs = []
        if "inclined_wall" in self.domain.boundaries:
            u_wall = fem.Function(V)
            side = np.sign(V.tabulate_dof_coordinates()[:, 0] - 0.5 * g.W)
            u_wall.x.array[:] = side * self.w.x.array / math.tan(g.beta)
            dofs = fem.locate_dofs_topological(V, fdim, self.domain.facets("inclined_wall"))
            bcs.append(fem.dirichletbc(u_wall, dofs))
        facets = _facets(self.domain, "vertical_wall", "symmetry")
        dofs = fem.locate_dofs_topological(V, fdim, facets)
        bcs.append(fem.dirichletbc(0.0, dofs, V))
        return bcs

    @property
    def meshed_flux(self) -> float:
        """Exact section flux of the meshed domain: ``-q_d`` (full) or ``-q_d/2`` (half)."""
        return -self.q_d * (0.5 if is_half(self.domain) else 1.0)

    def ufl_velocity(self) -> ufl.core.expr.Expr:
        """``(-b dw/dx, w)`` of the discrete ``w = m/L`` (exact, discontinuous derivative)."""
        return ufl.as_vector((-self.b * self._w_exact.dx(0), self._w_exact))

    def diffusivity(self, d_bar: float, *, C_D: float = 0.1) -> fem.Function:
        """``D = C_D gamma_dot d_bar^2``, eq. (5.5) (m^2/s), as a Function like ``shear_rate``."""
        require_positive("d_bar", d_bar, units="m")
        require_positive("C_D", C_D)
        D = fem.Function(self.shear_rate.function_space, name="D")
        D.x.array[:] = C_D * d_bar**2 * self.shear_rate.x.array
        return D

    def evaluate(self, points: np.ndarray) -> np.ndarray:
        """Velocity ``(u, w)`` at ``points`` (shape ``(n, 2)``); collective, same on all ranks.

        Points slightly outside the mesh take the value of the closest cell's polynomial.
        """
        return self._evaluator(self.velocity, np.atleast_2d(np.asarray(points, dtype=float)))

    def interpolate_to(self, target: fem.Function) -> None:
        """Interpolate the velocity into ``target`` (vector Function on any, e.g. moving, mesh).

        Uses ``Function.interpolate_nonmatching``; target nodes outside this hopper get zero.
        """
        if target.function_space.value_shape != (2,):
            raise FemsegError("target", f"value shape {target.function_space.value_shape}",
                              "a 2-vector Function")
        _interpolate_nonmatching(target, self.velocity)

    def section_flux(self, z: float) -> float:
        """``int w dx = int m dx / L(z)`` across the section at height ``z`` (m^2/s); collective.

        The line is cut into its pieces inside each owned cell and ``m`` (polynomial of degree
        <= 2 along the piece) is integrated exactly by two-point Gauss quadrature; a row of nodes
        is counted once (cells with ``z_min <= z < z_max``, the top row ``z_min < z <= z_max``).
        """
        msh = self.domain.mesh
        z = float(z)
        n_owned = msh.topology.index_map(2).size_local
        xz = msh.geometry.x[_cell_vertices(msh)[:n_owned], :2]
        n_v = xz.shape[1]
        zmin, zmax = xz[:, :, 1].min(axis=1), xz[:, :, 1].max(axis=1)
        top = self.domain.geometry.H
        hit = (zmin < z) & (z <= zmax) if z >= top - 1e-12 * top else (zmin <= z) & (z < zmax)
        cells = np.flatnonzero(hit).astype(np.int32)
        x_lo, x_hi = np.full(len(cells), np.inf), np.full(len(cells), -np.inf)
        for i in range(n_v):
            j = (i + 1) % n_v
            a, c = xz[cells, i], xz[cells, j]
            dz = c[:, 1] - a[:, 1]
            crosses = ((a[:, 1] - z) * (c[:, 1] - z) <= 0) & (dz != 0)
            s = np.where(crosses, (z - a[:, 1]) / np.where(dz != 0, dz, 1.0), 0.0)
            xc = a[:, 0] + s * (c[:, 0] - a[:, 0])
            x_lo = np.where(crosses, np.minimum(x_lo, xc), x_lo)
            x_hi = np.where(crosses, np.maximum(x_hi, xc), x_hi)
        ok = x_hi > x_lo
        cells, x_lo, x_hi = cells[ok], x_lo[ok], x_hi[ok]
        total = 0.0
        if len(cells):
            mid, half = 0.5 * (x_lo + x_hi), 0.5 * (x_hi - x_lo)
            for s in (-1.0 / math.sqrt(3.0), 1.0 / math.sqrt(3.0)):
                pts = np.column_stack([mid + s * half, np.full(len(cells), z),
                                       np.zeros(len(cells))])
                total += float(np.sum(half * self.m.eval(pts, cells).ravel()))
        return msh.comm.allreduce(total, op=MPI.SUM) / float(section_width(self.domain, z))

    def plug_flow_deviation(self, z: float, *, n_points: int = 201) -> float:
        """``max_x |w(x, z)/w_mean - 1|`` across the section, ``w_mean`` = section flux / width."""
        x_left = float(self.domain.geometry.left_wall(z))
        x_max = self.domain.attrs["x_max"]
        x = np.linspace(x_left, x_max, n_points)
        w = self.evaluate(np.column_stack([x, np.full_like(x, z)]))[:, 1]
        w_mean = self.section_flux(z) / (x_max - x_left)
        return float(np.max(np.abs(w / w_mean - 1.0)))

    def particle_path(self, x0: float, z0: float, *, rtol: float = 1e-7) -> ParticlePath:
        """Path of the particle at ``(x0, z0)`` down to the outlet ``z = 0``; collective.

        With ``z`` as the independent variable, ``dx/dz = u/w`` and ``dt/dz = 1/w`` (``w < 0``)
        are integrated by RK45 from ``z0`` to 0.

        Raises:
            FemsegError: naming ``z0`` or ``x0`` if the start is outside the hopper, or ``w`` if
                the flow is not downward along the path.
        """
        g = self.domain.geometry
        require_range("z0", z0, 0.0, g.H, units="m")
        require_range("x0", x0, float(g.left_wall(z0)), self.domain.attrs["x_max"], units="m")

        def rhs(z: float, y: np.ndarray) -> np.ndarray:
            u, w = self.evaluate(np.array([[y[0], z]]))[0]
            if not w < 0.0:
                raise FemsegError("w", f"non-downward bulk velocity {w:g} at ({y[0]:g}, {z:g})",
                                  "w < 0 along the path")
            return np.array([u / w, 1.0 / w])

        if z0 == 0.0:
            return ParticlePath(np.zeros(1), np.array([x0]), np.zeros(1))
        sol = solve_ivp(rhs, (z0, 0.0), [x0, 0.0], method="RK45", rtol=rtol, atol=1e-12)
        if not sol.success:
            raise FemsegError("z0", f"particle path integration failed: {sol.message}",
                              "a start inside the flowing bulk")
        return ParticlePath(t=sol.y[1], x=sol.y[0], z=sol.t)

    def residence_time(self, x0: float, z0: float) -> float:
        """Time (s) for the particle at ``(x0, z0)`` to reach the outlet; collective."""
        return self.particle_path(x0, z0).residence_time


class BulkKinematics:
    """The hopper bulk model as a :class:`~femseg.kinematics.base.Kinematics` provider (SI units).

    Velocity ``(u, w)`` of eq. (5.4), shear rate ``gamma_dot`` and ``D = C_D gamma_dot d_bar^2``
    (eq. 5.5), in m/s, 1/s and m^2/s: the hopper kinematics stay in SI internally, a scene
    converts at its boundary. The shear rate is :attr:`BulkVelocity.shear_rate` clipped at 0
    (its L2 projection undershoots slightly near the outlet corners), so D >= 0. The bulk does
    not segregate (layer indicator 0 unless given; percolation would act along ``(0, 1)``). The
    model is steady (eq. 5.4 does not depend on ``t``). On the domain the bulk velocity was
    computed on, the attributes are the :class:`BulkVelocity`'s own Functions; :meth:`update`
    with any other domain (the moving bulk region of a discharge, a remeshed domain)
    interpolates them onto that domain's *current* geometry (Lagrange degree ``degree``; nodes
    outside the hopper get zero), rebuilding the Functions when the domain object changes.

    Args:
        bulk: the computed bulk velocity (:func:`solve_bulk_velocity`).
        d_bar: mean particle diameter (m) of eq. (5.5).
        C_D: constant of eq. (5.5) (the seed: 0.1).
        diffusion: ``"isotropic"`` (default) or ``"normal"``.
        layer_indicator: chi of the bulk (0: no segregation).
        degree: Lagrange degree of the Functions on another domain.

    Attributes:
        bulk: the :class:`BulkVelocity`.
        velocity: vector Function ``(u, w)`` on the current domain.
        shear_rate, diffusivity: scalar Functions on the current domain.
        normal: ``(0, 1)``; layer_indicator, diffusion: as given.
    """

    def __init__(self, bulk: BulkVelocity, *, d_bar: float, C_D: float = 0.1,
                 diffusion: str = "isotropic", layer_indicator: float = 0.0,
                 degree: int = 1) -> None:
        self.bulk = bulk
        self.d_bar = require_positive("d_bar", d_bar, units="m")
        self.C_D = require_positive("C_D", C_D)
        self.diffusion = require_choice("diffusion", diffusion, ("isotropic", "normal"))
        self.layer_indicator = require_range("layer_indicator", layer_indicator, 0.0, 1.0)
        self.degree = require_int("degree", degree, 1, 2)
        self.normal = ufl.as_vector((0.0, 1.0))
        V = bulk.shear_rate.function_space
        self._source_gamma = fem.Function(V, name="shear_rate")
        self._source_gamma.x.array[:] = np.maximum(bulk.shear_rate.x.array, 0.0)
        self._source_D = fem.Function(V, name="D")
        self._source_D.x.array[:] = self.C_D * self.d_bar**2 * self._source_gamma.x.array
        self.domain: Domain | None = None
        self.update(0.0, bulk.domain)

    def update(self, t: float, domain: Domain) -> None:
        """Fields on ``domain``'s current geometry (steady model: ``t`` is not used)."""
        if domain is self.bulk.domain:
            if self.domain is not domain:
                self.domain = domain
                self.velocity = self.bulk.velocity
                self.shear_rate = self._source_gamma
                self.diffusivity = self._source_D
            return
        if domain is not self.domain:
            self.domain = domain
            V = fem.functionspace(domain.mesh, ("Lagrange", self.degree))
            V2 = fem.functionspace(domain.mesh, ("Lagrange", self.degree, (2,)))
            self.velocity = fem.Function(V2, name="velocity")
            self.shear_rate = fem.Function(V, name="shear_rate")
            self.diffusivity = fem.Function(V, name="D")
        _interpolate_nonmatching(self.velocity, self.bulk.velocity)
        _interpolate_nonmatching(self.shear_rate, self._source_gamma)
        _interpolate_nonmatching(self.diffusivity, self._source_D)
