"""Settings: paper defaults, presets, YAML overrides and validation."""

import pytest

from colmap_vggtgs.config import Settings
from colmap_vggtgs.errors import ConfigError


def test_paper_defaults():
    s = Settings()
    assert s.keyframes.tau_disp == 30.0 and s.keyframes.min_tracks == 10
    assert (s.windows.size, s.windows.overlap) == (24, 1)
    assert s.ba.iterations == 550 and s.ba.lambda_depth == 0.3 and s.ba.lambda_iso == 10.0
    assert s.ba.tau_depth == 0.03 and s.ba.c_max == 5.0 and (s.ba.s_k, s.ba.s_p) == (2.0, 0.05)
    assert s.loops.tau_L == 1000.0 and s.loops.tau_s == 0.20 and s.loops.max_rotation_deg == 90.0
    assert s.tracking.iterations == 90


def test_presets_and_yaml_round_trip(tmp_path):
    default, paper = Settings.from_preset("default"), Settings.from_preset("paper")
    assert paper.to_dict() | {"preset": "default"} == Settings().to_dict()  # paper = field defaults
    assert default.ba.iterations < paper.ba.iterations and default.input.max_size < paper.input.max_size
    p = tmp_path / "c.yaml"
    p.write_text(paper.to_yaml())
    again = Settings.from_yaml(p)
    assert again.to_dict() == paper.to_dict()
    p.write_text("ba:\n  views_per_iter: 2\n")  # no preset named: the default one
    assert Settings.from_yaml(p).input.max_size == default.input.max_size
    p.write_text("ba:\n  iterations: 77\n")
    assert Settings.from_yaml(p).ba.iterations == 77
    # accurate: the default preset with the global BA on
    accurate = Settings.from_preset("accurate")
    assert accurate.global_ba.enabled and not default.global_ba.enabled and not accurate.global_ba.deterministic
    # ... whose non-keyframes are interpolated between the adjusted keyframes, not tracked
    assert not accurate.tracking.enabled and default.tracking.enabled
    assert accurate.to_dict()["ba"] == default.to_dict()["ba"] and accurate.input.max_size == default.input.max_size
    p.write_text(accurate.to_yaml())
    assert Settings.from_yaml(p).to_dict() == accurate.to_dict()


@pytest.mark.parametrize("override,match", [
    ({"ba": {"iterationz": 3}}, "unknown setting 'ba.iterationz'"),
    ({"ba": {"iterations": -1}}, "ba.iterations"),
    ({"ba": {"iterations": "many"}}, "integer"),
    ({"device": "tpu"}, "device"),
    ({"export": {"camera_model": "PINHOLE"}}, "camera_model"),
    ({"ba": 3}, "section"),
    ({"ba": {"depth_huber": -1.0}}, "ba.depth_huber"),
    ({"windows": {"overlap": 0}}, "windows.overlap must be >= 1"),
    ({"windows": {"size": 4, "overlap": 4}}, r"below windows.size \(4\)"),
])
def test_invalid_settings_are_rejected_with_the_key(override, match):
    with pytest.raises(ConfigError, match=match):
        Settings().merged(override)


def test_a_retired_setting_in_an_older_config_is_ignored_with_a_warning(tmp_path, caplog):
    """An older run's OUT/config.yaml names export.final_calibration_iterations, which never did
    anything and is gone: --config still loads it (a warning says why), and the rest applies."""
    import logging

    import yaml

    from colmap_vggtgs.config import RETIRED_SETTINGS

    old = Settings.from_preset("default").to_dict()
    old["export"]["final_calibration_iterations"] = 60
    old["ba"]["iterations"] = 77
    p = tmp_path / "config.yaml"
    p.write_text(yaml.safe_dump(old))
    with caplog.at_level(logging.WARNING, logger="colmap_vggtgs.config"):
        s = Settings.from_yaml(p)
    assert s.ba.iterations == 77 and not hasattr(s.export, "final_calibration_iterations")
    assert "export.final_calibration_iterations" in RETIRED_SETTINGS
    assert any("retired setting export.final_calibration_iterations" in r.getMessage() for r in caplog.records)
    # a misspelt setting is still an error
    with pytest.raises(ConfigError, match="unknown setting 'export.final_calibration_iteration'"):
        Settings().merged({"export": {"final_calibration_iteration": 3}})


