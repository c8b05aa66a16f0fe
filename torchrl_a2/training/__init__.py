"""Training recipes: distillation from a privileged teacher, backprop through the dynamics, A2C/PPO,
imitation of a continuous net by its quantized version, coarse codes learned in the closed loop, and a
per-axis Moore machine network learned by imitation."""
from torchrl_a2.training.a2c import ActorCriticConfig, train_actor_critic
from torchrl_a2.training.axis_imitation import (AxisImitationConfig, fit_axis_observation_quantizer,
                                               fit_hybrid_machine_inputs, imitate_axis_machine)
from torchrl_a2.training.backprop import BackpropConfig, backprop_finetune, closed_loop_norms
from torchrl_a2.training.coarse import CoarseCodeConfig, train_coarse_codes
from torchrl_a2.training.distill import DAggerPolicy, DistillConfig, distill
from torchrl_a2.training.imitate import ImitationConfig, imitate
from torchrl_a2.controllers.teacher import RecedingHorizonTeacher, TeacherPolicy

__all__ = [
    "ActorCriticConfig", "train_actor_critic",
    "AxisImitationConfig", "imitate_axis_machine", "fit_axis_observation_quantizer", "fit_hybrid_machine_inputs",
    "BackpropConfig", "backprop_finetune", "closed_loop_norms",
    "CoarseCodeConfig", "train_coarse_codes",
    "DistillConfig", "DAggerPolicy", "distill",
    "ImitationConfig", "imitate",
    "RecedingHorizonTeacher", "TeacherPolicy",
]
