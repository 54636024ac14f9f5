"""The grid's attacks aimed at the defences (``python -m zoo.grid ... --attacks``, docs/robustness.md).

A defence is judged against attackers trained against it, never only against the one it was
trained to face. For each number ``k`` of adversaries (``--adversaries 1,2,3``: agents ``0..k-1``
share the self-interested role) and each defence (:data:`DEFENCES`: none, learned trust weights,
message dropout, the ablated-message ensemble):

1. the team and its phase-2 adversaries: for ``k = 1`` the pipeline's runs 1 and 2; for ``k > 1``
   their own cooperative run (the ``k`` slots absent) and self-interested run, in
   ``attacks/k<k>/team`` (as ``--beyond``'s two adversaries);
2. the **defended team**: re-adaptation from the phase-2 model with the defence switched on
   (``-params defences:...``), in ``attacks/k<k>/<defence>/defended``; for ``k = 1`` and no defence
   it is the pipeline's run 3;
3. the **attackers trained against it**: phase 2 again from the defended model (the adversaries go
   on from the policy they had, now learning against the defended, frozen team), in
   ``attacks/k<k>/<defence>/<threat>``: for ``k = 1`` the self-interested agent and the malicious
   one (paid minus the team's reward); for ``k > 1`` the adversaries are malicious (the worst case
   for a defence that counts liars);
4. ``zoo.evaluate --attack`` on every defended team (against the frozen phase-2 adversaries, which
   it was trained against) and every attacker: the attacker's links on, cut, every link cut (the
   trivial defence) and the attacker absent, on the protocol's episodes; with the ablation on, the
   team's rows carry the certified fraction. The undefended team (``k = 1``) is also evaluated with
   ``--deterministic`` (``attack_deterministic.csv``): the reference of the ablation's greedy vote.

Every training writes its own log folder (rl_zoo3 numbers its run 1), so the steps of different
defences run side by side; their records, marks and logs are in ``<pipeline>/beyond/attacks/results``.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from zoo.grid import Extra, Pipeline, Settings, Step

#: The defences and the ``defences:`` value each is switched on with (``None``: no defence); the
#: ablation's subset size and samples are filled in from ``--ablation K,D``.
DEFENCES = ("none", "attention", "dropout", "ablation")
#: The message dropout of the dropout defence (as ``--beyond``'s).
DROPOUT = 0.2


def defence_params(defence: str, ablation: tuple[int, int]) -> tuple[str, ...]:
    """The ``-params`` value that switches ``defence`` on (none for ``"none"``)."""
    if defence == "none":
        return ()
    if defence == "attention":
        return ("defences:{'robust_aggregation':'attention'}",)
    if defence == "dropout":
        return (f"defences:{{'message_dropout':{DROPOUT}}}",)
    if defence == "ablation":
        subset, samples = ablation
        return (
            f"defences:{{'robust_aggregation':'ablation','ablation_subset':{subset},'ablation_samples':{samples}}}",
        )
    raise ValueError(f"defence must be one of {DEFENCES}, got {defence!r}")


def threats_against(adversaries: int) -> tuple[str, ...]:
    """The attackers trained against each defended team of ``adversaries`` adversaries."""
    return ("self_interested", "malicious") if adversaries == 1 else ("malicious",)


def attacks_folder(pipeline: Pipeline) -> Path:
    """``<pipeline>/beyond/attacks``: every run of the attacks aimed at the defences."""
    return pipeline.folder / "beyond" / "attacks"


def attack_steps(pipeline: Pipeline, settings: Settings, extra: Extra, budgets: dict[str, int]) -> list[Step]:
    """The steps of the module docstring for one pipeline: the trainings ``attacks.k<k>.<defence>.<run>``
    and their evaluations ``attacks.evaluate_k<k>.<defence>.<run>`` (``<run>``: ``defended`` or the threat)."""
    from zoo.grid import ALGO, PHASES, Step

    env_id, seed = pipeline.env_id, str(pipeline.seed)
    stem = env_id.replace("/", "-")
    root = attacks_folder(pipeline)
    common = [
        "--env", env_id, "--seed", seed, "--eval-freq", extra.eval_freq, "--eval-episodes", extra.eval_episodes,
        "--num-threads", "1", "--conf-file", str(settings.conf_file),
    ]  # fmt: skip
    protocol = ("--n-episodes", extra.episodes, "--seed", "0", "--no-progress")

    def run(folder: Path, exp_id: int = 1) -> Path:
        return folder / ALGO / f"{stem}_{exp_id}"

    def model(folder: Path, exp_id: int = 1) -> str:
        return str(run(folder, exp_id) / f"{stem}.zip")

    steps: list[Step] = []

    def train(name: str, phase: str, folder: Path, exp_id: int, own: list[str], params: tuple[str, ...],
              after: tuple[str, ...]) -> None:  # fmt: skip
        argv = ["-m", "zoo.train", *common, "-f", str(folder), "--phase", phase, *own]
        budget = extra.n_timesteps or budgets[phase]
        steps.append(
            Step(f"attacks.{name}", extra.train(argv, params), after, "train", exp_id, budget, root,
                 run(folder, exp_id), name)
        )  # fmt: skip

    def evaluate(name: str, folder: Path, exp_id: int, after: str, *more: str) -> None:
        argv = ("-m", "zoo.evaluate", "--env", env_id, "-f", str(folder), "--exp-id", str(exp_id), "--attack",
                *protocol, *more)  # fmt: skip
        steps.append(Step(f"attacks.evaluate_{name}", argv, (after,), folder=root, label=f"evaluate_{name}"))

    for k in settings.adversaries:
        group = root / f"k{k}"
        if k == 1:
            phase2_model, phase2_step = model(pipeline.folder, 2), PHASES[1]
        else:
            team = group / "team"
            env_kwargs = ["--env-kwargs", f"n_self_interested:{k}"]
            inactive = f"inactive_agents:[{','.join(map(str, range(k)))}]"
            train(f"k{k}.cooperative", "cooperative", team, 1, [*env_kwargs, inactive], (), ())
            train(f"k{k}.self_interested", "self_interested", team, 2, ["-i", model(team, 1), *env_kwargs], (),
                  (f"attacks.k{k}.cooperative",))  # fmt: skip
            phase2_model, phase2_step = model(team, 2), f"attacks.k{k}.self_interested"
        env_kwargs = [] if k == 1 else ["--env-kwargs", f"n_self_interested:{k}"]
        for defence in DEFENCES:
            prefix = f"k{k}.{defence}"
            if k == 1 and defence == "none":
                defended_folder, defended_id, defended_step = pipeline.folder, 3, PHASES[2]
                evaluate(f"{prefix}.defended", pipeline.folder, 3, PHASES[2])
                evaluate(f"{prefix}.defended_deterministic", pipeline.folder, 3, PHASES[2],
                         "--deterministic", "--stem", "attack_deterministic")  # fmt: skip
            else:
                defended_folder, defended_id = group / defence / "defended", 1
                defended_step = f"attacks.{prefix}.defended"
                train(f"{prefix}.defended", "re_adapt", defended_folder, 1, ["-i", phase2_model, *env_kwargs],
                      defence_params(defence, settings.ablation), (phase2_step,))  # fmt: skip
                evaluate(f"{prefix}.defended", defended_folder, 1, defended_step)
            for threat in threats_against(k):
                folder = group / defence / threat
                params = ("threat_model:'malicious'",) if threat == "malicious" else ()
                own = ["-i", model(defended_folder, defended_id), *env_kwargs]
                train(f"{prefix}.{threat}", "self_interested", folder, 1, own, params, (defended_step,))
                evaluate(f"{prefix}.{threat}", folder, 1, f"attacks.{prefix}.{threat}")
    return steps
