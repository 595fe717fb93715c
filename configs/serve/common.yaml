# The policy as it is deployed: `acot serve` uses all of it; `acot rollout` evaluates the policy exactly as
# it would be served, so it reads `inference` and `safety` from here too. Schemas: acot.serve.server.ServerConfig,
# acot.eval.policy_runner.InferenceConfig, acot.serve.safety.SafetyConfig.
host: 127.0.0.1          # loopback: the protocol has no authentication; 0.0.0.0 exposes it to the network
port: 8000
max_message_bytes: 16777216
log_every: 100           # requests between latency summaries in the server log
aliases: {}              # client observation key -> our key (LeRobot feature name)
inference:
  action_steps: 10       # Euler steps of the action flow (official: 10)
  ear_steps: 10          # Euler steps of the EAR's coarse flow (official: 10)
  device: auto
  seed: 0
  compile: none          # the denoising step: none (eager) | default (torch.compile) | graphs (CUDA graphs)
  warmup_batches: [1]    # batch sizes compiled at load (a rollout adds its policy actor's batch)
safety: {}
