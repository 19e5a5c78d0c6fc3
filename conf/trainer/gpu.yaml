# Train on one CUDA GPU (TF32 matmuls when train.tf32; bf16 with train.precision=bf16-mixed).
#   python -m tapkit +method=surgmotion preset=paper trainer=gpu
# Keys are passed to lightning.Trainer.
accelerator: gpu
devices: 1
strategy: auto
num_nodes: 1
precision: ${train.precision}
