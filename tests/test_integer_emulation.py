"""The integer emulation: integer convolutions that give the DPU's codes exactly, where the float path cannot."""

import numpy as np
import pytest
from conftest import TUM, requires
from qdq_factory import ConvSpec, exact_conv, qdq_conv

pytest.importorskip("onnxruntime", reason="needs the host extras")

from superpoint_dpu.core.errors import BackendError, ModelError  # noqa: E402
from superpoint_dpu.runtime import integer_graph as ig  # noqa: E402
from superpoint_dpu.runtime.emulation import EmulationBackend, with_dpu_rounding  # noqa: E402

KINDS = [k for k in ("s8", "u8") if ig.probe_exact(k)] + ["exact"]


def _session(model):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def run_integer(spec: ConvSpec, codes: np.ndarray, weights: str) -> np.ndarray:
    graph = ig.integer_graph(qdq_conv(spec, *codes.shape[2:]), weights=weights)
    (out,) = _session(graph.model).run(None, {graph.input_name: (codes + 128).astype(np.uint8)})
    return out.astype(np.int64) - graph.output_zero["out"]


def run_float(spec: ConvSpec, codes: np.ndarray) -> np.ndarray:
    (out,) = _session(with_dpu_rounding(qdq_conv(spec, *codes.shape[2:]))).run(
        None, {"image": (codes * 2.0**-spec.fp_x).astype(np.float32)}
    )
    return np.rint(out.astype(np.float64) * 2.0**spec.fp_y).astype(np.int64)


def test_the_probe_finds_an_exact_kernel_and_the_choice_is_one_of_them():
    assert ig.probe_exact("u8"), "the u8u8 kernels' int32 sums and the shifted requantisation must be exact"
    assert ig.kernels() in KINDS


@pytest.mark.parametrize("weights", KINDS)
@pytest.mark.parametrize("relu", [True, False])
def test_every_fast_shift_rounds_ties_up_and_saturates_as_the_dpu(weights, relu):
    rng = np.random.default_rng(7)
    for shift in ig.FAST_SHIFTS:
        # one input channel, weight 1: the accumulator is the input code plus the aligned bias, so the biases put
        # the accumulators on every tie of the output range, next to it, and past both saturations
        fp_x, fp_w = 8, 7
        fp_y = fp_x + fp_w - shift
        bias = rng.integers(-128, 128, 64).astype(np.int8)
        spec = ConvSpec(np.ones((64, 1, 1, 1), np.int8), bias, fp_x, fp_w, fp_x + fp_w - min(shift, 7), fp_y, relu)
        codes = np.arange(-128, 128).reshape(1, 1, 16, 16)
        want = exact_conv(spec, codes)
        assert np.array_equal(run_integer(spec, codes, weights), want), (weights, shift)


@pytest.mark.parametrize("weights", KINDS)
def test_a_layer_past_2_24_matches_int64_where_float32_rounds(weights):
    """512 channels in two mirrored halves (same input codes, opposite weights): every sum is exactly the bias, but
    the running sum over the first half passes 2^24, where float32 drops bits, and comes back."""
    rng = np.random.default_rng(3)
    half, o = 256, 16
    positive = rng.integers(100, 128, (o, half, 3, 3))
    weight = np.concatenate([positive, -positive], axis=1).astype(np.int8)
    spec = ConvSpec(weight, rng.integers(-20, 20, o).astype(np.int8), 0, 0, 0, 0, relu=False)
    codes = np.tile(rng.integers(100, 128, (1, half, 8, 8)), (1, 2, 1, 1))
    running = np.cumsum(codes[0, :, 4, 4, None, None] * weight[0].astype(np.int64))
    assert np.abs(running).max() > 1.5 * 2**24  # the running sum at an interior pixel really passes 2^24
    want = exact_conv(spec, codes)
    assert np.array_equal(want, np.broadcast_to(spec.bias.reshape(1, o, 1, 1), want.shape))  # not saturated
    assert np.array_equal(run_integer(spec, codes, weights), want)
    assert not np.array_equal(run_float(spec, codes), want), "float32 accumulation was expected to round here"


