"""Serve a trained policy over ZeroMQ, for a robot's control computer on another machine.

    python -m tfn.serve --checkpoint RUN_OR_PT [--bind tcp://127.0.0.1:5555] [--max-points N]

A REP socket answers one request at a time. Requests and replies are msgpack maps (tfn.wire:
arrays as dtype + shape + bytes; never pickle) with a key `type`:

- `info` -> the task, class names, action dims, the action convention and units, the method,
  the checkpoint and the code's version;
- `act` with `points` (N, 3) float (metres, world frame), `classes` (N,) int (class 0 = the tool)
  or, for a two-class task, `tool_mask` (N,) bool, and `pivot` (3,) float (metres) -> `action`
  (len(action_dims),) float32 in the env's convention, `server_ms` (the time spent on it), and
  with `return_flow: true` the cloud the network saw with its per-point `flow` (metres per inner
  step; none for methods without flow);
- `health` -> `status: "ok"`, the uptime and the request count.

Every reply has `ok` (bool); a malformed request (unknown type, missing fields, wrong shapes or
dtypes, NaN, too many points, an oversized message, bytes that are not msgpack) gets `ok: false`
and an `error` that names what is wrong, and the server keeps serving. A message beyond
SOCKET_LIMIT_FACTOR times the size limit is dropped unread by ZeroMQ instead (so no request makes
the server hold more than that); its sender gets no reply, and its client times out. Replies that cannot be
delivered within `reply_timeout_s` (the client went away) are dropped. SIGINT / SIGTERM or
`PolicyServer.stop()` end the loop cleanly within one `poll_s`.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from importlib import metadata

import numpy as np

from . import wire

ACTION_CONVENTION = ("the tool's SE(3) delta about its pivot per inner step, [dx, dy, dz, rx, ry, rz] "
                     "(metres, rotation vector in radians), world frame y-up; the action lists the "
                     "dims in action_dims")
DEFAULT_BIND = "tcp://127.0.0.1:5555"
DEFAULT_MAX_POINTS = 100_000
SOCKET_LIMIT_FACTOR = 4
"""Messages up to this many times `max_message_bytes` are read and refused with an error reply."""


def code_version() -> str:
    try:
        return metadata.version("toolflownet")
    except metadata.PackageNotFoundError:
        return "unknown"


class PolicyHandler:
    """Turns decoded requests into replies for one loaded policy (no sockets: testable alone)."""

    def __init__(self, policy, payload: dict, max_points: int = DEFAULT_MAX_POINTS):
        if max_points < 1:
            raise ValueError(f"max_points must be at least 1, got {max_points}")
        self.policy, self.payload, self.max_points = policy, payload, int(max_points)
        self.started, self.requests = time.monotonic(), 0

    def handle(self, request: dict) -> dict:
        self.requests += 1
        kind = request.get("type")
        handlers = {"info": self.info, "act": self.act, "health": self.health}
        if not isinstance(kind, str) or kind not in handlers:
            raise wire.WireError(f"unknown request type {kind!r}; valid types: {sorted(handlers)}")
        return handlers[kind](request)

    def info(self, _request: dict) -> dict:
        spec = self.policy.spec
        return {"ok": True, "task": spec.task, "class_names": list(spec.class_names),
                "action_dims": [int(d) for d in spec.action_dims], "action_convention": ACTION_CONVENTION,
                "method": self.payload.get("method"), "checkpoint": self.payload.get("path"),
                "version": code_version(), "max_points": self.max_points,
                "precision": self.policy.precision.name}

    def health(self, _request: dict) -> dict:
        return {"ok": True, "status": "ok", "uptime_s": time.monotonic() - self.started, "requests": self.requests}

    def observation(self, request: dict) -> dict:
        """The act request's fields checked -> the observation dict of the task API."""
        points = wire.array_field(request, "points", "act", "f", (None, 3))
        n = len(points)
        if n == 0 or n > self.max_points:
            raise wire.WireError(f"act.points: {n} points; this server takes 1 to {self.max_points}")
        classes = wire.array_field(request, "classes", "act", "iu", (n,), optional=True)
        mask = wire.array_field(request, "tool_mask", "act", "b", (n,), optional=True)
        if (classes is None) == (mask is None):
            raise wire.WireError("act: give exactly one of 'classes' (N,) int or 'tool_mask' (N,) bool")
        num_classes = len(self.policy.spec.class_names)
        if mask is not None:
            if num_classes != 2:
                raise wire.WireError(f"act.tool_mask: needs a task of 2 classes; this one has {num_classes}: "
                                     f"{list(self.policy.spec.class_names)} (send 'classes')")
            classes = np.where(mask, 0, 1)
        if classes.min() < 0 or classes.max() >= num_classes:
            raise wire.WireError(f"act.classes: values must lie in [0, {num_classes}), got {classes.min()}..{classes.max()}")
        pivot = wire.array_field(request, "pivot", "act", "f", (3,))
        return {"points": points.astype(np.float32), "classes": classes.astype(np.int64),
                "pivot": pivot.astype(np.float32)}

    def act(self, request: dict) -> dict:
        t0 = time.perf_counter()
        obs = self.observation(request)
        want_flow = request.get("return_flow", False)
        if not isinstance(want_flow, bool):
            raise wire.WireError(f"act.return_flow: must be a boolean, got {want_flow!r}")
        reply = {"ok": True}
        if want_flow:
            seen = self.policy.predict_flow(obs)
            reply.update(action=seen["action"], points=seen["points"], flow=seen["flow"])
        else:
            reply["action"] = self.policy.act(obs)
        reply["server_ms"] = 1e3 * (time.perf_counter() - t0)
        return reply


