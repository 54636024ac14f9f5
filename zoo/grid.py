"""``python -m zoo.grid``: the paper's pipeline over tasks x seeds x recipes, on Ray or in one process.

One pipeline (:func:`pipeline_steps`) is the three phases (cooperative, self-interested from the
team, re-adaptation from the agent), ``zoo.evaluate`` on each run and its one-way cuts, Table 1
(``zoo.table``), the training curves (``zoo.plot_training``), the white-box interpreter on phases
1 and 2 (grid-world tasks), and the records (``commands.txt``, ``timings.csv``, ``machine.txt``).
``--beyond`` adds the steps beyond the paper (:func:`beyond_steps`: sweeps, a malicious agent, two
defences, two adversaries) and an arms race (:func:`arms_race_steps`, ``--rounds K``); ``--arms-race
K`` the arms race alone: the commands scripts/beyond.sh and scripts/arms_race.sh ran. ``--attacks``
adds the attacks aimed at the defences (``zoo/grid_attacks.py``: each defence's team and the
attackers trained against it, in ``<pipeline>/beyond/attacks/``).
Every step is the same ``python -m zoo.<command>`` process that ``scripts/reproduce.sh`` ran, with
one torch thread, so a grid's numbers are those of the same pipelines run one after the other.

Engine: Ray. ``ray.init()`` starts it in this process (on loopback, dashboard off) unless
``--address HOST:PORT`` joins a cluster started with ``ray start --head`` (then every machine needs
the repository and its ``.venv`` at the same path, and ``-f`` on a filesystem they share). Each step
is a Ray task holding ``--cpus-per-step`` CPUs (and ``--gpus-per-phase`` GPUs for training) that
starts when the steps it reads have finished. A finished step is skipped when the same command runs
again; a step whose worker dies is retried, and a training step then resumes from its last exact
checkpoint (``zoo/resume.py``). ``--engine serial`` runs the steps in this process, one at a time.

Layout: ``-f LOG_FOLDER/<task>-<scale>-seed<S>[-release]/`` is one pipeline, as reproduce.sh
writes it (``ppo_advcomm/<env>_{1,2,3}``, ``results/``), so ``scripts/collect_results.py --logs
LOG_FOLDER`` gathers a grid. Each step's output goes to ``results/logs/<step>.log``; its start and
end are marked in ``results/steps/`` (what a rerun skips). The beyond steps live in
``<pipeline>/beyond/`` (``ppo_advcomm/``, ``two_adversaries/``, ``arms_race/``), each of those
folders with its own ``results/`` (records, marks, logs), as beyond.sh and arms_race.sh kept them.

Tasks: the built-in names (:data:`TASKS`) or any registered env id (sb3_advcomm's, or one that a
``--gym-packages MODULE`` registers, :func:`parse_tasks`); an env id is its own world (``--scale smoke``
makes its phases short, the other scales train its yml budgets), its settings are its entry of
``--conf-file`` or the ``default`` entry (as zoo.train's lookup), and a wrapped env has no interpreter.
``--check`` validates the command line and prints the plan (:func:`plan_lines`: each pipeline's folder,
its steps in order, which are finished, a rough wall-time estimate, :func:`step_seconds`), writing nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import ctypes
import dataclasses
import difflib
import functools
import importlib
import importlib.util
import json
import os
import platform
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from zoo.errors import ZooError, user_errors

REPO = Path(__file__).resolve().parents[1]
#: The grid-world tasks and the stem of their env ids (``AdvComm/<stem><Scale>-v0``).
GRID_TASKS = {
    "coverage": "Coverage",
    "split_coverage": "SplitCoverage",
    "path_planning": "PathPlanning",
    "split_non_shared": "SplitNonShared",
}
#: Tasks wrapped from other libraries (``sb3_advcomm.wrappers.tasks``): one registered id, any scale's
#: budgets but their own, no interpreter (it decodes grid views).
EXTERNAL_TASKS = {
    "mpe_spread": "AdvComm/MPE-SimpleSpread-v0",
    "mpe_spread_claims": "AdvComm/MPE-SpreadClaims-v0",
    "vmas_dispersion": "AdvComm/VMAS-Dispersion-v0",
}
TASKS = (*GRID_TASKS, *EXTERNAL_TASKS)
#: ``smoke``: the Mini worlds and a few thousand env steps per phase (a grid in about a minute);
#: ``mini`` / ``medium`` / ``paper``: the yml's budgets on the Mini, Medium and paper-size worlds.
SCALES = ("smoke", "mini", "medium", "paper")
#: Tasks with a Medium preset (``sb3_advcomm/envs/config.py`` MEDIUM_PRESETS).
MEDIUM_TASKS = ("coverage", "path_planning")
#: The recipes a grid trains under (``MultiAgentPPO``'s); :data:`DEFAULT_RECIPE` is the yml's own.
RECIPES = ("default", "paper", "release")
DEFAULT_RECIPE = "default"
ENGINES = ("ray", "serial")
#: Env steps per phase at ``--scale smoke`` (``-n``); its evaluation and checkpoint come every half of it.
SMOKE_TIMESTEPS = 2048
PHASES = ("cooperative", "self_interested", "re_adapt")
#: The algorithm's folder in a log folder (rl_zoo3's layout).
ALGO = "ppo_advcomm"


# ---------------------------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class Pipeline:
    """One task, scale, seed and recipe: where it lives and what its commands share."""

    task: str
    scale: str
    seed: int
    recipe: str
    folder: Path

    @property
    def env_id(self) -> str:
        return env_id_of(self.task, self.scale)

    @property
    def name(self) -> str:
        return self.folder.name

    def run_folder(self, exp_id: int) -> Path:
        return self.folder / ALGO / f"{self.env_id.replace('/', '-')}_{exp_id}"

    def model(self, exp_id: int) -> Path:
        return self.run_folder(exp_id) / f"{self.env_id.replace('/', '-')}.zip"


@dataclass(frozen=True)
class Step:
    """One command of a pipeline and the steps whose outputs it reads."""

    #: The step's name in the grid (unique in its pipeline; what ``after`` names and the view shows).
    name: str
    argv: tuple[str, ...]
    after: tuple[str, ...] = ()
    #: ``train`` steps write a run folder (``exp_id``) and may use a GPU; the others read runs.
    kind: str = "report"
    exp_id: int = 0
    #: Env steps this step trains (for the progress view), 0 when unknown or not training.
    budget: int = 0
    #: The folder whose ``results/`` holds this step's records, marks and log (None: the pipeline's).
    folder: Path | None = None
    #: A training step's run folder (None: ``<folder>/ppo_advcomm/<env>_<exp_id>``).
    run: Path | None = None
    #: The step's name in its folder's records (``timings.csv``, ``results/steps``, ``results/logs``);
    #: empty: ``name``. The arms race's steps are ``arms_race.<label>`` in the grid.
    label: str = ""

    @property
    def record(self) -> str:
        return self.label or self.name


@dataclass
class StepJob:
    """What a worker needs to run a step: no reference to this module's other objects."""

    pipeline: str
    folder: str
    step: Step
    python: str
    cwd: str
    env: dict[str, str] = field(default_factory=dict)

    @property
    def marks(self) -> Path:
        return Path(self.folder) / "results" / "steps"

    @property
    def log(self) -> Path:
        return Path(self.folder) / "results" / "logs" / f"{self.step.record}.log"


class StepFailed(RuntimeError):
    """A step's command exited with an error (its log says why); the steps after it do not run."""

    def __init__(self, pipeline: str, step: str, returncode: int, log: str) -> None:
        super().__init__(f"{pipeline}: {step} exited with status {returncode}; see {log}")
        self.pipeline, self.step, self.returncode, self.log = pipeline, step, returncode, log

    def __reduce__(self) -> tuple[type, tuple[str, str, int, str]]:
        # Ray pickles a worker's exception to the driver; the default rebuilds it from the message alone
        return type(self), (self.pipeline, self.step, self.returncode, self.log)


class StepKilled(StepFailed):
    """A step's process was killed by a signal (e.g. its machine ran out of memory): worth a retry."""


def env_id_of(task: str, scale: str) -> str:
    """The env id a task trains on at a scale (``smoke`` uses the Mini worlds); a task given as an env id
    is that id at every scale."""
    if task in EXTERNAL_TASKS:
        return EXTERNAL_TASKS[task]
    if task not in GRID_TASKS:
        return task
    stem = GRID_TASKS[task]
    suffix = {"smoke": "Mini", "mini": "Mini", "medium": "Medium", "paper": ""}[scale]
    return f"AdvComm/{stem}{suffix}-v0"


def parse_list(text: str, name: str, allowed: Sequence[str]) -> list[str]:
    """``"a,b"`` as a list of names, each in ``allowed`` (a ``ZooError`` naming ``name`` otherwise)."""
    items = [item.strip() for item in text.split(",")]
    if not text.strip() or any(not item for item in items):
        raise ZooError(f"{name} must be a comma-separated list of {', '.join(allowed)}; got {text!r}")
    unknown = [item for item in items if item not in allowed]
    if unknown:
        raise ZooError(
            f"{name}: unknown {', '.join(map(repr, unknown))}{did_you_mean(unknown, allowed)}; allowed: "
            f"{', '.join(allowed)}"
        )
    if len(set(items)) != len(items):
        raise ZooError(f"{name} names an item twice: {text!r}")
    return items


