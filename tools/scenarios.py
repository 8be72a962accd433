"""Reading scenario files from disk (the parsing and validation is in shared.config)."""

from __future__ import annotations

import tomllib
from pathlib import Path

from shared.config import ConfigError, Scenario, parse_scenario

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "configs" / "scenarios"


def resolve(name_or_path: str | Path) -> Path:
    """A path as given, or the name of a bundled scenario (``swarm_obstacle``)."""
    path = Path(name_or_path)
    if path.exists() or path.suffix == ".toml" or len(path.parts) > 1:
        return path
    return SCENARIO_DIR / f"{name_or_path}.toml"


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Read and validate a scenario; every problem is a ConfigError naming the file."""
    path = resolve(name_or_path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        known = ", ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))
        raise ConfigError(source, "", "no such file", f"give a path or one of: {known}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(source, "", f"cannot be read ({exc})", "check the file") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "", f"is not valid TOML ({exc})", "fix the syntax at that line") from None
    return parse_scenario(data, source, default_name=path.stem)


def bundled_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
