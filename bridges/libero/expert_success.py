"""Run the scripted experts in-process (no bridge) and measure their success.

  .cache/dillo/libero-venv/bin/python bridges/libero/expert_success.py \
      --suites libero_object --episodes 10 --out /tmp/expert_object.json

Episode k of a task starts from init state k (k < 50). Prints per-task and per-suite success and
the seconds per env step (expert included), and writes a JSON summary to --out.
"""
import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import libero_adapter  # noqa: E402  (imports dillo_bridge first)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--suites", default="libero_object")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--first", type=int, default=0, help="first init state")
    ap.add_argument("--tasks", default="", help="comma list of task-name substrings to keep")
    ap.add_argument("--max-steps", type=int, default=0,
                    help="steps per episode (default: the suite's, libero_adapter.max_steps)")
    ap.add_argument("--out", default="")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args()
    suites = [s for s in args.suites.split(",") if s]
    ad = libero_adapter.LiberoAdapter(suites)
    keep = [k for k in args.tasks.split(",") if k]
    names = [n for n in ad.task_names if not keep or any(k in n for k in keep)]
    summary = {"episodes_per_task": args.episodes,
               "max_steps": args.max_steps or {s: libero_adapter.max_steps(s) for s in suites}, "tasks": {},
               "suites": {}}
    t_all = time.perf_counter()
    for name in names:
        t_task = time.perf_counter()
        ad.reset(name, 0)
        has_expert = True
        try:
            ad.expert_action()
        except ValueError as e:
            has_expert = False
            print("%s: no expert (%s)" % (name, e), flush=True)
        wins, steps_used, step_time, nsteps = 0, [], 0.0, 0
        if has_expert:
            for ep in range(args.episodes):
                init = args.first + ep
                ad.reset(name, init)
                ok = False
                horizon = args.max_steps or libero_adapter.max_steps(name.split("/")[0])
                for t in range(horizon):
                    t0 = time.perf_counter()
                    a = ad.expert_action()
                    _, _, ok, _, _ = ad.step(a)
                    step_time += time.perf_counter() - t0
                    nsteps += 1
                    if ok:
                        break
                wins += ok
                steps_used.append(t + 1 if ok else None)
                if args.verbose:
                    print("  %s init %d: %s in %d steps (expert phase %d, retries %d)"
                          % (name, init, "success" if ok else "fail", t + 1, ad.expert.phase,
                             ad.expert.retries), flush=True)
        rec = {"has_expert": has_expert, "successes": wins, "episodes": args.episodes if has_expert else 0,
               "steps_to_success": steps_used,
               "seconds_per_step": step_time / nsteps if nsteps else None,
               "seconds": time.perf_counter() - t_task}
        summary["tasks"][name] = rec
        if has_expert:
            print("%-95s %2d/%2d  %.1f ms/step" % (name, wins, args.episodes,
                                                  1000 * rec["seconds_per_step"]), flush=True)
    for s in suites:
        recs = [r for n, r in summary["tasks"].items() if n.startswith(s + "/")]
        covered = [r for r in recs if r["has_expert"]]
        succ = sum(r["successes"] for r in covered)
        eps = sum(r["episodes"] for r in covered)
        steps = sum(r["seconds_per_step"] for r in covered if r["seconds_per_step"])
        summary["suites"][s] = {"tasks": len(recs), "tasks_with_expert": len(covered),
                                "successes": succ, "episodes": eps,
                                "success_rate": succ / eps if eps else None,
                                "mean_seconds_per_step": steps / len(covered) if covered else None}
        if recs:
            print("suite %s: %d/%d = %.1f%% over %d tasks with an expert (of %d)" % (
                s, succ, eps, 100.0 * succ / max(eps, 1), len(covered), len(recs)), flush=True)
    summary["seconds"] = time.perf_counter() - t_all
    if args.out:
        with open(args.out, "w") as f:
            json.dump(summary, f, indent=1)
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