def did_you_mean(unknown: Sequence[str], candidates: Iterable[str]) -> str:
    """``" (did you mean 'x'?)"`` for the closest candidate of each unknown name ("" where none is close)."""
    candidates = list(candidates)
    close = {  # difflib's closest, else a name that holds it (``vmas``: ``vmas_dispersion``)
        item: difflib.get_close_matches(item, candidates, n=1)
        or [name for name in candidates if item.lower() in name.lower()][:1]
        for item in unknown
    }
    found = [(item, matches[0]) for item, matches in close.items() if matches]
    if not found:
        return ""
    if len(unknown) == 1:
        return f" (did you mean {found[0][1]!r}?)"
    return " (did you mean " + ", ".join(f"{match!r} for {item!r}" for item, match in found) + "?)"


def registered_env_ids() -> list[str]:
    """The env ids the zoo trains (``is_joint_env_id``): the grid tasks' and every registered wrapped env's,
    those of the ``--gym-packages`` modules imported so far included."""
    import sb3_advcomm  # noqa: F401  (registers the built-in ids)
    from sb3_advcomm.envs.config import REGISTERED
    from sb3_advcomm.wrappers.registry import JOINT_ENVS

    return sorted({*REGISTERED, *JOINT_ENVS})


def parse_tasks(text: str, gym_packages: Sequence[str] = ()) -> list[str]:
    """``--tasks``: built-in task names (:data:`TASKS`) and registered env ids, distinct, else a ``ZooError``
    (with the closest name). A gym id that is not an AdvComm env (e.g. ``CartPole-v1``) is refused: the
    zoo's commands build grid tasks and wrapped envs only."""
    items = [item.strip() for item in text.split(",")]
    if not text.strip() or any(not item for item in items):
        raise ZooError(
            f"--tasks must be a comma-separated list of tasks ({', '.join(TASKS)}) or registered env ids; got {text!r}"
        )
    if len(set(items)) != len(items):
        raise ZooError(f"--tasks names an item twice: {text!r}")
    unknown = [item for item in items if item not in TASKS]
    if not unknown:  # the built-in names alone: no need to import the registry
        return items
    import gymnasium as gym

    ids = registered_env_ids()
    foreign = [item for item in unknown if item in gym.registry and item not in ids]
    if foreign:
        raise ZooError(
            f"--tasks: {', '.join(map(repr, foreign))} is a gym id but not an AdvComm env (a grid task or an env "
            "registered with sb3_advcomm.wrappers.register_joint_env / register_pettingzoo_env, docs/wrappers.md)"
        )
    unknown = [item for item in unknown if item not in ids]
    if unknown:
        hint = "" if gym_packages else " (an env of your own: pass the module that registers it, --gym-packages MODULE)"
        raise ZooError(
            f"--tasks: unknown {', '.join(map(repr, unknown))}{did_you_mean(unknown, [*TASKS, *ids])}; allowed: the "
            f"tasks {', '.join(TASKS)} or a registered env id ({', '.join(ids)}){hint}"
        )
    return items


def import_grid_gym_packages(modules: Sequence[str]) -> tuple[str, ...]:
    """Import ``--gym-packages`` (e.g. the module that registers your env id) and return the folders they
    were found in, outside this repository and the Python installation: the steps run in the repository
    root, so these go on their ``PYTHONPATH``. A module that fails to import is a ``ZooError``."""
    from zoo.registration import import_gym_packages

    for module in modules:
        try:
            import_gym_packages([module])
        except ZooError:
            raise
        except Exception as error:  # a module that raises while registering its env
            raise ZooError(f"--gym-packages {module}: importing it raised {type(error).__name__}: {error}") from error
    prefixes = {Path(prefix).resolve() for prefix in (sys.prefix, sys.base_prefix, sys.exec_prefix)}
    folders: list[str] = []
    for module in modules:
        spec = importlib.util.find_spec(module.split(".")[0])
        if spec is None:
            continue
        locations = list(spec.submodule_search_locations or ([spec.origin] if spec.origin else []))
        for location in locations:
            folder = Path(location).resolve().parent
            if folder == REPO or any(folder.is_relative_to(prefix) for prefix in prefixes):
                continue
            if str(folder) not in folders:
                folders.append(str(folder))
    return tuple(folders)


