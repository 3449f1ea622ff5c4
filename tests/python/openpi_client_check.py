"""Drive `oflow serve` with the real openpi-client from PyPI.

Usage: python openpi_client_check.py PORT API_KEY MAX_MESSAGE_MIB

`cargo xtask test` starts the server on the policy the smoke pipeline just trained, with
`--api-key API_KEY --max-batch 4 --max-message-mib MAX_MESSAGE_MIB`, and runs this script in a
venv that has only `tests/python/requirements-openpi.txt` installed. Checks: metadata, a round
trip, every error path (each answered by a text frame, after which the same connection still
serves), the API key, the message-size bound, /healthz, and four concurrent clients.
"""

import concurrent.futures
import sys
import urllib.request

import numpy as np
import websockets.exceptions
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy

PORT = int(sys.argv[1])
API_KEY = sys.argv[2]
MAX_MIB = int(sys.argv[3])


def check(cond, what):
    if not cond:
        raise AssertionError(what)
    print(f"ok: {what}")


def request(md, rng, prompt="reach the goal"):
    obs = md["observation"]
    h, w, _ = obs["observation/image"]["shape"]
    (state_dim,) = obs["observation/state"]["shape"]
    return {
        "observation/image": rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8),
        # float64 on purpose: benchmark clients send np.concatenate(...) of float64 poses.
        "observation/state": rng.normal(size=state_dim),
        "prompt": prompt,
        # An extra key a client may send (a wrist camera): ignored by the server.
        "observation/wrist_image": np.zeros((8, 8, 3), np.uint8),
    }


def expect_error(client, obs, *needles):
    try:
        client.infer(obs)
    except RuntimeError as e:
        text = str(e)
        for n in needles:
            check(n in text, f"error names {n!r}: {text.splitlines()[-1]}")
        return
    raise AssertionError(f"expected an error for {sorted(obs)}")


def main():
    base = f"http://127.0.0.1:{PORT}"
    with urllib.request.urlopen(f"{base}/healthz", timeout=5) as r:
        check(r.status == 200 and r.read().strip() == b"OK", "GET /healthz answers 200 OK")

    # The API key: refused without it and with a wrong one.
    for key in (None, "wrong-key"):
        try:
            WebsocketClientPolicy("127.0.0.1", PORT, api_key=key)
        except websockets.exceptions.InvalidStatus as e:
            check(e.response.status_code == 401, f"api key {key!r} refused with 401")
        else:
            raise AssertionError(f"connected with api key {key!r}")

    client = WebsocketClientPolicy("127.0.0.1", PORT, api_key=API_KEY)
    md = client.get_server_metadata()
    for k in ("action_horizon", "action_dim", "observation"):
        check(k in md, f"metadata has {k}")
    h, d = md["action_horizon"], md["action_dim"]
    check(md["observation"]["prompt"]["dtype"] == "str", "metadata: prompt dtype is str")
    check(
        md["observation"]["observation/image"]["dtype"] == "uint8",
        "metadata: image dtype is uint8",
    )

    rng = np.random.default_rng(0)
    obs = request(md, rng)
    out = client.infer(obs)
    actions = out["actions"]
    check(isinstance(actions, np.ndarray), "actions decode to a numpy array (bin marker keys)")
    check(actions.dtype == np.float32 and actions.shape == (h, d), f"actions are float32 {actions.shape}")
    check(np.isfinite(actions).all(), "actions are finite")
    check(out["server_timing"]["infer_ms"] > 0, "server_timing.infer_ms is reported")

    # Error paths: each answered by a text frame; the connection keeps serving.
    expect_error(client, {k: v for k, v in obs.items() if k != "prompt"}, "'prompt'", "missing")
    bad = dict(obs, **{"observation/image": obs["observation/image"].astype(np.float32)})
    expect_error(client, bad, "observation/image", "uint8", "float32")
    bad = dict(obs, **{"observation/image": obs["observation/image"][:-1]})
    expect_error(client, bad, "observation/image", "shape")
    bad = dict(obs, **{"observation/state": np.zeros(obs["observation/state"].size + 1)})
    expect_error(client, bad, "observation/state", f"[{obs['observation/state'].size}]")
    bad = dict(obs, **{"observation/state": np.full(obs["observation/state"].size, np.nan)})
    expect_error(client, bad, "observation/state", "finite")
    bad = dict(obs, prompt=3)
    expect_error(client, bad, "'prompt'", "string")
    ws = client._ws  # the raw connection, for what the client library would never send
    ws.send(b"\xc1\x00garbage")
    reply = ws.recv()
    check(isinstance(reply, str) and "malformed request" in reply, f"garbage bytes: {reply}")
    ws.send("a text frame")
    reply = ws.recv()
    check(isinstance(reply, str) and "binary" in reply, f"text frame: {reply}")
    again = client.infer(obs)["actions"]
    check(again.shape == (h, d), "the connection still serves after eight errors")

    # Bounded message size: a message 8 times the limit closes that connection with 1009 (only
    # it). The client is still sending when the server refuses; the server reads on until the
    # client's close frame, so the client reads 1009 rather than a reset.
    big = WebsocketClientPolicy("127.0.0.1", PORT, api_key=API_KEY)
    try:
        big.infer(dict(obs, padding=np.zeros((8 * MAX_MIB) << 20, np.uint8)))
    except websockets.exceptions.ConnectionClosed as e:
        check(e.rcvd is not None and e.rcvd.code == 1009, f"oversized message: close {e.rcvd}")
    else:
        raise AssertionError("an oversized message was accepted")
    check(client.infer(obs)["actions"].shape == (h, d), "other connections are unaffected")

    # Four concurrent clients, each with its own connection.
    def worker(i):
        c = WebsocketClientPolicy("127.0.0.1", PORT, api_key=API_KEY)
        r = np.random.default_rng(100 + i)
        shapes = []
        for _ in range(5):
            a = c.infer(request(md, r, prompt=f"client {i}"))["actions"]
            shapes.append((a.shape, bool(np.isfinite(a).all())))
        return shapes

    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        results = list(pool.map(worker, range(4)))
    check(
        all(s == ((h, d), True) for r in results for s in r),
        "four concurrent clients, 5 requests each, all answered",
    )
    print("openpi-client check passed")


if __name__ == "__main__":
    main()
