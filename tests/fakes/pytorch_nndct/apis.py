"""The fake ``pytorch_nndct.apis``: torch_quantizer and Inspector (see the package docstring for what is enforced)."""
import json
import os
import re
from pathlib import Path

import torch

from . import FT_PARAM, QUANT_INFO, Recorder, as_inputs, batch_size, check_device, record, write_xmodel

TARGET_NAME = re.compile(r"DPU[A-Z0-9]+_ISA\d+_[A-Z0-9_]+")
TARGET_FINGERPRINT = re.compile(r"0x[0-9a-fA-F]+")


def check_target(target):
    if target is not None and not (TARGET_NAME.fullmatch(target) or TARGET_FINGERPRINT.fullmatch(target)):
        raise ValueError("unknown target {!r}: give a DPU name such as DPUCZDX8G_ISA1_B4096 or a fingerprint "
                         "such as 0x101000016010407".format(target))


class torch_quantizer(object):
    def __init__(self, quant_mode, module, input_args=None, state_dict_file=None, output_dir="quantize_result",
                 bitwidth=8, device=torch.device("cuda"), quant_config_file=None, target=None):
        if quant_mode not in ("calib", "test"):
            raise ValueError("quant_mode must be 'calib' or 'test', got {!r}".format(quant_mode))
        if not isinstance(module, torch.nn.Module):
            raise TypeError("type of 'module' should be 'torch.nn.Module'.")
        check_target(target)
        self.device = check_device(device)
        inputs = as_inputs(input_args)
        if any(t.device.type != self.device.type for t in inputs):
            raise TypeError("Device of quantizer is {}, device of model and data should match device of "
                            "quantizer".format(self.device.type))
        self.quant_mode = quant_mode
        self.output_dir = str(output_dir)
        self.module = module
        if quant_mode == "test" and not os.path.isfile(os.path.join(self.output_dir, QUANT_INFO)):
            raise RuntimeError("Quantization result file does not exist: {}. Run quant_mode 'calib' and "
                               "export_quant_config first".format(os.path.join(self.output_dir, QUANT_INFO)))
        torch.jit.trace(module, inputs, check_trace=False)
        self._quant_model = Recorder(module, "quant_model")
        self._finetuned = False
        record("torch_quantizer", quant_mode=quant_mode, module=type(module).__name__, output_dir=self.output_dir,
               bitwidth=bitwidth, device=self.device.type, target=target, batch=batch_size(inputs))

    @property
    def quant_model(self):
        return self._quant_model

    def fast_finetune(self, run_fn, run_args):
        if self.quant_mode != "calib":
            raise RuntimeError("fast_finetune works in quant_mode 'calib' only")
        if self._quant_model.forwards:
            raise RuntimeError("fast_finetune must come before the calibration forward passes")
        record("fast_finetune")
        for _ in range(2):
            run_fn(*run_args)
        if not self._quant_model.forwards:
            raise RuntimeError("fast_finetune's run_fn did not forward quant_model")
        self._quant_model.forwards = []
        self._finetuned = True
        os.makedirs(self.output_dir, exist_ok=True)
        torch.save(self.module.state_dict(), os.path.join(self.output_dir, FT_PARAM))

    def load_ft_param(self):
        if self.quant_mode != "test":
            raise RuntimeError("load_ft_param works in quant_mode 'test' only")
        if not os.path.isfile(os.path.join(self.output_dir, FT_PARAM)):
            raise RuntimeError("Fast finetuned parameter file does not exist; run fast_finetune in 'calib' first")
        record("load_ft_param")

    def export_quant_config(self):
        if self.quant_mode != "calib":
            raise RuntimeError("export_quant_config works in quant_mode 'calib' only")
        if not self._quant_model.forwards:
            raise RuntimeError("quant_model FORWARD function must be called before exporting quantization result")
        record("export_quant_config", forwards=len(self._quant_model.forwards))
        os.makedirs(self.output_dir, exist_ok=True)
        Path(self.output_dir, QUANT_INFO).write_text(json.dumps({"forwards": len(self._quant_model.forwards)}))

    def export_xmodel(self, output_dir="quantize_result", deploy_check=False):
        if self.quant_mode != "test":
            raise RuntimeError("export_xmodel works in quant_mode 'test' only")
        if not self._quant_model.forwards or self._quant_model.forwards[-1]["batch"] != 1:
            raise RuntimeError("export_xmodel needs a forward pass of quant_model with batch size 1 first")
        record("export_xmodel", output_dir=str(output_dir), deploy_check=deploy_check)
        write_xmodel(output_dir, self.module)


class Inspector(object):
    def __init__(self, name_or_fingerprint):
        check_target(name_or_fingerprint)
        self.target = name_or_fingerprint
        record("Inspector", target=name_or_fingerprint)

    def inspect(self, module, input_args, device=torch.device("cuda"), output_dir="quantize_result",
                verbose_level=1, image_format=None):
        check_device(device)
        if image_format not in (None, "svg", "png"):
            raise ValueError("image_format must be 'svg' or 'png'")
        inputs = as_inputs(input_args)
        torch.jit.trace(module, inputs, check_trace=False)
        record("inspect", output_dir=str(output_dir), image_format=image_format, batch=batch_size(inputs))
        os.makedirs(str(output_dir), exist_ok=True)
        Path(output_dir, "inspect_{}.txt".format(self.target)).write_text("all operations assigned to DPU\n")
