"""The websocket server over the real PolicyRunner (tiny random policy), on loopback with a free port."""

import json
import logging
import re
import urllib.request

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosedError
from websockets.sync.client import connect

from acot.model.config import ConditioningConfig
from acot.serve.protocol import packb, unpackb
from acot.serve.server import PolicyServer, ServerConfig, apply_aliases
from tests.serve.conftest import ACTION_DIM, FRONT, STATE, make_runner, observation


def _client(server):
    ws = connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None, open_timeout=10)
    return ws, unpackb(ws.recv(timeout=10))


def test_metadata_frame_then_chunks(server):
    ws, metadata = _client(server)
    with ws:
        assert metadata["protocol"] == "openpi-msgpack-numpy" and metadata["action_dim"] == ACTION_DIM
        assert metadata["aliases"]["observation/image"] == FRONT
        ws.send(packb(observation(np.random.default_rng(0))))
        reply = unpackb(ws.recv(timeout=30))
    assert reply["actions"].shape == (6, ACTION_DIM) and reply["coarse_actions"].shape == (4, ACTION_DIM)
    assert np.all(np.abs(reply["actions"]) <= 1.0)  # the safety layer's bounds
    assert reply["safety"]["fired"]  # an untrained policy with wide statistics: the clamp must have fired
    assert reply["server_timing"]["infer_ms"] > 0


def test_openpi_keys_and_ours_give_the_same_chunk(server, runner):
    ours = observation(np.random.default_rng(1))
    theirs = observation(np.random.default_rng(1), openpi_keys=True)
    assert "observation/image" in theirs and FRONT not in theirs
    # The server draws fresh noise per request, so compare against the runner with a fixed seed instead.
    aliased = apply_aliases(theirs, server.config.aliases)
    np.testing.assert_array_equal(
        runner.infer(aliased, seed=3)["actions"], runner.infer(ours, seed=3)["actions"]
    )
    ws, _ = _client(server)
    with ws:
        ws.send(packb(theirs))
        assert unpackb(ws.recv(timeout=30))["actions"].shape == (6, ACTION_DIM)


def test_a_seeded_request_gets_the_runners_seeded_chunk(server, runner):
    """The optional `seed` key makes a remote chunk reproducible: what `acot rollout rollout.method=server`
    relies on to match a local evaluation."""
    obs = observation(np.random.default_rng(4))
    ws, _ = _client(server)
    with ws:
        replies = []
        for seed in (11, np.int64(11), 12):
            ws.send(packb({**obs, "seed": seed}))
            replies.append(unpackb(ws.recv(timeout=30))["actions"])
    np.testing.assert_array_equal(replies[0], runner.infer(obs, seed=11)["actions"])
    np.testing.assert_array_equal(replies[1], replies[0])
    assert not np.array_equal(replies[2], replies[0])


@pytest.mark.parametrize(
    ("mutate", "problem"),
    [
        (lambda o: o.pop("prompt"), "'prompt' must be a non-empty string"),
        (lambda o: o.pop(FRONT), "image 'observation.images.front' is missing"),
        (lambda o: o.__setitem__(FRONT, np.zeros((3, 32, 32), np.uint8)), r"shape \[H, W, 3\]"),
        (lambda o: o.__setitem__(FRONT, np.zeros((32, 32, 3), np.float32)), "must be a uint8 array"),
        (lambda o: o.__setitem__(STATE, np.zeros(3)), "must be 5 numbers"),
        (lambda o: o.__setitem__(STATE, np.full(5, np.nan)), "NaN or inf"),
        (lambda o: o.__setitem__("observation/image", o[FRONT]), "arrives twice"),
        (lambda o: o.__setitem__("seed", -1), "'seed' must be an integer in"),
        (lambda o: o.__setitem__("seed", 1.5), "'seed' must be an integer in"),
        (lambda o: o.__setitem__("seed", np.zeros(2, np.int64)), "'seed' must be an integer in"),
    ],
)
def test_bad_observation_gets_a_named_error_and_the_connection_stays(server, mutate, problem):
    ws, _ = _client(server)
    with ws:
        bad = observation(np.random.default_rng(2))
        mutate(bad)
        ws.send(packb(bad))
        reply = ws.recv(timeout=30)
        assert isinstance(reply, str) and reply.startswith("invalid request")
        assert re.search(problem, reply), reply
        ws.send(packb(observation(np.random.default_rng(3))))
        assert "actions" in unpackb(ws.recv(timeout=30))


