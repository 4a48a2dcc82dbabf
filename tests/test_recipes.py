"""Recipes on a tiny generated dataset (8 bins): two stages run in order, the second from the
first's planner; killed in stage 2 and resumed by the same command; an edited stage refused; the
record publish copies; bad recipes in one line (exit 2, nothing written)."""

import dataclasses
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from arm_idp import experiments, gen, runs
from arm_idp.lab import grid as lab_grid
from arm_idp.lab import recipes, report
from arm_idp.lab import state as lab_state

BINS = 8
_TWO_STAGES = """
description = "a tiny two-stage recipe"
data = "{data}"
out = "{out}"
seeds = [0]

[evaluate]
executed = 2

[stage.base]
bins = 8
planner = "id-vin"
k = 3
hidden = 4
l_q = 4
epochs = 2
batch_size = 16
val_limit = 8
figure_scenes = 0

[stage.tune]
init_planner = "base"
bins = 8
planner = "id-vin"
k = 4
lr = 5e-4
epochs = 6
batch_size = 16
val_limit = 8
figure_scenes = 0
"""


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "tiny.h5"
    argv = ["--bins", str(BINS), "--train", "48", "--val", "12", "--test", "12", "--seed", "0",
            "--out", str(path), "--workers", "1", "--no-progress"]
    assert gen.main(argv) == 0
    return path


def _recipe(folder: Path, data: Path, text: str = _TWO_STAGES) -> Path:
    path = folder / "two.toml"
    path.write_text(text.format(data=data, out=folder / "out"))
    return path


