"""The V2XPnP-Seq dataset layout (DESIGN §5): its splits, scenarios, agents and their files.

One frame's YAML is read by ``riskmm.data.frame_io``, a LiDAR file by ``riskmm.data.points_io``;
their readers and writers, ``Frame``, ``Object`` and ``class_of`` are re-exported here.

On-disk layout (the real dataset, and what ``riskmm synth`` writes)::

    <root>/<split>/<scenario>/<agent_id>/<ts:06d>.yaml     split in {train, validate, test}
    <root>/<split>/<scenario>/<agent_id>/<ts:06d>.pcd      (or .bin: float32 x, y, z, intensity)
    <root>/<split>/<scenario>/map.pkl                      the scenario's vector map (see below)

Agent ids > 0 are CAVs, < 0 infrastructure units; other entries of a scenario folder are ignored.
Raw data is 10 Hz; key frames are the timestamps with ``ts % 5 == 0`` (2 Hz). The vector map of a
scenario is looked up, in order, as ``<scenario>/map.pkl``, the only ``*.pkl`` file in
``<scenario>/``, ``<root>/maps/<scenario>.pkl``, ``<root>/map/<scenario>.pkl``; a scenario without
one gets an empty map, with one warning per dataset (the real dataset ships its maps separately:
put them in one of these places).

Errors: a missing or malformed file raises :class:`~riskmm.data.vector_map.DataError` whose message
starts with the file's path. Discovery with ``skip_bad=True`` skips bad frames instead and reports
how many in one ``UserWarning``.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from riskmm.config import CLASS_NAMES, COMM_RANGE  # noqa: F401  (re-exported)
from riskmm.data.frame_io import (  # noqa: F401  (re-exported)
    TRUCK_TYPES,
    VEHICLE_TYPES,
    Frame,
    Object,
    class_of,
    frame_table,
    read_frame,
    write_frame,
)
from riskmm.data.points_io import read_points, write_points  # noqa: F401  (re-exported)
from riskmm.data.vector_map import DataError
from riskmm.frames import KEY_FRAME_STEP, RAW_DT  # noqa: F401  (re-exported)

SPLITS = ("train", "validate", "test")


# ---------------------------------------------------------------------------------------------
# Discovery


@dataclass
class Agent:
    """One agent's files in a scenario: per timestamp its YAML and LiDAR paths."""

    id: int
    path: Path
    yaml_paths: dict[int, Path] = field(default_factory=dict)
    lidar_paths: dict[int, Path] = field(default_factory=dict)

    @property
    def is_cav(self) -> bool:
        return self.id > 0

    @property
    def timestamps(self) -> list[int]:
        return sorted(self.yaml_paths)


@dataclass
class Scenario:
    """A scenario folder: its split, agents (by id) and vector-map path (None: no map)."""

    split: str
    name: str
    path: Path
    agents: dict[int, Agent]
    map_path: Path | None = None

    @property
    def cav_ids(self) -> list[int]:
        return sorted(a for a in self.agents if a > 0)

    def key_frames(self, agent_id: int) -> list[int]:
        """The agent's key-frame timestamps (``ts % 5 == 0``), ascending."""
        return [t for t in self.agents[agent_id].timestamps if is_key_frame(t)]


def is_key_frame(ts: int) -> bool:
    return ts % KEY_FRAME_STEP == 0


def _int_name(name: str) -> int | None:
    try:
        return int(name)
    except ValueError:
        return None


def find_map(root: Path, scenario_dir: Path) -> Path | None:
    """The scenario's vector-map pickle, by the lookup order in the module docstring."""
    own = scenario_dir / "map.pkl"
    if own.is_file():
        return own
    pkls = sorted(scenario_dir.glob("*.pkl"))
    if len(pkls) == 1:
        return pkls[0]
    for sub in ("maps", "map"):
        cand = root / sub / f"{scenario_dir.name}.pkl"
        if cand.is_file():
            return cand
    return None


def _subdirs(path: Path) -> list[str]:
    """The names of the folders in ``path`` (links to folders included), sorted."""
    with os.scandir(path) as it:
        return sorted(e.name for e in it if e.is_dir())


