"""Bench2Drive route files: the fields, Bench2Drive's ability groups, and errors that name the fix."""

from pathlib import Path

import numpy as np
import pytest

from r2se.closedloop.leaderboard.routes import RouteFileError, abilities_of, ability_counts, read_routes

FIXTURE = Path(__file__).resolve().parents[2] / "fixtures" / "carla" / "routes_small.xml"


def test_reads_every_field_of_a_route_file():
    routes = read_routes(FIXTURE)
    assert [r.id for r in routes] == ["101", "102", "103"] and [r.town for r in routes] == ["Town12", "Town13", "Town12"]
    r = routes[0]
    assert r.waypoints_xyz.shape == (4, 3) and r.waypoints_xyz[-1].tolist() == [-100.0, 194.0, 360.0]
    assert abs(r.length_m - 6.0) < 1e-9
    s = r.scenarios[0]
    assert (s.name, s.type) == ("ParkedObstacle_1", "ParkedObstacle")
    assert s.params == {"distance": "40", "direction": "right", "speed": "43"}
    assert s.trigger_xyz.tolist() == [-100.0, 199.0, 360.0] and s.trigger_yaw_deg == 269.9
    assert len(r.weathers) == 2 and r.weathers[1]["route_percentage"] == 100.0
    assert abs(routes[2].length_m - 70.0) < 1e-9 and routes[2].weathers == ()


def test_bench2drive_abilities():
    routes = read_routes(FIXTURE)
    assert routes[0].abilities == ("Overtaking",)
    assert routes[1].abilities == ("Emergency_Brake", "Traffic_Signs")  # a type that counts for two abilities
    assert routes[2].abilities == ("Emergency_Brake",)
    assert abilities_of("YieldToEmergencyVehicle") == ("Give_Way",)
    assert abilities_of("HighwayCutIn") == ("Merging",)
    assert abilities_of("NoSuchScenario") == ()
    assert ability_counts(routes) == {"Merging": 0, "Overtaking": 1, "Emergency_Brake": 2, "Give_Way": 0,
                                      "Traffic_Signs": 1}


@pytest.mark.parametrize("old, new, words", [
    ('town="Town13"', '', ["route '102'", "'town'", "Town12"]),
    ('x="13.0"', 'x="thirteen"', ["route '102'", "position[1]", "'x'", "not a number"]),
    ('id="103"', 'id="101"', ["duplicate route id"]),
    ('<trigger_point x="5.0" y="0.0" yaw="0.0" z="0.0" />', '', ["HardBreakRoute_1", "trigger_point"]),
    ('<position x="10.0" y="0.0" z="0.5" />', '', ["route '102'", "waypoints", "at least 2"]),
    ('<routes>', '<rutes>', ["not well-formed"]),
])
def test_bad_route_files_name_the_file_route_and_field(tmp_path, old, new, words):
    bad = tmp_path / "bad.xml"
    text = FIXTURE.read_text()
    assert old in text
    bad.write_text(text.replace(old, new, 1))
    with pytest.raises(RouteFileError) as e:
        read_routes(bad)
    msg = str(e.value)
    assert str(bad) in msg and all(w in msg for w in words), msg


def test_cli_lists_routes_with_abilities(capsys, tmp_path):
    import json

    from r2se.cli import main

    assert main(["carla", "routes", str(FIXTURE)]) == 0
    out = capsys.readouterr().out
    assert "ParkedObstacle" in out and "Emergency_Brake, Traffic_Signs" in out and "3 routes" in out
    assert main(["carla", "routes", str(FIXTURE), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[2] == {"id": "103", "town": "Town12", "length_m": 70.0, "scenarios": ["HardBreakRoute"],
                       "abilities": ["Emergency_Brake"]}
    assert main(["carla", "routes", str(tmp_path / "none.xml")]) == 2
    assert np.isfinite(rows[0]["length_m"])


def test_bench2drive_numbers_from_a_results_file(tmp_path):
    from r2se.closedloop.leaderboard.results import ResultsFileError, read_records, summarize_results

    routes = read_routes(FIXTURE)
    rows, s = summarize_results(routes, read_records(FIXTURE.parent / "results_small.json"))
    # 101: complete, only a min-speed infraction -> success; 102: a vehicle collision (x 0.6); 103: no record
    assert [r["success"] for r in rows] == [True, False, False] and rows[2]["status"].startswith("no record")
    assert s["DS"] == pytest.approx((1.0 + 0.6 + 0.0) / 3) and s["SR"] == pytest.approx(1 / 3)
    assert s["RC"] == pytest.approx(2 / 3) and s["IS"] == pytest.approx(1.6 / 3) and s["records"] == 2
    assert s["ability_success"] == {"Overtaking": 1.0, "Emergency_Brake": 0.0, "Traffic_Signs": 1.0}
    bad = tmp_path / "r.json"
    bad.write_text('{"records": []}')
    with pytest.raises(ResultsFileError, match="_checkpoint.records"):
        read_records(bad)
    bad.write_text('{"_checkpoint": {"records": [{"route_id": "x"}]}}')
    with pytest.raises(ResultsFileError, match=r"records\[0\]"):
        read_records(bad)


def test_cli_results_writes_the_closed_loop_summary(tmp_path, capsys):
    import json

    from r2se.cli import main

    out = tmp_path / "res"
    assert main(["carla", "results", str(FIXTURE.parent / "results_small.json"), "--routes", str(FIXTURE),
                 "--name", "r2se", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert list(s) == ["r2se"] and s["r2se"]["DS"] == pytest.approx(1.6 / 3)
    assert (out / "per_route.csv").read_text().count("\n") == 4
    assert "DS 53.3" in capsys.readouterr().out
