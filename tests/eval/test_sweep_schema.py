"""Sweep files: the shipped ones load, points expand as declared, bad files get a one-line error."""

from pathlib import Path

import pytest

from eval.cli import main
from scenarios.schema import ScenarioFileError
from scenarios.sweep import load_sweep

SWEEPS = Path(__file__).resolve().parents[2] / "scenarios" / "sweeps"

HEADER = 'name = "t"\ntype = "StaticCutIn"\n'
SPEED = "[[axes]]\ntarget = 'params.cut_speed'\n"
GAP_AXIS = '[[axes]]\nname = "gap"\ntarget = "params.trigger_distance"\nvalues = [10, 20]\n'


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "sweep.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("name", "points", "axes"),
    [
        ("cut_in", 108, ["gap", "cut_speed", "weather"]),
        ("emergency_brake", 90, ["decel", "headway", "weather"]),
        ("overtake", 28, ["oncoming_gap", "obstacle", "weather"]),
    ],
)
def test_shipped_sweeps_load(name, points, axes):
    spec = load_sweep(SWEEPS / f"{name}.toml")
    assert [a.name for a in spec.axes] == axes
    assert points is None or len(spec.points) == points
    assert len({p.spec.route_id for p in spec.points}) == len(spec.points)
    assert spec.agent == "expert"


def test_grid_points_are_every_combination_with_offset_and_weather(tmp_path):
    spec = load_sweep(
        write(
            tmp_path,
            HEADER
            + "[[axes]]\nname = 'gap'\ntarget = 'params.trigger_distance'\noffset = 6.0\n"
            + "range = { start = 0.0, stop = 1.0, step = 0.5 }\n"
            + "[[axes]]\ntarget = 'weather'\nvalues = ['clear', { kind = 'fog', intensity = 0.6 }]\n",
        )
    )
    assert [p.spec.route_id for p in spec.points][:3] == [
        "t.gap-0.weather-clear",
        "t.gap-0.weather-fog60",
        "t.gap-0.5.weather-clear",
    ]
    assert len(spec.points) == 6
    last = spec.points[-1]
    assert last.values == (("gap", 1.0), ("weather", "fog60"))
    assert last.spec.params == {"trigger_distance": 7.0}
    assert last.spec.weather.kind == "fog" and last.spec.weather_id == "fog60"


