"""The paper's Table I in simulation: 10 seeded 30 s hover-gust flights per controller and gust direction.

    .venv/bin/python benchmarks/evaluate_policies.py [--seeds 10] [--directions 0 90 225]
        [--controllers baseline wind-unaware wind-aware wind-feedforward] [--drag-spread 0.3]
        [--policy wind-aware=DIR ...]

Every flight goes through ``flowdrone fly``'s own path with the wind estimated from the synthetic MAST.
``--drag-spread 0.3`` flies each seed with the simulated vehicle's drag scaled by a factor drawn from
U(0.7, 1.3) (the same factor for every controller on that seed), while the feedforward controller keeps
the nominal model, as a real one would. Prints Markdown tables.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from flowdrone_app.campaign.evaluate import METRICS, evaluate, table_markdown


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--directions", type=float, nargs="+", default=[0.0, 90.0, 225.0])
    ap.add_argument(
        "--controllers", nargs="+", default=["baseline", "wind-unaware", "wind-aware", "wind-feedforward"]
    )
    ap.add_argument("--drag-spread", type=float, default=0.0)
    ap.add_argument("--policy", action="append", default=[], help="controller=DIR")
    args = ap.parse_args()
    policies = {k: Path(v) for k, v in (p.split("=", 1) for p in args.policy)}
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    for direction in args.directions:
        if args.drag_spread > 0:
            # one drag factor per seed, the same for all controllers
            rng = np.random.default_rng(7)
            scales = rng.uniform(1 - args.drag_spread, 1 + args.drag_spread, len(seeds))
            merged: dict[str, dict[str, list[float]]] = {}
            for seed, k in zip(seeds, scales, strict=True):
                r = evaluate(
                    args.controllers,
                    [seed],
                    direction_deg=direction,
                    overrides=[f"sim.drag_scale={k}"],
                    policies=policies,
                )
                for c, rows in r.items():
                    for m, v in rows.items():
                        merged.setdefault(c, {}).setdefault(m, []).extend(v)
            res = merged
        else:
            res = evaluate(args.controllers, seeds, direction_deg=direction, policies=policies)
        spread = (
            f", drag x U({1 - args.drag_spread:.1f}, {1 + args.drag_spread:.1f})" if args.drag_spread else ""
        )
        print(f"\n### gust toward {direction:.0f} deg, {len(seeds)} seeds ({seeds[0]}-{seeds[-1]}){spread}\n")
        print(table_markdown(res))
        fb = {c: int(sum(r["fallback_ticks"])) for c, r in res.items()}
        print(f"\nfallback ticks (all flights): {fb}; metrics: {', '.join(METRICS)}")


if __name__ == "__main__":
    main()
