"""Every listening socket of a Ray head started as docs/how-to/sweeps.md's recipe says, of
its workers, and of a sweep's driver joined to it, sampled while the sweep runs.

The recipe is read from the page (the ```bash block after ``<!-- local-head -->``) and run
line by line, as written but for four things: its port (6379) is a free one, ``ray start``
gets ``--temp-dir`` (a fresh folder: this head's files, and its processes found by it),
``HOME`` is a fresh folder (Ray's ``~/.ray/auth_token`` is made there, not in yours), and
``ray stop`` is not run (it ends every Ray process of the machine that it may signal, by
name): the head's own processes are ended instead, by PID, even when a step fails. The
sweep's line gets a tiny grid (``--sweep-args``). Every ``--interval`` seconds while the
sweep runs, every TCP socket in LISTEN and every bound UDP socket (IPv4 and IPv6) of the
head's processes, their descendants (Ray's workers) and the driver is recorded
(psutil.net_connections, else /proc/net/{tcp,tcp6,udp,udp6} with each socket's inode found
in /proc/<pid>/fd). Prints a markdown table and writes it with the rows as JSON to
``--out`` (docs/reliability.md shows a run of it); exits 1 if a socket was off loopback.

    python benchmarks/studies/sweep_listeners.py [--interval 0.5] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import ipaddress
import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the repository
PAGE = ROOT / "docs" / "how-to" / "sweeps.md"
MARKER = "<!-- local-head -->"
TINY = (
    "--quick --no-progress --tasks point_mass --variants none --learners bc --seeds 0 "
    "--train.steps 200 --reps 50"
)


def recipe(page: Path = PAGE) -> list[str]:
    """The lines of the ```bash block that follows ``MARKER`` in ``page``."""
    text = page.read_text()
    if MARKER not in text:
        raise ValueError(f"{page} has no {MARKER} before its local head recipe")
    block = re.search(r"```bash\n(.*?)```", text.split(MARKER, 1)[1], re.DOTALL)
    if block is None:
        raise ValueError(f"{page} has no ```bash block after {MARKER}")
    return [line for line in block.group(1).splitlines() if line.split("#", 1)[0].strip()]


# --- sockets --------------------------------------------------------------------------------


def descendants(roots: set[int]) -> set[int]:
    """``roots`` and every process below them."""
    parent = {}
    for stat in glob.glob("/proc/[0-9]*/stat"):
        try:
            fields = Path(stat).read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parent[int(stat.split("/")[2])] = int(fields[1])
    found, grew = set(roots), True
    while grew:
        more = {pid for pid, pp in parent.items() if pp in found} - found
        found |= more
        grew = bool(more)
    return found


def _ancestors(pid: int) -> set[int]:
    found = set()
    while pid > 1 and pid not in found:
        found.add(pid)
        try:
            pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except OSError:
            break
    return found


def head_pids(temp_dir: str) -> set[int]:
    """The processes whose command line names ``temp_dir`` (the head's), and theirs; never
    this process or those above it (whose command line may name ``temp_dir`` too)."""
    mine, roots = _ancestors(os.getpid()), set()
    for cmdline in glob.glob("/proc/[0-9]*/cmdline"):
        with contextlib.suppress(OSError, ValueError):
            pid = int(cmdline.split("/")[2])
            if pid not in mine and temp_dir in Path(cmdline).read_bytes().decode(errors="ignore"):
                roots.add(pid)
    return descendants(roots) - mine


def listeners(pids: set[int]) -> list[tuple[str, str, int, int]]:
    """``(protocol, address, port, pid)`` of every TCP socket in LISTEN and every bound UDP
    socket of ``pids``, IPv4 and IPv6."""
    try:
        import psutil
    except ImportError:
        return _proc_listeners(pids)
    out = []
    for conn in psutil.net_connections(kind="inet"):
        if conn.pid not in pids or not conn.laddr:
            continue
        udp = conn.type == socket.SOCK_DGRAM
        if udp or conn.status == psutil.CONN_LISTEN:
            v6 = conn.family == socket.AF_INET6
            out.append((("udp" if udp else "tcp") + ("6" if v6 else ""), *conn.laddr, conn.pid))
    return out


