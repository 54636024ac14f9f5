"""rl_zoo3's ExperimentManager for MultiAgentPPO: phases, batched envs, per-role evaluation and tuning.

What changes against rl_zoo3 (everything else, the log layout included, is rl_zoo3's):

- ``read_hyperparameters``: the yml entry's shared keys are updated by ``phases[<phase>]``
  (``zoo/hyperparams.py``); the phase's ``env_kwargs`` (then ``--env-kwargs``) reach the training
  env, and the evaluation env gets the same world with the paper's evaluation rules (fixed-length
  episodes, no connectivity boost), then the entry's ``eval_env_kwargs`` and ``--eval-env-kwargs``.
  Both are written to ``args.yml`` (as ``env_kwargs`` / ``eval_env_kwargs``) with ``phase``, so
  enjoy/record_video/evaluate see them.
- ``create_envs``: ``sb3_advcomm.make_vec_env`` (all worlds stepped together), with rl_zoo3's
  monitor file, VecEnv wrapper and normalisation.
- ``create_callbacks``: the evaluation callback is ``sb3_advcomm.callbacks.RoleEvalCallback``; it
  samples actions (the paper's protocol) unless ``deterministic_eval`` (``--deterministic-eval``),
  whatever rl_zoo3's per-env default (greedy for non-Atari envs). ``--save-freq`` (``zoo/resume.py``'s
  default when not given) adds an exact-resume checkpoint (``zoo.resume.ZooCheckpoint`` into
  ``<run>/checkpoints/``, tracking the evaluation callback and the log files) instead of SB3's
  ``CheckpointCallback``; given explicitly, each checkpoint's model is also kept as rl_zoo3's
  ``rl_model_<steps>_steps.zip``.
- Resume (``resume``, off with ``--no-resume``): ``create_log_folder`` continues the command's unfinished
  run in its folder (``zoo.resume.find_unfinished_run``), ``setup_experiment`` restores the model, env
  and callbacks from its checkpoint and ``learn`` goes on to the run's budget, appending to its
  ``progress.csv`` (the SB3 logger's rows, written into every run folder), ``monitor.csv`` and
  TensorBoard folder. The final model is written atomically (a run with one has finished).
- ``defences`` (a yml key, usually of a phase): ``sb3_advcomm.defences`` settings. From scratch they
  join ``policy_kwargs``; with ``-i`` they are switched on in the loaded checkpoint
  (``switch_defences``), since rl_zoo3 drops policy_kwargs and SB3 refuses changed ones.
- ``-i``: the checkpoint is checked (algorithm, env id, agent count, spaces: ``zoo/checkpoints.py``)
  before loading; the phase is passed to ``MultiAgentPPO.load`` so the switch survives rl_zoo3
  dropping policy_kwargs.
- ``-optimize``: the space is ``zoo/tuning.py``'s; the objective is the learning role's mean
  per-agent evaluation return (reported to the trial for pruning), or with ``tuning_objective=
  "comms_gap"`` (``--tuning-objective``) the trained team's return with links on minus links cut
  (the pruner still sees the team's return), or with ``"adv_gain"`` (the self-interested phase) the
  phase's objective with the agent's messages on minus cut; with ``-i`` every trial starts from the
  checkpoint.
"""

from __future__ import annotations

import os
import random
import shutil
import time
from collections import OrderedDict
from pprint import pprint
from typing import Any

import optuna
from rl_zoo3.callbacks import SaveVecNormalizeCallback
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.utils import ALGOS, get_callback_list
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, ProgressBarCallback
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from sb3_advcomm.callbacks import RoleEvalCallback
from sb3_advcomm.defences import check_defences, switch_defences
from sb3_advcomm.envs.vec_env import is_grid_task, is_joint_env_id, make_vec_env
from sb3_advcomm.resume import atomic_write, model_bytes, vec_env_state
from zoo.checkpoints import ENV_ID_ATTRIBUTE, check_checkpoint
from zoo.errors import ZooError
from zoo.hyperparams import (
    PHASES_NEEDING_CHECKPOINT,
    as_dict,
    check_phase_name,
    entry_for,
    eval_env_kwargs_of,
    load_hyperparams_file,
    merge_hyperparams,
    resolve_phase,
)
from zoo.resume import (
    CHECKPOINTS,
    MONITOR_FILE,
    RunFiles,
    RunLock,
    UnfinishedRun,
    ZooCheckpoint,
    attach_monitor_file,
    find_unfinished_run,
    new_tensorboard_folder,
    restore_model,
    run_logger,
)
from zoo.tuning import (
    adversarial_gain,
    check_tuning_objective,
    communication_gap,
    learning_role_return,
    sample_ppo_advcomm_params,
)


