"""A sweep's Ray stays on this machine unless told otherwise: an address off it is refused
(``ray.init`` replaced by a stub that fails the test if reached: no test dials off this
machine), ``--allow-remote`` warns, and (slow) a head started as docs/how-to/sweeps.md says,
with a sweep on it, listens on loopback only, every socket sampled during the run."""

from __future__ import annotations

import contextlib
import importlib.util
import ipaddress
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_edas.experiments.config import parse_config
from torchrl_edas.experiments.sweep import SweepConfig, cluster, ray_init, run_sweep

ray = pytest.importorskip("ray")
from ray._private import ray_constants  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
STUDY = "benchmarks/studies/sweep_listeners.py"


def _load(path: str, name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # a dataclass looks its module up there
    spec.loader.exec_module(module)
    return module


class _Calls(list):
    allow = None


@pytest.fixture
def no_dial(monkeypatch, tmp_path):
    """``ray.init`` fails the test if reached; a clean Ray environment (no RAY_ADDRESS, no
    recorded cluster: Ray's temp dir is ``tmp_path``); the calls that are let through (a
    stub that records them) are in the returned list."""
    calls = _Calls()

    def never(*args, **kwargs):
        pytest.fail(f"ray.init was asked to dial: {args} {kwargs}")

    monkeypatch.setattr(ray, "init", never)
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    # ray_init sets Ray's reading of the variable; put back what it was after the test.
    monkeypatch.setattr(ray_constants, "ENABLE_RAY_CLUSTER", ray_constants.ENABLE_RAY_CLUSTER)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("RAY_TMPDIR", str(tmp_path))
    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")

    def allow():
        monkeypatch.setattr(ray, "init", lambda *a, **kw: calls.append(kw))

    calls.allow = allow
    return calls


def _resolves(monkeypatch, names: dict[str, list[str]]) -> None:
    """``socket.getaddrinfo`` answers ``names`` (no DNS query); any other name fails."""

    def getaddrinfo(host, *args, **kwargs):
        if host not in names:
            raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
        return [(socket.AF_INET, socket.SOCK_STREAM, 6, "", (a, 0)) for a in names[host]]

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)


def _record(tmp_path: Path, address: str) -> None:
    """What ``ray start`` writes for ``address="auto"`` to find (in Ray's temp dir)."""
    (tmp_path / "ray").mkdir(exist_ok=True)
    (tmp_path / "ray" / "ray_current_cluster").write_text(address)


OFF = [
    ("10.0.0.5:6379", "10.0.0.5 is not loopback"),
    ("ray://10.1.2.3:10001", "10.1.2.3 is not loopback"),
    ("192.168.1.20:6379", "192.168.1.20 is not loopback"),
    ("0.0.0.0:6379", "0.0.0.0 is not loopback"),
    ("[2001:db8::1]:6379", "2001:db8::1 is not loopback"),
    ("gpu-box:6379", "host 'gpu-box' resolves to 10.2.3.4, not loopback"),
    ("nowhere.invalid:6379", "host 'nowhere.invalid' does not resolve"),
    ("auto", "'auto' names no address to check: RAY_ADDRESS is unset"),
]


@pytest.mark.parametrize(("address", "why"), OFF)
def test_an_address_off_this_machine_is_refused_before_ray_dials_it(
    no_dial, monkeypatch, tmp_path, address, why
):
    _resolves(monkeypatch, {"gpu-box": ["10.2.3.4"]})
    message = f"address={address!r} is off this machine ({why}"
    with pytest.raises(ValueError, match=r"pass --allow-remote \(allow_remote=True\)") as err:
        ray_init(address)
    assert str(err.value).startswith(message) and "\n" not in str(err.value)
    # and by the config's check, before any work: no output folder made
    cfg = SweepConfig(address=address, output_dir=str(tmp_path / "sweep"), progress=False)
    with pytest.raises(ValueError, match="--allow-remote"):
        cfg.check()
    with pytest.raises(ValueError, match="--allow-remote"):
        run_sweep(cfg)
    assert not (tmp_path / "sweep").exists()


