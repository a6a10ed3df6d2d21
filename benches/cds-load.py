#!/usr/bin/env python3
"""Latency of CDS Hooks calls with a full 24 h prefetch: C connections (threads with keep-alive)
send N patient-view calls, each with its own freshly signed JWT and hookInstance (so that no call
is a replay), and report throughput and latency percentiles. Tokens and bodies are made before
the clock starts. Usage: cds-load.py BASE_URL KEY.pem KID ISS [N] [C]"""

import http.client
import json
import statistics
import subprocess
import sys
import threading
import time
import urllib.parse
import uuid

sys.path.insert(0, __file__.rsplit("/", 2)[0] + "/scripts")
import importlib.util

spec = importlib.util.spec_from_file_location("cdsjwt", __file__.rsplit("/", 2)[0] + "/scripts/cds-jwt.py")
cdsjwt = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cdsjwt)

base, key, kid, iss = sys.argv[1:5]
n = int(sys.argv[5]) if len(sys.argv) > 5 else 2000
c = int(sys.argv[6]) if len(sys.argv) > 6 else 8
path = "/cds-services/icu-insulin-advice"
aud = base + path
alg = {"P-384": "ES384", "P-256": "ES256", "RSA": "RS384"}[cdsjwt.key_kind(key)]
template = cdsjwt.hook_call("examples/window-typical.json", "patient-view")
work = []
for _ in range(n):
    body = dict(template, hookInstance=str(uuid.uuid4()))
    work.append((cdsjwt.token(key, kid, iss, aud, alg, 600), json.dumps(body).encode()))
print(f"{n} tokens and bodies ready ({len(work[0][1])} bytes each)", file=sys.stderr)

u = urllib.parse.urlparse(base)
latencies, statuses, lock = [], {}, threading.Lock()
queue = iter(work)


def worker():
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=30)
    while True:
        with lock:
            item = next(queue, None)
        if item is None:
            break
        token, body = item
        t0 = time.perf_counter()
        conn.request("POST", path, body, {"Authorization": f"Bearer {token}", "Content-Type": "application/json"})
        resp = conn.getresponse()
        resp.read()
        dt = time.perf_counter() - t0
        with lock:
            latencies.append(dt)
            statuses[resp.status] = statuses.get(resp.status, 0) + 1


start = time.perf_counter()
threads = [threading.Thread(target=worker) for _ in range(c)]
for t in threads:
    t.start()
for t in threads:
    t.join()
elapsed = time.perf_counter() - start
latencies.sort()
pct = lambda p: latencies[min(len(latencies) - 1, int(p * len(latencies)))] * 1000
print(f"CDS patient-view calls: {n} over {c} connections in {elapsed:.2f} s: {n / elapsed:.0f} calls/s; "
      f"latency p50 {pct(0.50):.1f} ms, p99 {pct(0.99):.1f} ms, max {latencies[-1] * 1000:.1f} ms; statuses {statuses}")
if set(statuses) != {200}:
    sys.exit(1)