def test_policy_exception_is_reported_and_serving_goes_on(caplog):
    class Flaky:
        metadata = {}
        calls = 0

        def infer(self, obs, seed=None):
            Flaky.calls += 1
            if Flaky.calls == 1:
                raise RuntimeError("CUDA out of memory")
            return {"actions": np.zeros((2, 2), np.float32)}

    with PolicyServer(Flaky(), ServerConfig(port=0)).start() as server:
        ws, _ = _client(server)
        with ws, caplog.at_level(logging.ERROR):
            ws.send(packb({"prompt": "x"}))
            reply = ws.recv(timeout=10)
            ws.send(packb({"prompt": "x"}))
            assert unpackb(ws.recv(timeout=10))["actions"].shape == (2, 2)
    assert "internal server error (RuntimeError: CUDA out of memory)" in reply
    assert "inference failed" in caplog.text  # the traceback is logged server-side


def test_message_size_limit_closes_only_that_connection(server):
    ws, _ = _client(server)
    with pytest.raises(ConnectionClosedError) as info:
        ws.send(b"\0" * (2**20 + 1))
        ws.recv(timeout=10)
    assert info.value.rcvd.code == 1009  # "message too big"
    ws, _ = _client(server)
    with ws:
        ws.send(packb(observation(np.random.default_rng(4))))
        assert "actions" in unpackb(ws.recv(timeout=30))


def test_health_check_counts_requests_and_latency(server):
    ws, _ = _client(server)
    with ws:
        ws.send(packb(observation(np.random.default_rng(5))))
        ws.recv(timeout=30)
        ws.send(b"garbage")
        ws.recv(timeout=30)
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10) as response:
        health = json.loads(response.read())
    assert response.status == 200 and health["status"] == "ok"
    assert health["requests"] == 2 and health["errors"] == 1 and health["infer_ms"]["n"] == 1


def test_binds_loopback_by_default(runner):
    assert ServerConfig().host == "127.0.0.1"
    with PolicyServer(runner, ServerConfig(port=0)).start() as server:
        assert server._server.socket.getsockname()[0] == "127.0.0.1"


@pytest.mark.parametrize(
    ("kwargs", "problem"),
    [
        ({"port": 70000}, "not a TCP port"),
        ({"host": ""}, "serve.host is empty"),
        ({"max_message_bytes": 10}, "too small"),
        ({"aliases": {"a": "x", "b": "x"}}, "same observation key"),
    ],
)
def test_config_errors(kwargs, problem):
    with pytest.raises(ValueError, match=problem):
        ServerConfig(**kwargs)


def test_a_policy_with_an_env_state_head_also_returns_its_estimate_unnormalised(server):
    """`env_state` is the policy's reading of observation.environment_state, in the dataset's units."""
    runner = make_runner(conditioning=ConditioningConfig(kind="object_state", env_state_dim=3))
    obs = observation(np.random.default_rng(0))
    reply = runner.infer(obs, seed=3)
    normalised = runner.model.sample_actions(runner._observation(runner._check(obs, 0)), 2, 2)["env_state"][0]
    np.testing.assert_allclose(reply["env_state"], normalised.numpy() * 10.0 + [1.0, 2.0, 3.0], rtol=1e-5)
    assert "env_state" not in server.policy.infer(obs, seed=3)  # no conditioning head, no key
