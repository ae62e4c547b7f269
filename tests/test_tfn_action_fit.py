"""tfn.action_fit: per-dimension fit of a policy's actions to the demonstrator's, on the fake task."""
import json

import numpy as np
import pytest
import torch

from tasks.dataset import DemoDataset
from tfn import action_fit, checkpoint

import test_tfn_fake_env
from test_tfn_fake_env import ACTION_DIMS

EVAL_SEED = 3


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """An untrained fake-task checkpoint (eval seeds from EVAL_SEED) and a dataset of those seeds."""
    root = tmp_path_factory.mktemp("fit")
    ckpt = test_tfn_fake_env.untrained_checkpoint(root / "fake.pt", EVAL_SEED)
    data = test_tfn_fake_env.generate("FakePlace-3D", 2, str(root / "data"), EVAL_SEED)
    return ckpt, data


def test_statistics_name_a_hedging_policy():
    label = np.random.default_rng(0).normal(size=(200, 3))
    pred = np.stack([label[:, 0], 0.5 * label[:, 1], np.full(200, 0.2)], 1)
    s = action_fit.fit_statistics(pred, label, ["dx", "dy", "rz"])
    assert s["dx"]["err_rms"] == 0 and s["dx"]["corr"] == pytest.approx(1) and s["dx"]["gain"] == pytest.approx(1)
    assert s["dy"]["gain"] == pytest.approx(0.5) and s["dy"]["corr"] == pytest.approx(1)
    assert s["dy"]["err_rms"] == pytest.approx(0.5 * s["dy"]["label_rms"])
    assert s["rz"]["corr"] is None and s["rz"]["gain"] == pytest.approx(0, abs=1e-12)
    assert s["rz"]["pred_rms"] == pytest.approx(0.2)
    with pytest.raises(ValueError, match="same non-empty"):
        action_fit.fit_statistics(pred[:, :2], label, ["dx", "dy"])


def test_dataset_window_labels_are_the_recorded_actions(run):
    ckpt, data = run
    out = action_fit.action_fit(ckpt, data=data, steps="2:10")
    demos = DemoDataset(data)
    labels = np.concatenate([demos.episode(i)["action"][2:10] for i in range(demos.num_episodes)])[:, ACTION_DIMS]
    assert out["samples"] == len(labels) == 16 and out["steps_window"] == [2, 10]
    assert list(out["dims"]) == ["dx", "dy", "rz"]
    for j, name in enumerate(out["dims"]):
        assert out["dims"][name]["label_rms"] == pytest.approx(np.sqrt(np.mean(labels[:, j] ** 2)), rel=1e-6)


def test_rollouts_ask_the_policy_on_the_states_the_demonstrator_visits(run):
    """Held-out rollouts from the run's evaluation seeds see the states a dataset of the same seeds
    recorded: the same labels, the same predictions, the same figures."""
    ckpt, data = run
    from_rollouts = action_fit.action_fit(ckpt, rollouts=2, steps=":12")
    from_data = action_fit.action_fit(ckpt, data=data, steps=":12")
    assert from_rollouts["source"] == {"rollouts_seeds": [EVAL_SEED, EVAL_SEED + 1]}
    assert from_rollouts["samples"] == from_data["samples"] == 24
    for name, s in from_data["dims"].items():
        for key, v in s.items():
            got = from_rollouts["dims"][name][key]
            if v is None:   # a constant column (an untrained net in bf16 can predict one): no corr
                assert got is None, (name, key, got)
            else:
                assert got == pytest.approx(v, rel=1e-5, abs=1e-9), (name, key)


def test_commanded_labels_come_from_the_demonstrator(run, tmp_path):
    ckpt, data = run
    payload = checkpoint.load_raw(ckpt)
    payload["config"]["train"]["action_labels"] = "commanded"
    torch.save(payload, tmp_path / "commanded.pt")
    out = action_fit.action_fit(str(tmp_path / "commanded.pt"), data=data)
    demos = DemoDataset(data)
    labels = np.concatenate([demos.episode(i)["action_commanded"] for i in range(2)])[:, ACTION_DIMS]
    assert out["labels"] == "commanded"
    assert out["dims"]["rz"]["label_rms"] == pytest.approx(np.sqrt(np.mean(labels[:, 2] ** 2)), rel=1e-6)


@pytest.mark.parametrize("args, message", [
    ({}, "pass one source"),
    ({"data": "D", "rollouts": 2}, "pass one source"),
    ({"rollouts": 0}, "at least 1"),
    ({"rollouts": 1, "steps": "5"}, "must look like A:B"),
    ({"rollouts": 1, "steps": "9:3"}, "0 <= A < B"),
    ({"rollouts": 1, "steps": "400:"}, "no steps in the window"),
    ({"data": "D", "episodes": 3}, "has 2 episodes, --episodes asks for 3"),
])
def test_bad_arguments_say_what_to_pass(run, args, message):
    ckpt, data = run
    args = {k: (data if v == "D" else v) for k, v in args.items()}
    with pytest.raises(ValueError, match=message):
        action_fit.action_fit(ckpt, **args)


def test_dataset_of_another_task_is_refused(run, tmp_path):
    ckpt, data = run
    payload = checkpoint.load_raw(ckpt)
    payload["task"] = payload["config"]["task"] = "Other-3D"
    torch.save(payload, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="a dataset of task 'FakePlace-3D'"):
        action_fit.action_fit(str(tmp_path / "other.pt"), data=data)


def test_command_line_prints_a_table_and_json(run, capsys, tmp_path):
    ckpt, data = run
    assert action_fit.main(["--checkpoint", ckpt, "--data", data, "--episodes", "1", "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("directvector on FakePlace-3D: 25 steps")
    assert lines[2].split()[0] == "dx" and json.loads(lines[-1])["samples"] == 25
    with pytest.raises(SystemExit) as exit_info:
        action_fit.main(["--checkpoint", str(tmp_path / "none.pt"), "--rollouts", "1"])
    assert exit_info.value.code == 2 and "no checkpoint here" in capsys.readouterr().err


def test_a_label_held_at_zero_is_constant_despite_rounding():
    label = np.zeros((50, 1)) + np.random.default_rng(1).normal(scale=1e-18, size=(50, 1))
    s = action_fit.fit_statistics(np.random.default_rng(2).normal(size=(50, 1)), label, ["rx"])["rx"]
    assert s["corr"] is None and s["gain"] is None and s["label_rms"] < 1e-17