def _proc_listeners(pids: set[int]) -> list[tuple[str, str, int, int]]:
    owner = {}
    for pid in pids:
        for fd in glob.glob(f"/proc/{pid}/fd/*"):
            with contextlib.suppress(OSError):
                link = os.readlink(fd)
                if link.startswith("socket:["):
                    owner[link[8:-1]] = pid
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        family = socket.AF_INET6 if proto.endswith("6") else socket.AF_INET
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/net/{proto}").read_text().splitlines()[1:]:
                fields = line.split()
                if fields[9] not in owner or (proto.startswith("tcp") and fields[3] != "0A"):
                    continue  # 0A: LISTEN; a UDP socket receives in any state
                hex_ip, hex_port = fields[1].split(":")
                raw = bytes.fromhex(hex_ip)
                # the kernel prints each 32-bit word in host (little-endian) order
                raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
                out.append(
                    (proto, socket.inet_ntop(family, raw), int(hex_port, 16), owner[fields[9]])
                )
    return out


def loopback(address: str) -> bool:
    ip = ipaddress.ip_address(address.split("%")[0])
    mapped = getattr(ip, "ipv4_mapped", None)
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


def process_name(pid: int) -> str:
    """A Ray worker's title (``ray::IDLE``), a binary's name (``gcs_server``), or a Python
    process's script (``agent.py``)."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="ignore").split("\0")
        if not argv[0]:  # a process on its way out has no command line left: its name
            return Path(f"/proc/{pid}/comm").read_text().strip() or "?"
    except OSError:
        return "?"
    if argv[0].startswith("ray::"):
        return argv[0].split()[0]
    name = Path(argv[0]).name
    if name.startswith("python"):
        script = next((a for a in argv[1:] if a.endswith(".py")), None)
        if script is not None:
            return Path(script).name
        if "-m" in argv:
            return argv[argv.index("-m") + 1]
    return name


class Sampler(threading.Thread):
    """Samples :func:`listeners` of the head (``temp_dir``) and ``driver`` every ``interval``
    seconds until :meth:`stop`: ``rows[(proto, address, port, process, role)]`` counts the
    samples that saw each."""

    def __init__(self, temp_dir: str, driver: int, interval: float):
        super().__init__(daemon=True)
        self.temp_dir, self.driver, self.interval = temp_dir, driver, interval
        self.rows: dict[tuple, int] = {}
        self.samples, self.processes = 0, set()
        self._done = threading.Event()

    def run(self) -> None:
        while not self._done.is_set():
            self.sample()
            self._done.wait(self.interval)

    def sample(self) -> None:
        head = head_pids(self.temp_dir)
        driver = descendants({self.driver})
        seen = set()
        for proto, address, port, pid in listeners(head | driver):
            name = process_name(pid)
            role = "driver" if pid in driver else "worker" if name.startswith("ray::") else "head"
            seen.add((proto, address, port, name, role))
        for key in seen:
            self.rows[key] = self.rows.get(key, 0) + 1
        self.processes |= {(process_name(p), p) for p in head | driver}
        self.samples += 1

    def stop(self) -> None:
        self._done.set()
        self.join()


# --- the recipe -----------------------------------------------------------------------------


def stop_head(temp_dir: str) -> None:
    """Ends the head's processes by PID: SIGTERM, then SIGKILL for any left after 10 s."""
    for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 0.0)):
        pids = head_pids(temp_dir)
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        deadline = time.monotonic() + wait
        while head_pids(temp_dir) and time.monotonic() < deadline:
            time.sleep(0.2)


