"""A plain SciPy method-of-lines solver of eq. (2.14) on a chute: the comparison of bench_mol.py.

What a user writes in an afternoon, using nothing of femseg: central finite volumes in z~ (cell
averages; face values the mean of the two neighbours; zero total flux at both walls, eq. 2.15),

    u~_j dc_i,j/dx~ = -(F_i,j+1/2 - F_i,j-1/2)/h,
    F_i,f = gamma~(z_f) c_i,f sum_k kappa_ik c_k,f - (1/Pe) (c_i,j+1 - c_i,j)/h,

all n species, integrated in x~ by ``scipy.integrate.solve_ivp(method="BDF")`` with the analytic
sparse Jacobian, ``rtol = atol = tol``. Inputs (kappa from eq. 3.3, Pe from eq. 2.13, the relaxed
Bagnold profile eq. 2.20, the inverted inlet eq. 2.21) are computed here with NumPy.

Run once (the whole-process timing of bench_mol.py)::

    python benchmarks/bench_mol_solver.py --single mol fig24 200 1e-4
"""

from __future__ import annotations

import argparse

import numpy as np
import scipy.sparse as sp
from scipy.integrate import solve_ivp

STATIONS = (0.1, 0.3, 0.5, 0.7, 1.0)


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

    def inlet(self, fn):
        """Cell averages of ``fn(z) -> (n, len(z))``: midpoint rule with 16 points a cell, 4096
        in the cells where ``fn`` is not constant (a step is placed to h/4096)."""
        out = np.zeros((self.N, self.n))
        cells = np.arange(self.N)
        for sub in (16, 4096):
            t = (np.arange(sub) + 0.5) / sub
            z = ((cells[:, None] + t[None, :]) * self.h).ravel()
            values = np.asarray(fn(z), dtype=float).reshape(self.n, cells.size, sub)
            varies = np.ptp(values, axis=2).max(axis=0) > 0.0
            done = ~varies if sub == 16 else np.ones(cells.size, bool)
            out[cells[done]] = values[:, done].mean(axis=2).T
            cells = cells[~done]
            if not cells.size:
                break
        return out.ravel()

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



def mol_inputs(case: str):
    """``(u~, gamma~, kappa, Pe, inlet)`` of a case: ``"fig24"`` (2, 3.2, 5 mm; q = 3400 mm^2/s,
    delta = 22 mm, D = 5.1 mm^2/s; beta = 1.37; mixed inlet) or ``"inverted"`` (1, 2, 3 mm;
    Pe = 1000; u~ = z~; eq. 2.21)."""
    sizes = np.array([2.0, 3.2, 5.0] if case == "fig24" else [1.0, 2.0, 3.0])
    S = 0.26 * np.minimum.outer(sizes, sizes) * np.log(sizes[:, None] / sizes[None, :])
    kappa = S / S[-1, 0]
    if case == "fig24":
        peclet = 2.0 * 3400.0 * S[-1, 0] / (22.0 * 5.1)
        b = 1.37
        return (lambda z: (b + 1.0) / (2.0 * b) * (1.0 - (1.0 - z) ** b),
                lambda z: (b + 1.0) / 2.0 * (1.0 - z) ** (b - 1.0), kappa, peclet,
                lambda z: np.full((3, np.size(z)), 1.0 / 3.0))

    def inverted(z):
        z = np.asarray(z, dtype=float)
        small, medium = z >= 0.817, (z >= 0.577) & (z < 0.817)
        return np.array([small, medium, ~(small | medium)], dtype=float)

    return (lambda z: np.asarray(z, dtype=float), lambda z: np.ones_like(np.asarray(z, float)),
            kappa, 1000.0, inverted)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--single", nargs=4, metavar=("METHOD", "CASE", "CELLS", "TOL"),
                        required=True)
    _, case, n, tol = parser.parse_args().single
    u, gamma, kappa, peclet, inlet = mol_inputs(case)
    mol = MolChute(u, gamma, kappa, peclet, int(float(n)))
    mol.solve(mol.inlet(inlet), tol=float(tol))


if __name__ == "__main__":
    main()
