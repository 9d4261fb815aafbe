"""DiffPCR model: training objective, DDIM sampling, correspondence extraction against a brute-force twin,
checkpoints (save → load → identical outputs, bad files → InputError), presets in YAML, and the overfitting
check that the pieces learn together."""

from __future__ import annotations

from pathlib import Path

import dataclasses
import pytest
import torch
import yaml

from diffpcr.config import DiffPCRConfig, from_dict, presets, to_dict, with_compat_official
from diffpcr.data import FourDMatchPairs, collate
from diffpcr.gt import coarse_gt_matrix
from diffpcr.model import (DiffPCR, architecture_differences, extract_correspondences, load_checkpoint, load_model,
                           match_pair, needs_find_unused_parameters, save_checkpoint)
from nonrigid.errors import InputError
from tests.helpers import make_pair_npz, pair_folder, tiny_config, tiny_model

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return pair_folder(tmp_path_factory.mktemp("pairs"), count=2)


def batch_of(folder: Path, cfg: DiffPCRConfig, augment: bool = False):
    ds = FourDMatchPairs(folder, cfg, augment=augment)
    return collate([ds[i] for i in range(len(ds))], cfg.backbone), ds


# --------------------------------------------------------------------------------------------------- training


def test_training_step_returns_finite_losses_and_every_parameter_gets_a_gradient(folder):
    cfg = tiny_config()
    model = tiny_model(cfg)
    batch, _ = batch_of(folder, cfg)
    out = model.training_step(batch, torch.Generator().manual_seed(0))
    assert set(out) == {"loss", "matching", "warping", "simple", "recall", "num_gt"}
    assert all(torch.isfinite(v) for v in out.values())
    assert float(out["num_gt"]) > 20  # E⁰ has real matches on these pairs
    lc = cfg.loss
    expect = lc.matching_weight * out["matching"] + lc.warp_weight * out["warping"] + lc.simple_weight * out["simple"]
    assert torch.allclose(out["loss"].detach(), expect)
    out["loss"].backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None]
    # DDP's find_unused_parameters is off exactly when every parameter is reached
    assert missing == [] and not needs_find_unused_parameters(cfg)


def test_compat_config_leaves_parameters_unused_and_asks_ddp_to_find_them(folder):
    cfg = with_compat_official(tiny_config())
    model = tiny_model(cfg)
    batch, _ = batch_of(folder, cfg)
    model.training_step(batch, torch.Generator().manual_seed(0))["loss"].backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None]
    assert any("tgt_proj" in name for name in missing)  # W_Q is unused with the official shared W_P
    assert needs_find_unused_parameters(cfg)


def test_gt_targets_equal_coarse_gt_matrix_and_generator_fixes_the_noise(folder):
    cfg = tiny_config()
    model = tiny_model(cfg)
    batch, _ = batch_of(folder, cfg)
    with torch.no_grad():
        coarse = model.encode(batch.kp)
        e0, warped = model.gt_targets(coarse, batch)
        ref = coarse_gt_matrix(coarse.src_points, coarse.tgt_points, coarse.src_mask, coarse.tgt_mask,
                               batch.dense_src, batch.s2t_flow, batch.rot, batch.trans,
                               radius=cfg.loss.gt_match_radius)
        assert torch.equal(e0, ref)
        a = model.training_step(batch, torch.Generator().manual_seed(3))
        b = model.training_step(batch, torch.Generator().manual_seed(3))
        c = model.training_step(batch, torch.Generator().manual_seed(4))
    assert torch.equal(a["loss"], b["loss"]) and not torch.equal(a["simple"], c["simple"])


def test_training_step_rejects_other_inputs():
    with pytest.raises(ValueError, match="TrainBatch"):
        tiny_model().training_step({"src": torch.zeros(3, 3)})


