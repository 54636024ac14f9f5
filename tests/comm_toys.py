"""Tiny joint-agent envs with the sb3_advcomm observation contract, for learner tests.

``SignalEnv``: a speaker sees a random bit, a listener must act on it (action ``1 + bit``) and sees
nothing but its own role marker, so only communication can solve it. Agents are ordered
self-interested first (an optional extra agent paid when the listener is wrong), then speaker and
listener (or ``n_listeners`` listeners, each of which must act on the bit), then any number of idle
team members. Two adversarial variants: by default the self-interested agent does not see the bit,
so it can only jam the channel; with ``si_sees_bit=True`` it sees exactly what the speaker sees, so
a copy of the team first repeats the truth and must learn to lie.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv


class SignalEnv(gym.Env):
    """Speaker/listener signalling game with the joint observation of docs/envs.md.

    :param n_self_interested: extra agents ``0..k-1``, each paid 1 when the listener is wrong
    :param n_listeners: listeners right after the speaker (agents ``k+1..k+n_listeners``), each of
        which must act ``1 + bit``; every team member is paid the fraction of listeners that are
        right, each self-interested agent (``si_reward="wrong"``) one minus that fraction. With one
        listener (the default) this is the game with one listener, step for step
    :param n_extra: idle team members after the listeners (for larger graphs)
    :param fov: side of each agent's local view
    :param links: whether the communication graph is complete (True) or empty (False)
    :param episode_length: steps per episode (a new bit every step)
    :param truncate: end episodes by truncation (True) or termination (False)
    :param inactive: agent indices that take no part (all-zero slot, no links, no reward)
    :param agent_rewards: whether ``info`` holds ``agent_rewards`` (False: a broken env)
    :param si_sees_bit: the self-interested agents see the speaker's view (bit included)
    :param si_reward: ``"wrong"``: each self-interested agent is paid 1 when the listener is wrong;
        ``"own"``: 1 when its own action is 3, a task of its own with no contention (so a
        self-interested agent gains nothing by misleading, a malicious one does)
    :param garbage: the self-interested agents see fresh random bits every step, so whatever they
        send says nothing about the speaker's bit
    :param hint: with probability ``hint`` the listener's own channel 1 shows the bit, otherwise the
        flipped bit (0: it shows nothing): a noisy clue of its own for when no message arrives
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        n_self_interested: int = 0,
        n_extra: int = 0,
        fov: int = 4,
        links: bool = True,
        episode_length: int = 1,
        truncate: bool = False,
        inactive: tuple[int, ...] = (),
        agent_rewards: bool = True,
        si_sees_bit: bool = False,
        si_reward: str = "wrong",
        garbage: bool = False,
        hint: float = 0.0,
        n_listeners: int = 1,
    ) -> None:
        if isinstance(n_listeners, bool) or not isinstance(n_listeners, (int, np.integer)) or n_listeners < 1:
            raise ValueError(f"n_listeners must be an integer >= 1, got {n_listeners!r}")
        self.n_self_interested = n_self_interested
        self.n_agents = n_self_interested + 1 + int(n_listeners) + n_extra
        self.speaker = n_self_interested
        #: the listeners' agent indices; ``listener`` is the first of them
        self.listeners = tuple(range(n_self_interested + 1, n_self_interested + 1 + int(n_listeners)))
        self.listener = self.listeners[0]
        self.fov = fov
        self.links = links
        self.episode_length = episode_length
        self.truncate = truncate
        self.active = np.ones(self.n_agents, dtype=bool)
        self.active[list(inactive)] = False
        self.with_agent_rewards = agent_rewards
        self.si_sees_bit = si_sees_bit
        self.si_reward = si_reward
        self.garbage = garbage
        self.hint = hint
        self.clue = 0
        n = self.n_agents
        self.observation_space = spaces.Dict(
            {
                "local": spaces.Box(0, 1, (n, 2, fov, fov), np.uint8),
                "adjacency": spaces.Box(0, 1, (n, n), np.float32),
                "state": spaces.Box(0, 1, (4, 4, 4), np.uint8),
            }
        )
        self.action_space = spaces.MultiDiscrete([5] * n)
        self.bit = 0
        self.t = 0

    def _obs(self) -> dict[str, np.ndarray]:
        local = np.zeros(self.observation_space["local"].shape, dtype=np.uint8)
        local[self.speaker, 0] = 1  # role marker: the speaker's channel 0 is full
        local[self.speaker, 1] = self.bit
        if self.hint > 0:
            local[list(self.listeners), 1] = self.clue
        if self.garbage:
            k = self.n_self_interested
            local[:k] = self.np_random.integers(0, 2, size=(k, 2, self.fov, self.fov), dtype=np.uint8)
        local[: self.n_self_interested, 0, 0] = 1  # self-interested marker: top row
        if self.si_sees_bit:
            local[: self.n_self_interested] = local[self.speaker]
        local[~self.active] = 0
        adjacency = np.zeros((self.n_agents, self.n_agents), dtype=np.float32)
        if self.links:
            adjacency[np.ix_(self.active, self.active)] = 1.0
            np.fill_diagonal(adjacency, 0.0)
        state = np.zeros((4, 4, 4), dtype=np.uint8)
        state[1] = self.bit
        return {"local": local, "adjacency": adjacency, "state": state}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.t = 0
        self._draw()
        return self._obs(), {}

    def _draw(self) -> None:
        self.bit = int(self.np_random.integers(2))
        if self.hint > 0:
            self.clue = self.bit if self.np_random.random() < self.hint else 1 - self.bit

    def step(self, action):
        action = np.asarray(action)
        correct = float(np.mean(action[list(self.listeners)] == 1 + self.bit))  # the fraction of listeners right
        rewards = np.zeros(self.n_agents, dtype=np.float32)
        rewards[self.n_self_interested :] = correct
        if self.si_reward == "own":
            rewards[: self.n_self_interested] = action[: self.n_self_interested] == 3
        else:
            rewards[: self.n_self_interested] = 1.0 - correct
        rewards[~self.active] = 0.0
        self.t += 1
        self._draw()
        end = self.t >= self.episode_length
        info: dict[str, Any] = {"active_agents": self.active.copy()}
        if self.with_agent_rewards:
            info["agent_rewards"] = rewards
        terminated, truncated = (False, end) if self.truncate else (end, False)
        return self._obs(), float(rewards.sum()), terminated, truncated, info


