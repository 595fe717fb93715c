# The best trial of study sim-pruning-unpruned: trial 0 (eval/success_rate = 0.3667).
# Train it again as it is (plain config paths, as on the command line):
#   acot train @best.yaml dataset=<LeRobot root> stats=<stats json> output=<run dir>
benchmark: sim
recipe: sim
train.steps: 800
train.eval_every: 100
train.optim.lr: 0.001
