"""Matcher options: the chosen matcher's own config set by name, from code, the command
line and ROS parameters, with clear errors for bad names and values."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import BAGS
from test_coherence import cube_cloud
from test_coherence_windows import ROW, row_of_tags

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.matching import configured_matcher, get_matcher
from rf_annotate_core.pipeline import PipelineConfig, SceneAnnotator, match_scene


def test_options_set_fields_of_the_matcher_config_and_leave_the_registry_alone():
    base = get_matcher('coherent')
    tuned = configured_matcher('coherent', {'temperature': 2, 'facing.weight': 0,
                                            'full_tracks': 3.0, 'hidden_face_sigma_m': 0})
    cfg = tuned.config  # type: ignore[attr-defined]
    assert cfg.temperature == 2.0
    assert isinstance(cfg.temperature, float)
    assert cfg.facing.weight == 0.0
    assert cfg.full_tracks == 3
    assert isinstance(cfg.full_tracks, int)
    assert cfg.hidden_face_sigma_m == 0.0
    assert cfg.facing.sigma_db == base.config.facing.sigma_db  # type: ignore[attr-defined]
    assert base.config.temperature == 4.0  # type: ignore[attr-defined]
    assert get_matcher('coherent') is base
    assert configured_matcher('coherent', {}) is base
    turned = configured_matcher('coherent', {'up_world': [0, 1, 0]})  # JSON gives a list
    assert turned.config.up_world == (0, 1, 0)  # type: ignore[attr-defined]
    assert configured_matcher('paper') is get_matcher('paper')


@pytest.mark.parametrize(('options', 'message'), [
    ({'temprature': 2}, r"matcher 'coherent': unknown option 'temprature'; the options are: "
                        r'.*\btemperature\b'),
    ({'facing.wieght': 0}, r"matcher 'coherent' facing: unknown option 'wieght'.*\bweight\b"),
    ({'facing': 0}, r"option 'facing' holds options: give facing.NAME=VALUE"),
    ({'temperature.x': 1}, r"option 'temperature.x' has no sub-options"),
    ({'temperature': 'hot'}, r"option 'temperature' must be a float \(default 4.0\), got 'hot'"),
    ({'temperature': True}, r"option 'temperature' must be a float"),
    ({'full_tracks': 2.5}, r"option 'full_tracks' must be a int \(default 6\), got 2.5"),
    ({'temperature': -1}, r'temperature > 0'),
])
def test_bad_options_are_refused_naming_the_option(options, message):
    with pytest.raises(ConfigError, match=message):
        configured_matcher('coherent', options)


def test_a_matcher_without_a_config_refuses_options_and_unknown_matchers_are_named():
    with pytest.raises(ConfigError, match=r"Matcher 'paper' takes no options \(got quantile\)"):
        configured_matcher('paper', {'quantile': 0.5})
    with pytest.raises(ConfigError, match=r"Unknown matcher 'cohrent'"):
        configured_matcher('cohrent', {'temperature': 2})


def test_the_pipeline_config_checks_its_matcher_options_when_it_is_made():
    with pytest.raises(ConfigError, match="unknown option 'temprature'"):
        PipelineConfig(matcher_options={'temprature': 2})
    with pytest.raises(ConfigError, match="'paper' takes no options"):
        PipelineConfig(matcher='paper', matcher_options={'temperature': 2})
    annotator = SceneAnnotator(PipelineConfig(matcher_options={'temperature': 2}))
    assert annotator._matcher.config.temperature == 2.0  # type: ignore[attr-defined]


@dataclass(frozen=True)
class _Track:
    track_id: int
    centroid: np.ndarray
    points: np.ndarray


def test_a_lower_temperature_sharpens_every_confidence_by_its_ratio():
    """confidence = 1 / (1 + exp(-Delta / T)): with the same pairs, the logit at T = 2 is
    twice that at T = 4 (to rounding of the logit near 0 or 1; pairs at 1.0 are skipped)."""
    inputs, _tags = row_of_tags(3, hopping=True)
    tracks = [_Track(i + 1, c, cube_cloud(c, seed=i)) for i, c in enumerate(ROW)]
    stamps = np.asarray(inputs.frame_stamps_ns)
    antenna = np.asarray(inputs.antenna_positions)
    default = match_scene(PipelineConfig(), tracks, inputs.reads, stamps, antenna)
    sharp = match_scene(PipelineConfig(matcher_options={'temperature': 2.0}), tracks,
                        inputs.reads, stamps, antenna)
    assert sharp.epc_of_track == default.epc_of_track
    assert len(default.epc_of_track) == 3
    logits = [(math.log(c / (1 - c)), math.log(sharp.confidence_of_track[t]
                                                / (1 - sharp.confidence_of_track[t])))
              for t, c in default.confidence_of_track.items() if 0.5 < c < 0.999]
    assert logits, default.confidence_of_track
    for at_4, at_2 in logits:
        assert at_2 == pytest.approx(2 * at_4, rel=1e-6)
    # a matcher asked for by name does not take the configured matcher's options
    other = match_scene(PipelineConfig(matcher_options={'temperature': 2.0}), tracks,
                        inputs.reads, stamps, antenna, matcher='paper')
    assert other.matcher == 'paper'


def _annotate(out, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, '-m', 'rf_annotate_core.cli', 'annotate',
                           str(BAGS / 'free'), '--out', str(out), '--no-progress', *args],
                          capture_output=True, text=True, check=False, timeout=120)


def test_the_command_line_names_a_bad_matcher_option_before_any_work(tmp_path):
    out = tmp_path / 'out'
    proc = _annotate(out, '--matcher-option', 'temprature=2')
    assert proc.returncode != 0
    assert "unknown option 'temprature'" in proc.stderr
    assert 'Traceback' not in proc.stderr
    assert not out.exists()
    proc = _annotate(out, '--matcher-option', 'temperature')
    assert proc.returncode != 0
    assert "--matcher-option 'temperature': expected KEY=VALUE" in proc.stderr


def test_the_command_line_sets_the_antenna_boresight():
    import argparse

    from rf_annotate_core.commands import annotate

    parser = argparse.ArgumentParser()
    annotate.add_arguments(parser)
    default = annotate._config(parser.parse_args(['bag', '--out', 'o']))
    assert default.antenna_boresight == (1.0, 0.0, 0.0)
    turned = annotate._config(parser.parse_args(['bag', '--out', 'o',
                                                 '--antenna-boresight', '0', '0', '1']))
    assert turned.antenna_boresight == (0.0, 0.0, 1.0)
