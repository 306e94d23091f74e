"""edge-ground under connection exhaustion: what a slowloris costs it, and a drone's POST meanwhile.

    python bench/receiver.py [--clients 150] [--byte-every 25] [--deadline 30]

The attack of issue 19: ``--clients`` connections, each from its own loopback address, each
sending one byte of a never-ending request every ``--byte-every`` seconds (inside the 30 s
per-read socket timeout, so that alone never ends them). edge-ground runs as a subprocess with
its defaults (--max-connections 64, --max-per-ip 8) and ``--request-deadline``. Printed: the
receiver's peak thread count, how many connections were refused (503) at once, when the last
slow connection was cut, and what a drone's POSTs (curl from another address) get before, during
and after the attack, in one run. Also the unit's `systemd-analyze security` exposure.
"""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from edge.host_cpu import host_line  # noqa: E402
from edge.outbox import envelope as env_mod  # noqa: E402
from edge.outbox.transports.http import CONTENT_TYPE  # noqa: E402
from helpers import Ground, free_port  # noqa: E402


def threads(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("Threads:"))


def slow_client(ip: str, port: int, every: float, stop: threading.Event, out: dict) -> None:
    s = socket.socket()
    s.bind((ip, 0))
    s.settimeout(10)
    t0 = time.monotonic()
    try:
        s.connect(("127.0.0.1", port))
        s.sendall(b"POST /v1/keyframes HTTP/1.1\r\nHost: x\r\n")
        s.settimeout(every)
        while not stop.is_set():
            try:
                got = s.recv(4096)
                out[ip] = ("503" if got.startswith(b"HTTP/1.1 503") else "cut", time.monotonic() - t0)
                return
            except socket.timeout:
                s.send(b"X")  # one more byte of a header line that never ends
        out[ip] = ("open", time.monotonic() - t0)
    except OSError as e:
        out[ip] = (f"error {e.errno}", time.monotonic() - t0)
    finally:
        s.close()


def post(url: str, body: Path, n: int) -> tuple[float, dict[str, int]]:
    """n POSTs of one envelope (acked as a duplicate after the first) by curl from 127.0.0.250,
    another address than the attackers' -> (median ms of the 200s, count per HTTP status)."""
    times, codes = [], {}
    for _ in range(n):
        t = time.perf_counter()
        r = subprocess.run(["curl", "-sS", "--max-time", "30", "--interface", "127.0.0.250", "-o", "/dev/null",
                            "-w", "%{http_code}", "-H", f"Content-Type: {CONTENT_TYPE}", "-H", "X-Item-Id: b0",
                            "--data-binary", f"@{body}", url], capture_output=True, text=True)
        codes[r.stdout] = codes.get(r.stdout, 0) + 1
        if r.stdout == "200":
            times.append((time.perf_counter() - t) * 1000)
    return (statistics.median(times) if times else float("nan")), codes


def exposure() -> str:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        return "systemd-analyze not installed"
    with tempfile.TemporaryDirectory() as d:
        unit = Path(d) / "edge-daemon.service"
        unit.write_text((REPO / "systemd" / "edge-daemon.service").read_text()
                        .replace("/opt/mininet-edge/venv/bin/edge-daemon", sys.executable))
        r = subprocess.run([exe, "security", "--offline=yes", str(unit)], capture_output=True, text=True)
    line = [x for x in r.stdout.splitlines() if "Overall exposure" in x]
    return line[0].split(":", 1)[1].strip() if line else (r.stderr.strip()[:100] or "no score")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=150)
    ap.add_argument("--byte-every", type=float, default=25.0)
    ap.add_argument("--deadline", type=float, default=30.0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    print(f"edge-ground receiver benchmark; {host_line()}")
    with tempfile.TemporaryDirectory() as d:
        port = free_port()
        ground = Ground(Path(d) / "g", http_port=port, extra_args=("--request-deadline", str(a.deadline))).start()
        body = Path(d) / "body"
        body.write_bytes(env_mod.encode(env_mod.Envelope("b0", "uav1", time.time(), 1.0, b"\xff\xd8" + bytes(20_000))))
        try:
            idle_threads = threads(ground.proc.pid)
            quiet, quiet_codes = post(ground.url, body, 10)
            stop, out = threading.Event(), {}
            clients = [threading.Thread(target=slow_client, args=(f"127.0.{1 + i // 200}.{1 + i % 200}", port,
                                                                  a.byte_every, stop, out), daemon=True)
                       for i in range(a.clients)]
            t0 = time.monotonic()
            for c in clients:
                c.start()
            time.sleep(2.0)
            peak = threads(ground.proc.pid)
            attacked, attacked_codes = post(ground.url, body, 10)
            end = t0 + a.deadline + a.byte_every + 10
            while time.monotonic() < end and len(out) < a.clients:
                peak = max(peak, threads(ground.proc.pid))
                time.sleep(0.5)
            stop.set()
            for c in clients:
                c.join(a.byte_every + 1)
            after, after_codes = post(ground.url, body, 10)
        finally:
            ground.stop()
    kinds = [k for k, _ in out.values()]
    cut = [t for k, t in out.values() if k == "cut"]
    res = {"clients": a.clients, "byte_every_s": a.byte_every, "deadline_s": a.deadline,
           "threads_idle": idle_threads, "threads_peak": peak, "refused_503": kinds.count("503"),
           "cut_at_deadline": len(cut), "still_open": kinds.count("open"),
           "last_cut_s": round(max(cut), 1) if cut else None, "post_ms_quiet": round(quiet, 1),
           "post_ms_attacked": round(attacked, 1), "post_ms_after": round(after, 1),
           "post_codes_quiet": quiet_codes, "post_codes_attacked": attacked_codes, "post_codes_after": after_codes,
           "exposure": exposure()}
    print(f"{a.clients} slow clients, one byte every {a.byte_every:g} s, --request-deadline {a.deadline:g} s:")
    print(f"  receiver threads      {idle_threads} idle -> {peak} peak (cap 64 connections)")
    print(f"  refused at once (503) {res['refused_503']}")
    print(f"  cut at the deadline   {len(cut)} (last after {res['last_cut_s']} s); still open at the end: "
          f"{res['still_open']}")
    print(f"  a drone's 10 POSTs (20 kB) from another address: quiet {quiet_codes}, {quiet:.1f} ms median;"
          f" under attack {attacked_codes}; after the deadline {after_codes}, {after:.1f} ms"
          f" ({after / quiet:.2f}x quiet)")
    print("  (150 addresses fill the global cap: the drone is refused, not hung, and retries; the caps bound the"
          " cost of a flood, not its reach)")
    print(f"systemd-analyze security (systemd/edge-daemon.service): {res['exposure']}")
    if a.json:
        print(json.dumps(res))


if __name__ == "__main__":
    main()
