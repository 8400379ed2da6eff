"""`caml-seg experiment --sweep noise=...`: the protocol at each ground-sensor severity, end to end on
tiny data, and its section of the results file."""

from __future__ import annotations

import json

import cv2
import pytest

from caml_seg.cli import main
from caml_seg.core.errors import UsageError
from caml_seg.experiment.sweep import SWEEP_BEGIN, SWEEP_END, parse_sweep


def test_sweep_levels_are_parsed_and_bad_ones_refused():
    assert parse_sweep("noise=3,0,1") == ("noise", [0.0, 1.0, 3.0])
    for bad in ("noise=1", "noise=1,1", "blur=0,1", "noise=a,b", "noise=-1,0", "noise=0,4", "noise=nan,1",
                "noise=0,inf"):
        with pytest.raises(UsageError):
            parse_sweep(bad)


@pytest.mark.parametrize("extra", [["--sweep", "noise=0,1", "--noise", "2"], ["--noise", "4"], ["--noise", "nan"],
                                   ["--degrade", "fog:1"], ["--degrade", "haze:5"], ["--degrade", "haze:nan"],
                                   ["--degrade", ","]])
def test_a_severity_outside_the_sweep_or_the_scale_is_refused_before_any_work(tmp_path, monkeypatch, capsys, extra):
    monkeypatch.setenv("CAML_SEG_DATA", str(tmp_path / "data"))
    assert main(["experiment", *extra, "--out", str(tmp_path / "runs"), "--results", str(tmp_path / "r.md")]) == 2
    assert extra[-2] in capsys.readouterr().err  # the message names the option at fault
    assert not (tmp_path / "data").exists() and not (tmp_path / "runs").exists() and not (tmp_path / "r.md").exists()


@pytest.mark.slow
def test_a_tiny_sweep_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setenv("CAML_SEG_DATA", str(tmp_path / "data"))
    out, report = tmp_path / "runs", tmp_path / "results.md"
    report.write_text("# Results\n\nkept above\n\n" + SWEEP_BEGIN + "\nold section\n" + SWEEP_END + "\n\nkept below\n")
    args = ["experiment", "--sweep", "noise=0,2", "--worlds", "indoor", "--seeds", "0", "--frames", "2",
            "--sequences", "2", "--test-sequences", "1", "--gen-size", "48", "--pretrain-sequences", "0",
            "--out", str(out), "--results", str(report), "--quiet",
            "epochs=1", "size=48", "batch_size=4", "progress=false", "encoder=tiny"]
    assert main(args) == 0
    sweep = json.loads((out / "sweep.json").read_text())
    assert sweep["levels"] == [0.0, 2.0] and list(sweep["results"]) == ["0", "2"]
    for level, res in sweep["results"].items():
        world = res["worlds"]["indoor"]
        # each level trains and tests on worlds generated at its own severity
        for data in (world["data"], world["test"]["data"]):
            meta = json.loads((tmp_path / "data" / data.rsplit("/", 1)[-1] / "dataset.json").read_text())["meta"]
            assert meta["noise"]["severity"] == float(level)
        assert set(world["test"]["rows"]) == {"fcn", "aml", "rgb2", "caml", "aml_teacher", "caml_teacher",
                                              "caml_ground", "rgb2_ground", "caml_control", "rgb2_control"}
        assert (out / f"noise{level}" / "indoor" / "seed0" / "caml" / "student.pt").exists()
    text = report.read_text()
    assert text.count(SWEEP_BEGIN) == 1 and "old section" not in text
    assert text.index("kept above") < text.index(SWEEP_BEGIN) < text.index(SWEEP_END) < text.index("kept below")
    section = text.split(SWEEP_BEGIN)[1].split(SWEEP_END)[0]
    rows = [ln for ln in section.splitlines() if ln.startswith("| 0 |") or ln.startswith("| 2 |")]
    assert len(rows) == 2
    # the CAML − AML column is the difference of the two methods' test mIoU (one seed: no std)
    res = sweep["results"]["2"]["worlds"]["indoor"]["test"]["rows"]
    cells = [c.strip() for c in rows[1].strip("|").split("|")]
    assert cells[3] == f"{100 * res['caml'][0]['miou']:.1f}"
    assert cells[7] == f"{100 * (res['caml'][0]['miou'] - res['aml'][0]['miou']):+.1f}"
    plot = cv2.imread(str(tmp_path / "results_sweep.png"))  # a real figure, decoded by OpenCV
    assert plot is not None and plot.shape[0] > 200 and plot.shape[1] > 300 and plot.std() > 10
    # a rerun resumes (nothing to train: no checkpoint or training log is touched) and replaces the
    # section rather than adding one
    written = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.suffix in (".pt", ".jsonl")}
    # at each level: fcn (student, student_last, metrics), aml and caml (those and the teacher's
    # two), rgb2 (caml's teacher.pt, its student's two, metrics): 3 + 5 + 5 + 4
    assert len(written) == 2 * (3 + 5 + 5 + 4)
    old = json.loads((out / "sweep.json").read_text())
    del old["degrade"]  # as written before --degrade existed: still this sweep's
    (out / "sweep.json").write_text(json.dumps(old))
    assert main(args) == 0
    assert {p: p.stat().st_mtime_ns for p in written} == written
    assert report.read_text().count(SWEEP_BEGIN) == 1
    # a sweep stopped after it reran level 0 (sweep.json rewritten) and before level 2 finished still
    # has level 2 in its sweep.json. Level 0's rerun is the one above (nothing trained); here each of
    # its runs gives back its rows, marked, without evaluating them again
    import caml_seg.experiment.graph as graph

    before = json.loads((out / "sweep.json").read_text())
    level0 = before["results"]["0"]["worlds"]["indoor"]

    def level_0_again_then_stopped(task):
        if "noise2" in task.run_dir.parts:
            raise KeyboardInterrupt
        return {"val": {r.id: {**level0["rows"][r.id][0], "rerun": True} for r in task.rows},
                "test": {r.id: level0["test"]["rows"][r.id][0] for r in task.rows}, "curve": []}

    monkeypatch.setattr(graph, "run_task", level_0_again_then_stopped)
    assert main(args) != 0  # the CLI reports the interruption and exits non-zero
    after = json.loads((out / "sweep.json").read_text())
    assert list(after["results"]) == ["0", "2"]
    assert all(rows[0]["rerun"] for rows in after["results"]["0"]["worlds"]["indoor"]["rows"].values())
    assert after["results"]["2"] == before["results"]["2"]


