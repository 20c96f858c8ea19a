"""The choices of the training commands (``qat``, ``finetune``), in a module that needs no torch: the CLI's parser
reads them on the board too, where the QAT package (Brevitas, torch) cannot import; ``qat.config`` validates
against them."""

LR_SCHEDULES = ("constant", "cosine")
# "fidelity": match the float model's outputs (no labels); "labels": SuperPoint's losses on homographic-adaptation
# labels plus ``distill`` times the distillation (docs/QAT.md compares them).
OBJECTIVES = ("fidelity", "labels")
# Mixed precision of the QAT model's forward pass (torch.autocast): "off", or the autocast dtype (quantize/qat/losses.py
# ``student``); with fp16 a GradScaler keeps the small gradients from underflowing (qat.training.grad_scaler).
AMP_DTYPES = {"bf16": "bfloat16", "fp16": "float16"}  # torch dtype names
AMP_MODES = ("off",) + tuple(AMP_DTYPES)
# How QAT holds the bias fix points: "trained" like every other fix point; "unclipped" trained, but never finer than
# the finest that clips none of the bias's values (quantize/qat/model.py ``unclip_biases``).
BIAS_FIX_POINTS = ("trained", "unclipped")
