"""Task configuration: YAML files in configs/tasks/, inheritance, and checked overrides.

A task config is a nested dict loaded from `configs/tasks/<file>.yaml`, whose values are the
defaults and whose comments document them. A file may start with `inherit: other.yaml` (same
folder): the other file is loaded first and this one is merged over it. Overrides given to
`tasks.make` are merged by the project's one configuration mechanism (`fluidsim.configtools.merge`):
dotted keys ("scene.gap"), unknown keys refused with the valid ones listed, each value of its
default's kind.
"""
from __future__ import annotations

import os

from fluidsim.configtools import load_yaml

CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs", "tasks")


def load_yaml_config(filename: str, folder: str = CONFIG_DIR) -> dict:
    """Load `folder/filename` (an absolute path as it is), resolving `inherit:` chains."""
    return load_yaml(filename if os.path.isabs(filename) else os.path.join(folder, filename))
