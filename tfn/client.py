"""`PolicyClient`: the robot side of tfn.serve (ZeroMQ REQ, tfn.wire messages).

    client = PolicyClient("tcp://gpu-host:5555", timeout_s=2.0)
    client.info()                                     # task, classes, action convention, version
    action = client.act(points, classes=classes, pivot=pivot)           # (len(action_dims),) float32
    action, seen = client.act(points, classes=classes, pivot=pivot, return_flow=True)

Arguments are checked here as the server checks them, so a bad call fails before it is sent.
A request without a reply within `timeout_s` raises TimeoutError and resets the socket (a REQ
socket cannot send again until it has received), so the next call works; an error reply raises
`ServerError` with the server's message. After an act, `last_server_ms` is the time (ms) the
server says it spent on it, so a round trip splits into the policy's time and the transport's.
"""
from __future__ import annotations

import numpy as np

from . import wire


class ServerError(RuntimeError):
    """The server refused a request (its message says why)."""


class PolicyClient:
    def __init__(self, endpoint: str, timeout_s: float = 5.0, max_message_bytes: int = wire.MAX_MESSAGE_BYTES):
        import zmq

        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        self.endpoint, self.timeout_ms, self.max_message_bytes = endpoint, int(1e3 * timeout_s), max_message_bytes
        self.context = zmq.Context()
        self.socket = None
        self.last_server_ms = None
        self._connect()

    def _connect(self) -> None:
        import zmq

        if self.socket is not None:
            self.socket.close(0)
        self.socket = self.context.socket(zmq.REQ)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.RCVTIMEO, self.timeout_ms)
        self.socket.setsockopt(zmq.SNDTIMEO, self.timeout_ms)
        self.socket.setsockopt(zmq.MAXMSGSIZE, self.max_message_bytes)
        self.socket.connect(self.endpoint)

    def request(self, message: dict) -> dict:
        """Send one request, return the decoded reply (ServerError if it says ok: false)."""
        import zmq

        data = wire.encode(message)
        if len(data) > self.max_message_bytes:
            raise ValueError(f"a request of {len(data)} bytes exceeds the limit of {self.max_message_bytes}")
        try:
            self.socket.send(data)
            reply = wire.decode(self.socket.recv(), self.max_message_bytes)
        except zmq.Again:
            self._connect()
            raise TimeoutError(f"no reply from {self.endpoint} within {self.timeout_ms} ms") from None
        self.last_server_ms = reply.get("server_ms")
        if not reply.get("ok", False):
            raise ServerError(f"{self.endpoint}: {reply.get('error', 'error reply without a message')}")
        return reply

    def info(self) -> dict:
        return self.request({"type": "info"})

    def health(self) -> dict:
        return self.request({"type": "health"})

    def act(self, points, classes=None, pivot=None, tool_mask=None, return_flow: bool = False):
        """points (N, 3) metres, world frame; classes (N,) int (0 = tool) or tool_mask (N,) bool;
        pivot (3,) metres -> the action (float32), or (action, {"points", "flow"}) with return_flow."""
        message = {"type": "act", "points": np.asarray(points, np.float32), "pivot": np.asarray(pivot, np.float32),
                   "return_flow": bool(return_flow)}
        if (classes is None) == (tool_mask is None):
            raise ValueError("give exactly one of classes (N,) int or tool_mask (N,) bool")
        if classes is not None:
            message["classes"] = np.asarray(classes, np.int64)
        else:
            message["tool_mask"] = np.asarray(tool_mask, bool)
        n = len(message["points"])
        try:
            wire.array_field(message, "points", "act", "f", (None, 3))
            wire.array_field(message, "pivot", "act", "f", (3,))
            wire.array_field(message, "classes", "act", "iu", (n,), optional=True)
            wire.array_field(message, "tool_mask", "act", "b", (n,), optional=True)
        except wire.WireError as exc:
            raise ValueError(str(exc)) from None
        reply = self.request(message)
        if return_flow:
            return reply["action"], {"points": reply.get("points"), "flow": reply.get("flow")}
        return reply["action"]

    def close(self) -> None:
        if self.socket is not None:
            self.socket.close(0)
            self.socket = None
        self.context.term()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
