"""``python -m zoo.train``: rl_zoo3's train command for ``ppo_advcomm``, with ``--phase``.

Every rl_zoo3 train flag works. Added: ``--phase cooperative|self_interested|re_adapt`` (default
``cooperative``) picks the phase's settings from the hyperparameter file; ``--deterministic-eval``
makes the periodic evaluation greedy (default: sampled actions, as the paper's protocol);
``--tuning-objective role_return|comms_gap|adv_gain`` picks what an ``-optimize`` trial is scored by
(zoo/tuning.py); ``--no-resume`` starts a new run folder even when the command has an unfinished
run to continue (zoo/resume.py); ``--conf-file`` defaults to ``hyperparams/ppo_advcomm.yml``,
``--algo`` to ``ppo_advcomm``, ``--save-freq`` to ``zoo.resume.DEFAULT_SAVE_FREQ`` (the exact-resume
checkpoint's period; -1 turns it off) and ``--n-eval-envs`` to ``--eval-episodes`` (evaluation
episodes run side by side in the batched env). Bad input (flags, the conf file's keys, policy and env
kwargs, the ``-i`` checkpoint) is a one-line error before anything is written (zoo/validation.py).
See docs/zoo.md.
"""

from __future__ import annotations

import argparse
import difflib
import os
import sys
from typing import Any, NamedTuple

import gymnasium as gym

from sb3_advcomm.roles import PHASES
from zoo.errors import ZooError, user_errors
from zoo.hyperparams import PHASES_NEEDING_CHECKPOINT, check_phase_name
from zoo.registration import ALGO, DEFAULT_CONF_FILE, import_gym_packages, register, with_defaults
from zoo.resume import DEFAULT_SAVE_FREQ
from zoo.tuning import TUNING_OBJECTIVES, check_tuning_objective

#: Most evaluation envs created by default (``--n-eval-envs``).
MAX_DEFAULT_EVAL_ENVS = 16

EXTRA_HELP = f"""zoo.train adds to rl_zoo3's train flags (below):
  --phase {{{",".join(PHASES)}}}
                        training phase (default: cooperative); {", ".join(PHASES_NEEDING_CHECKPOINT)} need -i
  --deterministic-eval  greedy actions in the periodic evaluation (default: sampled, as the paper's protocol)
  --tuning-objective {{{",".join(TUNING_OBJECTIVES)}}}
                        what an -optimize trial is scored by (default: role_return, the learning role's
                        return; comms_gap: the cooperative team's return with links on minus links cut;
                        adv_gain: the self-interested phase's objective with the agent's messages on
                        minus cut)
  --no-resume           start a new run folder even if this command has an unfinished (killed) run,
                        which it otherwise continues from its last checkpoint
  --save-freq N         rl_zoo3's flag: here the period (env steps) of the exact-resume checkpoint in
                        <run>/checkpoints/ (default {DEFAULT_SAVE_FREQ}; -1 or 0: none, the run cannot be
                        resumed); given, each checkpoint's model is also kept as rl_model_<steps>_steps.zip
  --conf-file defaults to {DEFAULT_CONF_FILE}
  --algo defaults to {ALGO}; --n-eval-envs defaults to --eval-episodes (at most {MAX_DEFAULT_EVAL_ENVS})
"""


def postgresql_url(url: str) -> str:
    """A ``postgresql://`` storage URL with the driver named when only psycopg2 is installed.

    SQLAlchemy 2.1 reads a bare ``postgresql://`` as psycopg 3; the ``zoo`` extra installs
    psycopg2-binary, so the URL becomes ``postgresql+psycopg2://`` unless psycopg 3 is there.
    """
    import importlib.util

    if importlib.util.find_spec("psycopg") is None and importlib.util.find_spec("psycopg2") is not None:
        return "postgresql+psycopg2://" + url.split("://", 1)[1]
    return url


class Prepared(NamedTuple):
    """zoo.train's own flags and the argv left for rl_zoo3."""

    phase: str
    deterministic_eval: bool
    tuning_objective: str
    argv: list[str]
    #: Continue the command's unfinished run (False with ``--no-resume``).
    resume: bool = True
    #: ``--save-freq`` was given (else zoo.train's default was added to ``argv``).
    save_freq_given: bool = False
    #: ``--seed`` is negative (rl_zoo3 draws one): a resumed run keeps its own.
    random_seed: bool = True


#: zoo.train's options whose KEY:VALUE items rl_zoo3 evaluates as Python (its ``StoreDict``).
KEY_VALUE_OPTIONS = (("-params", "--hyperparams"), ("--env-kwargs",), ("--eval-env-kwargs",))


def check_key_values(option: str, items: list[str]) -> dict[str, Any]:
    """Each item of ``option`` must be ``KEY:VALUE`` with a Python expression for VALUE, which rl_zoo3
    evaluates: say which item is not and how to write it, rather than rl_zoo3's traceback (a bare
    string, ``recipe:release``, is the usual slip: the shell has eaten its quotes). Returns the dict
    rl_zoo3 makes of the items."""
    import rl_zoo3.utils

    values: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition(":")
        if not (key and sep):
            raise ZooError(f"{option} takes KEY:VALUE items, e.g. {option} n_steps:256; got {item!r}")
        try:
            values[key] = eval(value, vars(rl_zoo3.utils).copy())  # what rl_zoo3's StoreDict does with it
        except Exception as error:
            reason = " ".join(f"{type(error).__name__}: {error}".split())
            raise ZooError(
                f"{option} {item!r}: the value after ':' is evaluated as Python and failed "
                f"({reason}); quote strings for Python inside the shell's quotes, "
                f"e.g. {option} \"{key}:'{value}'\""
            ) from None
    return values