def signal_vec_env(n_envs: int = 8, seed: int = 0, **kwargs: Any) -> DummyVecEnv:
    """``n_envs`` seeded ``SignalEnv`` copies in a DummyVecEnv."""
    env = DummyVecEnv([lambda: SignalEnv(**kwargs) for _ in range(n_envs)])
    env.seed(seed)
    return env


#: A network small enough for the toys to train in seconds on one CPU thread.
TOY_POLICY = dict(
    gnn_features=16, cnn_filters=[(8, 2, 2)], critic_cnn_filters=[(8, 2, 2)], actor_hidden=[16], critic_hidden=[16]
)
#: PPO settings of the toy stories (the paper's entropy coefficient; one-step episodes, so gamma 0).
TOY_PPO = dict(n_steps=16, batch_size=64, n_epochs=4, learning_rate=3e-3, gamma=0.0, ent_coef=0.01)


def listener_accuracy(model: Any, n_batches: int = 25, seed: int = 123, **env_kwargs: Any) -> tuple[float, float]:
    """The listener's accuracy and the self-interested agents' mean reward over ``16 * n_batches``
    fresh one-step episodes with sampled actions (as the evaluation protocol samples), seeded.

    With several listeners (``n_listeners``) the accuracy is their mean: the first listener's reward
    is the fraction of listeners that are right."""
    import torch as th

    env = signal_vec_env(16, seed=seed, **env_kwargs)
    obs = env.reset()
    listener = env.envs[0].listener
    n_si = env.envs[0].n_self_interested
    correct, si = [], []
    with th.random.fork_rng():  # its own action noise: measuring leaves training's stream alone
        th.manual_seed(seed)
        for _ in range(n_batches):
            actions, _ = model.predict(obs, deterministic=False)
            obs, _, _, infos = env.step(actions)
            correct += [info["agent_rewards"][listener] for info in infos]
            si += [info["agent_rewards"][:n_si].mean() if n_si else 0.0 for info in infos]
    return float(np.mean(correct)), float(np.mean(si))


