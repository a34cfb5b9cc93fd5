"""Scene-file schema: unit conversion, defaults, and errors that name the key path."""

import copy
import json
import math
import pickle

import pytest

from femseg.config import (
    OUTPUTS,
    TABLE,
    Field,
    Section,
    defaulted_keys,
    key_path,
    load_scene,
    parse_quantity,
    parse_value,
    register_schema,
    registered_kinds,
    scene_kinds,
    to_jsonable,
    units_of,
    validate,
)
from femseg.errors import FemsegError

SCHEMA = Section(
    "demo",
    Section(
        "mixture",
        Field("sizes", list[float], units="mm", lo=0.0, lo_open=True, doc="particle diameters"),
        Field("names", list[str], default=["s", "l"], choices=("s", "m", "l")),
        Field("D", float, units="mm^2/s", default=5.1, lo=0.0, lo_open=True),
    ),
    Section(
        "kinematics",
        Field("q", float, units="m^2/s", default=3.4e-3),
        Field("theta", float, units="rad", default=0.4625),
        Field("omega", float, units="rad/s", default=1.0),
        Field("profile", str, default="linear", choices=("linear", "bagnold", "exponential")),
        Field("slip", bool, default=False),
        Field("delta", float, units="mm", required=False),
    ),
    Section(
        "numerics",
        Field("n_cells", int, default=200, lo=2, hi=100_000),
        Field("weights", list[float], required=False, length=3),
        Field("petsc", TABLE, default={}),
    ),
    Section("probe", Field("x", float, lo=0.0, hi=1.0), many=True),
    Section("restart", Field("file", str), optional=True),
    OUTPUTS,
)


def check(raw):
    return validate(raw, SCHEMA)


def error_of(raw) -> FemsegError:
    with pytest.raises(FemsegError) as info:
        check(raw)
    return info.value


def test_defaults_and_conversions():
    p = check(
        {
            "mixture": {"sizes": [1, "2 mm", "0.3 cm", "0.004 m"], "D": "5.1e-6 m^2/s"},
            "kinematics": {"q": "3400 mm2/s", "theta": 26.5, "omega": "30 rpm"},
        }
    )
    assert p.mixture.sizes == pytest.approx((1.0, 2.0, 3.0, 4.0), rel=1e-14)
    assert p["mixture"]["D"] == pytest.approx(5.1, rel=1e-14)
    assert p.kinematics.q == pytest.approx(3.4e-3, rel=1e-14)
    assert p.kinematics.theta == pytest.approx(math.radians(26.5), rel=1e-14)
    assert p.kinematics.omega == pytest.approx(math.pi, rel=1e-14)
    assert p.numerics.n_cells == 200 and p.kinematics.profile == "linear"
    assert p.kinematics.delta is None and p.numerics.weights is None
    assert p.mixture.names == ("s", "l")
    assert p.probe == () and p.restart is None
    assert p.outputs.every == 1
    assert key_path(p.numerics) == "numerics" and key_path(p) == ""
    assert key_path(p.numerics.petsc) == "numerics.petsc"


def test_a_key_named_path_is_not_shadowed():
    schema = Section("s", Section("numerics", Field("path", str, default="march",
                                                    choices=("march", "2d"))))
    p = validate({"numerics": {"path": "2d"}}, schema)
    assert p.numerics.path == "2d" and p.numerics["path"] == "2d"
    assert key_path(p.numerics) == "numerics"
    assert validate({}, schema).numerics.path == "march"
    with pytest.raises(TypeError, match="letters"):
        Field("_path", str)  # no key can hide an attribute of Params


def test_params_are_read_only_and_picklable():
    p = check({"mixture": {"sizes": [1.0]}})
    for copied in (pickle.loads(pickle.dumps(p)), copy.deepcopy(p)):
        assert copied == p and key_path(copied.numerics) == "numerics"
        assert defaulted_keys(copied) == defaulted_keys(p)
    with pytest.raises(AttributeError):
        p.numerics.n_cells = 3
    with pytest.raises(AttributeError, match="numerics has no key 'n_cell'"):
        _ = p.numerics.n_cell


def test_defaulted_keys_name_what_the_file_left_out():
    p = check({"mixture": {"sizes": [1.0], "D": 4.0}, "numerics": {"n_cells": 50}})
    keys = defaulted_keys(p)
    assert "mixture.names" in keys and "numerics.weights" not in keys  # no default: None
    assert "mixture.D" not in keys and "numerics.n_cells" not in keys
    assert "outputs.every" in keys and "kinematics.q" in keys