def _fake_sweep(world: str, levels: dict[str, float]) -> dict:
    """A sweep.json of one world: at each level, CAML-column k scores base + k/100 at seed 0 and
    2 points more at seed 1."""
    from caml_seg.experiment.sweep import COLUMNS

    results = {}
    for level, base in levels.items():
        rows = {c: [{"miou": base + k / 100, "iou": [0.5]}, {"miou": base + k / 100 + 0.02, "iou": [0.5]}]
                for k, c in enumerate(COLUMNS)}
        results[level] = {"worlds": {world: {"data": "d", "classes": ["floor"], "rows": rows, "curves": {}}},
                          "seeds": [0, 1], "rows": list(COLUMNS), "settings": {"noise": float(level)}}
    return {"sweep": "noise", "command": f"caml-seg experiment --sweep noise=1,3 --worlds {world}",
            "levels": [float(x) for x in levels], "worlds": [world], "seeds": [0, 1], "results": results}


def test_report_from_sweeps_run_apart_merges_their_worlds(tmp_path):
    from caml_seg.core.errors import DataError
    from caml_seg.experiment.sweep import COLUMNS, merge_sweeps

    # indoor reached severities 1 and 3, outdoor (still running) only 1
    (tmp_path / "in.json").write_text(json.dumps(_fake_sweep("indoor", {"1": 0.40, "3": 0.30})))
    (tmp_path / "out.json").write_text(json.dumps(_fake_sweep("outdoor", {"1": 0.50})))
    report = tmp_path / "results.md"
    report.write_text("# Results\n\nkept\n")
    assert main(["experiment", "--report-from", str(tmp_path / "in.json"), str(tmp_path / "out.json"),
                 "--results", str(report)]) == 0
    text = report.read_text()
    assert text.startswith("# Results\n\nkept\n") and text.count(SWEEP_BEGIN) == 1
    section = text.split(SWEEP_BEGIN)[1].split(SWEEP_END)[0]
    assert "--worlds indoor ; caml-seg experiment --sweep noise=1,3 --worlds outdoor" in section
    indoor, outdoor = section.split("### indoor")[1].split("### outdoor")
    k, k_aml = COLUMNS.index("caml"), COLUMNS.index("aml")
    # mean of base + k/100 and base + k/100 + 0.02; sample std 0.02/sqrt(2) = 1.4 points
    cells = [c.strip() for c in next(ln for ln in indoor.splitlines() if ln.startswith("| 3 |")).strip("|").split("|")]
    assert cells[1 + k] == f"{100 * (0.30 + k / 100 + 0.01):.1f} ± 1.4"
    assert cells[1 + len(COLUMNS)] == f"{k - k_aml:+.1f} ± 0.0"  # CAML − AML, the same at both seeds
    out_rows = [ln for ln in outdoor.splitlines() if ln.startswith("| ")][1:]  # below the header
    assert [r.split("|")[1].strip() for r in out_rows] == ["1"]  # outdoor has no severity 3 yet
    assert f"{100 * (0.50 + k / 100 + 0.01):.1f} ± 1.4" in out_rows[0]
    # a sweep and an experiment's results.json do not mix
    (tmp_path / "exp.json").write_text(json.dumps({"worlds": {}, "settings": {}, "rows": [], "seeds": [0]}))
    before = report.read_text()
    with pytest.raises(DataError, match="not a sweep") as err:
        merge_sweeps([tmp_path / "in.json", tmp_path / "exp.json"])
    assert "exp.json" in str(err.value)
    assert main(["experiment", "--report-from", str(tmp_path / "in.json"), str(tmp_path / "exp.json"),
                 "--results", str(report)]) != 0
    assert report.read_text() == before  # nothing written


