"""riskmm.config: shipped configs load, overrides apply, bad keys and values name the key."""

import pytest
import torch

from riskmm.config import Config, config_from_dict, load_config, shipped_configs


def test_shipped_configs_load():
    assert {"demo", "paper"} <= set(shipped_configs())
    demo, paper = load_config("demo"), load_config("paper")
    assert isinstance(demo, Config)
    assert demo.data.bev_resolution == pytest.approx(1.6)
    assert paper.data.history == 5 and paper.data.voxel_size[0] == pytest.approx(0.4)
    assert paper.model.backbone_layers == (3, 5, 8)


def test_overrides_parse_yaml_values():
    c = load_config(
        "demo",
        ["model.fusion=fcooper", "train.lr=1e-3", "model.u_min=[-4, -0.5]", "model.u_max=[2, 0.5]"],
    )
    assert c.model.fusion == "fcooper"
    assert c.train.lr == pytest.approx(1e-3)
    assert c.model.u_min == (-4.0, -0.5)


def test_round_trip_through_yaml(tmp_path):
    c = load_config("demo", ["model.fusion=v2xvit"])
    path = tmp_path / "c.yaml"
    c.save(path)
    assert load_config(path) == c
    assert config_from_dict(c.to_dict()) == c


@pytest.mark.parametrize(
    "override, key",
    [
        ("model.fusoin=riskmm", "model.fusoin"),
        ("model.fusion=late", "model.fusion"),
        ("model.channels=abc", "model.channels"),
        ("model.channels=true", "model.channels"),
        ("train.lr=-1", "train.lr"),
        ("train.lr=.nan", "train.lr"),
        ("data.history=0", "data.history"),
        ("data.bev_resolution=0.8", "data.bev_resolution"),
        ("model.compression_ratio=3", "model.compression_ratio"),
        ("model.u_min=[-4, -0.5]", "model.u_min"),
        ("optim.lr=1", "optim.lr"),
        ("lr=1", "lr"),
    ],
)
def test_bad_keys_and_values_name_the_key(override, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        load_config("demo", [override])


def test_missing_file_names_it(tmp_path):
    with pytest.raises(ValueError, match="nope.yaml"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: [1, 2\n")
    with pytest.raises(ValueError, match="bad.yaml"):
        load_config(bad)


def test_toy_batch_is_consistent():
    """The toy batch (model shape tests) follows collate's layout: cloud indices, masks, grids."""
    from riskmm.data import toy_batch

    cfg = load_config("demo").data
    b = toy_batch(cfg, batch_size=2, agents=3, boxes=4)
    th, a = cfg.history, 3
    assert b["agent_mask"].tolist() == [[True, True, True], [True, True, False]]
    clouds = set(b["point_cloud"].unique().tolist())
    assert clouds == {
        c
        for bb in range(2)
        for aa in range(3 - bb)
        for c in [(bb * a + aa) * th + k for k in range(th)]
    }
    assert b["occupancy"].shape[-2:] == cfg.bev_grid().shape
    # The points of agent 1 land on the GT boxes after agent_to_ego (up to the ground points).
    sel = b["point_cloud"] == (0 * a + 1) * th
    p = b["points"][sel, :3].double()
    t = b["agent_to_ego"][0, 1].double()
    ego = p @ t[:3, :3].T + t[:3, 3]
    above = ego[:, 2] > -1.75
    d = torch.cdist(ego[above, :2], b["gt_boxes"][0, :, :2].double()).min(1).values
    assert float(d.max()) < 2.5
