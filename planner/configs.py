"""Where the shipped configurations are, and the names they answer to.

``configs/`` of the checkout is installed as the package ``atugv_configs`` (pyproject), so an
installed ``atugv`` outside the checkout finds its vehicles and scenarios by name too.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from planner.errors import BadInput


@lru_cache(maxsize=1)
def config_dir() -> Path:
    """The folder of the shipped configurations (package data, or the checkout's ``configs/``)."""
    try:
        from importlib.resources import files

        found = Path(str(files("atugv_configs")))
        if (found / "vehicles").is_dir():
            return found
    except (ModuleNotFoundError, TypeError):
        pass
    return Path(__file__).resolve().parent.parent / "configs"


def shipped_names(kind: str) -> list[str]:
    """Names of the shipped ``kind`` files (``vehicles``, ``scenarios``)."""
    return sorted(p.stem for p in (config_dir() / kind).glob("*.toml"))


def scenario_path(spec: str | Path, where: str = "scenario") -> Path:
    """A request file: an existing path, or the name of a shipped scenario."""
    path = Path(spec)
    if path.is_file():
        return path
    text = str(spec)
    if "/" in text or text.endswith((".toml", ".json")):
        raise BadInput(f"{text}: file not found")
    named = config_dir() / "scenarios" / f"{text}.toml"
    if named.is_file():
        return named
    raise BadInput(f"{where}: '{text}' is neither a file nor a shipped scenario ({', '.join(shipped_names('scenarios'))})")


@lru_cache(maxsize=1)
def rig_vehicle() -> str:
    """The vehicle of the shipped rig: ``default_vehicle`` of ``configs/servo_map.toml`` (the
    gateway's default too), the default of ``--vehicle`` where no plan or scenario names one."""
    import tomllib

    path = config_dir() / "servo_map.toml"
    try:
        name = tomllib.loads(path.read_text()).get("default_vehicle")
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise BadInput(f"{path}: cannot read default_vehicle ({exc})") from None
    if not isinstance(name, str) or not name:
        raise BadInput(f"{path}: default_vehicle: missing (a vehicle name)")
    return name


RIG_VEHICLE_HELP = "default_vehicle of configs/servo_map.toml, the rig's vehicle"
