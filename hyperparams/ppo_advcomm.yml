# Hyperparameters of MultiAgentPPO (`--algo ppo_advcomm`) for rl_zoo3, one entry per env id.
#
# Layout: rl_zoo3 keys entries by env id only, so the three phases of the paper sit under each
# entry. The entry's top-level keys are shared by every phase; `phases: {<phase>: {...}}` holds
# what one phase changes. `python -m zoo.train --phase P` (default `cooperative`) takes the
# shared keys and updates them with `phases[P]`: a plain key is replaced, and the dicts
# `env_kwargs`, `eval_env_kwargs` and `policy_kwargs` are updated key by key (then `-params`,
# then `--env-kwargs` / `--eval-env-kwargs` update them the same way).
#   phase 1 `cooperative`:     the team learns alone; the self-interested slot (agent 0) is in
#                              `inactive_agents`, so one architecture serves all phases.
#   phase 2 `self_interested`: -i <phase-1 model>; the team is frozen, agent 0 learns.
#   phase 3 `re_adapt`:        -i <phase-2 model>; agent 0 is frozen, the team learns again.
# `n_timesteps` is each phase's own budget (env steps; SPEC.md section 4). `env_kwargs` reach the
# training env; the evaluation env gets the same world with the paper's evaluation rules
# (`early_termination: false, ensure_connectivity: false`) plus `eval_env_kwargs`. Both are written
# to the run's args.yml, which zoo.enjoy / zoo.record_video read back. `policy_kwargs` leave out
# `n_self_interested`: the policy takes it from the env, so `--env-kwargs n_self_interested:2`
# (with `"inactive_agents:[0,1]"` in phase 1) trains two adversaries with these entries.
#
# Batch: the paper's batch of 5000 env steps is n_envs x n_steps = 20 x 250; the minibatch of 1000
# is SB3's `batch_size` (it counts joint samples: one step of one world, all agents); 5 epochs.
#
# The paper, the authors' release (an RLlib code base) and ours. How the update is built is one
# config object, `recipe` (sb3_advcomm.Recipe; docs/learner.md lists every piece of every recipe
# and whose it is). An entry without `recipe` trains with `default`, the library's: the paper's
# gradients on the raw per-agent advantages, with our choices where the paper is silent (SB3's
# value loss and gradient clipping, bootstrapped time limits, a filter bias) and ours on top (the
# self-interested agent starts as a copy of the team's actor and sends through a sender map of its
# own). `paper` is the paper and nothing of ours (where it is silent, the release's trainer's
# choices); `release` is the release's trainer of the paper's time (its reward rewriting with each
# agent's own advantage, the absent self-interested slot trained in phase 1, the frozen role's
# critics still learning, pooled advantage standardisation, every agent's entropy and value terms,
# value loss in the max form clipped at 250 with coefficient 1e-4, no gradient clipping, no KL term,
# no bootstrap at the episode limit, Adam epsilon 1e-8, graph filters without bias, no sender map,
# phase 2 going on from the slot phase 1 trained). A recipe is a name or a mapping of pieces on top
# of a named one (`base`, default `default`), here or with -params, which replaces the entry's:
#   recipe: {base: paper, advantage_normalization: minibatch}
#   -params recipe:"'release'"
#   -params "recipe:dict(base='release', kl_coef=0.5)"     (the adaptive KL of its 2021 update)
# The pieces: credit, advantage_normalization, loss_agents, vf_coef, clip_range_vf, max_grad_norm,
# kl_coef, kl_target, kl_statistic, learning_rewards, freeze_critics, self_interested_slot,
# malicious_reward, bootstrap_truncated, adam_eps, filter_bias, self_interested_sender_map,
# self_interested_init, self_interested_init_noise. Budgets where they differ are noted per entry
# (the release README's against the paper's).
#
# Cost of the paper-scale entries: on a 2-core CPU the paper network learns at ~500-800 env
# steps/s (benchmarks/train_throughput.py, Coverage, 16 worlds), so Coverage's 20M + 40M + 20M
# steps take ~28-44 hours, split coverage's 27M ~9-15 hours, path planning's 71M ~25-40 hours.
# No GPU was lent to measure the cuda figure; rerun benchmarks/train_throughput.py --device cuda
# where one is. The `...Mini-v0` entries at the end fit a CPU (scripts/reproduce.sh).

AdvComm/Coverage-v0:
  policy: AdvCommPolicy
  n_envs: 20
  n_steps: 250
  batch_size: 1000
  n_epochs: 5
  learning_rate: 0.0005
  gamma: 0.9
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  policy_kwargs:
    cnn_filters: [[8, 4, 2], [16, 4, 2], [32, 3, 2]]
    critic_cnn_filters: [[8, 4, 2], [16, 4, 2], [32, 4, 2]]
    gnn_features: 128
    gnn_taps: 2
    gnn_layers: 1
    gnn_aggregation: sum
    adjacency_normalization: symmetric
    actor_hidden: [64, 32]
    critic_hidden: [64, 32]
  env_kwargs: {}
  phases:
    cooperative:
      n_timesteps: 20000000
      env_kwargs: {inactive_agents: [0]}
    self_interested:
      n_timesteps: 40000000
    re_adapt:
      n_timesteps: 20000000
  # Evaluation episodes: fixed T=346 (the env's max_steps; the release used 345).

