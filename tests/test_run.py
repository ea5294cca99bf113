"""r2se run end to end on the smoke preset: every artifact, the report keys, skip and --force."""

import json
from pathlib import Path

import pytest

from r2se.cli import main
from r2se.run import STAGES

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml"


@pytest.fixture(scope="module")
def smoke_run(smoke_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "smoke-s0"
    assert main(["run", "--config", str(CONFIG), "--set", f"data={smoke_data}", "--out", str(out),
                 "--no-progress"]) == 0
    return out


def test_run_writes_every_stage_and_the_report(smoke_run):
    for stage in STAGES:
        assert (smoke_run / stage / "done.json").exists(), stage
        assert json.loads((smoke_run / stage / "config.json").read_text())["preset"] == "smoke"
    s = json.loads((smoke_run / "report" / "summary.json").read_text())
    for k in ("ID0", "ID1", "ID2", "ID3", "ID4"):
        assert set(s[k]) == {"test", "hard"}
        assert set(s[k]["test"]) >= {"NC", "DAC", "TTC", "C", "EP", "PDMS"}
    assert set(s["baselines"]) >= {"constant_velocity", "ego_mlp", "expert"}
    assert 0 <= s["specialist_share"] <= 1 and abs(s["specialist_share"] + s["fallback_share"] - 1) < 1e-9
    assert 0 <= s["forget_rate"] <= 1 and set(s["stage_seconds"]) == set(STAGES) - {"report"}
    assert set(s["speed_probes"]) == set(STAGES) - {"report"}  # each stage's done.json carries its run's probe
    assert all(p["python_loop_s"] > 0 and p["matmul_s"] > 0 for p in s["speed_probes"].values())
    assert "Speed probe when each stage ran" in (smoke_run / "report" / "report.md").read_text()
    man = json.loads((smoke_run / "mine" / "manifest.json").read_text())
    assert man["counts"]["hard"] >= 1 and man["counts"]["rl"] >= man["counts"]["hard"]
    assert (smoke_run / "mine" / "hard_cases.csv").read_text().startswith("token,family,episode,frame,PDMS")
    for png in ("gpd_fit.png", "sigma_sweep.png"):
        assert (smoke_run / "report" / png).stat().st_size > 1000
    assert list((smoke_run / "report").glob("scene_*.png"))


def test_run_finetunes_a_second_specialist_and_picks_on_the_heldout_sample(smoke_run, smoke_data):
    """The finetune stage keeps the fine-tuned planner with its origin; calibrate chooses its margin on val and
    picks ID0 or FT_M on the held-out sample beside the benchmark; evaluate scores FT, FT_M and the pick."""
    import csv

    from r2se.experiments import finetune_origin
    from r2se.planner.checkpoint import read_checkpoint

    meta = read_checkpoint(smoke_run / "finetune" / "model.safetensors")[2]
    rl = json.loads((smoke_run / "mine" / "manifest.json").read_text())["rl_index"]
    assert meta["finetuned"]["from"] == finetune_origin(smoke_run / "pretrain" / "generalist" / "model.safetensors", rl)
    assert meta["finetuned"]["method"] == "ft_rl" and meta["finetuned"]["lr"] == 5e-5
    sp = json.loads((smoke_run / "calibrate" / "specialist.json").read_text())
    held = json.loads((smoke_data.with_name("smoke-heldout") / "manifest.json").read_text())
    assert sp["picked_on"] == "heldout" and sp["heldout"]["scenes"] == held["scenes"]["val"]
    assert sp["picked"] in ("ID0", "FT_M") and sp["closed"] == (sp["margin_min"] is None)
    h = sp["heldout"]  # the pick rule on the recorded held-out numbers
    assert (sp["picked"] == "FT_M") == (h["PDMS_FT_M"] > h["PDMS_ID0"] and h["forget_FT_M"] <= sp["forget_budget"])
    assert (smoke_run / "derived-heldout" / "features").is_dir()  # the given benchmark's sibling is never written to
    s = json.loads((smoke_run / "report" / "summary.json").read_text())
    assert s["pick"] == s[sp["picked"]] and s["specialist"]["picked"] == sp["picked"]
    rows = list(csv.DictReader(open(smoke_run / "evaluate" / "ft_gate.csv", newline="")))
    share = sum(r["use_ft"] == "1" for r in rows) / len(rows)
    assert (share == 0) if sp["closed"] else all((float(r["ft_margin"]) > sp["margin_min"]) == (r["use_ft"] == "1")
                                                 for r in rows)
    assert "so the run picked" in (smoke_run / "report" / "report.md").read_text()
    # closed loop and CARLA drive both: ft_margin and pick (r2se or ft_margin, as picked)
    from r2se.closedloop.planners import run_planners

    found = run_planners(smoke_run)
    assert found["pick"] is (found["ft_margin"] if sp["picked"] == "FT_M" else found["r2se"])
    assert found["ft_margin"].margin_min == (float("inf") if sp["closed"] else sp["margin_min"])


def test_rerun_skips_finished_stages(smoke_run, smoke_data):
    before = json.loads((smoke_run / "report" / "summary.json").read_text())
    stamps = {st: (smoke_run / st / "done.json").stat().st_mtime_ns for st in STAGES if st != "report"}
    assert main(["run", "--config", str(CONFIG), "--set", f"data={smoke_data}", "--out", str(smoke_run),
                 "--no-progress"]) == 0
    assert {st: (smoke_run / st / "done.json").stat().st_mtime_ns for st in stamps} == stamps
    after = json.loads((smoke_run / "report" / "summary.json").read_text())
    assert after["ID0"] == before["ID0"] and after["baselines"] == before["baselines"]


def test_force_calibrate_gives_same_numbers(smoke_run, smoke_data):
    before = json.loads((smoke_run / "report" / "summary.json").read_text())
    refine_stamp = (smoke_run / "refine" / "done.json").stat().st_mtime_ns
    assert main(["run", "--config", str(CONFIG), "--set", f"data={smoke_data}", "--out", str(smoke_run),
                 "--force", "calibrate", "--no-progress"]) == 0
    after = json.loads((smoke_run / "report" / "summary.json").read_text())
    assert (smoke_run / "refine" / "done.json").stat().st_mtime_ns == refine_stamp  # skipped
    assert after["ID0"] == before["ID0"] and after["tails"] == before["tails"]


def test_bad_config_is_named(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("refine:\n  group_size: 1\n")
    assert main(["run", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "group_size" in err
    assert main(["run", "--set", "nonsense=1", "--out", str(tmp_path / "x")]) == 2
    assert "unknown field 'nonsense'" in capsys.readouterr().err


def test_report_aggregates_seeds(smoke_run, tmp_path, capsys):
    import shutil

    other = tmp_path / "smoke-s1"
    shutil.copytree(smoke_run, other)
    s = json.loads((other / "report" / "summary.json").read_text())
    s["seed"] = 1
    s["ID0"]["test"]["PDMS"] += 0.1  # a second "seed" whose R2SE row differs
    (other / "report" / "summary.json").write_text(json.dumps(s))
    assert main(["report", str(smoke_run), str(other), "--out", str(tmp_path / "agg")]) == 0
    agg = json.loads((tmp_path / "agg" / "summary.json").read_text())
    first = json.loads((smoke_run / "report" / "summary.json").read_text())
    assert agg["seeds"] == [0, 1]
    assert abs(agg["ID0"]["test"]["PDMS"]["mean"] - (first["ID0"]["test"]["PDMS"] + 0.05)) < 1e-12
    assert abs(agg["ID0"]["test"]["PDMS"]["std"] - 0.05) < 1e-12
    assert agg["ID1"]["test"]["PDMS"]["std"] == 0.0
    assert "mean ± std" in (tmp_path / "agg" / "report.md").read_text()
    assert agg["platforms"][0] == agg["platforms"][1] and agg["platforms"][0]["cpu_capability"]
    assert "Warning" not in (tmp_path / "agg" / "report.md").read_text()
    assert agg["losses_ID4"] == [first["story"]["losses_ID4"]] * 2  # each seed's loss anatomy, as its report has it
    assert "Where ID4 is worse than the generalist, per seed" in (tmp_path / "agg" / "report.md").read_text()
    # the finetune stage's rows: each seed's pick, every row's forget rate, and the pick's paired differences
    assert agg["picked"] == [first["specialist"]["picked"]] * 2 and agg["picked_on"] == ["heldout"] * 2
    assert agg["forget_rates"]["pick"]["mean"] == first["shifts"]["pick"]["forget_rate"]
    assert {"FT_M - ID0", "pick - ID1", "pick - ID0"} <= set(agg["paired"])
    assert "Picked per seed (on heldout)" in (tmp_path / "agg" / "report.md").read_text()
    # a "seed" trained on another CPU's kernels: the aggregate says so
    s["platforms"]["pretrain"]["cpu_capability"] = "OTHER"
    (other / "report" / "summary.json").write_text(json.dumps(s))
    assert main(["report", str(smoke_run), str(other), "--out", str(tmp_path / "agg3")]) == 0
    md = (tmp_path / "agg3" / "report.md").read_text()
    assert "different compute platforms" in md and "OTHER" in md
    assert main(["report", str(tmp_path / "nope"), "--out", str(tmp_path / "agg2")]) == 2


def test_refine_online_buffers_closed_loop_failures(smoke_run):
    assert main(["refine", "--online", "--run", str(smoke_run), "--routes-per-ability", "1", "--no-progress"]) == 0
    s = json.loads((smoke_run / "refine_online" / "online_cases.json").read_text())
    assert s["routes"] == 5 and len(s["records"]) == 5
    failed = [r for r in s["records"] if r["failure_frame"] is not None]
    assert s["failed_routes"] == len(failed) and s["online_scenes"] == sum(r["scenes"] for r in s["records"])
    assert s["online_scenes"] > 0  # the smoke generalist fails often: its cases went into a refinement
    n_rl = len(json.loads((smoke_run / "mine" / "manifest.json").read_text())["rl_index"])
    assert s["online_repeats"] == 1 and s["rl_scenes"] == n_rl + s["online_scenes"]  # each online case once
    assert main(["refine", "--online", "--run", str(smoke_run), "--online-share", "1.5", "--no-progress"]) == 2
    assert main(["refine", "--online", "--run", str(smoke_run), "--recovery", "-1", "--no-progress"]) == 2
    assert s["recovery"] == 0 and all(r["recoveries"] == 0 and len(r["failure_frames"]) == (r["failure_frame"] is not None)
                                      for r in s["records"])  # by default each route's first failure only
    assert (smoke_run / "refine_online" / "ID4" / "adapters.safetensors").exists()
    assert s["tail"]["n_hard"] > s["online_scenes"] and (smoke_run / "refine_online" / f"tail_{s['tail']['kind']}.json").exists()
    # closed loop picks the online-refined specialist up next to the offline one
    out = smoke_run / "closedloop"
    assert main(["closedloop", "--run", str(smoke_run), "--planners", "--preset", "smoke", "--out", str(out),
                 "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary) == ["ego_mlp", "generalist", "r2se", "ft_margin", "r2se_online"]  # pick only when named
    # the ungated specialists (ID4) share the gated planners' ensembles and drive only when named
    from r2se.adapters.ensemble import Specialist
    from r2se.closedloop.planners import run_planners

    found = run_planners(smoke_run)
    assert isinstance(found["specialist"], Specialist) and found["specialist"].ensemble is found["r2se"].ensemble
    assert found["specialist_online"].ensemble is found["r2se_online"].ensemble
    assert main(["closedloop", "--run", str(smoke_run), "--planners", "--run-planners", "specialist_online", "--preset",
                 "smoke", "--out", str(smoke_run / "closedloop-spec"), "--no-progress"]) == 0
    assert list(json.loads((smoke_run / "closedloop-spec" / "summary.json").read_text())) == ["specialist_online"]
    # the target objective on the online cases: another ensemble from the same cases
    before = (smoke_run / "refine_online" / "ID4" / "adapters.safetensors").read_bytes()
    assert main(["refine", "--online", "--run", str(smoke_run), "--routes-per-ability", "1", "--online-objective",
                 "target", "--no-progress"]) == 0
    t = json.loads((smoke_run / "refine_online" / "online_cases.json").read_text())
    assert t["objective"] == "target" and t["online_scenes"] == s["online_scenes"]
    assert (smoke_run / "refine_online" / "ID4" / "adapters.safetensors").read_bytes() != before


def test_carla_check_drives_a_run_planner_through_the_adapter(smoke_run, tmp_path, capsys):
    conf = tmp_path / "agent.yaml"
    conf.write_text(f"run: {smoke_run}\nplanner: r2se\n")
    assert main(["carla", "check", str(conf)]) == 0
    out = capsys.readouterr().out
    assert "8 replans" in out and "carla" in out  # 4 s at 2 Hz
    conf.write_text(f"run: {smoke_run}\nplanner: r2se_nope\n")
    assert main(["carla", "check", str(conf)]) == 2
    assert main(["carla", "agent"]) == 0 and capsys.readouterr().out.strip().endswith("agent.py")


def _copy(smoke_run, tmp_path, name="copy"):
    import shutil

    dst = tmp_path / name
    shutil.copytree(smoke_run, dst, ignore=shutil.ignore_patterns("run.lock", "closedloop", "closedloop-spec", "refine_online"))
    return dst


def _rerun(out, smoke_data, *extra):
    return main(["run", "--config", str(CONFIG), "--set", f"data={smoke_data}", "--out", str(out), "--no-progress",
                 *extra])


def _stamps(out):
    return {st: (out / st / "done.json").stat().st_mtime_ns for st in STAGES}


def test_a_changed_input_redoes_what_depends_on_it(smoke_run, smoke_data, tmp_path, caplog):
    """Keys hold the content hashes of earlier stages' outputs: a new calibrate output redoes evaluate and
    report, not the stages before it; a truncated artifact is noticed and its stage redone."""
    out = _copy(smoke_run, tmp_path)
    before = _stamps(out)
    marker = json.loads((out / "calibrate" / "done.json").read_text())
    marker["outputs_digest"] = "0" * 16  # as if calibrate had produced something else
    (out / "calibrate" / "done.json").write_text(json.dumps(marker))
    caplog.set_level("INFO", logger="r2se.run")
    assert _rerun(out, smoke_data) == 0
    after = _stamps(out)
    assert [s for s in STAGES if after[s] != before[s]] == ["calibrate", "evaluate", "report"] or \
        [s for s in STAGES if after[s] != before[s]] == ["evaluate", "report"]
    assert "stage evaluate: running (its config or an earlier stage's output changed)" in caplog.text
    # a truncated artifact: its stage is redone, with the reason in the log
    csv = out / "evaluate" / "per_scene.csv"
    csv.write_bytes(csv.read_bytes()[:100])
    caplog.clear()
    assert _rerun(out, smoke_data) == 0
    assert "stage evaluate: running (per_scene.csv: size 100 B" in caplog.text
    assert csv.stat().st_size > 100
    # a truncated final checkpoint: pretrain is redone (it resumes from its last epoch's checkpoint)
    model = out / "pretrain" / "generalist" / "model.safetensors"
    model.write_bytes(model.read_bytes()[:1000])
    caplog.clear()
    assert _rerun(out, smoke_data) == 0
    assert "stage pretrain: running (generalist/model.safetensors: size 1000 B" in caplog.text
    assert json.loads((out / "report" / "summary.json").read_text())["ID0"] == \
        json.loads((smoke_run / "report" / "summary.json").read_text())["ID0"]


def test_where_the_pick_is_made_redoes_calibrate_not_the_finetuning(smoke_run, smoke_data, tmp_path):
    """finetune.pick_on and finetune.heldout are the calibrate stage's inputs: changing them keeps the fine-tuned
    model and redoes the pick."""
    out = _copy(smoke_run, tmp_path)
    before = _stamps(out)
    assert _rerun(out, smoke_data, "--set", "finetune.pick_on=val") == 0
    after = _stamps(out)
    assert [s for s in STAGES if after[s] != before[s]] == ["calibrate", "evaluate", "report"]
    sp = json.loads((out / "calibrate" / "specialist.json").read_text())
    assert sp["picked_on"] == "val" and "heldout" not in sp


def test_the_gate_opens_onto_the_ensemble_it_is_given(smoke_run, smoke_data, tmp_path):
    """gate.ensemble=ID3 redoes calibrate, evaluate and report (not the training): ID0 is then ID3 where the gate
    opens and ID1 elsewhere, the report and the pictures' plans name ID3; ID4, the default, keeps the old keys."""
    import csv

    import numpy as np

    from r2se.config import GateConfig
    from r2se.run import _gate_keyed

    from r2se.config import GATED_ENSEMBLES
    from r2se.run import VARIANTS

    assert set(GATED_ENSEMBLES) == set(VARIANTS)  # every refined variant can be gated, and nothing else
    assert "ensemble" not in _gate_keyed(GateConfig()) and _gate_keyed(GateConfig(ensemble="ID3"))["ensemble"] == "ID3"
    out = _copy(smoke_run, tmp_path)
    before = _stamps(out)
    assert _rerun(out, smoke_data, "--set", "gate.ensemble=ID3") == 0
    after = _stamps(out)
    assert [s for s in STAGES if after[s] != before[s]] == ["calibrate", "evaluate", "report"]
    per = {}
    with open(out / "evaluate" / "per_scene.csv", newline="") as f:
        for r in csv.DictReader(f):
            per[(r["planner"], r["token"])] = float(r["PDMS"])
    with open(out / "evaluate" / "gate.csv", newline="") as f:
        use = {r["token"]: r["use_specialist"] == "1" for r in csv.DictReader(f)}
    for t, u in use.items():
        assert per[("ID0", t)] == per[("ID3" if u else "ID1", t)]
    s = json.loads((out / "report" / "summary.json").read_text())
    assert s["gate"]["ensemble"] == "ID3" and "fixed_ID3" in s["story"]["test_failures"]
    assert "ID0 ID3 + expansion" in (out / "report" / "report.md").read_text()
    with np.load(out / "evaluate" / "plans.npz") as z:
        assert set(z.files) == {"tokens", "ID1", "ID3"}
    assert json.loads((smoke_run / "report" / "summary.json").read_text())["gate"]["ensemble"] == "ID4"


def test_stale_report_files_are_removed(smoke_run, smoke_data, tmp_path):
    out = _copy(smoke_run, tmp_path)
    (out / "report" / "scene_old_config.png").write_bytes(b"old")
    assert _rerun(out, smoke_data, "--force", "report") == 0
    assert not (out / "report" / "scene_old_config.png").exists()


def test_a_second_run_on_the_same_out_is_refused(smoke_run, smoke_data, tmp_path, capsys):
    from r2se.run import Run, load_run_config

    out = _copy(smoke_run, tmp_path)
    holder = Run(load_run_config(str(CONFIG), [f"data={smoke_data}"], None, None), out)
    holder.lock()
    try:
        assert _rerun(out, smoke_data) == 2
        err = capsys.readouterr().err
        assert "another r2se run is using this folder" in err and f"pid {__import__('os').getpid()}" in err
    finally:
        holder.unlock()
    assert _rerun(out, smoke_data) == 0  # released


def test_a_given_benchmark_is_used_as_it_is(smoke_run, smoke_data):
    """data=DIR with a benchmark in it: never rebuilt or written; its caches live in the run folder."""
    marker = json.loads((smoke_run / "data" / "done.json").read_text())
    assert marker["foreign_data"] is True and marker["benchmark"]["preset"] == "smoke"
    assert (smoke_run / "derived" / "features").is_dir()
    man = json.loads((smoke_data / "manifest.json").read_text())
    assert set(marker["outputs"]) == {"manifest.json", *(sh["path"] for sh in man["shards"])}


def test_the_data_seed_of_an_existing_default_benchmark_is_checked(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data" / "smoke").mkdir(parents=True)
    (tmp_path / "data" / "smoke" / "manifest.json").write_text(json.dumps(
        {"format": "r2se.benchmark/1", "preset": "smoke", "seed": 11, "scenes": {}, "shards": []}))
    assert main(["run", "--preset", "smoke", "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "built with seed 11" in err and "data_seed=11" in err
    assert json.loads((tmp_path / "data" / "smoke" / "manifest.json").read_text())["seed"] == 11  # untouched


def test_preset_uses_its_config_file():
    from r2se.run import load_run_config

    smoke = load_run_config(None, [], "smoke", None)
    assert smoke.pretrain.vocab_size == 64 and smoke.mine.eps_percent == 10 and smoke.refine.adapters.k == 3
    assert load_run_config(None, ["refine.epochs=5"], "smoke", None).refine.epochs == 5  # --set still wins
    assert load_run_config(None, [], "default", None).pretrain.vocab_size == 256


@pytest.mark.parametrize("override,needle", [
    ("seed=abc", "field 'seed' = 'abc': expected an integer"),
    ("pretrain.epochs=2.5", "field 'pretrain.epochs' = 2.5: expected an integer"),
    ("pretrain.lr=.inf", "field 'pretrain.lr' = inf: expected a finite number"),
    ("pretrain=3", "field 'pretrain' = 3: expected a mapping"),
    ("workers=-1", "workers = -1"),
    ("sigma_sweep=[2.0]", "sigma_sweep = [2.0]"),
    ("ablations=1", "field 'ablations' = 1: expected true or false"),
    ("refine.imitation_on_hard=0", "expected true or false"),
    ("refine.nope=1", "unknown field 'refine.nope'"),
    ("finetune.lr=0", "finetune.lr = 0"),
    ("finetune.pick_on=test", "finetune.pick_on = 'test'"),
    ("gate.ensemble=ID5", "gate.ensemble = 'ID5': one of ID4, ID3, ID2"),
])
def test_bad_values_are_named_before_any_work(override, needle, tmp_path, capsys):
    assert main(["run", "--set", override, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and "overrides + overrides" not in err
    assert not (tmp_path / "x").exists()  # nothing ran


def test_config_folder_is_a_clean_error(tmp_path, capsys):
    assert main(["run", "--config", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert "is a folder" in capsys.readouterr().err


def test_a_users_planner_class_runs_every_stage(smoke_run, smoke_data, tmp_path):
    """planner: module:Class (here a file path) is pretrained, mined, refined by the generic LoRA path,
    calibrated, evaluated and reported; the data stage and its caches are reused from the smoke run."""
    import shutil

    from r2se.planner.checkpoint import read_checkpoint

    out = tmp_path / "pooled"
    for part in ("data", "derived"):
        shutil.copytree(smoke_run / part, out / part)
    spec = f"{Path(__file__).resolve().parents[1] / 'examples' / 'my_planner.py'}:PooledBevPlanner"
    assert main(["run", "--config", str(CONFIG), "--set", f"data={smoke_data}", "--set", f"planner={spec}",
                 "--set", "ablations=false", "--out", str(out), "--no-progress"]) == 0
    meta = read_checkpoint(out / "pretrain" / "planner" / "model.safetensors")[2]
    assert meta["kind"] == spec
    ad = read_checkpoint(out / "refine" / "ID4" / "adapters.safetensors")[2]
    assert ad["adapter_format"] == "r2se.generic_adapters/1" and ad["targets"] == ["head.0", "head.2"]
    s = json.loads((out / "report" / "summary.json").read_text())
    assert s["planner"] == spec and set(s) >= {"ID0", "ID1", "ID4"}
    assert f"Refined planner: `{spec}`" in (out / "report" / "report.md").read_text()
    assert json.loads((out / "data" / "done.json").read_text())["seconds"] == \
        json.loads((smoke_run / "data" / "done.json").read_text())["seconds"]  # skipped, not rebuilt


@pytest.mark.parametrize("spec, needle", [
    ("nosuchmodule_xyz:Planner", "cannot import nosuchmodule_xyz"),
    (f"{Path(__file__).resolve().parents[1] / 'examples' / 'my_planner.py'}:Nope", "has no 'Nope'"),
    (f"{Path(__file__).resolve().parents[1] / 'examples' / 'my_planner.py'}:torch", "is not a subclass of r2se.planner"),
    ("just_a_name", "module:Class"),
])
def test_a_bad_planner_spec_is_named(spec, needle, tmp_path, capsys):
    rc = main(["run", "--config", str(CONFIG), "--set", f"planner={spec}", "--out", str(tmp_path / "x"),
               "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err, err


def test_experiments_rows_and_resume(smoke_run, tmp_path):
    """r2se experiments on a finished run: R2SE, the four refinement baselines and one ablation row, each kept
    as it finishes (a rerun skips it), and experiments.md with the tables, the claims and the plot."""
    import shutil

    import numpy as np
    import torch

    from r2se.experiments import Experiments

    run = tmp_path / "run"
    shutil.copytree(smoke_run, run)
    ex = Experiments(run, progress=False)
    res = ex.run_all(baselines=True, ablations=False)
    rows = {r["name"]: r for v in res.values() if isinstance(v, list) for r in v}
    assert {"generalist (ID1)", "R2SE ID4", "R2SE ID0", "full FT, imitation", "full FT, RL objective",
            "EWC"} <= set(rows) and any(n.startswith("dynamic network") for n in rows)
    from r2se.experiments import EWC_LAMBDA_GRID, FT_LR_GRID

    for name in ("full FT, imitation", "full FT, RL objective"):  # lr chosen on val: the best of the grid
        g = rows[name]["val_grid"]
        assert list(g) == [f"lr {lr:g}" for lr in FT_LR_GRID] and rows[name]["chosen_on"] == "val"
        assert g[f"lr {rows[name]['lr']:g}"] == max(g.values())
    g = rows["EWC"]["val_grid"]
    assert list(g) == [f"lambda {v:g}" for v in EWC_LAMBDA_GRID] and g[f"lambda {rows['EWC']['ewc_lambda']:g}"] == max(g.values())
    assert rows["EWC"]["lr"] == rows["full FT, RL objective"]["lr"]
    assert rows["generalist (ID1)"]["forget_rate"] == 0.0 and rows["generalist (ID1)"]["trainable_params"] == 0
    for r in rows.values():
        assert 0.0 <= r["PDMS"] <= 1.0 and 0.0 <= r["forget_rate"] <= 1.0
    assert rows["full FT, imitation"]["trainable_params"] > rows["R2SE ID4"]["trainable_params"] > 0
    tta = [n for n in rows if "TTT" in n or "rejection sampling" in n]
    assert len(tta) == 2 and all(rows[n]["ms_per_scene"] > 0 for n in tta)
    steps = sorted(r["step"] for n, r in rows.items() if n.startswith("incremental") and n.endswith("ID4"))
    assert steps == [1, 2, 3, 4, 5]
    assert rows["incremental step 5 ID4"]["members"] == 5 * rows["incremental step 1 ID4"]["members"]
    k_row = ex.ablation_rows("k", 1)
    assert k_row[0]["name"] == "k = 1 ID4" and k_row[0]["value"] == 1.0
    stamp = (run / "experiments" / "baseline_ewc" / "result.json").stat().st_mtime_ns
    ex.run_all(baselines=True, ablations=False)
    assert (run / "experiments" / "baseline_ewc" / "result.json").stat().st_mtime_ns == stamp  # skipped
    md = (run / "experiments" / "experiments.md").read_text()
    assert "## Refinement methods" in md and "## The paper's claims, here" in md and "R2SE improves the generalist" in md
    assert "- R2SE, else full FT, RL objective (D, M) beats R2SE ID0" in md
    # each fine-tuning baseline also behind a gate on the generalist's own doubt, its doubt_min chosen on val
    for name in ("full FT, imitation", "full FT, RL objective", "EWC"):
        gated = rows[f"{name} + gate (D)"]
        assert gated["gate"] in ("closed", "always on") or gated["gate"] == f"D > {gated['doubt_min']:g}"
        assert (gated["specialist_share"] == 0.0) == (gated["gate"] == "closed")
    agreed = rows["full FT, RL objective, agreeing with ID4, + gate (D)"]  # only where it agrees with R2SE's ID4
    assert agreed["gate"] == "closed" or agreed["gate"] == f"agrees with ID4 and D > {agreed['doubt_min']:g}"
    chain = rows["R2SE, else full FT, RL objective (D, M)"]  # R2SE's gate first, the fine-tuned plan where it keeps gen
    assert rows["full FT, RL objective"]["gated_rows"] == ["full FT, RL objective + gate (D)", agreed["name"],
                                                           chain["name"]]
    assert chain["specialist_share"] == rows["R2SE ID0"]["specialist_share"]
    assert chain["ft_share"] <= 1 - chain["specialist_share"] + 1e-12
    assert (chain["gate"] == "R2SE alone") == (chain["ft_share"] == 0.0 and chain["lr"] is None)
    if chain["gate"] == "R2SE alone":
        assert chain["PDMS"] == rows["R2SE ID0"]["PDMS"]
    else:
        assert chain["gate"] == (f"R2SE, else FT lr {chain['lr']:g} where D > {chain['doubt_min']:g} and "
                                 f"M > {chain['margin_min']:g}") and chain["lr"] in FT_LR_GRID
    played = ex.choices["R2SE ID0"] != ex.base_choice  # where ID0 plays a plan other than the generalist's, so does the chain
    assert np.array_equal(ex.choices[chain["name"]][played], ex.choices["R2SE ID0"][played])
    # each grid point keeps its margin M over the generalist's plan and its doubt D of it (the margin gate's signals)
    gen_val = ex.id4_outputs("val")["generalist_choice"]
    for lr in FT_LR_GRID:
        with np.load(run / "experiments" / "baseline_ft_rl" / f"lr{lr:g}_lambda0.npz") as z:
            same = z["val"] == gen_val
            assert len(z["val_margin"]) == len(z["val_doubt"]) == len(gen_val) == len(z["val"])
            assert len(z["test_margin"]) == len(z["test"]) and np.all(z["test_margin"] >= -1e-6)
            assert np.all(z["val_margin"][same] == 0) and np.all(z["val_margin"][~same] >= 0)  # its argmax over gen's
            assert np.all((z["val_doubt"] >= 0) & (z["val_doubt"] <= 1))
            val_plans = z["val"]
        # its weights are kept: the planner read back plays the grid point's val plans
        assert (run / "experiments" / "baseline_ft_rl" / f"lr{lr:g}_lambda0.safetensors").exists()
        assert np.array_equal(ex._plans(ex.finetuned_planner("ft_rl", lr), ex.val)["choice"], val_plans)
    # the finetune stage's model is this grid point's (same seed, same objective): the same val plans
    assert np.array_equal(ex._plans(ex.r.finetuned(), ex.val)["choice"], ex._plans(ex.finetuned_planner("ft_rl", 5e-5),
                                                                                    ex.val)["choice"])
    # on a run without the finetune stage, a kept choice of FT behind its margin makes closed loop drive it
    from r2se.closedloop.planners import planner_key, run_planners
    from r2se.planner.imitation import observation

    (run / "calibrate" / "specialist.json").unlink()

    ex.write_ft_margin_gate(FT_LR_GRID[0], 0.5, {"pick": "FT M"})
    found = run_planners(run)
    assert {"generalist", "r2se", "ft_margin"} <= set(found) and found["ft_margin"].margin_min == 0.5
    with torch.no_grad():
        o = found["ft_margin"](observation(ex.val, np.arange(4)))
    assert o.log_probs.shape == (4, len(found["generalist"].vocabulary)) and set(o.aux) == {"margin", "use_specialist"}
    ex.write_ft_margin_gate(FT_LR_GRID[0], 1.0)
    assert planner_key(run_planners(run)["ft_margin"]) != planner_key(found["ft_margin"])  # the threshold is in its key
    kept = run / "experiments" / "baseline_ft_rl" / f"lr{FT_LR_GRID[0]:g}_lambda0.safetensors"
    stamp = kept.stat().st_mtime_ns
    ex.finetuned_planner("ft_rl", FT_LR_GRID[0])
    assert kept.stat().st_mtime_ns == stamp  # read back, not trained again
    ex.man["rl_index"] = ex.man["rl_index"][:-1]  # another RL set: the kept model is stale and trained again
    ex.finetuned_planner("ft_rl", FT_LR_GRID[0])
    assert kept.stat().st_mtime_ns != stamp
    with pytest.raises(ValueError, match="another generalist or RL set"):  # closed loop refuses the stale choice
        run_planners(run)
    # every row's per-scene test PDMS is kept, and its mean is the row's PDMS; the claims get intervals
    from r2se.experiments import load_per_scene

    ps = load_per_scene(run / "experiments")
    assert set(ps["pdms"]) == set(rows) and len(ps["tokens"]) == len(ps["logs"]) == len(ps["pdms"]["R2SE ID0"])
    for n, r in rows.items():
        assert abs(float(ps["pdms"][n].mean()) - r["PDMS"]) < 1e-9, n
    assert all(ps["logs"]) and "95 % interval over logs and seeds" in md
    assert (run / "experiments" / "baseline_ft_rl" / "test_choices.npz").exists()
    assert "## Test-time adaptation" in md and "## Incremental expansion" in md
    assert (run / "experiments" / "experiments.png").stat().st_size > 1000


def test_run_refines_the_diffusion_planner_end_to_end(smoke_data, tmp_path):
    """planner: diffusion runs every stage with its own plans scored online; a rerun skips them all."""
    import numpy as np

    from r2se.planner.checkpoint import read_checkpoint

    out = tmp_path / "diffusion-s0"
    args = ["run", "--config", str(CONFIG), "--set", f"data={smoke_data}", "--set", "planner=diffusion",
            "--set", "ablations=false", "--set", "pretrain.model.diffusion.n_anchors=8", "--out", str(out),
            "--no-progress"]
    assert main(args) == 0
    s = json.loads((out / "report" / "summary.json").read_text())
    assert {"ID0", "ID1", "ID4"} <= set(s) and 0 <= s["ID0"]["test"]["PDMS"] <= 1
    meta = read_checkpoint(out / "refine" / "ID4" / "adapters.safetensors")[2]
    assert meta["objective"] == "diffusion" and meta["history"][-1]["epoch"] == 2
    assert json.loads((out / "refine" / "done.json").read_text())["plans_scored_online"] > 0
    with np.load(out / "evaluate" / "plans.npz") as z:
        assert z["ID1"].shape == z["ID4"].shape == (len(z["tokens"]), 8, 3)
    assert (out / "pretrain" / "diffusion" / "model.safetensors").exists()
    stamps = {st: (out / st / "done.json").stat().st_mtime_ns for st in STAGES}
    assert main(args) == 0
    assert {st: (out / st / "done.json").stat().st_mtime_ns for st in STAGES} == stamps
    # the run's gated planner (closed loop, CARLA) plays the plans the evaluation scored
    import csv

    import torch

    from r2se import pipeline
    from r2se.closedloop.planners import run_planners
    from r2se.planner.base import check_planner
    from r2se.planner.imitation import observation

    r2se = run_planners(out)["r2se"]
    fs = pipeline.features(smoke_data, "test", 0, progress=False)
    obs = observation(fs, np.arange(len(fs)))
    assert check_planner(r2se, observation(fs, np.arange(4))).ok
    with torch.no_grad():
        played = r2se.eval().mode(obs).double().numpy()
    use = [r["use_specialist"] == "1" for r in csv.DictReader(open(out / "evaluate" / "gate.csv", newline=""))]
    with np.load(out / "evaluate" / "plans.npz") as z:
        want = np.where(np.array(use)[:, None, None], z["ID4"], z["ID1"])
    np.testing.assert_allclose(played, want, atol=1e-5)
    # what is built for vocabulary planners only says so (exit 2), before any work
    assert main(["refine", "--online", "--run", str(out), "--routes-per-ability", "1", "--no-progress"]) == 2
    assert main(["experiments", "--preset", "smoke", "--seeds", "0", "--runs", str(tmp_path / "x"),
                 "--set", "planner=diffusion", "--no-progress"]) == 2
    assert not (tmp_path / "x").exists()


def test_the_heldout_sample_is_built_in_the_background_while_the_planner_trains(tmp_path, caplog, monkeypatch):
    """A run that builds its own benchmark starts the held-out sample's build (nice 19, one worker) as pretraining
    starts; calibrate finds nothing left to build, or stops one still running and builds the rest itself. A failed background build is logged with its
    message and the foreground build does the work; a run that stops kills it; one already built is not rebuilt."""
    import logging
    import subprocess
    import sys
    import tempfile

    from dataclasses import replace

    from r2se.bench.build import PRESETS
    from r2se.run import Run, RunConfig

    # the background process builds the preset as this process defines it (here: one family)
    monkeypatch.setitem(PRESETS, "smoke-heldout", replace(PRESETS["smoke-heldout"], families=("highway",)))
    cfg = RunConfig(preset="smoke", data=str(tmp_path / "data" / "smoke"))  # nothing there: the run's own benchmark
    r = Run(cfg, tmp_path / "run", progress=False)
    r._start_prebuild()
    assert r._prebuild is not None
    assert r._prebuild[0].wait(timeout=300) == 0  # as when pretraining outlasts it
    with caplog.at_level(logging.INFO, logger="r2se"):
        d, derived, why = r.heldout_dir()
    assert d == tmp_path / "data" / "smoke-heldout" and why == "preset smoke-heldout" and r._prebuild is None
    man = json.loads((d / "manifest.json").read_text())
    assert man["built_now"]["workers"] == 1 and man["preset_config"]["families"] == ["highway"]  # the background's
    assert (derived / "features" / "val-s0.npz").exists()
    assert "building it here" not in caplog.text and "stopping" not in caplog.text

    late = Run(RunConfig(preset="smoke", data=str(tmp_path / "late" / "smoke")), tmp_path / "late-run", progress=False)
    late._start_prebuild()
    proc = late._prebuild[0]
    with caplog.at_level(logging.INFO, logger="r2se"):
        d2, _, _ = late.heldout_dir()  # still running: stopped, and the foreground builds the rest
    assert proc.poll() is not None and late._prebuild is None and "stopping its background build" in caplog.text
    assert json.loads((d2 / "manifest.json").read_text())["scenes"] == json.loads((d / "manifest.json").read_text())["scenes"]
    r2 = Run(cfg, tmp_path / "run2", progress=False)
    r2._start_prebuild()
    assert r2._prebuild is None  # built: nothing to start

    err = tempfile.TemporaryFile()
    failed = subprocess.Popen([sys.executable, "-c", "import sys; sys.stderr.write('boom'); sys.exit(3)"], stderr=err)
    failed.wait(timeout=60)
    r2._prebuild = (failed, err)
    with caplog.at_level(logging.WARNING, logger="r2se"):
        r2._wait_prebuild()
    assert "exited with 3 (boom); building it here" in caplog.text and r2._prebuild is None
    err = tempfile.TemporaryFile()
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], stderr=err)
    r2._prebuild = (proc, err)
    r2._stop_prebuild()
    assert proc.poll() is not None and r2._prebuild is None


def test_device_auto_keeps_the_cpu_stage_keys_where_auto_is_the_cpu():
    """`--device auto` on a machine without a GPU trains exactly as `cpu`: its stage keys are the CPU's, so a
    finished run is not redone; where auto is a GPU, the keys differ."""
    from dataclasses import replace

    import torch

    from r2se.config import PretrainConfig, RefineConfig
    from r2se.run import _keyed

    for cfg in (PretrainConfig(), RefineConfig()):
        same = _keyed(replace(cfg, device="auto")) == _keyed(cfg)
        assert same != torch.cuda.is_available()
        assert _keyed(replace(cfg, device="cuda")) != _keyed(cfg)
