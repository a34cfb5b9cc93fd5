"""Prescribed flow kinematics of the seed's scenes, in each scene's dimensionless coordinates.

Every kinematics object is a frozen dataclass with ``velocity(x, z)`` and ``shear_rate(x, z)``
(vectorised NumPy) and ``ufl_velocity(X)`` and ``ufl_shear_rate(X)`` (UFL expressions of
``X = ufl.SpatialCoordinate(mesh)``). The hopper kinematics live in
:mod:`femseg.kinematics.hopper`, imported from there directly.
"""

from femseg.kinematics.chute import (
    CHUTE_PROFILES,
    ChuteProfile,
    Exponential,
    LinearProfile,
    RelaxedBagnold,
    make_chute_profile,
)
from femseg.kinematics.heap import HEAP_K_DEFAULT, BoundedHeapKinematics
from femseg.kinematics.tumbler import TUMBLER_EPS_DEFAULT, TumblerKinematics, froude_number

__all__ = [
    "CHUTE_PROFILES",
    "HEAP_K_DEFAULT",
    "TUMBLER_EPS_DEFAULT",
    "BoundedHeapKinematics",
    "ChuteProfile",
    "Exponential",
    "LinearProfile",
    "RelaxedBagnold",
    "TumblerKinematics",
    "froude_number",
    "make_chute_profile",
]
