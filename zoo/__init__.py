"""The RL Zoo face of sb3_advcomm: rl_zoo3's train / enjoy / record_video / tuning for MultiAgentPPO.

``python -m zoo.train``, ``python -m zoo.enjoy`` and ``python -m zoo.record_video`` register the
algorithm as ``ppo_advcomm`` in rl_zoo3 (``zoo.registration.register``) and then run rl_zoo3's own
commands, with the phase of the paper's three-phase protocol picked by ``--phase``
(``docs/zoo.md``). ``zoo.evaluate``, ``zoo.table``, ``zoo.arms_race``, ``zoo.plot_training`` and
``zoo.interpret`` read the run folders those commands write.

What the commands share, one concept a module: ``errors`` (one-line user errors),
``registration`` (the algorithm's name, rl_zoo3's tables, argv defaults), ``hyperparams`` (the
yml file and its phases), ``checkpoints`` (checks on ``-i``), ``tuning`` (the Optuna space and
objective), ``playback`` (enjoy/record_video's test env and model lookup), ``runs`` (reading run
folders), ``resume`` (checkpoints of a run and going on with a killed one) and ``experiment``
(rl_zoo3's ExperimentManager for MultiAgentPPO).
"""

from sb3_advcomm.extras import require_installed

for _module in ("rl_zoo3", "optuna"):
    require_installed(_module, "zoo", "the zoo commands (python -m zoo.<command>)")
