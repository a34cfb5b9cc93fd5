"""Start-up cost of the chute march (issue 13: fig. 2.4 whole process within 2x of a SciPy script).

A fresh process that imports :mod:`femseg.scenes.chute` and marches a small fig. 2.4 case
(eq. 2.14 with the zero-flux walls of eq. 2.15) must not import the modules only figures, 2-D
solves or gmsh meshes need (they were about a third of that process's wall time: BENCHMARKS.md,
issue 13). Making a figure must then import matplotlib (the check sees an imported module).
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import json
import os
import subprocess
import sys

# modules made lazy for the march: figures, PETSc solvers of the 2-D paths, gmsh meshes, and
# scipy.interpolate (only the 2-D path's initial guess and the heap's output grids use it)
LAZY = ("matplotlib", "dolfinx.fem.petsc", "femseg.linear", "gmsh", "scipy.interpolate")

SCRIPT = f"""
import dolfinx_solver
import json, sys
from femseg.config import validate
from femseg.scenes import chute
from femseg.scenes.layer import march_layer

case = chute.make_case(validate({{}}, chute.SCHEMA))
sol = march_layer(case.kinematics, segregation=case.kappa, peclet=case.Pe, inlet=case.inlet,
                  n_cells=20, tol=1e-3, stations=(0.5, 1.0))
loaded = [m for m in {LAZY!r} if m in sys.modules]
from femseg.output import new_figure
new_figure()
print(json.dumps({{"loaded": loaded, "after_figure": "matplotlib" in sys.modules,
                   "c_max": float(sol.c.max()), "steps": sol.march.steps}}))
"""


def _env() -> dict[str, str]:
    """The environment without the MPI launcher's variables (the child is a singleton)."""
    return {k: v for k, v in os.environ.items() if not k.startswith(("PMI", "MPI", "HYDRA"))}


def test_chute_march_imports_no_figure_or_solver_modules():
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                          timeout=300, env=_env())
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["steps"] > 0 and report["c_max"] <= 1.0 + 1e-3  # the march really ran
    assert report["loaded"] == [], f"imported by a chute march: {report['loaded']}"
    assert report["after_figure"], "new_figure() must import matplotlib"
