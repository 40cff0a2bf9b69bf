"""One rank of the shared-evaluation test (tests/test_distributed.py): ``evaluate(dist=...)`` of
the stand-in model on toy batches over 2 gloo ranks; writes the batches this rank built and the
metrics it got to ``OUT<rank>.json``. With ``RISKMM_EVAL_FAIL=1`` rank 1's last batch raises,
and each rank writes the error it ended with instead."""

import json
import os
import sys

import torch

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _standin import standin_factory  # noqa: E402
from riskmm.config import load_config  # noqa: E402
from riskmm.data import toy_batch  # noqa: E402
from riskmm.engine.distributed import setup_distributed  # noqa: E402
from riskmm.engine.evaluation import evaluate  # noqa: E402


class Toy:
    def __init__(self, cfg, n):
        self.cfg, self.n, self.built = cfg, n, []

    def __len__(self):
        return self.n

    def batch(self, indices):
        if os.environ.get("RISKMM_EVAL_FAIL") == "1" and indices[0] == self.n - 1:
            raise ValueError("toy: a broken sample")
        self.built.append(list(indices))
        b = toy_batch(self.cfg.data, batch_size=len(indices), seed=int(indices[0]))
        b["scenario"] = [f"scene_{i // 2}" for i in indices]
        return b


def main(out: str) -> None:
    torch.set_num_threads(1)
    dist = setup_distributed("cpu")
    cfg = load_config("demo")
    torch.manual_seed(0)
    model = standin_factory(cfg)
    src = Toy(cfg, 6)
    try:
        res = evaluate(model, src, cfg, n_boot=0, batch_size=1, dist=dist)
    except Exception as e:  # noqa: BLE001 - the failure test reads what each rank raised
        with open(f"{out}{dist.rank}.json", "w") as f:
            json.dump({"error": f"{type(e).__name__}: {e}"}, f)
        torch.distributed.destroy_process_group()
        return
    m = {k: v for k, v in res["metrics"].items() if k != "latency_ms"}
    with open(f"{out}{dist.rank}.json", "w") as f:
        json.dump({"built": src.built, "metrics": m, "scenes": res["meta"]["scenes"]}, f)
    torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main(sys.argv[1])