def test_shifts_outside_the_fast_range_and_fine_biases():
    rng = np.random.default_rng(5)
    big = rng.integers(0, 128, (8, 512, 3, 3)).astype(np.int8), rng.integers(0, 128, (1, 512, 6, 6))
    small = rng.integers(-8, 8, (8, 512, 3, 3)).astype(np.int8), rng.integers(-8, 8, (1, 512, 6, 6))
    # shift 18 on accumulators past 2^24; a bias finer than the accumulator on weights that cannot be scaled to it;
    # the same on 4-bit weights, which can (fast, shift 8 + 1); shift 5 (fast, a control)
    wide = rng.integers(-128, 128, (8, 512, 3, 3)).astype(np.int8), small[1]
    cases = ((big, -15, 0, "exact"), (wide, -5, 4, "exact"), (small, -5, 4, "fast"), (small, -2, 0, "fast"))
    for (weight, codes), fp_y, fp_b, path in cases:
        spec = ConvSpec(weight, rng.integers(-128, 128, 8).astype(np.int8), 1, 2, fp_b, fp_y)
        want = exact_conv(spec, codes)
        assert (np.abs(want) < 127).mean() > 0.5 and want.any()  # most outputs keep the low bits of the sums
        graph = ig.integer_graph(qdq_conv(spec, 6, 6))
        assert [layer.path for layer in graph.layers] == [path]
        assert np.array_equal(run_integer(spec, codes, ig.kernels()), want)


def test_depthwise_and_bias_free_layers_are_exact():
    rng = np.random.default_rng(11)
    codes = rng.integers(-128, 128, (1, 16, 5, 7))
    depthwise = ConvSpec(rng.integers(-128, 128, (16, 1, 1, 1)).astype(np.int8), None, 7, 6, 0, 8, group=16)
    assert np.array_equal(run_integer(depthwise, codes, ig.kernels()), exact_conv(depthwise, codes))
    for weights in KINDS:
        assert np.array_equal(run_integer(depthwise, codes, weights), exact_conv(depthwise, codes))


def test_an_op_without_integer_form_is_refused_by_name():
    from onnx import helper

    spec = ConvSpec(np.ones((1, 1, 1, 1), np.int8), None, 0, 0, 0, 0)
    model = qdq_conv(spec, 4, 4)
    node = next(n for n in model.graph.node if n.op_type == "Conv")
    model.graph.node.insert(
        list(model.graph.node).index(node) + 1, helper.make_node("Sigmoid", ["y"], ["s"], name="sg")
    )
    next(n for n in model.graph.node if n.op_type == "QuantizeLinear" and n.input[0] == "y").input[0] = "s"
    with pytest.raises(ModelError, match=r"y: expected one QuantizeLinear after it, found \['Sigmoid'\].*float"):
        ig.integer_graph(model)
    side = qdq_conv(spec, 4, 4)
    side.graph.node.append(helper.make_node("Sigmoid", ["out"], ["unused"], name="sg"))
    with pytest.raises(ModelError, match="sg: Sigmoid has no integer emulation"):
        ig.integer_graph(side)


def test_integer_rounding_cannot_be_ties_to_even():
    with pytest.raises(BackendError, match="arithmetic='float'"):
        EmulationBackend("unused.onnx", rounding="onnxruntime")


@requires("onnxruntime", "quark")
def test_the_real_model_gives_the_float_paths_bytes_and_is_integer(int8_model):
    from superpoint_dpu.core.io import read_image
    from superpoint_dpu.runtime.preprocess import fit_to_size, preprocess, quantize_input

    integer = EmulationBackend(int8_model.model)
    floated = EmulationBackend(int8_model.model, arithmetic="float")
    assert integer.arithmetic == "integer" and {layer.path for layer in integer.layers} == {"fast"}
    assert len(integer.layers) == 22  # 8 convs + 8 affines of the encoder, 2 + 2 + 2 in the heads
    for path in TUM[:3]:
        image = preprocess(fit_to_size(read_image(path), *integer.fixed_size)[0]).image
        x = quantize_input(image, integer.input.fix_point)
        a, b = integer.run(x), floated.run(x)
        assert all(a[k].dtype == np.int8 and np.array_equal(a[k], b[k]) for k in ("semi", "desc"))
