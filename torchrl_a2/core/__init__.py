"""The leaves every layer may import: files written atomically and read back checked
(:mod:`~torchrl_a2.core.artifacts`), the device (:mod:`~torchrl_a2.core.devices`), the registry of
checkpoint kinds (:mod:`~torchrl_a2.core.checkpoint`: ``load(path)`` for any kind the package
writes) and the shipped checkpoints (:mod:`~torchrl_a2.core.pretrained`).

Nothing here imports a composed piece or a stage at import time (the registry and the shipped
checkpoints name their loaders as ``"module:function"`` strings, imported on use).
"""
