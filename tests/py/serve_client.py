"""A client of `vla-rl serve` in plain Python (urllib, threads), as OpenVLA's deploy.py clients
send: `POST /act` with json-numpy arrays (`{"__numpy__": base64, "dtype": "|u1", "shape": [...]}`,
the encoding of the json_numpy package, written out here so the standard library suffices).

  serve_client.py check URL   the protocol: sequential vs 16 concurrent requests (same actions,
                              batched), the double-encoded form, bad requests (4xx + reason)
  serve_client.py bench URL --clients N --seconds S
                              requests/s of N clients sending back to back; prints one JSON line
"""
import argparse
import base64
import json
import sys
import threading
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor

import numpy as np


def encode(a):
    a = np.ascontiguousarray(a)
    return {"__numpy__": base64.b64encode(a.tobytes()).decode(), "dtype": a.dtype.str, "shape": list(a.shape)}


def decode(d):
    a = np.frombuffer(base64.b64decode(d["__numpy__"]), dtype=np.dtype(d["dtype"]))
    return a.reshape(d["shape"])


def post(url, body, raw=None):
    data = raw if raw is not None else json.dumps(body).encode()
    rq = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"}, method="POST")
    try:
        with urllib.request.urlopen(rq, timeout=120) as r:
            return r.status, json.loads(r.read()), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read()), dict(e.headers)


def request(i):
    rng = np.random.default_rng(i)
    # Varied sizes: the server resizes each image to the model's input.
    side = [64, 80, 96, 128][i % 4]
    image = rng.integers(0, 256, (side, side, 3), dtype=np.uint8)
    words = ["lift the blue can", "open the top drawer", "put the bowl on the plate", "pick up the red block"]
    return {"image": encode(image), "instruction": words[i % len(words)]}


def act(url, body):
    status, out, headers = post(url, body)
    assert status == 200, (status, out)
    a = decode(out)
    assert a.dtype == np.float64 and a.shape == (7,), (a.dtype, a.shape)
    return a, int(headers.get("X-Batch-Size", "0"))


def check(url, key, n=16):
    bodies = [request(i) for i in range(n)]
    one_by_one = [act(url, b) for b in bodies]
    assert all(bs == 1 for _, bs in one_by_one), [bs for _, bs in one_by_one]
    start = threading.Barrier(n)

    def concurrent(b):
        start.wait()
        return act(url, b)

    with ThreadPoolExecutor(n) as ex:
        together = list(ex.map(concurrent, bodies))
    for i, ((a, _), (b, _)) in enumerate(zip(one_by_one, together)):
        assert np.array_equal(a, b), f"request {i}: alone {a}, batched {b}"
    distinct = {tuple(a) for a, _ in one_by_one}
    assert len(distinct) > 1, "every request got the same action: a mix-up of rows could not show"
    sizes = [bs for _, bs in together]
    assert max(sizes) > 1, f"16 concurrent requests were never batched: {sizes}"

    # deploy.py's double-encoded form: {"encoded": json string}, answered as a json string.
    status, out, _ = post(url, {"encoded": json.dumps(bodies[0])})
    assert status == 200 and isinstance(out, str), (status, out)
    assert np.array_equal(decode(json.loads(out)), one_by_one[0][0])
    # Nested lists instead of json-numpy, and an explicit key.
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    a, _ = act(url, {"image": img.tolist(), "instruction": bodies[0]["instruction"], "unnorm_key": key})
    assert np.array_equal(a, one_by_one[0][0])

    bad = [
        ({"instruction": "x"}, 400, "missing field `image`"),
        ({"image": bodies[0]["image"]}, 400, "missing field `instruction`"),
        ({**bodies[0], "unnorm_key": "nope"}, 400, "unnorm key `nope` is not in the norm_stats"),
        ({"image": encode(np.zeros((8, 8, 3), np.float32)), "instruction": "x"}, 400, "must be uint8"),
        ({"image": encode(np.zeros((8, 8), np.uint8)), "instruction": "x"}, 400, "[height, width, 3]"),
    ]
    for body, code, reason in bad:
        status, out, _ = post(url, body)
        assert status == code and reason in out["error"], (body.keys(), status, out)
    status, out, _ = post(url, None, raw=b"{not json")
    assert status == 400 and "not JSON" in out["error"], (status, out)
    status, out, _ = post(url.replace("/act", "/nowhere"), bodies[0])
    assert status == 404 and "POST /act" in out["error"], (status, out)
    try:
        urllib.request.urlopen(url, timeout=30)
        raise AssertionError("GET /act should fail")
    except urllib.error.HTTPError as e:
        assert e.code == 405, e.code
    print(json.dumps({"ok": True, "distinct_actions": len(distinct), "batch_sizes": sizes}))


def bench(url, clients, seconds):
    bodies = [request(i) for i in range(64)]
    act(url, bodies[0])  # warm-up
    done, sizes, stop = [0] * clients, [], time.perf_counter() + seconds
    lock = threading.Lock()

    def client(c):
        i = c
        while time.perf_counter() < stop:
            _, bs = act(url, bodies[i % len(bodies)])
            done[c] += 1
            with lock:
                sizes.append(bs)
            i += clients

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, args=(c,)) for c in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    n = sum(done)
    print(json.dumps({"clients": clients, "requests": n, "seconds": round(wall, 3),
                      "requests_per_s": round(n / wall, 2), "mean_batch": round(sum(sizes) / max(len(sizes), 1), 2)}))


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=["check", "bench"])
    p.add_argument("url")
    p.add_argument("--clients", type=int, default=1)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--unnorm-key", default="tabletop", help="check: a key the model has")
    a = p.parse_args()
    if a.mode == "check":
        check(a.url, a.unnorm_key)
    else:
        bench(a.url, a.clients, a.seconds)
    sys.exit(0)
