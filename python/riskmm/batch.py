"""The batch: its schema once (keys, dtypes, axes), the padded <-> packed helpers and the check
that a batch fits a model's grids.

A sample is a dict of tensors (``riskmm.data.V2XSampleDataset``); :func:`riskmm.data.collate`
batches B of them. Axes: ``A`` agents, ``T_h`` history frames, ``G`` GT objects, ``V`` planner
vehicles (ego first), ``F`` future steps (``data.future``), ``S`` map segments, ``N`` points;
``[H, W]`` the BEV target grid (``data.bev_grid()``), ``[H_m, W_m]`` the map grid. In a batch the
per-sample axes A, G, V are padded to the batch's largest with a mask (``agent_mask``,
``gt_mask``, ``veh_mask``); points and map segments are concatenated (packed). Model outputs per
vehicle (``plan``, ``risk_map``, ``cost``) are packed ``[ΣV, ...]`` in ``veh_mask`` order;
:func:`vehicle_counts` / :func:`split_vehicles` / :func:`ego_rows` convert them back.

This module imports torch only inside its functions' type use; the schema itself is plain data.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

#: key -> (dtype, per-sample shape, how it is batched). "pad:agent" etc.: padded along the first
#: axis with that mask; "cat": concatenated along the first axis; "stack": stacked; "list": meta.
SCHEMA: dict[str, tuple[str, str, str]] = {
    # meta
    "index": ("int", "", "list"),
    "scenario": ("str", "", "list"),
    "split": ("str", "", "list"),
    "ego_id": ("int", "", "list"),
    "timestamp": ("int", "", "list"),
    # agents (ego at index 0)
    "agent_ids": ("int64", "[A]", "pad:agent"),
    "agent_is_cav": ("bool", "[A]", "pad:agent"),
    "agent_hist_valid": ("bool", "[A, T_h]", "pad:agent"),
    "agent_time_offset": ("float32", "[A, T_h] s", "pad:agent"),
    "agent_to_ego": ("float32", "[A, 4, 4] (padding: identity)", "pad:agent"),
    "agent_pose": ("float32", "[A, 3] x, y, yaw in the ego frame", "pad:agent"),
    # LiDAR
    "points": ("float32", "[N, 4] x, y, z, intensity (agent's latest frame)", "cat"),
    "point_cloud": ("int64", "[N] cloud (b·A + a)·T_h + k in a batch", "cat"),
    # ground truth
    "gt_boxes": ("float32", "[G, 7] x, y, z, l, w, h, yaw", "pad:gt"),
    "gt_classes": ("int64", "[G]", "pad:gt"),
    "gt_ids": ("int64", "[G]", "pad:gt"),
    "gt_future": ("float32", "[G, F, 2] ego frame", "pad:gt"),
    "gt_future_yaw": ("float32", "[G, F]", "pad:gt"),
    "gt_future_valid": ("bool", "[G, F]", "pad:gt"),
    "occupancy": ("float32", "[F+1, H, W] in {0, 1}", "stack"),
    "flow": ("float32", "[F, H, W, 2] cells (Δrow, Δcol)", "stack"),
    # planner vehicles (ego first)
    "veh_ids": ("int64", "[V]", "pad:veh"),
    "veh_is_ego": ("bool", "[V]", "pad:veh"),
    "veh_pose": ("float32", "[V, 3] x, y, yaw at t, ego frame", "pad:veh"),
    "veh_size": ("float32", "[V, 2] length, width", "pad:veh"),
    "veh_speed": ("float32", "[V] m/s", "pad:veh"),
    "veh_accel": ("float32", "[V] m/s², along its heading", "pad:veh"),
    "veh_speed_valid": ("bool", "[V]", "pad:veh"),
    "veh_future": ("float32", "[V, F, 3] x, y, yaw in the vehicle's own frame at t", "pad:veh"),
    "veh_future_valid": ("bool", "[V, F]", "pad:veh"),
    "veh_command": (
        "float32",
        "[V, 3] one-hot left, straight, right (riskmm.data.route)",
        "pad:veh",
    ),
    "veh_route": ("float32", "[V, P, 3] x, y, yaw of its lane route, own frame", "pad:veh"),
    "veh_route_on_lane": ("bool", "[V]", "pad:veh"),
    # map
    "map_polylines": ("float32", "[S, N_w, 8]", "cat"),
    "map_polyline_mask": ("bool", "[S, N_w]", "cat"),
    "map_cell_index": ("int64", "[H_m, W_m, N_m] into map_polylines (-1 none)", "stack"),
}
MASKS = {"pad:agent": "agent_mask", "pad:gt": "gt_mask", "pad:veh": "veh_mask"}


def keys(kind: str) -> tuple[str, ...]:
    """The keys batched as ``kind`` ("list", "cat", "stack", "pad:agent", "pad:gt", "pad:veh")."""
    return tuple(k for k, (_, _, how) in SCHEMA.items() if how == kind)


# ----------------------------------------------------------------------------------------------
# packed [ΣV, ...] <-> per sample


def vehicle_counts(batch: dict) -> list[int]:
    """Planner vehicles per sample (rows of the packed ``[ΣV, ...]`` outputs)."""
    return batch["veh_mask"].sum(1).tolist()


def split_vehicles(x: torch.Tensor, batch: dict) -> list[torch.Tensor]:
    """A packed ``[ΣV, ...]`` tensor -> one ``[V_b, ...]`` tensor per sample."""
    return list(torch.split(x, vehicle_counts(batch)))


def ego_rows(batch: dict) -> list[int]:
    """Row of each sample's ego in the packed ``[ΣV, ...]`` outputs (the ego is first among a
    sample's vehicles by construction; found through ``veh_is_ego`` all the same)."""
    rows, off = [], 0
    for b, n in enumerate(vehicle_counts(batch)):
        mask = batch["veh_mask"][b].bool()
        ego = torch.nonzero(batch["veh_is_ego"][b][mask]).flatten()
        rows.append(off + (int(ego[0]) if len(ego) else 0))
        off += int(n)
    return rows


