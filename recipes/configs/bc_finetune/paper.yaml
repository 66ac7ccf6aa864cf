# The paper's method: the Health Projector and the action queries train on the expert's data,
# clipped targets, no residual, no anchoring, no DAgger. Add the paper's optimiser settings with
# --train "include recipes/configs/train/paper.yaml".
method:
  trainable: [health_projector, action_queries]
  health_residual: false
  healthy_anchored: false
train:
  clip_action_targets: true
dagger:
  rounds: 0
