"""The lab: what reproduces and extends the paper on top of the library.

Tasks and their datasets (:mod:`.tasks`), evaluation (:mod:`.evaluation`), the offline
training loop (:mod:`.training`), configs and their command line (:mod:`.config`), cached
stages (:mod:`.stages`), the experiment's stages (:mod:`.pipeline`), what every example
does (:mod:`.example`), results documents (:mod:`.results`) and figures (:mod:`.plots`).
Its dependencies are extras: ``pip install "torchrl_edas[examples]"``.
"""
