"""DOB-net modules and the quantized-bottleneck building blocks."""
from torchrl_a2.modules.dobnet import ActionScale, BoundedHead, DOBNet, DOBNetConfig, load_dobnet, save_dobnet

__all__ = ["DOBNet", "DOBNetConfig", "BoundedHead", "ActionScale", "save_dobnet", "load_dobnet"]
from torchrl_a2.modules.quantization import (
    DEFAULT_CODE_KEYS,
    BalancedTernaryQuantizer,
    QBN,
    Quantizer,
    QuantizedRNNModule,
    QuantizerModule,
    TanhStar,
    TernaryQuantize,
    action_quantizer,
    hidden_quantizer,
    observation_quantizer,
    tanh_star,
    load_quantizer,
    save_quantizer,
    ternary_round,
)

__all__ += [
    "tanh_star", "TanhStar", "ternary_round", "TernaryQuantize", "Quantizer", "QBN", "QuantizerModule",
    "QuantizedRNNModule", "observation_quantizer", "action_quantizer", "hidden_quantizer", "BalancedTernaryQuantizer",
    "DEFAULT_CODE_KEYS", "save_quantizer", "load_quantizer",
]
from torchrl_a2.modules.axis_machine import (
    AxisMooreNet,
    AxisMooreNetConfig,
    AxisMooreNetPolicy,
    load_axis_machine,
    save_axis_machine,
)

__all__ += ["AxisMooreNet", "AxisMooreNetConfig", "AxisMooreNetPolicy", "save_axis_machine", "load_axis_machine"]
from torchrl_a2.modules.hybrid_machine import (
    HybridMooreNet,
    HybridMooreNetConfig,
    HybridMooreNetPolicy,
    load_hybrid_machine,
    save_hybrid_machine,
)

__all__ += ["HybridMooreNet", "HybridMooreNetConfig", "HybridMooreNetPolicy", "save_hybrid_machine",
            "load_hybrid_machine"]
