"""An example control loop steered by `dillo serve`.

The policy here is a stand-in (random latent and Gaussian candidate chunks of the service's
dimensions); put your own policy's encoder and chunk sampler in `encode` and `propose`.

    dillo serve &                              # the shipped drawer-open critic on 127.0.0.1:8090
    python3 clients/python/example_loop.py --url http://127.0.0.1:8090 --decisions 20

The stand-in's latents are random, so a service that knows its judge's training statistics refuses
most of its candidates as out of distribution (and falls back): a real encoder's are not.
"""
import argparse
import os
import random
import time

from dillo_client import DilloClient


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8090")
    ap.add_argument("--token", default=os.environ.get("DILLO_SERVE_TOKEN"),
                    help="bearer token of a protected service (default: $DILLO_SERVE_TOKEN)")
    ap.add_argument("--decisions", type=int, default=20)
    ap.add_argument("--n", type=int, default=5, help="candidates per decision")
    ap.add_argument("--deadline-ms", type=float, default=None,
                    help="deadline per decision (default 50 ms, or 2000 ms with --describe: a "
                         "description is a language-model decode, hundreds of ms on a CPU)")
    ap.add_argument("--describe", action="store_true", help="describe the selected candidate")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    client = DilloClient(args.url, token=args.token)
    info = client.info()
    if args.describe and not info["describes"]:
        ap.error(f"the service's judge ({info['verdict_mode']}) gives no descriptions: start it "
                 "with `dillo serve --judge student`, or leave out --describe")
    deadline = args.deadline_ms if args.deadline_ms is not None else (2000.0 if args.describe else 50.0)
    print(f"student {info['student_id']} on {info['backbone']} ({info['verdict_mode']}): "
          f"D_z={info['latent_dim']}, chunk={info['chunk_dim']}, tasks={info['tasks']}; "
          f"deadline {deadline:g} ms")
    rng = random.Random(args.seed)

    def encode(obs):  # your policy's z_t = E(o_t)
        return [rng.gauss(0.0, 1.0) for _ in range(info["latent_dim"])]

    def propose(z, n):  # your policy's n candidate chunks
        return [[max(-1.0, min(1.0, rng.gauss(0.0, 0.5))) for _ in range(info["chunk_dim"])] for _ in range(n)]

    refused = fallbacks = late = ood = 0
    for t in range(args.decisions):
        z = encode(None)
        candidates = propose(z, args.n)
        t0 = time.perf_counter()
        answer = client.evaluate(z, candidates, deadline_ms=deadline,
                                 descriptions="selected" if args.describe else None)
        ms = (time.perf_counter() - t0) * 1e3
        chosen = answer["selected"]
        chunk = candidates[chosen]  # execute this chunk on the robot
        refused += sum(c["verdict"] == "negative" for c in answer["candidates"])
        fallbacks += answer["fallback"]
        late += answer["deadline_missed"]
        ood += sum(c.get("out_of_distribution", False) for c in answer["candidates"])
        text = answer["candidates"][chosen]["description"]
        print(f"decision {t:3d}: execute candidate {chosen} (p={answer['candidates'][chosen]['p_positive']}, "
              f"fallback={answer['fallback']}) in {ms:.1f} ms" + (f": {text}" if text else ""))
    print(f"{args.decisions} decisions: {refused} candidates refused, {ood} out of distribution, "
          f"{fallbacks} fallbacks, {late} deadlines missed")


if __name__ == "__main__":
    main()
