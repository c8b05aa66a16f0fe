"""Classical reference controllers."""
from torchrl_a2.controllers.classical import DisturbanceObserverPD, SaturatedPD, ZeroController

__all__ = ["ZeroController", "SaturatedPD", "DisturbanceObserverPD", "make_reference"]


def make_reference(name: str, **kwargs):
    """Builds a reference controller by name: ``zero``, ``pd`` or ``dob-pd``."""
    table = {"zero": ZeroController, "pd": SaturatedPD, "dob-pd": DisturbanceObserverPD}
    if name not in table:
        raise ValueError(f"unknown reference controller {name!r}; choose one of {sorted(table)}")
    return table[name](**kwargs)
