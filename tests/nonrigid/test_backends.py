import numpy as np
import pytest
import torch

from nonrigid.deformations import IDWDeformation, IdentityDeformation, RigidDeformation
from nonrigid.errors import InputError
from nonrigid.io import load_4dmatch_npz
from nonrigid.registry import build_backend, build_matcher
from nonrigid.types import load_deformation
from tests.helpers import make_pair_npz


@pytest.fixture
def rigid_pair(tmp_path):
    return load_4dmatch_npz(make_pair_npz(tmp_path / "rigid.npz", n=400, amplitude=0.0, angle=0.4))


def test_rigid_backend_recovers_pose_from_gt_matches(rigid_pair):
    corr = build_matcher("gt").match(rigid_pair)
    deformation = build_backend("rigid").fit(rigid_pair, corr)
    rot, trans = rigid_pair.gt_rigid()
    assert torch.allclose(deformation.rot, rot, atol=1e-4)
    assert torch.allclose(deformation.trans, trans, atol=1e-4)


def test_rigid_backend_ransac_rejects_outliers(rigid_pair):
    corr = build_matcher("gt").match(rigid_pair)
    gen = torch.Generator().manual_seed(0)
    bad = torch.rand(len(corr), generator=gen) < 0.4
    tgt = corr.tgt_points.clone()
    tgt[bad] += torch.randn(int(bad.sum()), 3, generator=gen) * 0.5
    noisy = type(corr)(corr.src_idx, corr.tgt_idx, corr.src_points, tgt, corr.confidence)
    with_ransac = build_backend("rigid").fit(rigid_pair, noisy)
    without = build_backend("rigid", {"ransac": False}).fit(rigid_pair, noisy)
    rot, _ = rigid_pair.gt_rigid()
    err = lambda d: float((d.rot - rot).abs().max())  # noqa: E731
    assert err(with_ransac) < 1e-3 < err(without)


def test_rigid_backend_icp_without_correspondences(rigid_pair):
    deformation = build_backend("rigid", {"icp_iters": 100}).fit(rigid_pair, None)
    assert deformation.diagnostics["method"] == "icp"
    warped = deformation.warp(rigid_pair.src)
    before = float((rigid_pair.src + rigid_pair.gt_flow - rigid_pair.src).norm(dim=1).mean())
    after = float((warped - rigid_pair.src - rigid_pair.gt_flow).norm(dim=1).mean())
    assert after < 0.5 * before


def test_idw_backend_interpolates_and_needs_matches(tmp_path):
    pair = load_4dmatch_npz(make_pair_npz(tmp_path / "p.npz", n=400))
    corr = build_matcher("gt", {"max_matches": 400, "visible_only": False}).match(pair)
    deformation = build_backend("idw").fit(pair, corr)
    # with an anchor at every source point the interpolated flow is the ground truth there
    flow = deformation.warp(pair.src) - pair.src
    assert float((flow - pair.gt_flow).norm(dim=1).max()) < 1e-4
    with pytest.raises(InputError, match="interpolates correspondences"):
        build_backend("idw").fit(pair, None)


@pytest.mark.parametrize("deformation", [
    IdentityDeformation(),
    RigidDeformation(torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), torch.tensor([1.0, 2, 3])),
    IDWDeformation.from_anchors(torch.rand(20, 3), torch.rand(20, 3) * 0.1),
])
def test_deformations_save_and_load(tmp_path, deformation):
    deformation.diagnostics = {"note": "x", "values": np.arange(3)}
    path = tmp_path / "d.pt"
    deformation.save(path)
    loaded = load_deformation(path)
    pts = torch.rand(50, 3)
    assert type(loaded) is type(deformation)
    assert torch.allclose(loaded.warp(pts), deformation.warp(pts))
    assert loaded.diagnostics["values"] == [0, 1, 2]


def test_gt_matcher_visible_only_and_cap(tmp_path):
    pair = load_4dmatch_npz(make_pair_npz(tmp_path / "p.npz", n=400, visible=0.5))
    corr = build_matcher("gt", {"max_matches": 50}).match(pair)
    assert len(corr) == 50
    assert bool(pair.vis_mask[corr.src_idx].all())
    moved = pair.gt_warp(corr.src_points, pair.gt_s2t_flow[corr.src_idx])
    assert torch.allclose(moved, corr.tgt_points, atol=1e-6)
