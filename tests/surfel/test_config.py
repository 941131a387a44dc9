"""FusionConfig and its sub-configs: the depth noise model, the storage settings, earlier config.yaml files."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from directfusion.config import ConfigError, from_mapping, load_config_file, to_plain
from directfusion.surfel.config import AxialNoise, FusionConfig, SurfelStorage
from directfusion.surfel.measurement import measure


def test_the_sub_configs_keep_the_defaults_the_flat_options_had():
    plain = to_plain(FusionConfig())
    assert plain["depth_noise"] == {"sigma0": 0.0012, "sigma2": 0.0019, "z0": 0.4}
    assert plain["storage"] == {"block_size": 512, "initial_blocks": 256, "compact_below": 0.25, "sweep_blocks": 8,
                                "morton_cell": 0.05, "chunk_levels": 3}
    assert from_mapping(FusionConfig, yaml.safe_load(yaml.safe_dump(plain)), "fusion") == FusionConfig()


@pytest.mark.parametrize("z", [0.2, 0.4, 1.0, 3.5])
def test_axial_noise_is_the_quadratic_model(z):
    n = AxialNoise()
    assert n.sigma(z) == pytest.approx(0.0012 + 0.0019 * (z - 0.4) ** 2, rel=1e-15)
    assert AxialNoise(sigma0=0.002, sigma2=0.0, z0=1.0).sigma(z) == 0.002
    np.testing.assert_allclose(n.sigma(np.array([z, 0.4])), [n.sigma(z), 0.0012], rtol=1e-15)


def test_the_measurement_gate_scales_with_the_depth_noise_model(intr):
    depth = np.full(intr.shape, 2.0, np.float32)
    color = np.zeros(intr.shape + (3,), np.uint8)
    for noise in (AxialNoise(), AxialNoise(sigma0=0.004, sigma2=0.01, z0=1.0)):
        cfg = FusionConfig(stride=1, depth_noise=noise)
        m = measure(depth, color, intr, cfg, 0)
        ok = m.valid
        gate = cfg.gate_min + cfg.gate_sigmas * noise.sigma(2.0)
        np.testing.assert_allclose(m.z_far[ok] - 2.0, gate, rtol=1e-5)
        np.testing.assert_allclose(2.0 - m.z_near[ok], gate, rtol=1e-5)


@pytest.mark.parametrize("data,msg", [
    ({"depth_noise": {"sigma2": -1}}, r"^fusion\.depth_noise\.sigma2: expected a number >= 0, got -1"),
    ({"storage": {"compact_below": 1}}, r"^fusion\.storage\.compact_below: expected a number in \[0, 1\), got 1"),
    ({"storage": {"block_size": 0}}, r"^fusion\.storage\.block_size: expected an integer >= 1, got 0$"),
])
def test_the_sub_configs_declare_their_bounds(data, msg):
    with pytest.raises(ConfigError, match=msg):
        from_mapping(FusionConfig, data, "fusion")
    with pytest.raises(ConfigError, match=r"^sigma0: expected a number >= 0, got -0\.1$"):
        AxialNoise(sigma0=-0.1)
    with pytest.raises(ConfigError, match=r"^sweep_blocks: expected an integer >= 0, got -1$"):
        SurfelStorage(sweep_blocks=-1)


def _earlier_fuse_config_yaml(path, **changed):
    """A ``config.yaml`` as ``fuse`` wrote it before the sub-configs: the noise model and the
    storage settings as flat options of the ``config`` section."""
    flat = to_plain(FusionConfig())
    del flat["depth_noise"], flat["storage"]
    flat.update({"noise_sigma0": 0.0012, "noise_sigma2": 0.0019, "noise_z0": 0.4, "block_size": 512,
                 "initial_blocks": 256, "compact_below": 0.25, "sweep_blocks": 8, "morton_cell": 0.05,
                 "chunk_levels": 3}, **changed)
    path.write_text(yaml.safe_dump({"directfusion": "0.1.0", "command": "fuse", "arguments": {}, "config": flat},
                                   sort_keys=False))
    return path


def test_an_earlier_config_yaml_still_loads_with_a_note(tmp_path, caplog):
    f = _earlier_fuse_config_yaml(tmp_path / "config.yaml")
    with caplog.at_level("WARNING", logger="directfusion.config"):
        assert load_config_file(FusionConfig, f, "fuse", "fusion") == FusionConfig()
    (note,) = [r.getMessage() for r in caplog.records]
    assert note.startswith("fusion: options of an earlier layout read in their new places: "
                           "noise_sigma0 -> depth_noise.sigma0, noise_sigma2 -> depth_noise.sigma2")
    assert "sweep_blocks -> storage.sweep_blocks" in note and "chunk_levels -> storage.chunk_levels" in note
    # values that differ from the defaults land in their new places
    f = _earlier_fuse_config_yaml(tmp_path / "changed.yaml", noise_z0=0.5, sweep_blocks=4)
    assert load_config_file(FusionConfig, f, "fuse", "fusion") == FusionConfig(
        depth_noise=AxialNoise(z0=0.5), storage=SurfelStorage(sweep_blocks=4))


def test_an_option_given_in_its_old_and_new_place_is_refused(tmp_path):
    f = tmp_path / "opts.yaml"
    f.write_text("noise_sigma0: 0.002\ndepth_noise:\n  sigma0: 0.003\n")
    with pytest.raises(ConfigError) as e:
        load_config_file(FusionConfig, f, "fuse", "fusion")
    assert str(e.value) == (f"{f}: fusion.noise_sigma0: given twice, also as fusion.depth_noise.sigma0 (its place "
                            "now); keep only fusion.depth_noise.sigma0")