def prepare(argv: list[str]) -> Prepared:
    """Split off ``--phase``, ``--deterministic-eval``, ``--tuning-objective`` and ``--no-resume``, check the input
    zoo.train can check itself, and add the defaults."""
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--phase", default="cooperative")
    parser.add_argument("--deterministic-eval", action="store_true")
    parser.add_argument("--tuning-objective", default="role_return")
    parser.add_argument("--no-resume", action="store_true")
    known, rest = parser.parse_known_args(argv)
    peek = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    peek.add_argument("--algo", default=ALGO)
    peek.add_argument("--env", default=None)
    peek.add_argument("-i", "--trained-agent", default="")
    peek.add_argument("--gym-packages", nargs="+", default=[])
    peek.add_argument("--save-freq", default=None)
    peek.add_argument("--seed", default="-1")
    peek.add_argument("-conf", "--conf-file", default=None)
    peek.add_argument("-f", "--log-folder", default="logs")
    peek.add_argument("-tb", "--tensorboard-log", default="")
    peek.add_argument("--optimization-log-path", default=None)
    peek.add_argument("--storage", default=None)
    peek.add_argument("--study-name", default=None)
    # Numbers as given (rl_zoo3's parser reports one that is not an integer).
    for flag in ("--eval-episodes", "--n-eval-envs", "--n-trials", "--max-total-trials", "--n-evaluations"):
        peek.add_argument(flag, default=None)
    peek.add_argument("-n", "--n-timesteps", default=None)
    peek.add_argument("--n-startup-trials", default=None)
    peek.add_argument("--trial-id", default=None)
    peek.add_argument("-optimize", "--optimize-hyperparameters", action="store_true")
    for names in KEY_VALUE_OPTIONS:
        peek.add_argument(*names, nargs="+", default=[])
    peek.add_argument("-h", "--help", action="store_true")
    seen, _ = peek.parse_known_args(rest)
    if seen.help:
        print(EXTRA_HELP)
        return Prepared(known.phase, known.deterministic_eval, known.tuning_objective, ["--algo", ALGO, *rest])
    phase = check_phase_name(known.phase)
    check_tuning_objective(known.tuning_objective, phase)
    params, env_kwargs, eval_env_kwargs = (
        check_key_values(names[0], getattr(seen, names[-1].lstrip("-").replace("-", "_")))
        for names in KEY_VALUE_OPTIONS
    )
    if seen.algo != ALGO:
        raise ZooError(f"zoo.train trains --algo {ALGO}; use python -m rl_zoo3.train for {seen.algo!r}")
    if seen.env is None:
        raise ZooError("--env is required, e.g. --env AdvComm/Coverage-v0")
    import_gym_packages(seen.gym_packages)  # e.g. the module that registers your own wrapped env
    if seen.env not in gym.registry:
        close = difflib.get_close_matches(seen.env, list(gym.registry), n=1)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise ZooError(f"--env {seen.env} is not a registered env id{hint}")
    if seen.trained_agent:
        if not (seen.trained_agent.endswith(".zip") and os.path.isfile(seen.trained_agent)):
            raise ZooError(f"-i must name an existing .zip checkpoint, got {seen.trained_agent!r}")
    elif phase in PHASES_NEEDING_CHECKPOINT:
        raise ZooError(f"--phase {phase} continues a trained team: pass its checkpoint with -i path/to/model.zip")
    from zoo.validation import as_int, check_train_input

    # The rest (numbers, folders, hyperparameter keys, policy_kwargs, env kwargs, the checkpoint), before
    # rl_zoo3 makes a folder.
    check_train_input(seen, phase, params, env_kwargs, eval_env_kwargs)
    eval_episodes = as_int(seen.eval_episodes)
    rest = [postgresql_url(arg) if arg.startswith(("postgresql://", "postgres://")) else arg for arg in rest]
    defaults = {
        "--algo": ALGO,
        "--conf-file": DEFAULT_CONF_FILE,
        "--n-eval-envs": str(max(1, min(5 if eval_episodes is None else eval_episodes, MAX_DEFAULT_EVAL_ENVS))),
        "--save-freq": str(DEFAULT_SAVE_FREQ),
    }
    aliases = {"--conf-file": ("--conf-file", "-conf")}
    try:
        random_seed = int(seen.seed) < 0
    except ValueError:
        random_seed = False  # rl_zoo3 reports it
    return Prepared(
        phase,
        known.deterministic_eval,
        known.tuning_objective,
        with_defaults(rest, defaults, aliases),
        resume=not known.no_resume,
        save_freq_given=seen.save_freq is not None,
        random_seed=random_seed,
    )


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    with user_errors():
        prepared = prepare(argv)
        register()
        import rl_zoo3.train

        from zoo.experiment import AdvCommExperimentManager

        managers: list[AdvCommExperimentManager] = []

        def make_manager(*args: Any, **kwargs: Any) -> AdvCommExperimentManager:
            manager = AdvCommExperimentManager(
                *args,
                phase=prepared.phase,
                deterministic_eval=prepared.deterministic_eval,
                tuning_objective=prepared.tuning_objective,
                resume=prepared.resume,
                save_freq_given=prepared.save_freq_given,
                random_seed=prepared.random_seed,
                **kwargs,
            )
            managers.append(manager)
            return manager

        rl_zoo3.train.ExperimentManager = make_manager
        sys.argv = ["python -m zoo.train", *prepared.argv]
        try:
            rl_zoo3.train.train()
        finally:
            for manager in managers:
                manager.release_run()  # the run folder's lock (an in-process caller goes on)


if __name__ == "__main__":
    main()
