"""Quantisation-aware training (QAT) of the deployable form with Brevitas, in the DPU's scheme.

Every weight, bias and activation is fake-quantised exactly as the DPUCZDX8G computes it: per tensor, symmetric
(zero point 0), power-of-two scale 2**-fix_point, int8 [-128, 127]; weights and bias STD_ROUND (half away from
zero), activations and the input DPU_ROUND (floor(x + 0.5)); bias is int8 with its own fix point. The fix point of
each tensor is a Brevitas parameter (rounded with a straight-through estimator), initialised by an MSE search on
real images and trained with the weights; after every step the DPU compiler's shift limits (core/fixed_point.py,
as amd-quark's AdjustShiftCut/AdjustShiftBias) are enforced, so what trains is what the DPU runs and what
quantize/qat_export.py writes. With ``bias_fix_points="unclipped"`` each bias's fix point is first held at or below
the finest that clips none of its values (``unclip_biases``).

Bit widths are set per layer group (``bits.parse_bits``): "8" is the DPU model; "4", "3" and "4-2-4" (4 bits in
conv1a and in the last convs of both heads, 2 elsewhere) are the paper's low-bit variants, for FINN-style targets
(after a ReLU they use unsigned codes; bias and input stay 8-bit). Progressive quantisation: start INT3 and 4-2-4
from the trained INT4 checkpoint (``init``).

Training (``training.train``): the SuperPoint losses against Homographic Adaptation labels (quantize/labels.py),
65-way cell cross-entropy on an image and its random warp and the descriptor hinge loss over the warped pair, plus
distillation to the float model (65-way KL on the cells, 1 - cosine on the coarse descriptors).

Modules: ``bits`` (bit specs), ``quantizers`` (Brevitas quantisers), ``model_layout`` and ``model`` (the network and
the shift limits), ``init`` (from the float model), ``losses`` (batches and losses), ``config``, ``checkpoints``,
``training``. The names below are the package's API. Every module imports only numpy at import, except that
``model_layout`` takes the layer tables from ``models.deployable``, which imports torch: the package needs the host
extras (the CLI's parser reads its choices from ``quantize/training_options.py``).
"""

from . import distributed
from .bits import VARIANTS, BitSpec, parse_bits
from .checkpoints import CHECKPOINT_KIND, load_qat_model, read_checkpoint, save_checkpoint
from .config import QatConfig, QatResult
from .init import qat_from_float
from .losses import make_batch, qat_losses
from .model import build_qat_model, shift_report, unclip_biases
from .model_layout import ALL_CONVS, HEAD_OUTPUT
from .training import format_result, lr_factor, train

__all__ = [
    "distributed",
    "VARIANTS",
    "BitSpec",
    "parse_bits",
    "CHECKPOINT_KIND",
    "load_qat_model",
    "read_checkpoint",
    "save_checkpoint",
    "QatConfig",
    "QatResult",
    "qat_from_float",
    "make_batch",
    "qat_losses",
    "build_qat_model",
    "shift_report",
    "unclip_biases",
    "ALL_CONVS",
    "HEAD_OUTPUT",
    "format_result",
    "lr_factor",
    "train",
]
