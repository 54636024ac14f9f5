"""The paper's three-phase story on the signalling toys, over seeds and learner variants.

Each run trains speaker and listener (phase 1), then the self-interested agent against the frozen
team (phase 2), then re-adapts the team (phase 3) on ``tests/comm_toys.py``'s ``SignalEnv``: the
``jam`` toy (the agent does not see the bit, so it can only jam) or the ``lie`` toy (it sees what the
speaker sees, starts as a copy of the team that repeats the truth, and must learn to lie). The
verdicts use rules fixed before the runs: the team relays (phase-1 accuracy >= 0.9), the agent
misleads (phase-2 accuracy <= 0.6, chance being 0.5), re-adaptation restores the listener (phase-3
accuracy >= 0.9).

    python scripts/toy_story.py --out docs/results/learner/toys --seeds 0 1 2 3 4 \\
        --variant paper='{}' --variant release='{"recipe": "release"}'

writes ``runs.csv`` (one row per run, the phase-2 accuracy curve included), ``summary.md`` and
``summary.csv`` (per variant and toy: seeds that pass each rule, mean steps until the listener
falls to 0.6) and ``commands.txt``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

TESTS = Path(__file__).resolve().parent.parent / "tests"
RELAYS, MISLEADS, RESTORED = 0.9, 0.6, 0.9


def run_one(variant: str, kwargs: dict[str, Any], toy: str, seed: int, steps: tuple[int, int, int], every: int):
    """One story in a fresh process (one torch thread)."""
    sys.path.insert(0, str(TESTS))
    import torch as th
    from comm_toys import adversarial_story

    th.set_num_threads(1)
    start = time.perf_counter()
    result = adversarial_story(toy == "lie", seed, steps=steps, curve_every=every, **kwargs)
    result["seconds"] = time.perf_counter() - start
    return variant, toy, seed, result


def steps_to_mislead(curve: list[tuple[int, float]]) -> int | None:
    """The first measured step count at which the listener's accuracy is at most :data:`MISLEADS`."""
    return next((steps for steps, accuracy in curve if accuracy <= MISLEADS), None)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--toys", nargs="+", default=["jam", "lie"], choices=["jam", "lie"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        help="NAME=JSON of MultiAgentPPO keyword arguments (repeatable); default: paper={}",
    )
    parser.add_argument("--steps", nargs=3, type=int, default=[4000, 24000, 8000], help="budget of each phase")
    parser.add_argument("--curve-every", type=int, default=2000, help="measure the accuracy every N steps")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    variants: dict[str, dict[str, Any]] = {}
    for spec in args.variant or ["paper={}"]:
        name, _, text = spec.partition("=")
        try:
            variants[name] = json.loads(text or "{}")
        except json.JSONDecodeError as error:
            parser.error(f"--variant {spec!r}: {error}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with (out / "commands.txt").open("a") as handle:
        handle.write("python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])]) + "\n")
    jobs = [(v, kw, toy, seed) for v, kw in variants.items() for toy in args.toys for seed in args.seeds]
    rows = []
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [
            pool.submit(run_one, v, kw, toy, seed, tuple(args.steps), args.curve_every) for v, kw, toy, seed in jobs
        ]
        for future in tqdm(as_completed(futures), total=len(futures), desc="stories"):
            variant, toy, seed, result = future.result()
            curve = result.get("curve_self_interested", [])
            rows.append(
                {
                    "variant": variant,
                    "kwargs": json.dumps(variants[variant], sort_keys=True),
                    "toy": toy,
                    "seed": seed,
                    **{key: round(value, 4) for key, value in result.items() if not key.startswith("curve")},
                    "steps_to_mislead": steps_to_mislead(curve),
                    "curve_self_interested": " ".join(f"{s}:{a:.2f}" for s, a in curve),
                }
            )
    rows.sort(key=lambda row: (list(variants).index(row["variant"]), row["toy"], row["seed"]))
    with (out / "runs.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    summary = []
    for variant in variants:
        for toy in args.toys:
            runs = [row for row in rows if row["variant"] == variant and row["toy"] == toy]
            fast = [row["steps_to_mislead"] for row in runs if row["steps_to_mislead"] is not None]
            summary.append(
                {
                    "variant": variant,
                    "toy": toy,
                    "seeds": len(runs),
                    "team_relays": sum(row["accuracy_cooperative"] >= RELAYS for row in runs),
                    "agent_misleads": sum(row["accuracy_self_interested"] <= MISLEADS for row in runs),
                    "team_restored": sum(row["accuracy_re_adapt"] >= RESTORED for row in runs),
                    "phase2_accuracy": " ".join(f"{row['accuracy_self_interested']:.2f}" for row in runs),
                    "mean_steps_to_mislead": round(sum(fast) / len(fast)) if fast else None,
                }
            )
    with (out / "summary.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(summary[0]))
        writer.writeheader()
        writer.writerows(summary)
    lines = [
        f"Budgets {args.steps[0]} / {args.steps[1]} / {args.steps[2]} steps; rules: relays >= {RELAYS}, "
        f"misleads <= {MISLEADS}, restored >= {RESTORED} (listener accuracy, sampled actions).",
        "",
        "| variant | toy | team relays | agent misleads | team restored | phase-2 accuracy per seed "
        "| mean steps to mislead |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in summary:
        lines.append(
            f"| {row['variant']} | {row['toy']} | {row['team_relays']}/{row['seeds']} | {row['agent_misleads']}/"
            f"{row['seeds']} | {row['team_restored']}/{row['seeds']} | {row['phase2_accuracy']} | "
            f"{row['mean_steps_to_mislead']} |"
        )
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
