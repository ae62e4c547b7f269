"""Camera images from the env to the dataset to the image policies, and back at rollout.

One PourWater-3D env with `observation.images: true` (three steps): the generator records what the
env shows, the dataset returns it, and an image policy sees the same input in training (from the
dataset) as at rollout (from an env made by tfn.rollout.make_env).
"""
import numpy as np
import pytest
import torch

torch.set_num_threads(1)

from tasks.dataset import DatasetWriter, DemoDataset
from tasks.generate import observation_image_size, record_episode
from tfn.data import FlowDataset, collate
from tfn.policies import PolicyConfig, TaskSpec, build_policy
from tfn.policies.image_direct_vector import image_input
from tfn.rollout import ClassSegmentation, make_env, run_episodes

IMAGES = {"observation": {"images": True}, "horizon": 3}


@pytest.fixture(scope="module")
def env():
    env = make_env("tasks", "PourWater-3D", IMAGES)
    yield env
    env.close()


def test_env_images_reach_the_dataset_and_the_policy_unchanged(env, tmp_path):
    assert isinstance(env, ClassSegmentation) and observation_image_size(env) == (128, 128)
    steps, _ = record_episode(env, 0)
    objects = env.unwrapped.observer.spec.objects
    obs0, _ = env.reset(seed=0)
    for c, obj in enumerate(objects):                        # seg_class is the class of each object's pixels
        assert np.array_equal(obs0["seg_class"] == c, obs0["seg"] == obj)
    assert np.array_equal(obs0["seg_class"] == -1, ~np.isin(obs0["seg"], objects))
    assert {0, 1} <= set(np.unique(obs0["seg_class"]).tolist())   # both cups in view at the start
    spec = env.unwrapped.spec_info
    writer = DatasetWriter(tmp_path, "PourWater-3D", spec["class_names"], spec["action_dims"],
                           task_config=env.unwrapped.config, images=observation_image_size(env))
    writer.add_episode(0, steps)
    demos = DemoDataset(tmp_path)
    demos.verify()
    got = demos.step(0, 0)
    np.testing.assert_array_equal(got["rgb"], obs0["rgb"])
    np.testing.assert_array_equal(got["seg_class"], obs0["seg_class"])
    np.testing.assert_allclose(got["depth"], obs0["depth"], atol=0.5e-3 + 1e-6, rtol=0)

    policy = build_policy(PolicyConfig(method="directvector", input="rgbd", image_masks=True, loss="mse",
                                       image_size=64, max_points=256),
                          TaskSpec("PourWater-3D", demos.class_names, demos.action_dims))
    trained = image_input(collate([FlowDataset(demos, 256, 250.0)[0]]), policy.channels, 3, 64)
    rollout = image_input(policy._single_batch(obs0), policy.channels, 3, 64)
    assert trained.shape == (1, 3 + 1 + 3, 64, 64)
    assert torch.equal(trained, rollout)


def test_image_policy_rolls_out_in_the_env(env):
    policy = build_policy(PolicyConfig(method="directvector", input="depth", loss="mse", image_size=64,
                                       max_points=256),
                          TaskSpec("PourWater-3D", env.unwrapped.class_names, env.unwrapped.action_dims))
    results = run_episodes(env, lambda obs, info: policy.act(obs), [0], max_steps=2)
    assert results[0]["steps"] == 2


def test_envs_without_images_are_not_wrapped():
    plain = make_env("tasks", "PourWater-3D", {"horizon": 3})
    assert not isinstance(plain, ClassSegmentation) and "rgb" not in plain.observation_space.spaces
    plain.close()