def test_experiments_side_by_side_generate_a_shared_dataset_once(tmp_path, monkeypatch):
    """Two per-world sweeps in parallel share the stand-in's datasets: the second waits for the
    first's generation instead of writing the same files at the same time."""
    import threading
    import time

    import sim_worlds
    from caml_seg.experiment.protocol import DataSpec, dataset_for

    monkeypatch.setenv("CAML_SEG_DATA", str(tmp_path / "data"))
    busy, calls, overlaps = [0], [], []

    def slow_generate(out, **kw):
        busy[0] += 1
        overlaps.append(busy[0])
        calls.append(out)
        time.sleep(0.3)
        out.mkdir(parents=True)
        busy[0] -= 1

    monkeypatch.setattr(sim_worlds, "generate", slow_generate)
    spec = DataSpec("indoor", 4, 2, 64, 2000)
    got = []
    threads = [threading.Thread(target=lambda: got.append(dataset_for(spec, False))) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and max(overlaps) == 1 and got[0] == got[1] == calls[0]
    assert (got[0] / ".complete").exists()


@pytest.mark.slow
def test_a_sweep_with_haze_held_off_degrades_by_darkness_alone(tmp_path, monkeypatch):
    """``--degrade haze:0``: every level's worlds are generated with haze off and darkness at the
    severity; the sweep has its own section and plot, and the joint sweep's section is kept."""
    from caml_seg.core.errors import DataError
    from caml_seg.experiment.sweep import merge_sweeps, section_marks

    monkeypatch.setenv("CAML_SEG_DATA", str(tmp_path / "data"))
    out, report = tmp_path / "runs", tmp_path / "results.md"
    report.write_text("# Results\n\n" + SWEEP_BEGIN + "\njoint sweep kept\n" + SWEEP_END + "\n")
    args = ["experiment", "--sweep", "noise=1,3", "--degrade", "haze:0", "--worlds", "indoor", "--seeds", "0",
            "--frames", "2", "--sequences", "2", "--test-sequences", "1", "--gen-size", "48",
            "--pretrain-sequences", "0", "--out", str(out), "--results", str(report), "--quiet",
            "epochs=1", "size=48", "batch_size=4", "progress=false", "encoder=tiny"]
    assert main(args) == 0
    sweep = json.loads((out / "sweep.json").read_text())
    assert sweep["degrade"] == {"haze": 0.0}
    # the generator's record of what it applied, per level: haze off at 3, darkness at the severity;
    # at level 1 both are off anyway, so that level shares the plain dataset (no "-haze0" in its name)
    want = {"1": {"dark": 1.0, "haze": 1.0}, "3": {"dark": 3.0, "haze": 0.0}}
    for level, res in sweep["results"].items():
        world = res["worlds"]["indoor"]
        for data in (world["data"], world["test"]["data"]):
            name = data.rsplit("/", 1)[-1]
            assert ("-haze0" in name) == (level == "3")
            meta = json.loads((tmp_path / "data" / name / "dataset.json").read_text())["meta"]
            assert meta["noise"]["severity"] == float(level) and meta["noise"]["levels"] == want[level]
    text = report.read_text()
    begin, end = section_marks({"haze": 0.0})
    assert "joint sweep kept" in text and text.count(SWEEP_BEGIN) == 1
    section = text.split(begin)[1].split(end)[0]
    assert "haze held at level 0" in section and "`--degrade haze:0`" in section
    plot = cv2.imread(str(tmp_path / "results_sweep-haze0.png"))
    assert plot is not None and plot.shape[0] > 200 and plot.std() > 10
    assert not (tmp_path / "results_sweep.png").exists()
    # the same --out without --degrade is another sweep: refused before any work, nothing written
    before = (out / "sweep.json").read_bytes()
    plain = [a for a in args if a not in ("--degrade", "haze:0")]
    assert main(plain) == 2
    assert (out / "sweep.json").read_bytes() == before
    # and it does not merge with a joint sweep
    (tmp_path / "joint.json").write_text(json.dumps(_fake_sweep("outdoor", {"1": 0.5, "3": 0.3})))
    with pytest.raises(DataError, match="do not merge") as err:
        merge_sweeps([out / "sweep.json", tmp_path / "joint.json"])
    assert "joint.json" in str(err.value)


def test_a_run_folder_on_other_data_is_not_reused(tmp_path):
    """An experiment rerun into the same --out with another severity would otherwise skip the
    finished runs (their eval.json) and report models trained on the other data."""
    from caml_seg.experiment.protocol import train_run

    run = tmp_path / "runs" / "indoor" / "seed0" / "fcn"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text("data:\n  path: /old/home/exp-indoor-f15x20-fps1-n1-s96-seed0-g3\n")
    (run / "eval.json").write_text("{}")
    # the same dataset, moved to another data home: the finished run is reused
    same = tmp_path / "data" / "exp-indoor-f15x20-fps1-n1-s96-seed0-g3"
    assert train_run("fcn", same, run, 0, [], "default", None, None) == run
    with pytest.raises(UsageError, match="another --out") as err:
        train_run("fcn", tmp_path / "data" / "exp-indoor-f15x20-fps1-n2-s96-seed0-g3", run, 0, [], "default",
                  None, None)
    assert str(run) in str(err.value) and "n2" in str(err.value)


def test_a_held_factor_names_a_dataset_of_its_own_exactly_when_it_changes_the_images():
    """Independent truth: the generator's effective noise model (sim_worlds.noise.NoiseConfig),
    over a grid of severities and held levels, fractional ones included."""
    from caml_seg.experiment.protocol import effective_degrade, normal_degrade
    from sim_worlds.noise import NoiseConfig

    grid = [0.0, 0.25, 0.5, 0.999, 1.0, 1.0001, 1.5, 2.0, 2.5, 3.0]
    for factor in ("dark", "haze"):
        for severity in grid:
            for level in grid:
                same = NoiseConfig(severity, levels={factor: level}).effective() == NoiseConfig(severity).effective()
                assert (effective_degrade(severity, {factor: level}) == ()) == same, (factor, severity, level)
    # every "off" level is one identity: haze:1 and haze:-0 are haze:0
    assert normal_degrade({"haze": 1.0}) == normal_degrade({"haze": -0.0}) == {"haze": 0.0}
    assert str(normal_degrade({"haze": -0.0})["haze"]) == "0.0"


def test_an_experiment_into_an_out_of_other_data_is_refused_before_generating(tmp_path, monkeypatch, capsys):
    import caml_seg.experiment.protocol as protocol

    monkeypatch.setenv("CAML_SEG_DATA", str(tmp_path / "data"))
    run = tmp_path / "runs" / "indoor" / "seed0" / "fcn"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text("data:\n  path: /x/exp-indoor-f3x2-fps1-n1-s64-seed0-g3\n")

    def no_generation(*a, **kw):
        raise AssertionError("generated data before refusing")

    monkeypatch.setattr(protocol, "dataset_for", no_generation)
    assert main(["experiment", "--noise", "2", "--worlds", "indoor", "--seeds", "0", "--frames", "3",
                 "--sequences", "2", "--gen-size", "64", "--pretrain-sequences", "0", "--out", str(tmp_path / "runs"),
                 "--results", str(tmp_path / "r.md"), "--quiet", "size=64"]) == 2
    assert "another --out" in capsys.readouterr().err and not (tmp_path / "r.md").exists()
