"""Config loading: inheritance order, presets, --set typing, error messages, shipped configs."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

import neuv_slam.config as config_module
from neuv_slam import typed_yaml
from neuv_slam.config import (
    Config,
    ConfigError,
    config_from_dict,
    config_to_dict,
    load_config,
    parse_override,
    save_config,
)

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_all_names_import():
    for module in (config_module, typed_yaml):
        for name in module.__all__:
            assert hasattr(module, name), name


def test_base_yaml_is_the_schema_defaults():
    cfg = load_config(CONFIGS / "base.yaml")
    expected = Config(name="base")
    assert config_to_dict(cfg) == config_to_dict(expected)


def test_inheritance_order_and_key_by_key_merge(tmp_path):
    write(tmp_path / "a.yaml", "seed: 1\ndata:\n  start: 1\n  stride: 2\nmapping:\n  iters: 7\n")
    write(tmp_path / "sub" / "b.yaml", "inherit_from: ../a.yaml\nseed: 2\ndata:\n  start: 3\n")
    c = write(tmp_path / "sub" / "c.yaml", "inherit_from: b.yaml\ndata:\n  max_frames: 5\n")
    cfg = load_config(c)
    assert cfg.seed == 2  # b over a
    assert (cfg.data.start, cfg.data.stride, cfg.data.max_frames) == (3, 2, 5)  # merged per key
    assert cfg.mapping.iters == 7  # untouched sections come through the chain
    assert cfg.tracking.iters == 30  # schema default under everything
    assert cfg.name == "c"  # the top file's stem


def test_inherit_list_merges_in_order(tmp_path):
    write(tmp_path / "p1.yaml", "seed: 1\ntracking:\n  iters: 11\n")
    write(tmp_path / "p2.yaml", "seed: 2\n")
    c = write(tmp_path / "c.yaml", "inherit_from: [p1.yaml, p2.yaml]\n")
    cfg = load_config(c)
    assert (cfg.seed, cfg.tracking.iters) == (2, 11)


def test_preset_then_overrides_on_top(tmp_path):
    write(tmp_path / "presets" / "quick.yaml", "tracking:\n  iters: 3\n  rays: 64\n")
    c = write(tmp_path / "run.yaml", "tracking:\n  iters: 50\n  lr: 0.5\n")
    cfg = load_config(c, ["tracking.rays=128"], preset="quick")
    assert (cfg.tracking.iters, cfg.tracking.rays, cfg.tracking.lr) == (3, 128, 0.5)


def test_shipped_fast_preset():
    cfg = load_config(CONFIGS / "demo.yaml", preset="fast")
    t, m = cfg.tracking, cfg.mapping
    assert (t.iters, t.sdf_iters, m.iters, m.rays, m.every) == (5, 8, 7, 512, 1)
    assert (
        cfg.render.step_size == 0.2 and load_config(CONFIGS / "demo.yaml").render.step_size == 0.1
    )
    assert load_config(CONFIGS / "demo.yaml").tracking.sdf_iters == 0  # base: no SDF stage
    assert (
        cfg.mapping.refine_poses is False
        and load_config(CONFIGS / "demo.yaml").mapping.refine_poses
    )


def test_unknown_preset_lists_available(tmp_path):
    c = write(tmp_path / "run.yaml", "seed: 0\n")
    with pytest.raises(ConfigError, match=r"unknown preset 'nope'.*fast"):
        load_config(c, preset="nope")


@pytest.mark.parametrize(
    ("override", "key", "expected"),
    [
        ("mapping.iters=20", ("mapping", "iters"), 20),
        ("tracking.lr=0.02", ("tracking", "lr"), 0.02),
        ("tracking.early_stop=1e-6", ("tracking", "early_stop"), 1e-6),  # YAML reads this as str
        ("loss.sdf=100", ("loss", "sdf"), 100.0),  # int accepted for float, stored as float
        ("map.multires=false", ("map", "multires"), False),
        ("name=007", ("name",), "007"),  # str fields keep the raw text
        ("data.root=/data/my scans", ("data", "root"), "/data/my scans"),
        ("data.fx=517.3", ("data", "fx"), 517.3),
        ("tracking.device=cuda:1", ("tracking", "device"), "cuda:1"),
        ("tracking.device=null", ("tracking", "device"), None),
        ("data.distortion=[0.1, -0.2, 0, 0, 0.3]", ("data", "distortion"), [0.1, -0.2, 0, 0, 0.3]),
        ("tracking.motion=constant_velocity", ("tracking", "motion"), "constant_velocity"),
        ("data.synthetic.n_frames=10", ("data", "synthetic", "n_frames"), 10),
        # YAML reads a bare off as false: a choice that has the word "off" takes it back.
        ("output.viewer=off", ("output", "viewer"), "off"),
        ("tracking.model_start=off", ("tracking", "model_start"), "off"),
        ("tracking.model_start=retry", ("tracking", "model_start"), "retry"),
    ],
)
def test_set_is_typed_by_the_schema(tmp_path, override, key, expected):
    c = write(tmp_path / "run.yaml", "seed: 0\n")
    value = load_config(c, [override])
    for part in key:
        value = getattr(value, part)
    assert value == expected
    assert type(value) is type(expected)


def test_a_boolean_is_no_choice_without_that_word(tmp_path):
    """false is "off" only for choices that have "off"; elsewhere it is an error naming the key."""
    c = write(tmp_path / "run.yaml", "seed: 0\n")
    with pytest.raises(ConfigError, match=r"tracking\.motion .*expected one of .*got False"):
        load_config(c, ["tracking.motion=off"])
    with pytest.raises(ConfigError, match=r"output\.viewer .*got True"):
        load_config(c, ["output.viewer=on"])


@pytest.mark.parametrize("bad", ["mapping.iters", "=3", "mapping.iters.x=3"])
def test_malformed_override(bad):
    with pytest.raises(ConfigError, match=r"mapping\.iters|section\.key=value"):
        parse_override(bad)


def test_unknown_key_in_file_names_key_file_and_valid_keys(tmp_path):
    write(tmp_path / "base.yaml", "mapping:\n  iters: 3\n")
    c = write(tmp_path / "scene.yaml", "inherit_from: base.yaml\nmapping:\n  iter: 5\n")
    with pytest.raises(ConfigError) as e:
        load_config(c)
    msg = str(e.value)
    assert "'mapping.iter'" in msg and str(c) in msg
    assert "valid keys in mapping:" in msg and "iters" in msg and "keyframe_policy" in msg


def test_unknown_top_level_section(tmp_path):
    c = write(tmp_path / "x.yaml", "maping:\n  iters: 5\n")
    with pytest.raises(
        ConfigError, match=r"'maping'.*x\.yaml.*valid keys: device, seed, name, data"
    ):
        load_config(c)


def test_unknown_key_from_set(tmp_path):
    c = write(tmp_path / "x.yaml", "seed: 0\n")
    with pytest.raises(ConfigError, match=r"'tracking.itres' \(from --set\).*iters"):
        load_config(c, ["tracking.itres=3"])


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("mapping:\n  iters: many\n", r"mapping\.iters.*expected int"),
        ("mapping:\n  iters: 2.5\n", r"mapping\.iters.*expected int"),
        ("map:\n  multires: 1\n", r"map\.multires.*expected bool"),
        ("data:\n  root: 3\n", r"data\.root.*expected str"),
        ("data: 3\n", r"data.*expected a mapping"),
        ("data:\n  distortion: [0.1, x, 0, 0]\n", r"data\.distortion\[1\].*expected float"),
        ("tracking:\n  lr: .nan\n", r"tracking\.lr.*finite"),
    ],
)
def test_wrong_type_names_key_and_expected_type(tmp_path, text, pattern):
    c = write(tmp_path / "bad.yaml", text)
    with pytest.raises(ConfigError, match=pattern) as e:
        load_config(c)
    assert "bad.yaml" in str(e.value)


def test_bad_literal_lists_choices(tmp_path):
    c = write(tmp_path / "x.yaml", "data:\n  dataset: kitti\n")
    with pytest.raises(ConfigError, match=r"data\.dataset.*'replica'.*'synthetic'.*'kitti'"):
        load_config(c)


def test_wrong_type_from_set_names_override(tmp_path):
    c = write(tmp_path / "x.yaml", "seed: 0\n")
    with pytest.raises(ConfigError, match=r"data\.stride \(from --set data\.stride=two\).*int"):
        load_config(c, ["data.stride=two"])


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("data.stride=0", "data.stride"),
        ("data.downscale=0", "data.downscale"),
        ("data.max_frames=0", "data.max_frames"),
        ("device=gpu", "device"),
        ("data.distortion=[0.1]", "data.distortion"),
        ("render.truncation=0", "render.truncation"),
        ("tracking.lr_rot=0", "tracking.lr_rot"),
        ("tracking.beta1=1.0", "tracking.beta1"),
        ("tracking.lr_final=0", "tracking.lr_final"),
        ("tracking.damping=-1", "tracking.damping"),
        ("tracking.stall_tol=-0.1", "tracking.stall_tol"),
        ("tracking.method=newton", "tracking.method"),
        ("map.max_new_voxels=-1", "map.max_new_voxels"),
        ("loss.depth_noise_power=-1", "loss.depth_noise_power"),
        ("eval.same_volume_every=-1", "eval.same_volume_every"),
        ("eval.convergence_every_s=-1", "eval.convergence_every_s"),
        ("map.voxel_size=0.1", "output.mesh_spacing"),  # 2 cm does not divide the 5 cm lattice
    ],
)
def test_value_validation(tmp_path, override, key):
    c = write(tmp_path / "x.yaml", "seed: 0\n")
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(c, [override])


def test_convergence_renders_need_sequential_mode(tmp_path):
    c = write(tmp_path / "x.yaml", "seed: 0\n")
    load_config(c, ["eval.convergence_every_s=2"])  # fine in the default sequential mode
    load_config(
        c, ["eval.same_volume_every=10", "slam.mode=multiprocess"]
    )  # recorded as not measured
    with pytest.raises(ConfigError, match=r"eval\.convergence_every_s.*sequential"):
        load_config(c, ["eval.convergence_every_s=2", "slam.mode=multiprocess"])


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    write(tmp_path / "a.yaml", "inherit_from: b.yaml\n")
    write(tmp_path / "b.yaml", "inherit_from: a.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "a.yaml")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(write(tmp_path / "y.yaml", "data: [\n"))
    with pytest.raises(ConfigError, match="mapping"):
        load_config(write(tmp_path / "z.yaml", "- 1\n- 2\n"))


def test_save_and_reload_roundtrip(tmp_path):
    cfg = load_config(CONFIGS / "tum" / "fr1_xyz.yaml", ["mapping.iters=9", "data.fx=500"])
    save_config(cfg, tmp_path / "config.yaml", extra={"git_commit": "abc123"})
    saved = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert saved["_run"] == {"git_commit": "abc123"}
    assert load_config(tmp_path / "config.yaml") == cfg
    assert config_from_dict(config_to_dict(cfg)) == cfg


SHIPPED = sorted(p for p in CONFIGS.rglob("*.yaml") if "presets" not in p.parts)


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(CONFIGS)))
def test_every_shipped_config_loads(path):
    cfg = load_config(path)
    folder = path.parent.name
    if folder in ("replica", "scannet", "tum"):
        assert cfg.data.dataset == folder
        if path.stem != folder:
            assert cfg.data.root, "scene configs name their data folder"


def test_shipped_dataset_settings():
    replica = load_config(CONFIGS / "replica" / "office3.yaml").data
    assert (replica.fx, replica.fy, replica.cx, replica.cy) == (600.0, 600.0, 599.5, 339.5)
    assert (replica.depth_scale, replica.root) == (6553.5, "data/Replica/office3")
    scannet = load_config(CONFIGS / "scannet" / "scene0059.yaml")
    assert (scannet.data.crop_edge, scannet.render.truncation) == (10, 0.02)
    tum = load_config(CONFIGS / "tum" / "fr1_desk.yaml")
    assert (tum.data.depth_scale, tum.data.max_time_diff) == (5000.0, 0.02)
    # The paper has no TUM setting; ours is the finer lattice of the fine preset. Replica and ScanNet
    # keep the paper's 0.2 m so that their tables reproduce its protocol.
    fine = load_config(CONFIGS / "replica" / "room0.yaml", preset="fine")
    assert (tum.map.voxel_size, tum.output.mesh_spacing) == (0.1, 0.025)
    assert (fine.map.voxel_size, fine.output.mesh_spacing) == (0.1, 0.025)
    assert load_config(CONFIGS / "replica" / "room0.yaml").map.voxel_size == 0.2
    # Replica's longer final refinement reaches the fine preset too; ScanNet keeps base's.
    assert (fine.mapping.final_iters, scannet.mapping.final_iters) == (3000, 1500)
    assert scannet.map.voxel_size == 0.2
    assert load_config(CONFIGS / "demo.yaml").data.dataset == "synthetic"
    paper = load_config(CONFIGS / "base.yaml")
    assert (paper.map.voxel_size, paper.map.canny_low, paper.map.canny_high) == (0.2, 30, 60)


def test_every_field_has_a_default():
    def walk(cls):
        for f in dataclasses.fields(cls):
            assert (
                f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
            )
            if dataclasses.is_dataclass(f.default_factory):
                walk(f.default_factory)

    walk(Config)
