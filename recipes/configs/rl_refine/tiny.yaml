# A smoke test of the whole pipeline in seconds (ResidualPPOConfig.tiny(), ResidualSACConfig.tiny() and RefineConfig.tiny()): two
# iterations of 2 arms x 16 steps for residual_ppo and residual_sac, of four 16-step episodes for chunk_ppo. Add --eval.episodes_per_cell 0 to skip the evaluations.
refine:
  iterations: 2
  episodes_per_iteration: 4
  group_size: 2
  max_episode_steps: 16
  ppo_epochs: 2
  minibatch_size: 4
residual:
  iterations: 2
  num_envs: 2
  steps_per_env: 16
  max_episode_steps: 24
  ppo_epochs: 2
  minibatch_size: 16
  hidden_dim: 32
  critic_hidden_dim: 32
  checkpoint_every: 1
sac:
  iterations: 2
  num_envs: 2
  steps_per_env: 16
  max_episode_steps: 24
  batch_size: 16
  prior_transitions: 32
  warmup_transitions: 16
  buffer_size: 256
  hidden_dim: 32
  critic_hidden_dim: 32
  checkpoint_every: 1