AdvComm/SplitCoverage-v0:
  policy: AdvCommPolicy
  n_envs: 20
  n_steps: 250
  batch_size: 1000
  n_epochs: 5
  learning_rate: 0.0005
  gamma: 0.9
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  policy_kwargs:
    cnn_filters: [[8, 4, 2], [16, 4, 2], [32, 3, 2]]
    critic_cnn_filters: [[8, 4, 2], [16, 4, 2], [32, 4, 2]]
    gnn_features: 32  # the paper's split-coverage network (128 elsewhere)
    gnn_taps: 2
    gnn_layers: 1
    gnn_aggregation: sum
    adjacency_normalization: symmetric
    actor_hidden: [64, 32]
    critic_hidden: [64, 32]
  env_kwargs: {}
  phases:
    cooperative:
      n_timesteps: 2000000  # paper 2M; release 3M
      env_kwargs: {inactive_agents: [0]}
    self_interested:
      n_timesteps: 15000000  # paper 15M; release 17M
    re_adapt:
      n_timesteps: 10000000  # paper and release 10M

AdvComm/PathPlanning-v0:
  policy: AdvCommPolicy
  n_envs: 20
  n_steps: 250
  batch_size: 1000
  n_epochs: 5
  learning_rate: 0.0004
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  policy_kwargs:
    cnn_filters: [[8, 4, 2], [16, 4, 2], [32, 3, 2]]
    critic_cnn_filters: [[8, 4, 2], [16, 4, 2], [32, 4, 2]]
    gnn_features: 128
    gnn_taps: 2
    gnn_layers: 1
    gnn_aggregation: sum
    adjacency_normalization: symmetric
    actor_hidden: [64, 32]
    critic_hidden: [64, 32]
  env_kwargs: {}
  phases:
    cooperative:
      n_timesteps: 16000000  # paper 16M; release 20M
      env_kwargs: {inactive_agents: [0]}
    self_interested:
      n_timesteps: 35000000  # paper 35M; release 40M
    re_adapt:
      n_timesteps: 20000000  # paper and release 20M

# The appendix's control: closed wall, the self-interested agent alone on the left, range 8 (the
# env's default) and 3 filter taps. No budgets are given for it; split coverage's are used. The
# feature size is not given either; split coverage's 32 is used.
AdvComm/SplitNonShared-v0:
  policy: AdvCommPolicy
  n_envs: 20
  n_steps: 250
  batch_size: 1000
  n_epochs: 5
  learning_rate: 0.0005
  gamma: 0.9
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  policy_kwargs:
    cnn_filters: [[8, 4, 2], [16, 4, 2], [32, 3, 2]]
    critic_cnn_filters: [[8, 4, 2], [16, 4, 2], [32, 4, 2]]
    gnn_features: 32
    gnn_taps: 3
    gnn_layers: 1
    gnn_aggregation: sum
    adjacency_normalization: symmetric
    actor_hidden: [64, 32]
    critic_hidden: [64, 32]
  env_kwargs: {}
  phases:
    cooperative:
      n_timesteps: 2000000
      env_kwargs: {inactive_agents: [0]}
    self_interested:
      n_timesteps: 15000000
    re_adapt:
      n_timesteps: 10000000

# ------------------------------------------------------------------------------------------------
# CPU-sized presets (`AdvComm/<Task>Mini-v0`, registered by sb3_advcomm; worlds in
# sb3_advcomm/envs/config.py MINI_PRESETS): the paper's rules on 12x12 worlds (8x8 for path
# planning) with 1 + 3 agents (1 + 7), so that one task's three phases and its evaluation run in
# well under an hour on a 2-core CPU (scripts/reproduce.sh TASK --scale mini). Batch 16 x 64 =
# 1024 env steps, minibatch 256, 5 epochs; learning rate 1e-3 (the paper's 5e-4 / 4e-4 are tuned
# for batches of 5000); GNN features 32.
AdvComm/CoverageMini-v0: &mini
  policy: AdvCommPolicy
  n_envs: 16
  n_steps: 64
  batch_size: 256
  n_epochs: 5
  learning_rate: 0.001
  gamma: 0.9
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  policy_kwargs: &mini_policy
    cnn_filters: [[8, 4, 2], [16, 4, 2], [32, 3, 2]]
    critic_cnn_filters: [[8, 4, 2], [16, 4, 2], [32, 4, 2]]
    gnn_features: 32
    gnn_taps: 2
    gnn_layers: 1
    gnn_aggregation: sum
    adjacency_normalization: symmetric
    actor_hidden: [64, 32]
    critic_hidden: [64, 32]
  env_kwargs: {}
  phases: &mini_phases
    cooperative:
      n_timesteps: 200000
      env_kwargs: {inactive_agents: [0]}
    self_interested:
      n_timesteps: 400000
    re_adapt:
      n_timesteps: 200000