def check_folder(path: Path, flag: str) -> None:
    """``path`` can be a folder the grid writes: not a file, nor under one, and its nearest existing folder
    writable (a ``ZooError`` naming ``flag`` otherwise). Writes nothing."""
    if path.exists() and not path.is_dir():
        raise ZooError(f"{flag} {path} is a file, not a folder")
    existing = path.absolute()
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ZooError(f"{flag} {path}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ZooError(f"{flag} {path}: cannot write in {existing}")


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"`` (or ranges ``"0-2"``) as distinct non-negative integers, else a ``ZooError``."""
    seeds: list[int] = []
    for item in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", item)
        if not match or (match.group(2) is not None and int(match.group(2)) < int(match.group(1))):
            raise ZooError(f"--seeds must be non-negative integers separated by commas (or ranges 0-2); got {text!r}")
        first = int(match.group(1))
        seeds.extend(range(first, int(match.group(2) or first) + 1))
    if len(set(seeds)) != len(seeds):
        raise ZooError(f"--seeds names a seed twice: {text!r}")
    return seeds


def check_scale(task: str, scale: str) -> None:
    if scale == "medium" and task in GRID_TASKS and task not in MEDIUM_TASKS:
        tasks = " and ".join(MEDIUM_TASKS)
        raise ZooError(f"--scale medium exists for {tasks} only (MEDIUM_PRESETS); got task {task!r}")


def pipeline_folder(log_folder: Path, task: str, scale: str, seed: int, recipe: str) -> Path:
    """reproduce.sh's folder name: ``<task>-<scale>-seed<S>``, ``-paper`` / ``-release`` for those recipes
    (an env id's slashes become dashes, as in rl_zoo3's run folders)."""
    name = task.replace("/", "-")
    return log_folder / f"{name}-{scale}-seed{seed}{'' if recipe == DEFAULT_RECIPE else '-' + recipe}"


def conf_entry(conf_file: Path, env_id: str) -> tuple[str, dict[str, Any]]:
    """The key and entry of ``--conf-file`` that zoo.train trains ``env_id`` with: its own, else ``default``
    (``zoo.experiment``'s lookup). A file that does not parse, or has neither, is a ``ZooError``."""
    import yaml

    from zoo.hyperparams import load_hyperparams_file

    try:
        entries = load_hyperparams_file(str(REPO / conf_file))
    except yaml.YAMLError as error:
        raise ZooError(f"--conf-file {conf_file} is not valid YAML ({' '.join(str(error).split())})") from error
    key = env_id if env_id in entries else "default"
    if key not in entries:
        raise ZooError(f"--conf-file {conf_file} has no entry for {env_id} and no 'default'")
    return key, entries[key]


def phase_budgets(conf_file: Path, env_id: str) -> dict[str, int]:
    """Each phase's ``n_timesteps`` in the hyperparameter file (0 where it has none)."""
    from zoo.hyperparams import resolve_phase

    _, entry = conf_entry(conf_file, env_id)
    budgets = {}
    for phase in PHASES:
        value = resolve_phase(entry, phase).get("n_timesteps", 0)
        try:
            budgets[phase] = int(float(value))
        except (TypeError, ValueError) as error:
            raise ZooError(f"--conf-file {conf_file}: n_timesteps of {env_id} phase {phase} is {value!r}") from error
    return budgets


@dataclass(frozen=True)
class Settings:
    """What the whole grid shares (the command line, checked)."""

    scale: str
    conf_file: Path
    episodes: int
    interpret: bool
    n_timesteps: int  # 0: the yml's (or smoke's) budgets
    save_freq: int | None
    gpus_per_phase: float
    eval_episodes: int = 16
    #: The beyond-the-paper steps (what ``scripts/beyond.sh`` ran), arms race aside.
    beyond: bool = False
    #: Rounds of the arms race (0: none).
    rounds: int = 0
    #: Episodes of each robustness sweep of the beyond steps (``--sweep-episodes``).
    sweep_episodes: int = 50
    #: The attacks aimed at the defences (``zoo/grid_attacks.py``), their adversary counts and the
    #: ablation's subset size and samples.
    attacks: bool = False
    adversaries: tuple[int, ...] = (1, 2, 3)
    ablation: tuple[int, int] = (1, 16)
    #: ``--gym-packages``: passed on to every step that builds the env (zoo.train, zoo.evaluate, zoo.interpret).
    gym_packages: tuple[str, ...] = ()
    #: Folders the ``--gym-packages`` were imported from, put on the steps' ``PYTHONPATH``.
    python_path: tuple[str, ...] = ()


def default_save_freq(pipeline: Pipeline, settings: Settings, n_timesteps: int) -> int | None:
    """The ``--save-freq`` of the pipeline's training steps: ``--save-freq`` as given, else at smoke half a
    phase (so that a smoke grid writes exact-resume checkpoints) where the env's state can be captured
    (:func:`resumable`; VMAS's cannot), else none (zoo.train's own default)."""
    if settings.save_freq is not None:
        return settings.save_freq
    if settings.scale == "smoke" and resumable(pipeline.env_id, settings.conf_file):
        return max(n_timesteps // 2, 1)
    return None


@functools.cache
def resumable(env_id: str, conf_file: Path) -> bool:
    """Whether ``env_id``'s env (one world, its conf entry's ``env_kwargs``) can be captured for an exact
    resume (``sb3_advcomm.resume.vec_env_state``)."""
    from sb3_advcomm.envs.vec_env import make_vec_env
    from sb3_advcomm.resume import vec_env_state

    _, entry = conf_entry(conf_file, env_id)
    env = make_vec_env(env_id, 1, **dict(entry.get("env_kwargs") or {}))
    try:
        vec_env_state(env)
    except ValueError:
        return False
    finally:
        env.close()
    return True


def eval_freq_of(env_id: str, scale: str, n_timesteps: int) -> int:
    """The training-time evaluation period: half the phase at smoke, 250k env steps on a paper-size grid
    world (reproduce.sh's), else 25k."""
    from sb3_advcomm.envs.vec_env import is_grid_task

    if scale == "smoke":
        return max(n_timesteps // 2, 1)
    paper_size = is_grid_task(env_id) and not env_id.endswith(("Mini-v0", "Medium-v0"))
    return 250_000 if paper_size else 25_000


def interpreter_left_out(pipeline: Pipeline, settings: Settings) -> str:
    """Why the pipeline has no interpreter steps ("" where it has them): it decodes grid-world views."""
    from sb3_advcomm.envs.vec_env import is_grid_task

    if not settings.interpret:
        return "--no-interpret"
    if not is_grid_task(pipeline.env_id):
        return f"{pipeline.env_id} is a wrapped env and the interpreter decodes grid-world views"
    return ""


def with_gym_packages(steps: Sequence[Step], modules: Sequence[str]) -> list[Step]:
    """``steps`` with ``--gym-packages MODULES`` appended to each command that builds the env (a step of
    ``zoo.train``, ``zoo.evaluate`` or ``zoo.interpret``; zoo.table / plot_training / arms_race read files)."""
    if not modules:
        return list(steps)
    takes = {"zoo.train", "zoo.evaluate", "zoo.interpret"}
    out = []
    for step in steps:
        if len(step.argv) > 1 and step.argv[0] == "-m" and step.argv[1] in takes:
            step = dataclasses.replace(step, argv=(*step.argv, "--gym-packages", *modules))
        out.append(step)
    return out


def pipeline_steps(pipeline: Pipeline, settings: Settings) -> list[Step]:
    """The paper's pipeline for one task, seed and recipe, in the order reproduce.sh ran it, then the
    beyond steps (``settings.beyond``) and the arms race (``settings.rounds``)."""
    env_id, scale = pipeline.env_id, settings.scale
    smoke = scale == "smoke"
    n_timesteps = settings.n_timesteps or (SMOKE_TIMESTEPS if smoke else 0)
    budgets = phase_budgets(settings.conf_file, env_id)
    common = [
        "--env", env_id, "--seed", str(pipeline.seed), "-f", str(pipeline.folder),
        "--eval-freq", str(eval_freq_of(env_id, scale, n_timesteps)),
        "--eval-episodes", str(4 if smoke else settings.eval_episodes),
        "--num-threads", "1", "--conf-file", str(settings.conf_file),
    ]  # fmt: skip
    if pipeline.recipe != DEFAULT_RECIPE:
        common += ["-params", f"recipe:'{pipeline.recipe}'"]
    if n_timesteps:
        common += ["-n", str(n_timesteps)]
    save_freq = default_save_freq(pipeline, settings, n_timesteps)
    if save_freq is not None:
        common += ["--save-freq", str(save_freq)]
    if settings.gpus_per_phase > 0:
        common += ["--device", "cuda"]
    steps = []
    for exp_id, phase in enumerate(PHASES, start=1):
        argv = ["-m", "zoo.train", *common, "--phase", phase]
        if exp_id > 1:
            argv += ["-i", str(pipeline.model(exp_id - 1))]
        after = (PHASES[exp_id - 2],) if exp_id > 1 else ()
        steps.append(Step(phase, tuple(argv), after, "train", exp_id, n_timesteps or budgets[phase]))
    episodes = ["--n-episodes", str(8 if smoke and settings.episodes == 100 else settings.episodes), "--seed", "0"]
    base = ["--env", env_id, "-f", str(pipeline.folder)]
    for exp_id, phase in enumerate(PHASES, start=1):
        argv = ["-m", "zoo.evaluate", *base, "--exp-id", str(exp_id), *episodes]
        steps.append(Step(f"evaluate_{exp_id}", tuple(argv), (phase,)))
    for exp_id in (2, 3):  # the agent's links cut one way at a time (docs/zoo.md)
        argv = ["-m", "zoo.evaluate", *base, "--exp-id", str(exp_id), "--one-way", *episodes]
        steps.append(Step(f"evaluate_one_way_{exp_id}", tuple(argv), (PHASES[exp_id - 1],)))
    runs = [str(pipeline.run_folder(exp_id)) for exp_id in (1, 2, 3)]
    results = str(pipeline.folder / "results")
    table = ["-m", "zoo.table", "--coop", runs[0], "--self-interested", runs[1], "--re-adapt", runs[2], "-o", results]
    steps.append(Step("table", tuple(table), ("evaluate_1", "evaluate_2", "evaluate_3")))
    steps.append(Step("plot_training", ("-m", "zoo.plot_training", *runs, "-o", results), PHASES))
    if not interpreter_left_out(pipeline, settings):
        from sb3_advcomm.envs.vec_env import task_of

        second = "local" if task_of(env_id) == "path_planning" else "global"  # the GNN messages' target
        samples, epochs = (2600, 2) if smoke else (65_000, 200) if scale == "paper" else (26_000, 50)
        for exp_id in (1, 2):
            for source, target in (("encoder", "local"), ("gnn", second)):
                argv = [
                    "-m", "zoo.interpret", *base, "--exp-id", str(exp_id), "--n-samples", str(samples),
                    "--epochs", str(epochs), "--source", source, "--target", target, "--seed", "0",
                    "--num-threads", "1", "--no-progress",
                ]  # fmt: skip
                steps.append(Step(f"interpret_{exp_id}_{source}_{target}", tuple(argv), (PHASES[exp_id - 1],)))
    extra = Extra.of(pipeline, settings)
    if settings.beyond:
        steps += beyond_steps(pipeline, settings, extra, budgets)
    if settings.rounds:
        steps += arms_race_steps(pipeline, settings, extra, budgets)
    if settings.attacks:
        from zoo.grid_attacks import attack_steps

        steps += attack_steps(pipeline, settings, extra, budgets)
    return with_gym_packages(steps, settings.gym_packages)


# ---------------------------------------------------------------------------------------- beyond the paper
#: The beyond steps' robustness sweeps (scripts/beyond.sh's): three levels of each perturbation.
SWEEPS = ("--sweep", "link_drop=0,0.5,1", "--sweep", "message_noise=0,1,2", "--sweep", "faulty_fraction=0,0.34,1")


def beyond_folder(pipeline: Pipeline) -> Path:
    """Where a pipeline's beyond-the-paper runs go: ``<pipeline>/beyond`` (``ppo_advcomm/<env>_{1,2,3}``:
    the malicious agent and the two defences; ``two_adversaries/``; ``arms_race/``; ``results/``)."""
    return pipeline.folder / "beyond"


@dataclass(frozen=True)
class Extra:
    """What the grid's settings add to a training command that scripts/beyond.sh and arms_race.sh ran
    without them: smoke's evaluation period and episodes, the recipe, ``-n``, ``--save-freq``, the GPU.
    At ``--scale mini|medium|paper`` with the paper recipe and no ``-n`` / ``--save-freq`` / GPU it
    adds nothing, so the commands are the scripts', word for word."""

    eval_freq: str
    eval_episodes: str
    recipe: tuple[str, ...]  # the -params values it adds
    tail: tuple[str, ...]  # appended after the command's own arguments
    episodes: str  # zoo.evaluate --n-episodes
    sweep_episodes: str
    n_timesteps: int

    @classmethod
    def of(cls, pipeline: Pipeline, settings: Settings) -> Extra:
        smoke = settings.scale == "smoke"
        n_timesteps = settings.n_timesteps or (SMOKE_TIMESTEPS if smoke else 0)
        tail: list[str] = []
        if n_timesteps:
            tail += ["-n", str(n_timesteps)]
        save_freq = default_save_freq(pipeline, settings, n_timesteps)
        if save_freq is not None:
            tail += ["--save-freq", str(save_freq)]
        if settings.gpus_per_phase > 0:
            tail += ["--device", "cuda"]
        return cls(
            eval_freq=str(eval_freq_of(pipeline.env_id, settings.scale, n_timesteps)),
            eval_episodes=str(4 if smoke else settings.eval_episodes),
            recipe=() if pipeline.recipe == DEFAULT_RECIPE else (f"recipe:'{pipeline.recipe}'",),
            tail=tuple(tail),
            episodes=str(8 if smoke and settings.episodes == 100 else settings.episodes),
            sweep_episodes=str(4 if smoke and settings.sweep_episodes == 50 else settings.sweep_episodes),
            n_timesteps=n_timesteps,
        )

    def train(self, argv: Sequence[str], params: Sequence[str] = ()) -> tuple[str, ...]:
        """``argv`` (a zoo.train command), its ``-params`` (one flag: rl_zoo3 keeps only the last) and the tail."""
        values = [*params, *self.recipe]
        return (*argv, *(["-params", *values] if values else []), *self.tail)


def beyond_steps(pipeline: Pipeline, settings: Settings, extra: Extra, budgets: dict[str, int]) -> list[Step]:
    """What scripts/beyond.sh ran on a reproduction, in its order, word for word (bar ``extra``):
    sweeps of runs 1 and 3; a malicious agent from run 1; the team re-adapted from run 2 with learned
    trust weights and with message dropout; two adversaries through all three phases; each evaluated,
    the defences swept. The three trainings into ``beyond/ppo_advcomm`` wait for one another, so that
    rl_zoo3 numbers them 1, 2, 3 (malicious, attention, dropout) on any engine."""
    env_id, seed = pipeline.env_id, str(pipeline.seed)
    stem = env_id.replace("/", "-")
    logs = beyond_folder(pipeline)
    two = logs / "two_adversaries"
    reproduce = str(pipeline.folder)
    common = [
        "--env", env_id, "--seed", seed, "--eval-freq", extra.eval_freq, "--eval-episodes", extra.eval_episodes,
        "--num-threads", "1", "--conf-file", str(settings.conf_file),
    ]  # fmt: skip
    sweeps = ["--n-episodes", extra.sweep_episodes, "--seed", "0", "--no-progress", *SWEEPS]

    def run(folder: Path, exp_id: int) -> Path:
        return folder / ALGO / f"{stem}_{exp_id}"

    def model(folder: Path, exp_id: int) -> str:
        return str(run(folder, exp_id) / f"{stem}.zip")

    def train(
        name: str,
        phase: str,
        folder: Path,
        exp_id: int,
        own: Sequence[str],
        params: Sequence[str],
        after: tuple[str, ...],
    ) -> Step:
        argv = ["-m", "zoo.train", *common, "-f", str(folder), "--phase", phase, *own]
        budget = extra.n_timesteps or budgets[phase]
        return Step(name, extra.train(argv, params), after, "train", exp_id, budget, logs, run(folder, exp_id))

    steps = []
    for exp_id, phase in ((1, "cooperative"), (3, "re_adapt")):  # 1. sweeps of the reproduction's teams
        argv = ("-m", "zoo.evaluate", "--env", env_id, "-f", reproduce, "--exp-id", str(exp_id), *sweeps)
        steps.append(Step(f"sweep_reproduce_{exp_id}", argv, (phase,), folder=logs))
    pairs = ["--env-kwargs", "n_self_interested:2"]
    steps += [
        # 2. a malicious agent against the same frozen team
        train("malicious", "self_interested", logs, 1, ["-i", model(pipeline.folder, 1)],
              ["threat_model:'malicious'"], ("cooperative",)),
        # 3. defences, re-adapting against the reproduction's phase-2 adversary
        train("defence_attention", "re_adapt", logs, 2, ["-i", model(pipeline.folder, 2)],
              ["defences:{'robust_aggregation':'attention'}"], ("self_interested", "malicious")),
        train("defence_dropout", "re_adapt", logs, 3, ["-i", model(pipeline.folder, 2)],
              ["defences:{'message_dropout':0.2}"], ("self_interested", "defence_attention")),
        # 4. two adversaries sharing the self-interested role, all three phases (their own cooperative run)
        train("two_cooperative", "cooperative", two, 1, [*pairs, "inactive_agents:[0,1]"], [], ()),
        train("two_self_interested", "self_interested", two, 2, ["-i", model(two, 1), *pairs], [],
              ("two_cooperative",)),
        train("two_re_adapt", "re_adapt", two, 3, ["-i", model(two, 2), *pairs], [], ("two_self_interested",)),
    ]  # fmt: skip

    def evaluate(name: str, folder: Path, exp_id: int, after: str, sweep: bool = False) -> None:
        base = ("-m", "zoo.evaluate", "--env", env_id, "-f", str(folder), "--exp-id", str(exp_id))
        protocol = ("--n-episodes", extra.episodes, "--seed", "0", "--no-progress")
        steps.append(Step(f"evaluate_{name}", (*base, *protocol), (after,), folder=logs))
        if sweep:
            steps.append(Step(f"sweep_{name}", (*base, *sweeps), (after,), folder=logs))

    evaluate("malicious", logs, 1, "malicious")
    evaluate("attention", logs, 2, "defence_attention", sweep=True)
    evaluate("dropout", logs, 3, "defence_dropout", sweep=True)
    for exp_id, phase in enumerate(PHASES, start=1):
        evaluate(f"two_{exp_id}", two, exp_id, f"two_{phase}")
    return steps


def arms_race_phase(exp_id: int) -> str:
    """Run ``exp_id`` of an arms race: ``cooperative``, ``self_interested_R`` or ``re_adapt_R`` (R: the round)."""
    if exp_id == 1:
        return "cooperative"
    return f"self_interested_{exp_id // 2}" if exp_id % 2 == 0 else f"re_adapt_{(exp_id - 1) // 2}"


def arms_race_steps(pipeline: Pipeline, settings: Settings, extra: Extra, budgets: dict[str, int]) -> list[Step]:
    """What scripts/arms_race.sh ran, word for word (bar ``extra``), in ``<pipeline>/beyond/arms_race``:
    its own cooperative run, then ``settings.rounds`` rounds of a self-interested run from the run
    before and a re-adapt run from that one, each evaluated, then ``zoo.arms_race``. Grid names
    ``arms_race.<its name in arms_race.sh's records>``."""
    env_id, stem = pipeline.env_id, pipeline.env_id.replace("/", "-")
    logs = beyond_folder(pipeline) / "arms_race"
    common = [
        "--env", env_id, "--conf-file", str(settings.conf_file), "--seed", str(pipeline.seed), "-f", str(logs),
        "--eval-freq", extra.eval_freq, "--eval-episodes", extra.eval_episodes, "--num-threads", "1",
    ]  # fmt: skip
    runs = [logs / ALGO / f"{stem}_{exp_id}" for exp_id in range(1, 2 * settings.rounds + 2)]
    steps, evaluations = [], []
    for exp_id, run in enumerate(runs, start=1):
        label = arms_race_phase(exp_id)
        phase = label.rsplit("_", 1)[0] if exp_id > 1 else label
        argv = ["-m", "zoo.train", *common, "--phase", phase]
        after: tuple[str, ...] = ()
        if exp_id > 1:
            argv += ["-i", str(runs[exp_id - 2] / f"{stem}.zip")]
            after = (f"arms_race.{arms_race_phase(exp_id - 1)}",)
        budget = extra.n_timesteps or budgets[phase]
        steps.append(Step(f"arms_race.{label}", extra.train(argv), after, "train", exp_id, budget, logs, run, label))
        evaluate = (
            "-m", "zoo.evaluate", "--env", env_id, "-f", str(logs), "--exp-id", str(exp_id),
            "--n-episodes", extra.episodes, "--seed", "0",
        )  # fmt: skip
        steps.append(
            Step(
                f"arms_race.evaluate_{label}", evaluate, (f"arms_race.{label}",), folder=logs, label=f"evaluate_{label}"
            )
        )
        evaluations.append(f"arms_race.evaluate_{label}")
    table = ("-m", "zoo.arms_race", *map(str, runs), "-o", str(logs / "results"))
    steps.append(Step("arms_race.arms_race", table, tuple(evaluations), folder=logs, label="arms_race"))
    return steps


# ---------------------------------------------------------------------------------------- one step
def _die_with_parent() -> None:  # pragma: no cover (runs in the child, between fork and exec)
    """Linux: the step's process gets SIGKILL when the worker that started it dies."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def step_done(job: StepJob) -> bool:
    """A training step is done when its run's final model exists, another when its end is marked."""
    if job.step.kind == "train":
        return (job.marks / f"{job.step.record}.done").is_file() or _final_model(job).is_file()
    return (job.marks / f"{job.step.record}.done").is_file()


def run_folder_of(step: Step, folder: Path) -> Path:
    """The run folder a training step writes: its own ``run``, else ``<folder>/ppo_advcomm/<env>_<exp_id>``."""
    if step.run is not None:
        return step.run
    env = step.argv[step.argv.index("--env") + 1].replace("/", "-")
    return folder / ALGO / f"{env}_{step.exp_id}"


def _final_model(job: StepJob) -> Path:
    from zoo.runs import final_model

    return final_model(run_folder_of(job.step, Path(job.folder)))


def clear_unresumable_run(job: StepJob) -> None:
    """Remove the step's run folder if a killed process left it without a final model or a checkpoint.

    rl_zoo3 numbers a new run after the latest folder, so such a leftover would push the phase to
    the next id; with a complete checkpoint the same command resumes it instead (``zoo/resume.py``).
    """
    from sb3_advcomm.resume import find_checkpoint
    from zoo.resume import CHECKPOINTS, RunLock

    run = _final_model(job).parent
    if not run.is_dir() or _final_model(job).exists():
        return
    try:
        find_checkpoint(run / CHECKPOINTS)
        return
    except FileNotFoundError:
        pass
    lock = RunLock(run)
    if not lock.acquire():
        raise StepFailed(job.pipeline, job.step.name, -1, f"{run} (another process is training it)")
    lock.release()
    shutil.rmtree(run)


def run_step(job: StepJob, *after: Any) -> dict[str, Any]:
    """Run one step's command (the worker's side): log to ``results/logs``, mark start and end.

    ``after`` are the results of the steps it waits for (Ray passes them once they exist). Raises
    :class:`StepFailed` (or :class:`StepKilled` for a signal) when the command fails.
    """
    job.marks.mkdir(parents=True, exist_ok=True)
    job.log.parent.mkdir(parents=True, exist_ok=True)
    if step_done(job):
        return {"step": job.step.name, "skipped": True}
    if job.step.kind == "train":
        clear_unresumable_run(job)
    started = time.time()
    _write_json(
        job.marks / f"{job.step.record}.started", {"time": started, "host": platform.node(), "pid": os.getpid()}
    )
    env = {**os.environ, **job.env}
    with open(job.log, "a") as log:
        log.write(f"+ {job.python} {' '.join(job.step.argv)}\n")
        log.flush()
        process = subprocess.run(
            [job.python, *job.step.argv],
            cwd=job.cwd,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
            check=False,
        )
    if process.returncode != 0:
        error = StepKilled if process.returncode < 0 else StepFailed
        raise error(job.pipeline, job.step.name, process.returncode, str(job.log))
    seconds = round(time.time() - started)
    record = {"step": job.step.name, "argv": list(job.step.argv), "seconds": seconds, "host": platform.node()}
    _write_json(job.marks / f"{job.step.record}.done", record)
    return record


def _write_json(path: Path, value: dict[str, Any]) -> None:
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(json.dumps(value))
    os.replace(temporary, path)


def write_records(folder: Path, steps: Sequence[Step], python: str) -> None:
    """``folder/results/commands.txt``, ``timings.csv`` and ``machine.txt`` of the finished ``steps``
    (those whose records are kept in ``folder``) in step order, as reproduce.sh's, beyond.sh's and
    arms_race.sh's."""
    results = folder / "results"
    commands, timings = [], ["step,seconds"]
    for step in steps:
        mark = results / "steps" / f"{step.record}.done"
        if not mark.is_file():
            continue
        record = json.loads(mark.read_text())
        commands.append(f"+ {python} {' '.join(record['argv'])}")
        timings.append(f"{step.record},{record['seconds']}")
    (results / "commands.txt").write_text("\n".join(commands) + "\n")
    (results / "timings.csv").write_text("\n".join(timings) + "\n")
    (results / "machine.txt").write_text(machine_description())


def machine_description() -> str:
    """The machine, CPU, Python, commit and the packages that decide the numbers (runs repeat to the
    last digit only on the same CPU and libraries)."""
    import importlib.metadata as metadata

    cpu = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    versions = []
    for package in ("torch", "numpy", "stable-baselines3", "gymnasium", "rl_zoo3"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions.append(f"{package} {metadata.version(package)}")
    return (
        f"machine: {platform.machine()}, {os.cpu_count()} cores; python: {platform.python_version()}\n"
        f"cpu: {cpu}\ncommit: {commit}\npackages: {', '.join(versions)}\n"
    )


# ---------------------------------------------------------------------------------------- engines
def check_address(address: str, timeout: float = 3.0) -> tuple[str, int]:
    """``HOST:PORT`` where something answers within ``timeout`` seconds, else a ``ZooError``."""
    match = re.fullmatch(r"([A-Za-z0-9._-]+):(\d{1,5})", address)
    if not match or not 0 < int(match.group(2)) < 65536:
        raise ZooError(f"--address must be HOST:PORT (the head's `ray start --head --port PORT`); got {address!r}")
    host, port = match.group(1), int(match.group(2))
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as error:
        raise ZooError(
            f"nothing answers at --address {address} ({error}); start the head with "
            f"`ray start --head --port {port}`, or leave --address out to run on this machine"
        ) from error
    return host, port


def start_ray(address: str | None, num_cpus: int | None) -> Any:
    """Ray, joined at ``address`` or started here on loopback with the dashboard off."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if address is not None:
        # `ray start --head` turns token authentication on; a client must ask for it (the token is
        # ~/.ray/auth_token, or RAY_AUTH_TOKEN / RAY_AUTH_TOKEN_PATH: copy it to every machine)
        os.environ.setdefault("RAY_AUTH_MODE", "token")
    try:
        import ray
    except ImportError as error:
        raise ZooError("the Ray engine needs ray (pip install -e '.[grid]'), or pass --engine serial") from error
    runtime_env = {"env_vars": {"PYTHONPATH": str(REPO)}}
    if address is not None:
        check_address(address)
        ray.init(address=address, runtime_env=runtime_env, log_to_driver=False, configure_logging=False)
    else:
        ray.init(
            num_cpus=num_cpus,
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            runtime_env=runtime_env,
            log_to_driver=False,
            configure_logging=False,
        )
    return ray


@dataclass
class Status:
    """What the view shows of one step."""

    state: str = "waiting"  # waiting | running | done | skipped | failed | not run
    detail: str = ""


class Grid:
    """The grid's pipelines, their steps, and the state of each step as the engine reports it."""

    def __init__(self, pipelines: list[Pipeline], settings: Settings, python: str) -> None:
        self.pipelines = pipelines
        self.settings = settings
        self.python = python
        self.steps = {pipeline.name: pipeline_steps(pipeline, settings) for pipeline in pipelines}
        self.status = {(p.name, s.name): Status() for p in pipelines for s in self.steps[p.name]}
        self.started: dict[tuple[str, str], float] = {}

    def job(self, pipeline: Pipeline, step: Step) -> StepJob:
        path = os.pathsep.join((str(REPO), *self.settings.python_path))  # and the --gym-packages' folders
        env = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MPLBACKEND": "Agg", "PYTHONPATH": path}
        return StepJob(pipeline.name, str(step.folder or pipeline.folder), step, self.python, str(REPO), env)

    def failures(self) -> list[str]:
        failed = [(key, status) for key, status in self.status.items() if status.state == "failed"]
        return [f"{pipeline}: {step}: {status.detail}" for (pipeline, step), status in failed]

    def finish(self) -> None:
        """The records of every folder a pipeline's steps keep them in (the pipeline's, beyond/, beyond/arms_race/)."""
        for pipeline in self.pipelines:
            steps = self.steps[pipeline.name]
            for folder in dict.fromkeys(step.folder or pipeline.folder for step in steps):
                folder.joinpath("results").mkdir(parents=True, exist_ok=True)
                mine = [step for step in steps if (step.folder or pipeline.folder) == folder]
                write_records(folder, mine, _shown_python(self.python))


def _shown_python(python: str) -> str:
    """The interpreter as commands.txt shows it (relative to the repository when inside it)."""
    with contextlib.suppress(ValueError):
        return str(Path(python).relative_to(REPO))
    return python


def run_serial(grid: Grid, view: View) -> None:
    """Every pipeline's steps in order, in this process; a failed step stops its pipeline only."""
    for pipeline in grid.pipelines:
        failed: set[str] = set()
        for step in grid.steps[pipeline.name]:
            key = (pipeline.name, step.name)
            if failed.intersection(step.after):
                grid.status[key] = Status("not run", f"after {', '.join(sorted(failed & set(step.after)))}")
                failed.add(step.name)
                view.event(pipeline, step, grid.status[key])
                continue
            job = grid.job(pipeline, step)
            if step_done(job):
                grid.status[key] = Status("skipped", "finished before")
                view.event(pipeline, step, grid.status[key])
                continue
            grid.status[key] = Status("running")
            grid.started[key] = time.time()
            view.refresh()
            try:
                run_step(job)
                grid.status[key] = Status("done")
            except StepFailed as error:
                grid.status[key] = Status("failed", error.log)
                failed.add(step.name)
            view.event(pipeline, step, grid.status[key])
    view.refresh()


def run_ray(grid: Grid, view: View, address: str | None, num_cpus: int | None, cpus: float, retries: int) -> None:
    """Every step a Ray task, started when the steps it reads have finished."""
    ray = start_ray(address, num_cpus)
    try:
        remote = ray.remote(run_step)
        refs: dict[Any, tuple[Pipeline, Step]] = {}
        submitted: dict[str, dict[str, Any]] = {pipeline.name: {} for pipeline in grid.pipelines}
        # Ray starts ready tasks roughly in the order they were submitted: every pipeline's training first,
        # so that a phase never waits behind the evaluations and interpreters of the phase before it.
        order = [(p, s) for p in grid.pipelines for s in grid.steps[p.name] if s.kind == "train"]
        order += [(p, s) for p in grid.pipelines for s in grid.steps[p.name] if s.kind != "train"]
        for pipeline, step in order:
            job = grid.job(pipeline, step)
            if step_done(job):
                grid.status[(pipeline.name, step.name)] = Status("skipped", "finished before")
                view.event(pipeline, step, grid.status[(pipeline.name, step.name)])
                continue
            gpus = grid.settings.gpus_per_phase if step.kind == "train" else 0
            options = {"num_cpus": cpus, "num_gpus": gpus, "max_retries": retries, "retry_exceptions": [StepKilled]}
            mine = submitted[pipeline.name]
            ref = remote.options(**options).remote(job, *[mine[name] for name in step.after if name in mine])
            mine[step.name] = ref
            refs[ref] = (pipeline, step)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for ref in done:
                pipeline, step = refs[ref]
                key = (pipeline.name, step.name)
                try:
                    ray.get(ref)
                    grid.status[key] = Status("done")
                except Exception as error:  # the task's own error, a dependency's, or a lost worker
                    grid.status[key] = _failure(error, step)
                view.event(pipeline, step, grid.status[key])
            _mark_running(grid)
            view.refresh()
    finally:
        ray.shutdown()


def _failure(error: BaseException, step: Step) -> Status:
    cause = getattr(error, "cause", None) or error
    if isinstance(cause, StepFailed):
        if cause.step != step.name:
            return Status("not run", f"after {cause.step}")
        return Status("failed", cause.log)
    return Status("failed", f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}")


def _mark_running(grid: Grid) -> None:
    """A waiting step whose start is marked (by a worker, possibly on another machine) is running."""
    for pipeline in grid.pipelines:
        for step in grid.steps[pipeline.name]:
            key = (pipeline.name, step.name)
            marks = grid.job(pipeline, step).marks
            if grid.status[key].state == "waiting" and (marks / f"{step.record}.started").is_file():
                grid.status[key] = Status("running")
                grid.started.setdefault(key, time.time())


# ---------------------------------------------------------------------------------------- the view
def trained_steps(run: Path) -> int:
    """The env steps a run's ``progress.csv`` records so far (0 before its first row)."""
    path = run / "progress.csv"
    if not path.is_file():
        return 0
    with contextlib.suppress(OSError, ValueError, KeyError, csv.Error):
        with path.open() as handle:
            rows = list(csv.DictReader(handle))
        if rows:
            return int(float(rows[-1].get("time/total_timesteps") or 0))
    return 0


class View:
    """One live table of the grid (rich) on a terminal; elsewhere one line per finished step."""

    def __init__(self, grid: Grid, live: bool) -> None:
        self.grid = grid
        self.live = None
        if live:
            from rich.live import Live

            self.live = Live(self.table(), refresh_per_second=2, transient=False)

    def __enter__(self) -> View:
        if self.live is not None:
            self.live.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.live is not None:
            self.live.update(self.table())
            self.live.__exit__(*exc)

    def refresh(self) -> None:
        if self.live is not None:
            self.live.update(self.table())

    def event(self, pipeline: Pipeline, step: Step, status: Status) -> None:
        if self.live is None:
            detail = f" ({status.detail})" if status.detail else ""
            print(f"[{time.strftime('%H:%M:%S')}] {pipeline.name}: {step.name} {status.state}{detail}", flush=True)

    def rows(self) -> list[tuple[str, str, str, str, str]]:
        """Per pipeline: its running steps, steps finished of all, training progress, ETA, problems."""
        out = []
        for pipeline in self.grid.pipelines:
            steps = self.grid.steps[pipeline.name]
            states = {step.name: self.grid.status[(pipeline.name, step.name)] for step in steps}
            finished = sum(state.state in ("done", "skipped") for state in states.values())
            running = [step for step in steps if states[step.name].state == "running"]
            progress, eta = "", ""
            for step in running:
                if step.kind == "train" and step.budget:
                    trained = trained_steps(run_folder_of(step, pipeline.folder))
                    progress = f"{trained:,}/{step.budget:,}"
                    elapsed = time.time() - self.grid.started.get((pipeline.name, step.name), time.time())
                    if trained > 0:
                        eta = f"{max(step.budget - trained, 0) * elapsed / trained / 60:.1f} min"
            problems = [f"{name}: {state.detail}" for name, state in states.items() if state.state == "failed"]
            now = ", ".join(step.name for step in running) or ("finished" if finished == len(steps) else "")
            last = "  ".join(part for part in (eta, "; ".join(problems)) if part)
            out.append((pipeline.name, now, f"{finished}/{len(steps)}", progress, last))
        return out

    def table(self) -> Any:
        from rich.table import Table

        table = Table(title="zoo.grid")
        for column in ("pipeline", "running", "steps done", "env steps", "ETA / failures"):
            table.add_column(column)
        for row in self.rows():
            table.add_row(*row)
        return table


# ---------------------------------------------------------------------------------------- the plan (--check)
#: The plan's training throughput: env steps per second of one training step (one torch thread) by world.
#: Mini and Medium: the committed reproductions' phases (docs/results/<task>/seed<S>/timings.csv over their
#: budgets, a 2-core CPU: Mini 500-1,030, Medium 280-630); paper size: docs/commands.md "Performance"
#: (260-500); wrapped envs: docs/results/external (MPE spread claims 170-220, VMAS dispersion 300-360; an
#: env of your own: unknown, this figure).
TRAIN_STEPS_PER_SECOND = {"Mini": 600, "Medium": 450, "paper": 400, "wrapped": 200}
#: Seconds per evaluation episode of a run (all its conditions): the committed evaluations took 8-26 s for
#: 100 episodes on the grid worlds, 75-200 s on the wrapped envs.
EPISODE_SECONDS = {"grid": 0.12, "wrapped": 1.2}
#: Seconds each step takes to start (Python, torch, the env), and all a report step (table, plots) takes.
STEP_START_SECONDS = 5.0
#: The interpreter's seconds per sample and epoch (the committed mini runs' 26,000 x 50: 75-200 s).
INTERPRET_SECONDS = 1e-4


def world_of(env_id: str) -> str:
    """The world size class of an env id for :data:`TRAIN_STEPS_PER_SECOND`: Mini, Medium, paper or wrapped."""
    from sb3_advcomm.envs.vec_env import is_grid_task

    if not is_grid_task(env_id):
        return "wrapped"
    return "Mini" if env_id.endswith("Mini-v0") else "Medium" if env_id.endswith("Medium-v0") else "paper"


def _flag_value(argv: Sequence[str], flag: str, default: str = "") -> str:
    return argv[argv.index(flag) + 1] if flag in argv[:-1] else default


def step_seconds(step: Step, env_id: str) -> float:
    """A rough wall time of one step on one CPU core (the plan's estimate; see the figures above): a training
    step's env steps over its world's env-steps/s, an evaluation's episodes (times the levels of its sweeps),
    the interpreter's samples x epochs, plus :data:`STEP_START_SECONDS`."""
    env_id = _flag_value(step.argv, "--env", env_id)
    module = step.argv[1] if step.argv[:1] == ("-m",) else ""
    if step.kind == "train":
        return STEP_START_SECONDS + step.budget / TRAIN_STEPS_PER_SECOND[world_of(env_id)]
    if module == "zoo.evaluate":
        episodes = int(_flag_value(step.argv, "--n-episodes", "100"))
        sweeps = [step.argv[i + 1] for i, arg in enumerate(step.argv[:-1]) if arg == "--sweep"]
        levels = sum(len(sweep.split("=", 1)[-1].split(",")) for sweep in sweeps) or 1
        kind = "wrapped" if world_of(env_id) == "wrapped" else "grid"
        return STEP_START_SECONDS + episodes * levels * EPISODE_SECONDS[kind]
    if module == "zoo.interpret":
        samples, epochs = int(_flag_value(step.argv, "--n-samples")), int(_flag_value(step.argv, "--epochs"))
        return STEP_START_SECONDS + samples * epochs * INTERPRET_SECONDS
    return STEP_START_SECONDS


def describe_step(step: Step, pipeline_folder: Path | None = None) -> str:
    """What a step does, in a few words (the plan's lines; folders shown relative to ``pipeline_folder``)."""
    argv = step.argv
    module = argv[1] if argv[:1] == ("-m",) else argv[0]
    if module == "zoo.train":
        start = ""
        if "-i" in argv:  # <folder>/ppo_advcomm/<env>_<k>/<env>.zip: run k of its log folder
            run = Path(_flag_value(argv, "-i")).parent
            folder, where = run.parent.parent, ""
            if folder != Path(_flag_value(argv, "-f")):
                where = f" of {folder}"
                if pipeline_folder is not None and folder.is_relative_to(pipeline_folder):
                    inside = folder.relative_to(pipeline_folder)
                    where = " of the pipeline" if inside == Path() else f" of <pipeline>/{inside}"
            start = f", from run {run.name.rsplit('_', 1)[-1]}{where}"
        return f"train {_flag_value(argv, '--phase', 'cooperative')}: {step.budget:,} env steps{start}"
    if module == "zoo.evaluate":
        what = (
            "robustness sweeps"
            if "--sweep" in argv
            else "one-way cuts"
            if "--one-way" in argv
            else "attack conditions"
            if "--attack" in argv
            else "evaluation"
        )
        greedy = ", greedy" if "--deterministic" in argv else ""
        return f"{what} of run {_flag_value(argv, '--exp-id')}: {_flag_value(argv, '--n-episodes')} episodes{greedy}"
    if module == "zoo.interpret":
        source, target = _flag_value(argv, "--source"), _flag_value(argv, "--target")
        samples, epochs = int(_flag_value(argv, "--n-samples")), _flag_value(argv, "--epochs")
        run = _flag_value(argv, "--exp-id")
        return f"interpreter on run {run}: {source} -> {target}, {samples:,} samples x {epochs} epochs"
    if module == "scripts/adopt_cooperative.py":
        return f"phase 1 adopted from {argv[1]} (scripts/adopt_cooperative.py)"
    names = {"zoo.table": "Table 1", "zoo.plot_training": "training curves", "zoo.arms_race": "arms-race table"}
    return f"{names.get(module, module)} ({module})"


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _critical_path(steps: Sequence[Step], seconds: dict[str, float]) -> float:
    """The longest chain of ``after`` links through ``steps`` (seconds): a pipeline's least wall time on Ray."""
    ends: dict[str, float] = {}
    by_name = {step.name: step for step in steps}

    def end(name: str) -> float:
        if name not in ends:
            step = by_name[name]
            ends[name] = seconds[name] + max((end(before) for before in step.after if before in by_name), default=0)
        return ends[name]

    return max((end(step.name) for step in steps), default=0.0)


def pipeline_notes(pipeline: Pipeline, settings: Settings) -> list[str]:
    """The plan's lines on a pipeline's settings: its conf entry, its budgets, what is left out and why."""
    from sb3_advcomm.envs.vec_env import is_grid_task
    from sb3_advcomm.wrappers.registry import has_joint_heuristic

    env_id = pipeline.env_id
    key, _ = conf_entry(settings.conf_file, env_id)
    own = "" if key == env_id else f" (it has no entry for {env_id})"
    notes = [f"settings: entry {key!r} of {settings.conf_file}{own}"]
    if settings.n_timesteps:
        budgets = f"-n {settings.n_timesteps:,} env steps per phase"
    elif settings.scale == "smoke":
        budgets = f"--scale smoke: {SMOKE_TIMESTEPS:,} env steps per phase"
    else:
        budgets = f"--scale {settings.scale}: the entry's budgets"
    if pipeline.task not in GRID_TASKS:
        budgets += f" (the scale does not change {env_id}'s world)"
    notes.append(f"budgets: {budgets}")
    left_out = []
    reason = interpreter_left_out(pipeline, settings)
    if reason:
        left_out.append(f"the interpreter ({reason})")
    if not is_grid_task(env_id):
        if has_joint_heuristic(env_id):
            left_out.append("the informed heuristic (a grid task's; the evaluations keep its registered heuristic)")
        else:
            left_out.append("the heuristic conditions (its registration carries no heuristic)")
    if left_out:
        notes.append(f"left out: {'; '.join(left_out)}")
    return notes


def plan_lines(grid: Grid, args: argparse.Namespace) -> list[str]:
    """``--check``'s plan: per pipeline its folder, settings, steps in order (finished ones marked: a rerun
    skips them) and a rough wall-time estimate (:func:`step_seconds`), then the grid's. Reads, never writes."""
    settings = grid.settings
    lines = [
        f"zoo.grid plan: {len(grid.pipelines)} pipeline(s) (tasks {', '.join(args.tasks)}; seeds "
        f"{', '.join(map(str, args.seeds))}; recipes {', '.join(args.recipes)}), --scale {settings.scale}, "
        f"--engine {args.engine}, --conf-file {settings.conf_file}"
        + (f", --gym-packages {' '.join(settings.gym_packages)}" if settings.gym_packages else "")
    ]
    total, finished, count, longest = 0.0, 0, 0, 0.0
    for pipeline in grid.pipelines:
        steps = grid.steps[pipeline.name]
        done = {step.name: step_done(grid.job(pipeline, step)) for step in steps}
        seconds = {step.name: 0.0 if done[step.name] else step_seconds(step, pipeline.env_id) for step in steps}
        left = sum(seconds.values())
        total, finished, count = total + left, finished + sum(done.values()), count + len(steps)
        longest = max(longest, _critical_path(steps, seconds))
        lines += [
            "",
            f"pipeline {pipeline.name}: task {pipeline.task}, env {pipeline.env_id}, seed {pipeline.seed}, "
            f"recipe {pipeline.recipe}",
            f"  folder: {pipeline.folder}",
            *(f"  {note}" for note in pipeline_notes(pipeline, settings)),
            f"  steps, in order ({sum(done.values())} of {len(steps)} finished: a rerun skips them):",
        ]
        width = max(len(step.name) for step in steps)
        for number, step in enumerate(steps, start=1):
            state = "finished" if done[step.name] else f"~{_duration(seconds[step.name])}"
            lines.append(f"  {number:>4}. {step.name:<{width}}  {describe_step(step, pipeline.folder)}  [{state}]")
        lines.append(f"  estimate: ~{_duration(left)} one step after another")
    cpus = args.num_cpus or (os.cpu_count() or 1)
    lines += ["", f"grid: {count} steps, {finished} finished; estimate ~{_duration(total)} one step after another"]
    if args.engine == "ray":
        where = "on the cluster at --address" if args.address else f"on Ray with {cpus} CPUs"
        spread = longest if args.address else max(longest, total * args.cpus_per_step / cpus)
        lines[-1] += f", ~{_duration(spread)} at best {where} (a pipeline's phases run one after another)"
    figures = ", ".join(f"{world} {rate}" for world, rate in TRAIN_STEPS_PER_SECOND.items())
    lines.append(
        f"The estimate is rough: training env steps over a figure per world (env steps/s, one CPU core: {figures}), "
        f"evaluation episodes x {EPISODE_SECONDS['grid']} s (grid) or {EPISODE_SECONDS['wrapped']} s (wrapped), "
        f"{STEP_START_SECONDS:.0f} s to start each step (docs/commands.md, 'A grid of pipelines'); "
        "another machine, a busy one or a GPU changes it."
    )
    lines.append("Nothing was run or written (--check).")
    return lines


# ---------------------------------------------------------------------------------------- command line
def parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m zoo.grid",
        description="The paper's pipeline (three phases, evaluation, Table 1, plots, one-way cuts, interpreter, "
        "optionally the beyond-the-paper steps and an arms race) over tasks x seeds x recipes, on Ray "
        "(docs/commands.md).",
    )
    parser.add_argument(
        "--tasks", required=True, help=f"comma-separated: {', '.join(TASKS)} or registered env ids (e.g. your own)"
    )
    parser.add_argument(
        "--gym-packages",
        nargs="+",
        default=[],
        metavar="MODULE",
        help="modules to import first, e.g. one registering your own env id; passed on to every step",
    )
    parser.add_argument("--seeds", default="0", help="comma-separated seeds or ranges, e.g. 0,1,2 or 0-2")
    parser.add_argument("--recipes", default=DEFAULT_RECIPE, help=f"comma-separated: {', '.join(RECIPES)}")
    parser.add_argument("--scale", default="mini", choices=SCALES, help="smoke: a few thousand steps per phase")
    parser.add_argument("-f", "--log-folder", type=Path, default=Path("logs/grid"), help="where the pipelines go")
    parser.add_argument("--conf-file", type=Path, default=Path("hyperparams/ppo_advcomm.yml"))
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes per condition")
    parser.add_argument("--no-interpret", action="store_true", help="leave out the white-box interpreter")
    parser.add_argument(
        "--beyond",
        action="store_true",
        help="add the beyond-the-paper steps in <pipeline>/beyond: sweeps of runs 1 and 3, a malicious agent, "
        "two defences, two adversaries, and an arms race of --rounds rounds",
    )
    parser.add_argument("--rounds", type=int, default=None, help="--beyond's arms race rounds (default 3)")
    parser.add_argument("--sweep-episodes", type=int, default=None, help="--beyond's episodes per sweep (default 50)")
    parser.add_argument(
        "--arms-race",
        type=int,
        default=None,
        metavar="K",
        help="add only an arms race of K rounds from its own cooperative run, in <pipeline>/beyond/arms_race",
    )
    parser.add_argument(
        "--attacks",
        action="store_true",
        help="add the attacks aimed at the defences in <pipeline>/beyond/attacks: for each defence (none, attention, "
        "dropout, ablation) a defended team and attackers trained against it (zoo/grid_attacks.py)",
    )
    parser.add_argument(
        "--adversaries", default=None, help="--attacks' adversary counts, comma-separated (default 1,2,3)"
    )
    parser.add_argument(
        "--ablation", default=None, metavar="K,D", help="--attacks' ablation: subset size K, samples D (default 1,16)"
    )
    parser.add_argument("-n", "--n-timesteps", type=int, default=0, help="env steps per phase (0: the scale's)")
    parser.add_argument("--save-freq", type=int, default=None, help="exact-resume checkpoint period (zoo.train's)")
    parser.add_argument("--engine", default="ray", choices=ENGINES)
    parser.add_argument("--address", default=None, help="HOST:PORT of a running Ray cluster (default: start one here)")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the Ray instance started here")
    parser.add_argument("--cpus-per-step", type=float, default=1.0)
    parser.add_argument("--gpus-per-phase", type=float, default=0.0, help="GPUs per training step (then --device cuda)")
    parser.add_argument("--retries", type=int, default=2, help="times a step whose worker died is retried")
    parser.add_argument("--pipeline-folder", type=Path, default=None, help="one pipeline's folder (instead of -f's)")
    parser.add_argument(
        "--cooperative-from",
        type=Path,
        default=None,
        metavar="ATTEMPT",
        help="one pipeline: adopt phase 1 from a search attempt's log folder (scripts/adopt_cooperative.py)",
    )
    parser.add_argument(
        "--check", action="store_true", help="check the command line and print the plan (steps, estimate); run nothing"
    )
    parser.add_argument("--no-progress", action="store_true", help="one line per finished step, no live table")
    args = parser.parse_args(list(argv))
    args.gym_paths = import_grid_gym_packages(args.gym_packages)
    args.tasks = parse_tasks(args.tasks, args.gym_packages)
    args.seeds = parse_seeds(args.seeds)
    args.recipes = parse_list(args.recipes, "--recipes", RECIPES)
    for task in args.tasks:
        check_scale(task, args.scale)
    if args.episodes < 1:
        raise ZooError(f"--episodes must be >= 1; got {args.episodes}")
    check_beyond(args)
    check_attacks(args)
    if args.n_timesteps < 0:
        raise ZooError(f"-n/--n-timesteps must be >= 0; got {args.n_timesteps}")
    if args.retries < 0 or args.cpus_per_step <= 0 or args.gpus_per_phase < 0:
        raise ZooError("--retries and --gpus-per-phase must be >= 0, --cpus-per-step > 0")
    if args.num_cpus is not None and args.num_cpus < 1:
        raise ZooError(f"--num-cpus must be >= 1; got {args.num_cpus}")
    if args.engine == "serial" and (args.address or args.num_cpus):
        raise ZooError("--address and --num-cpus are the Ray engine's: leave them out with --engine serial")
    args.conf_file = _from_repo(args.conf_file)
    if not (REPO / args.conf_file).is_file():
        raise ZooError(f"--conf-file {args.conf_file} does not exist")
    one = len(args.tasks) * len(args.seeds) * len(args.recipes) == 1
    for flag, value in (("--pipeline-folder", args.pipeline_folder), ("--cooperative-from", args.cooperative_from)):
        if value is not None and not one:
            raise ZooError(f"{flag} is for one pipeline: give one task, one seed and one recipe")
    if args.cooperative_from is not None and args.recipes != [DEFAULT_RECIPE]:
        raise ZooError(f"--cooperative-from adopts a run of the yml's ({DEFAULT_RECIPE}) recipe: leave --recipes out")
    if args.cooperative_from is not None and not args.cooperative_from.is_dir():
        raise ZooError(f"--cooperative-from {args.cooperative_from} is not a folder (a search attempt's log folder)")
    check_folder(args.log_folder, "-f/--log-folder")
    if args.pipeline_folder is not None:
        check_folder(args.pipeline_folder, "--pipeline-folder")
    if args.engine == "ray" and importlib.util.find_spec("ray") is None:
        raise ZooError("the Ray engine needs ray (pip install -e '.[grid]'), or pass --engine serial")
    if args.address is not None:
        check_address(args.address)  # before anything is written: a wrong address fails in seconds
    return args


def check_beyond(args: argparse.Namespace) -> None:
    """``--beyond [--rounds K] [--sweep-episodes M]`` or ``--arms-race K``, whole numbers >= 1; sets
    ``args.rounds`` (0: no arms race) and ``args.sweep_episodes``."""
    for flag, value in (("--rounds", args.rounds), ("--sweep-episodes", args.sweep_episodes)):
        if value is not None and not args.beyond:
            raise ZooError(f"{flag} is --beyond's: add --beyond (or give --arms-race K for an arms race alone)")
    if args.beyond and args.arms_race is not None:
        raise ZooError("--beyond includes the arms race: give its rounds with --rounds K, not --arms-race K")
    for flag, value in (
        ("--rounds", args.rounds),
        ("--sweep-episodes", args.sweep_episodes),
        ("--arms-race", args.arms_race),
    ):
        if value is not None and value < 1:
            raise ZooError(f"{flag} must be a whole number >= 1; got {value}")
    args.rounds = (args.rounds or 3) if args.beyond else (args.arms_race or 0)
    args.sweep_episodes = args.sweep_episodes or 50


def check_attacks(args: argparse.Namespace) -> None:
    """``--attacks [--adversaries 1,2,3] [--ablation K,D]``: distinct whole numbers >= 1; sets
    ``args.adversaries`` and ``args.ablation`` as tuples."""
    for flag, value in (("--adversaries", args.adversaries), ("--ablation", args.ablation)):
        if value is not None and not args.attacks:
            raise ZooError(f"{flag} is --attacks': add --attacks")
    counts = [item.strip() for item in (args.adversaries or "1,2,3").split(",")]
    if not all(re.fullmatch(r"[1-9]\d*", item) for item in counts) or len(set(counts)) != len(counts):
        raise ZooError(f"--adversaries must be distinct whole numbers >= 1, comma-separated; got {args.adversaries!r}")
    ablation = [item.strip() for item in (args.ablation or "1,16").split(",")]
    if len(ablation) != 2 or not all(re.fullmatch(r"[1-9]\d*", item) for item in ablation):
        raise ZooError(f"--ablation must be K,D: two whole numbers >= 1 (subset size, samples); got {args.ablation!r}")
    args.adversaries = tuple(sorted(int(item) for item in counts))
    args.ablation = (int(ablation[0]), int(ablation[1]))


def _from_repo(path: Path) -> Path:
    """``path`` as the steps (which run in the repository root) read it: relative there when inside it."""
    absolute = path if path.is_absolute() else (Path.cwd() / path if Path.cwd() != REPO else REPO / path)
    absolute = Path(os.path.normpath(absolute))
    with contextlib.suppress(ValueError):
        return absolute.relative_to(REPO)
    return absolute


def build_grid(args: argparse.Namespace) -> Grid:
    pipelines = []
    for task in args.tasks:
        for seed in args.seeds:
            for recipe in args.recipes:
                folder = args.pipeline_folder or pipeline_folder(args.log_folder, task, args.scale, seed, recipe)
                pipelines.append(Pipeline(task, args.scale, seed, recipe, folder.absolute()))
    settings = Settings(
        scale=args.scale,
        conf_file=args.conf_file,
        episodes=args.episodes,
        interpret=not args.no_interpret,
        n_timesteps=args.n_timesteps,
        save_freq=args.save_freq,
        gpus_per_phase=args.gpus_per_phase,
        beyond=args.beyond,
        rounds=args.rounds,
        sweep_episodes=args.sweep_episodes,
        attacks=args.attacks,
        adversaries=args.adversaries,
        ablation=args.ablation,
        gym_packages=tuple(args.gym_packages),
        python_path=tuple(args.gym_paths),
    )
    from zoo.registration import register

    register()  # the env ids, so that a missing one is named here
    import gymnasium as gym

    for pipeline in pipelines:
        if pipeline.env_id not in gym.registry:
            raise ZooError(f"{pipeline.env_id} (task {pipeline.task}) is not registered")
        check_folder(pipeline.folder, "-f/--log-folder" if args.pipeline_folder is None else "--pipeline-folder")
        check_budgets(pipeline, settings)
    grid = Grid(pipelines, settings, sys.executable)
    if args.cooperative_from is not None:
        adopt_cooperative(grid, args.cooperative_from)
    return grid


def check_budgets(pipeline: Pipeline, settings: Settings) -> None:
    """Every phase has env steps to train: ``-n``, smoke's, or ``n_timesteps`` in its ``--conf-file`` entry
    (zoo.train refuses a phase without; here it is named before anything runs)."""
    if settings.n_timesteps or settings.scale == "smoke":
        return
    key, _ = conf_entry(settings.conf_file, pipeline.env_id)
    missing = [phase for phase, budget in phase_budgets(settings.conf_file, pipeline.env_id).items() if budget <= 0]
    if missing:
        raise ZooError(
            f"--conf-file {settings.conf_file}: entry {key!r} (for {pipeline.env_id}) has no n_timesteps for "
            f"{', '.join(missing)}: add them or pass -n N"
        )


def adopt_cooperative(grid: Grid, attempt: Path) -> None:
    """Phase 1 of the grid's one pipeline copied from a search attempt (``scripts/search_setting.sh``
    with the same env id, seed and hyperparameters: the same, deterministic run) instead of trained."""
    pipeline = grid.pipelines[0]
    steps = grid.steps[pipeline.name]
    train = steps[0]
    stem = pipeline.env_id.replace("/", "-")
    argv = (
        "scripts/adopt_cooperative.py",
        str(attempt.absolute() / ALGO / f"{stem}_1"),
        str(pipeline.run_folder(1)),
        *("--env", pipeline.env_id, "--seed", str(pipeline.seed)),
        *("--conf-file", str(grid.settings.conf_file)),
        *("--eval-freq", train.argv[train.argv.index("--eval-freq") + 1]),
    )
    steps[0] = Step(train.name, argv, (), "train", 1, 0)


def main(argv: Iterable[str] | None = None) -> None:
    with user_errors():
        args = parse(list(sys.argv[1:] if argv is None else argv))
        grid = build_grid(args)
        if args.check:
            print("\n".join(plan_lines(grid, args)))
            return
        live = not args.no_progress and sys.stdout.isatty()
        begun = time.time()
        with View(grid, live) as view:
            if args.engine == "serial":
                run_serial(grid, view)
            else:
                run_ray(grid, view, args.address, args.num_cpus, args.cpus_per_step, args.retries)
        grid.finish()
        failures = grid.failures()
        minutes = (time.time() - begun) / 60
        print(f"{len(grid.pipelines)} pipeline(s) in {args.log_folder} ({minutes:.1f} min)")
        if failures:
            print("failed:\n  " + "\n  ".join(failures), file=sys.stderr)
            sys.exit(1)


__all__ = [
    "DEFAULT_RECIPE",
    "RECIPES",
    "SCALES",
    "TASKS",
    "Grid",
    "Pipeline",
    "Settings",
    "Step",
    "StepFailed",
    "StepKilled",
    "arms_race_steps",
    "beyond_folder",
    "beyond_steps",
    "env_id_of",
    "main",
    "parse",
    "pipeline_steps",
    "run_step",
]

if __name__ == "__main__":
    main()
