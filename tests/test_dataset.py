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


# --- camera images (observation.images: true) ---------------------------------------------------
SIDE = (6, 8)   # (height, width) of the test images


def _image_steps(rng, n_steps=3):
    steps = _steps(rng, n_steps)
    for s in steps:
        s.update(rgb=rng.integers(0, 256, SIDE + (3,)).astype(np.uint8),
                 depth=np.where(rng.uniform(size=SIDE) < 0.2, 0.0, rng.uniform(0.5, 9.0, SIDE)).astype(np.float32),
                 seg_class=rng.integers(-1, 3, SIDE).astype(np.int64))
    return steps


def test_images_round_trip(tmp_path):
    """RGB and classes come back exactly, depth within half a millimetre (uint16 mm storage), the
    background depth 0 stays 0; the manifest records the size and unit; a dataset without images
    has no image fields."""
    from tasks.dataset import DEPTH_UNIT_M

    rng = np.random.default_rng(20)
    steps = _image_steps(rng)
    w = DatasetWriter(tmp_path, "T", CLASSES, [0], images=SIDE)
    assert w.add_episode(4, steps)
    ds = DemoDataset(tmp_path)
    assert ds.image_size == SIDE
    assert ds.manifest["images"] == {"height": 6, "width": 8, "depth_unit_m": DEPTH_UNIT_M}
    ep = ds.episode(0)
    assert ep["depth_mm"].dtype == np.uint16 and ep["rgb"].dtype == np.uint8 and ep["seg_class"].dtype == np.int8
    for t, want in enumerate(steps):
        got = ds.step(0, t)
        np.testing.assert_array_equal(got["rgb"], want["rgb"])
        np.testing.assert_array_equal(got["seg_class"], want["seg_class"])
        assert got["depth"].dtype == np.float32
        np.testing.assert_allclose(got["depth"], want["depth"], atol=0.5e-3 + 1e-6, rtol=0)
        assert np.array_equal(got["depth"] == 0, want["depth"] == 0)
    plain = tmp_path / "plain"
    DatasetWriter(plain, "T", CLASSES, [0]).add_episode(0, _steps(rng))
    assert DemoDataset(plain).image_size is None and "rgb" not in DemoDataset(plain).step(0, 0)


def test_class_segmentation_maps_object_ids_to_classes():
    from tasks.dataset import class_segmentation

    ids = np.array([[0, 1, 4], [5, 2, 4]], np.int32)          # background, floor, tool 0, tool 1, fluid
    np.testing.assert_array_equal(class_segmentation(ids, (4, 5, 2)), [[-1, -1, 0], [1, 2, 0]])
    with pytest.raises(ValueError, match="'seg'.*float"):
        class_segmentation(ids.astype(float), (4, 5, 2))


def _bad(steps, t, key, value):
    steps[t] = {**steps[t], key: value}
    return steps


@pytest.mark.parametrize("change, match", [
    (lambda s: _bad(s, 1, "rgb", s[1]["rgb"][:4]), r"step 1: 'rgb' has shape \(4, 8, 3\), expected \(6, 8, 3\)"),
    (lambda s: _bad(s, 2, "rgb", s[2]["rgb"] / 255.0), r"step 2: 'rgb' has dtype float64, expected uint8"),
    (lambda s: _bad(s, 0, "rgb", s[0]["rgb"][..., 0]), r"step 0: 'rgb' has shape \(6, 8\), expected \(H, W, 3\)"),
    (lambda s: _bad(s, 1, "depth", np.where(np.eye(6, 8) > 0, np.nan, s[1]["depth"])),
     r"step 1: 'depth' has non-finite"),
    (lambda s: _bad(s, 2, "depth", -s[2]["depth"] - 1), r"step 2: 'depth' has values outside \[0, 65.535\] m"),
    (lambda s: _bad(s, 1, "depth", s[1]["depth"].astype(np.uint16)),
     r"step 1: 'depth' has dtype uint16, expected float metres"),
    (lambda s: _bad(s, 2, "seg_class", s[2]["seg_class"].T),
     r"step 2: 'seg_class' has shape \(8, 6\), expected \(6, 8\)"),
    (lambda s: _bad(s, 1, "seg_class", np.full(SIDE, 3)), r"step 1: 'seg_class' has values outside \[-1, 3\)"),
    (lambda s: _bad(s, 0, "seg_class", np.full(SIDE, -5)), r"step 0: 'seg_class' has values outside \[-1, 127\]"),
    (lambda s: [s[0], {k: v for k, v in s[1].items() if k != "depth"}], r"step 1 lacks image fields \['depth'\]"),
])
def test_bad_images_are_refused_naming_episode_step_and_field(tmp_path, change, match):
    """Nothing is written: the error names the episode file, its seed, the step and the field."""
    w = DatasetWriter(tmp_path, "T", CLASSES, [0], images=SIDE)
    with pytest.raises(ValueError, match=match) as e:
        w.add_episode(9, change(_image_steps(np.random.default_rng(21))))
    assert "episode_00000.npz (seed 9)" in str(e.value)
    assert DemoDataset(tmp_path).num_episodes == 0 and not (tmp_path / "episode_00000.npz").exists()


