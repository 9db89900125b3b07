"""Steps per second of Python MetaWorld, measured like `dillo sim bench` (for comparison only).

Usage (in a throw-away venv; not part of dillo's own set-up):
    python -m venv /tmp/mw && /tmp/mw/bin/pip install metaworld==3.1.1 mujoco==3.17.0
    /tmp/mw/bin/python scripts/bench_python_metaworld.py --steps 5000

MetaWorld 3.1.1 pins mujoco 3.3.0; on 3.17 a weld constraint has 12 data values, so the mocap weld is
written to the first 11 only (the same fix the native port applies). The timed loop replays
pre-recorded scripted-expert actions, so it measures env.step alone.
"""
import argparse
import time

import numpy as np
import mujoco
import metaworld
from metaworld.sawyer_xyz_env import SawyerMocapBase
from metaworld.policies import (
    SawyerDrawerOpenV3Policy,
    SawyerSoccerV3Policy,
    SawyerSweepIntoV3Policy,
)


def reset_mocap_welds(self):
    if self.model.nmocap > 0 and self.model.eq_data is not None:
        for i in range(self.model.eq_data.shape[0]):
            if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                self.model.eq_data[i][:11] = np.array(
                    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0]
                )


SawyerMocapBase.reset_mocap_welds = reset_mocap_welds

POLICIES = {
    "drawer-open-v3": SawyerDrawerOpenV3Policy,
    "soccer-v3": SawyerSoccerV3Policy,
    "sweep-into-v3": SawyerSweepIntoV3Policy,
}


def bench(task, steps):
    mt1 = metaworld.MT1(task, seed=42)
    env = mt1.train_classes[task]()
    policy = POLICIES[task]()
    tasks = mt1.train_tasks
    env.set_task(tasks[0])
    obs, _ = env.reset()
    actions, episode = [], 0
    while len(actions) < steps:
        a = policy.get_action(obs)
        obs, _, _, truncated, _ = env.step(a)
        actions.append((episode, a))
        if truncated:
            episode += 1
            env.set_task(tasks[episode % len(tasks)])
            obs, _ = env.reset()
    current = 0
    env.set_task(tasks[0])
    env.reset()
    start = time.perf_counter()
    for ep, a in actions:
        if ep != current:
            current = ep
            env.set_task(tasks[current % len(tasks)])
            env.reset()
        env.step(a)
    secs = time.perf_counter() - start
    print(f"task={task} steps={steps} steps_per_s={steps / secs:.0f} wall_s={secs:.3f} "
          f"(python metaworld {metaworld.__version__ if hasattr(metaworld, '__version__') else '3.1.1'}, "
          f"mujoco {mujoco.__version__})")


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--task", default=None)
    args = p.parse_args()
    for t in [args.task] if args.task else POLICIES:
        bench(t, args.steps)
