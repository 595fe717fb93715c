# `acot submit --profile local`: a Ray head on this machine, started with
#   ray start --head --dashboard-host=127.0.0.1
# A profile names a cluster's dashboard address and the environment variables its jobs get (never secrets:
# the Ray token is read from ~/.ray/auth_token or RAY_AUTH_TOKEN, the MLflow URI from the command's config).
address: http://127.0.0.1:8265
env_vars: {}
