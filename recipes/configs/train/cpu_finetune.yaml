# The CPU fine-tuning optimiser settings (bc_finetune's defaults).
steps: 600
batch_size: 32
grad_accumulation: 1
lr: 1.0e-3
weight_decay: 0.01
warmup_steps: 50
decay_step: null
grad_clip: 1.0
