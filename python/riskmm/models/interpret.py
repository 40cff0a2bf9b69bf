"""The interpretation API (DESIGN §6 ``RiskMM.interpret``): what figures and users read, per
sample, as numpy arrays, with no digging into the model.

Per sample (V = that sample's vehicles, in ``veh_mask`` order, ego first):

* ``risk_map [V, H, W]``: each vehicle's attention distribution over the cells (sums to 1),
* ``Q [V, T, 4]`` (the diagonal over ``[s, v, l, φ]``), ``R [V, T, 2, 2]``, ``g [V, T, 4]``,
  ``h [V, T, 2]``: its MPC weights per control step,
* ``plan [V, 6, 3]``: (x, y, yaw) at t + 0.5k in the vehicle's own frame,
* ``veh_ids [V]``.

Keys the model did not produce (the CNN baseline has no risk map and no cost) are left out.
"""

from __future__ import annotations

import numpy as np
import torch

from riskmm.batch import vehicle_counts


def _split(x: torch.Tensor, counts: list[int]) -> list[np.ndarray]:
    return [a.detach().cpu().numpy() for a in torch.split(x, counts)]  # = batch.split_vehicles


def interpret_outputs(outputs: dict, batch: dict, grid_shape: tuple[int, int]) -> list[dict]:
    """Per-sample numpy dicts (module docstring) from model outputs with ``plan [ΣV, 6, 3]`` and,
    when present, ``risk_map [ΣV, H·W]`` and ``cost`` (dict ``Q, R, g, h`` over ``[ΣV, T, …]``)."""
    mask = batch["veh_mask"].bool()
    counts = vehicle_counts(batch)
    h, w = grid_shape
    per = {"plan": _split(outputs["plan"], counts)}
    if outputs.get("risk_map") is not None:
        per["risk_map"] = [a.reshape(-1, h, w) for a in _split(outputs["risk_map"], counts)]
    cost = outputs.get("cost")
    if cost is not None:
        per["Q"] = _split(torch.diagonal(cost["Q"], dim1=-2, dim2=-1), counts)
        for k in ("R", "g", "h"):
            per[k] = _split(cost[k], counts)
    ids = batch["veh_ids"]
    out = []
    for b in range(len(counts)):
        d = {k: v[b] for k, v in per.items()}
        d["veh_ids"] = ids[b][mask[b]].cpu().numpy()
        out.append(d)
    return out


def interpret(model: torch.nn.Module, batch: dict) -> list[dict]:
    """Runs ``model(batch)`` (eval mode, no gradients; the training flag is restored) and returns
    :func:`interpret_outputs` of it. The grid shape comes from ``model.risk_map.grid`` when the
    model has one, else from ``batch["occupancy"]``."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            outputs = model(batch)
    finally:
        model.train(was_training)
    risk_map = getattr(model, "risk_map", None)
    grid = getattr(risk_map, "grid", None)
    shape = grid.shape if grid is not None else tuple(batch["occupancy"].shape[-2:])
    return interpret_outputs(outputs, batch, shape)


__all__ = ["interpret", "interpret_outputs"]
