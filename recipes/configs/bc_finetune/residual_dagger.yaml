# The default method (what `python recipes/bc_finetune.py` runs): the healthy-anchored Health
# Projector and the health-gated residual on unclipped targets, then two DAgger rounds.
method:
  trainable: [health_projector, health_residual]
  health_residual: true
  healthy_anchored: true
train:
  clip_action_targets: false
dagger:
  rounds: 2
