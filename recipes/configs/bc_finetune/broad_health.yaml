# Fine-tuning data over health's whole range: the paper grid once per task, joint and level, the healthy episodes,
# and 1,500 episodes whose health is drawn from the training distribution (one joint in 60% of them, two in 30%,
# three in 10%; continuous weakness in [0.2, 0.95]; a quarter striking mid-episode at steps 40-80; a tenth
# healthy). 2,000 steps of the default trainable set, no DAgger rounds. Add
# --method.trainable "[health_projector, health_residual, action_head]" --train.lr 3e-4 to train the head too.
data:
  random_episodes: 1500
  health:
    num_degraded: [1, 2, 3]
    num_degraded_probabilities: [0.6, 0.3, 0.1]
    onset_probability: 0.25
train:
  steps: 2000
dagger:
  rounds: 0
