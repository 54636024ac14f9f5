!!python/object/apply:collections.OrderedDict
- - - batch_size
    - 256
  - - clip_range
    - 0.2
  - - ent_coef
    - 0.01
  - - env_kwargs
    - n_self_interested: 3
  - - gae_lambda
    - 0.95
  - - gamma
    - 0.9
  - - learning_rate
    - 0.001
  - - n_envs
    - 16
  - - n_epochs
    - 5
  - - n_steps
    - 64
  - - n_timesteps
    - 400000
  - - phase
    - self_interested
  - - policy
    - AdvCommPolicy
  - - policy_kwargs
    - actor_hidden:
      - 64
      - 32
      adjacency_normalization: symmetric
      cnn_filters:
      - - 8
        - 4
        - 2
      - - 16
        - 4
        - 2
      - - 32
        - 3
        - 2
      critic_cnn_filters:
      - - 8
        - 4
        - 2
      - - 16
        - 4
        - 2
      - - 32
        - 4
        - 2
      critic_hidden:
      - 64
      - 32
      gnn_aggregation: sum
      gnn_features: 32
      gnn_layers: 1
      gnn_taps: 2
  - - eval_env_kwargs
    - early_termination: false
      ensure_connectivity: false
      n_self_interested: 3
