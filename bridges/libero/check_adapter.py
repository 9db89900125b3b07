"""Drive libero_adapter.py as a subprocess over the real bridge protocol and check its answers.

  .cache/dillo/libero-venv/bin/python bridges/libero/check_adapter.py [--task NAME] [--steps N]

Frames are a little-endian u32 length then the payload; a request is an opcode byte then its
body; an answer is a status byte (0 ok, 1 error) then its body (opcodes: dillo_bridge.py).
Checks HELLO, RESET (and a bad init state), STEP x N, PRIVILEGED, EXPERT (op 10), SNAPSHOT /
RESTORE determinism (restore, replay the same actions, compare observations bit for bit),
RENDER a 128x128 frame from each camera, CLOSE. Exit status 0 when every check passes.
"""
import argparse
import json
import os
import struct
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
HELLO, RESET, STEP, PRIVILEGED, SNAPSHOT, RESTORE, RENDER, CLOSE, BENCH = range(1, 10)
EXPERT = 10


class Bridge:
    def __init__(self, cmd, env):
        self.p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)

    def call(self, op, body=b""):
        payload = bytes([op]) + body
        self.p.stdin.write(struct.pack("<I", len(payload)) + payload)
        self.p.stdin.flush()
        head = self.p.stdout.read(4)
        if len(head) < 4:
            raise RuntimeError("adapter closed the pipe (exit %s)" % self.p.poll())
        (n,) = struct.unpack("<I", head)
        ans = self.p.stdout.read(n)
        return ans[0], ans[1:]

    def ok(self, op, body=b""):
        st, b = self.call(op, body)
        if st != 0:
            raise RuntimeError("op %d failed: %s" % (op, b.decode(errors="replace")))
        return b


