"""Dimensionless groups of the advection-diffusion-segregation model (pure functions).

Units: lengths in mm, times in s, 2-D feed rates q in mm^2/s, diffusion coefficients in mm^2/s,
segregation lengths S in mm, rotation rates in rad/s, gravity in mm/s^2.

* Chute, eqs. (2.13)-(2.14): kappa_ij = S_ij / S_ls, Pe = 2 q S_ls / (delta D), L = delta^2 / S_ls.
* Bounded / modulated heap, eqs. (3.9), (4.2)-(4.3): Lambda = S L / delta^2,
  Pe = 2 q delta / (D L), tau_j = t_j / (delta L / 2 q_j).
* Rotating tumbler, eqs. (3.10)-(3.11), (F.1)-(F.5): eps = delta0 / R, layer shear rate
  omega (1 - eps^2) / eps^2, dimensionless segregation coefficient (1 - eps^2) S / (R eps^2)
  (printed as "(1 - eps^2)/Re^2" in eq. 3.11, i.e. R eps^2) and diffusion coefficient
  D / (omega R^2); Froude number omega^2 R / g.
* Diffusion from the shear rate, eq. (5.5): D = C_D gamma_dot d_bar^2 (C_D = 0.1).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from femseg.errors import FemsegError, require_positive, require_range

__all__ = [
    "extreme_pair",
    "kappa",
    "peclet_chute",
    "segregation_length",
    "lambda_heap",
    "peclet_heap",
    "residence_time",
    "duty_time",
    "tumbler_epsilon",
    "tumbler_shear_rate",
    "tumbler_velocity_scale",
    "tumbler_segregation_coefficient",
    "tumbler_diffusion_coefficient",
    "froude_tumbler",
    "diffusion_from_shear",
    "G_MM_S2",
]

G_MM_S2 = 9810.0
"""Standard gravity in mm/s^2."""


def _segregation_matrix(S: Any) -> np.ndarray:
    try:
        s = np.asarray(S, dtype=float)
    except (TypeError, ValueError):
        raise FemsegError("S", f"expected a matrix, got {S!r}", "an n x n array (mm)") from None
    if s.ndim != 2 or s.shape[0] != s.shape[1] or s.shape[0] < 2:
        raise FemsegError("S", f"got shape {s.shape}", "an n x n array with n >= 2")
    if not np.all(np.isfinite(s)):
        raise FemsegError("S", "contains non-finite entries", "finite values (mm)")
    return s


def extreme_pair(S: Any) -> tuple[int, int]:
    """Indices (l, s) of the species that rises most and the one that sinks most.

    ``l`` has the most positive entries in its row of S (it rises relative to the most species:
    the largest size or the lightest density) and ``s`` the fewest (smallest / heaviest); ties
    are broken by the row sum. S_ls = S[l, s] is the reference of eq. (2.13).
    """
    s = _segregation_matrix(S)
    score = np.sign(s).sum(axis=1) + 1e-9 * s.sum(axis=1) / max(float(np.abs(s).max()), 1e-300)
    return int(np.argmax(score)), int(np.argmin(score))


def kappa(S: Any) -> np.ndarray:
    """Relative segregation strength kappa_ij = S_ij / S_ls, eq. (2.13).

    ``kappa[l, s] = 1`` and ``kappa[s, l] = -1`` for the extreme pair of :func:`extreme_pair`.

    Raises:
        FemsegError: S is not a finite n x n matrix (n >= 2) or no pair segregates (S_ls <= 0).
    """
    s = _segregation_matrix(S)
    l, sm = extreme_pair(s)
    s_ls = s[l, sm]
    if not s_ls > 0.0:
        raise FemsegError("S", "no segregating pair (S_ls = 0): all species are identical",
                          "at least two distinct species")
    return s / s_ls


def peclet_chute(q: float, S_ls: float, delta: float, D: float) -> float:
    """Chute Peclet number Pe = 2 q S_ls / (delta D), eq. (2.13).

    Args:
        q: 2-D feed rate (mm^2/s). S_ls: largest-smallest segregation length (mm).
        delta: flowing layer thickness (mm). D: diffusion coefficient (mm^2/s).
    """
    q = require_positive("q", q, units="mm^2/s")
    S_ls = require_positive("S_ls", S_ls, units="mm")
    delta = require_positive("delta", delta, units="mm")
    D = require_positive("D", D, units="mm^2/s")
    return 2.0 * q * S_ls / (delta * D)


def segregation_length(delta: float, S_ls: float) -> float:
    """Characteristic streamwise segregation length L = delta^2 / S_ls (mm), eq. (2.13)."""
    delta = require_positive("delta", delta, units="mm")
    S_ls = require_positive("S_ls", S_ls, units="mm")
    return delta**2 / S_ls


def lambda_heap(S: float, L: float, delta: float) -> float:
    """Heap segregation number Lambda = S L / delta^2, eq. (4.3) (advection / segregation time)."""
    S = require_positive("S", S, units="mm")
    L = require_positive("L", L, units="mm")
    delta = require_positive("delta", delta, units="mm")
    return S * L / delta**2


def peclet_heap(q: float, delta: float, D: float, L: float) -> float:
    """Heap Peclet number Pe = 2 q delta / (D L), eq. (4.3) (diffusion / advection time)."""
    q = require_positive("q", q, units="mm^2/s")
    delta = require_positive("delta", delta, units="mm")
    D = require_positive("D", D, units="mm^2/s")
    L = require_positive("L", L, units="mm")
    return 2.0 * q * delta / (D * L)


def residence_time(delta: float, L: float, q: float) -> float:
    """Residence time in the flowing layer, delta L / (2 q) (s), the time scale of eq. (4.2)."""
    delta = require_positive("delta", delta, units="mm")
    L = require_positive("L", L, units="mm")
    q = require_positive("q", q, units="mm^2/s")
    return delta * L / (2.0 * q)


def duty_time(t: float, q: float, delta: float, L: float) -> float:
    """Modulation duty number tau_j = t_j / (delta L / 2 q_j), ch. 4 (after eq. 4.3)."""
    t = require_positive("t", t, units="s")
    return t / residence_time(delta, L, q)


def tumbler_epsilon(delta0: float, R: float) -> float:
    """Dimensionless maximum layer thickness eps = delta0 / R, eq. (3.11); needs delta0 < R."""
    R = require_positive("R", R, units="mm")
    delta0 = require_range("delta0", delta0, 0.0, R, lo_open=True, hi_open=True, units="mm")
    return delta0 / R


def tumbler_velocity_scale(eps: float) -> float:
    """Coefficient (1 - eps^2) / eps^2 of the layer velocity u~, eq. (F.5)."""
    eps = require_range("eps", eps, 0.0, 1.0, lo_open=True, hi_open=True)
    return (1.0 - eps**2) / eps**2


def tumbler_shear_rate(omega: float, eps: float) -> float:
    """Constant shear rate in the tumbler layer, omega (R^2/delta0^2 - 1), eq. (F.1) (1/s)."""
    omega = require_positive("omega", omega, units="rad/s")
    return omega * tumbler_velocity_scale(eps)


def tumbler_segregation_coefficient(S: float, R: float, delta0: float) -> float:
    """Dimensionless segregation coefficient (1 - eps^2) S / (R eps^2), eq. (3.11).

    With lengths scaled by R and time by 1/omega, the segregation flux of species i becomes
    ``coefficient * sum_j kappa_ij gamma~ c_i c_j`` when the reference ``S = S_ls`` is passed,
    where gamma~ = gamma_dot / (omega (1 - eps^2)/eps^2) is 1 in the layer of eq. (F.1).

    Args:
        S: reference segregation length (mm), e.g. S_ls.
        R: tumbler radius (mm). delta0: maximum layer thickness (mm), 0 < delta0 < R.
    """
    S = require_positive("S", S, units="mm")
    eps = tumbler_epsilon(delta0, R)
    return S * tumbler_velocity_scale(eps) / R


def tumbler_diffusion_coefficient(D: float, omega: float, R: float) -> float:
    """Dimensionless diffusion coefficient D / (omega R^2), eq. (3.11)."""
    D = require_positive("D", D, units="mm^2/s")
    omega = require_positive("omega", omega, units="rad/s")
    R = require_positive("R", R, units="mm")
    return D / (omega * R**2)


def froude_tumbler(omega: float, R: float, *, g: float = G_MM_S2) -> float:
    """Froude number Fr = omega^2 R / g (R in mm, g in mm/s^2), ch. 3."""
    omega = require_positive("omega", omega, units="rad/s")
    R = require_positive("R", R, units="mm")
    g = require_positive("g", g, units="mm/s^2")
    return omega**2 * R / g


def diffusion_from_shear(gamma_dot: Any, d_bar: Any, *, C_D: float = 0.1) -> Any:
    """Shear-induced diffusion coefficient D = C_D gamma_dot d_bar^2 (mm^2/s), eq. (5.5).

    Args:
        gamma_dot: shear rate magnitude (1/s), scalar or array, >= 0.
        d_bar: mean particle diameter (mm), scalar or array, > 0.
        C_D: dimensionless constant (0.1 in ch. 5; not the density C_D of eq. 3.12).

    Returns:
        D with the broadcast shape of the inputs (a float for scalar inputs).
    """
    C_D = require_positive("C_D", C_D)
    try:
        g = np.asarray(gamma_dot, dtype=float)
        d = np.asarray(d_bar, dtype=float)
    except (TypeError, ValueError):
        raise FemsegError("gamma_dot", "expected numbers", "numbers or arrays") from None
    if not np.all(np.isfinite(g)) or np.any(g < 0.0):
        raise FemsegError("gamma_dot", "negative or non-finite shear rate", "[0, inf) 1/s")
    if not np.all(np.isfinite(d)) or np.any(d <= 0.0):
        raise FemsegError("d_bar", "non-positive or non-finite diameter", "(0, inf) mm")
    out = C_D * g * d**2
    return float(out) if out.ndim == 0 else out
