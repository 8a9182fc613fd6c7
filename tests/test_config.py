"""Robot and course files: the shipped ones load; malformed ones give one clear line naming the field, exit 2."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from hopper_cli.main import main as hopper_main
from shared.config import CONFIG_DIR, load_course, load_robot
from shared.errors import ConfigError
from shared.typed_config import override

ROBOT = CONFIG_DIR / "robots" / "thesis_leg_v2.toml"
SEED = CONFIG_DIR / "courses" / "seed_parkour.toml"
COURSE0 = CONFIG_DIR / "courses" / "course0.toml"
DROP = ""  # replacement that deletes the matched line

# (case id, kind, base file, regex of the text to replace, replacement, field the error must name)
CASES: list[tuple[str, str, Path, str, str, str]] = [
    ("negative-length", "robot", ROBOT, r"thigh_length_m = 0\.15", "thigh_length_m = -0.15", "geometry.thigh_length_m"),
    ("string-length", "robot", ROBOT, r"thigh_length_m = 0\.15", 'thigh_length_m = "long"', "geometry.thigh_length_m"),
    ("missing-field", "robot", ROBOT, r"shank_length_m = 0\.14.*\n", DROP, "geometry.shank_length_m"),
    ("misspelt-field", "robot", ROBOT, r"thigh_length_m = 0\.15", "thigh_lenght_m = 0.15", "geometry.thigh_lenght_m"),
    ("limits-reversed", "robot", ROBOT, r"pitch_limits_rad = \[.*\]", "pitch_limits_rad = [1.0, -1.0]",
     "geometry.pitch_limits_rad"),
    ("limits-one-element", "robot", ROBOT, r"pitch_limits_rad = \[.*\]", "pitch_limits_rad = [1.0]",
     "geometry.pitch_limits_rad"),
    ("duplicate-servo-id", "robot", ROBOT, r"\[servos\.knee\]\nid = 1", "[servos.knee]\nid = 9", "servos.knee.id"),
    ("servo-id-range", "robot", ROBOT, r"\[servos\.hip\]\nid = 9", "[servos.hip]\nid = 200", "servos.hip.id"),
    ("servo-sign-zero", "robot", ROBOT, r"\[servos\.hip\]\nid = 9\ngear_ratio = 1\.0\nsign = 1",
     "[servos.hip]\nid = 9\ngear_ratio = 1.0\nsign = 0", "servos.hip.sign"),
    ("safe-mode-choice", "robot", ROBOT, r'safe_mode = "damping"', 'safe_mode = "explode"', "servos.safe_mode"),
    ("negative-gain", "robot", ROBOT, r"kp = \[11\.0, 9\.0\]", "kp = [11.0, -9.0]", "states.staging.kp[1]"),
    ("gain-wrong-length", "robot", ROBOT, r"kd = \[0\.3, 0\.5\]", "kd = [0.3]", "states.staging.kd"),
    ("rate-zero", "robot", ROBOT, r"rate_hz = 130\.0", "rate_hz = 0", "control.rate_hz"),
    ("rate-nan", "robot", ROBOT, r"rate_hz = 130\.0", "rate_hz = nan", "control.rate_hz"),
    ("trigger-choice", "robot", ROBOT, r'trigger = "estimate"', 'trigger = "sometimes"', "control.trigger"),
    ("bool-as-string", "robot", ROBOT, r"backflip = false", 'backflip = "no"', "control.backflip"),
    ("even-window", "robot", ROBOT, r"velocity_window = 5", "velocity_window = 4", "estimator.velocity_window"),
    ("t-min-above-max", "robot", ROBOT, r"t_min_s = 0\.2", "t_min_s = 5.0", "planner.t_min_s"),
    ("launch-r-min-above-max", "robot", ROBOT, r"launch_r_min_m = 0\.12", "launch_r_min_m = 0.2",
     "triggers.launch_r_min_m"),
    ("zero-inertia", "robot", ROBOT, r"inertia_kgm2 = \[0\.0012629, ", "inertia_kgm2 = [0.0, ",
     "masses.thigh.inertia_kgm2[0]"),
    ("missing-section", "robot", ROBOT, r"\[contact\][^\n]*\n(?:[a-z_]+ = [^\n]*\n)+", DROP, "contact"),
    ("float-substeps", "robot", ROBOT, r"substeps = 4", "substeps = 1.5", "sim.substeps"),
    ("aux-choice", "robot", ROBOT, r"\[servos\.pitch_encoder\]\nservo = \"hip\"\naux = 1",
     '[servos.pitch_encoder]\nservo = "hip"\naux = 3', "servos.pitch_encoder.aux"),
    ("name-not-string", "robot", ROBOT, r'name = "thesis_leg_v2"', "name = 5", "name"),
    ("toml-syntax", "robot", ROBOT, r"\[geometry\]", "[geometry", "<toml>"),
    ("goal-before-start", "course", SEED, r"goal_x_m = 7\.2", "goal_x_m = -1.0", "goal_x_m"),
    ("negative-height", "course", SEED, r"height_m = 0\.10, width_m = 0\.1 \}", "height_m = -0.1, width_m = 0.1 }",
     "obstacles[0].height_m"),
    ("overlapping-obstacles", "course", COURSE0, r"obstacles = \[.*\]",
     "obstacles = [{ x_m = 0.7, height_m = 0.2, width_m = 0.1 }, { x_m = 0.72, height_m = 0.1, width_m = 0.1 }]",
     "obstacles[1].x_m"),
    ("zero-half-width", "course", SEED, r"half_width_m = 0\.30", "half_width_m = 0.0", "restricted[0].half_width_m"),
    ("zero-jumps", "course", SEED, r"n_jumps = 12", "n_jumps = 0", "n_jumps"),
    ("negative-margin", "course", SEED, r"edge_margin_m = 0\.03", "edge_margin_m = -0.01", "edge_margin_m"),
    ("course-missing-name", "course", SEED, r'name = "seed_parkour"\n', DROP, "name"),
    ("obstacles-not-array", "course", COURSE0, r"obstacles = \[.*\]", 'obstacles = "box"', "obstacles"),
    ("obstacle-unknown-key", "course", COURSE0, r"width_m = 0\.1 \}", "width_m = 0.1, depth_m = 0.1 }",
     "obstacles[0].depth_m"),
    ("goal-in-restricted", "course", SEED, r"goal_x_m = 7\.2", "goal_x_m = 2.0", "goal_x_m"),
    ("start-on-obstacle", "course", COURSE0, r"start_x_m = 0\.0", "start_x_m = 0.68", "obstacles[0].x_m"),
    # a box narrower than twice edge_margin_m is valid since issue 18 (one to clear, not to land on)
    ("obstacle-wider-than-a-lap", "course", COURSE0, r"width_m = 0\.1 \}", "width_m = 1e300 }", "obstacles[0].width_m"),
    ("obstacle-1e300-high", "course", COURSE0, r"height_m = 0\.2", "height_m = 1e300", "obstacles[0].height_m"),
    ("goal-1e308", "course", COURSE0, r"goal_x_m = 1\.4", "goal_x_m = 1e308", "goal_x_m"),
    ("goal-50m-on-one-lap", "course", COURSE0, r"goal_x_m = 1\.4", "goal_x_m = 50.0", "goal_x_m"),
    ("start-on-no-box", "course", COURSE0, r"start_x_m = 0\.0", "start_x_m = 0.0\nstart_z_m = 0.2", "start_z_m"),
    ("course-toml-syntax", "course", COURSE0, r"n_jumps = 3", "n_jumps = = 3", "<toml>"),
]


def _write_case(tmp_path: Path, case: str, base: Path, pattern: str, repl: str) -> Path:
    text = base.read_text(encoding="utf-8")
    new, n = re.subn(pattern, repl, text, count=1)
    assert n == 1, f"{case}: pattern {pattern!r} not found in {base.name} (did the shipped file change?)"
    path = tmp_path / f"{case}.toml"
    path.write_text(new, encoding="utf-8")
    return path


def test_enough_cases() -> None:
    assert len(CASES) >= 20
    assert len({c[0] for c in CASES}) == len(CASES)


def test_shipped_files_load() -> None:
    robot = load_robot(ROBOT)
    assert robot.name == "thesis_leg_v2" and robot.geometry.thigh_length_m == 0.15
    for name in ("course0", "course1", "seed_parkour"):
        course = load_course(CONFIG_DIR / "courses" / f"{name}.toml")
        assert course.name == name
    assert len(load_course(SEED).obstacles) == 6 and len(load_course(SEED).restricted) == 4


@pytest.mark.parametrize("spec", CASES, ids=[c[0] for c in CASES])
def test_malformed_file_names_field_and_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                               spec: tuple[str, str, Path, str, str, str]) -> None:
    case, kind, base, pattern, repl, field = spec
    path = _write_case(tmp_path, case, base, pattern, repl)
    loader = load_robot if kind == "robot" else load_course
    with pytest.raises(ConfigError) as ei:
        loader(path)
    assert ei.value.field == field, str(ei.value)
    assert ei.value.source == str(path)

    assert hopper_main(["config", "check", "--kind", kind, str(path)]) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert field in lines[0] and str(path) in lines[0] and "Traceback" not in err
    assert out == ""


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe\x00name = 1")
    with pytest.raises(ConfigError) as ei:
        load_robot(path)
    assert ei.value.field == "<file>" and "UTF-8" in str(ei.value)


def test_missing_file_is_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_course(tmp_path / "nope.toml")


def test_cli_override_errors_name_field() -> None:
    robot = load_robot(ROBOT)
    assert override(robot, "control.rate_hz", "500").control.rate_hz == 500.0
    with pytest.raises(ConfigError) as ei:
        override(robot, "control.rate_hz", "-1")
    assert ei.value.field == "control.rate_hz" and ei.value.source == "cli"
    with pytest.raises(ConfigError, match="no such config field"):
        override(robot, "control.nope", "1")


def test_console_script_exit_codes(tmp_path: Path) -> None:
    """The real ``hopper`` process: exit 0 for good files, 2 with one line and no traceback for a bad one."""
    hopper = str(Path(sys.executable).parent / "hopper")
    ok = subprocess.run([hopper, "config", "check", "thesis_leg_v2", "seed_parkour"], capture_output=True,
                        text=True, timeout=60, check=False)
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.count("ok:") == 2
    bad = _write_case(tmp_path, "rate-zero", ROBOT, r"rate_hz = 130\.0", "rate_hz = 0")
    res = subprocess.run([hopper, "config", "check", str(bad)], capture_output=True, text=True, timeout=60,
                         check=False)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and "control.rate_hz" in res.stderr and "Traceback" not in res.stderr


def test_extends_layers_a_file_over_its_base(tmp_path: Path) -> None:
    base = CONFIG_DIR / "robots" / "thesis_leg_v2.toml"
    f = tmp_path / "tuned.toml"
    f.write_text(f'extends = "{base}"\nname = "tuned"\n[control]\nfeedback = "replan"\n')
    robot, thesis = load_robot(f), load_robot(base)
    assert robot.name == "tuned" and robot.control.feedback == "replan"
    assert robot.control.rate_hz == thesis.control.rate_hz and robot.geometry == thesis.geometry


@pytest.mark.parametrize(("text", "field"), [
    ('extends = "nowhere.toml"\n', "extends"),
    ("extends = 3\n", "extends"),
    ('extends = "self.toml"\n', "extends"),
])
def test_bad_extends_names_the_field(tmp_path: Path, text: str, field: str) -> None:
    f = tmp_path / "self.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_robot(f)
    assert info.value.field == field and str(f) in str(info.value)
