"""tfn.stats / tfn.table: the paper's statistic over seeds and the Table 1 layout."""
import json
import math

import numpy as np
import pytest

from tfn import stats, table


def _summary(task, run_dir, method, seed, successes, demo=0.8, episodes=25, protocol="cpu"):
    return {"task": task, "method": method, "protocol": protocol, "train_seed": seed, "run_dir": run_dir,
            "demonstrator_success": demo,
            "evaluations": [{"epoch": 5 * (i + 1), "success": s, "episodes": episodes} for i, s in enumerate(successes)]}


def test_the_statistic_is_the_best_epoch_of_the_mean_curve():
    """Seeds 0.2/0.6/0.4, 0.4/0.4/0.8, 0.6/0.8/0.6 per epoch: mean curve 0.4, 0.6, 0.6; the first
    best epoch is 10 (not each seed's own best), its standard error over seeds is that of
    0.6, 0.4, 0.8, and everything is divided by the demonstrator's 0.8."""
    runs = [_summary("T", f"r/seed_{k}", "m", k, s) for k, s in
            enumerate([[0.2, 0.6, 0.4], [0.4, 0.4, 0.8], [0.6, 0.8, 0.6]])]
    out = stats.protocol_statistic(runs)
    assert out["eval_epochs"] == [5, 10, 15] and out["best_epoch"] == 10
    np.testing.assert_allclose(out["success_curve"], [0.4, 0.6, 0.6])
    assert out["best_success"] == pytest.approx(0.6)
    assert out["best_success_stderr"] == pytest.approx(np.std([0.6, 0.4, 0.8], ddof=1) / math.sqrt(3))
    assert out["normalized_success"] == pytest.approx(0.75)
    assert out["stderr"] == pytest.approx(out["best_success_stderr"] / 0.8)
    assert out["mean_over_epochs"] == pytest.approx(np.mean([0.4, 0.6, 0.6]) / 0.8)


@pytest.mark.parametrize("runs, message", [
    ([], "at least one run"),
    ([_summary("T", "a", "m", 0, [0.5]), {**_summary("T", "b", "m", 1, [0.5]), "evaluations": [{"epoch": 7, "success": 1}]}],
     "no evaluation epoch in common"),
    ([_summary("T", "a", "m", 0, [0.5]), _summary("T", "b", "m", 1, [0.5], demo=0.6)], "different demonstrator"),
])
def test_runs_that_cannot_be_combined_are_refused(runs, message):
    with pytest.raises(ValueError, match=message):
        stats.protocol_statistic(runs)