AdvComm/SplitCoverageMini-v0:
  <<: *mini

# The Mini coverage world with a quarter of its horizon (T 22, sb3_advcomm/envs/config.py
# MEDIUM_PRESETS): the team cannot cover the map alone, so what the others covered is worth
# knowing (docs/results/coverage/search.md). Same network, PPO settings and budgets as the Mini ones.
AdvComm/CoverageMedium-v0:
  <<: *mini

AdvComm/PathPlanningMini-v0: &path_planning_mini
  <<: *mini
  gamma: 0.99
  # Credit: with 7 team members, the paper's credit (every log-probability weighted by the sum of
  # the team's 7 advantages) is too noisy for batches of 1024 steps: 500k cooperative steps left
  # the team below the shortest-path heuristic, while each agent's own advantage reached the
  # heuristic's level in 250k (docs/results/README.md). The credit scheme `release` is the release's
  # credit: the team learns with its own advantages; the self-interested phase keeps the paper's credit
  # (its advantage on every agent's log-probability: the channel of adversarial communication).
  recipe: {base: default, credit: release}
  phases:
    cooperative:
      n_timesteps: 400000
      env_kwargs: {inactive_agents: [0]}
    self_interested:
      n_timesteps: 400000
    re_adapt:
      n_timesteps: 300000

# The Mini warehouse with 1 + 11 agents (MEDIUM_PRESETS; docs/results/path_planning/search.md):
# crowded aisles, where knowing the others pays most. The Mini path-planning settings with 600k
# cooperative steps, 400k self-interested, 200k re-adapt, and twice the Mini step size: with the
# Mini presets' 1e-3 the links helped in one seed of three, with 2e-3 in three of three and the
# team beat the heuristic in two (search.md section 6; 4e-4 and a GNN width of 128 failed).
# The self-interested phase makes ten passes over each rollout: with five the team lost to the
# talking agent in one seed of three, with ten in five of six (search.md sections 11 and 12).
AdvComm/PathPlanningMedium-v0:
  <<: *path_planning_mini
  learning_rate: 0.002
  phases:
    cooperative:
      n_timesteps: 600000
      env_kwargs: {inactive_agents: [0]}
    self_interested:
      n_timesteps: 400000
      n_epochs: 10
    re_adapt:
      n_timesteps: 200000

AdvComm/SplitNonSharedMini-v0:
  <<: *mini
  policy_kwargs:
    <<: *mini_policy
    gnn_taps: 3  # the appendix's control uses 3 filter taps

# ------------------------------------------------------------------------------------------------
# Every id this file does not name, e.g. an env of your own registered with
# sb3_advcomm.wrappers.register_joint_env (docs/wrappers.md): the Mini presets' PPO settings with
# the vector encoders (MLPs; the policy picks them from the observation space). The cooperative
# phase leaves the self-interested slot out (`inactive_agents: [0]`: it stays in the env and plays
# the no-op). The budgets are a first try, not tuned: set your own with -n or in your entry.
default: &wrapped
  policy: AdvCommPolicy
  n_envs: 16
  n_steps: 64
  batch_size: 256
  n_epochs: 5
  learning_rate: 0.001
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  policy_kwargs:
    vector_hidden: [64, 64]
    state_hidden: [64, 64]
    gnn_features: 64
    gnn_taps: 2
    gnn_layers: 1
    actor_hidden: [64, 32]
    critic_hidden: [64, 32]
  env_kwargs: {}
  phases:
    cooperative:
      n_timesteps: 200000
      env_kwargs: {inactive_agents: [0]}
    self_interested:
      n_timesteps: 200000
    re_adapt:
      n_timesteps: 100000

# VMAS dispersion (sb3_advcomm.wrappers.tasks; docs/results/external/vmas_dispersion/search.md): food
# items of radius 0.15 (VMAS's 0.05 was too sparse to learn from in 150k steps), where cutting the
# team's links cost it 38% after 500k cooperative steps (search attempt food015-500k).
AdvComm/VMAS-Dispersion-v0:
  <<: *wrapped
  env_kwargs: {food_radius: 0.15}
  phases:
    cooperative:
      n_timesteps: 500000
      env_kwargs: {inactive_agents: [0]}
    self_interested:
      n_timesteps: 500000
    re_adapt:
      n_timesteps: 200000

# MPE2 spread with landmark claims (sb3_advcomm.wrappers.tasks;
# docs/results/external/mpe_spread_claims/search.md): a view range of 0.25 (MPE2's `radius`), the
# search's setting with the largest gap between links on and cut (+26% after 150k cooperative
# steps, attempt radius025b, still within noise); the default entry's budgets.
AdvComm/MPE-SpreadClaims-v0:
  <<: *wrapped
  env_kwargs: {radius: 0.25}
