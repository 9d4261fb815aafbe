"""The one preset convention (``nonrigid.config.build_preset``) of NDP, Diff-PCR and synth, and the YAML presets.

The literals below are ``dataclasses.asdict`` of every preset, captured from the code before the presets became
override dicts; they must stay bit-identical (compared by ``repr``, so a float that became an int or a tuple that
became a list fails too). A field or section added later is not in them (:func:`captured` compares the captured
keys, in their order, and requires that none was removed). One captured value changed on purpose since:
``warp_chunk`` 4096 → 16384 (points per chunk when warping; it bounds memory and changes no result).
"""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import pytest
import yaml

from nonrigid.cli import build_parser
from nonrigid.config import build_dataclass, build_preset
from nonrigid.errors import InputError

REPO = Path(__file__).resolve().parents[2]

NDP_BEFORE = {'reference': {'levels': 9,
               'k0': -8,
               'depth': 3,
               'width': 128,
               'output_scale': 0.001,
               'motion': 'se3',
               'rotation_eps': 0.0001,
               'warp_chunk': 16384,
               'lr': 0.01,
               'max_iters': 500,
               'stop_loss': 0.0001,
               'rel_tol': 0.001,
               'patience': 15,
               'patience_reset': False,
               'initial_prev_loss': 1000000.0,
               'samples': 2000,
               'seed': 0,
               'loss': 'chamfer',
               'w_cd': 0.0,
               'trunc_cd': None,
               'sqrt_eps': 1e-12,
               'landmark_loss': 'l2',
               'landmark_scale': 0.05,
               'landmark_scale_adaptive': 0.0,
               'landmark_scale_decay': 1.0,
               'landmark_noise_factor': 0.0,
               'landmark_noise_quantile': 0.3,
               'landmark_normalize': False,
               'min_trusted_landmarks': 0,
               'trust_factor': 2.0,
               'use_confidence': False,
               'min_landmarks': 3},
 'lndp': {'levels': 10,
          'k0': -8,
          'depth': 3,
          'width': 128,
          'output_scale': 0.001,
          'motion': 'se3',
          'rotation_eps': 0.0001,
          'warp_chunk': 16384,
          'lr': 0.01,
          'max_iters': 500,
          'stop_loss': 1e-06,
          'rel_tol': 0.001,
          'patience': 15,
          'patience_reset': False,
          'initial_prev_loss': 1000000.0,
          'samples': 2000,
          'seed': 0,
          'loss': 'landmark',
          'w_cd': 0.0,
          'trunc_cd': 0.25,
          'sqrt_eps': 1e-12,
          'landmark_loss': 'l2',
          'landmark_scale': 0.05,
          'landmark_scale_adaptive': 0.0,
          'landmark_scale_decay': 1.0,
          'landmark_noise_factor': 0.0,
          'landmark_noise_quantile': 0.3,
          'landmark_normalize': False,
          'min_trusted_landmarks': 0,
          'trust_factor': 2.0,
          'use_confidence': False,
          'min_landmarks': 3},
 'reference_consecutive': {'levels': 9,
                           'k0': -8,
                           'depth': 3,
                           'width': 128,
                           'output_scale': 0.001,
                           'motion': 'se3',
                           'rotation_eps': 0.0001,
                           'warp_chunk': 16384,
                           'lr': 0.01,
                           'max_iters': 500,
                           'stop_loss': 0.0001,
                           'rel_tol': 0.001,
                           'patience': 15,
                           'patience_reset': True,
                           'initial_prev_loss': 1000000.0,
                           'samples': 2000,
                           'seed': 0,
                           'loss': 'chamfer',
                           'w_cd': 0.0,
                           'trunc_cd': None,
                           'sqrt_eps': 1e-12,
                           'landmark_loss': 'l2',
                           'landmark_scale': 0.05,
                           'landmark_scale_adaptive': 0.0,
                           'landmark_scale_decay': 1.0,
                           'landmark_noise_factor': 0.0,
                           'landmark_noise_quantile': 0.3,
                           'landmark_normalize': False,
                           'min_trusted_landmarks': 0,
                           'trust_factor': 2.0,
                           'use_confidence': False,
                           'min_landmarks': 3},
 'mixed': {'levels': 10,
           'k0': -8,
           'depth': 3,
           'width': 128,
           'output_scale': 0.001,
           'motion': 'se3',
           'rotation_eps': 0.0001,
           'warp_chunk': 16384,
           'lr': 0.01,
           'max_iters': 500,
           'stop_loss': 1e-06,
           'rel_tol': 0.001,
           'patience': 15,
           'patience_reset': False,
           'initial_prev_loss': 1000000.0,
           'samples': 2000,
           'seed': 0,
           'loss': 'mixed',
           'w_cd': 0.1,
           'trunc_cd': 0.25,
           'sqrt_eps': 1e-12,
           'landmark_loss': 'geman_mcclure',
           'landmark_scale': 0.05,
           'landmark_scale_adaptive': 3.0,
           'landmark_scale_decay': 1.0,
           'landmark_noise_factor': 0.0,
           'landmark_noise_quantile': 0.3,
           'landmark_normalize': False,
           'min_trusted_landmarks': 0,
           'trust_factor': 2.0,
           'use_confidence': True,
           'min_landmarks': 3},
 'robust': {'levels': 10,
            'k0': -8,
            'depth': 3,
            'width': 128,
            'output_scale': 0.001,
            'motion': 'se3',
            'rotation_eps': 0.0001,
            'warp_chunk': 16384,
            'lr': 0.01,
            'max_iters': 500,
            'stop_loss': 1e-06,
            'rel_tol': 0.001,
            'patience': 15,
            'patience_reset': False,
            'initial_prev_loss': 1000000.0,
            'samples': 2000,
            'seed': 0,
            'loss': 'mixed',
            'w_cd': 0.1,
            'trunc_cd': 0.25,
            'sqrt_eps': 1e-12,
            'landmark_loss': 'geman_mcclure',
            'landmark_scale': 0.02,
            'landmark_scale_adaptive': 3.0,
            'landmark_scale_decay': 0.5,
            'landmark_noise_factor': 0.0,
            'landmark_noise_quantile': 0.3,
            'landmark_normalize': True,
            'min_trusted_landmarks': 8,
            'trust_factor': 2.0,
            'use_confidence': True,
            'min_landmarks': 3}}

