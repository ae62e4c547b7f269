"""tools.plot on synthetic run directories in tfn.train's format (metrics.jsonl, config.yaml)."""
import json

import numpy as np
import pytest
import yaml

from tools import plot


def write_run(path, method="toolflownet", seed=0, epochs=6, every=2, task="PourWater-3D"):
    """A run dir as tfn.train writes it: config.yaml and metrics.jsonl (train lines, eval lines)."""
    path.mkdir(parents=True)
    (path / "config.yaml").write_text(yaml.safe_dump({"task": task, "policy": {"method": method},
                                                      "train": {"seed": seed}}))
    rng = np.random.default_rng(seed)
    lines = []
    for epoch in range(1, epochs + 1):
        loss = 2.0 / epoch + 0.1 * rng.random()
        lines.append({"epoch": epoch, "kind": "train", "time_s": 1.5, "loss": loss, "main": 0.9 * loss,
                      "consistency": 0.1 * loss, "degenerate": 0.0})
        if epoch % every == 0:
            success = min(1.0, 0.15 * epoch + 0.1 * seed)
            lines.append({"epoch": epoch, "kind": "eval", "success": success, "episodes": 10,
                          "normalized_success": success / 0.9, "time_s": 3.0})
    (path / "metrics.jsonl").write_text("".join(json.dumps(x, sort_keys=True) + "\n" for x in lines))
    return str(path)


def test_plot_writes_a_png_with_content(tmp_path, capsys):
    from PIL import Image
    runs = [write_run(tmp_path / f"tfn_s{s}", seed=s) for s in range(3)]
    runs.append(write_run(tmp_path / "dv_s0", method="directvector", epochs=4))
    out = tmp_path / "plots" / "training.png"
    assert plot.main(runs + ["--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[1] > 4 * img.shape[0] / 1.2        # success + 3 loss panels side by side
    assert (img != 255).any(-1).mean() > 0.05
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50   # curves, bands, text: not a blank canvas


def test_groups_and_standard_error(tmp_path):
    runs = [write_run(tmp_path / f"s{s}", seed=s) for s in range(3)]
    groups = plot.collect(runs)
    assert list(groups) == ["toolflownet (PourWater-3D)"]
    g = groups["toolflownet (PourWater-3D)"]
    assert len(g["runs"]) == 3 and sorted(g["losses"]) == ["consistency", "loss", "main"]
    epochs, mean, err, count = plot.mean_and_stderr(g["success"])
    assert epochs.tolist() == [2, 4, 6] and count.tolist() == [3, 3, 3]
    at2 = np.array([0.3, 0.4, 0.5])
    assert mean[0] == pytest.approx(at2.mean()) and err[0] == pytest.approx(at2.std(ddof=1) / np.sqrt(3))


def test_normalized_and_single_run_default_output(tmp_path, capsys):
    run = write_run(tmp_path / "one")
    assert plot.main([run, "--normalized"]) == 0
    assert (tmp_path / "one" / "training.png").is_file()


@pytest.mark.parametrize("metrics, message", [
    (None, "no such run directory"),
    ("absent", "metrics.jsonl: missing"),
    ("", "has not finished an epoch"),
    ("{broken\n", "metrics.jsonl:1: not a JSON line"),
])
def test_a_bad_run_directory_is_a_usage_error_that_says_why(tmp_path, capsys, metrics, message):
    run = tmp_path / "run"
    if metrics is not None:
        run.mkdir()
        if metrics != "absent":
            (run / "metrics.jsonl").write_text(metrics)
    with pytest.raises(SystemExit) as e:
        plot.main([str(run)])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_an_unsupported_output_format_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        plot.main([write_run(tmp_path / "ok"), "--out", str(tmp_path / "plot.pdf")])
    assert e.value.code == 2 and ".png" in capsys.readouterr().err


def test_run_without_evaluations_still_plots_losses(tmp_path):
    run = tmp_path / "noeval"
    run.mkdir()
    (run / "metrics.jsonl").write_text(json.dumps({"epoch": 1, "kind": "train", "time_s": 1.0, "loss": 0.5}) + "\n")
    out = tmp_path / "p.png"
    assert plot.plot([str(run)], str(out)) == str(out) and out.stat().st_size > 5000
