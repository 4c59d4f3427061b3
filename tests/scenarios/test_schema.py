"""Scenario and suite files: valid ones load, bad ones get a one-line error naming file and field."""

from pathlib import Path

import pytest

from scenarios.library import SCENARIO_TYPES, build
from scenarios.schema import ScenarioFileError, ScenarioSpec, load_scenario, load_suite

SUITES = Path(__file__).resolve().parents[2] / "scenarios" / "suites"


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


def error_of(path: Path) -> str:
    with pytest.raises(ScenarioFileError) as info:
        load_suite(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    return message


def test_shipped_suites_load():
    dev10 = load_suite(SUITES / "dev10.toml")
    assert [r.route_id for r in dev10.routes] == [
        "3514",
        "3255",
        "26405",
        "25381",
        "25378",
        "25424",
        "2091",
        "27494",
        "17569",
        "28198",
    ]
    assert len(load_suite(SUITES / "smoke.toml").routes) == 2
    base = load_suite(SUITES / "base.toml")
    highway_types = [t for t, spec in SCENARIO_TYPES.items() if spec.backend == "highway"]
    assert len(base.routes) == 5 * len(highway_types)


def test_unknown_type_lists_the_allowed_ones(tmp_path):
    message = error_of(write(tmp_path, 'route_id = "a"\ntype = "Teleport"\n'))
    assert "type" in message and "StaticCutIn" in message


def test_out_of_range_parameter(tmp_path):
    message = error_of(
        write(tmp_path, 'route_id = "a"\ntype = "StaticCutIn"\nparams = { cut_speed = 99.0 }\n')
    )
    assert "params.cut_speed" in message and "2.0..12.0" in message


@pytest.mark.parametrize(
    ("scenario_type", "road", "refused"),
    [
        ("StaticCutIn", "lanes = 1", "road.lanes: 1 is outside 2..5 for StaticCutIn"),
        (
            "SequentialLaneChange",
            "length = 120.0",
            "road.length: 120 is outside 125..400 for SequentialLaneChange",
        ),
        ("BlockedIntersection", "lanes = 2", "road.lanes: 2 is outside 1..1 for BlockedIntersection"),
        ("HazardAtSideLaneTwoWays", "lanes = 3", "road.lanes: 3 is outside 1..1"),
        ("ConstructionObstacleTwoWays", "lanes = 2", "road.lanes: 2 is outside 1..1"),
    ],
)
def test_road_settings_a_type_cannot_lay_out_are_refused(tmp_path, scenario_type, road, refused):
    message = error_of(write(tmp_path, f'route_id = "a"\ntype = "{scenario_type}"\nroad = {{ {road} }}\n'))
    assert refused in message


@pytest.mark.parametrize(
    ("scenario_type", "road"),
    [
        ("StaticCutIn", {"lanes": 2}),
        ("StaticCutIn", {"lanes": 5, "length": 100.0}),
        ("SequentialLaneChange", {"length": 125.0}),
        ("SequentialLaneChange", {"length": 125.0, "lanes": 5, "curve_radius": 40.0}),
        ("BlockedIntersection", {"lanes": 1, "curve_radius": 40.0}),
        ("HazardAtSideLaneTwoWays", {"lanes": 1, "length": 100.0}),
    ],
)
def test_road_settings_at_the_edge_of_a_type_s_bounds_build(scenario_type, road):
    spec = ScenarioSpec.model_validate({"route_id": "a", "type": scenario_type, "road": road})
    assert build(spec).route.length > 0


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        (
            'name = "my suite"\ntypes = ["StaticCutIn"]\n[[variants]]\nsuffix = "v0"\n',
            ": name: 'my suite' starts every generated route id",
        ),
        (
            'name = "s"\ntypes = ["StaticCutIn", "Teleport"]\n[[variants]]\nsuffix = "v0"\n',
            ": types.1: unknown scenario type 'Teleport'",
        ),
        (
            'name = "s"\ntypes = "all"\n[[variants]]\nsuffix = "v0"\nroad = { lanes = 1 }\n',
            ": variants.0 (v0) with type StaticCutIn: road.lanes: 1 is outside 2..5",
        ),
    ],
)
def test_a_suite_s_generated_routes_are_blamed_on_the_suite_s_fields(tmp_path, text, fragment):
    assert fragment in error_of(write(tmp_path, text))


def test_parameter_of_another_type(tmp_path):
    message = error_of(write(tmp_path, 'route_id = "a"\ntype = "StaticCutIn"\nparams = { decel = 5.0 }\n'))
    assert "params.decel" in message and "cut_speed" in message


def test_unknown_field_and_bad_weather(tmp_path):
    assert "colour" in error_of(write(tmp_path, 'route_id = "a"\ntype = "StaticCutIn"\ncolour = 1\n'))
    message = error_of(write(tmp_path, 'route_id = "a"\ntype = "StaticCutIn"\nweather = { kind = "snow" }\n'))
    assert "weather.kind" in message and "'fog'" in message


def test_malformed_toml_and_missing_file(tmp_path):
    assert "not valid TOML" in error_of(write(tmp_path, "route_id = \n"))
    assert "no such file" in error_of(tmp_path / "absent.toml")


def test_a_directory_or_binary_file_is_a_one_line_error(tmp_path):
    assert "is a directory" in error_of(tmp_path)
    binary = tmp_path / "s.toml"
    binary.write_bytes(b'route_id = "\xff\xfe"\n')
    assert "not UTF-8" in error_of(binary)


def test_duplicate_route_ids(tmp_path):
    route = '[[routes]]\nroute_id = "a"\ntype = "{}"\n'
    text = route.format("StaticCutIn") + route.format("HardBreakRoute")
    assert "duplicate route_id a" in error_of(write(tmp_path, 'name = "s"\n' + text))


def test_single_scenario_file(tmp_path):
    spec = load_scenario(
        write(tmp_path, 'route_id = "a"\ntype = "HardBreakRoute"\nparams = { decel = 8.0 }\n')
    )
    assert (
        spec.param("decel") == 8.0
        and spec.param("trigger_time") == SCENARIO_TYPES["HardBreakRoute"].params["trigger_time"][2]
    )


def _fingerprint(scenario_type: str, road: dict) -> tuple:
    backend = SCENARIO_TYPES[scenario_type].backend
    spec = ScenarioSpec.model_validate(
        {"route_id": "a", "type": scenario_type, "backend": backend, "road": road}
    )
    scene = build(spec)
    return scene.route.waypoints.tobytes(), repr(scene.layout), repr(scene.traffic)


@pytest.mark.parametrize("scenario_type", sorted(SCENARIO_TYPES))
@pytest.mark.parametrize(("field", "value"), [("curve_radius", 60.0), ("length", 137.0)])
def test_a_type_s_unused_road_fields_are_exactly_those_that_change_nothing(scenario_type, field, value):
    """Declared unused: the scene is the same as with the type's default; otherwise route, layout or
    traffic change."""
    same = _fingerprint(scenario_type, {}) == _fingerprint(scenario_type, {field: value})
    assert same == (field in SCENARIO_TYPES[scenario_type].unused_road)
