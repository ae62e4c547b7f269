"""tfn.trace: a policy's closed-loop episodes beside the demonstrator's, on the fake task."""
import json

import numpy as np
import pytest

from tfn import trace

import test_tfn_fake_env

EVAL_SEED = 5


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    """An untrained fake-task checkpoint whose held-out evaluation seeds start at EVAL_SEED."""
    return test_tfn_fake_env.untrained_checkpoint(tmp_path_factory.mktemp("trace") / "fake.pt", EVAL_SEED)


def test_rotation_from_recovers_a_turn_about_z():
    start = test_tfn_fake_env.rot_z(0.3)
    assert trace.rotation_from(start, test_tfn_fake_env.rot_z(0.3 + 2.5)) == pytest.approx([0, 0, 2.5], abs=1e-9)


def test_steps_follow_the_executed_actions_and_the_summary_reads_them(ckpt, tmp_path):
    """The fake env moves its pivot by the executed translation and turns by the executed rz, so
    the recorded pivots and rotations must be the running sums of the executed actions."""
    out = tmp_path / "steps.jsonl"
    result = trace.trace(ckpt, episodes=2, out=str(out))
    assert [row["seed"] for row in result["episodes"]] == [EVAL_SEED, EVAL_SEED + 1]
    steps = [json.loads(line) for line in out.read_text().splitlines()]
    env = test_tfn_fake_env.make("FakePlace-3D")
    for row in result["episodes"]:
        for who in ("policy", "demonstrator"):
            records = [s for s in steps if s["seed"] == row["seed"] and s["who"] == who]
            assert [s["step"] for s in records] == list(range(1, env.horizon + 1))
            env.reset(seed=row["seed"])
            executed = np.array([s["executed"] for s in records])
            pivots = np.array([s["pivot"] for s in records])
            assert pivots[:, :2] == pytest.approx(env.pivot[:2] + np.cumsum(executed[:, :2], 0), abs=1e-6)
            turn = np.cumsum(executed[:, 5])
            assert np.array([s["rotation"] for s in records]) == pytest.approx(
                np.stack([0 * turn, 0 * turn, turn], 1), abs=1e-5)
            summary = row[who]
            assert summary == trace.summarize(records)
            assert summary["max_rotation_deg"] == pytest.approx(np.degrees(np.abs(turn).max()), abs=1e-3)
            assert summary["pivot_max"] == pytest.approx(pivots.max(0).tolist())
            assert summary["return"] == pytest.approx(sum(s["reward"] for s in records))
        assert row["demonstrator"]["success"]      # the fake demonstrator reaches its goal
        gap = np.subtract(row["policy"]["final_pivot"], row["demonstrator"]["final_pivot"])
        assert row["final_pivot_gap_m"] == pytest.approx(float(np.linalg.norm(gap)))
    assert result["success"]["demonstrator"] == 1.0


def test_onset_is_the_first_step_past_the_threshold():
    records = [{"step": k + 1, "pivot": [0, 0, 0], "rotation": [0, 0, np.radians(a)], "reward": 0.0,
                "success": False} for k, a in enumerate([0, 4, 9.9, 10.5, 30, 8])]
    s = trace.summarize(records)
    assert s["rotation_onset_step"] == 4 and s["max_rotation_deg"] == pytest.approx(30)
    assert trace.summarize(records[:3])["rotation_onset_step"] is None
    with pytest.raises(ValueError, match="no steps"):
        trace.summarize([])


def test_cli_prints_a_row_per_episode_and_refuses_bad_input(ckpt, capsys, tmp_path):
    assert trace.main(["--checkpoint", ckpt, "--episodes", "1", "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert sum(line.split()[0] == str(EVAL_SEED) for line in lines[2:-1]) == 2
    assert json.loads(lines[-1])["episodes"][0]["seed"] == EVAL_SEED
    with pytest.raises(SystemExit):
        trace.main(["--checkpoint", ckpt, "--episodes", "0"])
    assert "at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        trace.main(["--checkpoint", str(tmp_path / "missing.pt")])
    assert "missing.pt" in capsys.readouterr().err


def test_an_env_without_a_demonstrator_is_refused(ckpt, monkeypatch):
    monkeypatch.setattr(test_tfn_fake_env.FakePlaceEnv, "demonstrator", None)
    with pytest.raises(ValueError, match="FakePlaceEnv has no demonstrator"):
        trace.trace(ckpt, episodes=1)
