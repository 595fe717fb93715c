# The best trial of study sim-kv-ratio: trial 3 (eval/success_rate = 0.9333, eval/policy_latency_ms/p50 = 129.7).
# Train it again as it is (plain config paths, as on the command line):
#   acot train @best.yaml dataset=<LeRobot root> stats=<stats json> output=<run dir>
benchmark: sim
recipe: sim
model.iar.kv_downsample_ratio: 8