def test_auto_is_what_ray_would_read_for_it(no_dial, monkeypatch, tmp_path):
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.7:6379")
    with pytest.raises(ValueError, match=r"\('auto' is RAY_ADDRESS='10.0.0.7:6379': 10.0.0.7 is"):
        ray_init("auto")
    monkeypatch.delenv("RAY_ADDRESS")
    _record(tmp_path, "192.168.5.5:6379")
    with pytest.raises(ValueError, match=r"'auto' is '192.168.5.5:6379', from .*ray_current"):
        ray_init("auto")
    _record(tmp_path, "127.0.0.1:6379")  # a head started as the docs say
    no_dial.allow()
    ray_init("auto")
    monkeypatch.setenv("RAY_ADDRESS", "localhost:6379")
    ray_init("auto")
    assert [c["address"] for c in no_dial] == ["auto", "auto"]


@pytest.mark.parametrize(
    "address",
    ["127.0.0.1:6379", "127.0.0.2:6379", "localhost:6379", "LOCALHOST:1", "[::1]:6379",
     "ray://127.0.0.1:10001", "ray://localhost:10001", "this-box:6379", "local"],
)  # fmt: skip
def test_a_loopback_address_is_joined_without_a_warning(no_dial, monkeypatch, address, recwarn):
    _resolves(monkeypatch, {"this-box": ["127.0.1.1"]})  # Debian's name of the machine
    no_dial.allow()
    ray_init(address)
    assert no_dial == [{"address": address, "log_to_driver": False}]
    assert not [w for w in recwarn if "allow_remote" in str(w.message)]


@settings(max_examples=60, deadline=None)
@given(ip=st.ip_addresses(), port=st.integers(1, 65535))
def test_exactly_the_loopback_ips_are_joined_without_allow_remote(ip, port):
    address = f"[{ip}]:{port}" if ip.version == 6 else f"{ip}:{port}"
    mapped = getattr(ip, "ipv4_mapped", None)
    local = ip.is_loopback or (mapped is not None and mapped.is_loopback)
    if local:
        cluster.check_address(address)
        cluster.check_address(f"ray://{address}")
    else:
        with pytest.raises(ValueError, match=f"is off this machine \\({ip} is not loopback"):
            cluster.check_address(address)


def test_allow_remote_joins_and_warns_what_it_exposes(no_dial):
    no_dial.allow()
    with pytest.warns(UserWarning, match=r"allow_remote: joining the Ray at '10.0.0.5:6379'"):
        ray_init("10.0.0.5:6379", allow_remote=True)
    assert no_dial == [{"address": "10.0.0.5:6379", "log_to_driver": False}]
    with pytest.warns(UserWarning, match="whoever can reach its ports can run code"):
        SweepConfig(address="ray://10.1.2.3:10001", allow_remote=True).check()


def test_the_cluster_variable_set_to_1_is_refused_unless_allow_remote(no_dial, monkeypatch):
    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "1")
    with pytest.raises(ValueError, match="RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER='1' binds Ray's"):
        ray_init(None, num_cpus=1)
    with pytest.raises(ValueError, match="RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER='1'"):
        SweepConfig().check()
    no_dial.allow()
    with pytest.warns(UserWarning, match="listen where other machines can reach them"):
        ray_init(None, num_cpus=1, allow_remote=True)
    assert no_dial[0]["address"] == "local"


def test_no_address_starts_a_local_instance_whatever_ray_address_says(no_dial, monkeypatch):
    """ray.init() with no address joins RAY_ADDRESS, or the last `ray start`: the sweep's
    local default asks for a new local instance instead."""
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.9:6379")
    no_dial.allow()
    ray_init(None, num_cpus=2)
    assert no_dial == [
        {"address": "local", "num_cpus": 2, "include_dashboard": False, "log_to_driver": False}
    ]


