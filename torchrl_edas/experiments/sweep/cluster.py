"""Where a sweep's Ray runs: a local instance on loopback, or a cluster it joins
(:func:`ray_init`)."""

from __future__ import annotations

import os

__all__ = ["ray_init"]


def ray_init(address: str | None = None, *, num_cpus: int | None = None) -> None:
    """Starts (or joins, at ``address``) Ray the project's way: no usage statistics, no
    dashboard, and a local instance listening on 127.0.0.1 only.

    ``RAY_USAGE_STATS_ENABLED=0`` and ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` are set unless
    the environment sets them (docs/design-notes.md, "Ray on loopback"): without them Ray
    binds its services to the machine's network interface and reports usage to its servers.
    """
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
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
    flag = os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"].lower()
    ray_constants.ENABLE_RAY_CLUSTER = flag in ("1", "true")  # Ray's own reading of it
    if ray.is_initialized():
        return
    if address is None:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