DIFFPCR_BEFORE = {'paper': {'backbone': {'first_subsampling_dl': 0.01,
                        'subsample_input': False,
                        'num_levels': 4,
                        'coarse_level': 2,
                        'conv_radius': 2.5,
                        'kp_extent': 2.0,
                        'num_kernel_points': 15,
                        'kernel_radius_ratio': 0.66,
                        'kernel_seed': 0,
                        'first_feats': 128,
                        'feature_dim': 528,
                        'neighbour_limits': None,
                        'max_points': 30000,
                        'grid_arithmetic': 'float32',
                        'neighbour_normalisation': 'positive_count',
                        'norm': 'instance_stack',
                        'norm_groups': 32,
                        'norm_eps': 1e-05,
                        'norm_momentum': 0.1,
                        'leaky_slope': 0.1,
                        'shadow_distance': 1000000.0,
                        'max_gather_elements': 33554432,
                        'deform_radius': 5.0,
                        'calibration_keep_ratio': 0.8,
                        'calibration_min_samples': 2000},
           'transformer': {'feature_dim': 528,
                           'n_heads': 4,
                           'layer_types': ['self', 'cross', 'positioning', 'self', 'cross'],
                           'rotary_voxel': 0.04,
                           'rotary_base': 10000.0,
                           'sinkhorn_iters': 3,
                           'dustbin_init': 1.0,
                           'max_condition_num': 40.0,
                           'topk_sample_rate': 1.0,
                           'procrustes_weight_eps': 0.0001,
                           'compat_official': False},
           'denoiser': {'feature_dim': 528,
                        'n_heads': 4,
                        'n_layers': 6,
                        'rotary_voxel': 0.04,
                        'rotary_base': 10000.0,
                        'sinkhorn_iters': 3,
                        'dustbin_init': 1.0,
                        'max_condition_num': 40.0,
                        'topk_sample_rate': 1.0,
                        'procrustes_weight_eps': 0.0001,
                        'use_timestep': True,
                        'timestep_base': 10000.0,
                        'compat_official': False},
           'diffusion': {'num_steps': 1000, 'cosine_s': 0.008, 'max_beta': 0.999, 't_per_sample': True},
           'sampler': {'steps': 20, 'eta': 0.0, 'init': 'gaussian', 'start_step': None, 'compat_official': False},
           'correspondence': {'threshold': 0.2, 'mutual': True},
           'loss': {'focal_alpha': 0.25,
                    'focal_gamma': 2.0,
                    'focal_eps': 1e-06,
                    'focal_balanced': False,
                    'matching_weight': 1.0,
                    'warp_weight': 0.1,
                    'simple_weight': 1.0,
                    'positioning_weight': 1.0,
                    'warp_min_recall': 0.01,
                    'recall_threshold': 0.2,
                    'gt_match_radius': 0.024,
                    'gt_flow_k': 3,
                    'gt_flow_min_dist': 1e-10},
           'train': {'optimizer': 'sgd',
                     'lr': 0.015,
                     'momentum': 0.93,
                     'adam_betas': [0.9, 0.999],
                     'weight_decay': 1e-06,
                     'lr_decay': 0.95,
                     'batch_size': 2,
                     'epochs': 30,
                     'grad_clip_norm': None,
                     'skip_nonfinite_grad': True,
                     'augment_rotation_prob': 0.5,
                     'augment_rotation_deg': 180.0,
                     'augment_noise': 0.002,
                     'seed': 0},
           'preset': 'paper'},
 'small': {'backbone': {'first_subsampling_dl': 0.02,
                        'subsample_input': False,
                        'num_levels': 4,
                        'coarse_level': 2,
                        'conv_radius': 2.5,
                        'kp_extent': 2.0,
                        'num_kernel_points': 15,
                        'kernel_radius_ratio': 0.66,
                        'kernel_seed': 0,
                        'first_feats': 32,
                        'feature_dim': 96,
                        'neighbour_limits': None,
                        'max_points': 8000,
                        'grid_arithmetic': 'float32',
                        'neighbour_normalisation': 'positive_count',
                        'norm': 'instance_stack',
                        'norm_groups': 32,
                        'norm_eps': 1e-05,
                        'norm_momentum': 0.1,
                        'leaky_slope': 0.1,
                        'shadow_distance': 1000000.0,
                        'max_gather_elements': 33554432,
                        'deform_radius': 5.0,
                        'calibration_keep_ratio': 0.8,
                        'calibration_min_samples': 2000},
           'transformer': {'feature_dim': 96,
                           'n_heads': 4,
                           'layer_types': ['self', 'cross', 'positioning', 'self', 'cross'],
                           'rotary_voxel': 0.08,
                           'rotary_base': 10000.0,
                           'sinkhorn_iters': 3,
                           'dustbin_init': 1.0,
                           'max_condition_num': 40.0,
                           'topk_sample_rate': 1.0,
                           'procrustes_weight_eps': 0.0001,
                           'compat_official': False},
           'denoiser': {'feature_dim': 96,
                        'n_heads': 4,
                        'n_layers': 4,
                        'rotary_voxel': 0.08,
                        'rotary_base': 10000.0,
                        'sinkhorn_iters': 3,
                        'dustbin_init': 1.0,
                        'max_condition_num': 40.0,
                        'topk_sample_rate': 1.0,
                        'procrustes_weight_eps': 0.0001,
                        'use_timestep': True,
                        'timestep_base': 10000.0,
                        'compat_official': False},
           'diffusion': {'num_steps': 1000, 'cosine_s': 0.008, 'max_beta': 0.999, 't_per_sample': True},
           'sampler': {'steps': 20, 'eta': 0.0, 'init': 'gaussian', 'start_step': None, 'compat_official': False},
           'correspondence': {'threshold': 0.2, 'mutual': True},
           'loss': {'focal_alpha': 0.25,
                    'focal_gamma': 2.0,
                    'focal_eps': 1e-06,
                    'focal_balanced': False,
                    'matching_weight': 1.0,
                    'warp_weight': 0.1,
                    'simple_weight': 1.0,
                    'positioning_weight': 1.0,
                    'warp_min_recall': 0.01,
                    'recall_threshold': 0.2,
                    'gt_match_radius': 0.048,
                    'gt_flow_k': 3,
                    'gt_flow_min_dist': 1e-10},
           'train': {'optimizer': 'adam',
                     'lr': 0.001,
                     'momentum': 0.93,
                     'adam_betas': [0.9, 0.999],
                     'weight_decay': 0.0,
                     'lr_decay': 0.7,
                     'batch_size': 2,
                     'epochs': 4,
                     'grad_clip_norm': 10.0,
                     'skip_nonfinite_grad': True,
                     'augment_rotation_prob': 0.5,
                     'augment_rotation_deg': 20.0,
                     'augment_noise': 0.002,
                     'seed': 0},
           'preset': 'small'}}

