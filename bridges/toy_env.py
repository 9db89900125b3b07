"""A toy environment for the bridge's tests: a point mass in the plane that must reach a goal.

obs = [x, y, goal_x, goal_y]; action = [vx, vy] in [-1, 1], moving 0.05 per step; success within
0.05 of the goal. Tasks: reach-near (goals at radius 0.3) and reach-far (radius 0.8); init state i
puts the goal at angle i * 0.7 rad. Test hooks (environment variables): TOY_CRASH_AT_STEP=n exits
with status 3 at step n, TOY_HANG_AT_STEP=n sleeps forever at step n, TOY_SLOW_HELLO=s sleeps s
seconds before answering HELLO.
"""
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import dillo_bridge  # noqa: E402

RADIUS = {"reach-near": 0.3, "reach-far": 0.8}


class Toy(dillo_bridge.Adapter):
    def __init__(self):
        self.state = None
        self.steps = 0
        self.crash_at = int(os.environ.get("TOY_CRASH_AT_STEP", "-1"))
        self.hang_at = int(os.environ.get("TOY_HANG_AT_STEP", "-1"))

    def hello(self):
        time.sleep(float(os.environ.get("TOY_SLOW_HELLO", "0")))
        return {
            "name": "toy-reach",
            "obs_dim": 4,
            "action_dim": 2,
            "max_steps": 100,
            "tasks": sorted(RADIUS),
            "cameras": ["top"],
            "can_snapshot": True,
            "can_render": True,
            "has_expert": True,
        }

    def reset(self, task, init_state, seed=None):
        # The toy draws nothing at reset; a seed is accepted and changes nothing.
        if task not in RADIUS:
            raise KeyError("unknown task %r (known: %s)" % (task, ", ".join(sorted(RADIUS))))
        a = init_state * 0.7
        r = RADIUS[task]
        self.state = [0.0, 0.0, r * math.cos(a), r * math.sin(a)]
        self.steps = 0
        return list(self.state)

    def step(self, action):
        if self.state is None:
            raise RuntimeError("step before reset")
        self.steps += 1
        if self.steps == self.crash_at:
            os._exit(3)
        if self.steps == self.hang_at:
            time.sleep(3600)
        x, y, gx, gy = self.state
        vx, vy = (max(-1.0, min(1.0, a)) for a in action)
        x, y = x + 0.05 * vx, y + 0.05 * vy
        self.state = [x, y, gx, gy]
        d = math.hypot(gx - x, gy - y)
        return list(self.state), -d, d < 0.05, False, self.steps >= 100

    def expert_action(self):
        x, y, gx, gy = self.state
        return [max(-1.0, min(1.0, 5.0 * (gx - x))), max(-1.0, min(1.0, 5.0 * (gy - y)))]

    def privileged(self):
        x, y, gx, gy = self.state
        return {
            "step": self.steps,
            "hand": [x, y, 0.0],
            "object_pos": [x, y, 0.0],
            "goal": [gx, gy, 0.0],
            "objects": {"mass": [x, y, 0.0]},
            "success": math.hypot(gx - x, gy - y) < 0.05,
        }

    def snapshot(self):
        return list(self.state) + [float(self.steps)]

    def restore(self, values):
        if len(values) != 5:
            raise ValueError("a toy state has 5 values, got %d" % len(values))
        self.state = list(values[:4])
        self.steps = int(values[4])

    def render(self, camera, width, height):
        if camera != "top":
            raise KeyError("unknown camera %r" % camera)
        x, y = self.state[0], self.state[1]
        px, py = int((x + 1) / 2 * (width - 1)), int((1 - (y + 1) / 2) * (height - 1))
        img = bytearray(width * height * 3)
        if 0 <= px < width and 0 <= py < height:
            i = (py * width + px) * 3
            img[i:i + 3] = b"\xff\xff\xff"
        return bytes(img)


if __name__ == "__main__":
    print("toy env starting (this line goes to stderr, not the protocol)")
    dillo_bridge.serve(Toy())
