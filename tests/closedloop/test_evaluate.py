"""`r2se closedloop`: per-route CSV and summary.json."""


def test_cli_closedloop_writes_routes_and_summary(tmp_path):
    import json

    from r2se.cli import main
    from r2se.closedloop.routes import ABILITIES

    out = tmp_path / "cl"
    assert main(["closedloop", "--preset", "smoke", "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert set(s) == {"constant_velocity", "expert", "oracle"}
    for d in s.values():
        assert set(d) >= {"DS", "SR", "RC", "IS", "ability_success"} and set(d["ability_success"]) == set(ABILITIES)
        assert 0 <= d["DS"] <= d["RC"] <= 1
    assert s["expert"]["RC"] > s["constant_velocity"]["RC"]
    assert (out / "per_route.csv").read_text().count("\n") == 1 + 3 * len(ABILITIES)
    assert len((out / "journal.jsonl").read_text().splitlines()) == 3 * len(ABILITIES)
    prov = json.loads((out / "config.json").read_text())
    assert prov["preset"] == "smoke" and prov["routes_per_ability"] == 1 and set(prov["planner_keys"]) == set(s)
    assert prov["platform"]["cpu_capability"]
    csv_before = (out / "per_route.csv").read_text()
    assert main(["closedloop", "--preset", "smoke", "--out", str(out), "--no-progress"]) == 0  # from the journal
    assert (out / "per_route.csv").read_text() == csv_before
    assert main(["closedloop", "--preset", "smoke", "--out", str(out), "--no-progress", "--fresh",
                 "--planners", "constant_velocity"]) == 0
    assert len((out / "journal.jsonl").read_text().splitlines()) == len(ABILITIES)  # --fresh: a new journal
    assert main(["closedloop", "--planners", "nonsense", "--out", str(out)]) == 2
    assert main(["closedloop", "--planners", "expert", "--device", "tpu", "--out", str(out)]) == 2
    assert main(["closedloop", "--duration", "500", "--out", str(out)]) == 2
    assert main(["closedloop", "--run-planners", "generalist", "--out", str(out)]) == 2  # needs --run


def test_a_killed_closed_loop_evaluation_resumes_from_its_journal(tmp_path):
    from r2se.closedloop.evaluate import evaluate_closed_loop
    from r2se.eval.baselines import constant_velocity

    calls = []

    def cv(scene):
        calls.append(scene.token)
        return constant_velocity(scene)

    journal = tmp_path / "journal.jsonl"
    kw = dict(per_ability=1, seed=0, workers=1, progress=False, duration_s=2.0, journal=journal,
              planner_keys={"cv": "weights-a"})
    first = evaluate_closed_loop({"cv": cv}, **kw)
    n_first = len(calls)
    assert len(first) == 5 and n_first > 0 and len(journal.read_text().splitlines()) == 5
    again = evaluate_closed_loop({"cv": cv}, **kw)
    assert again == first and len(calls) == n_first  # nothing driven again
    lines = journal.read_text().splitlines()
    journal.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][: len(lines[-1]) // 2])  # killed mid-write
    resumed = evaluate_closed_loop({"cv": cv}, **kw)
    assert resumed == first and 0 < len(calls) - n_first < n_first  # only the torn route again
    evaluate_closed_loop({"cv": cv}, **{**kw, "planner_keys": {"cv": "weights-b"}})  # other weights: all again
    assert len(calls) - n_first > n_first


def test_pick_routes_by_name_and_by_failure():
    import pytest

    from r2se.closedloop.evaluate import pick_routes

    rows = [{"route": "merging_000", "planner": "a", "success": False},
            {"route": "overtaking_001", "planner": "a", "success": True},
            {"route": "give_way_001", "planner": "a", "success": False},
            {"route": "give_way_001", "planner": "b", "success": True}]
    got = pick_routes(["lane_keeping_001"], "a", rows, per_ability=2, seed=0, duration_s=20.0)
    assert [r.name for r in got] == ["lane_keeping_001", "merging_000", "give_way_001"]
    assert pick_routes(None, "b", rows, 2, 0, 20.0) == []
    with pytest.raises(ValueError, match="unknown route 'merging_009'"):
        pick_routes(["merging_009"], None, rows, 2, 0, 20.0)
    with pytest.raises(ValueError, match="no such planner"):
        pick_routes(None, "c", rows, 2, 0, 20.0)


def test_val_routes_are_other_episodes_of_the_same_abilities(tmp_path):
    """`--split val`: the same abilities and route names on val-split episodes, never a test or an online (training)
    route, recorded in config.json; its rows are not the test rows, and a journal keeps the two apart."""
    import json

    import pytest

    from r2se.cli import main
    from r2se.closedloop.online import training_routes
    from r2se.closedloop.routes import routes

    test, val, train = routes(3, 0, 20.0), routes(3, 0, 20.0, split="val"), training_routes(3, 0)
    assert [r.name for r in val] == [r.name for r in test] and [r.family for r in val] == [r.family for r in test]
    assert not {r.seed for r in val} & ({r.seed for r in test} | {r.seed for r in train})

    out = tmp_path / "cl"
    base = ["closedloop", "--preset", "smoke", "--planners", "constant_velocity", "--duration", "4",
            "--workers", "1", "--no-progress", "--out", str(out)]
    assert main(base) == 0
    test_csv = (out / "per_route.csv").read_text()
    assert main(base + ["--split", "val"]) == 0  # the same --out: the journal's test rows are not reused
    assert json.loads((out / "config.json").read_text())["split"] == "val"
    val_csv = (out / "per_route.csv").read_text()
    assert val_csv != test_csv and len((out / "journal.jsonl").read_text().splitlines()) == 10
    with pytest.raises(SystemExit) as exc:  # argparse: only test or val
        main(base + ["--split", "train"])
    assert exc.value.code == 2