def _run(path: Path, *argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "arm_idp.experiments", "run", str(path),
                             "--heartbeat", "0", *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_stages_run_in_order_resume_after_a_kill_and_an_edit_is_refused(data, tmp_path):
    path = _recipe(tmp_path, data)
    grid = lab_grid.load(path)
    base, tune = grid.runs
    assert grid.kind == "recipe" and grid.final == ("tune-s0",)
    assert tune.after == ("base-s0",)
    assert tune.argv[tune.argv.index("--init-planner") + 1] == str(tmp_path / "out/base-s0")
    proc = _run(path, "--jobs", "2")  # two slots, yet stage 2 waits for stage 1
    metrics = tune.out / "metrics.jsonl"
    while proc.poll() is None and not (metrics.is_file() and metrics.read_text().count("\n")):
        time.sleep(0.05)
    assert runs.current_test(base.out)["epochs_done"] == 2  # stage 1 finished before it started
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 143 and "stopped train tune-s0 by a signal" in out, (out, err)
    assert lab_state.run_state(base) == "finished"
    assert lab_state.run_state(tune) == "partial"
    base_mtime = (base.out / "best.pt").stat().st_mtime_ns
    proc = _run(path)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, (out, err)
    assert "1 finished before" in out and "start train tune-s0 (resume)" in out
    assert "base-s0" not in out.split("finished before")[1].split("summary")[0]
    assert (base.out / "best.pt").stat().st_mtime_ns == base_mtime  # stage 1 not retrained
    assert lab_state.run_state(tune) == "finished"
    saved = json.loads((tune.out / runs.CONFIG_FILE).read_text())["train"]
    assert Path(saved["init_planner"]) == base.out and saved["seed"] == 0
    # the last stage alone is executed in MuJoCo
    assert list(tune.out.glob("eval-*executed2.json")) and not list(base.out.glob("eval-*"))
    # the record publish copies: recipe, stage, seed, the chain of commands in order
    record = json.loads(recipes.record_of(tune.out).read_text())
    assert record["recipes"] == [str(path)] and record["stage"] == "tune"
    assert [c["run"] for c in record["chain"]] == ["base-s0", "tune-s0"]
    assert record["chain"][1]["command"][3:] == list(tune.argv)
    published = tmp_path / "pub"
    assert experiments.main(["publish", str(tune.out), "--to", str(published)]) == 0
    assert json.loads((published / "tune-s0" / recipes.RECIPE_FILE).read_text()) == record
    # the whole recipe collected and published: its one recipe under OUT/recipes names it
    assert experiments.main(["collect", str(tmp_path / "out")]) == 0
    table = (tmp_path / "out" / "results.md").read_text().split("## By planner")[1]
    base_success = 100 * runs.current_test(base.out)["success"]
    assert f"| id-vin (base) | {base_success:.2f} ({base_success:.2f}) |" in table  # 2 stages
    whole = tmp_path / "pub-recipe"
    assert experiments.main(["publish", str(tmp_path / "out"), "--to", str(whole)]) == 0
    assert (whole / lab_grid.RECIPE_TABLE).read_text() == path.read_text()
    assert sorted(p.name for p in (whole / lab_grid.RUNS_FOLDER).iterdir()) == [
        "base-s0", "tune-s0"]
    readme = report.grid_table(whole, {"cspace-8": {"id-vin (base)": "12.34"}})
    assert f"| id-vin (base) | {base_success:.2f} | 12.34 |" in readme
    elsewhere = {"id-convgppn": {"cspace-8": [99.0, 97.0]}}  # headline.toml's [grid] rows
    readme = report.grid_table(whole, {}, elsewhere).splitlines()
    assert readme[-1] == f"| id-convgppn | 98.00 ± {2 ** 0.5:.2f} |"
    # an edited stage that already ran: refused in one line naming the recipe, stage and value
    path.write_text(path.read_text().replace("lr = 5e-4", "lr = 2e-4"))
    proc = _run(path)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and out == "", (out, err)
    assert len(err.strip().splitlines()) == 1
    assert str(path) in err and "stage tune" in err and "--lr 0.0005 -> 0.0002" in err, err


def test_a_failed_stage_blocks_the_stages_after_it(data, tmp_path):
    path = _recipe(tmp_path, data)
    grid = lab_grid.load(path)
    base = grid.runs[0]
    log = base.out.parent / "logs" / f"{base.name}.train.log"
    log.parent.mkdir(parents=True)
    log.write_text("error: made up\n")
    (log.parent / (log.name + ".failed")).write_text(json.dumps({"rc": 1, "error": "made up"}))
    proc = _run(path)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, (out, err)
    assert "tune-s0: not run, blocked by base-s0 (failed)" in out, out
    assert not grid.runs[1].out.exists()


@pytest.mark.parametrize("edit, pattern", [
    (lambda t: "mystery = 1\n" + t, r"unknown key\(s\) \['mystery'\]"),
    (lambda t: t.replace('init_planner = "base"', 'init_planner = "bsae"'),
     r"stage tune: init_planner = 'bsae' names no stage of the recipe \(its stages: base, tune\)"),
    (lambda t: t.replace("[stage.base]", '[stage.base]\ninit_planner = "tune"'),
     r"stage base: init_planner = 'tune' names a stage that does not run before it .*no cycles"),
    (lambda t: t.replace("[stage.tune]\n", "[stage.tune]\nseed = 3\n"),
     r"stage tune: seed is set by the recipe itself"),
    (lambda t: t.replace("lr = 5e-4", "lr = -1.0"), r"stage tune: .*--lr"),
    (lambda t: t.replace("lr = 5e-4", "lrr = 5e-4"),
     r"\[stage.tune\]: unknown train flag 'lrr' \(did you mean 'lr'\?\)"),
    (lambda t: t.replace("[stage.tune]\ninit_planner = \"base\"\nbins = 8",
                         "[stage.tune]\ninit_planner = \"base\"\nbins = 36"),
     r"stage tune: bins = 36 is not in .*tiny.h5 \(it holds \[8\]\)"),
    (lambda t: t.replace("k = 4", "k = 0"), r"stage tune: k must be an integer >= 1, got 0"),
    (lambda t: t.replace('[stage.tune]\ninit_planner = "base"\nbins = 8\nplanner = "id-vin"',
                         '[stage.tune]\ninit_planner = "base"\nbins = 8\nplanner = "convgppn"'),
     r"stage tune: planner 'convgppn' cannot start from stage base's 'id-vin' planner \(choose "
     r"'vin' or 'id-vin', or drop planner\)"),
    (lambda t: t.replace('data = "{data}"', 'data = "{data}.nope"'),
     r"stage base: .*nope"),
    (lambda t: t.replace("executed = 2", 'executed = 2\nstages = ["tnue"]'),
     r"\[evaluate\] stages: 'tnue' is no stage of the recipe \(its stages: base, tune\)"),
    (lambda t: t.replace("executed = 2", "executed = 2\nbins = [144]"),
     r"\[evaluate\] bins \[144\] are not in .*tiny.h5 \(it holds \[8\]; gen --bins 8 144"),
    (lambda t: t.replace("executed = 2", 'executed = 2\ndata = "other.h5"'),
     r"\[evaluate\] data = \"FILE.h5\" names the file of \[evaluate\] bins"),
    (lambda t: t.replace("executed = 2", 'executed = 2\nmapper_from = {{ 8 = "no/such/run" }}'),
     r"\[evaluate\] mapper_from no/such/run holds no best.pt"),
    (lambda t: t.replace("executed = 2", 'executed = 2\nmapper_from = {{ eight = "r" }}'),
     r"\[evaluate\] mapper_from maps bins to a workspace run"),
])
def test_a_bad_recipe_is_one_line_and_writes_nothing(edit, pattern, data, tmp_path, capsys):
    path = _recipe(tmp_path, data, edit(_TWO_STAGES))
    with pytest.raises(SystemExit) as e:
        experiments.main(["run", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1, err
    assert str(path) in err[0] and re.search(pattern, err[0]), err[0]
    assert not (tmp_path / "out").exists()


def test_a_bad_recipe_is_one_line_from_the_command_line_too(data, tmp_path):
    """As a user types it (`python -m arm_idp.experiments`, the module run as __main__ while
    the library imports its GridError by name): the same one line and exit 2, no traceback."""
    path = _recipe(tmp_path, data, _TWO_STAGES.replace("lr = 5e-4", "lrr = 5e-4"))
    proc = _run(path)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and len(err.strip().splitlines()) == 1, err
    assert "unknown train flag 'lrr'" in err and not (tmp_path / "out").exists()


def test_evaluate_stages_other_bins_from_their_file_and_behind_a_mapper(data, tmp_path,
                                                                         capsys):
    """[evaluate] stages: every named stage of every seed is evaluated, not only the last;
    bins with data: the other resolutions from that file; mapper_from: a C-space stage at those
    bins also plans behind that workspace run's mapper (evaluate --mapper-from, executed too,
    with mj_step dynamics as the grid asks)."""
    fresh = tmp_path / "fresh-16.h5"
    assert gen.main(["--bins", "16", "--train", "0", "--val", "0", "--test", "4", "--seed", "5",
                     "--out", str(fresh), "--workers", "1", "--no-progress"]) == 0
    mapper = tmp_path / "ws"
    mapper.mkdir()
    (mapper / "best.pt").write_bytes(b"")  # run checks that it exists; evaluate reads it
    evaluate = (f'executed = 2\ndynamic = true\nstages = ["base", "tune"]\nbins = [16]\n'
                f'data = "{fresh}"\nmapper_from = {{{{ 8 = "{mapper}" }}}}')
    text = _TWO_STAGES.replace("executed = 2", evaluate)
    path = _recipe(tmp_path, data, text)
    grid = lab_grid.load(path)
    assert grid.final == ("base-s0", "tune-s0")
    assert grid.eval_data == str(fresh) and grid.mapper_from == ((8, str(mapper)),)
    assert experiments.main(["run", str(path), "--print-commands"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "arm_idp.evaluate" in ln]
    out = tmp_path / "out"
    for run, k in (("base-s0", 3), ("tune-s0", 8)):  # the K each ends with (final_k)
        mine = [ln.split(f"--run {out / run} ")[1] for ln in lines if f"--run {out / run} " in ln]
        assert mine == ["--executed 2 --dynamic --threads 1 --no-progress",
                        f"--k {k} --threads 1 --no-progress",  # its own bins, at its K
                        f"--k {2 * k} --bins 16 --data {fresh} --threads 1 --no-progress",
                        f"--mapper-from {mapper} --threads 1 --no-progress --executed 2 "
                        "--dynamic"], mine
    assert len(lines) == 8


def test_a_stage_without_planner_trains_its_init_planners(data, tmp_path):
    """As train does: a stage that names no planner keeps the one of the stage it starts from
    (its row in the tables is that planner's)."""
    text = _TWO_STAGES.replace('[stage.tune]\ninit_planner = "base"\nbins = 8\nplanner = "id-vin"',
                               '[stage.tune]\ninit_planner = "base"\nbins = 8')
    assert [s.planner for s in lab_grid.load(_recipe(tmp_path, data, text)).runs] == [
        "id-vin", "id-vin"]


def test_the_planner_table_groups_seeds_by_planner_and_column():
    """by_planner: each planner's seeds per column (cspace-N: its test %success, workspace-N:
    behind the mapper), in seed order; mean ± sample std by hand; a column without a value is a
    dash; a run without a result is left out."""
    rows = [{"task": "a-18", "planner": "vin", "bins": 18, "seed": s, "status": "finished",
             "success": v, "workspace": w} for s, v, w in ((1, 80.0, 70.0), (0, 90.0, None))]
    rows += [{"task": "b-36", "planner": "vin", "bins": 36, "seed": 0, "status": "missing"},
             {"task": "c-36", "planner": "id-vin", "bins": 36, "seed": 0, "status": "finished",
              "success": 50.0, "workspace": ""}]
    values = report.by_planner(rows)
    assert values == {"vin": {"cspace-18": [90.0, 80.0], "workspace-18": [70.0]},
                      "id-vin": {"cspace-36": [50.0]}}
    std = (2 * 5.0 ** 2) ** 0.5  # values 90 and 80: sample std
    lines = report.planner_table(values, {"cspace-18": {"vin": "89.65"}}, seeds=True)
    assert lines[0] == ("| planner | cspace-18 | paper | cspace-36 | paper | workspace-18 | "
                        "paper |")
    assert lines[2] == (f"| vin | 85.00 ± {std:.2f} (90.00, 80.00) | 89.65 | – | – | "
                        "70.00 (70.00) | – |")
    assert lines[3] == "| id-vin | – | – | 50.00 (50.00) | – | – | – |"
    assert report.planner_table(values, {})[0] == (
        "| planner | cspace-18 | cspace-36 | workspace-18 |")


def test_the_repository_recipes_load():
    """Every recipe under recipes/ parses, its stages start from earlier ones, and its flags are
    train's (the data files are not checked: they are made by gen)."""
    found = sorted(Path(__file__).parents[1].glob("recipes/*.toml"))
    assert found
    for path in found:
        grid = recipes.load_recipe(path, check_data=False)
        assert grid.runs and grid.final


def test_each_stage_is_the_command_of_the_published_run_it_names():
    """A stage with published = FOLDER trains with the flags results/FOLDER was trained with
    (its init_planner / init_mapper: the recipe's stage instead of a folder no checkout holds)."""
    from arm_idp.learn import changed_flags, runs_config_from

    root = Path(__file__).parents[1]
    compared = set()
    for path in sorted(root.glob("recipes/*.toml")):
        grid = recipes.load_recipe(path, check_data=False)
        for spec in grid.runs:
            published = grid.records[spec.name].get("published")
            if published is None or spec.seed != 0:
                continue
            saved = json.loads((root / "results" / published / runs.CONFIG_FILE).read_text())
            differ = changed_flags(runs_config_from(saved), spec.config)
            assert [d for d in differ if not d.startswith("--init-")] == [], (path, spec.name)
            compared.add(published)
    assert len(compared) == 9, compared


def test_a_k_left_to_the_init_planner_is_not_a_changed_flag():
    """A stage at other bins than its init_planner's leaves K to train, which saves the K it
    scaled: resuming the recipe must not read that as an edit, while a K the stage gives is
    compared."""
    from arm_idp.learn import TrainConfig, changed_flags

    saved = TrainConfig(data="d.h5", bins=36, k=100, init_planner="runs/a-18")
    assert changed_flags(saved, dataclasses.replace(saved, k=None)) == []
    assert changed_flags(saved, dataclasses.replace(saved, k=120)) == ["--k 100 -> 120"]
    assert changed_flags(saved, dataclasses.replace(saved, k=None, init_planner=None)) != []


@pytest.mark.parametrize("name, bins, mapper", [("default-18", 18, None), ("default-36", 36, "unet")])
def test_the_default_recipe_is_what_train_does_with_no_flags(name, bins, mapper):
    """recipes/default-18.toml spells out train's defaults (default-36.toml: `--mapper unet` on a
    36-bin file): the same config, flag for flag (the planner's widths and K by what they build,
    the stages' epochs by their count)."""
    from arm_idp.learn import TrainConfig, changed_flags, planner_kwargs
    from arm_idp.nets.planners import build_planner

    root = Path(__file__).parents[1]
    spec = recipes.load_recipe(root / f"recipes/{name}.toml", check_data=False).runs[0]
    default = TrainConfig(data=spec.config.data, bins=bins, out=spec.config.out, mapper=mapper)
    spelled = ("planner_opt", "k", "epochs", "planner_epochs")
    assert [d for d in changed_flags(default, spec.config)
            if d.split()[0].lstrip("-").replace("-", "_") not in spelled] == []
    assert default.stage_epochs() == spec.config.stage_epochs()
    assert default.planner_schedule == spec.config.planner_schedule
    built = [build_planner(c.planner, bins, **planner_kwargs(c)).config
             for c in (default, spec.config)]
    assert built[0] == built[1]
