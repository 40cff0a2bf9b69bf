"""riskmm.models, scenario awareness (paper Sec. III-A): shapes of every stage on tiny inputs,
the fusion contract (order of non-ego agents, masked agents), the warp against known poses,
PillarVFE's scatter-max against a loop, the bit count, and RiskMM end to end on a toy batch."""

import contextlib
import math

import pytest
import torch

from riskmm.config import load_config
from riskmm.data import toy_batch
from riskmm.data.raster import BevGrid
from riskmm.models import (
    BEVBackbone,
    Compression,
    MapEncoder,
    PillarVFE,
    RiskMM,
    TemporalFusion,
    build_fusion,
    warp_to_ego,
)
from riskmm.models.pillars import split_clouds
from riskmm.models.warp import project_points_to_ego

FUSION_KINDS = ("none", "fcooper", "v2xvit", "ffnet", "riskmm")


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny tensors: thread hand-offs cost more than they save (35 s vs 6 s for this module on
    the shared 2-core machine), so these tests run torch on one thread. The count is not set back:
    an explicit ``torch.set_num_threads(2)`` makes ``mpc_solve``'s torch backend stall on
    test_mpc's T = 20 bounded problem (seen with torch 2.15; reported), and one thread is what
    the small tests after this module want anyway."""
    torch.set_num_threads(1)
    yield


# A small scene: 32 x 16 m evaluation range, 0.8 m pillars, 1.6 m fusion grid (10 x 20 cells).
TINY = [
    "data.eval_range=[-16, -8, 16, 8]",
    "data.pc_range=[-16, -8, -8, 16, 8, 4]",
    "model.channels=16",
    "model.pfn_channels=16",
    "model.backbone_layers=[1, 1]",
    "model.backbone_strides=[2, 2]",
    "model.backbone_channels=[16, 32]",
    "model.upsample_strides=[1, 2]",
    "model.upsample_channels=[16, 16]",
    "model.temporal_heads=2",
    "model.fusion_heads=2",
    "model.map_channels=16",
    "model.map_heads=2",
    "model.risk_heads=2",
    "model.cost_hidden=16",
]


def tiny_config(*overrides):
    return load_config("demo", [*TINY, *overrides])


def test_pillar_vfe_canvas_shape_and_active_clouds():
    vfe = PillarVFE(8, voxel_size=(0.8, 0.8, 12.0), pc_range=(-16, -8, -8, 16, 8, 4))
    assert vfe.grid_shape == (20, 40)
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(300, 4, generator=g) * torch.tensor([32, 16, 4, 1]) - torch.tensor(
        [16, 8, 2, 0]
    )
    cloud = torch.randint(0, 4, (300,), generator=g)
    active = torch.tensor([True, False, True, True])
    canvas, clouds = vfe(pts, cloud, active)
    assert canvas.shape == (3, 8, 20, 40) and clouds.tolist() == [0, 2, 3]


def test_pillar_scatter_max_equals_a_loop():
    """Canvas = per-pillar max over its points of ReLU(BN(Linear(10 features))), by brute force."""
    torch.manual_seed(1)
    vs, pr = (1.0, 1.0, 6.0), (-4.0, -3.0, -3.0, 4.0, 3.0, 3.0)
    vfe = PillarVFE(5, voxel_size=vs, pc_range=pr).eval()
    with torch.no_grad():
        vfe.norm.running_mean.uniform_(-0.5, 0.5)
        vfe.norm.running_var.uniform_(0.5, 2.0)
        vfe.norm.weight.uniform_(0.5, 1.5)
        vfe.norm.bias.uniform_(-0.2, 0.2)
    n = 200
    pts = torch.rand(n, 4) * torch.tensor([10.0, 8.0, 7.0, 1.0]) - torch.tensor([5, 4, 3.5, 0])
    pts[3, 0] = float("nan")  # dropped
    cloud = torch.randint(0, 2, (n,))
    with torch.no_grad():
        canvas, _ = vfe(pts, cloud, torch.tensor([True, True]))
    want = torch.zeros(2, 5, 6, 8)
    groups: dict = {}
    for i in range(n):
        p = pts[i]
        if not torch.isfinite(p).all():
            continue
        col, row = math.floor(float(p[0]) + 4.0), math.floor(float(p[1]) + 3.0)
        if not (0 <= col < 8 and 0 <= row < 6 and -3.0 <= float(p[2]) < 3.0):
            continue
        groups.setdefault((int(cloud[i]), row, col), []).append(i)
    for (c, row, col), idx in groups.items():
        sel = pts[idx]
        xyz = sel[:, :3]
        centre = torch.tensor([col - 4.0 + 0.5, row - 3.0 + 0.5, 0.0])
        f = torch.cat([sel, xyz - xyz.mean(0), xyz - centre], 1)
        with torch.no_grad():
            x = torch.relu(vfe.norm(vfe.linear(f)))
        want[c, :, row, col] = x.max(0).values
    assert len(groups) > 30
    torch.testing.assert_close(canvas, want, rtol=1e-5, atol=1e-6)


def test_split_clouds_and_point_order():
    pts = torch.arange(12.0).view(6, 2)
    parts, rows = split_clouds(pts, torch.tensor([2, 0, 2, 1, 0, 3]), torch.tensor([0, 2, 3]))
    assert rows.tolist() == [1, 4, 0, 2, 5]
    assert [p[:, 0].tolist() for p in parts] == [[2.0, 8.0], [0.0, 4.0], [10.0]]
    # The canvas does not depend on the order of the points.
    torch.manual_seed(0)
    vfe = PillarVFE(4, voxel_size=(1.0, 1.0, 6.0), pc_range=(-4, -3, -3, 4, 3, 3)).eval()
    p = torch.rand(80, 4) * torch.tensor([8.0, 6.0, 4.0, 1.0]) - torch.tensor([4, 3, 2, 0])
    cloud = torch.randint(0, 3, (80,))
    active = torch.tensor([True, True, True])
    perm = torch.randperm(80)
    with torch.no_grad():
        torch.testing.assert_close(vfe(p, cloud, active)[0], vfe(p[perm], cloud[perm], active)[0])


def test_backbone_output_stride_and_shape():
    bb = BEVBackbone(
        8,
        12,
        layers=(1, 1, 1),
        strides=(2, 2, 2),
        channels=(8, 16, 16),
        upsample_strides=(1, 2, 4),
        upsample_channels=(8, 8, 8),
        out_stride=2,
    )
    assert bb(torch.randn(3, 8, 20, 44)).shape == (3, 12, 10, 22)
    with pytest.raises(ValueError, match="backbone_out_stride"):
        BEVBackbone(8, 8, layers=(1,), strides=(2,), channels=(8,), upsample_strides=(1,),
                    upsample_channels=(8,), out_stride=1)  # fmt: skip


@pytest.mark.parametrize("downsample", [1, 2])
def test_temporal_fusion_shape_and_masked_frames(downsample):
    torch.manual_seed(0)
    tf = TemporalFusion(8, heads=2, downsample=downsample)
    f = torch.randn(2, 3, 3, 8, 5, 7)
    valid = torch.ones(2, 3, 3, dtype=torch.bool)
    valid[0, 1, 2] = False
    age = torch.rand(2, 3, 3)
    mask = torch.tensor([[True, True, True], [True, True, False]])
    out = tf(f, valid, age, mask)
    assert out.shape == (2, 3, 8, 5, 7)
    assert (out[1, 2] == 0).all()  # a padded agent
    g = f.clone()
    g[0, 1, 2] = 1e3  # a missing frame's content does not matter
    torch.testing.assert_close(tf(g, valid, age, mask)[0, 1], out[0, 1])


def test_compression_shape_and_bits_exact():
    comp = Compression(16, ratio=4, share_dtype="float16")
    mask = torch.tensor([[True, True, True], [True, False, False]])
    out, bits = comp(torch.randn(2, 3, 16, 5, 6), mask)
    assert out.shape == (2, 3, 16, 5, 6)
    per = 4 * 5 * 6 * 16  # C/r channels x H x W x 16 bits
    assert bits.tolist() == [[0.0, per, per], [0.0, 0.0, 0.0]]
    assert Compression(16, 2, "float32").bits(mask, 50, 88)[0, 1].item() == 8 * 50 * 88 * 32


@pytest.mark.parametrize("autocast", [None, torch.bfloat16])
def test_compression_stays_finite_beyond_float16s_range(autocast):
    """Issue 22: a message above 65504 (reachable in bf16 or float32) saturates on the float16
    wire instead of turning into inf, under every precision."""
    from riskmm.models.compression import FLOAT16_MAX, to_float16

    big = torch.tensor([1e6, -3e5, 7e4, 65504.0, 1.0, 0.1], dtype=torch.bfloat16)
    sent = to_float16(big)
    assert sent.dtype == torch.bfloat16 and torch.isfinite(sent).all()
    top = float(torch.tensor(FLOAT16_MAX).to(torch.bfloat16))  # 65504 as bf16 holds it
    assert sent[:3].float().abs().tolist() == [top, top, top]
    assert torch.isinf(big.half()).any()  # the premise: a plain cast overflows
    comp = Compression(8, 2, "float16").eval()
    with torch.no_grad():
        comp.encoder[0].weight.mul_(1e5)  # encoder outputs far beyond float16's range
    f = torch.randn(1, 2, 8, 4, 4)
    ctx = (
        torch.autocast("cpu", dtype=autocast) if autocast is not None else contextlib.nullcontext()
    )
    with ctx:
        msg = comp.encoder(f[:, 1])
        assert msg.float().abs().max() > FLOAT16_MAX
        out, _ = comp(f, torch.tensor([[True, True]]))
    assert torch.isfinite(out).all()


def test_compression_ego_passes_through():
    comp = Compression(8, 2)
    f = torch.randn(1, 2, 8, 4, 4)
    out, _ = comp(f, torch.tensor([[True, True]]))
    assert torch.equal(out[:, 0], f[:, 0])


def _pose(x, y, yaw):
    t = torch.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    t[:2, :2] = torch.tensor([[c, -s], [s, c]])
    t[:2, 3] = torch.tensor([x, y])
    return t


def _cell(grid, x, y):
    return int((y - grid.y_min) // grid.resolution), int((x - grid.x_min) // grid.resolution)


@pytest.mark.parametrize(
    "pose, p, q",
    [
        ((2.0, -1.0, 0.0), (2.5, 1.5), (4.5, 0.5)),  # translation by whole cells
        ((0.0, 0.0, math.pi / 2), (2.5, 1.5), (-1.5, 2.5)),  # 90° about the origin
        ((1.0, 2.0, math.pi / 2), (-3.5, 0.5), (0.5, -1.5)),  # both
    ],
)
def test_warp_moves_a_blob_where_the_pose_puts_it(pose, p, q):
    grid = BevGrid(-8.0, -4.0, 8.0, 4.0, 1.0)
    f = torch.zeros(1, 2, 3, *grid.shape)
    i, j = _cell(grid, *p)
    f[0, 1, :, i, j] = torch.tensor([1.0, 2.0, 3.0])
    f[0, 0, 0, 0, 0] = 5.0
    t = torch.stack([torch.eye(4), _pose(*pose)])[None]
    out = warp_to_ego(f, t, grid)
    qi, qj = _cell(grid, *q)
    torch.testing.assert_close(out[0, 1, :, qi, qj], torch.tensor([1.0, 2.0, 3.0]))
    assert out[0, 1].abs().sum().item() == pytest.approx(6.0, abs=1e-4)
    torch.testing.assert_close(out[0, 0], f[0, 0])  # the ego stays put


def test_warp_half_cell_shift_is_bilinear_and_zero_outside():
    grid = BevGrid(-4.0, -2.0, 4.0, 2.0, 1.0)
    f = torch.ones(1, 1, 1, *grid.shape)
    out = warp_to_ego(f, _pose(0.5, 0.0, 0.0)[None, None], grid)
    torch.testing.assert_close(out[0, 0, 0, :, 0], torch.full((4,), 0.5))  # half from outside
    torch.testing.assert_close(out[0, 0, 0, :, 1:], torch.ones(4, 7))


def _fusion_inputs(seed=0, b=2, a=4, c=8, h=5, w=6):
    g = torch.Generator().manual_seed(seed)
    f = torch.randn(b, a, c, h, w, generator=g)
    mask = torch.tensor([[True, True, True, False], [True, False, True, True]])
    cav = torch.tensor([[True, True, False, False], [True, False, False, True]])
    age = torch.rand(b, a, generator=g)
    return f, mask, cav, age


@pytest.mark.parametrize("kind", FUSION_KINDS)
def test_fusion_shape_order_invariance_and_masked_agents(kind):
    torch.manual_seed(0)
    fusion = build_fusion(kind, 8, heads=2)
    f, mask, cav, age = _fusion_inputs()
    out = fusion(f, mask, cav, age)
    assert out.shape == (2, 8, 5, 6) and torch.isfinite(out).all()
    perm = torch.tensor([0, 3, 1, 2])
    torch.testing.assert_close(
        fusion(f[:, perm], mask[:, perm], cav[:, perm], age[:, perm]), out, rtol=1e-5, atol=1e-5
    )
    g, a2, c2 = f.clone(), age.clone(), cav.clone()
    g[~mask] = float("nan")
    a2[~mask] = 1e6
    c2[~mask] = ~c2[~mask]
    torch.testing.assert_close(fusion(g, mask, c2, a2), out)
    if kind == "none":
        h = f.clone()
        h[:, 1:] = torch.randn_like(h[:, 1:])
        torch.testing.assert_close(fusion(h, mask, cav, age), f[:, 0])
    else:  # cooperation: another present agent's feature changes the result
        h = f.clone()
        h[0, 1] += 3.0
        assert not torch.allclose(fusion(h, mask, cav, age)[0], out[0])


def test_fcooper_is_the_max_over_present_agents():
    f, mask, cav, age = _fusion_inputs()
    out = build_fusion("fcooper", 8)(f, mask, cav, age)
    torch.testing.assert_close(out[0], f[0, :3].amax(0))
    torch.testing.assert_close(out[1], f[1, [0, 2, 3]].amax(0))


def test_build_fusion_refuses_unknown():
    with pytest.raises(ValueError, match="kind"):
        build_fusion("late", 8)
    with pytest.raises(ValueError, match="hedas"):
        build_fusion("riskmm", 8, hedas=2)


def test_map_encoder_shape_and_empty_cells_keep_f_s():
    grid, mgrid = BevGrid(-8, -4, 8, 4, 1.0), BevGrid(-8, -4, 8, 4, 2.0)
    enc = MapEncoder(8, 6, 2, grid, mgrid)
    torch.manual_seed(0)
    f_s = torch.randn(2, 8, 8, 16)
    lines = torch.randn(5, 4, 8)
    lmask = torch.ones(5, 4, dtype=torch.bool)
    lmask[2, 3] = False
    idx = torch.randint(-1, 5, (2, 4, 8, 3))
    idx[0, 0, 0] = -1  # map cell (0, 0) -> feature cells (0..1, 0..1)
    out = enc(f_s, lines, lmask, idx)
    assert out.shape == (2, 8, 8, 16)
    torch.testing.assert_close(out[0, :, :2, :2], f_s[0, :, :2, :2])
    has = idx.ge(0).any(-1).repeat_interleave(2, 1).repeat_interleave(2, 2)  # [B, H, W]
    changed = (out - f_s).abs().sum(1) > 0
    assert torch.equal(changed, has)
    # A masked-out waypoint's values do not matter.
    lines2 = lines.clone()
    lines2[2, 3] = 1e3
    torch.testing.assert_close(enc(f_s, lines2, lmask, idx), out)


@pytest.mark.parametrize("kind", FUSION_KINDS)
def test_riskmm_forward_loss_on_toy_batch(kind):
    cfg = tiny_config(f"model.fusion={kind}")
    torch.manual_seed(0)
    model = RiskMM(cfg.model, cfg.data)
    batch = toy_batch(cfg.data, batch_size=2, agents=3, boxes=4, points_per_box=20,
                      ground_points=100)  # fmt: skip
    out = model(batch, stage=1)
    h, w = cfg.data.bev_grid().shape
    assert out["features"].shape == (2, cfg.model.channels, h, w)
    assert torch.isfinite(out["features"]).all()
    per = cfg.model.channels // cfg.model.compression_ratio * h * w * 16
    if kind == "none":  # ego only: nothing is received
        assert out["bits"].tolist() == [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    else:
        assert out["bits"].tolist() == [[0.0, per, per], [0.0, per, 0.0]]
    losses = model.loss(out, batch)
    assert {"det_cls", "det_box", "det_dir", "pred", "total"} <= set(losses)
    assert torch.isfinite(losses["total"])
    losses["total"].backward()
    grad = model.pillars.linear.weight.grad
    assert grad is not None and grad.abs().sum() > 0


@pytest.mark.parametrize("planner", ["mpc", "cnn", "modular"])
def test_riskmm_stage_two_outputs_loss_detect_interpret(planner):
    cfg = tiny_config(f"model.planner={planner}")
    torch.manual_seed(0)
    model = RiskMM(cfg.model, cfg.data)
    batch = toy_batch(cfg.data, batch_size=2, agents=3, boxes=4, points_per_box=20,
                      ground_points=100)  # fmt: skip
    out = model(batch, stage=2)
    h, w = cfg.data.bev_grid().shape
    n_veh = int(batch["veh_mask"].sum())
    assert out["occupancy"].shape == (2, 7, h, w) and out["flow"].shape == (2, 6, h, w, 2)
    assert out["plan"].shape == (n_veh, 6, 3)
    if planner == "mpc":
        assert out["risk_map"].shape == (n_veh, h * w)
        torch.testing.assert_close(out["risk_map"].sum(1), torch.ones(n_veh))
        assert model.risk_map is not None and model.cost_map is not None
    else:
        assert model.risk_map is None and model.cost_map is None
    losses = model.loss(out, batch)
    assert {"occ_bce", "occ_dice", "flow", "plan", "total"} <= set(losses)
    losses["total"].backward()
    assert model.pillars.linear.weight.grad.abs().sum() > 0
    dets = model.detect(out)
    assert len(dets) == 2 and dets[0]["future"].shape[1:] == (6, 2)
    if planner == "mpc":
        info = model.interpret(batch)
        assert info[0]["risk_map"].shape == (int(batch["veh_mask"][0].sum()), h, w)


@pytest.mark.parametrize(
    "override",
    [
        "model.use_map=false",
        "model.risk_queries=detections",
        "model.temporal_downsample=2",
        "model.project_first=true",
    ],
)
def test_riskmm_variants_run_in_eval(override):
    cfg = tiny_config(override)
    torch.manual_seed(0)
    model = RiskMM(cfg.model, cfg.data).eval()
    batch = toy_batch(cfg.data, batch_size=2, agents=3, boxes=4, points_per_box=20,
                      ground_points=100)  # fmt: skip
    with torch.no_grad():
        out = model(batch, stage=2)
    assert out["plan"].shape == (int(batch["veh_mask"].sum()), 6, 3)
    assert torch.isfinite(out["features"]).all()
    if override == "model.use_map=false":
        assert model.map_encoder is None and torch.equal(out["features"], out["fused"])


def test_riskmm_has_the_design_submodules_and_checks_grids():
    cfg = tiny_config()
    model = RiskMM(cfg)
    for name in (
        "pillars",
        "backbone",
        "temporal_fusion",
        "compression",
        "fusion",
        "map_encoder",
        "detection_head",
        "prediction_head",
        "occupancy_head",
        "flow_head",
        "risk_map",
        "cost_map",
        "planner",
    ):
        assert hasattr(model, name)
    bad = tiny_config("data.pc_range=[-20, -8, -8, 20, 8, 4]")
    with pytest.raises(ValueError, match="pc_range"):
        RiskMM(bad.model, bad.data)


def test_stage_one_overfits_two_samples():
    """A short stage-1 run on two toy samples (2 agents each) cuts the detection loss >= 5x and
    detects every box at IoU 0.5 (AP 1 expected; >= 0.9 required), in eval mode."""
    from riskmm.metrics.detection import average_precision

    cfg = tiny_config(
        "data.eval_range=[-24, -16, 24, 16]", "data.pc_range=[-24, -16, -8, 24, 16, 4]"
    )
    torch.manual_seed(0)
    batch = toy_batch(cfg.data, batch_size=2, agents=2, boxes=4, points_per_box=60,
                      ground_points=300, seed=1)  # fmt: skip
    model = RiskMM(cfg.model, cfg.data)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    det_terms = ("det_cls", "det_box", "det_dir")
    history = []
    for _ in range(70):
        losses = model.loss(model(batch, stage=1), batch)
        history.append(sum(losses[k].item() for k in det_terms))
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
    assert history[0] / history[-1] >= 5.0
    model.eval()
    with torch.no_grad():
        dets = model.detect(model(batch, stage=1))
    bev = [0, 1, 3, 4, 6]  # (x, y, l, w, yaw)
    gt = [batch["gt_boxes"][b][batch["gt_mask"][b]][:, bev] for b in range(2)]
    ap = average_precision([d["boxes"][:, bev] for d in dets], [d["scores"] for d in dets], gt)
    assert ap >= 0.9


def test_pillars_and_warp_put_every_agents_points_on_the_gt_boxes():
    """The geometry chain end to end: each agent's current cloud (its own frame) → pillar canvas
    → fusion grid → warp_to_ego lands on the GT boxes' cells in the ego frame (and would not
    without the warp)."""
    import torch.nn.functional as F

    cfg = load_config("demo").data
    batch = toy_batch(cfg, batch_size=1, agents=3, boxes=6, points_per_box=200, ground_points=0)
    grid = cfg.bev_grid()
    vfe = PillarVFE(1, voxel_size=cfg.voxel_size, pc_range=cfg.pc_range)
    th = cfg.history
    keep = batch["points"][:, 2] > -1.75  # box sides only (the ground is at -1.8 m)
    pts, cloud = batch["points"][keep], batch["point_cloud"][keep]
    current = torch.zeros(3 * th, dtype=torch.bool)
    current[::th] = True  # frame k = 0 of each agent
    with torch.no_grad():
        vfe.linear.weight.fill_(0.0)
        vfe.norm.bias.fill_(1.0)  # every pillar with a point -> 1
        canvas, _ = vfe.eval()(pts, cloud, current)  # [3, 1, H_p, W_p]
    hits = F.max_pool2d(canvas, 2)[None]  # [1, 3, 1, H, W]
    assert hits.shape[-2:] == grid.shape
    # Within 2 cells of a GT box cell: points lie on the box outline, the pillars are pooled to
    # 1.6 m cells and the warp interpolates bilinearly, each worth up to a cell.
    near_box = F.max_pool2d(batch["occupancy"][:, :1], 5, stride=1, padding=2)[0, 0] > 0
    warped = warp_to_ego(hits, batch["agent_to_ego"], grid)[0, :, 0]  # [3, H, W]
    unwarped = hits[0, :, 0]
    on_box = (warped * near_box).sum((1, 2)) / warped.sum((1, 2))
    off_box = (unwarped * near_box).sum((1, 2)) / unwarped.sum((1, 2))
    assert (warped.sum((1, 2)) > 20).all()
    assert (on_box > 0.99).all(), on_box
    assert (off_box[1:] < 0.2).all(), off_box


def test_stage_one_overfits_two_generator_samples(tmp_path_factory):
    """Issue 9's overfit check on two samples of ``riskmm synth`` scenes (ray-cast LiDAR of 4
    agents, the real reader and collate): 60 stage-1 steps cut the detection loss (focal + box)
    more than 5x and reach AP@0.5 >= 0.9 on them in eval mode (measured here: 26x and 0.91 after
    40 steps, 367x and 0.94 after 150)."""
    from _tiny_data import tiny_synth
    from riskmm.data import V2XSampleDataset, collate
    from riskmm.metrics import average_precision

    torch.manual_seed(0)
    cfg = load_config("demo")
    ds = V2XSampleDataset(tiny_synth(tmp_path_factory), "train", cfg.data)
    batch = collate([ds[0], ds[len(ds) // 2]])
    assert int(batch["gt_mask"].sum()) >= 10
    model = RiskMM(cfg.model, cfg.data)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.01)

    def det_loss(losses):
        return float((losses["det_cls"] + losses["det_box"]).detach())

    first = None
    for _ in range(60):
        losses = model.loss(model(batch, stage=1), batch)
        first = first if first is not None else det_loss(losses)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        out = model(batch, stage=1)
        last = det_loss(model.loss(out, batch))
        dets = model.detect(out)
    bev = [0, 1, 3, 4, 6]
    pred = [d["boxes"][:, bev] for d in dets]
    gt = [batch["gt_boxes"][b][batch["gt_mask"][b]][:, bev] for b in range(2)]
    assert first / last > 5
    assert average_precision(pred, [d["scores"] for d in dets], gt, 0.5) >= 0.9


def test_project_points_to_ego_equals_a_loop_over_points():
    cfg = load_config("demo").data
    batch = toy_batch(cfg, batch_size=2, agents=3, boxes=3, points_per_box=10, ground_points=20)
    pts, cloud, tf = batch["points"], batch["point_cloud"], batch["agent_to_ego"].double()
    out = project_points_to_ego(pts, cloud, batch["agent_to_ego"], cfg.history)
    a_per_b = tf.shape[1]
    for i in range(0, pts.shape[0], 7):
        agent = int(cloud[i]) // cfg.history
        m = tf[agent // a_per_b, agent % a_per_b]
        p = m @ torch.cat([pts[i, :3].double(), torch.ones(1, dtype=torch.float64)])
        torch.testing.assert_close(out[i, :3].double(), p[:3], atol=1e-4, rtol=0)
        assert torch.equal(out[i, 3:], pts[i, 3:])
    with pytest.raises(ValueError, match="point_cloud"):
        project_points_to_ego(pts, cloud[:-1], batch["agent_to_ego"], cfg.history)
    with pytest.raises(ValueError, match="point_cloud"):
        project_points_to_ego(pts, cloud + 10**6, batch["agent_to_ego"], cfg.history)


def test_project_first_puts_every_agents_points_on_the_gt_boxes():
    """model.project_first: each agent's cloud moved into the ego frame before the pillars lands
    on the GT boxes' cells without any warp (and would not unprojected)."""
    import torch.nn.functional as F

    cfg = load_config("demo").data
    batch = toy_batch(cfg, batch_size=1, agents=3, boxes=6, points_per_box=200, ground_points=0)
    th = cfg.history
    keep = batch["points"][:, 2] > -1.75  # box sides only (the ground is at -1.8 m)
    pts, cloud = batch["points"][keep], batch["point_cloud"][keep]
    pts = project_points_to_ego(pts, cloud, batch["agent_to_ego"], th)
    vfe = PillarVFE(1, voxel_size=cfg.voxel_size, pc_range=cfg.pc_range)
    current = torch.zeros(3 * th, dtype=torch.bool)
    current[::th] = True
    with torch.no_grad():
        vfe.linear.weight.fill_(0.0)
        vfe.norm.bias.fill_(1.0)
        canvas, _ = vfe.eval()(pts, cloud, current)
    hits = F.max_pool2d(canvas, 2)[:, 0]  # [3, H, W] on the ego grid
    near_box = F.max_pool2d(batch["occupancy"][:, :1], 3, stride=1, padding=1)[0, 0] > 0
    on_box = (hits * near_box).sum((1, 2)) / hits.sum((1, 2))
    assert (hits.sum((1, 2)) > 20).all()
    assert (on_box > 0.99).all(), on_box  # within one cell: no bilinear resampling on the way