def test_bare_lengths_are_mm_whatever_unit_the_scene_uses():
    """SPEC section 8: a bare length is mm; a field may receive it in m (heap W = 690 -> 0.69)."""
    schema = Section("heap", Section("heap",
                                     Field("W", float, default=0.69, units="m", lo=0.0,
                                           lo_open=True),
                                     Field("angle", float, default=0.4, units="rad"),
                                     Field("q", float, default=3.4e-3, units="m^2/s")))
    p = validate({"heap": {"W": 690, "angle": 25, "q": 3400}}, schema).heap
    assert p.W == 0.69 and p.angle == pytest.approx(math.radians(25)) and p.q == 3.4e-3
    assert validate({"heap": {"W": "0.69 m"}}, schema).heap.W == 0.69
    assert validate({}, schema).heap.W == 0.69  # defaults are in the field's unit
    with pytest.raises(FemsegError) as info:
        validate({"heap": {"W": -1}}, schema)
    assert str(info.value) == "heap.W: got -1 (allowed: (0, inf) mm)"
    assert schema.entries[0].entries[0].describe() == "float in mm; (0, inf)"
    assert units_of(schema) == {"heap.W": "m", "heap.angle": "rad", "heap.q": "m^2/s"}
    assert parse_value("delta", "2.2 cm", "m") == pytest.approx(22.0)  # file unit: mm
    assert parse_value("delta", "22", "mm") == 22.0


@pytest.mark.parametrize(
    ("raw", "path", "text"),
    [
        ({"mixture": {"size": [1.0]}}, "mixture.size", "did you mean 'sizes'"),
        ({"mixture": {"sizes": [1.0]}, "numerix": {}}, "numerix", "did you mean 'numerics'"),
        ({"mixture": {}}, "mixture.sizes", "missing required key"),
        ({"mixture": {"sizes": []}}, "mixture.sizes", "empty"),
        ({"mixture": {"sizes": 1.0}}, "mixture.sizes", "expected a list"),
        ({"mixture": {"sizes": [1.0, 2.0, -3.0]}}, "mixture.sizes[2]", "(0, inf) mm"),
        ({"mixture": {"sizes": [1.0, math.nan]}}, "mixture.sizes[1]", "finite"),
        ({"mixture": {"sizes": [1.0, "22 kg"]}}, "mixture.sizes[1]", "m, cm, mm, um"),
        ({"mixture": {"sizes": ["2 mm^2/s"]}}, "mixture.sizes[0]", "is not a length"),
        ({"mixture": {"sizes": [True]}}, "mixture.sizes[0]", "expected a number"),
        ({"mixture": {"sizes": [1.0], "names": ["x"]}}, "mixture.names[0]", "one of s, m, l"),
        ({"mixture": {"sizes": [1.0], "D": math.inf}}, "mixture.D", "finite"),
        ({"mixture": {"sizes": [1.0]}, "numerics": {"n_cells": 1}}, "numerics.n_cells", "[2,"),
        (
            {"mixture": {"sizes": [1.0]}, "numerics": {"n_cells": 2.5}},
            "numerics.n_cells",
            "integer",
        ),
        (
            {"mixture": {"sizes": [1.0]}, "numerics": {"weights": [1.0]}},
            "numerics.weights",
            "exactly 3",
        ),
        (
            {"mixture": {"sizes": [1.0]}, "numerics": {"petsc": {"ksp rtol": 1}}},
            "numerics.petsc.ksp rtol",
            "letters",
        ),
        (
            {"mixture": {"sizes": [1.0]}, "numerics": {"petsc": {"rtol": math.nan}}},
            "numerics.petsc.rtol",
            "finite",
        ),
        ({"mixture": {"sizes": [1.0]}, "kinematics": {"slip": "yes"}}, "kinematics.slip", "bool"),
        (
            {"mixture": {"sizes": [1.0]}, "kinematics": {"profile": 3}},
            "kinematics.profile",
            "string",
        ),
        (
            {
                "mixture": {"sizes": [1.0]},
                "kinematics": {"theta": 0.5},
                "probe": [{"x": 0.5}, {"x": 2.0}],
            },
            "probe[1].x",
            "[0, 1]",
        ),
        ({"mixture": {"sizes": [1.0]}, "probe": {"x": 0.5}}, "probe", "array of tables"),
        ({"mixture": {"sizes": [1.0]}, "restart": {}}, "restart.file", "missing"),
        ({"mixture": "big"}, "mixture", "expected a table"),
    ],
)
def test_errors_name_the_key_path(raw, path, text):
    err = error_of(raw)
    assert err.field == path
    assert text in str(err)


@pytest.mark.parametrize(
    "text", ["__import__('os').getcwd()", "2*3 mm", "1e400 mm", "mm", "3 mm mm", "0x10 mm"]
)
def test_strings_are_never_evaluated(text):
    with pytest.raises(FemsegError) as info:
        parse_quantity("mixture.sizes[0]", text, "mm")
    assert info.value.field == "mixture.sizes[0]"


