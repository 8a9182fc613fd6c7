"""What ran, carried in the run's own log: MCAP metadata and attachments written by the recorder.

``hopper run`` writes a description file (:func:`describe` -> :func:`write_description`) and passes it to the
recorder (``hopper-recorder --describe FILE``), which puts it into ``run.mcap`` before the first message:

- metadata ``hopper.run``: robot name and file, course name and file, the ``--set`` overrides (JSON), mode
  (sim lockstep / real time / hardware / rehearsal), code version (``git describe``, when available), start
  time (UTC);
- metadata ``hopper.versions``: Python and the versions of the packages the stack runs on;
- attachments ``robot.json`` and ``course.json``: the *effective* robot config (file, ``extends`` and
  overrides applied) and the course, as the typed config's JSON.

:func:`robot_from_log` / :func:`course_from_log` rebuild them (None for logs that carry none), so that
``hopper plot``, ``hopper export --foxglove`` and ``hopper foxglove`` draw what ran.
"""

from __future__ import annotations

import json
import platform
import subprocess
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from shared.config import REPO_ROOT, Course, RobotConfig
from shared.errors import ConfigError, HopperError
from shared.mcap_io import McapLogWriter, read_attachments, read_metadata
from shared.typed_config import build, to_dict

RUN_META = "hopper.run"
VERSIONS_META = "hopper.versions"
ROBOT_ATTACHMENT = "robot.json"
COURSE_ATTACHMENT = "course.json"
SCENARIO_ATTACHMENT = "scenario.json"  # a changing world's scenario (hopper run --scenario)
PACKAGES = ("hopper", "eclipse-zenoh", "moteus", "mujoco", "cvxpy", "numpy", "scipy", "mcap", "msgpack",
            "python-can", "pyscipopt", "highspy", "foxglove-sdk")


def code_version(repo: Path = REPO_ROOT) -> str:
    """``git describe --always --dirty --tags`` of the work tree, or ``unknown`` (no git, not a checkout)."""
    try:
        out = subprocess.run(["git", "-C", str(repo), "describe", "--always", "--dirty", "--tags"],
                             capture_output=True, text=True, timeout=5.0, check=False)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def describe(robot: RobotConfig, course: Course, *, robot_file: Path | str, course_file: Path | str,
             overrides: list[str], mode: str, scenario: Any = None, scenario_file: Path | str = "") -> dict[str, Any]:
    """The description of a run (a JSON-able dict: metadata maps and attachment texts); a changing world's
    ``scenario`` (shared.scenario.Scenario) is named in the metadata and attached."""
    run = {"robot": robot.name, "robot_file": str(robot_file), "course": course.name, "course_file": str(course_file),
           "overrides": json.dumps(overrides), "mode": mode, "code_version": code_version(),
           "started_utc": datetime.now(UTC).isoformat(timespec="seconds")}
    attachments = {ROBOT_ATTACHMENT: json.dumps(to_dict(robot), indent=1),
                   COURSE_ATTACHMENT: json.dumps(to_dict(course), indent=1)}
    if scenario is not None:
        run |= {"scenario": scenario.name, "scenario_file": str(scenario_file)}
        attachments[SCENARIO_ATTACHMENT] = json.dumps(to_dict(scenario), indent=1)
    return {"metadata": {RUN_META: run, VERSIONS_META: package_versions()}, "attachments": attachments}


def write_description(desc: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(desc))


def apply_description(writer: McapLogWriter, path: str | Path) -> None:
    """Write a description file's metadata and attachments into a log (the recorder, at start).

    :raises ConfigError: the file is missing or not a description.
    """
    try:
        desc = json.loads(Path(path).read_text())
        meta, attachments = desc["metadata"], desc["attachments"]
        for name, data in meta.items():
            writer.add_metadata(name, data)
        for name, text in attachments.items():
            writer.add_attachment(name, text.encode())
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ConfigError("--describe", f"not a run description ({type(exc).__name__}: {exc})", str(path),
                          source="cli") from None


def run_metadata(log: str | Path) -> dict[str, str]:
    """The log's ``hopper.run`` metadata (empty if it has none)."""
    return read_metadata(log).get(RUN_META, {})


def _from_log(log: str | Path, name: str, cls: type[Any]) -> Any:
    data = read_attachments(log).get(name)
    if data is None:
        return None
    try:
        return build(cls, json.loads(data))
    except (ValueError, ConfigError) as exc:
        raise HopperError(f"{log}: attachment {name} does not load: {exc}") from None


def robot_from_log(log: str | Path) -> RobotConfig | None:
    """The effective robot config the run used, from its log (None: the log carries none)."""
    robot: RobotConfig | None = _from_log(log, ROBOT_ATTACHMENT, RobotConfig)
    return robot


def course_from_log(log: str | Path) -> Course | None:
    """The course the run used, from its log (None: the log carries none)."""
    course: Course | None = _from_log(log, COURSE_ATTACHMENT, Course)
    return course


def scenario_from_log(log: str | Path) -> Any:
    """The changing world's scenario a run played (``shared.scenario.Scenario``), or None."""
    from shared.scenario import Scenario  # late: shared.scenario needs shared.config, which is all this module needs

    return _from_log(log, SCENARIO_ATTACHMENT, Scenario)