def reply_bytes(handler: PolicyHandler, data: bytes, max_bytes: int) -> bytes:
    """One request's bytes -> the reply's bytes; a bad request becomes an error reply."""
    try:
        return wire.encode(handler.handle(wire.decode(data, max_bytes)))
    except wire.WireError as exc:
        return wire.encode({"ok": False, "error": str(exc)})
    except (ValueError, RuntimeError) as exc:       # what the policy refuses (e.g. no tool point)
        return wire.encode({"ok": False, "error": f"the policy could not act: {exc}"})
    except Exception as exc:                        # a request no check foresaw must not end the server
        return wire.encode({"ok": False, "error": f"the server could not handle the request "
                                                  f"({type(exc).__name__}: {exc})"})


class PolicyServer:
    """A REP socket bound to `bind` answering with `handler` until stop()."""

    def __init__(self, handler: PolicyHandler, bind: str = DEFAULT_BIND, max_message_bytes: int = wire.MAX_MESSAGE_BYTES,
                 poll_s: float = 0.1, reply_timeout_s: float = 5.0):
        import zmq

        self.handler, self.max_message_bytes = handler, int(max_message_bytes)
        self.poll_ms = max(1, int(1e3 * poll_s))
        self._stop = threading.Event()
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.REP)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.MAXMSGSIZE, SOCKET_LIMIT_FACTOR * self.max_message_bytes)  # bigger: dropped
        self.socket.setsockopt(zmq.SNDTIMEO, max(1, int(1e3 * reply_timeout_s)))
        try:
            self.socket.bind(bind)
        except zmq.ZMQError as exc:
            self.close()
            raise ValueError(f"cannot bind the policy server to {bind!r}: {exc}") from None
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)

    def serve_forever(self) -> None:
        import zmq

        poller = zmq.Poller()
        poller.register(self.socket, zmq.POLLIN)
        while not self._stop.is_set():
            if not dict(poller.poll(self.poll_ms)):
                continue
            data = self.socket.recv()
            try:
                self.socket.send(reply_bytes(self.handler, data, self.max_message_bytes))
            except zmq.Again:
                pass                                        # the client went away: drop the reply

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        self.socket.close(0)
        self.context.term()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tfn.serve", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a run directory (its best.pt) or a .pt file")
    parser.add_argument("--bind", default=DEFAULT_BIND, help="ZeroMQ endpoint (default %(default)s)")
    parser.add_argument("--max-points", type=int, default=DEFAULT_MAX_POINTS, help="largest cloud accepted")
    args = parser.parse_args(argv)
    from .checkpoint import load_policy

    policy, payload = load_policy(args.checkpoint)
    server = PolicyServer(PolicyHandler(policy, payload, args.max_points), args.bind)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: server.stop())
    print(f"[tfn.serve] {payload.get('method')} for {policy.spec.task} on {server.endpoint}", file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    finally:
        server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
