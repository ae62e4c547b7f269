"""tfn.serve / tfn.client / tfn.wire: the policy server on loopback, its refusals, its fuzzing."""
import re
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import torch

torch.set_num_threads(1)   # small tensors: a second thread only waits

from tfn import serve, wire
from tfn.client import PolicyClient, ServerError
from tfn.policies import PolicyConfig, TaskSpec, build_policy

SPEC = TaskSpec("FakePlace-3D", ["tool", "target"], [0, 1, 5])


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    p = build_policy(PolicyConfig(max_points=64, neighbors1=8, neighbors2=8), SPEC)
    p.eval()
    return p


@pytest.fixture(scope="module")
def handler(policy):
    return serve.PolicyHandler(policy, {"method": "toolflownet", "path": "in-memory"}, max_points=500)


def _obs(n=80, seed=0):
    rng = np.random.default_rng(seed)
    classes = (rng.random(n) < 0.4).astype(np.int64)
    classes[:5] = 0
    return {"points": rng.uniform(0, 0.3, (n, 3)).astype(np.float32), "classes": classes,
            "pivot": np.array([0.1, 0.0, 0.1], np.float32)}


def _reply(handler, message) -> dict:
    data = message if isinstance(message, bytes) else wire.encode(message)
    return wire.decode(serve.reply_bytes(handler, data, 1 << 20))


@pytest.fixture
def server(handler):
    srv = serve.PolicyServer(handler, "tcp://127.0.0.1:*", max_message_bytes=1 << 20, poll_s=0.02)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield srv
    srv.stop()
    thread.join(timeout=2)
    assert not thread.is_alive(), "the server did not stop within 2 s"
    srv.close()


# --- the wire format -------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", ["<f4", "<f8", "<i4", "<i8", "|u1", "|b1"])
def test_arrays_round_trip_exactly(dtype):
    a = (np.arange(24).reshape(2, 3, 4) % 3).astype(dtype)
    back = wire.decode(wire.encode({"a": a, "n": 3, "s": "x"}))
    assert back["a"].dtype == a.dtype and np.array_equal(back["a"], a) and back["n"] == 3 and back["s"] == "x"


def test_big_endian_arrays_arrive_little_endian():
    a = np.arange(5, dtype=">f4")
    back = wire.decode(wire.encode({"a": a}))["a"]
    assert back.dtype.str == "<f4" and np.array_equal(back, a)


@pytest.mark.parametrize("value", [np.array([object()]), np.zeros(2, np.complex64), {1, 2}])
def test_what_is_not_data_cannot_be_sent(value):
    with pytest.raises(wire.WireError, match="cannot be sent|cannot send"):
        wire.encode({"a": value})


# --- the handler: replies and refusals ---------------------------------------------------------------
def test_info_names_task_classes_and_convention(handler):
    info = _reply(handler, {"type": "info"})
    assert info["ok"] and info["task"] == "FakePlace-3D" and info["class_names"] == ["tool", "target"]
    assert info["action_dims"] == [0, 1, 5] and "pivot" in info["action_convention"] and info["version"]


def test_act_equals_in_process_act_bit_for_bit(handler, policy):
    obs = _obs()
    reply = _reply(handler, {"type": "act", **obs})
    assert reply["ok"] and reply["action"].dtype == np.float32 and reply["server_ms"] > 0
    assert np.array_equal(reply["action"], policy.act(obs))


def test_act_with_flow_returns_the_cloud_seen_and_its_flow(handler, policy):
    obs = _obs()
    reply = _reply(handler, {"type": "act", **obs, "return_flow": True})
    seen = policy.predict_flow(obs)
    assert np.array_equal(reply["action"], seen["action"]) and np.array_equal(reply["flow"], seen["flow"])
    assert reply["points"].shape == reply["flow"].shape


def test_a_tool_mask_stands_for_the_classes_of_a_two_class_task(handler, policy):
    obs = _obs()
    reply = _reply(handler, {"type": "act", "points": obs["points"], "tool_mask": obs["classes"] == 0,
                             "pivot": obs["pivot"]})
    assert np.array_equal(reply["action"], policy.act(obs))


