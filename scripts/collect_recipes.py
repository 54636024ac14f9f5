"""The default and the release's recipe side by side: ``docs/results/recipes.md``.

    python scripts/collect_recipes.py [--logs logs/reproduce] [--out docs/results] [--scale TASK=SCALE ...]
                                      [--task split_coverage --task path_planning]
                                      [--committed RECIPE:TASK=ROOT ...]

For each task, the reproductions of ``scripts/reproduce.sh`` (the library's ``"default"`` recipe: the
paper's gradients plus our pieces, the sender map among them; until issue 42 it was called ``paper``) and of
``scripts/reproduce.sh --recipe release`` (``...-seed<S>-release/``) on the same preset: Table 1's
cells (mean over seeds, per seed) and the five claims' verdicts per seed for each recipe, by the rule
of ``collect_results.py`` (a gap of more than two standard errors). The release runs' records and
figures are copied into ``<out>/recipes/<task>/seed<S>/``. ``--committed RECIPE:TASK=ROOT`` adds the
seeds whose records an earlier collection left in ``ROOT/<task>/seed<S>/`` (a fresh machine has no
``logs/``); a seed found in the logs too is taken from the logs.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np
from collect_results import CELLS, claims, gather, gather_committed, parse_scales, tally


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", type=Path, default=Path("logs/reproduce"))
    parser.add_argument("--out", type=Path, default=Path("docs/results"))
    parser.add_argument("--scale", action="append", default=[], help="SCALE, or TASK=SCALE (repeatable)")
    parser.add_argument("--task", action="append", default=[], help="default: split_coverage and path_planning")
    parser.add_argument(
        "--committed",
        action="append",
        default=[],
        help="RECIPE:TASK=ROOT: that recipe's seeds of TASK also from ROOT/TASK/seed<S>/ (repeatable)",
    )
    args = parser.parse_args()
    scales = parse_scales(args.scale)
    committed = {}
    for value in args.committed:
        match = re.fullmatch(r"(default|release):(\w+)=(.+)", value)
        if not match:
            raise SystemExit(
                f"error: --committed must be RECIPE:TASK=ROOT with RECIPE default or release; got {value!r}"
                + (" (the old 'paper' is 'default')" if value.startswith("paper:") else "")
            )
        committed[match.group(1), match.group(2)] = Path(match.group(3))
    lines = ["# Recipes side by side", ""]
    lines += ["`recipe=\"default\"` (the library's: the paper's gradients plus our pieces, docs/learner.md) against"]
    lines += ['`recipe="release"` (the release\'s trainer, SPEC.md 4a),']
    lines += ["same presets, budgets and seeds. Written by `python scripts/collect_recipes.py`.", ""]
    for task in args.task or ["split_coverage", "path_planning"]:
        gathered = {
            "default": gather(args.logs, task, scales[task]),
            "release": gather(args.logs, task, scales[task], "release", args.out / "recipes"),
        }
        for recipe, (seeds, env_ids, rows) in list(gathered.items()):
            if (recipe, task) in committed:
                old_seeds, old_ids, old_rows = gather_committed(committed[recipe, task], task)
                gathered[recipe] = ({**old_seeds, **seeds}, old_ids | env_ids, old_rows + rows)
        by_recipe = {recipe: seeds for recipe, (seeds, _, _) in gathered.items()}
        if not any(by_recipe.values()):
            continue
        env_id = sorted(set().union(*(env_ids for _, env_ids, _ in gathered.values())))
        lines += [f"## {task} ({', '.join(f'`{e}`' for e in env_id)})", ""]
        header = " | ".join(
            f"{recipe} (seeds {', '.join(map(str, sorted(seeds))) or '-'})" for recipe, seeds in by_recipe.items()
        )
        lines += [f"| cell | {header} |", "|---|---|---|"]
        for name, *_ in CELLS:
            cells = []
            for seeds in by_recipe.values():
                values = [seeds[s][name][0] for s in sorted(seeds)]
                cells.append(f"{np.nanmean(values):.1f} ({', '.join(f'{v:.1f}' for v in values)})" if values else "-")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
        for recipe, seeds in by_recipe.items():
            if not seeds:
                continue
            checked = [claims(seeds[s], task) for s in sorted(seeds)]
            lines.append(f"{recipe} recipe:")
            lines += [f"- {claim}: {tally([c[claim] for c in checked])}" for claim in checked[0]]
            lines.append("")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "recipes.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
