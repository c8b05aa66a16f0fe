"""Controllers users compose: the classical references, the hybrid controller, and the privileged
receding-horizon teacher (it reads the true disturbance) the DOB-net is distilled from."""
from torchrl_a2.controllers.classical import (TUNED_LEAD_DOB_PD, DisturbanceObserverPD, SaturatedPD, ZeroController,
                                              lead_dob_pd, observer_estimate)
from torchrl_a2.controllers.hybrid import AXIS_MODES, HybridController
from torchrl_a2.controllers.teacher import RecedingHorizonTeacher, TeacherPolicy

__all__ = ["ZeroController", "SaturatedPD", "DisturbanceObserverPD", "TUNED_LEAD_DOB_PD", "lead_dob_pd", "make_reference",
           "observer_estimate", "HybridController", "AXIS_MODES", "RecedingHorizonTeacher", "TeacherPolicy"]


def make_reference(name: str, **kwargs):
    """Builds a reference controller by name: ``zero``, ``pd``, ``dob-pd`` or ``dob-pd-lead`` (tuned, with lead)."""
    table = {"zero": ZeroController, "pd": SaturatedPD, "dob-pd": DisturbanceObserverPD, "dob-pd-lead": lead_dob_pd}
    if name not in table:
        raise ValueError(f"unknown reference controller {name!r}; choose one of {sorted(table)}")
    return table[name](**kwargs)
