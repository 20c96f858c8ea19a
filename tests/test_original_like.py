"""The bench's baseline (evaluation/original_like.py) finds the same keypoints as ps, and --original loads a file."""

import numpy as np
import pytest

from superpoint_dpu.core.contract import PostprocessConfig
from superpoint_dpu.core.errors import ConfigError
from superpoint_dpu.evaluation import original_like as ol
from superpoint_dpu.runtime.descriptors import sample_descriptors
from superpoint_dpu.runtime.postprocess import postprocess


def test_the_original_choices_give_ps_keypoints_on_real_heads(real_outputs):
    for out in real_outputs:
        kp, scores, desc = ol.original_like(ol.chw(out["semi"][0]), ol.chw(out["desc"][0], normalise=True))
        ours = postprocess(out, {}, PostprocessConfig(max_keypoints=None))
        assert len(kp) > 50 and {tuple(p) for p in kp.tolist()} == {tuple(p) for p in ours.keypoints.tolist()}
        np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
        order = np.lexsort(ours.keypoints.T[::-1])
        theirs = np.lexsort(kp.T[::-1])
        np.testing.assert_allclose(scores[theirs], ours.scores[order], rtol=1e-4)  # the original adds 1e-5
        # the original samples at coarse coordinate (x - 4) / 8 (grid_sample's mapping of x / (W / 2) - 1), ours
        # at the cell centres' (x - 3.5) / 8: the same sampler half a pixel apart
        shifted = sample_descriptors(out["desc"][0], ours.keypoints[order] - 0.5)
        np.testing.assert_allclose(desc[theirs], shifted, atol=1e-5)


def test_numpy_bilinear_equals_grid_sample_where_torch_is_there(real_outputs):
    torch = pytest.importorskip("torch")
    coarse = ol.chw(real_outputs[2]["desc"][0])
    height, width = coarse.shape[1] * 8, coarse.shape[2] * 8
    xy = np.random.default_rng(0).uniform(0, [width, height], (40, 2)).T
    grid = torch.from_numpy(np.stack([xy[0] / (width / 2) - 1, xy[1] / (height / 2) - 1], 1)).float()[None, None]
    ref = torch.nn.functional.grid_sample(torch.from_numpy(coarse)[None], grid, align_corners=False)[0, :, 0].numpy()
    np.testing.assert_allclose(ol._bilinear(coarse, xy, height, width), ref, atol=1e-5)


def test_load_original_takes_a_frontend_and_refuses_other_files(tmp_path, real_outputs):
    pytest.importorskip("torch")
    demo = tmp_path / "demo_superpoint.py"
    demo.write_text(
        "class SuperPointFrontend:\n"
        "    def run(self, img):\n"
        "        semi, desc = self.net.forward(img)\n"
        "        return semi.numpy()[0, :3].reshape(3, -1), desc.numpy()[0].reshape(256, -1), None\n"
    )
    pts, desc = ol.load_original(demo, real_outputs[0]["semi"][0], real_outputs[0]["desc"][0])()
    assert pts.shape[0] == 3 and desc.shape[0] == 256
    other = tmp_path / "other.py"
    other.write_text("x = 1\n")
    with pytest.raises(ConfigError, match="is not MagicLeap's demo_superpoint.py"):
        ol.load_original(other, real_outputs[0]["semi"][0], real_outputs[0]["desc"][0])
