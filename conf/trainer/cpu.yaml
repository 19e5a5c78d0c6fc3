# Train on the CPU, one process (the default; CI and laptops).
#   python -m tapkit +method=surgmotion trainer=cpu
# Keys are passed to lightning.Trainer; precision follows train.precision (the preset's).
accelerator: cpu
devices: 1
strategy: auto
num_nodes: 1
precision: ${train.precision}
