"""The Brevitas quantisers in the DPU's scheme: per-tensor power-of-two scales whose fix points are trained
parameters, activations rounded DPU_ROUND (floor(x + 0.5)), weights and bias STD_ROUND (half away from zero).

Brevitas is imported on first use (heavy)."""


def _brevitas():
    """The Brevitas pieces, imported on first use (heavy), with the DPU quantisers built once."""
    global _Q
    if _Q is None:
        _Q = _build_quantizers()
    return _Q


_Q = None


def _build_quantizers():
    import torch
    from torch import nn

    from ...core.errors import require

    require("brevitas", "qat")
    from brevitas.nn import QuantConv2d, QuantIdentity, QuantReLU
    from brevitas.quant.fixed_point import (
        Int8ActPerTensorFixedPoint,
        Int8BiasPerTensorFixedPointInternalScaling,
        Int8WeightPerTensorFixedPoint,
    )

    class DpuRoundSte(nn.Module):
        """DPU_ROUND: floor(x + 0.5) forward, identity gradient (the DPU's activation rounding)."""

        def __init__(self):
            super().__init__()

        def forward(self, x):
            return x + (torch.floor(x + 0.5) - x).detach()

    class StdRoundSte(nn.Module):
        """STD_ROUND: sign(x) floor(|x| + 0.5) forward, identity gradient (std::round, for weights and bias)."""

        def __init__(self):
            super().__init__()

        def forward(self, x):
            return x + (torch.sign(x) * torch.floor(torch.abs(x) + 0.5) - x).detach()

    class FixPointScaling(nn.Module):
        """Scale 2**-round(fix_point), the fix point a trained parameter (straight-through rounding)."""

        def __init__(self, fix_point_init: float):
            super().__init__()
            self.fix_point = nn.Parameter(torch.tensor(float(fix_point_init)))

        def forward(self, x, threshold=None):
            fp = self.fix_point + (torch.round(self.fix_point) - self.fix_point).detach()
            return torch.pow(2.0, -fp)

    class DpuWeight(Int8WeightPerTensorFixedPoint):
        scaling_impl = FixPointScaling
        narrow_range = False
        float_to_int_impl = StdRoundSte

    class DpuBias(Int8BiasPerTensorFixedPointInternalScaling):
        scaling_impl = FixPointScaling
        narrow_range = False
        float_to_int_impl = StdRoundSte

    class DpuAct(Int8ActPerTensorFixedPoint):
        scaling_impl = FixPointScaling
        narrow_range = False
        float_to_int_impl = DpuRoundSte

    def quantizer(base, bits: int, fix_point: int, signed: bool = True):
        return type(
            f"{base.__name__}{bits}", (base,), {"bit_width": bits, "fix_point_init": fix_point, "signed": signed}
        )

    return {
        "QuantConv2d": QuantConv2d,
        "QuantIdentity": QuantIdentity,
        "QuantReLU": QuantReLU,
        "weight": lambda b, fp: quantizer(DpuWeight, b, fp),
        "bias": lambda b, fp: quantizer(DpuBias, b, fp),
        "act": lambda b, fp, signed=True: quantizer(DpuAct, b, fp, signed),
    }