@pytest.mark.parametrize("name", ["paper", "small"])
def test_every_preset_runs_two_training_steps_and_a_two_step_sampling(tmp_path, name):
    cfg = presets()[name]
    cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, neighbour_limits=[10, 12, 16, 20]))
    folder = pair_folder(tmp_path, count=2, n=200)
    torch.manual_seed(0)
    model = DiffPCR(cfg)
    batch, ds = batch_of(folder, cfg, augment=True)
    opt = torch.optim.SGD(model.parameters(), lr=cfg.train.lr, momentum=cfg.train.momentum)
    for step in range(2):
        out = model.training_step(batch, torch.Generator().manual_seed(step))
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        assert torch.isfinite(out["loss"])
    model.eval()
    with torch.no_grad():
        coarse = model.encode(collate([ds[0]], cfg.backbone).kp)
        res = model.sample(coarse, steps=2, generator=torch.Generator().manual_seed(0))
    assert res.steps == 2 and res.matrix.shape == (1, coarse.src_points.shape[1], coarse.tgt_points.shape[1])
    assert torch.isfinite(res.matrix).all() and res.matrix.min() >= 0 and res.matrix.max() <= 1 + 1e-5


# --------------------------------------------------------------------------------------------------- sampling


@pytest.fixture(scope="module")
def coarse_and_model(folder):
    cfg = tiny_config()
    model = tiny_model(cfg).eval()
    batch, _ = batch_of(folder, cfg)
    with torch.no_grad():
        coarse = model.encode(batch.kp)
    return coarse, model


def test_zero_steps_is_the_lepard_matrix(coarse_and_model):
    coarse, model = coarse_and_model
    with torch.no_grad():
        res = model.sample(coarse, steps=0, return_trajectory=True)
        ref = model.lepard(coarse).matrix
    assert res.steps == 0 and torch.equal(res.matrix, ref) and torch.equal(res.initial.matrix, ref)
    assert len(res.trajectory) == 1


def test_backbone_init_starts_the_chain_at_the_lepard_matrix(coarse_and_model, monkeypatch):
    coarse, model = coarse_and_model
    seen = []
    original = model.denoiser.forward

    def spy(e_t, t, c):
        seen.append((e_t.clone(), t.clone()))
        return original(e_t, t, c)

    monkeypatch.setattr(model.denoiser, "forward", spy)
    with torch.no_grad():
        res = model.sample(coarse, steps=3, init="backbone")
        lepard = model.lepard(coarse).matrix
    assert len(seen) == 3
    assert torch.equal(seen[0][0], lepard)  # E^T = the Lepard matrix (docs/DIFFPCR.md §R12 #3)
    assert seen[0][1].tolist() == [999, 999] and seen[-1][1].tolist() == [333, 333]
    assert torch.equal(res.initial.matrix, lepard)


def test_gaussian_sampling_is_seeded_deterministic_and_returns_the_last_e0_hat(coarse_and_model):
    coarse, model = coarse_and_model
    with torch.no_grad():
        a = model.sample(coarse, steps=4, generator=torch.Generator().manual_seed(1), return_trajectory=True)
        b = model.sample(coarse, steps=4, generator=torch.Generator().manual_seed(1))
        c = model.sample(coarse, steps=4, generator=torch.Generator().manual_seed(2))
    assert torch.equal(a.matrix, b.matrix) and not torch.equal(a.matrix, c.matrix)
    assert a.initial is None and len(a.trajectory) == 4 and torch.equal(a.trajectory[-1], a.matrix)
    valid = coarse.src_mask[:, :, None] & coarse.tgt_mask[:, None, :]
    assert torch.all(a.matrix[~valid] == 0)
    rows = a.matrix.sum(2)[coarse.src_mask]
    assert rows.max() <= 1 + 1e-4  # Sinkhorn rows with a dustbin: mass ≤ 1


def test_sample_rejects_bad_arguments(coarse_and_model):
    coarse, model = coarse_and_model
    for kwargs, match in (({"steps": -1}, "steps"), ({"init": "zeros"}, "init"), ({"eta": 1.5}, "eta")):
        with pytest.raises(ValueError, match=match):
            model.sample(coarse, **kwargs)


