"""A fake of vai_q_pytorch (``pytorch_nndct``) as Vitis AI 2.5 has it, built from its source (docs/TOOLCHAIN.md,
"vai_q_pytorch 2.5: ..."): the 2.5 signatures with their parameter names, and the behaviours our code relies
on. It records every call in ``CALLS``. Put it on sys.path only inside a test
(``monkeypatch.syspath_prepend(tests/fakes)``).

Sources (Vitis-AI tag v2.5, ``VAIQ`` = ``src/Vitis-AI-Quantizer/vai_q_pytorch``):

- ``TorchQuantProcessor`` (``VAIQ/pytorch_binding/pytorch_nndct/qproc/base.py@v2.5``): ``input_args`` must be a
  tuple, list or tensor (TypeError); a cuda device without CUDA (or without $CUDA_HOME) becomes the CPU with a
  warning; the module and the inputs are moved to the device by ``to_device`` (``qproc/utils.py@v2.5``); the
  output folder is created; quant_mode "test" loads ``quant_info.json`` and calls ``exit(2)`` when it is
  missing (``VAIQ/nndct_shared/quantization/base_quantizer.py@v2.5`` ``load_quant_config``).
- ``export_xmodel`` writes ``<output_dir>/<ModuleClassName>_int.xmodel`` only in test mode, and logs rather
  than raises (``qproc/base.py@v2.5`` ``dump_xmodel``): here no file is written without a forward pass, and a
  batch size other than 1 is only logged.
- ``load_ft_param`` -> ``load_param`` (``VAIQ/pytorch_binding/pytorch_nndct/quantization/torchquantizer.py@v2.5``
  l. 532-541 for the DPU target): in test mode, a missing ``param.pth`` is ``exit(2)``; a present one with
  ``fast_finetuned`` false in quant_info.json is ``exit(2)`` too, and with the key absent a KeyError.
- ``export_quant_config`` writes quant_info.json in either mode.
- ``QatProcessor(model, inputs, bitwidth, mix_bit=False, device=cuda)``
  (``VAIQ/pytorch_binding/pytorch_nndct/quantization/quant_aware_training.py@v2.5``): keeps ``inputs`` as given,
  and ``deployable_model(src_dir, used_for_xmodel=True)`` calls ``self._inputs.to(cpu)``, so inputs must be a
  tensor (a tuple is an AttributeError); ``bitwidth`` has no default; ``device`` is kept as given (so
  ``trainable_model`` moves the model there, CUDA or not); it writes a ``.qat`` scratch folder in the working
  directory; ``trainable_model`` refuses a module called twice per forward and replaced quantisable classes;
  ``to_deployable`` writes ``deployable.pth`` and keeps a test-mode processor;
  ``export_xmodel(output_dir, deploy_check=False)`` needs a processor (RuntimeError) with CPU parameters
  (ValueError).

``export_xmodel`` writes a copy of the real quantised xmodel data/xmodels/VoxelNet_int_vai30.xmodel.
"""

import json
import os
import shutil
import sys
from pathlib import Path

import torch
from torch import nn

__version__ = "2.5.0"  # pytorch_nndct/version.py of the 2.5 docker
CALLS = []
QUANT_INFO = "quant_info.json"
FT_PARAM = "param.pth"
DEPLOYABLE = "deployable.pth"
QAT_DIR = ".qat"
XMODEL_SOURCE = Path(__file__).resolve().parents[3] / "data" / "xmodels" / "VoxelNet_int_vai30.xmodel"
QUANTISABLE = (nn.Conv2d, nn.Linear, nn.ConvTranspose2d, nn.MaxPool2d, nn.AvgPool2d, nn.ReLU)


def record(name, **details):
    """Keep the call in CALLS, and as a JSON line with the process id in $FAKE_NNDCT_LOG when that is set."""
    CALLS.append((name, details))
    log = os.environ.get("FAKE_NNDCT_LOG")
    if log:
        with open(log, "a") as f:
            f.write(json.dumps({"call": name, "pid": os.getpid()}) + "\n")


