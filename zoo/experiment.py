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
  whatever rl_zoo3's per-env default (greedy for non-Atari envs).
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
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, ProgressBarCallback
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from sb3_advcomm.callbacks import RoleEvalCallback
from sb3_advcomm.defences import check_defences, switch_defences
from sb3_advcomm.envs.vec_env import is_grid_task, is_joint_env_id, make_vec_env
from zoo.checkpoints import ENV_ID_ATTRIBUTE, check_checkpoint
from zoo.errors import ZooError
from zoo.hyperparams import (
    PHASES_NEEDING_CHECKPOINT,
    as_dict,
    check_phase_name,
    eval_env_kwargs_of,
    load_hyperparams_file,
    merge_hyperparams,
    resolve_phase,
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

    @property
    def is_advcomm_env(self) -> bool:
        return is_joint_env_id(self.env_name.gym_id)

    # ------------------------------------------------------------------ hyperparameters and phases
    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        print(f"Loading hyperparameters from: {self.config}")
        table = load_hyperparams_file(self.config)
        env_id = self.env_name.gym_id
        if env_id in table:
            entry = table[env_id]
        elif "default" in table:
            print("Using 'default' hyperparameters")
            entry = table["default"]
        else:
            raise ZooError(f"no hyperparameters for {env_id} in {self.config}; it has {sorted(table)}")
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
        return model, saved_hyperparams

    def _remove_empty_run_folder(self) -> None:
        """Remove this run's folder when bad input stopped it before anything was trained."""
        if os.path.isdir(self.save_path) and not any(name.endswith(".zip") for name in os.listdir(self.save_path)):
            shutil.rmtree(self.save_path)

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
        except ValueError as error:
            which = "--eval-env-kwargs" if eval_env else "--env-kwargs"
            raise ZooError(f"{which} for {self.env_name.gym_id}: {error}") from error
        env = VecMonitor(env, filename=os.path.join(log_dir, "monitor.csv") if log_dir else None)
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
        if self.save_freq > 0:
            self.save_freq = max(self.save_freq // self.n_envs, 1)
            self.callbacks.append(
                CheckpointCallback(
                    save_freq=self.save_freq, save_path=self.save_path, name_prefix="rl_model", verbose=1
                )
            )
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
