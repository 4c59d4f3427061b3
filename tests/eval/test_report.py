"""`sparc-sim report`: a self-contained page with the summary, the bars and a plot per route."""

import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

from eval.cli import main
from eval.infractions import RouteMeta, collision_message, record_skeleton
from eval.results import write_metric_info, write_record
from eval.scoring import route_scores


class Images(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.sources: list[str] = []
        self.tables = 0

    def handle_starttag(self, tag: str, attrs: list) -> None:
        if tag == "img":
            self.sources.append(dict(attrs)["src"])
        self.tables += tag == "table"


def fake_run(run_dir: Path, collide: bool) -> None:
    for index, (name, weather) in enumerate((("a", "clear"), ("b", "rain50"))):
        meta = RouteMeta(
            index, f"RouteScenario_{name}_rep0", "HardBreakRoute_1", "HardBreakRoute", "T", weather, name
        )
        record = record_skeleton(meta)
        if collide and index == 0:
            record["infractions"]["collisions_vehicle"] = [collision_message("vehicle.x", 7, 20.0, -1.0, 0.0)]
            record["num_infractions"] = 1
        record["scores"] = route_scores(100.0, record["infractions"], 0.0)
        record["status"] = "Completed"
        log = {
            str(t): {
                "acceleration": [0.0, 0.0, 0.0],
                "angular_velocity": [0.0, 0.0, 0.0],
                "forward_vector": [1.0, 0.0, 0.0],
                "right_vector": [0.0, 1.0, 0.0],
                "location": [t * 0.5, 1.0, 0.0],
                "rotation": [0.0, 0.0, 0.0],
            }
            for t in range(80)
        }
        write_metric_info(run_dir, name, log)
        write_record(run_dir, record)


def test_report_inlines_every_plot(tmp_path, capsys):
    fake_run(tmp_path / "expert", collide=False)
    fake_run(tmp_path / "camera-only", collide=True)
    out = tmp_path / "report.html"
    assert main(["report", str(tmp_path / "expert"), str(tmp_path / "camera-only"), "--out", str(out)]) == 0
    page = Images()
    page.feed(out.read_text())
    # abilities, DS per route, DS per weather, one bird's-eye plot per route
    # the summary and the paired table
    assert len(page.sources) == 5 and page.tables == 2
    assert all(src.startswith("data:image/png;base64,") and len(src) > 1000 for src in page.sources)
    text = out.read_text()
    assert "expert" in text and "camera-only" in text and "http" not in text
    # camera-only - expert by route: a 60 - 100 (a vehicle collision, x0.60), b 100 - 100; mean -20,
    # sample sd 20 sqrt(2), t(0.975, 1 dof) = 12.7062 -> half width 12.7062 * 20 = 254.12.
    row = ["camera-only", "2", "-20.00", "[-274.12, 234.12]", "0", "1"]
    assert "".join(f"<td>{cell}</td>" for cell in row) in text


@pytest.mark.skipif(shutil.which("chromium") is None, reason="needs Debian's chromium package")
def test_report_renders_in_headless_chromium(tmp_path):
    import numpy as np
    from PIL import Image

    fake_run(tmp_path / "expert", collide=True)
    out = tmp_path / "report.html"
    assert main(["report", str(tmp_path / "expert"), "--out", str(out)]) == 0
    shot = tmp_path / "shot.png"
    command = ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr", "--v=0"]
    command += ["--window-size=1200,1600", f"--screenshot={shot}", out.as_uri()]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and ":CONSOLE" not in done.stderr, done.stderr[-2000:]
    pixels = np.asarray(Image.open(shot).convert("L"))
    assert pixels.std() > 10 and (pixels < 128).mean() > 0.01  # text and plots, not a blank page


def test_report_of_an_empty_directory_is_a_usage_error(tmp_path, capsys):
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "r.html")]) == 2
    assert "no records" in capsys.readouterr().err


def test_infraction_markers_are_in_our_world_frame():
    from eval.report import infraction_points

    record = {"infractions": {"collisions_vehicle": [collision_message("vehicle.x", 7, 20.0, -1.5, 0.0)]}}
    assert infraction_points(record) == [("collisions_vehicle", 20.0, 1.5)]


def test_replay_writes_one_frame_per_step(tmp_path):
    import numpy as np
    from PIL import Image

    fake_run(tmp_path / "run", collide=True)
    out = tmp_path / "a.gif"
    assert main(["replay", str(tmp_path / "run"), "a", "--out", str(out)]) == 0
    with Image.open(out) as gif:
        assert gif.n_frames == 40  # 80 ticks at 2 ticks a frame
        assert len(np.unique(np.asarray(gif.convert("RGB")).reshape(-1, 3), axis=0)) > 2  # not blank
    assert main(["replay", str(tmp_path / "run"), "a", "--out", str(out), "--step", "5"]) == 0
    with Image.open(out) as gif:
        assert gif.n_frames == 16
    assert main(["replay", str(tmp_path / "run"), "nope", "--out", str(out)]) == 2


@pytest.mark.parametrize("text", ['{"index": 0, "route', '{"index": 0}', "[1, 2]"])
def test_a_corrupt_record_is_a_one_line_error_and_writes_nothing(tmp_path, capsys, text):
    fake_run(tmp_path / "run", collide=False)
    bad = tmp_path / "run" / "records" / "zz.json"
    bad.write_text(text)
    for command in (["report", str(tmp_path / "run")], ["replay", str(tmp_path / "run"), "a"]):
        out = tmp_path / ("r.html" if command[0] == "report" else "a.gif")
        if command[0] == "replay":
            (tmp_path / "run" / "records" / "RouteScenario_a_rep0.json").write_text(text)
        assert main([*command, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert "records/" in err and "route record" in err and "\n" not in err
        assert not out.exists()


def test_the_report_scores_traffic_signs_as_the_run_did(tmp_path):
    from eval.report import load_run
    from eval.scoring import ABILITIES

    run = tmp_path / "expert"
    args = ["drive", "--agent", "expert", "--suite", "dev10", "--routes", "2091", "--out", str(run)]
    assert main(args) == 0
    record = next((run / "records").glob("*.json"))
    assert '"junction_completion"' in record.read_text()
    abilities = dict(load_run(run).summary.abilities)
    # The expert passes this NonSignalizedJunctionLeftTurn route and its first junction: both halves count.
    assert "NonSignalizedJunctionLeftTurn" in ABILITIES["Traffic_Signs"]
    assert abilities["Traffic_Signs"] == 1.0
    summary = (run / "summary.md").read_text()
    assert "Traffic_Signs" in summary and "100.0" in summary
