"""One rank of the gradient-layout test (tests/test_distributed.py): the real RiskMM model (demo
config, small channels) on a toy batch, one backward, ``average_gradients`` over 2 gloo ranks;
writes which parameters came back with other strides than their weights to ``OUT<rank>.json``."""

import json
import sys

import torch

from riskmm.config import load_config
from riskmm.data import toy_batch
from riskmm.engine.distributed import average_gradients, setup_distributed
from riskmm.models import RiskMM


def main(out: str) -> None:
    torch.set_num_threads(1)
    dist = setup_distributed("cpu")
    cfg = load_config("demo", ["model.channels=8", "model.pfn_channels=8"])
    torch.manual_seed(0)
    model = RiskMM(cfg.model, cfg.data)
    batch = toy_batch(cfg.data, batch_size=1, agents=2, boxes=3, seed=dist.rank)
    model(batch, stage=2)
    losses = model.loss(model(batch, stage=2), batch)
    losses["total"].backward()
    params = [p for p in model.parameters() if p.requires_grad]
    before = {n: list(p.grad.stride()) for n, p in model.named_parameters() if p.grad is not None}
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    average_gradients(params, dist)
    bad = [
        n
        for n, p in model.named_parameters()
        if p.grad is not None and p.grad.stride() != p.stride()
    ]
    channels_last = [
        n for n, p in model.named_parameters() if p.dim() == 4 and not p.is_contiguous()
    ]
    torch.save(
        {n: p.grad for n, p in model.named_parameters() if p.grad is not None},
        f"{out}{dist.rank}.pt",
    )
    torch.save(grads, f"{out}{dist.rank}_own.pt")
    with open(f"{out}{dist.rank}.json", "w") as f:
        json.dump({"bad": bad, "channels_last": channels_last, "before": before}, f)
    torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main(sys.argv[1])