def test_the_example_refuses_a_remote_address_and_takes_allow_remote(
    no_dial, monkeypatch, tmp_path
):
    example = _load("examples/sweep.py", "sweep_example")
    argv = ["--address", "10.0.0.5:6379", "--output-dir", str(tmp_path / "sweep")]
    cfg = parse_config(example.Config, argv)
    assert cfg.allow_remote is False
    with pytest.raises(ValueError, match=re.escape("address='10.0.0.5:6379' is off this machine")):
        example.main(cfg)
    cfg = parse_config(example.Config, [*argv, "--allow-remote"])
    assert cfg.allow_remote is True

    class Joined(Exception):
        pass

    def joined(**kwargs):
        no_dial.append(kwargs)
        raise Joined  # the stub stands for the cluster: the test stops here

    monkeypatch.setattr(ray, "init", joined)
    with pytest.warns(UserWarning, match="allow_remote: joining"), pytest.raises(Joined):
        example.main(cfg)
    assert no_dial == [{"address": "10.0.0.5:6379", "log_to_driver": False}]
    # run_sweep joined (its ray_init was told allow_remote): its run record says why it stopped
    (record,) = (tmp_path / "sweep" / "runs").glob("*.json")
    assert json.loads(record.read_text())["status"].startswith("stopped: ")


# --- the listeners of a head started as the docs say (slow) -----------------------------


def test_the_listener_sampler_sees_tcp_and_udp_off_loopback():
    """The study's sampler (psutil, and /proc) finds a socket on every interface: its
    all-loopback verdict on Ray is not for want of looking."""
    study = _load(STUDY, "sweep_listeners")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp, socket.socket() as tcp:
        udp.bind(("0.0.0.0", 0))
        tcp.bind(("127.0.0.1", 0))
        tcp.listen()
        want = {
            ("udp", "0.0.0.0", udp.getsockname()[1]),
            ("tcp", "127.0.0.1", tcp.getsockname()[1]),
        }
        for found in (study.listeners({os.getpid()}), study._proc_listeners({os.getpid()})):
            assert want <= {(p, a, n) for p, a, n, _ in found}
    assert not study.loopback("0.0.0.0") and study.loopback("::ffff:127.0.0.1")
    lines = study.recipe()
    assert any("--node-ip-address=127.0.0.1" in line for line in lines)


@pytest.mark.slow
def test_a_head_started_as_the_docs_say_and_its_sweep_listen_on_loopback_only(tmp_path):
    """The how-to's recipe, run by the study (its port free, its own --temp-dir and HOME),
    with a one-cell sweep joined to the head by --address; every listening socket of the
    head, its workers and the driver sampled every 0.5 s: all on loopback."""
    temp_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    cmd = [sys.executable, str(ROOT / STUDY), "--out", str(tmp_path), "--temp-dir", temp_dir]
    cmd += ["--sweep-out", str(tmp_path / "cluster")]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True,
    )  # fmt: skip
    try:
        out, _ = proc.communicate(timeout=900)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        study = _load(STUDY, "sweep_listeners")
        study.stop_head(temp_dir)  # the head's processes, by PID, whatever happened
    print(out)
    assert proc.returncode == 0, out[-3000:]
    result = json.loads((tmp_path / "sweep_listeners.json").read_text())
    assert result["returncode"] == 0 and result["samples"] >= 10
    roles = {r["role"] for r in result["rows"]}
    names = {r["process"] for r in result["rows"]}
    assert roles == {"head", "worker", "driver"} and {"gcs_server", "raylet"} <= names
    assert all(ipaddress.ip_address(r["address"]) for r in result["rows"])
    assert result["off_loopback"] == [] and all(
        study.loopback(r["address"]) for r in result["rows"]
    )
    assert any("ray start --head --node-ip-address=127.0.0.1" in r for r in result["ran"])
    assert result["auth_token"]["written"] and result["auth_token"]["chars"] == 64
    assert not study.head_pids(temp_dir)
    # the numbers of the same grid in one process, no Ray
    serial = [sys.executable, "examples/sweep.py", *study.TINY.split(), "--engine", "serial"]
    serial += ["--output-dir", str(tmp_path / "serial")]
    done = subprocess.run(serial, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    cell = "point_mass/seed-0/bc-none/result.json"
    returns = [
        json.loads((tmp_path / d / cell).read_text())["returns"] for d in ("cluster", "serial")
    ]
    assert returns[0] == returns[1]
