"""Where a sweep's Ray runs: a local instance on loopback, or a cluster it joins
(:func:`ray_init`), and what may be joined without asking (:func:`check_address`)."""

from __future__ import annotations

import ipaddress
import os
import socket
import warnings
from pathlib import Path

__all__ = ["LOOPBACK", "check_address", "ray_init"]

LOOPBACK = "127.0.0.0/8, ::1 or localhost"
"""The hosts a sweep joins without ``allow_remote`` (``--allow-remote``)."""

_CLUSTER_VAR = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def check_address(address: str | None, *, allow_remote: bool = False) -> None:
    """Raises a ValueError, in one line naming the address and ``--allow-remote``, when Ray
    would reach off this machine and ``allow_remote`` is False; with it, warns (a
    UserWarning) what that exposes.

    Off this machine: an ``address`` whose host (``host:port``, ``ray://host:port``,
    ``[v6]:port``) is not loopback (127.0.0.0/8, ::1, ``localhost``, or a name whose every
    address is one of those), and ``"auto"`` unless what Ray would read for it resolves to
    loopback: ``RAY_ADDRESS``, else the last ``ray start``'s address file
    (``<ray temp dir>/ray_current_cluster``); with neither, ``"auto"`` joins any Ray
    instance found running, bound to whatever it was bound to. Also off this machine:
    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER`` set to 1 or true, which binds Ray's services to
    the network interface, not 127.0.0.1. ``None`` and ``"local"`` start a local instance.

    Examples:
        >>> check_address("127.0.0.1:6379"), check_address("ray://localhost:10001")
        (None, None)
        >>> check_address("10.0.0.5:6379")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: address='10.0.0.5:6379' is off this machine (10.0.0.5 is not loopback, ...
    """
    flag = os.environ.get(_CLUSTER_VAR, "0").lower()
    if flag in ("1", "true"):
        why = f"{_CLUSTER_VAR}={flag!r} binds Ray's services to the network interface"
        if not allow_remote:
            raise ValueError(
                f"{why}, not 127.0.0.1; unset it (the sweep sets it to 0) or pass "
                "--allow-remote (allow_remote=True) to listen off this machine"
            )
        warnings.warn(
            f"allow_remote: {why}: this driver's Ray servers (and a local instance's) "
            "listen where other machines can reach them",
            stacklevel=2,
        )
    if address is None or address == "local":
        return
    why = _off_this_machine(address)
    if why is None:
        return
    if not allow_remote:
        raise ValueError(
            f"address={address!r} is off this machine ({why}); a sweep joins a Ray at "
            f"{LOOPBACK} only: pass --allow-remote (allow_remote=True) to join it"
        )
    warnings.warn(
        f"allow_remote: joining the Ray at {address!r} ({why}): every cell's settings, "
        "data and code go to that cluster's machines, and whoever can reach its ports "
        "can run code on them unless it uses Ray's token authentication (RAY_AUTH_MODE=token)",
        stacklevel=2,
    )


def _off_this_machine(address: str) -> str | None:
    """Why ``address`` reaches off this machine, or None where it stays on loopback."""
    if address == "auto":
        # What ray.init(address="auto") reads (ray._private.services, Ray 2.60).
        env = os.environ.get("RAY_ADDRESS", "")
        if env and env != "auto":
            why = _off_this_machine(env)
            return None if why is None else f"'auto' is RAY_ADDRESS={env!r}: {why}"
        path = _address_file()
        recorded = path.read_text().strip() if path.is_file() else ""
        if recorded:
            why = _off_this_machine(recorded)
            return None if why is None else f"'auto' is {recorded!r}, from {path}: {why}"
        return (
            f"'auto' names no address to check: RAY_ADDRESS is unset and {path} is absent, "
            "so Ray would join whichever instance it finds running"
        )
    host = _host(address)
    if host.lower() == "localhost":
        return None
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        try:
            found = sorted({info[4][0] for info in socket.getaddrinfo(host, None)})
        except (OSError, UnicodeError) as err:
            return f"host {host!r} does not resolve ({err})"
        if away := [a for a in found if not _loopback(ipaddress.ip_address(a.split("%")[0]))]:
            return f"host {host!r} resolves to {', '.join(away)}, not loopback"
        return None
    return None if _loopback(ip) else f"{host} is not loopback, {LOOPBACK}"


def _host(address: str) -> str:
    """The host of ``host:port``, ``scheme://host:port[/...]``, ``[v6]:port`` or a bare host."""
    rest = address.strip().split("://", 1)[-1].split("/", 1)[0]
    if rest.startswith("[") and "]" in rest:
        return rest[1 : rest.index("]")]
    if rest.count(":") > 1:  # a bare IPv6 address, no port
        return rest
    return rest.rsplit(":", 1)[0] if ":" in rest else rest


def _loopback(ip: ipaddress.IPv4Address | ipaddress.IPv6Address) -> bool:
    mapped = getattr(ip, "ipv4_mapped", None)
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


def _address_file() -> Path:
    """Where ``ray start`` records its cluster's address, as Ray finds it."""
    try:
        from ray._common.utils import get_ray_address_file
    except ImportError:  # Ray's rule (RAY_TMPDIR, then TMPDIR on Linux, then /tmp)
        tmp = os.environ.get("RAY_TMPDIR") or os.environ.get("TMPDIR") or "/tmp"
        return Path(tmp) / "ray" / "ray_current_cluster"
    return Path(get_ray_address_file(None))


def ray_init(
    address: str | None = None, *, num_cpus: int | None = None, allow_remote: bool = False
) -> None:
    """Starts (or joins, at ``address``) Ray the project's way: no usage statistics, no
    dashboard, and a local instance listening on 127.0.0.1 only.

    ``address=None`` always starts a new local instance (``ray.init(address="local")``),
    whatever ``RAY_ADDRESS`` or a running ``ray start`` say; an ``address`` off this machine
    (:func:`check_address`) is refused unless ``allow_remote``, before Ray dials it. Where
    Ray is already initialized, nothing is started or checked.

    ``RAY_USAGE_STATS_ENABLED=0`` and ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` are set unless
    the environment sets them (docs/design-notes-lab.md, "Ray on loopback"): without them Ray
    binds its services to the machine's network interface and reports usage to its servers.

    Examples:
        >>> ray_init("10.0.0.5:6379")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: address='10.0.0.5:6379' is off this machine (10.0.0.5 is not loopback, ...
    """
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault(_CLUSTER_VAR, "0")
    try:
        import ray
        from ray._private import ray_constants
    except ImportError as err:
        raise ImportError(
            'engine="ray" needs Ray: pip install "torchrl_edas[sweep]" (or engine="serial")'
        ) from err
    # Ray reads the second variable once, when it is imported, and torchrl imports Ray
    # whenever it is installed: by now it holds what the environment said before torchrl was
    # imported. What the variable says now is what Ray would have read had it come first.
    flag = os.environ[_CLUSTER_VAR].lower()
    ray_constants.ENABLE_RAY_CLUSTER = flag in ("1", "true")  # Ray's own reading of it
    if ray.is_initialized():
        return
    check_address(address, allow_remote=allow_remote)
    if address is None:
        # "local": a new instance; None would join RAY_ADDRESS or the last `ray start`.
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
