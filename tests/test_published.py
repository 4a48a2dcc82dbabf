"""Published results: `experiments publish` and `experiments verify` on a tiny published run
(8 bins, an ID-VIN trained one epoch, a K sweep and a MuJoCo execution), agreeing, with its data
regenerated, with a number changed by hand, and on what verify cannot work with."""

import json
import re
import shutil
from pathlib import Path

import pytest

from arm_idp import evaluate, experiments, gen, train
from arm_idp.lab import tables
from arm_idp.lab.publish import DATA_FILE, split_digests
from arm_idp.lab.tables import TABLE_BEGIN, TABLE_END


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    root = tmp_path_factory.mktemp("pub")
    data = root / "data" / "tiny.h5"
    data.parent.mkdir()
    assert gen.main(["--bins", "8", "--train", "24", "--val", "8", "--test", "8", "--seed", "5",
                     "--out", str(data), "--workers", "1", "--no-progress"]) == 0
    run = root / "runs" / "vin8"
    assert train.main(["--data", str(data), "--bins", "8", "--planner", "id-vin", "--k", "6",
                       "--planner-opt", "hidden=4", "--planner-opt", "l_q=4", "--batch-size", "8", "--epochs", "1",
                       "--train-opt", "figure_scenes=0", "--out", str(run), "--no-progress"]) == 0
    assert evaluate.main(["--run", str(run), "--k", "3", "12", "--no-progress"]) == 0
    assert evaluate.main(["--run", str(run), "--executed", "4", "--no-progress"]) == 0
    assert experiments.main(["publish", str(run), "--to", str(root / "results")]) == 0
    return {"root": root, "data": data, "run": root / "results" / "vin8"}


def _verify(folder, data_dir, capsys) -> tuple[int, str]:
    capsys.readouterr()
    code = experiments.main(["verify", str(folder), "--data-dir", str(data_dir)])
    return code, capsys.readouterr().out


def _copy(published, tmp_path):
    folder = tmp_path / "results"
    shutil.copytree(published["run"].parent, folder)
    return folder, folder / "vin8"


def test_publish_records_the_data_and_its_digests(published):
    run = published["run"]
    names = {p.name for p in run.iterdir()}
    assert {"best.pt", "test.json", DATA_FILE, "eval-test-best-k3.json", "eval-test-best-k12.json",
            "eval-test-best-k6-executed4.json"} <= names
    (record,) = json.loads((run / DATA_FILE).read_text()).values()
    assert record["command"].startswith("python -m arm_idp.gen --bins 8 --train 24")
    # the splits training read (train, val) and the evaluations' (test)
    assert record["attrs"]["seed"] == 5 and list(record["digests"]) == ["test", "train", "val"]
    for split in ("test", "train", "val"):
        assert record["digests"][split] == split_digests(published["data"], split)
    assert {"8/occupancy", "8/goal", "8/start", "workspace"} <= set(record["digests"]["test"])
    executed = json.loads((run / "eval-test-best-k6-executed4.json").read_text())["executed"]
    assert executed["seconds"] > 0  # what verify orders its evaluations by, with the loop's


def test_verify_agrees_and_regenerates_data_that_is_gone(published, tmp_path, capsys):
    folder, _ = _copy(published, tmp_path)
    code, out = _verify(folder, tmp_path / "cache", capsys)  # the data is where it was
    assert code == 0 and "regenerating" not in out, out
    # test.json (K 6) shares the executed evaluation's run: 4 evaluations, 3 evaluate runs
    assert "4 evaluations in 3 evaluate runs" in out, out
    assert len(re.findall(r"^\[[123]/3\] .*vin8/\S+\.json: \d+ s$", out, re.M)) == 3, out
    assert re.search(r"all \d+ numbers of 4 evaluations of 1 runs agree", out)
    capsys.readouterr()  # several folders, one inside another: each run checked once
    assert experiments.main(["verify", str(folder), str(folder / "vin8"), "--data-dir",
                             str(tmp_path / "cache")]) == 0
    assert re.search(r"1 runs, 4 evaluations in 3 evaluate runs", capsys.readouterr().out)
    moved = published["data"].with_suffix(".away")
    published["data"].rename(moved)
    try:
        code, out = _verify(folder, tmp_path / "cache", capsys)
        assert code == 0 and "regenerating" in out, out
        assert (tmp_path / "cache" / "tiny.h5").is_file()
        code, out = _verify(folder, tmp_path / "cache", capsys)  # the regenerated copy serves
        assert code == 0 and "regenerating" not in out
    finally:
        moved.rename(published["data"])