def test_dimensionless_field_refuses_units():
    err = error_of({"mixture": {"sizes": [1.0]}, "numerics": {"n_cells": "200 mm"}})
    assert err.field == "numerics.n_cells"


def test_table_and_many_sections():
    p = check(
        {
            "mixture": {"sizes": [1.0]},
            "numerics": {"petsc": {"ksp_type": "gmres", "ksp_rtol": 1e-8, "ksp_max_it": 50}},
            "probe": [{"x": 0.25}, {"x": 0.75}],
            "restart": {"file": "state.bp"},
        }
    )
    assert dict(p.numerics.petsc) == {"ksp_type": "gmres", "ksp_rtol": 1e-8, "ksp_max_it": 50}
    assert [probe.x for probe in p.probe] == [0.25, 0.75]
    assert p.restart.file == "state.bp"


def test_schema_bugs_fail_at_definition():
    with pytest.raises(FemsegError):
        Field("n", int, default=0, lo=1)
    with pytest.raises(TypeError):
        Field("n", dict)
    with pytest.raises(TypeError):
        Field("L", float, units="furlong")
    with pytest.raises(TypeError):
        Section("s", Field("a", int), Field("a", float))


def test_to_jsonable_round_trip():
    p = check({"mixture": {"sizes": [1.0, 2.0]}, "probe": [{"x": 0.5}]})
    data = json.loads(json.dumps(to_jsonable(p), allow_nan=False))
    assert data["mixture"]["sizes"] == [1.0, 2.0]
    assert data["probe"] == [{"x": 0.5}]
    assert data["kinematics"]["delta"] is None


def write_scene(directory, text, comm):
    path = directory / f"scene_{comm.rank}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_load_scene(mpi_tmp_path, comm):
    register_schema("test_config_demo", SCHEMA)
    register_schema("test_config_demo", SCHEMA)  # idempotent
    assert "test_config_demo" in registered_kinds()
    path = write_scene(
        mpi_tmp_path,
        'scene = "test_config_demo"\n'
        '[mixture]\nsizes = ["1 mm", "2 mm"]\n[numerics]\nn_cells = 40\n',
        comm,
    )
    kind, p = load_scene(path)
    assert kind == "test_config_demo"
    assert p.mixture.sizes == (1.0, 2.0) and p.numerics.n_cells == 40
    assert "scene" not in p


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('scene = "no_such_scene"\n', "test_config_demo"),
        ("[mixture]\nsizes = [1.0]\n", "missing"),
        ('scene = "test_config_demo"\n[mixture\n', "not valid TOML"),
        ('scene = "test_config_demo"\n[mixture]\nsizes = [nan]\n', "finite"),
    ],
)
def test_load_scene_errors(mpi_tmp_path, comm, text, message):
    register_schema("test_config_demo", SCHEMA)
    with pytest.raises(FemsegError) as info:
        load_scene(write_scene(mpi_tmp_path, text, comm))
    assert message in str(info.value)


def test_load_scene_missing_file(mpi_tmp_path):
    with pytest.raises(FemsegError, match="cannot read"):
        load_scene(mpi_tmp_path / "absent.toml")


def test_conflicting_registration():
    register_schema("test_config_other", SCHEMA)
    with pytest.raises(ValueError, match="already registered"):
        register_schema("test_config_other", Section("other"))


def test_scene_kinds_are_listed_in_errors(mpi_tmp_path, comm):
    assert {"chute", "heap", "tumbler"} <= set(scene_kinds())
    for text in ("[mixture]\nsizes = [1.0]\n", 'scene = "volcano"\n', "scene = 3\n"):
        with pytest.raises(FemsegError) as info:
            load_scene(write_scene(mpi_tmp_path, text, comm))
        assert info.value.field == "scene" and "chute, heap" in str(info.value)


@pytest.mark.skip_in_parallel(reason="spawns a subprocess")
def test_load_scene_outside_the_cli_without_dolfinx():
    """A fresh interpreter: the kinds are known without DOLFINx; load_scene imports the scene."""
    import subprocess
    import sys
    from pathlib import Path

    demo = Path(__file__).parents[1] / "demos" / "chute_fig24.toml"
    code = ("import sys; from femseg.config import load_scene, scene_kinds\n"
            "kinds = scene_kinds(); assert 'dolfinx' not in sys.modules\n"
            "kind, p = load_scene(sys.argv[1]); print(kind, p.flow.delta, ' '.join(kinds))")
    proc = subprocess.run([sys.executable, "-c", code, str(demo)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    kind, delta, *kinds = proc.stdout.split()
    assert kind == "chute" and float(delta) == 22.0 and "tumbler" in kinds
