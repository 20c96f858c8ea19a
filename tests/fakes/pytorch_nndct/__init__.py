"""A fake of vai_q_pytorch (``pytorch_nndct``, Vitis AI 2.5) for tests: it records every call in ``CALLS`` and
enforces the order and conditions the real one documents, so that code calling it in a wrong order fails.

Put it on sys.path only inside a test (``monkeypatch.syspath_prepend(tests/fakes)``). What it enforces:

* ``torch_quantizer(quant_mode, module, input_args, ...)``: quant_mode "calib" or "test"; the module must trace
  with torch.jit; a cuda device needs CUDA; "test" needs the ``quant_info.json`` the calib pass exported.
* calib: ``fast_finetune`` (before the calibration forwards) and ``export_quant_config`` (after at least one
  forward of ``quant_model``) only. test: ``load_ft_param`` (needs a fast-finetuned calib pass) and
  ``export_xmodel`` (after a forward with batch size 1) only.
* ``QatProcessor``: ``trainable_model`` refuses a module called twice per forward and subclasses of quantisable
  torch classes (the real one requires exact classes); ``to_deployable`` needs a forward in training mode
  (quantiser warm-up); ``export_xmodel`` needs ``deployable_model(dir, used_for_xmodel=True)`` and a forward with
  batch size 1 on the CPU.

``export_xmodel`` writes ``<output_dir>/<ModuleClassName>_int.xmodel``: a copy of the real quantised xmodel
tests/data/xmodels/VoxelNet_int_vai30.xmodel.
"""
import os
import shutil
from pathlib import Path

import torch
from torch import nn

CALLS = []
QUANT_INFO = "quant_info.json"
FT_PARAM = "fast_finetune_param.pth"
DEPLOYABLE = "deployable.pth"
XMODEL_SOURCE = Path(__file__).resolve().parents[2] / "data" / "xmodels" / "VoxelNet_int_vai30.xmodel"
QUANTISABLE = (nn.Conv2d, nn.Linear, nn.ConvTranspose2d, nn.MaxPool2d, nn.AvgPool2d, nn.ReLU)


def record(name, **details):
    CALLS.append((name, details))


def reset():
    del CALLS[:]


def names():
    """The recorded call names, in order."""
    return [name for name, _ in CALLS]


def check_device(device):
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("quantizer device is cuda but CUDA is not available")
    return device


def as_inputs(input_args):
    if isinstance(input_args, torch.Tensor):
        return (input_args,)
    if isinstance(input_args, (tuple, list)):
        return tuple(input_args)
    raise TypeError("type of input_args should be tuple/list/torch.Tensor.")


def batch_size(inputs):
    return int(inputs[0].shape[0])


class Recorder(nn.Module):
    """Wraps the float module; records every forward with its batch size, mode and device."""

    def __init__(self, module, label):
        super().__init__()
        self.module = module
        self.label = label
        self.forwards = []

    def forward(self, *inputs):
        self.forwards.append({"batch": batch_size(inputs), "training": self.training,
                              "device": inputs[0].device.type})
        record(self.label + ".forward", batch=batch_size(inputs), training=self.training)
        return self.module(*inputs)


def write_xmodel(output_dir, module):
    path = Path(output_dir) / "{}_int.xmodel".format(type(module).__name__)
    path.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(str(XMODEL_SOURCE), str(path))
    return path


def check_exact_classes(module):
    for name, sub in module.named_modules():
        for cls in QUANTISABLE:
            if isinstance(sub, cls) and type(sub) is not cls:
                raise ValueError("{} is a quantized operation, please re-implement your op as a nn.Module "
                                 "(Node: {} of class {})".format(cls.__name__, name, type(sub).__name__))


def check_single_use(module, inputs):
    counts = {}
    hooks = [sub.register_forward_hook(lambda m, i, o, key=name: counts.__setitem__(key, counts.get(key, 0) + 1))
             for name, sub in module.named_modules() if not list(sub.children())]
    try:
        with torch.no_grad():
            module(*inputs)
    finally:
        for hook in hooks:
            hook.remove()
    reused = sorted(name for name, n in counts.items() if n > 1)
    if reused:
        raise ValueError('Quantized module "{}" has been called multiple times in forward pass. If you want to '
                         'share quantized parameters in multiple calls, call trainable_model with '
                         '"allow_reused_module=True"'.format(reused[0]))


class QatProcessor(object):
    def __init__(self, model, inputs, bitwidth, mix_bit=False, device=torch.device("cuda")):
        if isinstance(model, nn.DataParallel):
            raise ValueError("DataParallel object is not allowed.")
        self._device = check_device(device)
        self._model = model
        self._inputs = as_inputs(inputs)
        self._trainable = None
        self._deployable = None
        self._deployable_cpu = False
        torch.jit.trace(model, self._inputs, check_trace=False)
        record("QatProcessor", bitwidth=bitwidth, device=self._device.type, module=type(model).__name__)

    def trainable_model(self, calib_dir="", allow_reused_module=False):
        check_exact_classes(self._model)
        if not allow_reused_module:
            check_single_use(self._model, self._inputs)
        self._trainable = Recorder(self._model, "trainable_model").to(self._device)
        record("trainable_model", allow_reused_module=allow_reused_module)
        return self._trainable

    def to_deployable(self, trained_model, output_dir):
        if self._trainable is None:
            raise RuntimeError('Must call "trainable_model" first.')
        if not any(f["training"] for f in self._trainable.forwards):
            raise RuntimeError("Attempt to export quant info of a untrained quantizer")
        record("to_deployable", output_dir=str(output_dir))
        os.makedirs(str(output_dir), exist_ok=True)
        torch.save(self._model.state_dict(), os.path.join(str(output_dir), DEPLOYABLE))
        Path(output_dir, QUANT_INFO).write_text("{}")
        return Recorder(self._model, "to_deployable_model")

    def deployable_model(self, src_dir, used_for_xmodel=False):
        path = os.path.join(str(src_dir), DEPLOYABLE)
        if not os.path.isfile(path):
            raise FileNotFoundError(path)
        record("deployable_model", src_dir=str(src_dir), used_for_xmodel=used_for_xmodel)
        self._deployable_cpu = used_for_xmodel
        model = self._model.to(torch.device("cpu")) if used_for_xmodel else self._model
        self._deployable = Recorder(model, "deployable_model").eval()
        return self._deployable

    def export_xmodel(self, output_dir="quantize_result", deploy_check=False):
        if self._deployable is None:
            raise RuntimeError('Must call "deployable_model" first.')
        if not self._deployable_cpu:
            raise ValueError("Xmodel can only be exported in cpu mode,use deployable_model(src_dir, "
                             "used_for_xmodel=True) to get a cpu model.")
        ok = [f for f in self._deployable.forwards if f["batch"] == 1 and f["device"] == "cpu"]
        if not ok:
            raise RuntimeError("Must forward deployable model at least 1 iteration with batch_size=1 on the CPU")
        record("export_xmodel", output_dir=str(output_dir), deploy_check=deploy_check)
        write_xmodel(output_dir, self._model)