_GOOD = _obs()
_BAD_REQUESTS = {
    "unknown type": ({"type": "dance"}, "unknown request type 'dance'"),
    "no type": ({"points": _GOOD["points"]}, "unknown request type None"),
    "missing points": ({"type": "act", "classes": _GOOD["classes"], "pivot": _GOOD["pivot"]}, "missing field 'points'"),
    "points not an array": ({**_GOOD, "type": "act", "points": [[0, 0, 0]]}, "act.points: expected an array"),
    "points 2-D of width 2": ({**_GOOD, "type": "act", "points": _GOOD["points"][:, :2]}, r"act.points: shape \(80, 2\)"),
    "integer points": ({**_GOOD, "type": "act", "points": _GOOD["points"].astype(np.int32)}, "act.points: dtype int32"),
    "NaN point": ({**_GOOD, "type": "act", "points": np.where(np.arange(240).reshape(80, 3) == 7, np.nan,
                                                               _GOOD["points"]).astype(np.float32)}, "NaN"),
    "too many points": ({"type": "act", "points": np.zeros((501, 3), np.float32), "classes": np.zeros(501, np.int64),
                         "pivot": _GOOD["pivot"]}, "501 points; this server takes 1 to 500"),
    "no points": ({"type": "act", "points": np.zeros((0, 3), np.float32), "classes": np.zeros(0, np.int64),
                   "pivot": _GOOD["pivot"]}, "0 points"),
    "classes of another length": ({**_GOOD, "type": "act", "classes": _GOOD["classes"][:-1]}, r"act.classes: shape \(79,\)"),
    "class out of range": ({**_GOOD, "type": "act", "classes": _GOOD["classes"] + 1}, r"values must lie in \[0, 2\)"),
    "classes and mask": ({**_GOOD, "type": "act", "tool_mask": _GOOD["classes"] == 0}, "exactly one of"),
    "pivot of 2": ({**_GOOD, "type": "act", "pivot": np.zeros(2, np.float32)}, r"act.pivot: shape \(2,\)"),
    "return_flow not bool": ({**_GOOD, "type": "act", "return_flow": 1}, "return_flow: must be a boolean"),
}


@pytest.mark.parametrize("name", sorted(_BAD_REQUESTS))
def test_a_malformed_request_gets_an_error_that_names_it(handler, name):
    message, pattern = _BAD_REQUESTS[name]
    reply = _reply(handler, message)
    assert reply["ok"] is False
    assert re.search(pattern, reply["error"]), reply["error"]


@pytest.mark.parametrize("data, pattern", [
    (b"\xc1\xc1\xc1", "not a msgpack message"),
    (msgpack.packb([1, 2, 3]), "a message must be a map"),
    (msgpack.packb({"type": "act", "points": {"__ndarray__": 1, "dtype": "<f4", "shape": [4, 3], "data": b"x" * 8}}),
     r"points: array of shape \[4, 3\] and dtype <f4 needs 48 bytes, got 8"),
    (msgpack.packb({"a": {"__ndarray__": 1, "dtype": "|O", "shape": [1], "data": b"x" * 8}}), "dtype '|O' is not one of"),
    (b"\x80" + b"x" * (1 << 20), "exceeds the limit"),
])
def test_bytes_that_are_not_a_valid_message_get_an_error(handler, data, pattern):
    reply = _reply(handler, data)
    assert reply["ok"] is False and re.search(pattern, reply["error"]), reply["error"]


def test_an_unforeseen_failure_becomes_an_error_reply(policy):
    """An exception no check foresaw (here the policy's own) is answered, not raised: the serving
    loop never ends on a request."""
    class Failing:
        spec = policy.spec

        def act(self, obs):
            raise TypeError("boom")

    reply = _reply(serve.PolicyHandler(Failing(), {}), {"type": "act", **_obs()})
    assert reply["ok"] is False and "could not handle the request (TypeError: boom)" in reply["error"]


# --- over loopback -----------------------------------------------------------------------------------
def test_client_over_loopback_equals_in_process_act(server, policy):
    obs = _obs(seed=3)
    with PolicyClient(server.endpoint, timeout_s=5) as client:
        assert client.health()["status"] == "ok" and client.info()["task"] == "FakePlace-3D"
        assert np.array_equal(client.act(obs["points"], classes=obs["classes"], pivot=obs["pivot"]), policy.act(obs))
        action, seen = client.act(obs["points"], classes=obs["classes"], pivot=obs["pivot"], return_flow=True)
        assert np.array_equal(action, policy.act(obs)) and seen["flow"].shape == seen["points"].shape
        with pytest.raises(ServerError, match=r"act.classes: values must lie in \[0, 2\)"):
            client.act(obs["points"], classes=obs["classes"] + 2, pivot=obs["pivot"])
        assert client.health()["ok"]                       # the server went on serving


def test_the_client_checks_arguments_before_sending(server):
    with PolicyClient(server.endpoint, timeout_s=5) as client:
        with pytest.raises(ValueError, match="exactly one of"):
            client.act(np.zeros((4, 3)), pivot=np.zeros(3))
        with pytest.raises(ValueError, match=r"act.pivot: shape \(2,\)"):
            client.act(np.zeros((4, 3)), classes=np.zeros(4), pivot=np.zeros(2))


def test_a_silent_endpoint_times_out_and_the_client_recovers(server):
    with PolicyClient("tcp://127.0.0.1:9", timeout_s=0.2) as client:     # nothing listens there
        t0 = time.monotonic()
        with pytest.raises(TimeoutError, match="no reply"):
            client.health()
        assert time.monotonic() - t0 < 2.0
        client.endpoint = server.endpoint
        client._connect()
        assert client.health()["ok"]


