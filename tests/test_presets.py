"""Every shipped preset loads strictly and round-trips; --config and ``slamscale config`` use them."""

from __future__ import annotations

import json
import tomllib

import pytest

from slamscale.cli import main
from slamscale.cli.config_commands import CONFIG_KINDS, config_class
from slamscale.config import PRESET_DIR, dump_config, from_mapping, load_preset, preset_names, to_mapping

PRESETS = [(kind, name) for kind in sorted(CONFIG_KINDS) for name in preset_names(kind)]


def test_every_preset_folder_is_a_known_kind_and_every_kind_has_presets():
    assert sorted(p.name for p in PRESET_DIR.iterdir() if p.is_dir()) == sorted(CONFIG_KINDS)
    assert all(preset_names(kind) for kind in CONFIG_KINDS)


@pytest.mark.parametrize("kind, name", PRESETS)
def test_preset_round_trips(kind, name):
    cls = config_class(kind)
    config = load_preset(cls, kind, name)
    assert from_mapping(cls, to_mapping(config)) == config
    assert from_mapping(cls, json.loads(dump_config(config, "json"))) == config
    assert from_mapping(cls, tomllib.loads(dump_config(config, "toml"))) == config


def test_presets_say_what_they_change():
    pipeline = config_class("pipeline")
    assert load_preset(pipeline, "pipeline", "default") == pipeline()
    assert to_mapping(load_preset(pipeline, "pipeline", "batch"))["mapping"]["backend"] == "batch"
    assert to_mapping(load_preset(pipeline, "pipeline", "af-lock"))["dff"]["method"] == "af-lock"
    assert load_preset(pipeline, "pipeline", "tum-n900").synthetic_focus.enabled
    assert load_preset(pipeline, "pipeline", "tum-kinect").tracker.rolling_shutter_readout_s == 0.025
    assert load_preset(pipeline, "pipeline", "refind").mapping.refind.enabled
    study = config_class("study")
    assert study.full() == study() and study.quick().n_phones == 2


def test_config_show_prints_a_loadable_effective_config(capsys, tmp_path):
    assert main(["config", "--show", "--config", "af-lock"]) == 0
    text = capsys.readouterr().out
    (tmp_path / "mine.toml").write_text(text)
    assert main(["config", "--show", "--config", str(tmp_path / "mine.toml"), "--format", "json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown == to_mapping(load_preset(config_class("pipeline"), "pipeline", "af-lock"))
    assert main(["config", "--list"]) == 0
    assert "tum-n900" in capsys.readouterr().out


def test_a_bad_config_is_one_line_and_exit_1(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('mode = "deterministic"\n[dff]\nmethd = "sweep"\n')
    assert main(["run", str(tmp_path), "--config", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad.toml: dff: unknown key(s) ['methd']" in err
    assert main(["simulate", "--out", str(tmp_path / "s"), "--config", "nope"]) == 1
    assert "no simulate preset named 'nope' (presets: default, ideal-actuator" in capsys.readouterr().err
    assert main(["study", "--full", "--config", "quick"]) == 1


def test_flags_override_the_config():
    from argparse import Namespace

    from slamscale.cli.pipeline_commands import _pipeline_config

    base = Namespace(config="tum-n900", mapping=None, dff_method=None, max_frames=None, synthetic_focus=None)
    config = _pipeline_config(base)
    assert config.synthetic_focus.enabled and to_mapping(config)["mapping"]["backend"] == "incremental"
    flags = Namespace(config="batch", mapping=None, dff_method="af-lock", max_frames=7, synthetic_focus="rpi3")
    m = to_mapping(_pipeline_config(flags))
    assert (m["mapping"]["backend"], m["dff"]["method"], m["max_frames"]) == ("batch", "af-lock", 7)
    assert m["synthetic_focus"]["enabled"] and m["synthetic_focus"]["module"] == "rpi3"


def test_the_command_line_choices_are_the_enums():
    from slamscale import cli
    from slamscale.focus_events import DffMethod
    from tracker.local_mapping import BackendKind
    from tracker.mapping_worker import MappingMode
    from tracker.pipeline import DffReadingPolicy

    for choices, enum_type in ((cli.BACKENDS, BackendKind), (cli.MAPPING_MODES, MappingMode),
                               (cli.DFF_METHODS, DffMethod), (cli.DFF_READINGS, DffReadingPolicy)):
        assert list(choices) == [m.value for m in enum_type] and all(m.value in choices for m in enum_type)
        assert "not-a-choice" not in choices
