"""tasks.dataset: atomic writer, resume, reader validation (numpy only)."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tasks.dataset import DatasetWriter, DemoDataset

CLASSES = ["tool", "target", "water"]


def _steps(rng, n_steps=3, s=4):
    out = []
    for t in range(n_steps):
        m = int(rng.integers(5, 12))
        out.append({"points": rng.standard_normal((m, 3)).astype(np.float32),
                    "classes": rng.integers(0, 3, m), "tool_pose": np.eye(4), "pivot": rng.standard_normal(3),
                    "action": rng.standard_normal(6) * 1e-3, "state": rng.standard_normal(s), "reward": float(t)})
    return out


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    w = DatasetWriter(tmp_path, "PourWater-3D", CLASSES, [0, 1, 5], {"dof": 3})
    eps = {seed: _steps(rng, n_steps=2 + seed) for seed in (3, 7)}
    for seed, steps in eps.items():
        assert w.add_episode(seed, steps)
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir()), "temp files left behind"
    ds = DemoDataset(tmp_path, task="PourWater-3D", class_names=CLASSES)
    assert ds.num_episodes == 2 and ds.seeds == [3, 7] and len(ds) == 5 + 9
    assert ds.manifest["counts"] == {"attempted": 2, "kept": 2, "failed": 0}
    assert list(ds.steps())[4:6] == [(0, 4), (1, 0)]
    for i, seed in enumerate((3, 7)):
        for t, want in enumerate(eps[seed]):
            got = ds.step(i, t)
            np.testing.assert_array_equal(got["points"], want["points"].astype(np.float32))
            np.testing.assert_array_equal(got["classes"], want["classes"])
            assert got["classes"].dtype == np.int64
            np.testing.assert_allclose(got["action"], want["action"], rtol=1e-6)   # float32 storage
            np.testing.assert_array_equal(got["action_commanded"], got["action"])
            assert got["reward"] == t


def test_dict_of_lists_and_bad_steps(tmp_path):
    rng = np.random.default_rng(1)
    steps = _steps(rng)
    as_lists = {k: [s[k] for s in steps] for k in steps[0]}
    w = DatasetWriter(tmp_path, "T", CLASSES, [0])
    w.add_episode(0, as_lists)
    np.testing.assert_array_equal(DemoDataset(tmp_path).step(0, 2)["points"], steps[2]["points"])
    bad = _steps(rng)
    bad[0]["classes"] = np.full(len(bad[0]["points"]), 5)
    with pytest.raises(ValueError, match="classes"):
        w.add_episode(1, bad)
    with pytest.raises(ValueError, match="lack"):
        w.add_episode(2, [{"points": np.zeros((2, 3))}])


def test_resume_never_duplicates(tmp_path):
    rng = np.random.default_rng(2)
    w = DatasetWriter(tmp_path, "T", CLASSES, [0, 1, 5])
    w.add_episode(0, _steps(rng))
    w.add_failure(1)
    w2 = DatasetWriter(tmp_path, "T", CLASSES, [0, 1, 5])
    assert w2.seeds_done == {0, 1}
    assert not w2.add_episode(0, _steps(rng)) and not w2.add_failure(1)
    assert w2.add_episode(2, _steps(rng))
    ds = DemoDataset(tmp_path)
    assert ds.seeds == [0, 2]
    assert ds.manifest["counts"] == {"attempted": 3, "kept": 2, "failed": 1}
    with pytest.raises(ValueError, match="class_names"):
        DatasetWriter(tmp_path, "T", ["a", "b"], [0, 1, 5])


def test_killed_writer_leaves_consistent_folder(tmp_path):
    """A writer killed mid-way (os._exit after episode 1) leaves a readable folder; resuming adds the rest."""
    code = f"""
import os, numpy as np, sys
sys.path.insert(0, {os.getcwd()!r})
from tasks.dataset import DatasetWriter
w = DatasetWriter({str(tmp_path)!r}, "T", ["tool", "x"], [0])
step = dict(points=np.zeros((3, 3)), classes=np.zeros(3, int), tool_pose=np.eye(4), pivot=np.zeros(3),
            action=np.zeros(6), state=np.zeros(1))
