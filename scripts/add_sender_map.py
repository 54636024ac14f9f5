"""Give a checkpoint's self-interested agents a sender map (``sb3_advcomm.sender_map``).

    python scripts/add_sender_map.py RUN/AdvComm-PathPlanningMedium-v0.zip --seed 0 [--out OUT.zip]

Loads the model, adds one learned matrix per graph filter layer through which the self-interested
agents' messages pass (random feature permutations drawn with ``--seed``), keeps every other
parameter and its optimizer state, and saves it over the checkpoint (or to ``--out``). Used to start
the self-interested phase with the maps from a team trained without them: apply it to a phase-1
model, then train phase 2 from it (``zoo.train -i``, or a grid whose phase-1 run it is).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.sender_map import add_sender_map


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path, help="a MultiAgentPPO .zip")
    parser.add_argument("--seed", type=int, required=True, help="seed of the permutations")
    parser.add_argument("--out", type=Path, default=None, help="where to save (default: over the checkpoint)")
    args = parser.parse_args(argv)
    if not args.checkpoint.is_file():
        parser.error(f"checkpoint {args.checkpoint} does not exist")
    model = add_sender_map(MultiAgentPPO.load(args.checkpoint, device="cpu"), seed=args.seed)
    out = args.out or args.checkpoint
    model.save(out)
    print(f"{args.checkpoint}: sender maps added (seed {args.seed}) -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
