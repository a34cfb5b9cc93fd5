"""femseg's x~-march against a plain SciPy method-of-lines solver of eq. (2.14), in one run.

The method-of-lines (MOL) solver is what a user would write in an afternoon (the seed solved these
scenes with MATLAB's pdepe, a method-of-lines code): central finite volumes in z~ (cell averages,
face values averaged from the two neighbours, zero total flux at both walls, eq. 2.15),

    u~_j dc_i,j/dx~ = -(F_i,j+1/2 - F_i,j-1/2)/h,
    F_i,f = gamma~(z_f) c_i,f sum_k kappa_ik c_k,f - (1/Pe) (c_i,j+1 - c_i,j)/h,

integrated in x~ by ``scipy.integrate.solve_ivp(method="BDF")`` with the analytic sparse Jacobian.
All n species are solved (as femseg does). Error = max |c - c_ref| over species and depth at
x~ = 0.1, 0.3, 0.5, 0.7, 1.0 (every method on its own points) against a converged reference (femseg
march, 3200 cells, tol 1e-10; the MOL at 3200 cells agrees with it, printed).

Cases (one run measures all of them and prints the tables in BENCHMARKS.md's format):

* ``fig24``: fig. 2.4 (2, 3.2, 5 mm; relaxed Bagnold beta = 1.37; Pe = 29; mixed inlet).
  Every (cells, tolerance) pair of each method is timed; the Pareto front of solve time against
  error is interpolated (log-log) at 1e-3, 1e-4, 1e-5 and the ratio femseg / MOL printed. The
  whole-process time (a fresh Python running the solver once, imports and JIT cache included) is
  measured for both at error ~1e-4.
* ``inverted``: the inverted inlet (eq. 2.21) at Pe = 1000, linear profile, sizes 1, 2, 3 mm:
  error at equal solve time, and femseg's bounds.
* ``heap``: the 50-species heap march of ``make demo`` (demos/heap_lognormal.toml: CN, 200 cells,
  dx = 0.005) against the adaptive march at the same error (the fig. 3.3 curve and fig. 3.4 pdfs
  of :mod:`benchmarks.bench_heap`, against a fine reference).

Run::

    .venv/bin/python benchmarks/bench_mol.py [--quick] [--cases fig24 inverted heap]

Times are wall-clock seconds of one warm solve (forms compiled before timing), best of
``--repeat`` (default 3, 1 with ``--quick``).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

STATIONS = (0.1, 0.3, 0.5, 0.7, 1.0)
LEVELS = (1e-3, 1e-4, 1e-5)
ROOT = Path(__file__).resolve().parents[1]


# -- the method-of-lines solver ----------------------------------------------------------------

class MolChute:
    """Central finite volumes in z~ for eq. (2.14) on a chute (wall bottom), all species.

    Args:
        u, gamma: NumPy ``u~(z~)`` and ``gamma~(z~)``.
        kappa: antisymmetric (n, n). peclet: Pe. n_cells: cells across the layer.
    """

    def __init__(self, u, gamma, kappa, peclet, n_cells):
        self.n, self.N = kappa.shape[0], n_cells
        self.h = 1.0 / n_cells
        self.zc = (np.arange(n_cells) + 0.5) * self.h
        self.u = u(self.zc)
        self.gf = gamma(np.arange(1, n_cells) * self.h)  # interior faces
        self.K, self.D = kappa, 1.0 / peclet
        n, N = self.n, self.N
        # node-major unknowns j n + i; Jacobian pattern: blocks (j, j +- 1) and (j, j)
        j = np.arange(N)
        rows, cols = [], []
        for dj in (-1, 0, 1):
            jj = j[(j + dj >= 0) & (j + dj < N)]
            r = (jj[:, None, None] * n + np.arange(n)[None, :, None]) * np.ones((1, 1, n), int)
            c = ((jj + dj)[:, None, None] * n + np.arange(n)[None, None, :]) * np.ones((1, n, 1),
                                                                                     int)
            rows.append(r.ravel())
            cols.append(c.ravel())
        self._rows, self._cols = np.concatenate(rows), np.concatenate(cols)

    def inlet(self, fn, *, sub=64):
        """Cell averages of ``fn(z) -> (n, len(z))`` (midpoint rule with ``sub`` points a cell)."""
        t = (np.arange(sub) + 0.5) / sub
        z = (np.arange(self.N)[:, None] + t[None, :]).ravel() * self.h
        return np.asarray(fn(z)).reshape(self.n, self.N, sub).mean(axis=2).T.ravel()

    def _faces(self, C):
        cf = 0.5 * (C[1:] + C[:-1])  # (N-1, n)
        sf = cf @ self.K.T
        F = self.gf[:, None] * cf * sf - self.D * (C[1:] - C[:-1]) / self.h
        return cf, sf, F

    def rhs(self, x, y):
        C = y.reshape(self.N, self.n)
        _, _, F = self._faces(C)
        div = np.zeros_like(C)
        div[:-1] += F
        div[1:] -= F
        return (-div / (self.h * self.u[:, None])).ravel()

    def jac(self, x, y):
        n, N, h = self.n, self.N, self.h
        C = y.reshape(N, n)
        cf, sf, _ = self._faces(C)
        eye = np.eye(n)
        # dF_f,i / dc_(left or right),k = gamma (d_ik s_i + c_i K_ik)/2 -/+ D/h d_ik
        dadv = 0.5 * self.gf[:, None, None] * (eye[None] * sf[:, :, None]
                                              + cf[:, :, None] * self.K[None])
        dL = dadv + (self.D / h) * eye[None]  # w.r.t. the left cell j
        dR = dadv - (self.D / h) * eye[None]  # w.r.t. the right cell j + 1
        # row j: -(F_j+1/2 - F_j-1/2)/(h u_j); face j lies between cells j and j + 1
        diag = np.zeros((N, n, n))
        diag[:-1] += dL
        diag[1:] -= dR
        scale = -1.0 / (h * self.u)[:, None, None]
        blocks = [-dL * scale[1:], diag * scale, dR * scale[:-1]]
        data = np.concatenate([b.ravel() for b in blocks])
        return sp.csc_matrix((data, (self._rows, self._cols)), shape=(N * n, N * n))

    def solve(self, c_in, *, tol, x_end=1.0, stations=STATIONS):
        """Profiles (len(stations), N, n) and the number of right-hand-side evaluations."""
        sol = solve_ivp(self.rhs, (0.0, x_end), c_in, method="BDF", t_eval=stations,
                        jac=self.jac, rtol=tol, atol=tol)
        if not sol.success:
            raise RuntimeError(sol.message)
        return sol.y.T.reshape(len(stations), self.N, self.n), sol


# -- cases -------------------------------------------------------------------------------------