w.add_episode(0, [step]); os._exit(1)
"""
    subprocess.run([sys.executable, "-c", code], check=False)
    assert DemoDataset(tmp_path).num_episodes == 1
    assert "numpy" in DemoDataset(tmp_path).manifest["versions"]


def _written(tmp_path):
    DatasetWriter(tmp_path, "T", CLASSES, [0]).add_episode(0, _steps(np.random.default_rng(3)))
    return tmp_path / "manifest.json"


@pytest.mark.parametrize("expect, message", [
    ({"task": "PourWater-3D"}, "task 'T'"),
    ({"class_names": ["tool", "water"]}, "differ"),
])
def test_refuses_another_task_or_classes(tmp_path, expect, message):
    _written(tmp_path)
    with pytest.raises(ValueError, match=message):
        DemoDataset(tmp_path, **expect)


@pytest.mark.parametrize("change, message", [
    ({"format": "softgym"}, "manifest.json.*format is 'softgym'|format is 'softgym'.*manifest.json"),
    ({"format_version": 2}, "manifest.json.*format_version 2|format_version 2.*manifest.json"),
])
def test_refuses_another_format(tmp_path, change, message):
    manifest = _written(tmp_path)
    manifest.write_text(json.dumps({**json.loads(manifest.read_text()), **change}))
    with pytest.raises(ValueError, match=message):
        DemoDataset(tmp_path)


def test_refuses_a_manifest_that_is_not_json(tmp_path):
    _written(tmp_path).write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        DemoDataset(tmp_path)


def test_refuses_a_corrupt_episode_file_by_name(tmp_path):
    _written(tmp_path)
    (tmp_path / "episode_00000.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="episode_00000.npz"):
        DemoDataset(tmp_path).episode(0)


def test_refuses_a_missing_episode_file(tmp_path):
    _written(tmp_path)
    os.remove(tmp_path / "episode_00000.npz")
    with pytest.raises(ValueError, match="missing"):
        DemoDataset(tmp_path)


def test_a_missing_folder_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        DemoDataset(tmp_path / "nowhere")


def test_refuses_wrong_shapes(tmp_path):
    rng = np.random.default_rng(4)
    DatasetWriter(tmp_path, "T", CLASSES, [0]).add_episode(0, _steps(rng))
    f = tmp_path / "episode_00000.npz"
    with np.load(f) as z:
        arrays = dict(z)
    arrays["pivot"] = arrays["pivot"][:, :2]
    np.savez(f, **arrays)
    with pytest.raises(ValueError, match="'pivot' has shape"):
        DemoDataset(tmp_path).episode(0)


def _one_episode_folder(tmp_path, rng, n=2):
    w = DatasetWriter(tmp_path, "T", CLASSES, [0], {"dof": 3})
    for seed in range(n):
        w.add_episode(seed, _steps(rng))
    return tmp_path / "manifest.json", json.loads((tmp_path / "manifest.json").read_text())


def test_manifests_that_lie_are_refused_at_open(tmp_path):
    """Duplicate entries, paths out of the folder (../, absolute, sub-folders), non-integer seeds
    and empty episodes are refused when the dataset is opened, naming the manifest."""
    manifest, good = _one_episode_folder(tmp_path, np.random.default_rng(5))
    first = good["episodes"][0]
    lies = [
        ([first, first], "repeats file"),
        ([first, {**good["episodes"][1], "seed": first["seed"]}], "repeats seed"),
        ([{**first, "file": "../episode_00000.npz"}], "not a file inside the dataset folder"),
        ([{**first, "file": str(tmp_path / "episode_00000.npz")}], "not a file inside the dataset folder"),
        ([{**first, "file": "sub/episode_00000.npz"}], "not a file inside the dataset folder"),
        ([{**first, "seed": "0"}], "not an integer"),
        ([{**first, "steps": 0}], "has 0 steps"),
        ([{"file": first["file"]}], "must have 'file', 'seed' and 'steps'"),
    ]
    for episodes, pattern in lies:
        manifest.write_text(json.dumps({**good, "episodes": episodes}))
        with pytest.raises(ValueError, match=pattern) as e:
            DemoDataset(tmp_path)
        assert "manifest.json" in str(e.value)


@pytest.mark.parametrize("key,change", [
    ("state", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 1, np.nan, a)),
    ("reward", lambda a: np.full_like(a, np.inf)),
    ("action_commanded", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 0, np.nan, a)),
    ("tool_pose", lambda a: a * np.float32(1.5)),                                  # a scaled pose
    ("tool_pose", lambda a: np.concatenate([a[:, :3], a[:, 3:] + 0.1], 1)),         # not homogeneous
])
def test_episodes_that_lie_are_found_by_the_integrity_pass(tmp_path, key, change):
    """NaN or inf anywhere, a scaled or non-homogeneous tool pose: verify() (run before training)
    names the file; the untouched episode reads fine."""
    _one_episode_folder(tmp_path, np.random.default_rng(6))
    f = tmp_path / "episode_00001.npz"
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    arrays[key] = change(arrays[key])
    np.savez_compressed(f, **arrays)
    ds = DemoDataset(tmp_path)
    ds.episode(0)
    with pytest.raises(ValueError, match="episode_00001.npz") as e:
        ds.verify()
    assert key in str(e.value)


def test_continuing_a_dataset_with_another_task_config_is_refused(tmp_path):
    """A resumed generation with other task settings would mix episodes of two configs: refused,
    naming the differing keys; the manifest records the config's hash."""
    _, good = _one_episode_folder(tmp_path, np.random.default_rng(7), n=1)
    assert len(good["config_hash"]) == 16
    with pytest.raises(ValueError, match=r"another task config \(differs in \['dof'\]\)"):
        DatasetWriter(tmp_path, "T", CLASSES, [0], {"dof": 6})
    DatasetWriter(tmp_path, "T", CLASSES, [0], {"dof": 3})           # the same settings continue


def test_loaders_survive_random_and_truncated_bytes(tmp_path):
    """Fuzz (bounded: 40 inputs per loader, a few seconds): random bytes and truncations of valid
    files give a ValueError naming the file, never another exception or a crash."""
    from tasks.dataset import read_manifest

    _one_episode_folder(tmp_path, np.random.default_rng(8), n=1)
    rng = np.random.default_rng(9)
    valid = {name: (tmp_path / name).read_bytes() for name in ("manifest.json", "episode_00000.npz")}
    for name, data in valid.items():
        cases = [rng.bytes(int(rng.integers(0, 4096))) for _ in range(20)]
        cases += [data[:int(rng.integers(0, len(data)))] for _ in range(20)]
        for blob in cases:
            (tmp_path / name).write_bytes(blob)
            with pytest.raises(ValueError, match=name):
                if name == "manifest.json":
                    read_manifest(str(tmp_path))
                else:
                    DemoDataset(tmp_path).episode(0)
        (tmp_path / name).write_bytes(data)
