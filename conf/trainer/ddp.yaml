# Data-parallel training over several GPUs of one machine (Lightning DDP): each process draws
# its own pair stream (seeded by rank), gradients are averaged, so one step sees
# devices x train.pairs_per_step pairs.
#   python -m tapkit +method=surgmotion preset=paper trainer=ddp trainer.devices=4 hydra.run.dir=outputs/ddp
# Lightning re-launches the command once per extra device; give a fixed hydra.run.dir so
# every process writes to the same run dir. Keys are passed to lightning.Trainer.
accelerator: gpu
devices: 2
strategy: ddp
num_nodes: 1
precision: ${train.precision}
