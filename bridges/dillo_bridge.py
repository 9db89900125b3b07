"""The environment side of the dillo bridge protocol (docs/bridge.md).

An environment process reads requests from stdin and writes answers to stdout, each a frame:
a little-endian u32 length, then that many bytes. A request's first byte is its opcode; an
answer's first byte is 0 (ok, the body follows) or 1 (error, a UTF-8 message follows).

Write an adapter with the methods below and call ``serve(adapter)``. Only this module writes to
the real stdout: importing it moves file descriptor 1 to stderr, so a print() in the adapter, or
a C library writing to stdout, cannot corrupt the protocol. Import it before anything that might
print.

Standard library only.
"""
import json
import os
import struct
import sys
import time
import traceback

HELLO, RESET, STEP, PRIVILEGED, SNAPSHOT, RESTORE, RENDER, CLOSE, BENCH, EXPERT = range(1, 11)
OK, ERR = 0, 1
PROTOCOL_VERSION = 1

# The protocol keeps the real stdout; everything else that writes to fd 1 lands on stderr.
_PROTO_OUT = os.fdopen(os.dup(1), "wb")
os.dup2(2, 1)
sys.stdout = sys.stderr


class Adapter:
    """What an environment provides. Override every method the environment supports."""

    def hello(self):
        """A dict: name, obs_dim, action_dim, max_steps, tasks (list of names), cameras,
        can_snapshot, can_render."""
        raise NotImplementedError

    def reset(self, task, init_state, seed=None):
        """Start an episode of `task` from initial state `init_state`; return the observation.
        `seed` (an int, only passed when the caller gives one) seeds what the environment still
        draws at reset; an adapter that draws nothing may ignore it."""
        raise NotImplementedError

    def step(self, action):
        """Apply `action` (a list of floats); return (obs, reward, success, terminated, truncated)."""
        raise NotImplementedError

    def privileged(self):
        """A JSON-able dict of privileged state (poses of the robot and objects)."""
        raise NotImplementedError

    def snapshot(self):
        """The full state as a list of floats (e.g. MuJoCo's flattened sim state)."""
        raise NotImplementedError("this environment cannot snapshot")

    def restore(self, blob):
        """Go back to a state from snapshot() (given as a list of floats)."""
        raise NotImplementedError("this environment cannot restore")

    def render(self, camera, width, height):
        """RGB bytes, row-major, top row first, width*height*3 long."""
        raise NotImplementedError("this environment cannot render")

    def expert_action(self):
        """A scripted expert's action for the current state (a list of floats); say
        has_expert: true in hello() when implemented."""
        raise NotImplementedError("this environment has no scripted expert")


def _read_exact(f, n):
    buf = bytearray()
    while len(buf) < n:
        chunk = f.read(n - len(buf))
        if not chunk:
            return None
        buf.extend(chunk)
    return bytes(buf)


def _write_frame(f, payload):
    f.write(struct.pack("<I", len(payload)))
    f.write(payload)
    f.flush()


def _f64s(values):
    return struct.pack("<%dd" % len(values), *[float(v) for v in values])


def _handle(adapter, op, body, dims):
    if op == HELLO:
        info = dict(adapter.hello())
        info["protocol"] = PROTOCOL_VERSION
        dims["obs"] = int(info["obs_dim"])
        dims["act"] = int(info["action_dim"])
        return json.dumps(info).encode()
    if op == RESET:
        req = json.loads(body.decode())
        if "seed" in req:  # only adapters whose reset takes a seed are sent one
            obs = adapter.reset(req["task"], int(req["init_state"]), seed=int(req["seed"]))
        else:
            obs = adapter.reset(req["task"], int(req["init_state"]))
        return _f64s(obs)
    if op == STEP:
        n = len(body) // 8
        action = list(struct.unpack("<%dd" % n, body))
        obs, reward, success, terminated, truncated = adapter.step(action)
        flags = (1 if success else 0) | (2 if terminated else 0) | (4 if truncated else 0)
        return struct.pack("<dB", float(reward), flags) + _f64s(obs)
    if op == PRIVILEGED:
        return json.dumps(adapter.privileged()).encode()
    if op == SNAPSHOT:
        return _f64s(adapter.snapshot())
    if op == RESTORE:
        if len(body) % 8:
            raise ValueError("a state must be a whole number of f64 values")
        adapter.restore(list(struct.unpack("<%dd" % (len(body) // 8), body)))
        return b""
    if op == RENDER:
        req = json.loads(body.decode())
        w, h = int(req["width"]), int(req["height"])
        rgb = bytes(adapter.render(req["camera"], w, h))
        if len(rgb) != w * h * 3:
            raise ValueError("render returned %d bytes, expected %d" % (len(rgb), w * h * 3))
        return struct.pack("<II", w, h) + rgb
    if op == BENCH:
        # In-process stepping, timed here: the baseline the bridge's overhead is measured against.
        req = json.loads(body.decode())
        steps = int(req["steps"])
        action = [0.0] * dims.get("act", 0)
        t0 = time.perf_counter()
        for _ in range(steps):
            adapter.step(action)
        return json.dumps({"steps": steps, "seconds": time.perf_counter() - t0}).encode()
    if op == EXPERT:
        return _f64s(adapter.expert_action())
    extra = getattr(adapter, "handle_extra", None)
    if extra is not None:  # environment-specific opcodes (11 and up); None = not one of its own
        answer = extra(op, body)
        if answer is not None:
            return bytes(answer)
    raise ValueError("unknown opcode %d" % op)


def serve(adapter):
    """Answer requests until CLOSE or end of input."""
    proto_out = _PROTO_OUT
    inp = sys.stdin.buffer
    dims = {}
    while True:
        head = _read_exact(inp, 4)
        if head is None:
            return
        (n,) = struct.unpack("<I", head)
        payload = _read_exact(inp, n)
        if payload is None or n == 0:
            return
        op, body = payload[0], payload[1:]
        if op == CLOSE:
            _write_frame(proto_out, bytes([OK]))
            return
        try:
            answer = bytes([OK]) + _handle(adapter, op, body, dims)
        except Exception as e:  # the error goes back to the caller, the process keeps serving
            traceback.print_exc(file=sys.stderr)
            answer = bytes([ERR]) + ("%s: %s" % (type(e).__name__, e)).encode()
        _write_frame(proto_out, answer)
