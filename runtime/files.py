"""Reading the project's files from disk: scenarios, robot files and formation files (the parsing and
validation is in shared.config, which does no I/O)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from shared.config import (
    ConfigError,
    FormationFile,
    RobotConfig,
    Scenario,
    parse_formation_file,
    parse_robot_config,
    parse_scenario,
)
from shared.formations import BUILTIN_SHAPES, builtin
from shared.geometry import RobotParams

CONFIG_DIR = Path(__file__).resolve().parent / "configs"  # (a link to the checkout's configs/)
SCENARIO_DIR = CONFIG_DIR / "scenarios"
FORMATION_DIR = CONFIG_DIR / "formations"


def resolve(name_or_path: str | Path) -> Path:
    """A path as given, or the name of a bundled scenario (``swarm_obstacle``)."""
    path = Path(name_or_path)
    if path.exists() or path.suffix == ".toml" or len(path.parts) > 1:
        return path
    return SCENARIO_DIR / f"{name_or_path}.toml"


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Read and validate a scenario; every problem is a ConfigError naming the file."""
    path = resolve(name_or_path)
    if not path.exists():
        known = ", ".join(bundled_scenarios())
        raise ConfigError(str(path), "", "no such file", f"give a path or one of: {known}")
    data = _read_toml(path)
    robots = data.get("robots")
    count = len(robots) if isinstance(robots, list) else 1  # (parse_scenario reports a bad list)
    formations = {name: entry.formation for name, entry in formation_catalog(count).items()}
    return parse_scenario(data, str(path), path.stem, formations)


def bundled_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_robot_config(path: Path | None) -> RobotConfig:
    """A robot file (`swarm peer --robot-config`); None gives the defaults (a JetBot)."""
    if path is None:
        return parse_robot_config({}, "<defaults>")
    return parse_robot_config(_read_toml(path), str(path))


def _read_toml(path: Path) -> dict[str, Any]:
    source = str(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(source, "", f"cannot be read ({exc})", "check the file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "", f"is not valid TOML ({exc})", "fix the syntax at that line") from None


def formation_catalog(
    count: int, robot: RobotParams | None = None, folder: Path = FORMATION_DIR, spacing_m: float = 0.4
) -> dict[str, FormationFile]:
    """Every formation an operator can choose for `count` robots: the built-in shapes at `spacing_m`,
    then the files in configs/formations that have enough slots (a file with too few is left out; a
    broken file raises its ConfigError)."""
    robot = robot or RobotParams()
    count = max(count, 1)
    catalog = {
        shape: FormationFile(shape, f"built-in {shape}, {spacing_m:g} m", builtin(shape, count, spacing_m))
        for shape in BUILTIN_SHAPES
    }
    for path in sorted(folder.glob("*.toml")):
        entry = parse_formation_file(_read_toml(path), str(path), count, path.stem, robot)
        if entry.formation.size >= count:
            catalog[entry.name] = entry
    return catalog