def vehicle_sample(batch: dict) -> torch.Tensor:
    """``[ΣV]`` int64: the sample of each packed vehicle row."""
    mask = batch["veh_mask"].bool()
    return torch.arange(mask.shape[0], device=mask.device)[:, None].expand_as(mask)[mask]


def packed(batch: dict, key: str) -> torch.Tensor:
    """``batch[key]`` of a ``pad:veh`` key packed to ``[ΣV, ...]``."""
    return batch[key][batch["veh_mask"].bool()]


# ----------------------------------------------------------------------------------------------
# does a batch fit a model?


def check_batch_fits(
    batch: dict, grid_shape: Sequence[int], map_grid_shape: Sequence[int] | None, future: int
) -> None:
    """ValueError naming the grid (or the horizon) when ``batch`` was built with other data
    settings than the model (a different ``data.bev_resolution``, ``data.eval_range``,
    ``data.map_resolution`` or ``data.future``)."""
    h, w = (int(v) for v in grid_shape)
    occ = tuple(batch["occupancy"].shape[-2:]) if "occupancy" in batch else None
    if occ is not None and occ != (h, w):
        raise ValueError(
            f"batch: its BEV target grid is {occ[0]} x {occ[1]} cells (occupancy), the model's "
            f"grid is {h} x {w}: build the samples with the model's data config "
            "(data.eval_range / data.bev_resolution)"
        )
    if map_grid_shape is not None and "map_cell_index" in batch:
        got = tuple(batch["map_cell_index"].shape[1:3])
        want = tuple(int(v) for v in map_grid_shape)
        if got != want:
            raise ValueError(
                f"batch: its map grid is {got[0]} x {got[1]} cells (map_cell_index), the model's "
                f"map grid is {want[0]} x {want[1]}: build the samples with the model's data "
                "config (data.map_resolution / data.eval_range)"
            )
    if "veh_future" in batch and batch["veh_future"].shape[-2] != future:
        raise ValueError(
            f"batch: veh_future has {batch['veh_future'].shape[-2]} future steps, the model "
            f"plans {future} (data.future)"
        )


__all__ = [
    "MASKS",
    "SCHEMA",
    "check_batch_fits",
    "ego_rows",
    "keys",
    "packed",
    "split_vehicles",
    "vehicle_counts",
    "vehicle_sample",
]
