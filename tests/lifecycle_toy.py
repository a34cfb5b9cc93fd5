"""A toy scene for the lifecycle tests: :class:`~femseg.scenes.base.SceneRun` without a mesh.

``run`` writes one file per "step" and reports a concentration range and a sum-c drift taken from
its inputs, so a test chooses whether the checks pass. ``[fault]`` injects failures: an error
(``kind``) at a stage (``at``) on one rank or all (``rank = -1``). When one rank fails at a
step the others go on into the checks, collectives the failing rank never joins (the hang of
issue 14). ``at = "sleep"`` sleeps at the first step (for kill and Ctrl-C tests). Importing this
module registers the scene kind ``"toy"``.
"""

from __future__ import annotations

import time

from femseg.config import OUTPUTS, Field, Params, Section, register_scene, register_schema, validate
from femseg.errors import FemsegError
from femseg.scenes.base import SceneRun

SCHEMA = Section(
    "toy",
    Section(
        "model",
        Field("steps", int, default=3, lo=1, hi=1000),
        Field("c_min", float, default=0.0),
        Field("c_max", float, default=1.0),
        Field("drift", float, default=0.0, lo=0.0),
        Field("width", float, default=0.1, units="m", lo=0.0, lo_open=True,
              doc="a length the scene computes in metres"),
        Field("length", float, required=False, units="mm", doc="default: 2.5 mm (toy rule)"),
    ),
    Section(
        "fault",
        Field("at", str, default="none", choices=("none", "setup", "step", "sleep", "checks")),
        Field("kind", str, default="error", choices=("error", "femseg", "interrupt")),
        Field("rank", int, default=-1, lo=-1),
    ),
    OUTPUTS,
)
register_schema("toy", SCHEMA)
register_scene("toy", __name__)


def _fault(f: Params, stage: str, comm, out) -> None:
    if f.at != stage or f.rank not in (-1, comm.rank):
        return
    if f.kind == "interrupt":
        raise KeyboardInterrupt
    if f.kind == "femseg":
        raise FemsegError("model.steps", "the toy rejects this input", "another value")
    raise PermissionError(13, "Permission denied", str(out.path / "steps"))


def run(config, out, *, comm, quiet=False, resume=False) -> dict:
    """Run the toy scene (the scene contract of :mod:`femseg.run`)."""
    p = config if isinstance(config, Params) else validate(config, SCHEMA)
    with SceneRun("toy", p, out, comm=comm, quiet=quiet, resume=resume) as run:
        if run.finished:
            return run.data
        _fault(p.fault, "setup", comm, out)
        length = 2.5 if p.model.length is None else p.model.length
        if p.model.length is None:
            run.applied_default("model.length", length, how="toy rule: 2.5 mm")
        bar = run.progress(p.model.steps, label="toy")
        with bar:
            for k in range(p.model.steps):
                out.write_text(f"steps/{k}.txt", f"{k} {length}\n")
                bar.update(step=k)
                if k == 0:
                    _fault(p.fault, "step", comm, out)
                    if p.fault.at == "sleep":
                        time.sleep(120)
        if p.fault.at != "checks":
            run.check_bounds(p.model.c_min, p.model.c_max)
        run.check_sum(p.model.drift, tol=1e-6, hint="lower model.drift")
        run.complete(result={"steps": p.model.steps, "length_mm": length})
    return run.data
