"""Server settings from PARTICLEPOSE_<SETTING> environment variables, between the file and the flags."""
from __future__ import annotations

import argparse

import pytest

from server.settings import ConfigError, add_arguments, config_from_args


def parse(argv):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(argv)


def test_environment_overrides_the_file_and_flags_override_the_environment(tmp_path):
    (tmp_path / "c.toml").write_text('port = 6000\nmax_queue_size = 5\nbf16 = false\n')
    env = {"PARTICLEPOSE_PORT": "6100", "PARTICLEPOSE_BF16": "true", "PARTICLEPOSE_MAX_QUEUE_DELAY_MS": "2.5",
           "PARTICLEPOSE_CACHE_DIR": "/elsewhere"}  # not a server setting: ignored
    config = config_from_args(parse(["--config", str(tmp_path / "c.toml")]), env)
    assert (config.port, config.max_queue_size, config.bf16, config.max_queue_delay_ms) == (6100, 5, True, 2.5)
    flagged = config_from_args(parse(["--config", str(tmp_path / "c.toml"), "--port", "6200", "--no-bf16"]), env)
    assert (flagged.port, flagged.bf16) == (6200, False)


@pytest.mark.parametrize("var, value", [("PARTICLEPOSE_PORT", "fifty"), ("PARTICLEPOSE_LATENT_CACHE", "maybe"),
                                        ("PARTICLEPOSE_GRACE_S", "")])
def test_a_badly_typed_variable_names_itself(var, value):
    with pytest.raises(ConfigError, match=var):
        config_from_args(parse([]), {var: value})


def test_environment_values_are_validated_like_any_other():
    with pytest.raises(ConfigError, match="max_queue_size"):
        config_from_args(parse([]), {"PARTICLEPOSE_MAX_QUEUE_SIZE": "0"})


@pytest.mark.parametrize("text, named", [("noise_scal=0.1", "noise_scal"), ("rank_units=radians", "rank_units"),
                                          ("steps=many", "steps")])
def test_a_bad_sampler_setting_is_refused_naming_it(text, named):
    with pytest.raises(ConfigError, match=f"sampler: .*{named}"):
        config_from_args(parse(["--sampler", text]), {})


def test_the_sampler_setting_reaches_the_estimator(make_server):
    server = make_server(start=False, sampler="noise_scale=0.01,rank_units=score")
    assert (server.estimator.sampler.noise_scale, server.estimator.sampler.rank_units) == (0.01, "score")
    default = make_server(start=False).estimator
    assert default.sampler.rank_units == "denoising" and default.refine is not None
    assert make_server(start=False, refine=False).estimator.refine is None


def test_an_unknown_preset_is_refused_naming_the_known_ones():
    with pytest.raises(ConfigError, match="unknown preset 'fast': expected one of default, paper"):
        config_from_args(parse(["--preset", "fast"]), {})


def test_refine_and_verify_are_the_presets_unless_set_by_flag_file_or_environment(tmp_path):
    assert (config_from_args(parse(["--preset", "paper"]), {}).refine) is None  # None: the preset's
    flagged = config_from_args(parse(["--preset", "paper", "--refine"]), {})
    assert (flagged.preset, flagged.refine, flagged.verify) == ("paper", True, None)
    env = config_from_args(parse([]), {"PARTICLEPOSE_PRESET": "paper", "PARTICLEPOSE_VERIFY": "on"})
    assert (env.preset, env.verify) == ("paper", True)
    (tmp_path / "c.toml").write_text('preset = "paper"\nrefine = false\n')
    filed = config_from_args(parse(["--config", str(tmp_path / "c.toml")]), {})
    assert (filed.preset, filed.refine) == ("paper", False)


def test_unset_default_steps_are_the_presets_and_bounded_by_max_steps():
    from server.settings import ServerConfig

    assert ServerConfig().full_search_steps == 25 and ServerConfig(preset="paper").full_search_steps == 100
    assert ServerConfig(preset="paper", default_steps=7).full_search_steps == 7
    with pytest.raises(ConfigError, match="default_steps 100 exceeds max_steps 60"):
        ServerConfig(preset="paper", max_steps=60)
    with pytest.raises(ConfigError, match="default_steps must be ≥ 1, got 0"):
        ServerConfig(default_steps=0)


def test_a_bad_icp_setting_is_refused_naming_it():
    with pytest.raises(ConfigError, match="icp: .*iterations must be ≥ 1"):
        config_from_args(parse(["--icp", "iterations=0"]), {})


def test_the_server_takes_a_second_look_as_its_preset_does_unless_told_not_to(make_server):
    assert config_from_args(parse(["--no-second-look"]), {}).second_look is False
    assert config_from_args(parse([]), {"PARTICLEPOSE_SECOND_LOOK": "off"}).second_look is False
    assert make_server(start=False, second_look=None).estimator.second_look is not None
    assert make_server(start=False, second_look=None, preset="paper").estimator.second_look is None
    assert make_server(start=False, second_look=False).estimator.second_look is None
