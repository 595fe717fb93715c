"""Serve a trained policy over websockets with openpi's protocol (openpi-client's WebsocketClientPolicy works).

    acot serve policy=runs/sim/policy [serve.port=8000] [serve.host=127.0.0.1] [serve=libero]
    acot serve benchmark=sim policy=models:/acot-sim/3      (or models:/acot-sim@<alias>: the model registry)

Blocks until interrupted. `serve=<benchmark>` picks the client key aliases and the safety clamps.
"""

from __future__ import annotations

import logging

from omegaconf import DictConfig

from acot.configs import from_dict
from acot.eval.policy_runner import InferenceConfig, PolicyRunner
from acot.serve.safety import SafetyConfig
from acot.serve.server import PolicyServer, ServerConfig
from pipelines.common import dataset_spec, plain, weights_digest

logger = logging.getLogger(__name__)

SERVER_KEYS = ("host", "port", "max_message_bytes", "aliases", "log_every")


def policy_settings(cfg: DictConfig) -> tuple[InferenceConfig, SafetyConfig]:
    """The `serve.inference` and `serve.safety` sections, typed (shared with `acot rollout`)."""
    serve = plain(cfg.serve)
    return (
        from_dict(InferenceConfig, serve.get("inference"), "serve.inference"),
        from_dict(SafetyConfig, serve.get("safety"), "serve.safety"),
    )


def build_server(cfg: DictConfig) -> PolicyServer:
    from pipelines.tracking import resolve_policy

    policy_dir = resolve_policy(cfg)[0]
    serve = plain(cfg.serve)
    server_cfg = from_dict(ServerConfig, {k: serve[k] for k in SERVER_KEYS if k in serve}, "serve")
    inference, safety = policy_settings(cfg)
    runner = PolicyRunner.from_dir(policy_dir, dataset_spec(cfg), inference, safety)
    logger.info("policy %s on %s: %s", policy_dir, runner.device, runner.metadata)
    # The digest lets `acot rollout rollout.method=server` key its resumable log to these exact weights.
    return PolicyServer(runner, server_cfg, {"policy_sha256": weights_digest(policy_dir)})


def main(cfg: DictConfig) -> int:
    build_server(cfg).start().wait()
    return 0
