"""Checkpoints: plain dicts of tensors and builtins (`torch.save`), loaded with weights_only=True.

Contents: format/version, method, task spec (task, class_names, action_dims), the resolved config,
the model state dict and, for `latest`, everything needed to resume (optimizer, epoch, RNG states,
evaluation history).
"""
from __future__ import annotations

import os
import random

import numpy as np
import torch

from .config import config_from_dict
from .policies import Policy, TaskSpec, build_policy

FORMAT = "tfn-checkpoint"
VERSION = 1


def rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state()[1].tolist(),
             "numpy_pos": int(np.random.get_state()[2]), "python": list(random.getstate()[1])}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    np.random.set_state(("MT19937", np.array(state["numpy"], dtype=np.uint32), state["numpy_pos"], 0, 0.0))
    random.setstate((3, tuple(state["python"]), None))


def save(path: str, policy: Policy, config: dict, weights: dict | None = None, **extra) -> None:
    """Write `policy`'s checkpoint (its weights, or `weights`: a state dict of the same policy,
    e.g. the snapshot an evaluation rolled out) with `extra` entries, atomically."""
    payload = {"format": FORMAT, "version": VERSION, "method": policy.method_name,
               "task": policy.spec.task, "class_names": list(policy.spec.class_names),
               "action_dims": list(policy.spec.action_dims), "config": config,
               "model": policy.state_dict() if weights is None else weights, **extra}
    tmp = f"{path}.tmp-{os.getpid()}"
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_raw(path: str) -> dict:
    if os.path.isdir(path):
        for name in ("best.pt", "latest.pt"):
            if os.path.isfile(os.path.join(path, name)):
                path = os.path.join(path, name)
                break
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no checkpoint here")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        # torch's own message suggests weights_only=False, which runs whatever the file holds: an
        # untrusted file must never be loaded that way, so only its first line is passed on
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        detail = "" if "weights_only" in first or not first else f": {first[:200]}"
        raise ValueError(f"{path}: not a loadable tfn checkpoint ({type(e).__name__}{detail}); checkpoints "
                         "are read as tensors and builtins only, never as arbitrary pickled objects") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} file")
    if payload.get("version") != VERSION:
        raise ValueError(f"{path}: checkpoint version {payload.get('version')} (this code reads {VERSION})")
    policy = payload.get("config", {}).get("policy") if isinstance(payload.get("config"), dict) else None
    if isinstance(policy, dict) and "bf16" in policy:   # written before `precision` replaced it
        policy["precision"] = "bf16" if policy.pop("bf16") else "fp32"
    payload["path"] = path
    return payload


def _plain(v):
    return v if isinstance(v, str) else [x if isinstance(x, str) else int(x) for x in v]


def load_weights(policy: Policy, payload: dict) -> None:
    """Load a checkpoint's weights into `policy`; ValueError naming the file if they do not fit."""
    if not isinstance(payload.get("model"), dict):
        raise ValueError(f"{payload['path']}: the checkpoint has no model weights")
    try:
        policy.load_state_dict(payload["model"])
    except RuntimeError as e:
        raise ValueError(f"{payload['path']}: weights do not fit method {policy.method_name!r} with this "
                         f"config (another method or architecture?): {str(e).splitlines()[0]}") from None


def load_policy(path: str, expect: TaskSpec | None = None) -> tuple[Policy, dict]:
    """Rebuild the policy of the checkpoint at `path` (a file or run directory, as `load_raw`);
    with `expect`, its task/classes/action dims must match. -> (policy in eval mode, payload)."""
    return policy_from_payload(load_raw(path), expect)


def policy_from_payload(payload: dict, expect: TaskSpec | None = None) -> tuple[Policy, dict]:
    """`load_policy` for a checkpoint already read by `load_raw` (the file is not read again)."""
    cfg = config_from_dict(payload["config"])
    spec = TaskSpec(payload["task"], payload["class_names"], payload["action_dims"])
    if expect is not None:
        mismatch = [k for k in ("task", "class_names", "action_dims")
                    if _plain(getattr(spec, k)) != _plain(getattr(expect, k))]
        if mismatch:
            raise ValueError(f"{payload['path']}: checkpoint is for task {spec} but the env is {expect} "
                             f"(differs in {mismatch})")
    policy = build_policy(cfg.policy, spec)
    load_weights(policy, payload)
    policy.eval()
    return policy, payload