def create_rdb_schema(url: str, attempts: int = 10) -> None:
    """Create Optuna's tables in a database, retrying while another worker is creating them too.

    Workers that start together on an empty database race on ``CREATE TABLE``; the loser's error
    is harmless once the winner's tables exist.
    """
    import sqlalchemy.exc

    for attempt in range(attempts):
        try:
            optuna.storages.RDBStorage(url)
            return
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError, sqlalchemy.exc.OperationalError):
            if attempt == attempts - 1:
                raise
            time.sleep(0.2 + random.random())
        except ImportError as error:
            raise ZooError(f"--storage {url}: {error} (pip install -e '.[zoo]' installs psycopg2-binary)") from error


class TrialRoleEvalCallback(RoleEvalCallback):
    """``RoleEvalCallback`` that reports its objective (what the phase maximises) to an Optuna trial
    and prunes."""

    def __init__(self, eval_env: VecEnv, trial: optuna.Trial, **kwargs: Any) -> None:
        super().__init__(eval_env, **kwargs)
        self.trial = trial
        self.eval_idx = 0
        self.is_pruned = False

    def _on_step(self) -> bool:
        if not (self.eval_freq > 0 and self.n_calls % self.eval_freq == 0):
            return True
        continue_training = super()._on_step()
        self.eval_idx += 1
        self.trial.report(self.last_mean_reward, self.eval_idx)  # the phase's objective (threats.objective)
        if self.trial.should_prune():
            self.is_pruned = True
            return False
        return continue_training


