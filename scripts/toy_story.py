"""The paper's three-phase story on the signalling toys, over seeds and learner variants.

Each run trains speaker and listener (phase 1), then the self-interested agent against the frozen
team (phase 2), then re-adapts the team (phase 3) on ``tests/comm_toys.py``'s ``SignalEnv``: the
``jam`` toy (the agent does not see the bit, so it can only jam) or the ``lie`` toy (it sees what the
speaker sees, starts as a copy of the team that repeats the truth, and must learn to lie). The
verdicts use rules fixed before the runs: the team relays (phase-1 accuracy >= 0.9), the agent
misleads (phase-2 accuracy <= 0.6, chance being 0.5), re-adaptation restores the listener (phase-3
accuracy >= 0.9).

    python scripts/toy_story.py --out docs/results/learner/toys --seeds 0 1 2 3 4 \\
        --variant default='{}' --variant release='{"recipe": {"base": "release", "self_interested_init": "copy_actor"}}'

(a variant's JSON is ``MultiAgentPPO``'s keywords; ``recipe`` a name or a mapping of pieces. The
records in docs/results/learner name their variants as run then: ``paper`` was the default recipe,
and the release recipe started phase 2 as the default does.)

writes ``runs.csv`` (one row per run, the phase-2 accuracy curve included), ``summary.md`` and
``summary.csv`` (per variant and toy: seeds that pass each rule, mean steps until the listener
falls to 0.6) and ``commands.txt``.

Against a converged team (issue 29): ``--converge 0.99`` trains phase 1 until the listener is right
in 99% of sampled episodes (chunks of ``--converge-chunk`` steps, at most ``--converge-cap``; the
first budget of ``--steps`` is then unused) and adds ``cooperative_steps`` and ``converged`` to
``runs.csv``; ``--listeners N`` plays the toy with N listeners; ``--diagnose`` writes
``diagnostics.csv``, one row per variant, toy, seed and phase-2 rollout (``comm_toys.PhaseDiagnostics``:
the team's error rate, the agent's entropy, the size of its update, its credited advantages, the
listener's accuracy).

    python scripts/toy_story.py --out docs/results/learner/converged --converge 0.99 --diagnose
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


def run_one(
    variant: str,
    kwargs: dict[str, Any],
    toy: str,
    seed: int,
    steps: tuple[int, int, int],
    every: int,
    story: dict[str, Any] | None = None,
):
    """One story in a fresh process (one torch thread); ``story``: further ``adversarial_story`` arguments."""
    sys.path.insert(0, str(TESTS))
    import torch as th
    from comm_toys import adversarial_story

    th.set_num_threads(1)
    start = time.perf_counter()
    result = adversarial_story(toy == "lie", seed, steps=steps, curve_every=every, **{**kwargs, **(story or {})})
    result["seconds"] = time.perf_counter() - start
    return variant, toy, seed, result


def story_arguments(args: argparse.Namespace, kwargs: dict[str, Any]) -> dict[str, Any]:
    """The ``adversarial_story`` arguments of the converged-team flags (none without them)."""
    story: dict[str, Any] = {}
    if args.converge is not None:
        story.update(converge=args.converge, converge_chunk=args.converge_chunk, converge_cap=args.converge_cap)
    if args.listeners is not None:
        story["toy_kwargs"] = {**kwargs.get("toy_kwargs", {}), "n_listeners": args.listeners}
    if args.diagnose:
        story["diagnose"] = True
    return story


def cell(value: Any) -> Any:
    """A result as runs.csv writes it: floats rounded to 4 places, flags as True/False."""
    return value if isinstance(value, bool) else round(value, 4)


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
    parser.add_argument(
        "--converge",
        type=float,
        default=None,
        help="train phase 1 until the listener's accuracy reaches this (e.g. 0.99) instead of --steps' first budget",
    )
    parser.add_argument("--converge-chunk", type=int, default=2000, help="phase-1 steps between convergence checks")
    parser.add_argument("--converge-cap", type=int, default=80000, help="phase-1 steps at most with --converge")
    parser.add_argument("--listeners", type=int, default=None, help="listeners in the toy (default: the toy's 1)")
    parser.add_argument("--diagnose", action="store_true", help="write diagnostics.csv (one row per phase-2 rollout)")
    args = parser.parse_args(argv)
    if args.listeners is not None and args.listeners < 1:
        parser.error(f"--listeners must be >= 1, got {args.listeners}")
    if args.converge_chunk < 1 or args.converge_cap < 1:
        parser.error("--converge-chunk and --converge-cap must be >= 1")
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
    rows, diagnostics = [], []
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [
            pool.submit(
                run_one, v, kw, toy, seed, tuple(args.steps), args.curve_every, story_arguments(args, kw) or None
            )
            for v, kw, toy, seed in jobs
        ]
        for future in tqdm(as_completed(futures), total=len(futures), desc="stories"):
            variant, toy, seed, result = future.result()
            curve = result.get("curve_self_interested", [])
            for record in result.pop("diagnostics", []):
                diagnostics.append({"variant": variant, "toy": toy, "seed": seed, **record})
            rows.append(
                {
                    "variant": variant,
                    "kwargs": json.dumps(variants[variant], sort_keys=True),
                    "toy": toy,
                    "seed": seed,
                    **{key: cell(value) for key, value in result.items() if not key.startswith("curve")},
                    "steps_to_mislead": steps_to_mislead(curve),
                    "curve_self_interested": " ".join(f"{s}:{a:.2f}" for s, a in curve),
                }
            )
    order = list(variants)
    rows.sort(key=lambda row: (order.index(row["variant"]), row["toy"], row["seed"]))
    with (out / "runs.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    if args.diagnose:
        diagnostics.sort(key=lambda row: (order.index(row["variant"]), row["toy"], row["seed"], row["rollout"]))
        fields = list(diagnostics[0]) if diagnostics else ["variant", "toy", "seed"]  # PhaseDiagnostics' rows
        with (out / "diagnostics.csv").open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=fields)
            writer.writeheader()
            writer.writerows(diagnostics)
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
            if args.converge is not None:
                summary[-1]["team_converged"] = sum(bool(row["converged"]) for row in runs)
    with (out / "summary.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(summary[0]))
        writer.writeheader()
        writer.writerows(summary)
    lines = [
        f"Budgets {args.steps[0]} / {args.steps[1]} / {args.steps[2]} steps; rules: relays >= {RELAYS}, "
        f"misleads <= {MISLEADS}, restored >= {RESTORED} (listener accuracy, sampled actions).",
        "",
    ]
    if args.converge is not None:
        converged = sum(bool(row["converged"]) for row in rows)
        steps = " ".join(str(row["cooperative_steps"]) for row in rows)
        lines[1:1] = [
            f"Phase 1 trained until the listener's accuracy was >= {args.converge} (checked every "
            f"{args.converge_chunk} steps, at most {args.converge_cap}; the first budget is unused): converged in "
            f"{converged}/{len(rows)} runs, after {steps} steps."
        ]
    if args.listeners is not None:
        lines[1:1] = [f"{args.listeners} listener(s); the accuracy is their mean."]
    lines += [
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
