"""Streamwise marching for steady layers without streamwise diffusion (eq. 2.14, 3.9).

When streamwise diffusion is dropped (delta/L << 1, eq. 2.13 -> 2.14) the steady equation

    d(u~ c_i)/dx~ + d(w~ c_i)/dz~ + d(w_p,i c_i)/dz~ = (1/Pe) d2c_i/dz~2

is parabolic with x~ as the time-like variable. Marching it on a 1-D mesh in z~ with backward
Euler in x~ reuses the species forms with the mass weight m = u~(x~, z~): the x~ step is the form's
``dt``, ``mass`` holds u~ at the new station and ``mass_old`` at the old one, so the discrete
streamwise flux int u~ c_i dz~ changes exactly by the fluxes through the layer boundaries
(deposition) — the 1-D marching path conserves every species to solver tolerance.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from femseg.errors import FemsegError
from femseg.species import SpeciesSystem


def march(
    system: SpeciesSystem,
    *,
    stations: np.ndarray,
    set_station: Callable[[float, float], None],
    on_station: Callable[[int, float, SpeciesSystem], None] | None = None,
) -> int:
    """March ``system`` through the streamwise ``stations`` x~_0 < x~_1 < ... .

    ``system.C_old`` must hold the inlet profiles at ``stations[0]``. Before each step,
    ``set_station(x_new, x_old)`` updates the mass weights / velocities for the step and
    ``system.dt`` is set to x_new - x_old. After each accepted step
    ``on_station(k, x_k, system)`` is called (k = 1, 2, ...), so a scene can record profiles and
    fluxes as it goes. The first Picard iterate of each step extrapolates the two previous
    stations linearly.

    Returns:
        The total number of Picard iterations.
    """
    stations = np.asarray(stations, dtype=float)
    if stations.ndim != 1 or stations.size < 2 or not np.all(np.diff(stations) > 0.0):
        raise FemsegError(
            "stations", f"got {stations.size} value(s), not strictly increasing or not finite",
            "a strictly increasing 1-D array of at least two finite x~ values",
        )
    system.C[:] = system.C_old
    system.C_older[:] = system.C_old
    total = 0
    for k in range(1, stations.size):
        x_old, x_new = stations[k - 1], stations[k]
        set_station(x_new, x_old)
        step = x_new - x_old
        # Linear extrapolation of the last two stations: a better first Picard iterate.
        slope = 0.0 if k == 1 else step / (x_old - stations[k - 2])
        guess = system.C_old + slope * (system.C_old - system.C_older)
        system.dt.value = step
        total += system.solve(guess=guess)
        system.advance()
        if on_station is not None:
            on_station(k, x_new, system)
    return total