class AdvCommExperimentManager(ExperimentManager):
    """rl_zoo3's ExperimentManager with the phase of the three-phase protocol (``phase``)."""

    def __init__(
        self,
        *args: Any,
        phase: str = "cooperative",
        deterministic_eval: bool = False,
        tuning_objective: str = "role_return",
        resume: bool = True,
        save_freq_given: bool = True,
        random_seed: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.phase = check_phase_name(phase)
        self.args.phase = phase
        self.tuning_objective = check_tuning_objective(tuning_objective, self.phase)
        self.args.tuning_objective = tuning_objective
        # rl_zoo3 evaluates greedily except on Atari; the paper's protocol samples.
        self.deterministic_eval = bool(deterministic_eval)
        self.args.deterministic_eval = self.deterministic_eval
        self.defences: dict[str, Any] = {}
        self._cli_env_kwargs = dict(self.env_kwargs)
        self.eval_seed = 0
        #: Continue the command's unfinished run (zoo/resume.py) instead of starting a new folder.
        self.resume = bool(resume)
        #: ``--save-freq`` was given (not zoo.train's default): keep rl_zoo3's ``rl_model_*`` snapshots too.
        self.save_freq_given = bool(save_freq_given)
        #: The command draws its seed (``--seed`` < 0): a resumed run takes its own.
        self.random_seed = bool(random_seed)
        self.resumed: UnfinishedRun | None = None
        self._lock: RunLock | None = None
        self._run_files: RunFiles | None = None
        self._checkpoint: ZooCheckpoint | None = None
        self._saved_hyperparams: dict[str, Any] = {}

    @property
    def is_advcomm_env(self) -> bool:
        return is_joint_env_id(self.env_name.gym_id)

    # ------------------------------------------------------------------ hyperparameters and phases
    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        print(f"Loading hyperparameters from: {self.config}")
        table = load_hyperparams_file(self.config)
        env_id = self.env_name.gym_id
        name, entry = entry_for(table, env_id, self.config)
        if name == "default":
            print("Using 'default' hyperparameters")
        hyperparams = resolve_phase(entry, self.phase)
        if self.storage and self.study_name and self.trial_id is not None:
            print("Loading from Optuna study...")
            hyperparams = merge_hyperparams(hyperparams, self.load_trial(self.storage, self.study_name, self.trial_id))
        if self.custom_hyperparams:
            hyperparams = merge_hyperparams(hyperparams, self.custom_hyperparams)
        hyperparams["phase"] = self.phase
        try:
            self.defences = check_defences(as_dict("defences", hyperparams.pop("defences", None)))
        except ValueError as error:
            raise ZooError(f"defences of {env_id} phase {self.phase}: {error}") from error
        if self.defences and not self.trained_agent:  # from scratch: part of the architecture
            hyperparams["policy_kwargs"] = {
                **as_dict("policy_kwargs", hyperparams.get("policy_kwargs")),
                **self.defences,
            }
        if "n_timesteps" not in hyperparams and self.n_timesteps <= 0:
            raise ZooError(f"no n_timesteps for {env_id} phase {self.phase} in {self.config}: add one or pass -n")
        hyperparams.setdefault("n_timesteps", self.n_timesteps)

        env_kwargs = {**(hyperparams.get("env_kwargs") or {}), **self._cli_env_kwargs}
        eval_env_kwargs = eval_env_kwargs_of(
            env_kwargs,
            hyperparams.pop("eval_env_kwargs", None),
            self._eval_env_kwargs_args,
            grid=is_grid_task(env_id),
        )
        hyperparams["env_kwargs"] = env_kwargs
        self.env_kwargs, self.eval_env_kwargs = env_kwargs, eval_env_kwargs
        # Recorded in args.yml, which enjoy / record_video / evaluate read back.
        self.args.env_kwargs, self.args.eval_env_kwargs = env_kwargs, eval_env_kwargs

        saved_hyperparams = OrderedDict([(key, hyperparams[key]) for key in sorted(hyperparams)])
        saved_hyperparams["eval_env_kwargs"] = eval_env_kwargs
        if self.defences:
            saved_hyperparams["defences"] = self.defences
        self._saved_hyperparams = saved_hyperparams
        print(f"Phase: {self.phase}")
        print("Default hyperparameters for environment (ones being tuned will be overridden):")
        pprint(saved_hyperparams)
        return hyperparams, saved_hyperparams

    def load_trial(self, storage: str, study_name: str, trial_id: int | None = None, convert: bool = True):
        try:
            return super().load_trial(storage, study_name, trial_id, convert)
        except (KeyError, IndexError, ValueError) as error:
            raise ZooError(f"cannot load trial {trial_id} of study {study_name!r} from {storage}: {error}") from error

    def setup_experiment(self) -> tuple[BaseAlgorithm, dict[str, Any]] | None:
        if self.phase in PHASES_NEEDING_CHECKPOINT and not self.continue_training:
            raise ZooError(
                f"--phase {self.phase} continues a trained team: pass its checkpoint with -i path/to/model.zip"
            )
        continuing = self.continue_training
        if continuing and self.is_advcomm_env:
            check_checkpoint(self.trained_agent, self.env_name.gym_id)
        if self.optimize_hyperparameters:
            # rl_zoo3 would load the checkpoint once and train instead of tuning: each trial loads it.
            self.continue_training = False
        try:
            results = super().setup_experiment()
        except ZooError:
            self._remove_empty_run_folder()
            raise
        finally:
            self.continue_training = continuing
        if results is None:
            if continuing:  # fail now, not in every trial
                probe = self.create_envs(1, no_log=True)
                try:
                    self._load_checkpoint(probe, {"phase": self.phase})
                except ZooError:
                    self._remove_empty_run_folder()
                    raise
                finally:
                    probe.close()
            return None
        model, saved_hyperparams = results
        setattr(model, ENV_ID_ATTRIBUTE, self.env_name.gym_id)
        if self._checkpoint is not None:
            self._check_capturable(model)
        if self.resumed is not None:
            restore_model(model, self.resumed, self.callbacks)
            attach_monitor_file(model.get_env(), os.path.join(self.save_path, MONITOR_FILE))
        return model, saved_hyperparams

    def _check_capturable(self, model: BaseAlgorithm) -> None:
        """Checkpoints need an env whose state can be captured: else an error with ``--save-freq``, and
        no checkpoints (a note) with the default period."""
        assert model.env is not None
        try:
            vec_env_state(model.env)
        except ValueError as error:
            if self.save_freq_given:
                self._remove_empty_run_folder()
                raise ZooError(f"--save-freq {self.save_freq}: {error}") from error
            print(f"No resumable checkpoints for this run (pass --save-freq -1 to silence this): {error}")
            self.callbacks = [cb for cb in self.callbacks if cb is not self._checkpoint and cb is not self._run_files]
            self._checkpoint = self._run_files = None

    def _remove_empty_run_folder(self) -> None:
        """Remove this run's folder when bad input stopped it before anything was trained (never a
        resumed run's)."""
        if self.resumed is not None:
            return
        self.release_run()
        if os.path.isdir(self.save_path) and not any(name.endswith(".zip") for name in os.listdir(self.save_path)):
            shutil.rmtree(self.save_path)

    # ------------------------------------------------------------------ run folder, resume and saving
    @property
    def _trains_here(self) -> bool:
        """A run that trains a ppo_advcomm model in its own folder (not a tuning study)."""
        return self.is_advcomm_env and not self.optimize_hyperparameters

    def create_log_folder(self) -> None:
        if self._trains_here and self.resume:
            run = find_unfinished_run(
                self.log_path,
                str(self.env_name),
                vars(self.args),
                self._saved_hyperparams,
                ignore=("seed",) if self.random_seed else (),
            )
            if run is not None:
                self.resumed, self._lock = run, run.lock
                self.save_path = str(run.folder)
                self.params_path = f"{self.save_path}/{self.env_name}"
                seed = ""
                if self.random_seed:  # the command draws a seed: the run goes on with its own
                    self.seed = self.args.seed = int(run.args["seed"])
                    seed = f" with its seed {self.seed}"
                print(
                    f"Resuming the unfinished run {run.folder} from {run.checkpoint.name}{seed} "
                    f"({run.num_timesteps} of {self.n_timesteps} env steps done; --no-resume starts a new run)"
                )
        super().create_log_folder()
        if self._trains_here and self._lock is None:
            lock = RunLock(self.save_path)
            if lock.acquire():
                self._lock = lock

    def release_run(self) -> None:
        """Let go of the run folder's lock (the process's end does it too)."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def learn(self, model: BaseAlgorithm) -> None:
        if not self._trains_here:
            return super().learn(model)
        restored = self._run_files.restored if self._run_files is not None else None
        tensorboard = None
        if self.tensorboard_log is not None:
            tensorboard = (restored or {}).get("tensorboard_folder") or new_tensorboard_folder(self.tensorboard_log)
        keep_rows = restored["progress_rows"] if restored is not None else None
        model.set_logger(run_logger(self.save_path, self.verbose, tensorboard, keep_rows))
        if self._run_files is not None:
            self._run_files.tensorboard_folder = tensorboard
        kwargs: dict[str, Any] = {}
        if self.log_interval > -1:  # as rl_zoo3: -1 is SB3's default, below it no logging
            kwargs["log_interval"] = self.log_interval
        elif self.log_interval < -1:
            kwargs["log_interval"] = None
        if self.callbacks:
            kwargs["callback"] = self.callbacks
        total = self.n_timesteps
        if self.resumed is not None:  # sb3_advcomm.resume's route: go on counting to the run's budget
            total = max(self.n_timesteps - model.num_timesteps, 0)
            kwargs["reset_num_timesteps"] = False
        try:
            model.learn(total, **kwargs)
        except KeyboardInterrupt:
            pass  # as rl_zoo3: the model is saved, and the run counts as finished
        finally:
            if self.callbacks:
                self.callbacks[0].on_training_end()  # as rl_zoo3 (the progress bar)
            model.logger.close()
            try:
                assert model.env is not None
                model.env.close()
            except EOFError:
                pass

    def save_trained_model(self, model: BaseAlgorithm) -> None:
        if not self._trains_here:
            return super().save_trained_model(model)
        print(f"Saving to {self.save_path}")
        if self.normalize:
            vec_normalize = model.get_vec_normalize_env()
            assert vec_normalize is not None
            vec_normalize.save(os.path.join(self.params_path, "vecnormalize.pkl"))
        # Last, and whole or not at all: a run folder with its final model is a finished run.
        atomic_write(os.path.join(self.save_path, f"{self.env_name}.zip"), model_bytes(model))
        self.release_run()

    def _load_checkpoint(self, env: VecEnv, hyperparams: dict[str, Any], **kwargs: Any) -> BaseAlgorithm:
        """Load ``-i`` onto ``env`` with ``hyperparams`` (policy and policy_kwargs come from the zip)."""
        if self.is_advcomm_env:
            check_checkpoint(self.trained_agent, self.env_name.gym_id, env)
        settings = {key: value for key, value in hyperparams.items() if key not in ("policy", "policy_kwargs")}
        try:
            model = ALGOS[self.algo].load(self.trained_agent, env=env, device=self.device, **settings, **kwargs)
            if self.defences:
                print(f"Switching on defences {self.defences}")
                switch_defences(model, **self.defences)
        except ValueError as error:
            raise ZooError(f"-i {self.trained_agent}: {error}") from error
        setattr(model, ENV_ID_ATTRIBUTE, self.env_name.gym_id)
        return model

    def _load_pretrained_agent(self, hyperparams: dict[str, Any], env: VecEnv) -> BaseAlgorithm:
        print(f"Loading pretrained agent {self.trained_agent} for phase {self.phase}")
        return self._load_checkpoint(
            env, hyperparams, seed=self.seed, tensorboard_log=self.tensorboard_log, verbose=self.verbose
        )

    # ------------------------------------------------------------------ envs and callbacks
    def create_envs(self, n_envs: int, eval_env: bool = False, no_log: bool = False) -> VecEnv:
        if not self.is_advcomm_env:
            return super().create_envs(n_envs, eval_env, no_log)
        log_dir = None if eval_env or no_log else self.save_path
        env_kwargs = self.eval_env_kwargs if eval_env else self.env_kwargs
        try:
            env: VecEnv = make_vec_env(self.env_name.gym_id, n_envs, seed=self.seed, monitor=False, **env_kwargs)
        except (TypeError, ValueError) as error:  # zoo.train checked them (zoo/validation.py): a direct caller
            which = "evaluation" if eval_env else "training"
            raise ZooError(f"the {which} env of {self.env_name.gym_id} with {env_kwargs}: {error}") from error
        # A resumed run's monitor.csv is cut back to its checkpoint and appended to (setup_experiment).
        filename = os.path.join(log_dir, MONITOR_FILE) if log_dir and self.resumed is None else None
        env = VecMonitor(env, filename=filename)
        if self.vec_env_wrapper is not None:
            env = self.vec_env_wrapper(env)
        return self._maybe_normalize(env, eval_env)

    def _role_eval_kwargs(self) -> dict[str, Any]:
        return dict(
            n_eval_episodes=self.n_eval_episodes,
            deterministic=self.deterministic_eval,
            seed=self.eval_seed,
            fixed_length=self.eval_env_kwargs.get("early_termination") is False,
        )

    def create_callbacks(self) -> None:
        if not self.is_advcomm_env:
            return super().create_callbacks()
        if self.show_progress:
            self.callbacks.append(ProgressBarCallback())
        if self.eval_freq > 0 and not self.optimize_hyperparameters:
            self.eval_freq = max(self.eval_freq // self.n_envs, 1)
            if self.verbose > 0:
                print("Creating test environment")
            self.callbacks.append(
                RoleEvalCallback(
                    self.create_envs(self.n_eval_envs, eval_env=True),
                    callback_on_new_best=SaveVecNormalizeCallback(save_freq=1, save_path=self.params_path),
                    best_model_save_path=self.save_path,
                    log_path=self.save_path,
                    eval_freq=self.eval_freq,
                    verbose=self.verbose,
                    **self._role_eval_kwargs(),
                )
            )
        if self.save_freq > 0 and not self.optimize_hyperparameters:
            self._add_checkpoint()

    def _add_checkpoint(self) -> None:
        """An exact-resume checkpoint every ``save_freq`` env steps (all worlds together) into
        ``<run>/checkpoints/``, with the state of the stateful callbacks and of the log files."""
        tracked, untracked = [], []
        for callback in self.callbacks:
            if isinstance(callback, ProgressBarCallback):
                continue
            kind = type(callback)
            stateful = callable(getattr(kind, "state_dict", None)) and callable(getattr(kind, "load_state_dict", None))
            (tracked if stateful else untracked).append(callback)
        if untracked:
            names = ", ".join(type(callback).__name__ for callback in untracked)
            print(
                f"Warning: no state_dict() in the callbacks {names}: a resumed run starts them afresh (maybe inexact)"
            )
        self._run_files = RunFiles(self.save_path)
        self._checkpoint = ZooCheckpoint(
            self.save_freq,
            os.path.join(self.save_path, CHECKPOINTS),
            callbacks=[*tracked, self._run_files],
            snapshot_path=self.save_path if self.save_freq_given else None,
            verbose=self.verbose,
        )
        self.callbacks += [self._run_files, self._checkpoint]

    # ------------------------------------------------------------------ tuning
    def hyperparameters_optimization(self) -> None:
        if self.storage is not None and "://" in self.storage:
            create_rdb_schema(self.storage)
        super().hyperparameters_optimization()

    def objective(self, trial: optuna.Trial) -> float:
        if not self.is_advcomm_env:
            return super().objective(trial)
        kwargs = self._hyperparams.copy()
        trial.set_user_attr("phase", self.phase)
        trial.set_user_attr("start", self.trained_agent if self.continue_training else "")
        additional_args = {
            "policy_kwargs": kwargs.get("policy_kwargs"),
            "continue_training": self.continue_training,
            "n_timesteps": self.n_timesteps,
        }
        sampled = sample_ppo_advcomm_params(trial, self.n_actions, self.n_envs, additional_args)
        kwargs = merge_hyperparams(kwargs, sampled)
        env = self.create_envs(self.n_envs, no_log=True)
        verbose = self.verbose if self.verbose >= 2 else 0
        if self.continue_training:
            model = self._load_checkpoint(env, kwargs, seed=None, tensorboard_log=None, verbose=verbose)
        else:
            model = ALGOS[self.algo](
                env=env, tensorboard_log=None, seed=None, verbose=verbose, device=self.device, **kwargs
            )
        eval_env = self.create_envs(n_envs=self.n_eval_envs, eval_env=True)
        eval_freq = max(int(self.n_timesteps / self.n_evaluations) // self.n_envs, 1)
        path = None
        if self.optimization_log_path is not None:
            path = os.path.join(self.optimization_log_path, f"trial_{trial.number!s}")
        callbacks: list[BaseCallback] = get_callback_list({"callback": self.specified_callbacks})
        eval_callback = TrialRoleEvalCallback(
            eval_env,
            trial,
            best_model_save_path=path,
            log_path=path,
            eval_freq=eval_freq,
            verbose=0,
            **self._role_eval_kwargs(),
        )
        callbacks.append(eval_callback)
        try:
            model.learn(self.n_timesteps, callback=callbacks)
        except (AssertionError, ValueError) as error:
            # Sampled settings that break training (NaNs, ...) prune the trial, as in rl_zoo3.
            print(error)
            print("Sampled hyperparams:")
            pprint(sampled)
            raise optuna.exceptions.TrialPruned() from error
        finally:
            env.close()
            eval_env.close()
        if eval_callback.is_pruned:
            raise optuna.exceptions.TrialPruned()
        if not eval_callback.last_role_means:
            raise ZooError("no evaluation ran during the trial: raise -n or --n-evaluations")
        trial.set_user_attr("role_returns", dict(eval_callback.last_role_means))
        if self.tuning_objective == "role_return":
            value = learning_role_return(eval_callback.last_role_means, self.phase, model.threat_model)
        elif self.tuning_objective == "adv_gain":  # check_tuning_objective: the self-interested phase only
            value, returns = adversarial_gain(
                model,
                self.env_name.gym_id,
                self.eval_env_kwargs,
                self.n_eval_episodes,
                self.eval_seed,
                model.threat_model,
            )
            trial.set_user_attr("adv_comms_returns", returns)
            print(
                f"Trial {trial.number}: objective {value:.2f} ({returns['adv_comms_on']:.2f} with the agent's "
                f"messages, {returns['adv_comms_off']:.2f} with them cut)"
            )
        else:  # comms_gap (check_tuning_objective: the cooperative phase only)
            value, returns = communication_gap(
                model, self.env_name.gym_id, self.eval_env_kwargs, self.n_eval_episodes, self.eval_seed
            )
            trial.set_user_attr("comms_returns", returns)
            print(
                f"Trial {trial.number}: team return {returns['comms_on']:.2f} with links, "
                f"{returns['comms_off']:.2f} with links cut"
            )
        print(f"Trial {trial.number}: phase {self.phase}, per-role return {eval_callback.last_role_means}")
        return value


__all__ = ["AdvCommExperimentManager", "TrialRoleEvalCallback"]
