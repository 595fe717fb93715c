# The best trial of study sim-ablation-2: trial 0 (eval/success_rate = 0.9889).
# Train it again as it is (plain config paths, as on the command line):
#   acot train @best.yaml dataset=<LeRobot root> stats=<stats json> output=<run dir>
benchmark: sim
recipe: sim
model.variant: iar
train.seed: 1