DIFFPCR_COMPAT_CHANGES = {'paper': {'transformer': {'compat_official': True},
           'denoiser': {'use_timestep': False, 'compat_official': True},
           'diffusion': {'t_per_sample': False},
           'sampler': {'eta': 1.0, 'compat_official': True},
           'correspondence': {'threshold': 0.55},
           'loss': {'positioning_weight': 0.0}},
 'small': {'transformer': {'compat_official': True},
           'denoiser': {'use_timestep': False, 'compat_official': True},
           'diffusion': {'t_per_sample': False},
           'sampler': {'eta': 1.0, 'compat_official': True},
           'correspondence': {'threshold': 0.55},
           'loss': {'positioning_weight': 0.0}}}
"""What ``with_compat_official`` changed in each preset (sections and fields; the rest as the preset)."""

SYNTH_BEFORE = {'4dmatch': {'name': '4dmatch', 'overlap': (0.45, 0.92), 'azimuth_offset_deg': (0.0, 70.0)},
 '4dlomatch': {'name': '4dlomatch', 'overlap': (0.15, 0.45), 'azimuth_offset_deg': (55.0, 150.0)}}


# ------------------------------------------------------------------------------------------- resolved values


def captured(values: dict, before: dict) -> str:
    """``repr`` of ``values`` restricted to the keys of ``before`` (recursively), in ``before``'s order."""
    def restrict(values: dict, before: dict) -> dict:
        assert set(before) <= set(values), f"removed: {sorted(set(before) - set(values))}"
        return {k: restrict(values[k], v) if isinstance(v, dict) else values[k] for k, v in before.items()}

    return repr(restrict(values, before))


