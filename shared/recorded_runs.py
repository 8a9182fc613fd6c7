"""Readers for the thesis' recorded runs (../shared/data/thesis_runs, formats in its README).

Nothing here copies data into the repo: callers pass the run folder.  :func:`shared_dir` finds the
reference folder beside the repo (or ``$HOPPER_SHARED_DIR``) and returns None when it is absent, so
tests can skip with a clear reason.
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shared.config import PlannerModel
from shared.errors import ConfigError
from shared.flight import FlightModel

REPO_ROOT = Path(__file__).resolve().parent.parent
ENCODER_COLUMNS = (
    "time",
    "phase",
    "pitch_pos",
    "yaw_pos",
    "Hip",
    "Knee",
    "pitch_vel",
    "yaw_vel",
    "Hip_vel",
    "Knee_vel",
)


def shared_dir() -> Path | None:
    """The reference folder ``../shared`` beside the repo, or ``$HOPPER_SHARED_DIR``; None if absent."""
    env = os.environ.get("HOPPER_SHARED_DIR")
    cand = Path(env) if env else REPO_ROOT.parent / "shared"
    return cand if (cand / "data" / "thesis_runs").is_dir() else None


def thesis_runs_dir() -> Path | None:
    d = shared_dir()
    return d / "data" / "thesis_runs" if d else None


@dataclass(frozen=True)
class EncoderLog:
    """The encoder CSV: one row per control cycle (rad, rad/s, s)."""

    time: np.ndarray
    phase: list[str]
    pitch_pos: np.ndarray
    yaw_pos: np.ndarray
    hip: np.ndarray
    knee: np.ndarray
    hip_vel: np.ndarray
    knee_vel: np.ndarray
    pitch_vel: np.ndarray | None = None  # as logged: always 0 (the boom encoder driver reported no speed)
    yaw_vel: np.ndarray | None = None


@dataclass(frozen=True)
class MotorRecord:
    """record.csv: measured and commanded joint values per cycle (rad, rad/s, Nm)."""

    t: np.ndarray
    hip_pos: np.ndarray
    hip_vel: np.ndarray
    hip_tau: np.ndarray
    knee_pos: np.ndarray
    knee_vel: np.ndarray
    knee_tau: np.ndarray
    hip_tau_des: np.ndarray
    knee_tau_des: np.ndarray
    phase: list[str]


@dataclass(frozen=True)
class ThesisRun:
    name: str
    encoder: EncoderLog | None
    record: MotorRecord | None


def _read_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ConfigError(str(path), "empty CSV file")
    return rows[0], rows[1:]


def load_encoder_csv(path: str | Path) -> EncoderLog:
    """Read an encoder CSV; handles the duplicated ``phase`` header of the ``robot_*`` files."""
    p = Path(path)
    header, rows = _read_rows(p)
    if len(header) == len(ENCODER_COLUMNS) + 1 and header.count("phase") == 2:
        header = header[:3] + header[4:]
    if tuple(header) != ENCODER_COLUMNS:
        raise ConfigError(str(p), f"unexpected encoder CSV header {header}")
    cols = list(zip(*rows))

    def num(i: int) -> np.ndarray:
        return np.array([float(v) for v in cols[i]])

    return EncoderLog(
        time=num(0),
        phase=list(cols[1]),
        pitch_pos=num(2),
        yaw_pos=num(3),
        hip=num(4),
        knee=num(5),
        hip_vel=num(8),
        knee_vel=num(9),
        pitch_vel=num(6),
        yaw_vel=num(7),
    )


def load_record_csv(path: str | Path) -> MotorRecord:
    """Read record.csv (the last row's empty phase is kept as '')."""
    p = Path(path)
    header, rows = _read_rows(p)
    idx = {h: i for i, h in enumerate(header)}
    try:

        def num(name: str) -> np.ndarray:
            return np.array([float(r[idx[name]]) for r in rows])

        return MotorRecord(
            t=num("t"),
            hip_pos=num("Hip_pos_msr"),
            hip_vel=num("Hip_vel_msr"),
            hip_tau=num("Hip_tau_msr"),
            knee_pos=num("Knee_pos_msr"),
            knee_vel=num("Knee_vel_msr"),
            knee_tau=num("Knee_tau_msr"),
            hip_tau_des=num("Hip_tau_des"),
            knee_tau_des=num("Knee_tau_des"),
            phase=[r[idx["phase::i"]] for r in rows],
        )
    except KeyError as exc:
        raise ConfigError(str(p), f"missing column {exc.args[0]}") from None


def load_run(run_dir: str | Path) -> ThesisRun:
    """Load a run folder: ``<name>.csv`` (or the one non-record CSV) and ``record.csv`` when present."""
    d = Path(run_dir)
    if not d.is_dir():
        raise ConfigError("RUN_DIR", "not a directory", str(d))
    record = d / "record.csv"
    encoders = sorted(p for p in d.glob("*.csv") if p.name != "record.csv")
    if not encoders and not record.exists():
        raise ConfigError("RUN_DIR", "holds no encoder CSV and no record.csv", str(d))
    enc_path = d / f"{d.name}.csv"
    if not enc_path.exists() and encoders:
        enc_path = encoders[0]
    return ThesisRun(
        name=d.name,
        encoder=load_encoder_csv(enc_path) if enc_path.exists() else None,
        record=load_record_csv(record) if record.exists() else None,
    )


def load_plans(path: str | Path) -> dict[str, Any]:
    """plans.json as a dict (``courses`` -> id -> t, v, launch_angle_deg, contact_x, ...)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(str(p), f"cannot read plans: {exc}") from None
    if not isinstance(data, dict) or "courses" not in data:
        raise ConfigError(str(p), "no 'courses' table")
    return data


def course_for_run(plans: dict[str, Any], run_name: str) -> str | None:
    """The plans.json course id whose ``runs`` list names ``run_name``."""
    for cid, c in plans["courses"].items():
        if run_name in c.get("runs", []):
            return str(cid)
    return None


def chain_contacts(t_s: list[float], v_mps: list[float], launch_deg: list[float], pm: PlannerModel,
                   x0_m: float = 0.0) -> list[float]:
    """Contact x (m) of a plan chained from its t, v and launch angles with the planner model (ROBOT_FACTS §10a).

    plans.json rounds ``contact_x`` to 1e-6 m, which moves the thesis feedback's forces by up to 6e-6 Nm;
    chaining at full precision reproduces the logged commands to < 1e-6 Nm.
    """
    fm = FlightModel.from_config(pm)
    xs = [x0_m]
    for t, v, ang in zip(t_s, v_mps, launch_deg):
        xs.append(fm.landing_x(xs[-1], math.radians(ang), v, t))
    return xs