def reset():
    del CALLS[:]


def names():
    """The recorded call names, in order."""
    return [name for name, _ in CALLS]


def screen(level, text):
    """NndctScreenLogger: a line on the screen, never an exception."""
    print("[VAIQ_{}]: {}".format(level, text), file=sys.stderr)


def check_args(module, input_args):
    if not isinstance(module, torch.nn.Module):
        raise TypeError("type of 'module' should be 'torch.nn.Module'.")
    if not isinstance(input_args, (tuple, list, torch.Tensor)):
        raise TypeError("type of input_args should be tuple/list/torch.Tensor.")


def effective_device(device):
    if device.type == "cuda" and not (torch.cuda.is_available() and "CUDA_HOME" in os.environ):
        screen("WARN", "CUDA is not available, change device to CPU")
        return torch.device("cpu")
    return device


def to_device(module, input_args, device):
    if isinstance(input_args, torch.Tensor):
        input_args = input_args.to(device)
    else:
        kind = type(input_args)
        input_args = kind(a.to(device) if isinstance(a, torch.Tensor) else a for a in input_args)
    return module.to(device), input_args


def as_tuple(input_args):
    return (input_args,) if isinstance(input_args, torch.Tensor) else tuple(input_args)


class Recorder(nn.Module):
    """Wraps the float module; records every forward with its batch size, mode and device. With ``device``, an
    input on another device is the TypeError the quantizer raises (torchquantizer.py@v2.5 l. 123-125)."""

    def __init__(self, module, label, device=None):
        super().__init__()
        self.module = module
        self.label = label
        self.device = device
        self.forwards = []

    def forward(self, *inputs):
        if self.device is not None and inputs[0].device.type != self.device.type:
            raise TypeError(
                "Device of quantizer is {}, device of model and data should match device of quantizer".format(
                    self.device.type
                )
            )
        self.forwards.append(
            {"batch": int(inputs[0].shape[0]), "training": self.training, "device": inputs[0].device.type}
        )
        record(self.label + ".forward", batch=int(inputs[0].shape[0]), training=self.training)
        return self.module(*inputs)


def write_xmodel(output_dir, module, forwards):
    """dump_xmodel: nothing without a forward pass (logged), a batch other than 1 logged; else the file."""
    if not forwards:
        screen("ERROR", "no forward pass of the quantized model: nothing to export")
        return None
    if forwards[-1]["batch"] != 1:
        screen("ERROR", "Batch size must be 1 when exporting xmodel.")
    path = Path(output_dir) / "{}_int.xmodel".format(type(module).__name__)
    path.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(str(XMODEL_SOURCE), str(path))
    return path


class Processor(object):
    """What TorchQuantProcessor does with its arguments (qproc/base.py@v2.5)."""

    def __init__(self, quant_mode, module, input_args, output_dir, device):
        check_args(module, input_args)
        self.device = effective_device(device)
        os.makedirs(str(output_dir), exist_ok=True)
        if quant_mode not in ("calib", "test"):
            screen(
                "ERROR", "quant_mode supported values are 'calib' and 'test'. Change it to 'calib' as calibration mode"
            )
            quant_mode = "calib"
        self.quant_mode = quant_mode
        self.output_dir = str(output_dir)
        self.info = {"fast_finetuned": False}
        if quant_mode == "test":
            path = os.path.join(self.output_dir, QUANT_INFO)
            if not os.path.isfile(path):
                screen("ERROR", "quantization result file does not exist. Please check calibration is done or not.")
                sys.exit(2)
            with open(path) as f:
                self.info = json.load(f)
        self.module, self.inputs = to_device(module, input_args, self.device)
        torch.jit.trace(self.module, as_tuple(self.inputs), check_trace=False)
        self.quant_model = Recorder(self.module, "quant_model", self.device)