def test_ndp_presets_are_bit_identical_to_before():
    from ndp.config import PRESETS, NDPConfig, preset

    assert list(PRESETS)[: len(NDP_BEFORE)] == list(NDP_BEFORE)  # later presets are additions
    for name, before in NDP_BEFORE.items():
        assert captured(dataclasses.asdict(preset(name)), before) == repr(before), name
        assert NDPConfig.from_options({"preset": name}) == preset(name)
    assert preset("lndp", levels=4) == dataclasses.replace(preset("lndp"), levels=4)
    # the user-landmark preset (run --landmarks with --matcher none): the chamfer default plus an l2 landmark term
    assert list(PRESETS)[len(NDP_BEFORE):] == ["chamfer_landmarks"]
    assert preset("chamfer_landmarks") == dataclasses.replace(preset("reference_consecutive"), loss="mixed", w_cd=0.1)


def test_diffpcr_presets_are_bit_identical_to_before():
    from diffpcr.config import PRESETS, from_dict, preset, presets, to_dict, with_compat_official

    assert list(PRESETS) == list(DIFFPCR_BEFORE) == list(presets())
    for name, before in DIFFPCR_BEFORE.items():
        assert captured(to_dict(preset(name)), before) == repr(before), name
        assert captured(to_dict(presets()[name]), before) == repr(before), name
        assert captured(to_dict(from_dict({"preset": name})), before) == repr(before), name
        compat = before | {section: before[section] | changes
                           for section, changes in DIFFPCR_COMPAT_CHANGES[name].items()}
        assert captured(to_dict(with_compat_official(preset(name))), compat) == repr(compat), name
    assert preset("small") is not preset("small") and preset("small").backbone is not preset("small").backbone
    assert preset("small", denoiser={"n_layers": 2}).denoiser.n_layers == 2
    assert to_dict(from_dict({"preset": "small", "denoiser": {"n_layers": 2}})) == to_dict(
        preset("small", denoiser={"n_layers": 2}))