def test_ego_only_never_encodes_the_other_agents():
    """model.fusion = none: the other agents' clouds are not encoded, so moving their points
    changes nothing, not even through the batch statistics of the norms in training mode."""
    cfg = tiny_config("model.fusion=none")
    torch.manual_seed(0)
    model = RiskMM(cfg.model, cfg.data).train()
    batch = toy_batch(cfg.data, batch_size=2, agents=3, boxes=4, points_per_box=20,
                      ground_points=100)  # fmt: skip
    other = batch["point_cloud"] // cfg.data.history % 3 != 0  # points of agents 1, 2
    moved = dict(batch, points=batch["points"].clone())
    moved["points"][other, :2] += 3.0
    with torch.no_grad():
        a = model.scene_feature(batch)
        b = model.scene_feature(moved)
    assert torch.equal(a["fused"], b["fused"]) and torch.equal(a["features"], b["features"])
    assert float(a["bits"].sum()) == 0.0
    # ...while the cooperative model does see them.
    cfg2 = tiny_config("model.fusion=fcooper")
    torch.manual_seed(0)
    coop = RiskMM(cfg2.model, cfg2.data).train()
    with torch.no_grad():
        assert not torch.equal(
            coop.scene_feature(batch)["fused"], coop.scene_feature(moved)["fused"]
        )