def test_table_groups_cells_by_task_row_and_protocol(tmp_path, capsys):
    for task, tag in (("PourWater-3D", "pour3d"), ("PourWater-6D", "pour6d")):
        for method, base in (("toolflownet", 0.6), ("toolflownet-noskip", 0.2), ("directvector", 0.4)):
            for seed in range(2):
                d = tmp_path / f"{tag}_{method}_cpu" / f"seed_{seed}"
                d.mkdir(parents=True)
                s = _summary(task, str(d), method.split("-")[0], seed, [base, base + 0.1 * seed])
                (d / "summary.json").write_text(json.dumps(s))
    assert table.main([str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    cells = json.loads((tmp_path / "out" / "table.json").read_text())
    assert len(cells) == 6
    for cell in cells:
        assert set(cell) >= {"task", "method", "protocol", "seeds", "episodes", "normalized_success", "stderr",
                             "mean_over_epochs"} and cell["seeds"] == [0, 1] and cell["episodes"] == 25
    tfn = next(c for c in cells if c["method"] == "toolflownet" and c["task"] == "PourWater-3D")
    assert tfn["normalized_success"] == pytest.approx(0.65 / 0.8)      # epoch 10: mean of 0.6 and 0.7
    md = (tmp_path / "out" / "table.md").read_text()
    assert "| toolflownet-noskip |" in md and "PourWater-6D" in md


def test_table_of_an_empty_folder_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        table.main([str(tmp_path)])
    assert e.value.code == 2 and "no run summaries" in capsys.readouterr().err


def test_one_seed_has_no_standard_error():
    out = stats.protocol_statistic([_summary("T", "a", "m", 0, [0.2, 0.6])])
    assert out["stderr"] is None and out["stderr_curve"] is None and out["normalized_success"] == pytest.approx(0.75)


def test_the_table_has_the_papers_layout_and_plots(tmp_path, capsys):
    """Columns ScoopBall-4D, ScoopBall-6D, PourWater-3D, PourWater-6D, average; rows in Table 1's
    order whatever the file order; a cell not run is '-', not invented; a row's average says over
    how many tasks it is; summary files can be named directly."""
    paths = []
    for tag, task, method, s in (("a", "PourWater-3D", "toolflownet", 0.6),
                                 ("b", "PourWater-3D", "directvector", 0.3), ("c", "ScoopBall-4D", "toolflownet", 0.8)):
        path = tmp_path / f"{tag}_summary.json"
        path.write_text(json.dumps(_summary(task, f"/elsewhere/{tag}", method, 0, [s / 2, s], demo=1.0, episodes=10)))
        paths.append(str(path))
    assert table.main(paths + ["--out", str(tmp_path / "out"), "--name", "table1_cpu"]) == 0
    md = (tmp_path / "out" / "table1_cpu.md").read_text().splitlines()
    header = next(line for line in md if line.startswith("| method"))
    assert header == "| method | row | ScoopBall-4D | ScoopBall-6D | PourWater-3D | PourWater-6D | average |"
    rows = [line for line in md if line.startswith("| directvector") or line.startswith("| toolflownet")][:2]
    assert rows[0] == ("| directvector | PCL Direct Vector (MSE) | - | - | 0.300 (1 seed, 10 ep.) | - "
                       "| 0.300 (1 of 4 tasks) |")
    assert rows[1].startswith("| toolflownet | ToolFlowNet (PM + consistency) | 0.800 (1 seed, 10 ep.) | - | 0.600")
    assert rows[1].endswith("| 0.700 (2 of 4 tasks) |")
    cells = json.loads((tmp_path / "out" / "table1_cpu.json").read_text())
    assert sorted((c["task"], c["method"]) for c in cells) == [
        ("PourWater-3D", "directvector"), ("PourWater-3D", "toolflownet"), ("ScoopBall-4D", "toolflownet")]
    for name in ("table1_cpu_curves.png", "table1_cpu_bars.png"):
        assert (tmp_path / "out" / name).stat().st_size > 5000


def test_seeds_of_different_recipes_are_not_mixed(tmp_path, capsys):
    """Two seeds of one cell whose run directories hold configs that differ beyond seed and folder."""
    for seed, epochs in ((0, 20), (1, 40)):
        d = tmp_path / "pour3d_toolflownet_cpu" / f"seed_{seed}"
        d.mkdir(parents=True)
        (d / "summary.json").write_text(json.dumps(_summary("PourWater-3D", str(d), "toolflownet", seed, [0.5])))
        (d / "config.yaml").write_text(f"run_dir: {d}\ntrain:\n  seed: {seed}\n  epochs: {epochs}\n")
    with pytest.raises(SystemExit):
        table.main([str(tmp_path)])
    assert "different recipes (differ in ['train.epochs'])" in capsys.readouterr().err


def _seed_run(root, seed, asked, resolved, cpu):
    d = root / "pour3d_toolflownet_cpu" / f"seed_{seed}"
    d.mkdir(parents=True)
    summary = {**_summary("PourWater-3D", str(d), "toolflownet", seed, [0.5]), "precision": resolved, "cpu": cpu}
    (d / "summary.json").write_text(json.dumps(summary))
    (d / "config.yaml").write_text(f"run_dir: {d}\ntrain:\n  seed: {seed}\npolicy:\n  precision: {asked}\n")


def test_seeds_are_matched_by_the_precision_they_resolved(tmp_path, capsys):
    """`auto` resolved to fp32 on one CPU and `fp32` asked for on another make one cell, which
    records both CPUs; `auto` resolved to bf16 beside them is another recipe, refused."""
    _seed_run(tmp_path, 0, "auto", "fp32", "AMD EPYC")
    _seed_run(tmp_path, 1, "fp32", "fp32", "Intel(R) Xeon(R) Processor")
    (cell,) = table.table_cells(table.find_runs(str(tmp_path)))
    assert cell["seeds"] == [0, 1] and cell["precision"] == "fp32"
    assert cell["cpus"] == ["AMD EPYC", "Intel(R) Xeon(R) Processor"]
    _seed_run(tmp_path, 2, "auto", "bf16", "Intel(R) Xeon(R) Processor")
    with pytest.raises(SystemExit):
        table.main([str(tmp_path)])
    assert "differ in ['policy.precision']" in capsys.readouterr().err


def test_a_full_rows_average_has_the_standard_error_of_a_mean_of_independent_cells(tmp_path, capsys):
    """Four tasks of two seeds each: the average carries sqrt(sum of the cells' squared standard
    errors) / 4; a row missing a seed somewhere (one cell without a standard error) shows none."""
    pairs = {"ScoopBall-4D": (0.2, 0.6), "ScoopBall-6D": (0.0, 0.2), "PourWater-3D": (0.6, 0.8), "PourWater-6D": (0.4, 0.4)}
    for task, successes in pairs.items():
        for seed, s in enumerate(successes):
            d = tmp_path / f"{task.lower()}_toolflownet_cpu" / f"seed_{seed}"
            d.mkdir(parents=True)
            (d / "summary.json").write_text(json.dumps(_summary(task, str(d), "toolflownet", seed, [s], demo=1.0)))
        d = tmp_path / f"{task.lower()}_directvector_cpu" / "seed_0"
        d.mkdir(parents=True)
        (d / "summary.json").write_text(json.dumps(_summary(task, str(d), "directvector", 0, [0.1], demo=1.0)))
    assert table.main([str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    md = (tmp_path / "out" / "table.md").read_text().splitlines()
    tfn_row = next(line for line in md if line.startswith("| toolflownet"))
    ses = [np.std(p, ddof=1) / math.sqrt(2) for p in pairs.values()]        # 0.2, 0.1, 0.1, 0
    expected = math.sqrt(sum(e * e for e in ses)) / 4
    mean = np.mean([np.mean(p) for p in pairs.values()])
    assert tfn_row.endswith(f"| {mean:.3f} ± {expected:.3f} |") and expected == pytest.approx(0.0612, abs=1e-4)
    dv_row = next(line for line in md if line.startswith("| directvector"))
    assert dv_row.endswith("| 0.100 |")
    over_epochs = [line for line in md if line.startswith("| toolflownet")][1]
    assert "±" not in over_epochs.split("|")[-2]


def test_a_key_added_after_a_run_counts_at_its_default(tmp_path, capsys):
    """A seed whose config predates an option (no `train.resample_points`) and one that records it
    at its default are one recipe; one that records it switched on is another."""
    for seed, extra in ((0, ""), (1, "  resample_points: false\n")):
        d = tmp_path / "pour3d_toolflownet_cpu" / f"seed_{seed}"
        d.mkdir(parents=True)
        (d / "summary.json").write_text(json.dumps(_summary("PourWater-3D", str(d), "toolflownet", seed, [0.5])))
        (d / "config.yaml").write_text(f"run_dir: {d}\ntrain:\n  seed: {seed}\n{extra}")
    (cell,) = table.table_cells(table.find_runs(str(tmp_path)))
    assert cell["seeds"] == [0, 1]
    (tmp_path / "pour3d_toolflownet_cpu" / "seed_1" / "config.yaml").write_text(
        "train:\n  seed: 1\n  resample_points: true\n")
    with pytest.raises(SystemExit):
        table.main([str(tmp_path)])
    assert "differ in ['train.resample_points']" in capsys.readouterr().err


def test_a_row_with_no_normalizable_cell_averages_to_a_dash(tmp_path, capsys):
    """A demonstrator that never succeeds leaves nothing to normalize by: the cell and the row's
    average are '-', with no task count invented beside it."""
    path = tmp_path / "summary.json"
    path.write_text(json.dumps(_summary("PourWater-3D", "/elsewhere/a", "toolflownet", 0, [0.5], demo=0.0)))
    assert table.main([str(path), "--out", str(tmp_path / "out")]) == 0
    rows = [line for line in (tmp_path / "out" / "table.md").read_text().splitlines()
            if line.startswith("| toolflownet")]
    assert rows and all(row.endswith("| - | - | - | - | - |") for row in rows)