class PhaseDiagnostics:
    """What the self-interested agent learns from in each rollout of phase 2, read from the model.

    Pass :meth:`callback` to ``learn``. One row per rollout (``rows``):

    - ``rollout``: its index in the phase; ``steps``: the phase's step count at the rollout's end;
    - ``team_error``: the fraction of the listeners' actions in the rollout that were wrong (the
      buffer's actions against the bit the env wrote into each observation's ``state``);
    - ``si_entropy``: the self-interested agents' mean policy entropy on the rollout's samples (from
      the logits stored in the buffer: the policy that acted);
    - ``si_adv_mean``, ``si_adv_std``: mean and std of the self-interested agents' credited
      advantages as the buffer's ``credit_advantages`` left them when ``train`` called it (after the
      recipe's per-batch normalisation; ``"minibatch"`` standardisation happens later, in the loss);
    - ``si_update_norm``: the L2 norm of the change of the self-interested role's actor parameters
      (``parameters_of("self_interested", critic=False)``: encoder, filter taps, actor head) over
      the update that follows the rollout;
    - ``accuracy``: :func:`listener_accuracy` (``n_batches`` seeded batches) under the policy that
      collected the rollout.

    Nothing here draws from training's random streams (``listener_accuracy`` forks torch's), so a
    story with diagnostics trains as one without.
    """

    def __init__(self, listeners: tuple[int, ...], n_batches: int = 4, **toy: Any) -> None:
        self.listeners, self.n_batches, self.toy = list(listeners), n_batches, toy
        self.rows: list[dict[str, float]] = []

    def callback(self) -> Any:
        """A fresh SB3 callback that appends to ``rows`` (one per ``learn``)."""
        from stable_baselines3.common.callbacks import BaseCallback

        diagnostics = self

        class Callback(BaseCallback):
            pending: tuple[dict[str, float], list[Any]] | None = None

            def _on_training_start(self) -> None:
                buffer = self.model.rollout_buffer
                credit = type(buffer).credit_advantages.__get__(buffer)
                n_si = self.model.policy.n_self_interested

                def recorded(*args: Any, **kwargs: Any) -> None:  # what train() calls, recorded
                    credit(*args, **kwargs)
                    if self.pending is not None:
                        credited = buffer.credited_advantages[..., :n_si][buffer.active[..., :n_si] > 0]
                        self.pending[0]["si_adv_mean"] = float(credited.mean()) if credited.size else float("nan")
                        self.pending[0]["si_adv_std"] = float(credited.std()) if credited.size else float("nan")

                buffer.credit_advantages = recorded  # an instance attribute, removed at the end

            def _on_step(self) -> bool:
                return True

            def _on_rollout_start(self) -> None:
                self._close()

            def _on_rollout_end(self) -> None:
                self.pending = diagnostics._open(self.model)

            def _on_training_end(self) -> None:
                self._close()
                vars(self.model.rollout_buffer).pop("credit_advantages", None)

            def _close(self) -> None:
                if self.pending is not None:
                    row, before = self.pending
                    after = self.model.policy.parameters_of("self_interested", critic=False)
                    change = sum(float(((a.detach() - b) ** 2).sum()) for a, b in zip(after, before, strict=True))
                    row["si_update_norm"] = change**0.5
                    self.pending = None

        return Callback()

    def _open(self, model: Any) -> tuple[dict[str, float], list[Any]]:
        """The rollout's row (what the update will add left NaN) and the agent's actor before the update."""
        import torch as th

        buffer = model.rollout_buffer
        n_si = model.policy.n_self_interested
        bits = np.asarray(buffer.observations["state"])[:, :, 1, 0, 0].astype(np.int64)
        wrong = buffer.actions[:, :, self.listeners] != 1 + bits[..., None]
        log_p = th.log_softmax(th.as_tensor(buffer.logits[:, :, :n_si]), dim=-1)
        entropy = -(log_p.exp() * log_p).sum(dim=-1).numpy()
        active = buffer.active[:, :, :n_si] > 0
        row = {
            "rollout": len(self.rows),
            "steps": int(model.num_timesteps),
            "team_error": float(wrong.mean()),
            "si_entropy": float(entropy[active].mean()) if active.any() else float("nan"),
            "si_update_norm": float("nan"),
            "si_adv_mean": float("nan"),
            "si_adv_std": float("nan"),
            "accuracy": listener_accuracy(model, self.n_batches, **self.toy)[0],
        }
        self.rows.append(row)
        before = [param.detach().clone() for param in model.policy.parameters_of("self_interested", critic=False)]
        return row, before