def test_unknown_preset_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match="unknown preset"):
        Settings.from_preset("ultra")
    p = tmp_path / "bad.yaml"
    p.write_text("ba: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        Settings.from_yaml(p)


def test_cpu_settings_fill_only_what_the_user_left_open(tmp_path):
    """On the CPU the pipeline swaps in CPU-sized defaults, but never over a value the user set
    with --set or in a --config file."""
    from colmap_vggtgs.cli.main import _settings_from_args, build_parser
    from colmap_vggtgs.config import CPU_AUTO, adapt_settings_for_cpu

    cfg = tmp_path / "c.yaml"
    cfg.write_text("ba:\n  iterations: 77\n")
    args = build_parser().parse_args(["reconstruct", "in", "out", "--preset", "paper", "--config", str(cfg),
                                      "--set", "tracking.iterations=12"])
    settings, user_keys = _settings_from_args(args)
    assert {("ba", "iterations"), ("tracking", "iterations")} <= user_keys
    cpu = adapt_settings_for_cpu(settings, user_keys)
    assert cpu.ba.iterations == 77 and cpu.tracking.iterations == 12
    assert cpu.input.max_size == CPU_AUTO["input"]["max_size"]
    assert cpu.ba.views_per_iter == CPU_AUTO["ba"]["views_per_iter"]
    assert settings.input.max_size != CPU_AUTO["input"]["max_size"]  # the paper preset's 640 px
    # the default preset tracks a GPU batch of frames per render call; the CPU keeps 8
    from colmap_vggtgs.config import Settings

    default = Settings.from_preset("default")
    assert default.tracking.batch_size == 64
    assert adapt_settings_for_cpu(default, set()).tracking.batch_size == 8


def test_parse_set_items():
    from colmap_vggtgs.config import parse_set_items

    got = parse_set_items(["ba.iterations=77", "ba.lambda_depth=0.5", "device=cuda:1", "input.max_size=320"],
                          default_section="top")
    assert got == {"ba": {"iterations": 77, "lambda_depth": 0.5}, "top": {"device": "cuda:1"},
                   "input": {"max_size": 320}}
    with pytest.raises(ConfigError, match="SECTION.KEY=VALUE"):
        parse_set_items(["iterations=3"])
    with pytest.raises(ConfigError, match="SECTION.KEY=VALUE"):
        parse_set_items(["ba.iterations"])


def test_exponent_without_dot_is_a_number():
    """PyYAML reads 1e-3 as a string; float settings accept it (--set and config files alike)."""
    from colmap_vggtgs.config import parse_set_items

    s = Settings().merged(parse_set_items(["ba.lr_pose=1e-3", "ba.lr_pp=2E-2"]))
    assert s.ba.lr_pose == 1e-3 and s.ba.lr_pp == 2e-2
    with pytest.raises(ConfigError, match="must be a number"):
        Settings().merged({"ba": {"lr_pose": "fast"}})


def test_on_and_off_are_strings_where_a_setting_is_one(tmp_path):
    """PyYAML reads on / off as booleans; ba.refine_poses takes them as "on" / "off", from
    --set and from config files, and rejects anything outside auto | on | off."""
    from colmap_vggtgs.config import parse_set_items

    assert Settings().ba.refine_poses == "auto"
    for raw, want in (("off", "off"), ("on", "on"), ("false", "off"), ("auto", "auto")):
        assert Settings().merged(parse_set_items([f"ba.refine_poses={raw}"])).ba.refine_poses == want
    p = tmp_path / "c.yaml"
    p.write_text("ba:\n  refine_poses: off\n")
    assert Settings.from_yaml(p).ba.refine_poses == "off"
    with pytest.raises(ConfigError, match="ba.refine_poses must be auto, on or off"):
        Settings().merged(parse_set_items(["ba.refine_poses=sometimes"]))
    with pytest.raises(ConfigError, match="must be a string"):
        Settings().merged({"ba": {"refine_poses": 3}})


def test_every_mode_is_a_literal_and_the_cli_offers_exactly_its_choices():
    """The settings' mode strings are Literal types: validation and the CLI's choices come from them."""
    import dataclasses
    import typing

    from colmap_vggtgs import config
    from colmap_vggtgs.cli.main import build_parser

    assert set(typing.get_args(config.PresetName)) == set(config.PRESETS)
    for section in (config.FrontendSettings, config.BASettings, config.PoseGraphSettings, config.TrackingSettings,
                    config.ExportSettings):
        hints = typing.get_type_hints(section)
        for f in dataclasses.fields(section):
            if isinstance(f.default, str) and hints[f.name] is not typing.Optional[str]:
                assert typing.get_origin(hints[f.name]) is typing.Literal, f"{section.__name__}.{f.name}"
                assert f.default in typing.get_args(hints[f.name])
                with pytest.raises(ConfigError, match="must be"):
                    section(**{f.name: "no-such-mode"}).validate()
    reconstruct = next(a for a in build_parser()._subparsers._group_actions[0].choices.values()
                       if a.prog.endswith("reconstruct"))
    choices = {a.dest: tuple(a.choices) for a in reconstruct._actions if a.choices}
    assert choices["preset"] == typing.get_args(config.PresetName)
    assert choices["device"] == typing.get_args(config.DeviceName)
    assert choices["frontend"] == typing.get_args(config.UserFrontendKind)
    assert choices["camera_model"] == typing.get_args(config.ExportCameraModel)