def run(args: argparse.Namespace) -> dict:
    lines = recipe()
    temp_dir = args.temp_dir or tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: sockets
    home = tempfile.mkdtemp(prefix="home")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = str(s.getsockname()[1])
    env = {**os.environ, "HOME": home, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    env["MPLBACKEND"] = "Agg"
    ray = str(Path(sys.executable).with_name("ray"))
    ran, sampler, driver, out = [], None, None, ""
    try:
        for line in lines:
            argv = [a.replace("6379", port) for a in shlex.split(line, comments=True)]
            quiet = argv[-2:] == [">", "/dev/null"]
            argv = argv[:-2] if quiet else argv
            if argv[0] == "export":
                env.update(a.split("=", 1) for a in argv[1:])
            elif argv[:2] == ["ray", "stop"]:
                ran.append(f"(not run: {line.strip()}; the head's processes ended by PID)")
                continue
            elif argv[0] == "ray":
                argv[0] = ray
                if argv[1] == "start":
                    argv.append(f"--temp-dir={temp_dir}")
                done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
                if done.returncode != 0:
                    raise RuntimeError(f"{shlex.join(argv)} failed:\n{done.stderr[-3000:]}")
            elif argv[0] == "python":
                out_dir = args.sweep_out or tempfile.mkdtemp(prefix="sweep")
                argv = [sys.executable, *argv[1:], *shlex.split(args.sweep_args)]
                argv += ["--output-dir", out_dir]
                driver = subprocess.Popen(
                    argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                    text=True, start_new_session=True,
                )  # fmt: skip
                sampler = Sampler(temp_dir, driver.pid, args.interval)
                start = time.monotonic()
                sampler.start()
                out, _ = driver.communicate(timeout=args.timeout)
                sampler.stop()
                seconds = time.monotonic() - start
            else:
                raise ValueError(f"the recipe's line {line!r} is not export, ray or python")
            ran.append(shlex.join(argv))
    finally:
        if sampler is not None and sampler.is_alive():
            sampler.stop()
        if driver is not None and driver.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(driver.pid, signal.SIGKILL)
        stop_head(temp_dir)
    if sampler is None:
        raise RuntimeError(f"the recipe in {PAGE} runs no sweep (no python line)")
    rows = [
        {"proto": p, "address": a, "port": n, "process": name, "role": role, "samples": k}
        for (p, a, n, name, role), k in sorted(sampler.rows.items())
    ]
    return {
        "command": "python benchmarks/studies/sweep_listeners.py " + shlex.join(sys.argv[1:]),
        "recipe": lines,
        "ran": ran,
        "returncode": driver.returncode,
        "driver_tail": out[-2000:],
        "samples": sampler.samples,
        "interval": args.interval,
        "seconds": seconds,
        "processes": sorted({name for name, _ in sampler.processes}),
        "rows": rows,
        "off_loopback": [r for r in rows if not loopback(r["address"])],
        "auth_token": _token(Path(home) / ".ray" / "auth_token"),
    }


def _token(path: Path) -> dict:
    """Whether Ray wrote its token at ``path``, its length and mode (never the token)."""
    if not path.is_file():
        return {"written": False}
    return {
        "written": True,
        "chars": len(path.read_text()),
        "mode": oct(path.stat().st_mode & 0o777),
    }


def table(result: dict) -> str:
    """The rows, one per protocol, address, process and role, with their ports."""
    groups: dict[tuple, list] = {}
    for r in result["rows"]:
        groups.setdefault((r["proto"], r["address"], r["process"], r["role"]), []).append(r)
    lines = [
        f"{result['samples']} samples, every {result['interval']} s over {result['seconds']:.0f} s "
        f"of the sweep; sweep exit status {result['returncode']}; "
        f"{sum(r['proto'].startswith('tcp') for r in result['rows'])} TCP listeners and "
        f"{sum(r['proto'].startswith('udp') for r in result['rows'])} UDP sockets seen, "
        f"{len(result['off_loopback'])} off loopback.",
        "",
        "| protocol | address | process | role | ports | seen in samples |",
        "|---|---|---|---|---|---|",
    ]
    for (proto, address, process, role), rs in sorted(groups.items()):
        ports = sorted({r["port"] for r in rs})
        shown = ", ".join(map(str, ports[:4])) + (f", ... ({len(ports)})" if len(ports) > 4 else "")
        seen = max(r["samples"] for r in rs)
        lines.append(f"| {proto} | {address} | {process} | {role} | {shown} | {seen} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--interval", type=float, default=0.5, help="seconds between samples")
    parser.add_argument("--sweep-args", default=TINY, help="added to the recipe's sweep line")
    parser.add_argument("--temp-dir", default=None, help="the head's --temp-dir (default: new)")
    parser.add_argument("--sweep-out", default=None, help="the sweep's --output-dir (default: new)")
    parser.add_argument("--timeout", type=float, default=900, help="seconds the sweep may take")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = parser.parse_args()
    result = run(args)
    text = table(result)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep_listeners.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "sweep_listeners.md").write_text(f"`{result['command'].strip()}`\n\n{text}\n")
    return 1 if result["off_loopback"] or result["returncode"] != 0 else 0


if __name__ == "__main__":
    sys.exit(main())