def _mutated(rng, message: dict) -> bytes:
    """`message` with one field (or one array's dtype, shape or data) replaced by a random value."""
    junk = [None, True, -1, 2 ** 40, 1.5, float("nan"), "act", b"\x00" * 5, [], [1, [2, [3]]], {"k": 1},
            {"__ndarray__": 1, "dtype": "<f4", "shape": [int(rng.integers(0, 9)), 3], "data": rng.bytes(24)},
            {"__ndarray__": 1, "dtype": "<f4", "shape": [2 ** 62, 2 ** 62], "data": b""}]
    raw = msgpack.unpackb(wire.encode(message), raw=False)
    key = list(raw)[int(rng.integers(len(raw)))]
    if isinstance(raw[key], dict) and rng.random() < 0.5:
        raw[key][["dtype", "shape", "data"][int(rng.integers(3))]] = junk[int(rng.integers(len(junk)))]
    else:
        raw[key] = junk[int(rng.integers(len(junk)))]
    return msgpack.packb(raw, use_bin_type=True)


def test_the_server_survives_random_and_truncated_messages(server, policy):
    """Fuzz (bounded: 90 messages within 30 s, loopback): random bytes, truncated requests and
    requests with one field replaced by junk each get a valid reply or an error reply from the
    checks (not the last-resort one), and a valid request is answered afterwards."""
    import zmq

    rng = np.random.default_rng(7)
    good = wire.encode({"type": "act", **_obs()})
    cases = [rng.bytes(int(rng.integers(0, 300))) for _ in range(30)]
    cases += [good[:int(rng.integers(0, len(good)))] for _ in range(30)]
    cases += [_mutated(rng, {"type": "act", **_obs()}) for _ in range(30)]
    t0 = time.monotonic()
    ctx = zmq.Context()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.RCVTIMEO, 5000)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(server.endpoint)
    try:
        for blob in cases:
            sock.send(blob)
            reply = wire.decode(sock.recv())
            assert reply["ok"] is False or "action" in reply or "status" in reply or "task" in reply
            assert "could not handle" not in reply.get("error", ""), reply["error"]      # foreseen, named
        sock.send(good)
        assert np.array_equal(wire.decode(sock.recv())["action"], policy.act(_obs()))
    finally:
        sock.close(0)
        ctx.term()
    assert time.monotonic() - t0 < 30.0


def test_an_oversized_message_is_refused_and_a_huge_one_dropped(server, policy):
    """Over loopback (limit 1 MiB): 1.5 MiB gets an error reply naming the limit; 5 MiB, past the
    socket's cap (SOCKET_LIMIT_FACTOR x the limit), is dropped unread and its client times out;
    the server answers a valid request afterwards. The client refuses an oversized request itself."""
    with PolicyClient(server.endpoint, timeout_s=1.0) as client:
        big = {"type": "health", "pad": b"x" * (3 << 19)}
        with pytest.raises(ServerError, match="exceeds the limit of 1048576"):
            client.request(big)
        client.max_message_bytes = 16 << 20
        with pytest.raises(TimeoutError, match="no reply"):
            client.request({"type": "health", "pad": b"x" * (5 << 20)})
        assert client.health()["ok"]
        obs = _obs()
        assert np.array_equal(client.act(obs["points"], classes=obs["classes"], pivot=obs["pivot"]), policy.act(obs))
    with PolicyClient(server.endpoint, timeout_s=1.0, max_message_bytes=1000) as client:
        with pytest.raises(ValueError, match="exceeds the limit of 1000"):
            client.act(np.zeros((200, 3), np.float32), classes=np.zeros(200, np.int64), pivot=np.zeros(3))


def test_cli_serves_a_checkpoint_and_stops_on_sigterm(tmp_path, policy):
    """`python -m tfn.serve` in its own process: the same actions as in-process, a clean exit."""
    from tfn import checkpoint
    from tfn.config import Config, config_to_dict
    cfg = Config(task=SPEC.task, policy=policy.cfg)
    path = tmp_path / "policy.pt"
    checkpoint.save(str(path), policy, config_to_dict(cfg))
    proc = subprocess.Popen([sys.executable, "-m", "tfn.serve", "--checkpoint", str(path),
                             "--bind", "tcp://127.0.0.1:5599"], stderr=subprocess.PIPE, text=True)
    try:
        obs = _obs(seed=5)
        with PolicyClient("tcp://127.0.0.1:5599", timeout_s=60) as client:
            assert np.array_equal(client.act(obs["points"], classes=obs["classes"], pivot=obs["pivot"]),
                                  policy.act(obs))
        proc.terminate()
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