def test_compat_sampler_returns_sigmoid_of_the_final_state(coarse_and_model):
    coarse, model = coarse_and_model
    from diffpcr.diffusion import ddim_sample

    cfg = with_compat_official(tiny_config())
    compat = tiny_model(cfg).eval()  # the official denoiser has no timestep MLP
    with torch.no_grad():
        res = compat.sample(coarse, steps=2, generator=torch.Generator().manual_seed(0))
        gen = torch.Generator().manual_seed(0)  # draws E^T first, then the σz terms (η = 1, also at the last step)
        e_init = torch.randn(res.matrix.shape, generator=gen)
        ref = ddim_sample(lambda e, t: compat.denoiser(e, t, coarse).e0_hat, e_init, 2, cfg.sampler.eta,
                          compat.schedule, gen, noise_at_last=True)
    valid = coarse.src_mask[:, :, None] & coarse.tgt_mask[:, None, :]
    assert cfg.sampler.eta == 1.0
    assert torch.allclose(res.matrix[valid], torch.sigmoid(ref.state)[valid])
    assert not torch.allclose(res.matrix[valid], ref.e0_hat[valid])


# --------------------------------------------------------------------------------------------- correspondences


def brute_force_matches(matrix, threshold, mutual):
    n, m = matrix.shape
    out = []
    for i in range(n):
        for j in range(m):
            v = float(matrix[i, j])
            if v <= threshold:
                continue
            if mutual and (v < float(matrix[i].max()) or v < float(matrix[:, j].max())):
                continue
            out.append((i, j))
    return out


@pytest.mark.parametrize("mutual", [True, False])
def test_extract_correspondences_matches_a_brute_force_twin(mutual):
    gen = torch.Generator().manual_seed(0)
    n, m = 17, 13
    matrix = torch.rand(n, m, generator=gen, dtype=torch.float64) ** 3
    src_nodes = torch.rand(n, 3, generator=gen, dtype=torch.float64)
    tgt_nodes = torch.rand(m, 3, generator=gen, dtype=torch.float64)
    src_cloud = torch.rand(200, 3, generator=gen, dtype=torch.float64)
    tgt_cloud = torch.rand(150, 3, generator=gen, dtype=torch.float64)
    corr = extract_correspondences(matrix, src_nodes, tgt_nodes, src_cloud, tgt_cloud, 0.2, mutual, {"x": 1})
    pairs = brute_force_matches(matrix, 0.2, mutual)
    assert len(pairs) > 0 and len(corr) == len(pairs)
    got = list(zip(
        [int(torch.nonzero((src_nodes == p).all(1))[0]) for p in corr.src_points],
        [int(torch.nonzero((tgt_nodes == q).all(1))[0]) for q in corr.tgt_points],
    ))
    assert got == pairs
    for k, (i, j) in enumerate(pairs):
        assert float(corr.confidence[k]) == float(matrix[i, j])
        assert int(corr.src_idx[k]) == int(((src_cloud - src_nodes[i]) ** 2).sum(1).argmin())
        assert int(corr.tgt_idx[k]) == int(((tgt_cloud - tgt_nodes[j]) ** 2).sum(1).argmin())
    assert corr.meta == {"x": 1} and corr.src_points.dtype == torch.float64


def test_extract_correspondences_empty_and_bad_shapes():
    z = torch.zeros(4, 5)
    corr = extract_correspondences(z, torch.rand(4, 3), torch.rand(5, 3), torch.rand(9, 3), torch.rand(9, 3))
    assert len(corr) == 0 and corr.src_idx.dtype == torch.long
    with pytest.raises(ValueError, match=r"\(4, 5\)"):
        extract_correspondences(z, torch.rand(5, 3), torch.rand(5, 3), torch.rand(9, 3), torch.rand(9, 3))