def check_exact_classes(module):
    for name, sub in module.named_modules():
        for cls in QUANTISABLE:
            if isinstance(sub, cls) and type(sub) is not cls:
                raise ValueError(
                    "{} is a quantized operation, please re-implement your op as a nn.Module (Node: {})".format(
                        cls.__name__, name
                    )
                )


def check_single_use(module, inputs):
    counts = {}
    hooks = [
        sub.register_forward_hook(lambda m, i, o, key=name: counts.__setitem__(key, counts.get(key, 0) + 1))
        for name, sub in module.named_modules()
        if not list(sub.children())
    ]
    try:
        with torch.no_grad():
            module(*as_tuple(inputs))
    finally:
        for hook in hooks:
            hook.remove()
    reused = sorted(name for name, n in counts.items() if n > 1)
    if reused:
        raise ValueError(
            'Quantized module "{}" has been called multiple times in forward pass. If you want to '
            "share quantized parameters in multiple calls, call trainable_model with "
            '"allow_reused_module=True"'.format(reused[0])
        )


class QatProcessor(object):
    def __init__(self, model, inputs, bitwidth, mix_bit=False, device=torch.device("cuda")):
        if isinstance(model, nn.DataParallel):
            raise ValueError("DataParallel object is not allowed.")
        self._model = model
        self._inputs = inputs
        self._bitwidth = bitwidth
        self._device = device
        self._trainable_model = None
        self._module_map = None
        Processor("calib", model, inputs, QAT_DIR, device)  # the scratch folder, in the working directory
        record("QatProcessor", bitwidth=bitwidth, device=device.type, module=type(model).__name__)

    def trainable_model(self, calib_dir="", allow_reused_module=False):
        check_exact_classes(self._model)
        if not allow_reused_module:
            check_single_use(self._model, self._inputs)
        self._module_map = {}
        self._trainable_model = Recorder(self._model, "trainable_model").to(self._device)
        record("trainable_model", allow_reused_module=allow_reused_module)
        return self._trainable_model

    def to_deployable(self, trained_model, output_dir):
        if self._module_map is None:
            raise RuntimeError('Must call "trainable_model" first.')
        record("to_deployable", output_dir=str(output_dir))
        os.makedirs(os.path.join(str(output_dir), "test"), exist_ok=True)
        torch.save(self._model.state_dict(), os.path.join(str(output_dir), DEPLOYABLE))
        Path(output_dir, QUANT_INFO).write_text(json.dumps({"fast_finetuned": False}))
        self._qprocessor = Processor("test", self._model, self._inputs, output_dir, self._device)  # kept, as 2.5 does
        return self._qprocessor.quant_model

    def deployable_model(self, src_dir, used_for_xmodel=False):
        if used_for_xmodel:
            device = torch.device("cpu")
            inputs = self._inputs.to(device)
        else:
            device = self._device
            inputs = self._inputs
        state = torch.load(os.path.join(str(src_dir), DEPLOYABLE))
        self._model.load_state_dict(state)
        self._qprocessor = Processor("test", self._model, inputs, src_dir, device)
        self._qprocessor.quant_model.label = "deployable_model"
        record("deployable_model", src_dir=str(src_dir), used_for_xmodel=used_for_xmodel)
        return self._qprocessor.quant_model

    def export_xmodel(self, output_dir, deploy_check=False):
        if not hasattr(self, "_qprocessor"):
            raise RuntimeError('Must call "deployable_model" first.')
        if next(self._qprocessor.quant_model.parameters()).device != torch.device("cpu"):
            raise ValueError(
                "Xmodel can only be exported in cpu mode,use deployable_model(src_dir, "
                "used_for_xmodel=True) to get a cpu model."
            )
        record("export_xmodel", output_dir=str(output_dir), deploy_check=deploy_check)
        write_xmodel(output_dir, self._model, self._qprocessor.quant_model.forwards)


from .apis import Inspector, torch_quantizer  # noqa: E402,F401  (``from .apis import *`` in the real __init__)
