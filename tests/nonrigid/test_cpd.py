"""The ``cpd`` back-end: pycpd's non-rigid CPD wrapped as a saved, reloadable Deformation."""

import json
import sys

import numpy as np
import pytest
import torch

from nonrigid.cli import main
from nonrigid.cpd import CPDBackend, CPDConfig, CPDDeformation, cpd_normalisation, gaussian_kernel, register_cpd
from nonrigid.errors import InputError
from nonrigid.registry import BACKEND_GROUP, available, build_backend
from nonrigid.types import Correspondences, PointCloudPair, load_deformation
from tests.helpers import make_pair_npz, sphere_points

pycpd = pytest.importorskip("pycpd")


def _max_rel(a: torch.Tensor, b: torch.Tensor) -> tuple[float, int]:
    """Largest |a - b| relative to the largest |b|, and the row where it is."""
    diff = (a - b).norm(dim=1)
    return float(diff.max() / b.norm(dim=1).max()), int(diff.argmax())


def _bar(n: int, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy(np.c_[rng.uniform(-1, 1, n), rng.uniform(-0.2, 0.2, n), rng.uniform(-0.1, 0.1, n)])


def test_identity_pair_gives_identity_warp():
    src = torch.from_numpy(sphere_points(500, np.random.default_rng(1))).float()
    deformation = CPDBackend({}, device=torch.device("cpu"), seed=0).fit(PointCloudPair(src, src.clone()))
    radius = float((src - src.mean(0)).norm(dim=1).max())
    warped = deformation.warp(src)
    assert warped.dtype == torch.float32 and warped.shape == src.shape
    displacement = float((warped - src).norm(dim=1).max())
    assert displacement < 1e-3 * radius, f"largest displacement {displacement:.3g} vs radius {radius:.3g}"


def test_warp_of_basis_matches_pycpd_twin():
    """Independent twin: normalise by hand, call pycpd directly, compare with our warp."""
    src = _bar(150, 2)
    tgt = _bar(140, 3)
    tgt[:, 2] += 0.2 * tgt[:, 0] ** 2
    tgt += torch.tensor([0.05, 0.0, -0.03], dtype=tgt.dtype)
    cfg = CPDConfig(max_iterations=30, prealign="none")
    fit = register_cpd(src, tgt, cfg)

    centre = src.mean(0)
    scale = float(((src - centre) ** 2).sum(1).mean().sqrt())
    reg = pycpd.DeformableRegistration(X=((tgt - centre) / scale).numpy(), Y=((src - centre) / scale).numpy(),
                                       alpha=cfg.lam, beta=cfg.beta, w=cfg.w, max_iterations=cfg.max_iterations,
                                       tolerance=cfg.tolerance)
    twin_ty, (twin_g, _) = reg.register()
    twin_warped = torch.from_numpy(twin_ty) * scale + centre

    rel, row = _max_rel(fit.deformation.warp(src), twin_warped)
    assert rel < 1e-6, f"warp vs pycpd TY: relative error {rel:.3g} at point {row}"
    rel, row = _max_rel(fit.transformed_basis * scale + centre, twin_warped)
    assert rel < 1e-12, f"returned TY differs from the twin's at point {row}"
    assert fit.iterations == reg.iteration and fit.sigma2 == pytest.approx(reg.sigma2, rel=1e-9)
    kernel = gaussian_kernel(fit.deformation.basis, fit.deformation.basis, cfg.beta)
    assert torch.allclose(kernel, torch.from_numpy(twin_g), rtol=0, atol=1e-12)


def test_chunked_warp_equals_one_piece_and_keeps_dtype():
    fit = register_cpd(_bar(80, 4), _bar(80, 5) * 1.1, CPDConfig(max_iterations=10))
    deformation = fit.deformation
    points = _bar(257, 6).float()
    whole = deformation.warp(points)
    deformation.chunk_elements = 80 * 7  # 7 rows per chunk, last chunk partial
    chunked = deformation.warp(points)
    assert chunked.dtype == torch.float32
    assert torch.equal(whole, chunked)
    assert deformation.warp(points[:0]).shape == (0, 3)
    with pytest.raises(ValueError, match=r"\(P, 3\), got \(5, 2\)"):
        deformation.warp(points[:5, :2])


def test_smooth_bend_is_recovered():
    src = _bar(500, 7)
    moved = src.clone()
    moved[:, 2] += 0.3 * src[:, 0] ** 2  # a bend along the bar
    moved[:, 1] += 0.1 * torch.sin(2.0 * src[:, 0])
    tgt = moved[torch.randperm(500, generator=torch.Generator().manual_seed(0))]
    deformation = CPDBackend({}, device=torch.device("cpu"), seed=0).fit(PointCloudPair(src, tgt))
    before = float((src - moved).norm(dim=1).mean())
    after = float((deformation.warp(src) - moved).norm(dim=1).mean())
    assert after < 0.3 * before, f"mean error {after:.4f} after vs {before:.4f} before"



def test_rigid_prealignment_recovers_a_large_view_change():
    """A bent bar seen after a 60° turn and a shift of one bar length: the non-rigid model alone (no rigid
    part) cannot follow it; rigid CPD first, then non-rigid CPD, can. The composed warp of the basis is
    pycpd's rigid-then-deformable result by hand (the twin)."""
    from scipy.spatial.transform import Rotation

    src = _bar(400, 11)
    bent = src.clone()
    bent[:, 2] += 0.3 * src[:, 0] ** 2
    rot = torch.from_numpy(Rotation.from_euler("z", 60, degrees=True).as_matrix())
    moved = bent @ rot.T + torch.tensor([1.0, 0.5, 0.0], dtype=src.dtype)
    tgt = moved[torch.randperm(400, generator=torch.Generator().manual_seed(1))]
    before = float((src - moved).norm(dim=1).mean())
    errors = {}
    for mode in ("rigid", "none"):
        deformation = CPDBackend({"prealign": mode}, device=torch.device("cpu"), seed=0).fit(PointCloudPair(src, tgt))
        errors[mode] = float((deformation.warp(src) - moved).norm(dim=1).mean())
        assert deformation.diagnostics["prealign"] == mode
    assert errors["rigid"] < 0.1 * before, errors
    assert errors["rigid"] < 0.5 * errors["none"], errors

    cfg = CPDConfig(max_iterations=20)
    fit = register_cpd(src, tgt, cfg)
    centre, scale = cpd_normalisation(src)
    rigid = pycpd.RigidRegistration(X=((tgt - centre) / scale).numpy(), Y=((src - centre) / scale).numpy(), w=cfg.w,
                                    max_iterations=cfg.rigid_iterations, tolerance=cfg.tolerance)
    aligned, _ = rigid.register()
    reg = pycpd.DeformableRegistration(X=((tgt - centre) / scale).numpy(), Y=aligned, alpha=cfg.lam, beta=cfg.beta,
                                       w=cfg.w, max_iterations=cfg.max_iterations, tolerance=cfg.tolerance)
    twin, _ = reg.register()
    rel, row = _max_rel(fit.deformation.warp(src), torch.from_numpy(twin) * scale + centre)
    assert rel < 1e-6, f"rigid+deformable warp vs the pycpd twin: relative error {rel:.3g} at point {row}"


def _fish(testdata):
    folder = testdata / "cpd_fish_bunny"
    src, tgt = (np.loadtxt(folder / f"fish_{side}.txt") for side in ("source", "target"))  # (91, 2) each
    pad = lambda xy: torch.from_numpy(np.c_[xy, np.zeros(len(xy))])  # noqa: E731 - the fish is planar
    return pad(src), pad(tgt)


def test_real_cpd_fish_is_recovered(testdata):
    src, tgt = _fish(testdata)  # index-aligned ground truth: point i <-> point i
    deformation = CPDBackend({}, device=torch.device("cpu"), seed=0).fit(PointCloudPair(src, tgt))
    before = float((src - tgt).norm(dim=1).mean())
    after = float((deformation.warp(src) - tgt).norm(dim=1).mean())
    assert after < 0.2 * before, f"fish: mean distance to truth {after:.4f} after vs {before:.4f} before"
    assert deformation.diagnostics["num_src_fitted"] == 91 and deformation.diagnostics["converged"]


def test_save_load_round_trip_without_refit(tmp_path, monkeypatch):
    src, tgt = _bar(120, 8), _bar(120, 9) * 0.9
    corr = Correspondences.empty(src)
    deformation = CPDBackend({"samples": 60, "max_iterations": 15}, device=torch.device("cpu"), seed=3).fit(
        PointCloudPair(src, tgt), corr)
    diag = deformation.diagnostics
    assert diag["num_src_fitted"] == 60 and diag["num_tgt_fitted"] == 60 and diag["ignored_correspondences"] == 0
    assert set(diag) >= {"iterations", "sigma2", "seconds"}
    deformation.save(tmp_path / "d.pt")
    monkeypatch.setitem(sys.modules, "pycpd", None)  # loading must not need pycpd
    loaded = load_deformation(tmp_path / "d.pt")
    assert isinstance(loaded, CPDDeformation) and loaded.basis.shape == (60, 3)
    points = _bar(300, 10)
    assert torch.equal(loaded.warp(points), deformation.warp(points))
    assert loaded.diagnostics["iterations"] == diag["iterations"]


def test_same_seed_same_fit_other_seed_other_subsample():
    pair = PointCloudPair(_bar(200, 11), _bar(200, 12))
    fits = [CPDBackend({"samples": 50, "max_iterations": 5}, device=torch.device("cpu"), seed=s).fit(pair)
            for s in (1, 1, 2)]
    assert torch.equal(fits[0].basis, fits[1].basis) and torch.equal(fits[0].weights, fits[1].weights)
    assert not torch.equal(fits[0].basis, fits[2].basis)


def test_normalisation_is_the_source_frame():
    src = _bar(50, 13) * 3.0 + 5.0
    centre, scale = cpd_normalisation(src)
    normalised = (src - centre) / scale
    assert torch.allclose(normalised.mean(0), torch.zeros(3, dtype=src.dtype), atol=1e-12)
    assert float(normalised.square().sum(1).mean()) == pytest.approx(1.0, rel=1e-12)


def test_registry_options_and_missing_pycpd(monkeypatch):
    assert "cpd" in available(BACKEND_GROUP)
    assert isinstance(build_backend("cpd", {"samples": 10}), CPDBackend)
    with pytest.raises(InputError, match="unknown option.*bogus"):
        build_backend("cpd", {"bogus": 1})
    with pytest.raises(InputError, match="backend.w"):
        build_backend("cpd", {"w": 1.0})
    with pytest.raises(InputError, match="backend.beta"):
        build_backend("cpd", {"beta": 0.0})
    monkeypatch.setitem(sys.modules, "pycpd", None)  # makes `import pycpd` raise ImportError
    pair = PointCloudPair(_bar(10, 14), _bar(10, 15))
    with pytest.raises(InputError, match="pip install pycpd"):
        build_backend("cpd", {}).fit(pair, None)


def test_cli_run_end_to_end(tmp_path):
    pair = make_pair_npz(tmp_path / "pair.npz", n=400)
    out = tmp_path / "out"
    code = main(["run", "--pair", str(pair), "--matcher", "none", "--backend", "cpd", "--out", str(out),
                 "--set", "backend.samples=300", "--set", "backend.max_iterations=20", "--quiet"])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert np.isfinite(metrics["EPE"])
    assert isinstance(load_deformation(out / "deformation.pt"), CPDDeformation)
