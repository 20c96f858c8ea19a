"""The fake ``pytorch_nndct.apis`` of Vitis AI 2.5: ``torch_quantizer`` and ``Inspector`` with the signatures of
``src/Vitis-AI-Quantizer/vai_q_pytorch/pytorch_binding/pytorch_nndct/apis.py@v2.5`` (see the package docstring
for the behaviours). 2.5's ``torch_quantizer`` has no ``target`` parameter (it appears in 3.0), so passing one is
the TypeError the real one raises. ``TORCH_QUANTIZER_PARAMETERS`` records the 2.5 parameter names, in order.
"""

import json
import os
from pathlib import Path

import torch

from . import FT_PARAM, QUANT_INFO, Processor, QatProcessor, as_tuple, check_args, record, screen, write_xmodel  # noqa: F401

TORCH_QUANTIZER_PARAMETERS = (
    "quant_mode",
    "module",
    "input_args",
    "state_dict_file",
    "output_dir",
    "bitwidth",
    "mix_bit",
    "device",
    "lstm",
    "app_deploy",
    "qat_proc",
    "custom_quant_ops",
    "quant_config_file",
)
INSPECT_PARAMETERS = ("module", "input_args", "device", "output_dir", "verbose_level", "image_format")
# quant_aware_training.py@v2.5: bitwidth has no default there (3.0 gives it 8)
QAT_PROCESSOR_PARAMETERS = ("model", "inputs", "bitwidth", "mix_bit", "device")
# The DPU names the 2.5 target factory registers (hardware/inspector.py@v2.5 names its report after the DPU); a
# fingerprint it does not register gets the name "<arch>_<16 hex digits>" (docs/TOOLCHAIN.md, the Inspector).
DPU_NAMES = {0x101000016010407: "DPUCZDX8G_ISA1_B4096"}


class torch_quantizer(object):
    def __init__(
        self,
        quant_mode,
        module,
        input_args=None,
        state_dict_file=None,
        output_dir="quantize_result",
        bitwidth=None,
        mix_bit=False,
        device=torch.device("cuda"),
        lstm=False,
        app_deploy="CV",
        qat_proc=False,
        custom_quant_ops=None,
        quant_config_file=None,
    ):
        if bitwidth is None and quant_config_file is None:
            bitwidth = 8
        self.processor = Processor(quant_mode, module, input_args, output_dir, device)
        self.quant_mode = self.processor.quant_mode
        self.output_dir = self.processor.output_dir
        self.module = self.processor.module
        self._finetuned = False
        record(
            "torch_quantizer",
            quant_mode=self.quant_mode,
            module=type(module).__name__,
            output_dir=self.output_dir,
            bitwidth=bitwidth,
            device=self.processor.device.type,
            batch=int(as_tuple(self.processor.inputs)[0].shape[0]),
        )

    @property
    def quant_model(self):
        return self.processor.quant_model

    def fast_finetune(self, run_fn, run_args):
        record("fast_finetune")
        for _ in range(2):
            run_fn(*run_args)
        self.processor.quant_model.forwards = []
        if self.quant_mode == "calib":  # export_param: the finetuned parameters, and the flag in quant_info.json
            torch.save(self.module.state_dict(), os.path.join(self.output_dir, FT_PARAM))
            self.processor.info["fast_finetuned"] = True

    def load_ft_param(self):
        record("load_ft_param")
        if self.quant_mode != "test":
            return
        if not os.path.isfile(os.path.join(self.output_dir, FT_PARAM)) or not self.processor.info["fast_finetuned"]:
            screen(
                "ERROR",
                "Fast finetuned parameter file does not exist. Please check calibration with fast "
                "finetune is done or not.",
            )
            raise SystemExit(2)

    def export_quant_config(self):
        record("export_quant_config", forwards=len(self.processor.quant_model.forwards))
        info = dict(self.processor.info, forwards=len(self.processor.quant_model.forwards))
        Path(self.output_dir, QUANT_INFO).write_text(json.dumps(info))

    def export_xmodel(self, output_dir="quantize_result", deploy_check=False):
        record("export_xmodel", output_dir=str(output_dir), deploy_check=deploy_check)
        if self.quant_mode != "test":
            return
        write_xmodel(output_dir, self.module, self.processor.quant_model.forwards)


class Inspector(object):
    def __init__(self, name_or_fingerprint):
        if name_or_fingerprint.startswith("0x"):
            fingerprint = int(name_or_fingerprint, 16)
            self.dpu_name = DPU_NAMES.get(fingerprint, "DPUCZDX8G_ISA1_B4096_{:016x}".format(fingerprint))
        else:
            if name_or_fingerprint not in DPU_NAMES.values():
                raise ValueError("unknown DPU arch name {}".format(name_or_fingerprint))
            self.dpu_name = name_or_fingerprint
        record("Inspector", target=name_or_fingerprint)

    def inspect(
        self,
        module,
        input_args,
        device=torch.device("cuda"),
        output_dir="quantize_result",
        verbose_level=1,
        image_format=None,
    ):
        check_args(module, input_args)
        if device.type == "cuda" and not torch.cuda.is_available():  # no CPU fallback here, unlike torch_quantizer
            raise RuntimeError(
                "Attempting to deserialize object on a CUDA device but torch.cuda.is_available() is False"
            )
        torch.jit.trace(module, as_tuple(input_args), check_trace=False)
        record(
            "inspect",
            output_dir=str(output_dir),
            image_format=image_format,
            batch=int(as_tuple(input_args)[0].shape[0]),
        )
        os.makedirs(str(output_dir), exist_ok=True)
        report = Path(output_dir, "inspect_{}.txt".format(self.dpu_name))
        report.write_text("# The operators and the devices they are assigned to\nall operations assigned to DPU\n")
        if image_format is not None:
            if image_format not in ("svg", "png"):
                screen("ERROR", "Only support dump svg or png format.")
                raise SystemExit(1)
            Path(output_dir, "inspect_{}.{}".format(self.dpu_name, image_format)).write_bytes(b"")