def test_a_number_changed_by_hand_is_a_mismatch(published, tmp_path, capsys):
    folder, run = _copy(published, tmp_path)
    path = run / "eval-test-best-k6-executed4.json"
    doc = json.loads(path.read_text())
    value = doc["executed"]["executed_success"]
    doc["executed"]["executed_success"] = value + (0.25 if value < 0.5 else -0.25)
    doc["optimal"] += 2e-6  # 0.0002 %, below the printed digits: not a mismatch
    path.write_text(json.dumps(doc))
    code, out = _verify(folder, tmp_path / "cache", capsys)
    assert code == 1
    (line,) = [ln for ln in out.splitlines() if ln.startswith("MISMATCH")]
    assert re.search(r"eval-test-best-k6-executed4.json: executed_success \d+\.\d\d -> "
                     r"\d+\.\d\d$", line)
    assert re.search(r"1 of \d+ numbers differ", out)


def test_record_writes_a_moved_number_and_then_it_agrees(published, tmp_path, capsys):
    """verify --record rewrites a JSON whose number moved (with the commit and what moved), and
    leaves what says what was evaluated alone; the next verify then agrees."""
    folder, run = _copy(published, tmp_path)
    path = run / "eval-test-best-k12.json"
    doc = json.loads(path.read_text())
    true = doc["success"]
    doc["success"] = true + (0.25 if true < 0.5 else -0.25)
    path.write_text(json.dumps(doc))
    capsys.readouterr()
    code = experiments.main(["verify", str(folder), "--data-dir", str(tmp_path / "cache"),
                             "--record"])
    out = capsys.readouterr().out
    assert code == 0, out
    (line,) = [ln for ln in out.splitlines() if ln.startswith("RECORDED")]
    assert re.search(r"eval-test-best-k12.json: success \d+\.\d\d -> \d+\.\d\d$", line)
    assert re.search(r"1 of \d+ numbers moved and were recorded", out)
    now = json.loads(path.read_text())
    assert abs(now["success"] - true) < 1e-6 and now["k"] == 12 and now["run"] == doc["run"]
    assert now["recorded"]["by"] == "experiments verify --record"
    assert now["recorded"]["moved"] == [line.split(": ", 1)[1]]
    code, out = _verify(folder, tmp_path / "cache", capsys)
    assert code == 0 and "agree" in out, out


def test_an_evaluation_sharing_another_ones_run_is_still_checked(published, tmp_path, capsys):
    folder, run = _copy(published, tmp_path)
    doc = json.loads((run / "test.json").read_text())  # redone by the executed evaluation's run
    doc["success"] = doc["success"] + (0.25 if doc["success"] < 0.5 else -0.25)
    (run / "test.json").write_text(json.dumps(doc))
    code, out = _verify(folder, tmp_path / "cache", capsys)
    assert code == 1
    (line,) = [ln for ln in out.splitlines() if ln.startswith("MISMATCH")]
    assert re.search(r"test.json: success \d+\.\d\d -> \d+\.\d\d$", line), line


def _one_line_exit_2(capsys, argv, pattern):
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        experiments.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(pattern, err[0]), err