def discover(
    root: str | os.PathLike,
    splits: Sequence[str] | str | None = None,
    *,
    skip_bad: bool = False,
) -> list[Scenario]:
    """Finds the scenarios of ``splits`` (default: those of train / validate / test present).

    Frames whose LiDAR file is missing raise :class:`DataError` naming the YAML (with
    ``skip_bad=True`` they are dropped and counted in a warning). Scenarios are sorted by split
    (in the order given) then name; agents by id.
    """
    r = Path(os.fspath(root))
    if not r.is_dir():
        raise DataError(f"{r}: dataset root not found")
    explicit = splits is not None
    split_list = [splits] if isinstance(splits, str) else list(splits or SPLITS)
    out: list[Scenario] = []
    bad: list[str] = []
    for split in split_list:
        sdir = r / split
        if not sdir.is_dir():
            if explicit:
                raise DataError(f"{sdir}: split folder not found")
            continue
        # One os.scandir per folder (what Path.iterdir / glob / is_file did with a stat per file).
        for scen_name in _subdirs(sdir):
            scen_dir = sdir / scen_name
            agents: dict[int, Agent] = {}
            for agent_name in _subdirs(scen_dir):
                aid = _int_name(agent_name)
                if aid is None or aid == 0:
                    continue
                adir = scen_dir / agent_name
                agent = Agent(id=aid, path=adir)
                with os.scandir(adir) as it:
                    entries = {e.name: e for e in it}
                for name in sorted(n for n in entries if n.endswith(".yaml")):
                    stem = name[: -len(".yaml")]
                    ts = _int_name(stem)
                    if ts is None:
                        continue
                    y = adir / name
                    lidar = next(
                        (
                            stem + s
                            for s in (".pcd", ".bin")
                            if stem + s in entries and entries[stem + s].is_file()
                        ),
                        None,
                    )
                    if lidar is None:
                        msg = f"{y}: no LiDAR file {stem}.pcd or .bin beside it"
                        if not skip_bad:
                            raise DataError(msg)
                        bad.append(msg)
                        continue
                    agent.yaml_paths[ts] = y
                    agent.lidar_paths[ts] = adir / lidar
                if agent.yaml_paths:
                    agents[aid] = agent
            if agents:
                out.append(Scenario(split, scen_dir.name, scen_dir, agents, find_map(r, scen_dir)))
    warn_skipped(bad, "frames without a LiDAR file")
    return out


def warn_skipped(bad: list[str], what: str) -> None:
    """One warning counting skipped bad inputs (``skip_bad=True``), naming the first few."""
    if bad:
        shown = "; ".join(bad[:3]) + (" ..." if len(bad) > 3 else "")
        warnings.warn(f"skipped {len(bad)} {what}: {shown}", UserWarning, stacklevel=3)


def load_frames(
    scenario: Scenario, *, skip_bad: bool = False, bad: list[str] | None = None
) -> dict[int, dict[int, Frame]]:
    """Reads every frame YAML of a scenario: ``{agent_id: {ts: Frame}}``.

    A bad YAML raises :class:`DataError` (``skip_bad=False``) or is left out and its message
    appended to ``bad`` (the caller warns once for the whole dataset).
    """
    out: dict[int, dict[int, Frame]] = {}
    for aid, agent in scenario.agents.items():
        frames: dict[int, Frame] = {}
        for ts, y in sorted(agent.yaml_paths.items()):
            try:
                frames[ts] = read_frame(y)
            except DataError as e:
                if not skip_bad:
                    raise
                if bad is not None:
                    bad.append(str(e))
        if frames:
            out[aid] = frames
    return out


def agents_in_range(
    positions: dict[int, np.ndarray], ego_id: int, radius: float = COMM_RANGE
) -> list[int]:
    """Agents whose position (xy of ``[>=2]`` arrays, world frame) lies within ``radius`` metres of
    the ego's: the ego first, then the others by ascending id."""
    if ego_id not in positions:
        raise ValueError(f"ego_id: {ego_id} has no position")
    e = np.asarray(positions[ego_id])[:2]
    others = [
        a
        for a in sorted(positions)
        if a != ego_id and float(np.hypot(*(np.asarray(positions[a])[:2] - e))) <= radius
    ]
    return [ego_id, *others]


def iter_key_frames(
    scenario: Scenario, frames: dict[int, dict[int, Frame]], ego_ids: Iterable[int]
) -> Iterable[tuple[int, int]]:
    """(ego_id, ts) for each requested CAV and each of its key frames that was read."""
    for ego in ego_ids:
        for ts in sorted(frames.get(ego, {})):
            if is_key_frame(ts):
                yield ego, ts
