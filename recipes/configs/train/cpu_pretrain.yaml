# The CPU pretraining optimiser settings (pretrain's defaults).
steps: 3000
batch_size: 32
grad_accumulation: 1
lr: 3.0e-4
weight_decay: 0.01
warmup_steps: 100
decay_step: null
grad_clip: 1.0