def test_images_and_manifest_must_agree(tmp_path):
    rng = np.random.default_rng(22)
    with pytest.raises(ValueError,
                       match=r"image arrays \['rgb', 'depth_mm', 'seg_class'\] but the manifest records no images"):
        DatasetWriter(tmp_path / "a", "T", CLASSES, [0]).add_episode(0, _image_steps(rng))
    with pytest.raises(ValueError, match=r"missing image arrays .*\(the manifest records 6x8 images\)"):
        DatasetWriter(tmp_path / "b", "T", CLASSES, [0], images=SIDE).add_episode(0, _steps(rng))
    with pytest.raises(ValueError, match=r"image size .* \(height, width\)"):
        DatasetWriter(tmp_path / "c", "T", CLASSES, [0], images=(6, 0))
    DatasetWriter(tmp_path / "d", "T", CLASSES, [0], images=SIDE).add_episode(0, _image_steps(rng))
    with pytest.raises(ValueError, match="cannot continue it with images="):
        DatasetWriter(tmp_path / "d", "T", CLASSES, [0], images=(12, 16))
    with pytest.raises(ValueError, match="cannot continue it with images=None"):
        DatasetWriter(tmp_path / "d", "T", CLASSES, [0])


@pytest.mark.parametrize("key, change, match", [
    ("seg_class", lambda a: np.where(np.arange(a.size).reshape(a.shape) == a[0].size + 3, 7, a).astype(np.int8),
     r"step 1: 'seg_class' has values outside \[-1, 3\)"),
    ("depth_mm", lambda a: a.astype(np.float32), "'depth_mm' has dtype float32, expected uint16"),
    ("rgb", lambda a: a[:, :, :4], r"'rgb' has shape \(3, 6, 4, 3\), expected \(3, 6, 8, 3\)"),
    ("rgb", None, r"missing image arrays \['rgb'\]"),
])
def test_corrupt_image_arrays_are_found_by_the_integrity_pass(tmp_path, key, change, match):
    DatasetWriter(tmp_path, "T", CLASSES, [0], images=SIDE).add_episode(0, _image_steps(np.random.default_rng(23)))
    f = tmp_path / "episode_00000.npz"
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    if change is None:
        del arrays[key]
    else:
        arrays[key] = change(arrays[key])
    np.savez_compressed(f, **arrays)
    with pytest.raises(ValueError, match=match) as e:
        DemoDataset(tmp_path).verify()
    assert "episode_00000.npz" in str(e.value)


def test_manifest_image_entry_is_checked(tmp_path):
    DatasetWriter(tmp_path, "T", CLASSES, [0], images=SIDE).add_episode(0, _image_steps(np.random.default_rng(24)))
    manifest = tmp_path / "manifest.json"
    good = json.loads(manifest.read_text())
    for entry, match in (({"height": 6, "width": 8, "depth_unit_m": 0.0001}, "depth_unit_m 0.0001 is not supported"),
                         ({"height": "6", "width": 8}, r"'images'.*\(height, width\)")):
        manifest.write_text(json.dumps({**good, "images": entry}))
        with pytest.raises(ValueError, match=match) as e:
            DemoDataset(tmp_path)
        assert "manifest.json" in str(e.value)
