# @package _global_
# The official ACoT-VLA fine-tuning recipe (the paper's JAX implementation: AdamW 0.9/0.95, eps 1e-8, wd 1e-10, clip 1.0,
# linear warmup 10k steps to 5e-5 then constant, EMA 0.999, global batch 128, augmentation on): these are the
# defaults of acot/train/config.py, so this file sets only the model. PaliGemma 3B + two Gemma-300M experts
# with the LLM frozen, initialised from a pi0.5 base checkpoint, which you provide (no hub downloads here):
#   model.init=/path/to/pi05_base   (a LeRobot `pi05` model.safetensors, or the directory holding it)
# `acot train` refuses a frozen LLM without it. The benchmark recipes below set the step counts.
model:
  preset: full
  action_dim: 32           # actions padded with zero dims to pi0.5's 32, whose action projections then load
ray:
  use_gpu: true            # one GPU per worker; set ray.num_workers to the GPUs you have
  parallel: fsdp2
