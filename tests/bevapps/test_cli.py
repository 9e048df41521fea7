"""The command line: every sub-command registers, and parsing imports neither torch nor rerun."""

from __future__ import annotations

import subprocess
import sys

from bevapps.cli import COMMAND_MODULES, build_parser


def test_help_lists_every_command():
    parser = build_parser()
    names = set(parser._subparsers._group_actions[0].choices)
    for expected in ("demo", "rasterise", "track", "eval-track", "bench", "replay"):
        assert expected in names


def test_parsing_imports_neither_torch_nor_rerun():
    code = ("import sys; from bevapps.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('torch', 'rerun') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", f"importing the commands pulled in {out.strip()} ({COMMAND_MODULES})"


def _choices(parser, command: str, option: str):
    sub = parser._subparsers._group_actions[0].choices[command]
    return next(a.choices for a in sub._actions if option in a.option_strings)


def test_choices_are_the_library_names():
    from bevapps.choices import FORECAST_SOURCES, TRACK_ORIGINS, TRACK_SOURCES
    from bevapps.forecasting.forecasters import FORECAST_METHODS
    from bevapps.kitti import SOURCES
    from forecast.baselines import BASELINES

    parser = build_parser()
    assert _choices(parser, "track", "--source") == TRACK_SOURCES == (*SOURCES, "monolayout")
    assert _choices(parser, "forecast", "--source") == FORECAST_SOURCES == TRACK_SOURCES
    assert _choices(parser, "eval-forecast", "--online") == FORECAST_SOURCES
    assert _choices(parser, "export-infer", "--tracks") == TRACK_ORIGINS == ("labels", "results")
    assert _choices(parser, "forecast", "--method") == FORECAST_METHODS == ("model", *BASELINES)
    assert FORECAST_METHODS == ("model", "cv-least-squares", "constant-velocity", "kalman-cv", "ctrv")


def test_every_preset_the_command_line_offers_is_a_tracker_preset():
    from bevapps.tracking_run import RUN_PRESETS
    from tracking import preset

    parser = build_parser()
    names = {*_choices(parser, "track", "--preset"), *_choices(parser, "eval-forecast", "--preset")}
    assert names == set(RUN_PRESETS) == {"paper", "default", "monolayout"}
    for name in names:
        assert preset(name) == RUN_PRESETS[name].tracker
