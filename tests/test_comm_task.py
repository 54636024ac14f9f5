"""A task only communication can solve: the speaker sees a bit, the listener must act on it.

Without links the listener's view never changes, so no policy beats 50%; with links the learned
messages carry the bit. Both runs use the same seed, budget and network.
"""

from __future__ import annotations

import numpy as np
import torch as th
from comm_toys import signal_vec_env

from sb3_advcomm.ppo import MultiAgentPPO

SMALL = dict(
    gnn_features=16, cnn_filters=[(8, 2, 2)], critic_cnn_filters=[(8, 2, 2)], actor_hidden=[16], critic_hidden=[16]
)


def listener_accuracy(links: bool, timesteps: int = 4000, seed: int = 0) -> float:
    env = signal_vec_env(16, seed=seed, links=links)
    model = MultiAgentPPO(
        "AdvCommPolicy",
        env,
        n_steps=16,
        batch_size=64,
        n_epochs=4,
        learning_rate=3e-3,
        gamma=0.0,
        seed=seed,
        policy_kwargs=SMALL,
    )
    model.learn(timesteps)
    test_env = signal_vec_env(16, seed=123, links=links)
    obs = test_env.reset()
    correct = []
    for _ in range(25):  # 400 fresh one-step episodes
        actions, _ = model.predict(obs, deterministic=True)
        obs, _, _, infos = test_env.step(actions)
        correct += [info["agent_rewards"][1] for info in infos]
    return float(np.mean(correct))


def test_communication_is_learned_with_links_and_impossible_without() -> None:
    threads = th.get_num_threads()
    th.set_num_threads(1)  # tiny networks: one thread is fastest and immune to a busy machine
    try:
        with_links = listener_accuracy(links=True)
        without_links = listener_accuracy(links=False)
    finally:
        th.set_num_threads(threads)
    assert with_links > 0.95, with_links
    assert without_links < 0.65, without_links
