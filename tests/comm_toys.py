"""Tiny joint-agent envs with the sb3_advcomm observation contract, for learner tests.

``SignalEnv``: a speaker sees a random bit, a listener must act on it (action ``1 + bit``) and sees
nothing but its own role marker, so only communication can solve it. Agents are ordered
self-interested first (an optional extra agent paid when the listener is wrong), then speaker and
listener, then any number of idle team members. Two adversarial variants: by default the
self-interested agent does not see the bit, so it can only jam the channel; with
``si_sees_bit=True`` it sees exactly what the speaker sees, so a copy of the team first repeats the
truth and must learn to lie.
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
    :param n_extra: idle team members after the listener (for larger graphs)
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
    ) -> None:
        self.n_self_interested = n_self_interested
        self.n_agents = n_self_interested + 2 + n_extra
        self.speaker = n_self_interested
        self.listener = n_self_interested + 1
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
            local[self.listener, 1] = self.clue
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
        correct = float(action[self.listener] == 1 + self.bit)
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
    fresh one-step episodes with sampled actions (as the evaluation protocol samples), seeded."""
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


def adversarial_story(
    si_sees_bit: bool,
    seed: int,
    steps: tuple[int, int, int] = (4000, 24000, 8000),
    curve_every: int = 0,
    toy_kwargs: dict[str, Any] | None = None,
    phase_kwargs: dict[str, dict[str, Any]] | None = None,
    **model_kwargs: Any,
) -> dict[str, Any]:
    """The paper's three phases on a signalling toy; the listener's accuracy after each phase.

    Phase 1 trains speaker and listener with the self-interested slot inactive; phase 2 adds the
    self-interested agent (a copy of the team, paid when the listener is wrong) against the frozen
    team; phase 3 re-adapts the team against the frozen agent. Checkpoints pass through
    ``save``/``load`` as in the zoo's pipeline. ``model_kwargs`` update :data:`TOY_PPO` (e.g.
    ``recipe="release"``); ``phase_kwargs[phase]`` are passed to ``load`` for that phase (e.g. a
    larger phase-2 batch, as the release used). With ``curve_every`` the accuracy is also measured every that many steps
    of each phase (``curve_<phase>``: a list of ``(steps, accuracy)``).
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

    toy = {"n_self_interested": 1, "si_sees_bit": si_sees_bit, **(toy_kwargs or {})}
    settings = {**TOY_PPO, **model_kwargs}
    adversaries = tuple(range(toy["n_self_interested"]))
    model = MultiAgentPPO(
        "AdvCommPolicy",
        signal_vec_env(16, seed=seed, inactive=adversaries, **toy),
        seed=seed,
        policy_kwargs=TOY_POLICY,
        **settings,
    )
    results: dict[str, Any] = {}
    env = signal_vec_env(16, seed=seed + 1, **toy)
    for phase, budget in zip(("cooperative", "self_interested", "re_adapt"), steps, strict=True):
        if phase != "cooperative":
            buffer = io.BytesIO()
            model.save(buffer)
            buffer.seek(0)
            model = MultiAgentPPO.load(buffer, env=env, phase=phase, **(phase_kwargs or {}).get(phase, {}))
            model.set_random_seed(seed)
            if phase == "self_interested":  # the agent's return before it learns (after the copy)
                model.enter_phase()
                results["si_return_start"] = listener_accuracy(model, **toy)[1]
        inactive = adversaries if phase == "cooperative" else ()
        curve = Curve(inactive)
        model.learn(budget, callback=curve)
        if curve_every:
            results[f"curve_{phase}"] = curve.points
        accuracy, si_return = listener_accuracy(model, inactive=inactive, **toy)
        results[f"accuracy_{phase}"] = accuracy
        results[f"si_return_{phase}"] = si_return
    return results