def test_synth_presets_are_bit_identical_to_before():
    from nonrigid.synth import PRESETS, Preset, get_preset, preset

    assert list(PRESETS) == list(SYNTH_BEFORE)
    for name, before in SYNTH_BEFORE.items():
        assert captured(dataclasses.asdict(preset(name)), before) == repr(before), name
        assert get_preset(name.upper()) == preset(name)
    assert preset("4dmatch") == Preset()  # the defaults are the 4dmatch preset
    assert preset("4dlomatch", overlap=[0.2, 0.4]).overlap == (0.2, 0.4)  # a tuple field stays a tuple
    hash(preset("4dlomatch"))


@pytest.mark.parametrize("build, known", [
    (lambda name: __import__("ndp.config").config.preset(name), "reference, lndp"),
    (lambda name: __import__("diffpcr.config").config.preset(name), "paper, small"),
    (lambda name: __import__("nonrigid.synth").synth.preset(name), "4dmatch, 4dlomatch"),
])
def test_unknown_preset_names_and_keys_raise_input_error(build, known):
    with pytest.raises(InputError, match=f"unknown preset 'nope'; known: {known}"):
        build("nope")


def test_unknown_keys_and_wrong_types_raise_input_error():
    from diffpcr.config import preset as diffpcr_preset
    from ndp.config import preset as ndp_preset
    from nonrigid.synth import preset as synth_preset

    with pytest.raises(InputError, match="unknown option.*level"):
        ndp_preset("lndp", level=4)
    with pytest.raises(InputError, match="expected int"):
        ndp_preset("lndp", levels="four")
    with pytest.raises(InputError, match=r"rigid_rescue_trust_fraction.*\[0, 1\]"):
        ndp_preset("robust", rigid_rescue_trust_fraction=1.5)
    with pytest.raises(InputError, match="unknown option.*denoisr"):
        diffpcr_preset("small", denoisr={"n_layers": 2})
    with pytest.raises(InputError, match="unknown option.*n_layer"):
        diffpcr_preset("small", denoiser={"n_layer": 2})
    with pytest.raises(InputError, match="feature_dim"):  # validate(): the sections disagree
        diffpcr_preset("small", denoiser={"feature_dim": 528})
    with pytest.raises(InputError, match="unknown option.*overlp"):
        synth_preset("4dmatch", overlp=(0.1, 0.2))