def test_match_pair_is_deterministic_and_indexes_the_input_points(folder):
    from nonrigid.io import load_4dmatch_npz

    model = tiny_model()
    path = sorted(folder.rglob("*.npz"))[0]
    pair = load_4dmatch_npz(path)
    a = match_pair(model, pair, steps=2, threshold=0.0, seed=5)
    b = match_pair(model, pair, steps=2, threshold=0.0, seed=5)
    assert len(a) > 0 and torch.equal(a.src_idx, b.src_idx) and torch.equal(a.confidence, b.confidence)
    assert int(a.src_idx.max()) < pair.src.shape[0] and int(a.tgt_idx.max()) < pair.tgt.shape[0]
    assert a.meta["steps"] == 2 and a.meta["init"] == "gaussian" and a.meta["eta"] == 0.0
    assert set(a.meta["num_superpoints"]) == {"src", "tgt"} and a.meta["threshold"] == 0.0
    capped = match_pair(model, pair, steps=1, threshold=0.0, max_points=200, seed=5)
    assert capped.meta["num_superpoints"]["src"] < a.meta["num_superpoints"]["src"]
    assert int(capped.src_idx.max()) < pair.src.shape[0]  # indices still refer to the full input


# ---------------------------------------------------------------------------------------------------- checkpoints


def test_checkpoint_roundtrip_gives_identical_outputs(tmp_path, coarse_and_model):
    coarse, model = coarse_and_model
    path = save_checkpoint(tmp_path / "ckpt.pt", model, step=7, note="plain")
    payload = torch.load(path, weights_only=True)  # tensors and plain values only
    assert payload["step"] == 7 and payload["config"] == to_dict(model.cfg)
    assert payload["neighbour_limits"] == model.cfg.backbone.neighbour_limits
    loaded = load_model(path, "cpu")
    assert not loaded.training and to_dict(loaded.cfg) == to_dict(model.cfg)
    with torch.no_grad():
        a = model.sample(coarse, steps=2, generator=torch.Generator().manual_seed(0))
        b = loaded.sample(coarse, steps=2, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a.matrix, b.matrix)
    ckpt = load_checkpoint(path, preset="small", model=loaded)
    assert ckpt.payload["note"] == "plain"


def test_checkpoint_refuses_objects_that_weights_only_cannot_read(tmp_path):
    with pytest.raises(TypeError, match="extra"):
        save_checkpoint(tmp_path / "x.pt", tiny_model(), extra=object())


