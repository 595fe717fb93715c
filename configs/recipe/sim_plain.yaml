# @package _global_
# The plain ACoT model trained from scratch on the embedded `sim` suite, on 2 CPU cores in about 15 minutes:
# the `small` preset and the embedded training settings, without a conditioning extension. The recipe the
# paper's ablations (variants, IAR options) are run with on this machine; `recipe=sim` adds the extension.
# Every value below overrides a default of acot/train/config.py (the official recipe's) or of the preset.
model:
  preset: small
train:
  steps: 2300              # what fits the 15-minute CPU budget (docs/performance.md)
  global_batch_size: 32
  noise_draws: 2           # flow draws per observation sharing one prefix pass (each costs ~1/4 of a prefix)
  log_every: 10
  eval_every: 400
  optim:
    lr: 1.0e-3             # from scratch, not fine-tuning (the official 5e-5 is for pi0.5 weights)
    schedule: cosine
    warmup_steps: 100
  data:
    # the state token is masked on a fifth of the samples: a policy that sees the robot's own pose learns
    # to copy it and ignores the cameras (docs/experiments/sim-log.md)
    state_dropout: 0.2
    task_sampling: tasks   # an equal share per task (uniform over frames gives the longest task most)
  checkpoint:
    every: 400
