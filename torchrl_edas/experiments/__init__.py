"""The lab: what reproduces and extends the paper on top of the library.

Tasks and their datasets (:mod:`.tasks`), evaluation (:mod:`.evaluation`), the offline
training loop (:mod:`.training`), configs and their command line (:mod:`.config`), cached
stages (:mod:`.stages`), the experiment's stages (:mod:`.pipeline`), what every example
does (:mod:`.example`), results documents (:mod:`.results`) and figures (:mod:`.plots`).
Its dependencies are extras: ``pip install "torchrl_edas[examples]"``.
"""

import importlib.util

_EXTRAS = {
    "dm_control": "dm-control",
    "mujoco": "mujoco",
    "matplotlib": "matplotlib",
    "tyro": "tyro",
}
if _missing := [pip for module, pip in _EXTRAS.items() if importlib.util.find_spec(module) is None]:
    raise ImportError(
        f"torchrl_edas.experiments needs {', '.join(_missing)}, which are not installed: "
        'pip install "torchrl_edas[examples]" (from a checkout: pip install -e ".[examples]"). '
        "The library itself (import torchrl_edas) does not need them."
    )
