"""`r2se closedloop`: per-route CSV and summary.json."""


def test_cli_closedloop_writes_routes_and_summary(tmp_path):
    import json

    from r2se.cli import main
    from r2se.closedloop.routes import ABILITIES

    out = tmp_path / "cl"
    assert main(["closedloop", "--preset", "smoke", "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert set(s) == {"constant_velocity", "expert"}
    for d in s.values():
        assert set(d) >= {"DS", "SR", "RC", "IS", "ability_success"} and set(d["ability_success"]) == set(ABILITIES)
        assert 0 <= d["DS"] <= d["RC"] <= 1
    assert s["expert"]["RC"] > s["constant_velocity"]["RC"]
    assert (out / "per_route.csv").read_text().count("\n") == 1 + 2 * len(ABILITIES)
    assert main(["closedloop", "--planners", "nonsense", "--out", str(out)]) == 2
    assert main(["closedloop", "--duration", "500", "--out", str(out)]) == 2