def test_what_verify_cannot_work_with_is_one_line(published, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    _one_line_exit_2(capsys, ["verify", str(tmp_path / "empty")], r"holds no published run")
    folder, run = _copy(published, tmp_path)
    (run / DATA_FILE).unlink()
    _one_line_exit_2(capsys, ["verify", str(folder)], rf"vin8: no {DATA_FILE}; not a published")
    folder, run = _copy(published, tmp_path / "b")
    (run / "best.pt").write_bytes(b"not a checkpoint")
    _one_line_exit_2(capsys, ["verify", str(folder)], r"cannot read checkpoint .*best.pt")
    folder, run = _copy(published, tmp_path / "c")
    records = json.loads((run / DATA_FILE).read_text())
    (name, record), = records.items()
    records = {str(tmp_path / "gone.h5"): record}  # nowhere, and gen makes other arrays
    record["command"] = record["command"].replace("--seed 5", "--seed 6")
    (run / DATA_FILE).write_text(json.dumps(records))
    config = json.loads((run / "config.json").read_text())
    config["train"]["data"] = str(tmp_path / "gone.h5")
    (run / "config.json").write_text(json.dumps(config))
    for p in run.glob("eval-*.json"):
        p.unlink()
    _one_line_exit_2(capsys, ["verify", str(folder), "--data-dir", str(tmp_path / "cache")],
                     r"gone.h5: regenerated as .*, but \d+ array\(s\) differ from the published")
    record["command"] = "python -m arm_idp.gen merge out.h5 a.h5 b.h5"
    (run / DATA_FILE).write_text(json.dumps(records))
    _one_line_exit_2(capsys, ["verify", str(folder)], r"gone.h5: cannot be regenerated from")


def test_the_results_table_is_made_from_the_published_files(published, tmp_path, capsys):
    folder, run = _copy(published, tmp_path)
    (folder / "headline.toml").write_text(
        '[[row]]\ntask = "C-space 8x8"\nrun = "vin8"\nexecuted = "eval-test-best-k6-executed4.json"'
        '\npaper = "n/a"\n[[row]]\ntask = "old"\nplanner = "vin"\n'
        'measured = { success = "12.34" }\n')
    test = json.loads((run / "test.json").read_text())
    ex = json.loads((run / "eval-test-best-k6-executed4.json").read_text())["executed"]
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{TABLE_BEGIN}\nstale\n{TABLE_END}\noutro\n")
    capsys.readouterr()
    assert experiments.main(["table", str(folder), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith(f"intro\n{TABLE_BEGIN}\n| task |")
    assert text.endswith(f"{TABLE_END}\noutro\n")
    row = next(ln for ln in text.splitlines() if ln.startswith("| C-space 8x8 |"))
    assert row == (f"| C-space 8x8 | id-vin ([`vin8`](results/vin8)) | – | "
                   f"{100 * test['success']:.2f} | 1 run | {100 * test['optimal']:.2f} | "
                   f"{100 * ex['executed_success']:.2f} | – | n/a |")
    assert "| old | vin (not published†) | – | *12.34* | – | – | – | – |" in text
    assert "stale" not in text
    # a row with its recipe and its seeds: their mean and sample std, by hand
    twin = folder / "vin8b"
    shutil.copytree(run, twin)
    (twin / "test.json").write_text(json.dumps({**test, "success": test["success"] - 0.02}))
    (folder / "headline.toml").write_text(
        (folder / "headline.toml").read_text().replace(
            'paper = "n/a"', 'paper = "n/a"\nrecipe = "recipes/r.toml"\nseeds = ["vin8", "vin8b"]'))
    assert experiments.main(["table", str(folder), "--readme", str(readme)]) == 0
    mean, std = 100 * test["success"] - 1, (2 * 1.0 ** 2 / 1) ** 0.5  # values s and s - 2 points
    assert (f"| [`r`](recipes/r.toml) | {100 * test['success']:.2f} | {mean:.2f} ± {std:.2f} "
            "(2 seeds) |") in readme.read_text()
    assert experiments.main(["table", str(folder), "--readme", str(readme)]) == 0
    assert "already current" in capsys.readouterr().out
    config = json.loads((run / "config.json").read_text())  # a workspace run names its mapper
    mapper = {"name": "kinematic", "config": {"label": "swept"}}  # by its name today
    (run / "config.json").write_text(json.dumps({**config, "mapper": mapper}))
    assert experiments.main(["table", str(folder), "--readme", str(readme)]) == 0
    assert "| C-space 8x8 | id-vin + unet mapper ([`vin8`]" in readme.read_text()
    (run / "config.json").write_text(json.dumps(config))
    headline = (folder / "headline.toml").read_text()
    (folder / "headline.toml").write_text('[grid]\nfolder = "x"\n')
    _one_line_exit_2(capsys, ["table", str(folder)], r"headline.toml: no \[\[row\]\] tables")
    (folder / "headline.toml").write_text('[[row]]\ntask = "t"\nplanner = "p"\n'
                                          'measured = {}\n[grid]\nfolder = "nowhere"\n')
    _one_line_exit_2(capsys, ["table", str(folder)],
                     r"\[grid\] folder .*nowhere: cannot table its results.csv")
    (folder / "headline.toml").write_text(headline)
    readme.write_text("no markers\n")
    _one_line_exit_2(capsys, ["table", str(folder), "--readme", str(readme)],
                     r"README.md: no results-table markers")


def test_the_target_tables_are_made_from_the_published_files(published, tmp_path, capsys):
    """docs/results.md's rows from targets.toml: a folder's test.json and another evaluation
    (joined by " / "), its MuJoCo execution, a seeds row, a row measured once; by hand."""
    folder, run = _copy(published, tmp_path)
    test = json.loads((run / "test.json").read_text())
    ex_doc = json.loads((run / "eval-test-best-k6-executed4.json").read_text())
    ex = ex_doc["executed"]
    (folder / "targets.toml").write_text(
        '[[target]]\nname = "t8"\n[[target.row]]\nresult = "vin"\nrecipe = "recipes/r.toml"\n'
        'run = "vin8"\nevals = ["test.json", "eval-test-best-k6-executed4.json"]\n'
        'executed = "eval-test-best-k6-executed4.json"\nminutes = "1.5"\nmeasured = "today"\n'
        '[[target.row]]\nresult = "over seeds"\nseeds = ["vin8"]\n'
        '[[target.row]]\nresult = "old"\nnumbers = { success = "12.34" }\n')
    (folder / "headline.toml").write_text('[[row]]\ntask = "t"\nrun = "vin8"\n')
    begin, end = tables.target_markers("t8")
    page = tmp_path / "results.md"
    page.write_text(f"# r\n{begin}\nstale\n{end}\nafter\n")
    assert experiments.main(["table", str(folder), "--docs", str(page)]) == 0
    lines = page.read_text().splitlines()
    contact = "no contact" if ex["contact"] == 0 else f"{100 * ex['contact']:.2f} % contact"
    assert lines[4] == (
        "| vin | [`r`](../recipes/r.toml) | [`vin8`](../results/vin8) | "
        f"{100 * test['success']:.2f} / {100 * ex_doc['success']:.2f} | "
        f"{100 * test['optimal']:.2f} / {100 * ex_doc['optimal']:.2f} | "
        f"{100 * ex['executed_success']:.2f} ({contact}) | "
        f"{100 * test['fwd_converged']:.2f} / {100 * ex_doc['fwd_converged']:.2f} % | 1.5 | today |")
    assert lines[5] == f"| over seeds |  |  | **{100 * test['success']:.2f} ± 0.00 (1 seeds)** |" \
        "  |  |  |  |  |"
    assert lines[6] == "| old |  | not published | *12.34* | – | – | – |  |  |"
    assert lines[0] == "# r" and lines[-1] == "after" and "stale" not in page.read_text()
    (folder / "targets.toml").write_text('[[target]]\nname = "t8"\n[[target.row]]\n'
                                         'result = "x"\nrun = "gone"\n')
    _one_line_exit_2(capsys, ["table", str(folder), "--docs", str(page)],
                     r"targets.toml: target 't8', row 'x': .*gone")
    (folder / "targets.toml").write_text('[[target]]\nname = "other"\n')
    _one_line_exit_2(capsys, ["table", str(folder), "--docs", str(page)],
                     r"results.md: no target table other markers")


def test_the_docs_results_tables_are_the_generated_ones():
    """docs/results.md's per-target tables are `experiments table results/ --docs
    docs/results.md`, never typed (results/targets.toml lists their rows)."""
    from arm_idp.config import REPO_ROOT

    text = (REPO_ROOT / "docs" / "results.md").read_text()
    blocks = tables.target_tables(REPO_ROOT / "results")
    assert len(blocks) >= 7
    for (begin, end), block in blocks.items():
        assert text.split(begin, 1)[1].split(end, 1)[0] == "\n" + block


def test_the_readme_results_table_is_the_generated_one():
    """README.md's tables are `experiments table results/`, never typed: after a publish, run
    `python -m arm_idp.experiments table results/ --readme README.md`."""
    from arm_idp.config import REPO_ROOT

    text = (REPO_ROOT / "README.md").read_text()
    blocks = tables.readme_tables(REPO_ROOT / "results")
    assert (TABLE_BEGIN, TABLE_END) in blocks
    for (begin, end), block in blocks.items():
        assert text.split(begin, 1)[1].split(end, 1)[0] == "\n" + block


def test_the_docs_python_example_plans_a_stored_scene_with_a_published_planner(
        tmp_path, capsys, monkeypatch):
    """docs/python.md's code, as written, in a folder holding results/ and a fresh 18-bin
    data/arm2dof.h5: a published run is reloaded, plans a stored test scene, MuJoCo runs it."""
    root = Path(__file__).parents[1]
    code = re.search(r"```python\n(.*?)```", (root / "docs" / "python.md").read_text(), re.S)[1]
    assert gen.main(["--bins", "18", "--train", "1", "--val", "0", "--test", "1", "--seed", "11",
                     "--out", str(tmp_path / "data" / "arm2dof.h5"), "--workers", "1",
                     "--no-progress"]) == 0
    (tmp_path / "results").symlink_to(root / "results")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "docs/python.md", "exec"), {})
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert re.match(r"(reached|blocked|loop): \d+ steps \(BFS: \d+\), (executed|failed) in "
                    r"MuJoCo, \d+ contacts, clearance -?\d+ mm$", line), line


def test_every_published_document_is_in_todays_schema():
    """test.json and every eval JSON under results/ read as `evaluation.upgraded` writes them
    (publish writes them so), keys in order: the tables and verify read one schema."""
    from arm_idp.config import REPO_ROOT
    from arm_idp.lab.publish import evaluations

    runs = [c.parent for c in sorted((REPO_ROOT / "results").glob("**/config.json"))
            if (c.parent / "test.json").is_file()]
    assert len(runs) >= 30
    for run in runs:
        for path, doc in evaluations(run):
            stored = json.loads(path.read_text())
            assert list(doc.items()) == list(stored.items()), path


def test_the_readme_stays_within_150_lines():
    """The README is the front page (set-up, CLIs, results); the rest lives in docs/."""
    from arm_idp.config import REPO_ROOT

    assert len((REPO_ROOT / "README.md").read_text().splitlines()) <= 150