def test_bad_checkpoints_raise_input_error(tmp_path):
    model = tiny_model()
    with pytest.raises(InputError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a zip file at all")
    with pytest.raises(InputError, match="not a readable checkpoint"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(InputError, match="not a Diff-PCR checkpoint"):
        load_checkpoint(other)
    pickled = tmp_path / "pickled.pt"
    torch.save({"format": "diffpcr-checkpoint", "thing": Path("x")}, pickled)  # needs full unpickling
    with pytest.raises(InputError, match="not a readable checkpoint"):
        load_checkpoint(pickled)
    path = save_checkpoint(tmp_path / "ok.pt", model)
    with pytest.raises(InputError, match="preset 'small'.*'paper' was requested"):
        load_checkpoint(path, preset="paper")
    bigger = DiffPCR(tiny_config(denoiser={"n_layers": 4}))
    with pytest.raises(InputError, match="denoiser.n_layers: 2 != 4"):
        load_checkpoint(path, model=bigger)
    with pytest.raises(InputError, match="preset"):
        load_model(path, preset="paper")


def test_architecture_differences_ignore_preprocessing_caps_and_sampler():
    a, b = tiny_config(), tiny_config(limits=(1, 2, 3, 4), sampler={"steps": 3})
    b = dataclasses.replace(b, backbone=dataclasses.replace(b.backbone, max_points=10))
    assert architecture_differences(a, b) == []
    c = tiny_config(backbone={"first_subsampling_dl": 0.01})
    assert architecture_differences(a, c) == ["backbone.first_subsampling_dl: 0.02 != 0.01"]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_checkpoint_loads_onto_cuda(tmp_path):  # pragma: no cover - CPU CI
    path = save_checkpoint(tmp_path / "c.pt", tiny_model())
    model = load_model(path, "cuda")
    assert model.device.type == "cuda"


# -------------------------------------------------------------------------------------------------------- presets


@pytest.mark.parametrize("name", ["paper", "small"])
def test_preset_yaml_mirrors_the_code_preset(name):
    path = REPO / "configs" / "diffpcr" / f"{name}.yaml"
    values = yaml.safe_load(path.read_text())
    assert values == to_dict(presets()[name])  # every field written out, equal to the code
    assert to_dict(from_dict(values)) == to_dict(presets()[name])


# ---------------------------------------------------------------------------------------------------- overfitting


def scaled_pair_npz(path: Path, scale: float, **kwargs) -> Path:
    """``make_pair_npz`` with every length multiplied by ``scale`` (points, flow, translation: the 4DMatch relation
    R(s + f) + t ≈ t_pc is kept)."""
    import numpy as np

    from nonrigid.io import save_4dmatch_npz

    make_pair_npz(path, **kwargs)
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    for key in ("s_pc", "t_pc", "s2t_flow", "trans"):
        arrays[key] = arrays[key] * scale
    return save_4dmatch_npz(path, **arrays)


@pytest.mark.slow
def test_overfitting_one_pair_drives_l_simple_down_and_reaches_high_ir(tmp_path):
    """The pieces learn together: a small network trained on one synthetic pair for a few hundred steps drives
    L_simple down, and the 20-step sampler (Gaussian start, η = 0) reaches IR ≥ 90 % on that pair.

    IR is `nonrigid eval`'s (0.04 m). The network is the small preset with tiny widths (d = 24, 2 denoiser layers)
    on the paper preset's grids (0.01 m first grid, 0.04 m coarse grid, GT radius 0.024 m, rotary voxel 0.04 m),
    and the test pair is the helpers' sphere scaled by 1/2: the same problem as the small preset on the unscaled
    sphere, but with the 0.04 m IR threshold equal to the coarse spacing, as in the paper (at the small preset's
    0.08 m spacing, 0.04 m is half a node spacing: even E⁰ itself scores ≈ 97 % there)."""
    from diffpcr.preprocess import calibrate_neighbour_limits
    from diffpcr.train import build_optimizer
    from nonrigid.pipeline import correspondence_metrics as matcher_metrics

    scaled_pair_npz(tmp_path / "s" / "pair.npz", 0.5, n=800, seed=0)
    paper = presets()["paper"]
    cfg = tiny_config(limits=None, train={"lr": 3e-3},
                      backbone={"first_subsampling_dl": paper.backbone.first_subsampling_dl},
                      transformer={"rotary_voxel": paper.transformer.rotary_voxel},
                      denoiser={"rotary_voxel": paper.denoiser.rotary_voxel},
                      loss={"gt_match_radius": paper.loss.gt_match_radius})
    ds = FourDMatchPairs(tmp_path, cfg, augment=False)
    cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(
        cfg.backbone, neighbour_limits=calibrate_neighbour_limits(ds.clouds(), cfg.backbone)))
    model = tiny_model(cfg)
    opt = build_optimizer(model, cfg.train)
    batch = collate([ds[0]], cfg.backbone)
    simple = []
    for step in range(250):
        out = model.training_step(batch, torch.Generator().manual_seed(step))
        opt.zero_grad()
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip_norm)
        opt.step()
        simple.append(float(out["simple"]))
    first, last = sum(simple[:20]) / 20, sum(simple[-20:]) / 20
    assert last < 0.1 * first, f"L_simple {first:.3f} -> {last:.3f}"
    pair = ds.load_pair(0)
    metrics = matcher_metrics(pair, match_pair(model, pair, steps=20, seed=0))
    assert metrics["IR"] >= 90.0 and metrics["num_correspondences"] > 100, metrics