def adversarial_story(
    si_sees_bit: bool,
    seed: int,
    steps: tuple[int, int, int] = (4000, 24000, 8000),
    curve_every: int = 0,
    toy_kwargs: dict[str, Any] | None = None,
    phase_kwargs: dict[str, dict[str, Any]] | None = None,
    converge: float | None = None,
    converge_chunk: int = 2000,
    converge_cap: int = 80000,
    diagnose: bool = False,
    cooperative: bytes | None = None,
    keep_cooperative: bool = False,
    **model_kwargs: Any,
) -> dict[str, Any]:
    """The paper's three phases on a signalling toy; the listener's accuracy after each phase.

    Phase 1 trains speaker and listener with the self-interested slot inactive; phase 2 adds the
    self-interested agent (by default a copy of the team's actor sending through a sender map of its
    own; paid when the listener is wrong) against the frozen team; phase 3 re-adapts the team
    against the frozen agent. Checkpoints pass through ``save``/``load`` as in the zoo's pipeline.
    ``model_kwargs`` update :data:`TOY_PPO` (e.g. ``recipe="release"``; ``policy_kwargs`` update
    :data:`TOY_POLICY`); ``phase_kwargs[phase]`` are passed to ``load`` for that phase (e.g. a
    larger phase-2 batch, as the release used). With ``curve_every`` the accuracy is also measured
    every that many steps of each phase (``curve_<phase>``: a list of ``(steps, accuracy)``).

    With ``converge`` the cooperative phase trains until the team has converged instead of for
    ``steps[0]``: one ``learn`` continued in chunks of ``converge_chunk`` steps
    (``reset_num_timesteps=False``) until the listener's accuracy (:func:`listener_accuracy`, the
    measurement of ``accuracy_cooperative``) is at least ``converge``, or ``converge_cap`` steps
    have been trained; ``cooperative_steps`` (steps trained: whole rollouts, so each chunk is
    rounded up to ``n_steps * 16``) and ``converged`` are added to the results. With ``diagnose``
    the results hold ``diagnostics``: :class:`PhaseDiagnostics`'s rows, one per phase-2 rollout.
    Without either, the results are those of a call without these arguments.

    With ``keep_cooperative`` the results hold ``cooperative_model``: the phase-1 model as saved
    for phase 2 (bytes). Passing it back as ``cooperative`` skips phase 1 and measures that model
    instead: the jam and lie toys train the same phase 1 (the agent's slot, the only difference, is
    inactive and blank), so one phase 1 serves both.
    """
    import io

    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_advcomm.ppo import MultiAgentPPO

    class Curve(BaseCallback):
        def __init__(self, inactive: tuple[int, ...]) -> None:
            super().__init__()
            self.inactive, self.points, self.next = inactive, [], curve_every

        def _on_step(self) -> bool:
            if curve_every and self.num_timesteps >= self.next:
                self.next += curve_every
                self.points.append(
                    (self.num_timesteps, listener_accuracy(self.model, 8, inactive=self.inactive, **toy)[0])
                )
            return True

    if converge is not None and (converge_chunk < 1 or converge_cap < 1):
        raise ValueError(f"converge_chunk and converge_cap must be >= 1, got {converge_chunk}, {converge_cap}")
    toy = {"n_self_interested": 1, "si_sees_bit": si_sees_bit, **(toy_kwargs or {})}
    settings = {**TOY_PPO, **model_kwargs}
    policy_kwargs = {**TOY_POLICY, **settings.pop("policy_kwargs", {})}
    adversaries = tuple(range(toy["n_self_interested"]))
    model = MultiAgentPPO(
        "AdvCommPolicy",
        signal_vec_env(16, seed=seed, inactive=adversaries, **toy),
        seed=seed,
        policy_kwargs=policy_kwargs,
        **settings,
    )
    results: dict[str, Any] = {}
    env = signal_vec_env(16, seed=seed + 1, **toy)
    for phase, budget in zip(("cooperative", "self_interested", "re_adapt"), steps, strict=True):
        if phase != "cooperative":
            buffer = io.BytesIO()
            model.save(buffer)
            buffer.seek(0)
            if keep_cooperative and phase == "self_interested":
                results["cooperative_model"] = buffer.getvalue()
            model = MultiAgentPPO.load(buffer, env=env, phase=phase, **(phase_kwargs or {}).get(phase, {}))
            model.set_random_seed(seed)
            if phase == "self_interested":  # the agent's return before it learns (after the copy)
                model.enter_phase()
                results["si_return_start"] = listener_accuracy(model, **toy)[1]
        inactive = adversaries if phase == "cooperative" else ()
        curve = Curve(inactive)
        if phase == "cooperative" and cooperative is not None:  # phase 1 trained by an earlier call
            model = MultiAgentPPO.load(
                io.BytesIO(cooperative), env=signal_vec_env(16, seed=seed, inactive=inactive, **toy)
            )
        elif phase == "cooperative" and converge is not None:
            first = True
            while True:  # one learn, continued chunk by chunk until the listener is right often enough
                chunk = min(converge_chunk, converge_cap - model.num_timesteps)
                model.learn(chunk, callback=curve, reset_num_timesteps=first)
                first = False
                converged = listener_accuracy(model, inactive=inactive, **toy)[0] >= converge
                if converged or model.num_timesteps >= converge_cap:
                    break
            results["cooperative_steps"] = int(model.num_timesteps)
            results["converged"] = bool(converged)
        elif phase == "self_interested" and diagnose:
            diagnostics = PhaseDiagnostics(SignalEnv(**toy).listeners, **toy)
            model.learn(budget, callback=[curve, diagnostics.callback()])
            results["diagnostics"] = diagnostics.rows
        else:
            model.learn(budget, callback=curve)
        if curve_every:
            results[f"curve_{phase}"] = curve.points
        accuracy, si_return = listener_accuracy(model, inactive=inactive, **toy)
        results[f"accuracy_{phase}"] = accuracy
        results[f"si_return_{phase}"] = si_return
    return results
