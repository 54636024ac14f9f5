"""The RL Zoo face of sb3_advcomm: rl_zoo3's train / enjoy / record_video / tuning for MultiAgentPPO.

``python -m zoo.train``, ``python -m zoo.enjoy`` and ``python -m zoo.record_video`` register the
algorithm as ``ppo_advcomm`` in rl_zoo3 (``zoo.common.register``) and then run rl_zoo3's own
commands, with the phase of the paper's three-phase protocol picked by ``--phase``
(``docs/zoo.md``).
"""