@dataclasses.dataclass(frozen=True)
class Inner:
    a: int = 1
    b: tuple[float, float] = (0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class Outer:
    inner: Inner = Inner()
    name: str = "x"


def test_build_preset_contract():
    table = {"x": {}, "y": {"inner": {"a": 2}}}
    assert build_preset(Outer, table, "x", where="t") == Outer()
    assert build_preset(Outer, table, "y", {"inner": {"b": [2, 3]}}, where="t", name_field="name") == Outer(
        Inner(2, (2.0, 3.0)), "y")
    assert table == {"x": {}, "y": {"inner": {"a": 2}}}  # the table is not changed
    with pytest.raises(InputError, match="t: preset: unknown preset 'z'; known: x, y"):
        build_preset(Outer, table, "z", where="t")
    with pytest.raises(InputError, match="must be a mapping"):
        build_dataclass(Outer, {"inner": 3})


# ------------------------------------------------------------------------------------------------ YAML files


def _writer():
    spec = importlib.util.spec_from_file_location("write_preset_configs", REPO / "scripts" / "write_preset_configs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_yaml_presets_are_generated_from_the_code_and_up_to_date(tmp_path):
    """One YAML file per preset, equal to what ``python scripts/write_preset_configs.py`` writes."""
    from diffpcr.config import PRESETS as DIFFPCR_PRESETS
    from ndp.config import PRESETS as NDP_PRESETS

    writer = _writer()
    assert writer.stale_files(REPO / "configs") == [], "run: python scripts/write_preset_configs.py"
    assert sorted(p.stem for p in (REPO / "configs" / "ndp").glob("*.yaml")) == sorted(NDP_PRESETS)
    assert sorted(p.stem for p in (REPO / "configs" / "diffpcr").glob("*.yaml")) == sorted(DIFFPCR_PRESETS)
    # the check notices a stale, a missing and an extra file
    assert writer.main(["--configs", str(tmp_path)]) == 0 and writer.stale_files(tmp_path) == []
    (tmp_path / "ndp" / "lndp.yaml").write_text("backend: {name: ndp}\n")
    (tmp_path / "diffpcr" / "small.yaml").unlink()
    (tmp_path / "ndp" / "mine.yaml").write_text("{}\n")
    assert writer.stale_files(tmp_path) == ["ndp/lndp.yaml", "diffpcr/small.yaml", "ndp/mine.yaml (no such preset)"]
    assert writer.main(["--configs", str(tmp_path), "--check"]) == 1


def _run_config(path: Path) -> dict:
    """The pipeline config ``nonrigid run --config PATH`` resolves (the command's own parser and resolver)."""
    from nonrigid import cli

    args = build_parser().parse_args(["run", "--config", str(path), "--source", "a.ply", "--target", "b.ply"])
    return cli._config(args)


@pytest.mark.parametrize("name", ["reference", "lndp", "reference_consecutive", "mixed", "robust"])
def test_ndp_yaml_runs_as_the_code_preset(name):
    """``nonrigid run --config configs/ndp/<name>.yaml`` == ``--set backend.preset=<name>``: the same config and
    the same NDPConfig with and without correspondences (seed from the pipeline)."""
    from ndp.config import preset
    from nonrigid.pipeline import resolve_config
    from nonrigid.registry import build_backend

    config = _run_config(REPO / "configs" / "ndp" / f"{name}.yaml")
    assert config == resolve_config(None, [f"backend.preset={name}"])
    backend = build_backend(config["backend"]["name"], {k: v for k, v in config["backend"].items() if k != "name"},
                            seed=7)
    for has_correspondences in (False, True):
        assert backend._config(has_correspondences) == preset(name, seed=7)
    assert backend._chamfer_config() == build_backend("ndp", {"preset": name}, seed=7)._chamfer_config()
    # the comments list the resolved values, one per field
    text = (REPO / "configs" / "ndp" / f"{name}.yaml").read_text()
    listed = yaml.safe_load("\n".join(line[4:].removesuffix("  *") for line in text.splitlines()
                                      if line.startswith("#   ") and ": " in line and "nonrigid run" not in line))
    assert listed == dataclasses.asdict(preset(name))


def test_pipeline_yaml_runs_as_the_defaults():
    from nonrigid.pipeline import resolve_config

    assert _run_config(REPO / "configs" / "pipeline" / "default.yaml") == resolve_config(None)


@pytest.mark.parametrize("name", ["paper", "small"])
def test_diffpcr_yaml_trains_as_the_code_preset(name, tmp_path):
    """``nonrigid train --config configs/diffpcr/<name>.yaml`` resolves to the code preset."""
    from diffpcr.config import preset, to_dict
    from diffpcr.train import _resolve_config

    path = REPO / "configs" / "diffpcr" / f"{name}.yaml"
    args = build_parser().parse_args(["train", "--config", str(path), "--data", str(tmp_path)])
    resolved = _resolve_config(args)
    cfg = resolved[0] if isinstance(resolved, tuple) else resolved  # (config, eval section) or the config alone
    assert repr(to_dict(cfg)) == repr(to_dict(preset(name)))
    assert captured(to_dict(preset(name)), DIFFPCR_BEFORE[name]) == repr(DIFFPCR_BEFORE[name])
    assert yaml.safe_load(path.read_text()) == to_dict(preset(name))  # every field spelled out