def f64s(b):
    return list(struct.unpack("<%dd" % (len(b) // 8), b))


def pack(values):
    return struct.pack("<%dd" % len(values), *values)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--init-state", type=int, default=3)
    ap.add_argument("--python", default=sys.executable)
    args = ap.parse_args()
    env = dict(os.environ)
    env.setdefault("LIBERO_SUITES", args.task.split("/")[0])
    br = Bridge([args.python, os.path.join(HERE, "libero_adapter.py")], env)
    failures = []

    def check(cond, what):
        print(("PASS " if cond else "FAIL ") + what, flush=True)
        if not cond:
            failures.append(what)

    t0 = time.perf_counter()
    hello = json.loads(br.ok(HELLO))
    print("HELLO %.2fs: name=%s obs_dim=%d action_dim=%d max_steps=%d tasks=%d cameras=%s control_dt=%s"
          % (time.perf_counter() - t0, hello["name"], hello["obs_dim"], hello["action_dim"],
             hello["max_steps"], len(hello["tasks"]), hello["cameras"], hello.get("control_dt")))
    check(hello["name"] == "libero" and hello["protocol"] == 1, "hello name and protocol")
    check(args.task in hello["tasks"], "task listed in hello")
    od, ad = hello["obs_dim"], hello["action_dim"]

    t0 = time.perf_counter()
    obs = f64s(br.ok(RESET, json.dumps({"task": args.task, "init_state": args.init_state}).encode()))
    print("RESET %.2fs (first reset builds the env)" % (time.perf_counter() - t0))
    check(len(obs) == od, "reset obs has obs_dim values")
    st, msg = br.call(RESET, json.dumps({"task": args.task, "init_state": 10**6}).encode())
    check(st == 1 and b"out of range" in msg, "out-of-range init state is an error: %s" % msg.decode()[:80])
    st, msg = br.call(RESET, json.dumps({"task": "libero_object/nope", "init_state": 0}).encode())
    check(st == 1, "unknown task is an error")
    t0 = time.perf_counter()
    obs = f64s(br.ok(RESET, json.dumps({"task": args.task, "init_state": args.init_state}).encode()))
    print("RESET again %.3fs" % (time.perf_counter() - t0))

    # expert-driven steps, the first half before the snapshot
    half = args.steps // 2
    t0 = time.perf_counter()
    for _ in range(half):
        a = f64s(br.ok(EXPERT))
        ans = br.ok(STEP, pack(a))
    check(len(a) == ad, "EXPERT answers action_dim values")
    reward, flags = struct.unpack("<dB", ans[:9])
    obs = f64s(ans[9:])
    check(len(obs) == od, "step obs has obs_dim values")
    priv = json.loads(br.ok(PRIVILEGED))
    keys = ["step", "hand", "tcp", "gripper_opening", "object_pos", "object_quat", "goal", "success",
            "obj_to_target", "objects", "language"]
    check(all(k in priv for k in keys), "privileged has %s" % ",".join(keys))
    check(priv["step"] == half, "privileged step counts steps")
    check(abs(priv["hand"][0] - obs[0]) < 1e-12 and 0 <= priv["gripper_opening"] <= 1, "privileged hand matches obs")
    print("PRIVILEGED: language=%r object=%s target=%s opening=%.2f obj_to_target=%.3f objects=%d"
          % (priv["language"], priv["object"], priv["target"], priv["gripper_opening"],
             priv["obj_to_target"], len(priv["objects"])))

    snap = f64s(br.ok(SNAPSHOT))
    print("SNAPSHOT: %d values" % len(snap))
    actions, first = [], []
    for _ in range(args.steps - half):
        a = f64s(br.ok(EXPERT))
        actions.append(a)
        ans = br.ok(STEP, pack(a))
        first.append(ans)
    exp_after = f64s(br.ok(EXPERT))
    t_steps = time.perf_counter() - t0
    br.ok(RESTORE, pack(snap))
    check(json.loads(br.ok(PRIVILEGED))["step"] == half, "restore brings the step counter back")
    again, exp_again = [], []
    for a in actions:
        exp_again.append(f64s(br.ok(EXPERT)))
        again.append(br.ok(STEP, pack(a)))
    check(exp_again == actions, "after restore the expert gives the same %d actions" % len(actions))
    check(f64s(br.ok(EXPERT)) == f64s(br.ok(EXPERT)), "EXPERT twice without a STEP gives the same action")
    same = sum(x == y for x, y in zip(first, again))
    maxdiff = max(max(abs(p - q) for p, q in zip(f64s(x[9:]), f64s(y[9:]))) for x, y in zip(first, again))
    check(same == len(actions), "restore + same %d actions give bit-identical answers (%d/%d identical, max |diff| %.3g)"
          % (len(actions), same, len(actions), maxdiff))
    check(f64s(br.ok(EXPERT)) == exp_after, "expert after replay gives the same action (expert phase restored)")
    print("STEP+EXPERT round trips: %.1f ms per step" % (1000 * t_steps / args.steps))

    bench = json.loads(br.ok(BENCH, json.dumps({"steps": 100}).encode()))
    print("BENCH: %.1f ms per in-process env step (zero actions, no expert, no cameras)"
          % (1000 * bench["seconds"] / bench["steps"]))

    for cam in hello["cameras"]:
        br.ok(RENDER, json.dumps({"camera": cam, "width": 128, "height": 128}).encode())
        t0 = time.perf_counter()
        ans = br.ok(RENDER, json.dumps({"camera": cam, "width": 128, "height": 128}).encode())
        dt = time.perf_counter() - t0
        w, h = struct.unpack("<II", ans[:8])
        rgb = ans[8:]
        check((w, h) == (128, 128) and len(rgb) == 128 * 128 * 3 and len(set(rgb)) > 10,
              "render %s 128x128 (%.3f s per frame)" % (cam, dt))
        try:
            from PIL import Image
            Image.frombytes("RGB", (w, h), rgb).save("/tmp/libero_check_%s.png" % cam)
        except Exception:
            pass
    st, _ = br.call(RENDER, json.dumps({"camera": "nope", "width": 8, "height": 8}).encode())
    check(st == 1, "unknown camera is an error")
    st, _ = br.call(99)
    check(st == 1, "unknown opcode is an error")
    st, _ = br.call(CLOSE)
    check(st == 0, "close")
    try:
        rc = br.p.wait(timeout=30)
    except subprocess.TimeoutExpired:
        br.p.kill()
        rc = "killed"
    check(rc == 0, "adapter exits 0 after CLOSE (got %s)" % rc)
    print("ALL PASS" if not failures else "FAILED: %s" % failures)
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
