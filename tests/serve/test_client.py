"""acot.serve.client.ServerPolicy against the real server (tiny random policy on loopback)."""

from __future__ import annotations

import pickle
import socket

import numpy as np
import pytest

from acot.serve.client import ServerPolicy
from tests.serve.conftest import ACTION_DIM, observation


def test_seeded_calls_reproduce_the_runner(server, runner):
    policy = ServerPolicy(f"ws://127.0.0.1:{server.port}")
    obs = observation(np.random.default_rng(0))
    assert policy.metadata["action_dim"] == ACTION_DIM
    out = policy(obs, seed=5)
    np.testing.assert_array_equal(out["actions"], runner.infer(obs, seed=5)["actions"])
    assert out["infer_ms"] > 0 and "server_timing" not in out and out["safety"]["fired"]
    assert not np.array_equal(policy(obs, seed=6)["actions"], out["actions"])
    policy.close()


def test_pickled_copies_reconnect_and_a_dropped_connection_is_reopened(server, runner, caplog):
    policy = ServerPolicy(f"ws://127.0.0.1:{server.port}")
    obs = observation(np.random.default_rng(1))
    first = policy(obs, seed=1)["actions"]
    copy = pickle.loads(pickle.dumps(policy))  # what Ray does to ship it to an env worker
    assert copy._ws is None
    np.testing.assert_array_equal(copy(obs, seed=1)["actions"], first)
    policy._ws.close()  # the connection drops between two chunks
    np.testing.assert_array_equal(policy(obs, seed=1)["actions"], first)
    assert "reconnecting" in caplog.text
    policy.close(), copy.close()


def test_the_servers_error_text_is_raised_with_its_reason(server):
    policy = ServerPolicy(f"ws://127.0.0.1:{server.port}")
    obs = observation(np.random.default_rng(2))
    del obs["prompt"]
    with pytest.raises(RuntimeError, match="invalid request: 'prompt' must be a non-empty string"):
        policy(obs, seed=0)
    assert policy(observation(np.random.default_rng(2)), seed=0)["actions"].shape[-1] == ACTION_DIM
    policy.close()


def test_unreachable_server_and_bad_addresses():
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ConnectionError, match="is `acot serve policy=<dir>` running there"):
        _ = ServerPolicy(f"ws://127.0.0.1:{port}", open_timeout_s=2).metadata
    with pytest.raises(ValueError, match="not a websocket URL"):
        ServerPolicy("127.0.0.1:8000")
