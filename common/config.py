"""tta's one validated configuration: TOML file + ``TTA_*`` environment overrides (docs/design.md §4.3).

Holds the Zenoh endpoints and mode, the robot profile, the class table (name, mass density,
macro-class), the camera profile path and per-service options.
"""
from __future__ import annotations

import os
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from common.frames import RobotProfile
from common.keys import DEFAULT_ROBOT, check_robot

#: the embedded default: every process connects to one local endpoint
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

PLANTS, NOT_PLANTS = "Plants", "NotPlants"


class ZenohSettings(BaseModel):
    """How a process joins Zenoh: mode and explicit endpoints (multicast scouting is always off)."""

    model_config = ConfigDict(extra="forbid")
    mode: Literal["peer", "client", "router"] = Field("peer", description="Zenoh mode of every process")
    connect: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT],
                               description="endpoints to connect to (where `tta up` starts its router)")
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on (`tta run`, `tta router`)")
    config_file: str | None = Field(None, description="a full Zenoh JSON5 config (TLS, ACL) applied first")


class ClassSpec(BaseModel):
    """One semantic class: name, mass density d_m (kg/m², docs/design.md §1.4), macro-class. ``surface``:
    a ground-surface material (track, soil, asphalt) — nothing above the ground is made of it, so a
    voxel above the ground band whose spectrum reads as it saw the ground through a gap (tall grass,
    a crown's edge): the grid sets that evidence aside there (services/map_keeper/voxels.py)."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(description="class name")
    density_kg_m2: float = Field(ge=0, description="mass density d_m, kg/m²")
    macro: Literal["Plants", "NotPlants"] = Field(description="macro-class")
    surface: bool = Field(default=False, description="a ground-surface material (set aside above the ground band)")


#: the paper's seven classes and densities (Plants 20 kg/m², ¬Plants 2400 kg/m²)
PAPER_CLASSES: tuple[ClassSpec, ...] = (
    ClassSpec(name="Grass", density_kg_m2=20.0, macro=PLANTS),
    ClassSpec(name="Vegetation", density_kg_m2=20.0, macro=PLANTS),
    ClassSpec(name="Track", density_kg_m2=2400.0, macro=NOT_PLANTS, surface=True),
    ClassSpec(name="Building", density_kg_m2=2400.0, macro=NOT_PLANTS),
    ClassSpec(name="Pedestrian", density_kg_m2=2400.0, macro=NOT_PLANTS),
    ClassSpec(name="Obstacle", density_kg_m2=2400.0, macro=NOT_PLANTS),
    ClassSpec(name="Other", density_kg_m2=2400.0, macro=NOT_PLANTS),
)
CLASS_NAMES: tuple[str, ...] = tuple(c.name for c in PAPER_CLASSES)

#: a grid cell at or above this density (kg/m²) is an obstacle: what the path scorer's veto refuses
#: to drive into and what the benchmarks count as one (well above any vegetation class, well below
#: the ¬Plants density)
OBSTACLE_KG_M2 = 1000.0


class LaunchSettings(BaseModel):
    """What ``tta up`` starts and how it supervises (deploy/launcher.py): the ``[launch]`` table."""

    model_config = ConfigDict(extra="forbid")
    services: list[str] | None = Field(None, description="services to start (none: the whole pipeline)")
    router: bool = Field(True, description="start a Python Zenoh router listening on zenoh.connect (false: join one)")
    restart: bool = Field(True, description="restart a service that exits")
    backoff_initial_s: float = Field(default=0.5, gt=0, description="first restart delay, s (doubled after each crash)")
    backoff_max_s: float = Field(default=30.0, gt=0, description="longest restart delay, s")
    stable_after_s: float = Field(default=10.0, gt=0, description="a child up this long (s) gets its back-off reset")
    liveliness_timeout_s: float = Field(default=15.0, gt=0,
                                        description="an alive process without its liveliness token this long (s) is restarted")
    grace_s: float = Field(default=5.0, gt=0, description="SIGTERM -> SIGKILL at shutdown, s")


class TtaConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    robot: str = DEFAULT_ROBOT
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    robot_profile: RobotProfile = Field(default_factory=RobotProfile)
    classes: list[ClassSpec] = Field(default_factory=lambda: list(PAPER_CLASSES))
    camera_profile: str | None = None
    services: dict[str, dict[str, Any]] = Field(default_factory=dict)
    launch: LaunchSettings = Field(default_factory=LaunchSettings)

    @field_validator("robot")
    @classmethod
    def _robot(cls, v: str) -> str:
        return check_robot(v)

    def service_options(self, name: str) -> dict[str, Any]:
        return dict(self.services.get(name, {}))


def _split(v: str) -> list[str]:
    return [s.strip() for s in v.split(",") if s.strip()]


def load_config(path: str | os.PathLike | None = None, env: dict[str, str] | None = None,
                **overrides: Any) -> TtaConfig:
    """Config from ``path`` (or ``$TTA_CONFIG``), then ``TTA_ROBOT``, ``TTA_MODE``, ``TTA_CONNECT``,
    ``TTA_LISTEN``, ``TTA_ZENOH_CONFIG`` from ``env``, then explicit ``overrides`` (CLI flags)."""
    env = os.environ if env is None else env
    path = path or env.get("TTA_CONFIG")
    data: dict[str, Any] = {}
    if path:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"config file {p} does not exist")
        data = tomllib.loads(p.read_text())
    z = data.setdefault("zenoh", {})
    if "TTA_ROBOT" in env:
        data["robot"] = env["TTA_ROBOT"]
    if "TTA_MODE" in env:
        z["mode"] = env["TTA_MODE"]
    if "TTA_CONNECT" in env:
        z["connect"] = _split(env["TTA_CONNECT"])
    if "TTA_LISTEN" in env:
        z["listen"] = _split(env["TTA_LISTEN"])
    if "TTA_ZENOH_CONFIG" in env:
        z["config_file"] = env["TTA_ZENOH_CONFIG"]
    for k, v in overrides.items():
        if v is None:
            continue
        if k in ("mode", "connect", "listen", "config_file"):
            z[k] = v
        else:
            data[k] = v
    from pydantic import ValidationError

    from common.options import explain

    where = str(path) if path else "the config"
    try:
        cfg = TtaConfig.model_validate(data)
    except ValidationError as e:  # one message naming the key (a misspelt one: the valid ones)
        raise explain(e, TtaConfig, where) from None
    if _service_check is not None:
        _service_check(cfg, where)
    return cfg


#: checks the ``[services.<name>]`` tables of every loaded config; the composition root installs it
#: (deploy.service_options.install), as only it knows the services and their option models
_service_check: Callable[[TtaConfig, str], None] | None = None


def set_service_check(check: Callable[[TtaConfig, str], None] | None) -> None:
    """Install (None: remove) the check :func:`load_config` runs on the service tables."""
    global _service_check
    _service_check = check
