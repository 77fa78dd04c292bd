"""Soak test of ``parrender view`` under load: viewers plus a flood of half-open connections.

Usage::

    nice python scripts/soak_view.py [--duration 600] [--clients 8] [--half-open 2000] [--peers 16]
                                     [--model synth:blob:100k] [--config db-2] [--size 160x120]
                                     [--server-nofile 1024] [--every 10] [--tolerance 0.10]

Starts ``parrender view`` (its file descriptor limit lowered to ``--server-nofile``, the common 1024)
and, for ``--duration`` seconds:

* ``--clients`` viewers over WebSockets, each acknowledging every frame and dragging the camera
  ten times a second (so frames keep coming);
* ``--half-open`` connections that send ``GET /ws HTTP/1.1`` and a ``Host`` line and never finish
  their request, from ``--peers`` loopback addresses (127.0.0.2, 127.0.0.3, ...); each one the server
  closes is opened again after ``--reopen-delay`` seconds, so the flood stays as large as it can;
* every ``--every`` seconds a well-formed request for the page from 127.0.0.1, with a 10 s deadline.

Each probe prints: whether the page came (and how fast), the frames the viewers got since the last
probe, the half-open connections held and reopened, the server's resident memory (the view process
and its workers, ``VmRSS``) and the size of its log (stderr). At the end: probes answered, memory
from the first probe after ``--warmup`` seconds to the last, the log size; exit 1 unless every
probe was answered, every viewer got frames in every interval after the warm-up, the memory grew by at most ``--tolerance`` and the log stayed
under 1 MB. A long-running check, not part of the test suite; it loads the machine (use ``nice``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
LOG_LIMIT_BYTES = 1 << 20
HALF_OPEN_HEAD = b"GET /ws HTTP/1.1\r\nHost: x\r\n"
PROBE_TIMEOUT_S = 10.0


def vm_rss(pid: int) -> int:
    """``VmRSS`` of ``pid`` in bytes (0 when it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (its engine workers)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


class Counters:
    """What the load did since the last probe (and in all)."""

    def __init__(self, clients: int):
        self.frames = [0] * clients
        self.held = 0
        self.reopened = 0
        self.refused = 0


async def viewer(index: int, port: int, counters: Counters, stop: asyncio.Event) -> None:
    """One viewer: acknowledge every frame, drag ten times a second; reconnect if dropped."""
    import aiohttp

    from parrender.view.protocol import unpack_frame

    seq = 0
    while not stop.is_set():
        try:
            async with aiohttp.ClientSession() as http, http.ws_connect(f"ws://127.0.0.1:{port}/ws") as ws:
                await ws.send_str(json.dumps({"type": "pointer", "action": "down", "x": 10, "y": 10,
                                              "buttons": 1, "seq": seq}))  # fmt: skip
                last_drag = 0.0
                while not stop.is_set():
                    try:
                        msg = await asyncio.wait_for(ws.receive(), 1.0)
                    except TimeoutError:
                        msg = None
                    if msg is not None and msg.type == aiohttp.WSMsgType.BINARY:
                        header, _ = unpack_frame(msg.data)
                        counters.frames[index] += 1
                        await ws.send_str(
                            json.dumps({"type": "ack", "frame": header["frame"], "latency_ms": None})
                        )
                    elif msg is not None and msg.type in (aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
                        break
                    now = time.monotonic()
                    if now - last_drag >= 0.1:
                        last_drag, seq = now, seq + 1
                        await ws.send_str(json.dumps({"type": "pointer", "action": "move", "x": 10 + seq % 200,
                                                      "y": 10, "buttons": 1, "seq": seq}))  # fmt: skip
        except (OSError, aiohttp.ClientError, TimeoutError):
            await asyncio.sleep(0.5)


async def half_open(port: int, peer: str, delay: float, counters: Counters, stop: asyncio.Event) -> None:
    """One half-open connection from ``peer``, opened again ``delay`` s after the server closes it."""
    while not stop.is_set():
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", port, local_addr=(peer, 0))
        except OSError:
            counters.refused += 1
            await asyncio.sleep(delay)
            continue
        try:
            writer.write(HALF_OPEN_HEAD)
            counters.held += 1
            waiting = asyncio.ensure_future(reader.read(1))
            stopping = asyncio.ensure_future(stop.wait())
            await asyncio.wait({waiting, stopping}, return_when=asyncio.FIRST_COMPLETED)
            waiting.cancel()
            stopping.cancel()
        except OSError:
            pass
        finally:
            counters.held -= 1
            writer.close()
        if not stop.is_set():
            counters.reopened += 1
            await asyncio.sleep(delay)


async def flood(port: int, count: int, peers: int, delay: float, stats: Path) -> None:
    """``count`` half-open connections from ``peers`` addresses, for ever; ``[held, reopened]`` in
    ``stats`` every second."""
    counters = Counters(0)
    stop = asyncio.Event()
    addresses = [f"127.0.0.{2 + k}" for k in range(peers)]
    tasks = [
        asyncio.ensure_future(half_open(port, addresses[k % peers], delay, counters, stop))
        for k in range(count)
    ]
    while True:
        await asyncio.sleep(1.0)
        stats.write_text(json.dumps([counters.held, counters.reopened]))
        if all(t.done() for t in tasks):
            return


async def probe(port: int) -> float | None:
    """Seconds a well-formed request for the page took to be answered (None: not within the deadline)."""
    t0 = time.perf_counter()
    try:
        reader, writer = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), PROBE_TIMEOUT_S)
        writer.write(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        answer = await asyncio.wait_for(reader.read(64), PROBE_TIMEOUT_S - (time.perf_counter() - t0))
        writer.close()
    except (OSError, TimeoutError):
        return None
    return time.perf_counter() - t0 if answer.startswith(b"HTTP/1.1 200") else None


async def soak(args, port: int, server: subprocess.Popen, log_path: Path) -> bool:
    counters = Counters(args.clients)
    stop = asyncio.Event()
    tasks = [asyncio.ensure_future(viewer(i, port, counters, stop)) for i in range(args.clients)]
    # the flood runs in a process of its own, as an attacker would: its thousands of connections
    # must not slow down the loop that probes and views
    stats_path = Path(tempfile.mkstemp(prefix="soak-view-flood-", suffix=".json")[1])
    flooder = await asyncio.create_subprocess_exec(
        sys.executable, __file__, "--flood", str(port), "--flood-stats", str(stats_path),
        "--half-open", str(args.half_open), "--peers", str(args.peers), "--reopen-delay", str(args.reopen_delay),
    )  # fmt: skip
    rows = []
    t0 = time.monotonic()
    previous_frames = [0] * args.clients
    ok = True
    try:
        while time.monotonic() - t0 < args.duration:
            await asyncio.sleep(args.every)
            answered = await probe(port)
            pids = [server.pid, *descendants(server.pid)]
            rss = sum(vm_rss(p) for p in pids)
            log_size = log_path.stat().st_size
            try:
                counters.held, counters.reopened = json.loads(stats_path.read_text() or "[0, 0]")
            except (OSError, ValueError):
                pass
            frames = [a - b for a, b in zip(counters.frames, previous_frames)]
            previous_frames = list(counters.frames)
            rows.append((answered, rss, log_size, frames, time.monotonic() - t0))
            print(
                f"t={time.monotonic() - t0:6.0f} s  page "
                f"{f'answered in {answered:.3f} s' if answered is not None else 'NOT ANSWERED'}"
                f"  frames {sum(frames):5d} (min per viewer {min(frames)})  half-open held {counters.held:5d}"
                f" reopened {counters.reopened:7d}  RSS {rss / 2**20:7.1f} MB ({len(pids)} processes)"
                f"  log {log_size:8d} B",
                flush=True,
            )
            if server.poll() is not None:
                print(f"the view exited with status {server.returncode}")
                ok = False
                break
    finally:
        stop.set()
        flooder.terminate()
        await flooder.wait()
        stats_path.unlink(missing_ok=True)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    if not rows:
        return False
    probes_ok = sum(r[0] is not None for r in rows)
    settled = [r for r in rows if r[4] >= args.warmup] or rows[-1:]  # engine start-up and first frames
    starved = sum(1 for r in settled if min(r[3]) == 0)
    first, last = settled[0][1], settled[-1][1]
    growth = (last - first) / first if first else 0.0
    log_size = rows[-1][2]
    latencies = sorted(r[0] for r in rows if r[0] is not None)
    print(
        f"summary: page answered in {probes_ok} of {len(rows)} probes"
        + (
            f" (median {latencies[len(latencies) // 2]:.3f} s, max {latencies[-1]:.3f} s)"
            if latencies
            else ""
        )
        + f"; after the {args.warmup:g} s warm-up: intervals where a viewer got no frame: {starved}, "
        f"RSS {first / 2**20:.1f} -> {last / 2**20:.1f} MB"
        f" ({100 * growth:+.1f} %); log {log_size} bytes; half-open reopened {counters.reopened} times"
    )
    return (
        ok
        and probes_ok == len(rows)
        and starved == 0
        and growth <= args.tolerance
        and log_size < LOG_LIMIT_BYTES
    )


def main(argv=None) -> int:
    """CLI entry point; see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of load")
    ap.add_argument("--clients", type=int, default=8, help="WebSocket viewers")
    ap.add_argument("--half-open", type=int, default=2000, help="half-open connections held")
    ap.add_argument("--peers", type=int, default=16, help="loopback addresses the half-open ones come from")
    ap.add_argument("--reopen-delay", type=float, default=0.5, help="seconds before a closed one is reopened")
    ap.add_argument("--model", default="synth:blob:100k")
    ap.add_argument("--config", default="db-2")
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--server-nofile", type=int, default=1024, help="the view's file descriptor limit")
    ap.add_argument("--every", type=float, default=10.0, help="seconds between probes")
    ap.add_argument(
        "--warmup", type=float, default=30.0, help="seconds before the memory baseline and the frame checks"
    )
    ap.add_argument("--tolerance", type=float, default=0.10, help="allowed RSS growth, as a fraction")
    ap.add_argument(
        "--log", type=Path, default=None, help="where the view's stderr goes (default: a temp file)"
    )
    ap.add_argument("--flood", type=int, default=None, help=argparse.SUPPRESS)  # the flood process: its port
    ap.add_argument("--flood-stats", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.flood is not None:
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, args.half_open + 256), hard))
        asyncio.run(flood(args.flood, args.half_open, args.peers, args.reopen_delay, args.flood_stats))
        return 0
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    need = args.half_open + 256  # the flood process's
    if hard != resource.RLIM_INFINITY and hard < need:
        ap.error(f"--half-open {args.half_open} needs {need} file descriptors; the hard limit is {hard}")
    log_path = args.log or Path(tempfile.mkstemp(prefix="soak-view-", suffix=".log")[1])
    command = [sys.executable, "-m", "parrender.cli", "view", args.model, "-c", args.config,
               "--size", args.size, "--port", "0"]  # fmt: skip
    print(f"== {' '.join(command[1:])}; {args.clients} viewers, {args.half_open} half-open connections from "
          f"{args.peers} addresses, {args.duration:g} s; view's fd limit {args.server_nofile}; log {log_path}", flush=True)  # fmt: skip
    # the view starts with the common limit (it inherits this process's); then this one raises its own
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(args.server_nofile, hard), hard))
    with open(log_path, "w") as err:
        server = subprocess.Popen(
            command, cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True, start_new_session=True
        )
    resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))  # the flood process raises its own
    try:
        line = server.stdout.readline()
        match = re.search(r"serving http://127\.0\.0\.1:(\d+)/", line)
        if not match:
            print(f"the view did not start: {line}{log_path.read_text()[-2000:]}")
            return 1
        ok = asyncio.run(soak(args, int(match.group(1)), server, log_path))
    finally:
        if server.poll() is None:
            os.killpg(server.pid, signal.SIGTERM)
            try:
                server.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(server.pid, signal.SIGKILL)
                server.wait()
    lines = log_path.read_text(errors="replace").splitlines()
    print(f"log: {len(lines)} lines; the last ones:")
    for line in lines[-5:]:
        print(f"  {line[:200]}")
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
