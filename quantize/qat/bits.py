"""Bit widths per layer group: "8" (the DPU), and the paper's low-bit variants "4", "3" and "4-2-4"."""

from dataclasses import dataclass
from typing import Dict

from ...core.errors import ConfigError
from .model_layout import ALL_CONVS, BACKBONE, LAST_CONVS

VARIANTS = ("8", "4", "3", "4-2-4")
MIN_BITS, MAX_BITS = 2, 8


@dataclass(frozen=True)
class BitSpec:
    """Bits per conv (its weights, its affine and its output activations); bias and input are 8-bit."""

    text: str
    bits: Dict[str, int]

    @property
    def dpu(self) -> bool:
        """All 8-bit: the DPU scheme (signed codes everywhere)."""
        return all(b == 8 for b in self.bits.values())


def parse_bits(text: str) -> BitSpec:
    """ "B" (every layer B bits) or "F-M-L" (conv1a F, the heads' last convs L, the rest M); B in 2..8."""
    parts = str(text).strip().split("-")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        values = []
    if len(values) not in (1, 3) or any(not MIN_BITS <= v <= MAX_BITS for v in values):
        raise ConfigError(
            f"bit-width spec {text!r} does not parse: use one number of bits ({MIN_BITS}..{MAX_BITS}, "
            f"e.g. 8 or 4) or first-middle-last such as 4-2-4; the paper's variants are "
            f"{', '.join(VARIANTS)}"
        )
    if len(values) == 1:
        return BitSpec(str(text), {name: values[0] for name in ALL_CONVS})
    first, middle, last = values
    bits = {name: middle for name in ALL_CONVS}
    bits[BACKBONE[0]] = first
    for name in LAST_CONVS:
        bits[name] = last
    return BitSpec(str(text), bits)