def test_random_sampling_is_seeded_and_in_range(tmp_path):
    text = (
        HEADER
        + 'sampling = "random"\nsamples = 20\n'
        + "[[axes]]\nname = 'gap'\ntarget = 'params.trigger_distance'\n"
        + "distribution = { kind = 'uniform', low = 8, high = 30 }\n"
        + "[[axes]]\ntarget = 'type'\nvalues = ['StaticCutIn', 'HighwayCutIn']\n"
    )
    first = load_sweep(write(tmp_path, text))
    again = load_sweep(write(tmp_path, text))
    assert [p.spec for p in first.points] == [p.spec for p in again.points]
    gaps = [p.spec.params["trigger_distance"] for p in first.points]
    assert all(8 <= g <= 30 for g in gaps) and len(set(gaps)) == 20
    assert {p.spec.type for p in first.points} == {"StaticCutIn", "HighwayCutIn"}
    assert first.points[0].spec.route_id.startswith("t.s00000.gap-")


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        (HEADER + "colour = 'red'\n" + GAP_AXIS, "colour: unknown field"),
        (HEADER.replace("StaticCutIn", "Nope") + GAP_AXIS, "type: unknown scenario type 'Nope'; allowed:"),
        (HEADER, "axes: Field required"),
        (
            HEADER + "[[axes]]\ntarget = 'params.decel'\nvalues = [3]\n",
            "decel is not a parameter of StaticCutIn",
        ),
        (
            HEADER + "[[axes]]\ntarget = 'params.cut_speed'\nvalues = [1, 20]\n",
            "cut_speed = 1 is outside 2..12",
        ),
        (
            HEADER + "[[axes]]\ntarget = 'road.colour'\nvalues = [1]\n",
            "unknown target 'road.colour'; allowed:",
        ),
        (
            HEADER + "[[axes]]\ntarget = 'weather'\nvalues = ['snow']\n",
            "'snow' is not a weather; allowed: clear",
        ),
        (
            HEADER + SPEED + "values = [3]\nrange = { start = 2, stop = 4, step = 1 }\n",
            "give exactly one of values, range, distribution (got values, range)",
        ),
        (
            HEADER + SPEED + "distribution = { kind = 'uniform', low = 3, high = 4 }\n",
            'cut_speed: a distribution needs sampling = "random"',
        ),
        (HEADER + 'sampling = "random"\n' + GAP_AXIS, "samples: random sampling needs the number of samples"),
        (HEADER + GAP_AXIS + GAP_AXIS, "duplicate axis name gap"),
        (
            HEADER + "[[axes]]\ntarget = 'road.length'\nvalues = [50]\n",
            "road.length: Input should be greater than",
        ),
        (HEADER + "[[axes]]\nname = 'status'\ntarget = 'params.cut_speed'\nvalues = [3]\n", "is a column"),
        (HEADER + "base = { params = { decel = 3 } }\n" + GAP_AXIS, "base.params.decel: not a parameter of"),
        (
            HEADER + SPEED + "range = { start = nan, stop = 4, step = 1 }\n",
            "range.start: Input should be a finite",
        ),
        (
            HEADER + SPEED + "values = [3.0, 3.0000001]\n",
            "two points would share the route id 't.cut_speed-3'",
        ),
        (
            'name = "t"\ntype = "BlockedIntersection"\n'
            + "[[axes]]\ntarget = 'road.curve_radius'\nvalues = [60, 200]\n",
            "curve_radius: BlockedIntersection does not use road.curve_radius (its layout is fixed there), "
            "so its points would all be the same; it uses road.lanes, road.lane_width, road.speed_limit",
        ),
        (
            HEADER
            + "[[axes]]\ntarget = 'type'\nvalues = ['StaticCutIn', 'HighwayCutIn']\n"
            + "[[axes]]\ntarget = 'road.length'\nvalues = [150, 250]\n",
            "length: HighwayCutIn does not use road.length",
        ),
    ],
)
def test_a_malformed_sweep_file_gets_a_named_one_line_error(tmp_path, text, fragment):
    path = write(tmp_path, text)
    with pytest.raises(ScenarioFileError) as info:
        load_sweep(path)
    message = str(info.value)
    assert fragment in message, message
    assert message.startswith(f"{path}: ") and "\n" not in message


def test_the_cli_reports_a_bad_sweep_file_in_one_line_and_exits_2(tmp_path, capsys):
    path = write(tmp_path, HEADER + "[[axes]]\ntarget = 'params.cut_speed'\nvalues = [99]\n")
    assert main(["sweep", str(path), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert (
        err.startswith(f"sparc-sim: error: {path}: axes: cut_speed: cut_speed = 99 is outside")
        and "\n" not in err
    )
    assert not (tmp_path / "run").exists()
    assert main(["sweep", "no_such_sweep", "--out", str(tmp_path / "run")]) == 2
    assert "shipped sweeps: cut_in, emergency_brake, overtake" in capsys.readouterr().err
    nobody = write(tmp_path, HEADER + 'agent = "nobody"\n' + GAP_AXIS)
    assert main(["sweep", str(nobody), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert f"sweep {nobody}: field 'agent': nobody: unknown agent" in err and "\n" not in err
    assert main(["sweep", str(nobody), "--agent", "nobody2", "--out", str(tmp_path / "run")]) == 2
    assert "--agent nobody2: unknown agent" in capsys.readouterr().err  # the flag's value is the flag's fault
    assert not (tmp_path / "run").exists()


def test_ray_executor_without_ray_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "ray", None)
    assert main(["sweep", "cut_in", "--out", str(tmp_path), "--executor", "ray"]) == 2
    err = capsys.readouterr().err.strip()
    assert (
        err
        == "sparc-sim: error: --executor ray needs Ray, which is not installed: pip install 'sparc-sim[ray]'"
    )
