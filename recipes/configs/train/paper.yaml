# The paper's optimiser settings (TrainConfig.paper()): AdamW 2e-4, 500 warm-up steps, x0.1 at 10K,
# 15K steps, batch 8 x 2 accumulation, gradient clip 1.0.
steps: 15000
batch_size: 8
grad_accumulation: 2
lr: 2.0e-4
weight_decay: 0.01
warmup_steps: 500
decay_step: 10000
decay_factor: 0.1
grad_clip: 1.0
